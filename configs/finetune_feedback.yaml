# Fine-tune the served network on the robot's own picks: scenes written by
# `suction-grasp feedback export` (recorded frames, labelled only near the tried grasps)
# mixed with synthetic scenes of the same preprocessing, starting from the bundled
# model. The recipe is the bundled model's (its manifest's
# training_config): the selection network of default.yaml with the joint fine-tune's
# loss weights, at a lower learning rate and a short schedule.
#
#   suction-grasp train --config configs/finetune_feedback.yaml --data SYNTH \
#       --feedback-data FEEDBACK [--set init_from=BUNDLE_OR_CHECKPOINT]
base: default.yaml
name: graspnet-feedback-ft
output_dir: runs/feedback-ft
# The bundled model itself: a bundle directory is rebuilt into a network from its graph
# (model_export.import_bundle; `suction-grasp import` writes the same as a checkpoint).
# Point it at the bundle you serve, or at a training checkpoint of the same network.
init_from: service/models/default
single_point: {enabled: false}
loss:
  positive_class_weight: 4.0
  quality_weight: 1.0
  sample_mse_weight: 4.0
  sample_spread_weight: 4.0
optim:
  lr: 0.0002
  warmup_steps: 20
  min_lr_ratio: 0.1
data:
  root: data/scenes2
  # --feedback-data DIR appends here; each exported set keeps to its train split.
  extra_roots: []
  # A few hundred recorded frames beside thousands of synthetic scenes: a quarter of
  # every batch comes from the robot, so the synthetic scenes keep the rest in place.
  extra_fraction: 0.25
steps: 500
eval_every: 100
checkpoint_every: 100
