# The per-point classifier alone (no learned sampler): the M best-scored points.
base: default.yaml
name: graspnet-classifier
output_dir: runs/classifier
sampler: none
single_point: {enabled: false}
