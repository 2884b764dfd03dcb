# The bundled model's joint stage once more, on the bundled network itself (init_from a
# bundle directory) and a new dataset, with the object-context input
# (service.scene.context): the stem's context columns start at zero
# (model_export.train._widened_stem), so step 0 is the bundled model and training
# learns how far to trust the scene model's estimate. The control run is the same with
# `--set backbone.context_features=false --set output_dir=runs/selection-ft-control`.
# Needs a dataset synthesised with the context (generator >= 1.1.0).
base: selection_on_chamfer.yaml
name: graspnet-selection-context-ft
output_dir: runs/selection-context-ft
init_from: service/models/default
freeze: []
backbone: {context_features: true}
best_metric: classifier_average_precision
steps: 2500
data: {root: data/scenes4}
