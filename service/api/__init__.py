"""The HTTP layer: app factory, middleware, routes, error mapping, metrics."""

from service.api.app import create_app

__all__ = ["create_app"]
