"""The thesis's networks: PointNet++ backbone, per-point classifier, learned samplers,
single-point scorer, and the composite ``GraspNet`` that is exported to ONNX."""
