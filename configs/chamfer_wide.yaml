# Capacity test: the Chamfer config with every backbone and classifier width doubled
# (docs/TRAINING.md, "Capacity"). Same data, schedule and losses.
base: chamfer.yaml
name: graspnet-chamfer-wide
output_dir: runs/chamfer-wide
backbone:
  stem_widths: [64]
  levels:
    - {num_centroids: 256, radii_m: [0.02, 0.04], num_samples: [16, 32], mlp_widths: [64, 128]}
    - {num_centroids: 64, radii_m: [0.05, 0.1], num_samples: [16, 32], mlp_widths: [128, 256]}
    - {num_centroids: 16, radii_m: [0.15, 0.3], num_samples: [16, 32], mlp_widths: [256, 256]}
  fp_widths: [[256, 256], [256, 256], [256, 128]]
classifier: {hidden_widths: [128, 64], decision_threshold: 0.5}
