# Ablation: configs/chamfer.yaml (the network the bundle starts from) without normals as
# input features; same schedule, so a checkpoint at step S compares with that run's at S.
base: chamfer.yaml
name: graspnet-chamfer-no-normals
output_dir: runs/chamfer-no-normals
backbone: {use_normals: false}
