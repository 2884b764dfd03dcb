# configs/chamfer.yaml with a finer first level: 512 centroids (every other point of
# the 1,024) at 1.5 / 3 cm, so per-point features resolve the 1 cm cup's seal near
# edges; +16 % step time measured against 256 centroids. Shorter schedule (6,000 steps).
# Tried on data/scenes2 and stopped at step 3,660: validation AP 0.23 / 0.22 at steps
# 3,000 / 3,500 against 0.27 / 0.30 for chamfer.yaml at the same steps - no gain seen.
base: chamfer.yaml
name: graspnet-chamfer-fine
output_dir: runs/chamfer-fine
backbone:
  levels:
    - {num_centroids: 512, radii_m: [0.015, 0.03], num_samples: [16, 32], mlp_widths: [32, 64]}
    - {num_centroids: 64, radii_m: [0.05, 0.1], num_samples: [16, 32], mlp_widths: [64, 128]}
    - {num_centroids: 16, radii_m: [0.15, 0.3], num_samples: [16, 32], mlp_widths: [128, 128]}
steps: 6000
