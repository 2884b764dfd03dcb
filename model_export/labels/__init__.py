"""Analytic suction labels on the true meshes (``service.scoring.suction``)."""
