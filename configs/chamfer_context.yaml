# configs/chamfer.yaml with the object-context input (service.scene.context): each
# point's offset to its instance's estimated centre of mass, its height above the
# support, the instance's size and an on-object flag join the normals at the stem.
# Needs a dataset synthesised with the context (generator >= 1.1.0).
base: chamfer.yaml
name: graspnet-chamfer-context
output_dir: runs/chamfer-context
backbone: {context_features: true}
