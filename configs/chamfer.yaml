# The Chamfer-distance (SampleNet) sampler on the same backbone and schedule.
base: default.yaml
name: graspnet-chamfer
output_dir: runs/chamfer
sampler: chamfer
single_point: {enabled: false}
