"""A trainable network recovered from an exported bundle (``suction-grasp import``).

A bundle ships its network as one optimised ONNX graph and the manifest's
``training_config``; it needs no torch checkpoint, so a deployment may hold only the
bundle. To fine-tune such a model (on a robot's own picks, ``configs/finetune_feedback.yaml``)
the network is rebuilt here from the graph itself:

* The torch network is built from the manifest's ``training_config`` (and its
  ``exporter.candidates``), exactly as ``suction-grasp export`` built it.
* Every Linear layer takes the weight of the graph node that computes it: where the
  graph keeps a weight under its torch name it is matched by name; the weights the
  exporter's optimiser renamed (those it transposed into a ``MatMul``) are matched in
  the order the graph applies them to the order torch calls its Linear layers, each
  shape-checked.
* The optimiser folds a BatchNorm that follows a Linear into that Linear's weight and a
  new bias. Such a norm is re-created so that evaluation computes exactly the folded
  function, y = W'x + b', with running statistics equal to the statistics of W'x measured
  on calibration scenes (mean m, variance v): weight sqrt(v + eps), bias b' + m. Training
  normalises by batch statistics, which on similar scenes are close to m and v, so a
  fine-tune starts from the bundled model's function rather than from a re-scaled one.
* Norms the graph keeps (after the grouped layers' split first layer), output biases and
  everything else with a name are copied by name.

Then torch and onnxruntime must agree on parity scenes exactly as the exporter requires
(scores within 1e-4, the same sampled points); an import that does not is never written.
The result is a training checkpoint that ``init_from``, ``suction-grasp export`` and
``suction-grasp evaluate --checkpoint`` read like any other.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from model_export.config import TrainConfig
from model_export.export import (
    DEFAULT_PARITY_SCENES,
    ExportError,
    ExportInputs,
    ParityScene,
    check_parity,
    export_model,
    network_config,
    scenes_from_records,
    synthetic_scenes,
)
from model_export.nets.grasp_net import GraspNet
from model_export.nets.pointnet2 import exact_distances
from service.inference.manifest import (
    MANIFEST_FILE,
    MODEL_CARD_FILE,
    BundleError,
    Manifest,
    ParityReport,
    load_bundle,
    read_manifest,
    sha256_bytes,
)

logger = logging.getLogger(__name__)

#: Scenes whose activations set a folded norm's statistics.
DEFAULT_CALIBRATION_SCENES = 32
#: Prefix of the network's weights in a ``GraspTrainModule`` state dict (what
#: ``init_from`` and ``export`` read).
NET_PREFIX = "net."
#: Operators that apply a weight matrix in an exported graph.
_WEIGHT_OPS = ("MatMul", "Gemm")


class BundleImportError(ExportError):
    """The bundle's graph does not fit the network its manifest describes."""


@dataclass(frozen=True)
class _GraphLinear:
    """One weight matrix the graph applies: torch layout (out, in), and its bias."""

    node: str
    weight_name: str
    weight: np.ndarray
    bias: np.ndarray | None


@dataclass(frozen=True)
class ImportResult:
    """The rebuilt network (eval mode), its config, and how it was checked."""

    net: GraspNet
    config: TrainConfig
    manifest: Manifest
    parity: ParityReport
    #: Norms re-created from a folded Linear bias, by module name.
    folded_norms: tuple[str, ...]
    calibration_scenes: int


def _graph_linears(model: onnx.ModelProto) -> tuple[list[_GraphLinear], dict[str, np.ndarray]]:
    """The graph's weight-applying nodes in graph order, and all its initializers."""
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    linears: list[_GraphLinear] = []
    for node in model.graph.node:
        if node.op_type not in _WEIGHT_OPS or len(node.input) < 2:
            continue
        name = node.input[1]
        weight = inits.get(name)
        if weight is None or weight.ndim != 2:
            continue
        attrs = {a.name: a.i for a in node.attribute}
        bias: np.ndarray | None = None
        if node.op_type == "Gemm":
            if attrs.get("transA", 0):
                raise BundleImportError(f"graph node {node.name}: a transposed Gemm input")
            matrix = weight if attrs.get("transB", 0) else weight.T
            if len(node.input) > 2 and node.input[2]:
                bias = inits.get(node.input[2])
        else:
            matrix = weight.T
            # A bias the optimiser folded in follows the MatMul as an Add of a constant.
            for user in consumers.get(node.output[0], []):
                if user.op_type == "Add":
                    other = [i for i in user.input if i != node.output[0]]
                    if other and other[0] in inits and inits[other[0]].ndim == 1:
                        bias = inits[other[0]]
        linears.append(_GraphLinear(node.name, name, np.array(matrix, np.float32), bias))
    return linears, inits


def _call_order(net: GraspNet, scene: ParityScene) -> list[str]:
    """Names of the network's Linear layers in the order a forward pass first calls them."""
    order: list[str] = []
    handles = []
    for name, module in net.named_modules():
        if isinstance(module, nn.Linear):
            def hook(_m: nn.Module, _i: Any, _o: Any, name: str = name) -> None:
                if name not in order:
                    order.append(name)
            handles.append(module.register_forward_hook(hook))
    try:
        with torch.no_grad():
            net(*_inputs(net, scene))
    finally:
        for handle in handles:
            handle.remove()
    return order


def _inputs(net: GraspNet, scene: ParityScene) -> list[torch.Tensor]:
    inputs = [torch.from_numpy(scene.points_m)[None], torch.from_numpy(scene.normals)[None]]
    if net.uses_context:
        if scene.context is None:
            raise BundleImportError(f"{scene.label}: the network takes object context; the "
                                    "scene has none")
        inputs.append(torch.from_numpy(np.asarray(scene.context, np.float32))[None])
    return inputs


def _folded_norm_name(linear: str) -> str | None:
    """The BatchNorm that follows Linear ``linear`` in a ``SharedMLP`` (``...linears.i`` ->
    ``...norms.i``), or None when the layer is not one."""
    head, sep, index = linear.rpartition(".linears.")
    return f"{head}.norms.{index}" if sep else None


def _assign_linears(net: GraspNet, graph: list[_GraphLinear], inits: dict[str, np.ndarray],
                    order: list[str]) -> dict[str, np.ndarray]:
    """Per folded norm, the bias the graph added after its Linear; fills the Linears."""
    modules = dict(net.named_modules())
    by_name = {g.weight_name: g for g in graph}
    named = [n for n in order if f"{n}.weight" in by_name]
    unnamed_torch = [n for n in order if f"{n}.weight" not in by_name]
    named_weights = {f"{n}.weight" for n in named}
    unnamed_graph = [g for g in graph if g.weight_name not in named_weights]
    if len(unnamed_torch) != len(unnamed_graph):
        raise BundleImportError(
            f"the graph applies {len(unnamed_graph)} unnamed weight matrices, the network has "
            f"{len(unnamed_torch)} Linear layers without a named weight in it")
    pairs = [(n, by_name[f"{n}.weight"]) for n in named] + list(zip(unnamed_torch, unnamed_graph,
                                                                     strict=True))
    folded: dict[str, np.ndarray] = {}
    for name, found in pairs:
        linear = modules[name]
        assert isinstance(linear, nn.Linear)
        if tuple(linear.weight.shape) != found.weight.shape:
            raise BundleImportError(f"{name}.weight is {tuple(linear.weight.shape)}; the "
                                    f"graph's {found.weight_name} ({found.node}) is "
                                    f"{found.weight.shape}")
        with torch.no_grad():
            linear.weight.copy_(torch.from_numpy(found.weight))
        if linear.bias is not None:
            bias = found.bias if found.bias is not None else inits.get(f"{name}.bias")
            if bias is None or bias.shape != tuple(linear.bias.shape):
                raise BundleImportError(f"{name}.bias: no bias of shape "
                                        f"{tuple(linear.bias.shape)} in the graph after "
                                        f"{found.node}")
            with torch.no_grad():
                linear.bias.copy_(torch.from_numpy(np.array(bias)))
        elif found.bias is not None:
            norm = _folded_norm_name(name)
            if norm is None or not isinstance(modules.get(norm), nn.BatchNorm1d):
                raise BundleImportError(f"the graph adds a bias after {name}, which has no "
                                        "norm to carry it")
            folded[norm] = found.bias
    return folded


def _copy_named(net: GraspNet, inits: dict[str, np.ndarray], folded: dict[str, np.ndarray]
                ) -> None:
    """Copy every remaining state tensor the graph holds by name; raise on any left out."""
    linear_weights = {f"{n}.{p}" for n, m in net.named_modules() if isinstance(m, nn.Linear)
                      for p in ("weight", "bias")}
    missing = []
    state = net.state_dict()
    for key, tensor in state.items():
        if key in linear_weights or key.endswith("num_batches_tracked"):
            continue
        if key.rpartition(".")[0] in folded:
            continue
        value = inits.get(key)
        if value is None or value.shape != tuple(tensor.shape):
            missing.append(key)
            continue
        with torch.no_grad():
            tensor.copy_(torch.from_numpy(np.array(value)))
    if missing:
        raise BundleImportError(f"the graph lacks {len(missing)} of the network's tensors, e.g. "
                           f"{missing[:3]}")


def _calibrate(net: GraspNet, folded: dict[str, np.ndarray], scenes: Sequence[ParityScene]
               ) -> None:
    """Give every folded norm the statistics of its input on ``scenes`` and the affine
    part that keeps the evaluated function y = W'x + b'."""
    modules = dict(net.named_modules())
    # Each norm's input is its Linear's output; before the norms are set they are
    # identity in evaluation (mean 0, var 1 - eps, weight 1, bias b'), so later layers see
    # exactly the graph's activations while the statistics are gathered.
    sums: dict[str, list[torch.Tensor]] = {}
    handles = []
    for name, bias in folded.items():
        norm = modules[name]
        assert isinstance(norm, nn.BatchNorm1d)
        assert norm.running_mean is not None and norm.running_var is not None
        with torch.no_grad():
            norm.running_mean.zero_()
            norm.running_var.fill_(1.0 - norm.eps)
            norm.weight.fill_(1.0)
            norm.bias.copy_(torch.from_numpy(np.array(bias)))
        def hook(_m: nn.Module, args: tuple[torch.Tensor, ...], _o: Any, name: str = name
                 ) -> None:
            x = args[0].detach().double().reshape(-1, args[0].shape[-1])
            acc = sums.setdefault(name, [torch.zeros(x.shape[1], dtype=torch.float64),
                                         torch.zeros(x.shape[1], dtype=torch.float64),
                                         torch.zeros((), dtype=torch.float64)])
            acc[0] += x.sum(0)
            acc[1] += (x * x).sum(0)
            acc[2] += x.shape[0]
        handles.append(norm.register_forward_hook(hook))
    net.eval()
    try:
        with torch.no_grad():
            for scene in scenes:
                net(*_inputs(net, scene))
    finally:
        for handle in handles:
            handle.remove()
    for name, (total, squares, count) in sums.items():
        norm = modules[name]
        assert isinstance(norm, nn.BatchNorm1d)
        mean = total / count
        var = (squares / count - mean * mean).clamp_min(0.0)
        assert norm.running_mean is not None and norm.running_var is not None
        with torch.no_grad():
            norm.running_mean.copy_(mean.float())
            norm.running_var.copy_(var.float())
            norm.weight.copy_(torch.sqrt(var + norm.eps).float())
            norm.bias.copy_(norm.bias + mean.float())
            if norm.num_batches_tracked is not None:
                norm.num_batches_tracked.fill_(1)


def import_bundle(model_dir: str | Path, calibration: Sequence[ParityScene],
                  parity: Sequence[ParityScene] | None = None,
                  parity_source: str = "synthetic") -> ImportResult:
    """Rebuild the bundle's network in torch and check it against the bundle's graph.

    Args:
        model_dir: a model bundle (``model.onnx`` + ``manifest.json``).
        calibration: scenes whose activations set the folded norms' statistics; scenes
            like those a fine-tune will train on.
        parity: scenes for the torch-vs-onnxruntime check (default: the exporter's
            synthetic parity scenes).

    Raises:
        ExportError: the bundle does not load, its graph does not fit the manifest's
            network, or the rebuilt network does not reproduce the graph.
    """
    model_dir = Path(model_dir)
    try:
        bundle = load_bundle(model_dir)
        onnx_bytes = (model_dir / bundle.manifest.file).read_bytes()
    except (BundleError, OSError) as exc:
        raise ExportError(f"cannot load model bundle {model_dir}: {exc}") from exc
    manifest = bundle.manifest
    if sha256_bytes(onnx_bytes) != manifest.sha256:
        raise ExportError(f"{model_dir / manifest.file} changed while it was read")
    if not manifest.training_config:
        raise ExportError(f"{model_dir}: the manifest records no training_config to rebuild "
                          "the network from")
    cfg = TrainConfig.from_dict(dict(manifest.training_config))
    candidates = str(manifest.exporter.get("candidates", "sampler"))
    net = GraspNet.from_config(network_config(cfg, candidates)).eval()
    if not calibration:
        raise ExportError("no calibration scenes")
    graph = onnx.load_from_string(onnx_bytes)
    linears, inits = _graph_linears(graph)
    folded = _assign_linears(net, linears, inits, _call_order(net, calibration[0]))
    _copy_named(net, inits, folded)
    _calibrate(net, folded, calibration)
    net.eval()
    if parity is None:
        parity = synthetic_scenes(cfg.backbone.num_points, DEFAULT_PARITY_SCENES)
    exact = bool(manifest.exporter.get("exact_distances", False))
    with exact_distances() if exact else contextlib.nullcontext():
        try:
            report = check_parity(net, onnx_bytes, parity, source=parity_source)
        except ExportError as exc:
            raise BundleImportError(
                f"the rebuilt network does not reproduce the graph: {exc}") from exc
    logger.info("imported %s %s: %d folded norms recalibrated on %d scenes, parity %.2e",
                manifest.name, manifest.version, len(folded), len(calibration),
                report.max_abs_point_score_diff)
    return ImportResult(net, cfg, manifest, report, tuple(sorted(folded)), len(calibration))


def checkpoint_payload(result: ImportResult) -> dict[str, Any]:
    """A training checkpoint of the imported network: what ``init_from``, ``export`` and
    ``evaluate --checkpoint`` read."""
    manifest = result.manifest
    payload: dict[str, Any] = {
        "model": {NET_PREFIX + k: v.clone() for k, v in result.net.state_dict().items()},
        "config": result.config.to_dict(),
        "step": int(manifest.training.get("step", 0)) if manifest.training else 0,
        "preprocess": dict(manifest.preprocess),
        "cup_radius_m": manifest.cup_radius_m,
        "imported_from": {
            "name": manifest.name, "version": manifest.version, "sha256": manifest.sha256,
            "parity_max_abs_point_score_diff": result.parity.max_abs_point_score_diff,
            "parity_scenes": result.parity.scenes, "parity_source": result.parity.source,
            "folded_norms": list(result.folded_norms),
            "calibration_scenes": result.calibration_scenes,
        },
    }
    if manifest.label_quality_threshold is not None:
        payload["quality_threshold"] = manifest.label_quality_threshold
    return payload


def write_checkpoint(result: ImportResult, path: str | Path) -> Path:
    """Write the imported network as a training checkpoint (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(checkpoint_payload(result), tmp)
    os.replace(tmp, path)
    return path


def calibration_scenes(data_root: str | Path | None, split: str, count: int, num_points: int
                       ) -> tuple[list[ParityScene], str]:
    """Scenes of ``data_root``/``split`` (the data a fine-tune trains on), or the
    exporter's synthetic clouds when no dataset is given; and where they came from."""
    if data_root is None:
        return synthetic_scenes(num_points, count), "synthetic"
    from model_export.dataset import ShardDataset

    scenes = scenes_from_records(ShardDataset(Path(data_root), split), num_points, count)
    if not scenes:
        raise ExportError(f"no scenes in split {split!r} under {data_root}")
    return scenes, f"dataset:{split}"


#: The model card's section that describes the training data (``render_model_card``).
_DATA_HEADING = "## Data"
#: The line that ends that description in a rendered card.
_DATA_END = "- dataset card sha256:"


def _card_sections(card: str) -> list[tuple[str, str]]:
    """``(heading, text)`` of every ``## `` section of a model card, in order (the part
    before the first heading under heading "")."""
    sections: list[tuple[str, str]] = []
    heading, lines = "", []
    for line in card.splitlines():
        if line.startswith("## "):
            sections.append((heading, "\n".join(lines)))
            heading, lines = line, []
        else:
            lines.append(line)
    sections.append((heading, "\n".join(lines)))
    return sections


def _data_description(card: str) -> str | None:
    """The dataset description of a rendered card's "Data" section, or None."""
    for heading, text in _card_sections(card):
        if heading == _DATA_HEADING and _DATA_END in text:
            return text.split(_DATA_END, 1)[0].strip()
    return None


def carry_card_sections(old: str, new: str) -> str:
    """``new`` with every section of ``old`` that ``new`` lacks (one written beside the
    rendered card, such as the transfer figures) put back after the section it followed."""
    new_sections = _card_sections(new)
    headings = {h for h, _ in new_sections}
    previous = ""
    for heading, text in _card_sections(old):
        if heading not in headings:
            at = next(i for i, (h, _) in enumerate(new_sections) if h == previous) + 1
            new_sections.insert(at, (heading, text))
            headings.add(heading)
        previous = heading
    card = "\n".join(f"{h}\n{t}" if h else t for h, t in new_sections)
    return card + "\n" if new.endswith("\n") and not card.endswith("\n") else card


def reexport_bundle(model_dir: str | Path, out_dir: str | Path,
                    calibration: Sequence[ParityScene], parity: Sequence[ParityScene],
                    parity_source: str, version: str | None = None) -> Manifest:
    """Export a bundle's network again with this exporter (``suction-grasp export
    --bundle``): the same weights in the graph today's network code gives, checked
    against the old graph (import) and the new one (export), with the manifest's facts
    (metrics, training, dataset) carried over and the card's extra sections kept."""
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    result = import_bundle(model_dir, calibration, parity, parity_source)
    old = result.manifest
    old_card = (model_dir / MODEL_CARD_FILE).read_text(encoding="utf-8") \
        if (model_dir / MODEL_CARD_FILE).is_file() else ""
    info = ExportInputs(
        num_points=old.num_points, preprocess=dict(old.preprocess),
        cup_radius_m=old.cup_radius_m, positive_threshold=old.positive_threshold,
        training_config=dict(old.training_config), name=old.name, version=version,
        metrics=dict(old.metrics), metrics_source=old.metrics_source,
        baseline_metrics=dict(old.baseline_metrics),
        dataset_card_sha256=old.dataset_card_sha256,
        dataset_description=_data_description(old_card) or "not recorded (re-exported bundle)",
        training={**old.training,
                  "exported_again_from": f"{old.version} (sha256 {old.sha256[:12]})"},
        label_quality_threshold=old.label_quality_threshold,
        candidates=str(old.exporter.get("candidates", "sampler")),
    )
    manifest = export_model(result.net, out_dir, info, parity, parity_source)
    card_path = out_dir / MODEL_CARD_FILE
    card_path.write_text(carry_card_sections(old_card, card_path.read_text(encoding="utf-8")),
                         encoding="utf-8")
    return manifest


def calibration_and_parity(model_dir: str | Path, data_root: str | Path | None, split: str,
                           calibration: int, parity: int
                           ) -> tuple[list[ParityScene], list[ParityScene], str]:
    """``calibration`` scenes and ``parity`` further ones for importing ``model_dir``, from
    ``data_root``/``split`` (or synthetic clouds; a small split lends its calibration
    scenes to parity), and where they came from."""
    scenes, source = calibration_scenes(data_root, split, calibration + parity,
                                        read_network_shape(model_dir))
    return scenes[:calibration], scenes[calibration:] or scenes[:parity], source


def read_network_shape(model_dir: str | Path) -> int:
    """The bundle's points per network input, from its manifest (to build scenes)."""
    try:
        return read_manifest(Path(model_dir)).num_points
    except BundleError as exc:
        raise ExportError(f"cannot read model bundle {model_dir}: {exc}") from exc


def is_bundle(path: str | Path) -> bool:
    """Whether ``path`` is a model bundle directory (rather than a checkpoint file)."""
    return Path(path).is_dir() and (Path(path) / MANIFEST_FILE).is_file()
