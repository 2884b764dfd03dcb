# The production network: PointNet++ MSG + per-point classifier + selection sampler,
# sized for a 2-core CPU (see docs/TRAINING.md for the choice and measured step times).
name: graspnet-selection
seed: 0
output_dir: runs/selection
sampler: selection
backbone:
  num_points: 1024
  use_normals: true
  stem_widths: [32]
  levels:
    - {num_centroids: 256, radii_m: [0.02, 0.04], num_samples: [16, 32], mlp_widths: [32, 64]}
    - {num_centroids: 64, radii_m: [0.05, 0.1], num_samples: [16, 32], mlp_widths: [64, 128]}
    # Object scale: the wrench term depends on where the whole object's centre of mass
    # lies, so the deepest level must see objects up to 30 cm across.
    - {num_centroids: 16, radii_m: [0.15, 0.3], num_samples: [16, 32], mlp_widths: [128, 128]}
  fp_widths: [[128, 128], [128, 128], [128, 64]]
  interpolation_k: 3
classifier: {hidden_widths: [64, 32], decision_threshold: 0.5}
selection:
  num_samples: 64
  local_widths: [64]
  head_widths: [64]
  temperature: 0.033
  relaxation_base: 0.5
  relaxation_decay_steps: 1000
  # Serve M distinct points (greedy decoding); evaluate also reports the thesis's
  # independent argmax as <name>/sampler-argmax.
  unique_at_inference: true
chamfer:
  num_samples: 64
  local_widths: [64, 128]
  fc_widths: [256, 256, 256]
  projection_k: 7
  projection_length_m: 0.01
  initial_temperature: 1.0
  chamfer_reference: positives
single_point:
  enabled: true
  patch_points: 64
  patch_radius_m: 0.03
  neighbourhood_radius_m: 0.01
  candidates_per_scene: 16
loss:
  positive_class_weight: 4.0
  # The graded label quality as a soft target beside the thresholded labels.
  quality_weight: 1.0
  top_m: 5
  top_m_weight: 1.0
  distance_scale_m: 0.02
optim:
  optimizer: adam
  lr: 0.001
  weight_decay: 0.0
  warmup_steps: 200
  min_lr_ratio: 0.05
  grad_clip_norm: 5.0
data:
  kind: shards
  root: data/scenes2
  train_split: train
  val_split: val
  augment_rotate_z: true
  max_val_scenes: 64
batch_size: 8
# One intra-op thread: on this shared 2-core machine 2 threads measured 2.2-2.5 s per
# step against 0.8-1.1 s with one (other jobs running); raise it on an idle machine.
num_threads: 1
steps: 9000
log_every: 20
eval_every: 500
checkpoint_every: 250
