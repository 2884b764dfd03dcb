"""Transfer evaluation: what a new user of the service will see.

The real serving pipeline (``service.predictor.Predictor`` built by the server's own
registry from a model bundle), asked as a new user asks it (no mask, no workspace),
on (a) scenes of real scanned meshes that the bundled model never saw in training,
(b) rendered with a second sensor model outside training's ranges (or the training
sensors, for comparison), (c) real frames with object masks, and (d) the scene
model's segmentation against the true instances. ``run.run_transfer`` runs it all.
"""
