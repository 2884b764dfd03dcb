"""Pick-outcome feedback: recorded answers, reported outcomes, recorded frames.

Every ``/v1/predict`` answer is recorded under its request id by a background writer
(``recorder``), off the request path; a robot then reports what happened when it tried
one of the ranked grasps (``store``). Depth frames are kept, when asked to, as
compressed files in the data directory (``frames``), never inside database rows. The
schema lives in ``tables`` and is created and upgraded by the Alembic migrations in
``migrations`` when the service starts (``database.migrate``).

Nothing here imports FastAPI: the routes in ``service.api.routes.feedback`` call in,
and failures are the domain exceptions of ``service.errors``.
"""
