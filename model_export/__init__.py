"""Training side of suction-grasp: the synthetic data engine, networks, training, export.

Data engine packages: ``objects`` (procedural families and real meshes), ``scenes``
(single and clutter scenes, cameras), ``render`` (ray casting and the depth-sensor
model), ``labels`` (the analytic suction labeller on the true meshes) and ``dataset``
(shards, loader, dataset card, object splits). ``synth_cli`` is the ``synth`` command.

Depends on ``service.geometry`` / ``service.scoring`` so that training sees exactly what
serving sees; ``service`` never imports this package.
"""
