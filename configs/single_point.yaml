# The single-point scorer served by POST /v1/score (METHOD.md §5, thesis 6.1.1), at the
# production patch size (configs/default.yaml's single_point block). The backbone and
# classifier beside it are tiny: only the scorer is exported
# (model_export/export_single_point.py), and the classifier loss only keeps the run's
# batches and metrics the same as every other config's.
name: single-point
seed: 0
output_dir: runs/single-point
sampler: none
backbone:
  num_points: 1024
  use_normals: true
  stem_widths: [8]
  levels:
    - {num_centroids: 32, radii_m: [0.05, 0.1], num_samples: [8, 16], mlp_widths: [8, 16]}
    - {num_centroids: 8, radii_m: [0.1, 0.2], num_samples: [8, 16], mlp_widths: [16, 16]}
  fp_widths: [[16], [16]]
classifier: {hidden_widths: [16, 8]}
single_point:
  enabled: true
  patch_points: 64
  patch_radius_m: 0.03
  neighbourhood_radius_m: 0.01
  candidates_per_scene: 32
loss:
  positive_class_weight: 4.0
  single_point_weight: 4.0
optim: {lr: 0.003, warmup_steps: 20}
data:
  kind: shards
  root: data/scenes2
  augment_rotate_z: true
  max_val_scenes: 32
batch_size: 8
num_threads: 1
steps: 600
log_every: 20
eval_every: 200
checkpoint_every: 100
best_metric: single_point_f1
