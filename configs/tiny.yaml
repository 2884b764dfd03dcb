# A minute-long smoke run on procedural boxes: 256 points, a few thousand parameters.
# Also the network the unit tests build (tests/model_export/*/conftest.py).
name: tiny
seed: 0
output_dir: runs/tiny
sampler: selection
backbone:
  num_points: 256
  use_normals: true
  stem_widths: [8]
  levels:
    - {num_centroids: 32, radii_m: [0.05, 0.1], num_samples: [8, 16], mlp_widths: [8, 16]}
    - {num_centroids: 8, radii_m: [0.1, 0.2], num_samples: [8, 16], mlp_widths: [16, 16]}
  fp_widths: [[16], [16]]
classifier: {hidden_widths: [16, 8]}
selection: {num_samples: 8, local_widths: [16], head_widths: [16], relaxation_decay_steps: 20}
chamfer: {num_samples: 8, local_widths: [16], fc_widths: [16, 16, 16], projection_k: 4}
single_point:
  enabled: true
  patch_points: 16
  point_widths: [8, 16]
  fc_widths: [8]
  candidates_per_scene: 4
data:
  kind: procedural
  procedural_train_scenes: 16
  procedural_val_scenes: 4
optim: {lr: 0.003, warmup_steps: 2}
batch_size: 2
steps: 40
log_every: 5
eval_every: 20
checkpoint_every: 20
