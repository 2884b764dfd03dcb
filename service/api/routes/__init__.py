"""Thin routes: they decode, call the predictor or the registry, and build the answer."""
