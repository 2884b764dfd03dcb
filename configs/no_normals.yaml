# Ablation: the default network without normals as input features.
base: default.yaml
name: graspnet-no-normals
output_dir: runs/no_normals
backbone: {use_normals: false}
single_point: {enabled: false}
