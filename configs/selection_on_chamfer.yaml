# The selection-matrix sampler trained on top of the Chamfer run's backbone and
# classifier, both frozen (as SampleNet trains its sampler for a fixed task network):
# the sampler's losses cannot pull the shared features away from the classifier, and
# the classifier + sampler row is measured with the same classifier as the others.
# The reverse sample MSE (sample_spread) spreads the M picks over every grasp region;
# eq. 6.9 and the spread term at 4 each were the best balance of coverage and unique
# argmax picks among the weights tried (docs/TRAINING.md).
base: default.yaml
name: graspnet-selection-frozen
output_dir: runs/selection-frozen
init_from: runs/chamfer/best.pt
freeze: [backbone, classifier]
single_point: {enabled: false}
loss: {sample_mse_weight: 4.0, sample_spread_weight: 4.0}
optim: {warmup_steps: 100}
steps: 3000
eval_every: 250
# The classifier is frozen, so its figures cannot pick the best step: the sampler's can.
best_metric: sampler_coverage
