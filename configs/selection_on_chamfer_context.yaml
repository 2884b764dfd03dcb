# configs/selection_on_chamfer.yaml on the context Chamfer run's network.
base: selection_on_chamfer.yaml
name: graspnet-selection-context
output_dir: runs/selection-context
init_from: runs/chamfer-context/best.pt
backbone: {context_features: true}
