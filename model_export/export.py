"""Export a trained grasp network to a verified, self-describing ONNX bundle.

The whole inference path (backbone, sampler, classifier) becomes ONE ``model.onnx``
with its weights inside (no ``.onnx.data`` beside it). Before anything is written,
onnxruntime must reproduce torch on held-out scenes: every point score within
``PARITY_TOLERANCE`` and exactly the same sampled points, in the same order, with no
NaN or infinity anywhere (torch's reference breaking neighbour and score ties by the
lower index, as ONNX TopK does). A model that fails is never written. Beside the model go a
``manifest.json`` (``service.inference.manifest.Manifest``) that the service verifies
and reads its preprocessing from, and a human-readable ``MODEL_CARD.md``.

Why parity is checked rather than trusted: torch's dynamo exporter runs an ONNX
optimiser that folds tiny added constants away (``1 / (d + 1e-8)`` became ``1 / d``
and produced NaN in onnxruntime while torch was fine). The exporter is therefore run
with its optimiser first and, when that graph fails parity, once more without it; the
manifest records which graph shipped.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch

from model_export.nets.pointnet2 import CONTEXT_CHANNELS, exact_distances, lowest_index_ties
from service.geometry.sampling import fps_with_padding
from service.inference.manifest import (
    INPUT_CONTEXT,
    INPUT_NAMES,
    INPUT_NAMES_WITH_CONTEXT,
    MANIFEST_FILE,
    MODEL_CARD_FILE,
    MODEL_FILE,
    OUTPUT_NAMES,
    Manifest,
    ParityReport,
    TensorSpec,
    canonical_json_sha256,
    load_bundle,
    sha256_bytes,
    sha256_file,
)
from service.inference.session import GraspSession, SessionConfig

logger = logging.getLogger(__name__)

#: ONNX opset of exported graphs; pinned so that a torch upgrade cannot change it silently.
EXPORT_OPSET = 20
#: Largest |torch − onnxruntime| allowed on any point or sample score.
PARITY_TOLERANCE = 1e-4
#: Held-out scenes the parity check runs on.
DEFAULT_PARITY_SCENES = 8
#: Seed of the parity check's scene choice and FPS starts (reproducible exports).
PARITY_SEED = 20261214
#: Permissions of the written bundle files (rw-r--r--).
BUNDLE_FILE_MODE = 0o644
#: Name given to exported models unless the caller names them.
DEFAULT_MODEL_NAME = "suction-pointnet2"

# Synthetic parity scenes: a table with boxes and balls on it, base frame, z up, metres.
_TABLE_HALF_EXTENT_M = 0.25
_SYNTH_POINTS_PER_SCENE = 20000
_SYNTH_MAX_OBJECTS = 4
_SYNTH_BOX_HALF_M = (0.02, 0.06)
_SYNTH_BALL_RADIUS_M = (0.02, 0.045)
_SYNTH_NOISE_M = 0.001


class ExportError(RuntimeError):
    """The checkpoint cannot be exported (bad checkpoint, exporter failure)."""


class ParityError(ExportError):
    """onnxruntime does not reproduce torch closely enough; nothing was written."""


@dataclass(frozen=True)
class ParityScene:
    """One network input: ``points_m`` and ``normals`` (N, 3) float32, FPS order, base frame."""

    points_m: np.ndarray
    normals: np.ndarray
    label: str
    #: (N, 8) float32 object context (``service.scene.context``), for a graph taking it.
    context: np.ndarray | None = None


@dataclass(frozen=True)
class ExportedGraph:
    """A serialised ONNX model and how it was produced."""

    onnx_bytes: bytes
    opset: int
    optimized: bool
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    #: Distances from coordinate differences (``exact_distances``) rather than ``bmm``.
    exact_distances: bool = False


@dataclass
class ExportInputs:
    """Everything besides the network that the manifest must carry."""

    num_points: int
    preprocess: dict[str, Any]
    cup_radius_m: float
    positive_threshold: float
    training_config: dict[str, Any]
    name: str = DEFAULT_MODEL_NAME
    version: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    metrics_source: str | None = None
    baseline_metrics: dict[str, float] = field(default_factory=dict)
    dataset_card_sha256: str | None = None
    dataset_description: str = "synthetic parity clouds only (no dataset given)"
    training: dict[str, Any] = field(default_factory=dict)
    label_quality_threshold: float | None = None
    #: Where the graph's candidates come from (one of ``CANDIDATE_SOURCES``).
    candidates: str = "sampler"


# --------------------------------------------------------------------------- export


def _strip_source_locations(graph: Any) -> None:
    """Drop the exporter's per-node debugging metadata (Python stack traces with the
    absolute paths of the machine that exported it) from ``graph`` (a GraphProto or
    FunctionProto) and its subgraphs. It does not affect computation, and a shipped
    model must not carry it."""
    for node in graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
        for attribute in node.attribute:
            if attribute.HasField("g"):
                _strip_source_locations(attribute.g)
            for subgraph in attribute.graphs:
                _strip_source_locations(subgraph)


def _single_file_model_bytes(program: Any) -> bytes:
    """Serialise an ``ONNXProgram`` with every initializer inside the ModelProto and
    without the exporter's source-location metadata."""
    proto = program.model_proto
    for initializer in proto.graph.initializer:
        if initializer.data_location == initializer.EXTERNAL:
            raise ExportError(
                f"initializer {initializer.name!r} is stored externally; "
                "the bundle must be one file"
            )
    _strip_source_locations(proto.graph)
    for function in proto.functions:
        _strip_source_locations(function)
    return proto.SerializeToString()


def _specs_from_session(
    session: GraspSession,
) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    def spec(sig: Any) -> TensorSpec:
        return TensorSpec(name=sig.name, dtype=sig.dtype, shape=list(sig.shape))

    return tuple(spec(s) for s in session.inputs), tuple(spec(s) for s in session.outputs)


def export_graph(
    model: torch.nn.Module, num_points: int, *, optimize: bool = True
) -> ExportedGraph:
    """Trace ``model`` (eval mode) for a batch of one cloud of ``num_points`` into ONNX bytes.

    The graph's inputs are ``points`` and ``normals`` (1, N, 3) float32; its outputs
    ``point_scores`` (1, N), ``sample_indices`` (1, M) int64 and ``sample_scores`` (1, M).
    Shapes are static: the service always feeds exactly ``num_points`` points.
    """
    model.eval()
    generator = torch.Generator().manual_seed(PARITY_SEED)
    example_points = torch.rand((1, num_points, 3), generator=generator) * _TABLE_HALF_EXTENT_M
    example_normals = torch.nn.functional.normalize(
        torch.randn((1, num_points, 3), generator=generator), dim=-1
    )
    examples: tuple[torch.Tensor, ...] = (example_points, example_normals)
    expected_inputs = INPUT_NAMES
    if takes_context(model):
        examples += (torch.rand((1, num_points, CONTEXT_CHANNELS), generator=generator) * 0.1,)
        expected_inputs = INPUT_NAMES_WITH_CONTEXT
    # The exporter reports progress on stdout; keep a CLI's output to our own lines.
    with contextlib.redirect_stdout(io.StringIO()), torch.no_grad():
        try:
            program = torch.onnx.export(
                model,
                examples,
                f=None,
                dynamo=True,
                external_data=False,
                optimize=optimize,
                opset_version=EXPORT_OPSET,
                input_names=list(expected_inputs),
                output_names=list(OUTPUT_NAMES),
                verbose=False,
            )
        except Exception as exc:  # the exporter raises many unrelated types
            raise ExportError(f"torch.onnx.export failed: {exc}") from exc
    onnx_bytes = _single_file_model_bytes(program)
    session = GraspSession(onnx_bytes, SessionConfig(warmup_runs=0))
    inputs, outputs = _specs_from_session(session)
    names_in, names_out = tuple(s.name for s in inputs), tuple(s.name for s in outputs)
    if names_in != expected_inputs or names_out != OUTPUT_NAMES:
        raise ExportError(
            f"exported graph has inputs {[s.name for s in inputs]} and outputs "
            f"{[s.name for s in outputs]}; expected {list(expected_inputs)} -> "
            f"{list(OUTPUT_NAMES)}"
        )
    return ExportedGraph(onnx_bytes, EXPORT_OPSET, optimize, inputs, outputs)


# --------------------------------------------------------------------------- parity


def check_parity(
    model: torch.nn.Module,
    onnx_bytes: bytes,
    scenes: Sequence[ParityScene],
    *,
    source: str,
    tolerance: float = PARITY_TOLERANCE,
) -> ParityReport:
    """Run torch and onnxruntime on every scene; raise ``ParityError`` on any mismatch.

    Fails when any output is non-finite, any point or sample score differs by more
    than ``tolerance``, or the sampled points differ (in position or order; copies of
    a repeated input point count as the same point). The torch reference breaks ties
    as ONNX TopK does (``lowest_index_ties``).
    """
    if not scenes:
        raise ParityError("no parity scenes")
    session = GraspSession(onnx_bytes, SessionConfig(warmup_runs=0))
    model.eval()
    with_context = takes_context(model)
    worst_point = worst_sample = 0.0
    failures: list[str] = []
    for scene in scenes:
        if with_context and scene.context is None:
            raise ParityError(f"{scene.label}: the network takes object context; the parity "
                              "scene has none")
        context = scene.context if with_context else None
        inputs = [torch.from_numpy(scene.points_m)[None], torch.from_numpy(scene.normals)[None]]
        if context is not None:
            inputs.append(torch.from_numpy(np.asarray(context, np.float32))[None])
        # The reference breaks neighbour and score ties as ONNX's TopK does.
        with torch.no_grad(), lowest_index_ties():
            ref = model(*inputs)
        ref_points, ref_idx, ref_samples = (t[0].cpu().numpy() for t in ref)
        got = session.run(scene.points_m, scene.normals, context)
        for label, array in (("torch", ref_points), ("torch", ref_samples),
                             ("onnxruntime", got.point_scores), ("onnxruntime", got.sample_scores)):
            if not np.all(np.isfinite(array)):
                failures.append(f"{scene.label}: {label} produced non-finite scores")
        if failures:
            continue
        d_point = float(np.max(np.abs(ref_points - got.point_scores)))
        d_sample = float(np.max(np.abs(ref_samples - got.sample_scores)))
        worst_point, worst_sample = max(worst_point, d_point), max(worst_sample, d_sample)
        if d_point > tolerance or d_sample > tolerance:
            failures.append(
                f"{scene.label}: score difference {max(d_point, d_sample):.3g} > {tolerance:g}"
            )
        # The same selected POINTS: where the input repeats a point (cyclic padding of a
        # small cloud) its copies score alike up to rounding, and either copy is it.
        if ref_idx.shape != got.sample_indices.shape:
            failures.append(f"{scene.label}: sampled index shapes differ")
            continue
        same = np.all(scene.points_m[ref_idx.astype(np.int64)]
                      == scene.points_m[got.sample_indices], axis=-1)
        if not same.all():
            failures.append(f"{scene.label}: {int(np.sum(~same))} of {ref_idx.size} sampled "
                            "points differ")
    if failures:
        raise ParityError("onnxruntime does not match torch: " + "; ".join(failures))
    return ParityReport(
        scenes=len(scenes), source=source, max_abs_point_score_diff=worst_point,
        max_abs_sample_score_diff=worst_sample, sample_indices_equal=True, tolerance=tolerance,
    )


def export_with_parity(
    model: torch.nn.Module, num_points: int, scenes: Sequence[ParityScene], *, source: str
) -> tuple[ExportedGraph, ParityReport]:
    """Export with the ONNX optimiser; if that graph fails parity, without it; then both
    again with ``exact_distances`` (float32 rounding of the ``bmm`` distance matrix can
    swap two near-equal neighbours in one runtime and not the other).

    Raises ``ParityError`` (naming every attempt) when no graph matches torch.
    """
    errors: list[str] = []
    for exact in (False, True):
        for optimize in (True, False):
            mode = exact_distances() if exact else contextlib.nullcontext()
            with mode:
                graph = export_graph(model, num_points, optimize=optimize)
                try:
                    report = check_parity(model, graph.onnx_bytes, scenes, source=source)
                except ParityError as exc:
                    logger.warning("export with optimize=%s, exact distances %s failed "
                                   "parity: %s", optimize, exact, exc)
                    errors.append(f"optimize={optimize} exact={exact}: {exc}")
                    continue
            return replace(graph, exact_distances=exact), report
    raise ParityError(" | ".join(errors))


# --------------------------------------------------------------------------- scenes


def _sample_box_faces(rng: np.random.Generator, center: np.ndarray, half: np.ndarray,
                      count: int) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the top and four side faces of an axis-aligned box."""
    faces = []  # (axis, sign)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            if axis == 2 and sign < 0:
                continue  # the bottom face rests on the table
            faces.append((axis, sign))
    areas = np.array([np.prod(np.delete(2 * half, axis)) for axis, _ in faces])
    choice = rng.choice(len(faces), size=count, p=areas / areas.sum())
    local = rng.uniform(-1.0, 1.0, (count, 3)) * half
    normals = np.zeros((count, 3))
    for k, (axis, sign) in enumerate(faces):
        rows = choice == k
        local[rows, axis] = sign * half[axis]
        normals[rows, axis] = sign
    return center + local, normals


def _sample_ball_cap(rng: np.random.Generator, center: np.ndarray, radius: float,
                     count: int) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the part of a sphere above the table plane."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions[:, 2] = np.abs(directions[:, 2])
    return center + radius * directions, directions


def synthetic_scene(rng: np.random.Generator, num_points: int, label: str) -> ParityScene:
    """A table-top clutter cloud in FPS order: boxes and balls on a plane at z = 0.

    Noise on the points (not on the normals) keeps FPS and the network away from the
    exact ties a perfect grid would create.
    """
    parts_p, parts_n, parts_c = [], [], []
    table_count = _SYNTH_POINTS_PER_SCENE // 2
    table = np.column_stack([
        rng.uniform(-_TABLE_HALF_EXTENT_M, _TABLE_HALF_EXTENT_M, (table_count, 2)),
        np.zeros(table_count),
    ])
    parts_p.append(table)
    parts_n.append(np.tile([0.0, 0.0, 1.0], (table_count, 1)))
    parts_c.append(np.zeros((table_count, CONTEXT_CHANNELS)))
    num_objects = int(rng.integers(1, _SYNTH_MAX_OBJECTS + 1))
    per_object = (_SYNTH_POINTS_PER_SCENE - table_count) // num_objects
    for _ in range(num_objects):
        xy = rng.uniform(-0.6, 0.6, 2) * _TABLE_HALF_EXTENT_M
        if rng.random() < 0.5:
            half = rng.uniform(*_SYNTH_BOX_HALF_M, 3)
            centre = np.array([xy[0], xy[1], half[2]])
            p, n = _sample_box_faces(rng, centre, half, per_object)
            size = np.array([*sorted(2 * half[:2], reverse=True), 2 * half[2]])
        else:
            radius = float(rng.uniform(*_SYNTH_BALL_RADIUS_M))
            centre = np.array([xy[0], xy[1], radius])
            p, n = _sample_ball_cap(rng, centre, radius, per_object)
            size = np.array([2 * radius, 2 * radius, 2 * radius])
        parts_p.append(p)
        parts_n.append(n)
        # The object context from the shape's truth (layout of service.scene.context).
        parts_c.append(np.column_stack([centre - p, p[:, 2], np.tile(size, (len(p), 1)),
                                        np.ones(len(p))]))
    points = np.concatenate(parts_p) + rng.normal(0.0, _SYNTH_NOISE_M, (sum(map(len, parts_p)), 3))
    normals = np.concatenate(parts_n)
    context = np.concatenate(parts_c)
    order = fps_with_padding(points, num_points, rng)
    return ParityScene(points[order].astype(np.float32), normals[order].astype(np.float32), label,
                       context[order].astype(np.float32))


def synthetic_scenes(num_points: int, count: int = DEFAULT_PARITY_SCENES,
                     seed: int = PARITY_SEED) -> list[ParityScene]:
    """``count`` reproducible synthetic parity scenes of ``num_points`` points each."""
    rng = np.random.default_rng(seed)
    return [synthetic_scene(rng, num_points, f"synthetic-{i}") for i in range(count)]


def scenes_from_records(records: Iterable[Any], num_points: int, count: int = DEFAULT_PARITY_SCENES,
                        seed: int = PARITY_SEED) -> list[ParityScene]:
    """Parity scenes from dataset records (``points_base_m``, ``normals_base`` attributes).

    Each record's cloud is put in FPS order with the shared sampler, as training does;
    records with no points are skipped.
    """
    rng = np.random.default_rng(seed)
    scenes: list[ParityScene] = []
    for index, record in enumerate(records):
        if len(scenes) >= count:
            break
        points = np.asarray(record.points_base_m, dtype=np.float32)
        normals = np.asarray(record.normals_base, dtype=np.float32)
        if points.shape[0] == 0:
            continue
        # Dataset records already hold the network input in FPS order; keep it as is.
        order = (np.arange(num_points) if points.shape[0] == num_points
                 else fps_with_padding(points, num_points, rng))
        label = str(getattr(record, "scene_id", f"record-{index}"))
        context = getattr(record, "context", None)
        if context is not None:
            context = np.asarray(context, dtype=np.float32)[order]
        scenes.append(ParityScene(points[order], normals[order], label, context))
    return scenes


# --------------------------------------------------------------------------- bundle


def _default_version(created: datetime, onnx_sha256: str) -> str:
    return f"{created:%Y.%m.%d}-{onnx_sha256[:8]}"


def build_manifest(graph: ExportedGraph, parity: ParityReport, info: ExportInputs,
                   created: datetime | None = None) -> Manifest:
    """The manifest describing ``graph`` and how it was trained."""
    created = created or datetime.now(UTC)
    digest = sha256_bytes(graph.onnx_bytes)
    samples_shape = graph.outputs[OUTPUT_NAMES.index("sample_indices")].shape
    num_samples = samples_shape[-1]
    if not isinstance(num_samples, int):
        raise ExportError(f"sample count must be static, graph says {samples_shape}")
    return Manifest(
        name=info.name,
        version=info.version or _default_version(created, digest),
        created=created.isoformat(timespec="seconds"),
        sha256=digest,
        inputs=list(graph.inputs),
        outputs=list(graph.outputs),
        num_points=info.num_points,
        num_samples=num_samples,
        preprocess=info.preprocess,
        cup_radius_m=info.cup_radius_m,
        positive_threshold=info.positive_threshold,
        label_quality_threshold=info.label_quality_threshold,
        training_config=info.training_config,
        training_config_sha256=canonical_json_sha256(info.training_config),
        dataset_card_sha256=info.dataset_card_sha256,
        metrics=info.metrics,
        metrics_source=info.metrics_source,
        baseline_metrics=info.baseline_metrics,
        opset=graph.opset,
        onnxruntime_version=ort.__version__,
        torch_version=torch.__version__,
        parity=parity,
        exporter={"dynamo": True, "optimized": graph.optimized, "single_file": True,
                  "candidates": info.candidates, "exact_distances": graph.exact_distances},
        training=info.training,
        context=(context_description() if any(s.name == INPUT_CONTEXT for s in graph.inputs)
                 else None),
    )


def takes_context(model: torch.nn.Module) -> bool:
    """Whether ``model`` (a ``GraspNet``) takes the object-context input."""
    return bool(getattr(model, "uses_context", False))


def context_description() -> dict[str, Any]:
    """The manifest's ``context`` entry: which object-context features the graph takes."""
    from service.scene.context import CONTEXT_CHANNELS as CHANNELS
    from service.scene.context import CONTEXT_NAMES, CONTEXT_VERSION

    return {"version": CONTEXT_VERSION, "channels": CHANNELS, "names": list(CONTEXT_NAMES),
            "source": "service.scene.context.object_context"}


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _baseline_value(manifest: Manifest, key: str) -> str:
    """The analytic policy's value of metric ``key`` (``split[.head].metric``), or '-'."""
    baseline = manifest.baseline_metrics
    parts = key.split(".")
    for candidate in (key, f"{parts[0]}.{parts[-1]}"):
        if candidate in baseline:
            return _fmt(baseline[candidate])
    return "-"


def render_model_card(manifest: Manifest, dataset_description: str) -> str:
    """A human-readable ``MODEL_CARD.md`` for ``manifest``."""
    best_scored = manifest.exporter.get("candidates") == "classifier"
    lines = [
        f"# Model card: {manifest.name} {manifest.version}",
        "",
        f"- sha256 of `{manifest.file}`: `{manifest.sha256}`",
        f"- exported: {manifest.created} (torch {manifest.torch_version}, ONNX opset "
        f"{manifest.opset}, onnxruntime {manifest.onnxruntime_version})",
        f"- input: {manifest.num_points} points with normals"
        + (", and each point's object context (offset to its object's estimated centre of "
           "mass, height above the support, object size, on-object flag)"
           if manifest.takes_context else "")
        + ", base frame, farthest-point order",
        f"- output: a score in [0, 1] per point and {manifest.num_samples} candidates ("
        + ("the best-scored points" if best_scored else "the sampler's picks") + ")",
        "",
        "## Intended use",
        "",
        "Ranking suction grasp contacts on rigid objects seen by a depth camera looking at "
        "a table or bin, for a single suction cup of radius "
        f"{manifest.cup_radius_m * 100:.1f} cm. A score is the network's estimate of the "
        "probability that a suction at that point, approached along the estimated surface "
        f"normal, seals and holds; points scoring at least {manifest.positive_threshold:g} "
        "are the network's positives. The service feeds the network with the preprocessing "
        "below, read from `manifest.json`.",
        "",
        "## Data",
        "",
        dataset_description,
        "",
        f"- dataset card sha256: `{manifest.dataset_card_sha256 or 'none'}`",
        f"- training config sha256: `{manifest.training_config_sha256}`",
        "",
        "## Training",
        "",
    ]
    if manifest.training:
        wall_s = manifest.training.get("wall_time_s")
        if isinstance(wall_s, int | float):
            lines.append(f"- training time: {wall_s / 60.0:.1f} min on this project's 2-core "
                         "CPU machine (the trainer's `wall_time_s`)")
        start = manifest.training_config.get("init_from")
        if start:
            frozen = manifest.training_config.get("freeze") or []
            lines.append(f"- started from the weights of `{start}` (that run's own training "
                         "time is not counted above)"
                         + (f"; frozen: {', '.join(frozen)}" if frozen else ""))
        lines += [f"- {key}: {_fmt(value)}" for key, value in sorted(manifest.training.items())]
    else:
        lines.append("- no training facts were recorded in the checkpoint")
    lines += ["", "## Held-out metrics", ""]
    if manifest.metrics and manifest.metrics_source:
        served = ("the classifier's best-scored points (the `classifier` rows; this graph "
                  "leaves the trained sampler out)"
                  if best_scored
                  else "the sampler's picks (the `sampler` rows); `classifier` rows rank "
                  "every point by its own score")
        lines += [f"From {manifest.metrics_source}. The service answers with {served}; the "
                  "analytic policy is the service's geometric scorer on the same scenes.", ""]
    if manifest.metrics:
        lines += ["| metric | this model | analytic policy |", "|---|---|---|"]
        lines += [f"| {key} | {_fmt(value)} | {_baseline_value(manifest, key)} |"
                  for key, value in sorted(manifest.metrics.items())]
    else:
        lines.append("No evaluation was run before export; this model has no measured metrics.")
    lines += [
        "",
        "## Export parity",
        "",
        f"onnxruntime against torch on {manifest.parity.scenes} scenes ({manifest.parity.source}): "
        f"largest point-score difference {manifest.parity.max_abs_point_score_diff:.2e}, "
        f"sample-score difference {manifest.parity.max_abs_sample_score_diff:.2e} "
        f"(tolerance {manifest.parity.tolerance:g}); sampled points identical.",
        "",
        "## Preprocessing",
        "",
        "```json",
        json.dumps(manifest.preprocess, indent=2, sort_keys=True),
        "```",
        "",
        "## Limits",
        "",
        "- Trained on synthetic, rendered scenes only; real sensors add noise, holes and "
        "reflections the training data may not cover, so check it on your own camera first.",
        "- The score judges a single suction cup of the radius above; other cups need "
        "another model or the analytic policy.",
        "- Transparent, very dark or specular objects give no depth and cannot be grasped "
        "where the camera sees nothing.",
        "- Scores are not calibrated probabilities beyond what the held-out metrics show.",
        "- The scene model the service runs around the network fails in known ways (a "
        "container whose floor the sensor does not read, depth registered into a larger "
        "image): `docs/SCENE.md`, \"Where it is known to fail\".",
        "",
    ]
    return "\n".join(lines)


def write_bundle(out_dir: Path, graph: ExportedGraph, manifest: Manifest, card: str) -> Path:
    """Write ``model.onnx``, ``manifest.json`` and ``MODEL_CARD.md`` into ``out_dir``.

    Each file goes to a temporary name first and is renamed into place, so a crash
    mid-write never leaves a manifest beside a model it does not describe.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, payload in ((MODEL_FILE, graph.onnx_bytes),
                          (MODEL_CARD_FILE, card.encode("utf-8")),
                          (MANIFEST_FILE, manifest.to_json().encode("utf-8"))):
        fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.")
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
        # mkstemp makes the file private; a bundle is read by whatever user serves it.
        os.chmod(tmp, BUNDLE_FILE_MODE)
        os.replace(tmp, out_dir / name)
    written = sha256_file(out_dir / MODEL_FILE)
    if written != manifest.sha256:
        raise ExportError(f"{out_dir / MODEL_FILE} reads back with sha256 {written}")
    return out_dir


def export_model(model: torch.nn.Module, out_dir: str | Path, info: ExportInputs,
                 scenes: Sequence[ParityScene] | None = None,
                 source: str = "synthetic") -> Manifest:
    """Export ``model`` to a verified bundle in ``out_dir`` and return its manifest.

    ``scenes`` default to reproducible synthetic clouds. Nothing is written unless
    parity holds; after writing, the bundle is loaded the way the service loads it.
    """
    if scenes is None:
        scenes, source = synthetic_scenes(info.num_points), "synthetic"
    started = time.perf_counter()
    graph, parity = export_with_parity(model, info.num_points, scenes, source=source)
    manifest = build_manifest(graph, parity, info)
    card = render_model_card(manifest, info.dataset_description)
    out = write_bundle(Path(out_dir), graph, manifest, card)
    load_bundle(out, SessionConfig(warmup_runs=1))
    logger.info(
        "exported %s %s to %s in %.1f s (parity %.2e over %d %s scenes, optimize=%s)",
        manifest.name, manifest.version, out, time.perf_counter() - started,
        parity.max_abs_point_score_diff, parity.scenes, source, graph.optimized,
    )
    return manifest


#: Name of the analytic policy's row in an evaluation JSON.
ANALYTIC_ROW = "analytic"


def evaluation_metrics(evaluation: dict[str, Any], model_name: str
                       ) -> tuple[dict[str, float], dict[str, float]]:
    """``(this model's metrics, the analytic policy's)`` from ``model_export.evaluate``'s JSON.

    Its ``rows`` map a row name to metrics: the run's rows are ``<name>`` or
    ``<name>/<head>`` (classifier, sampler, single_point, ...), the baseline's
    ``analytic``. Keys come back as ``<split>.<head>.<metric>`` (``<split>.<metric>`` for
    a row named just ``<name>``). When no row carries the run's name, every row but the
    baseline's is taken. A JSON without rows is flattened whole.
    """
    rows = evaluation.get("rows")
    split = str(evaluation.get("split", "eval"))
    if not isinstance(rows, dict) or not rows:
        return numeric_metrics(evaluation), {}
    own = {name: row for name, row in rows.items() if isinstance(row, dict)
           and (name == model_name or name.startswith(f"{model_name}/"))}
    if not own:
        own = {name: row for name, row in rows.items()
               if isinstance(row, dict) and name != ANALYTIC_ROW}
    metrics: dict[str, float] = {}
    for name, row in own.items():
        head = name.split("/", 1)[1] if "/" in name else ""
        metrics.update(numeric_metrics(row, f"{split}.{head}." if head else f"{split}."))
    baseline = rows.get(ANALYTIC_ROW)
    baseline_metrics = numeric_metrics(baseline, f"{split}.") if isinstance(baseline, dict) \
        else {}
    return metrics, baseline_metrics


def numeric_metrics(evaluation: Any, prefix: str = "") -> dict[str, float]:
    """Flatten the numbers of an evaluation JSON into ``{"a.b": value}`` (finite floats only)."""
    out: dict[str, float] = {}
    if isinstance(evaluation, dict):
        for key, value in evaluation.items():
            out.update(numeric_metrics(value, f"{prefix}{key}."))
    elif isinstance(evaluation, bool):
        pass
    elif isinstance(evaluation, int | float) and math.isfinite(float(evaluation)):
        out[prefix.rstrip(".")] = float(evaluation)
    return out


# --------------------------------------------------------------------------- checkpoints

#: Keys of a checkpoint dict that may hold the network's weights, most specific first.
_STATE_KEYS = ("net", "model", "model_state", "state_dict")
#: Prefix of the exported network's weights inside a ``GraspTrainModule`` state dict.
_TRAIN_MODULE_PREFIX = "net."
#: Evaluation JSON files looked for beside a checkpoint, in order.
EVALUATION_FILES = ("evaluation.json", "eval.json", "metrics.json")
#: The dataset card of a data root (``model_export.dataset.card.CARD_FILE``).
DATASET_CARD_FILE = "dataset.json"


#: State-dict prefix of the sampler's weights in ``GraspNet``.
SAMPLER_PREFIX = "sampler."
#: Where an exported graph's M candidates come from: the trained sampler's picks, or the
#: M best classifier scores with the sampler left out.
CANDIDATE_SOURCES = ("sampler", "classifier")


def _network_state(checkpoint: dict[str, Any]) -> dict[str, torch.Tensor]:
    for key in _STATE_KEYS:
        state = checkpoint.get(key)
        if isinstance(state, dict) and state:
            break
    else:
        raise ExportError(f"checkpoint holds no weights under any of {list(_STATE_KEYS)}")
    if any(k.startswith(_TRAIN_MODULE_PREFIX) for k in state):
        state = {k[len(_TRAIN_MODULE_PREFIX):]: v for k, v in state.items()
                 if k.startswith(_TRAIN_MODULE_PREFIX)}
    return state


def _first_existing(directory: Path, names: Sequence[str]) -> Path | None:
    for name in names:
        if (directory / name).is_file():
            return directory / name
    return None


def network_config(cfg: Any, candidates: str) -> Any:
    """The config of the network a bundle exports from run config ``cfg``: the run's own,
    or for ``candidates="classifier"`` the same without its sampler (the graph's M
    candidates are then the M best-scored points)."""
    if candidates == "classifier":
        return cfg.model_copy(update={
            "sampler": "none",
            "loss": cfg.loss.model_copy(update={"top_m": cfg.num_samples}),
        })
    if candidates == "sampler":
        return cfg
    raise ExportError(f"candidates must be one of {CANDIDATE_SOURCES}, got {candidates!r}")


def load_checkpoint_network(checkpoint_path: Path, candidates: str = "sampler"
                            ) -> tuple[torch.nn.Module, Any, dict[str, Any]]:
    """``(GraspNet in eval mode, TrainConfig, raw checkpoint dict)`` from a training checkpoint.

    The checkpoint must carry its config (``config``: ``TrainConfig.to_dict()``) so the
    network is rebuilt exactly as trained; weights must load with no missing or
    unexpected keys. ``candidates="classifier"`` rebuilds it without its sampler: the
    graph's M candidates (M of the trained sampler) are then the M best-scored points,
    and the sampler's weights are left out.
    """
    from model_export.config import TrainConfig
    from model_export.nets.grasp_net import GraspNet

    try:
        checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch.load raises OSError, RuntimeError, UnpicklingError, ...
        raise ExportError(f"cannot read checkpoint {checkpoint_path}: {exc}") from exc
    if not isinstance(checkpoint, dict) or "config" not in checkpoint:
        raise ExportError(f"{checkpoint_path} is not a training checkpoint with a saved config")
    config = checkpoint["config"]
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_dict(config)
    state = _network_state(checkpoint)
    net_cfg = network_config(cfg, candidates)
    if candidates == "classifier":
        state = {k: v for k, v in state.items() if not k.startswith(SAMPLER_PREFIX)}
    net = GraspNet.from_config(net_cfg)
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ExportError(
            f"checkpoint weights do not fit the config's network: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    return net.eval(), cfg, checkpoint


def _training_facts(checkpoint: dict[str, Any]) -> dict[str, Any]:
    facts: dict[str, Any] = {}
    for key in ("step", "wall_time_s", "scenes_seen", "best_value"):
        value = checkpoint.get(key)
        if isinstance(value, int | float | str) and not isinstance(value, bool):
            facts[key] = value
    return facts


def _describe_dataset(card: dict[str, Any] | None, data_root: Path | None, split: str) -> str:
    """The model card's "Data" section from the dataset card."""
    if card is None:
        where = f"`{data_root.name}`" if data_root is not None else "an unrecorded dataset"
        return (f"Scenes from {where}; no dataset card was found, so the data is not described "
                "here. Parity ran on " + ("that dataset." if data_root else "synthetic clouds."))
    lines = [
        f"{card.get('name', 'synthetic scenes')} (generator {card.get('generator_version', '?')}, "
        f"seed {card.get('seed', '?')}, split seed {card.get('split_seed', '?')}): scenes "
        "rendered and labelled by this project's data engine (procedural and mesh objects on "
        "tables and in bins, ray-cast depth with a sensor noise model, analytic suction labels "
        "from the service's seal/wrench/collision scorer on the true meshes).",
        "",
        f"- {card.get('num_points', '?')} points per scene; cup radius "
        f"{card.get('cup_radius_m', '?')} m; label positive when quality >= "
        f"{card.get('positive_threshold', '?')}",
        f"- held-out object families (val/test only): "
        f"{', '.join(card.get('held_out_families', [])) or 'none'}; splits are by object",
    ]
    for name, info in sorted((card.get("splits") or {}).items()):
        kinds = ", ".join(f"{k} {v}" for k, v in sorted((info.get("scene_kinds") or {}).items()))
        positives = info.get("positive_fraction")
        share = f", {positives:.1%} positive points" if isinstance(positives, float) else ""
        lines.append(f"- {name}: {info.get('num_scenes', '?')} scenes ({kinds}){share}")
    lines.append(f"- parity scenes: split `{split}`")
    return "\n".join(lines)


def export_checkpoint(
    checkpoint_path: str | Path,
    out_dir: str | Path,
    *,
    data_root: str | Path | None = None,
    split: str = "val",
    name: str = DEFAULT_MODEL_NAME,
    version: str | None = None,
    evaluation_path: str | Path | None = None,
    parity_scenes: int = DEFAULT_PARITY_SCENES,
    candidates: str = "sampler",
) -> Manifest:
    """Export a training checkpoint to a verified bundle (``suction-grasp export``).

    Preprocessing parameters, cup radius and label threshold are taken from the
    checkpoint when it records them, else from the dataset card, else the service
    defaults (``PreprocessParams`` with the network's point count); the manifest then
    says which. Held-out parity scenes come from ``data_root``/``split`` when given.
    """
    from service.geometry.preprocess import PreprocessParams
    from service.types import DEFAULT_CUP_RADIUS_M

    checkpoint_path = Path(checkpoint_path)
    net, cfg, checkpoint = load_checkpoint_network(checkpoint_path, candidates)
    num_points = cfg.backbone.num_points

    card: dict[str, Any] | None = None
    card_sha: str | None = None
    scenes: list[ParityScene] | None = None
    source = "synthetic"
    root = Path(data_root) if data_root is not None else None
    if root is None and (Path(cfg.data.root) / DATASET_CARD_FILE).is_file():
        root = Path(cfg.data.root)  # the run's own data, relative to the working directory
    if root is not None:
        card_path = root / DATASET_CARD_FILE
        if card_path.is_file():
            card_sha = sha256_file(card_path)
            card = json.loads(card_path.read_text(encoding="utf-8"))
    if data_root is not None:
        from model_export.dataset import ShardDataset

        scenes = scenes_from_records(ShardDataset(root, split), num_points, parity_scenes)
        source = f"dataset:{split}"
        if not scenes:
            raise ExportError(f"no scenes in split {split!r} under {root}")
        if len(scenes) < parity_scenes:
            # A small split still gets the full count: synthetic clouds make up the rest.
            scenes += synthetic_scenes(num_points, parity_scenes - len(scenes))
            source += "+synthetic"

    def recorded(key: str) -> Any:
        if key in checkpoint:
            return checkpoint[key]
        return card.get(key) if card else None

    preprocess = recorded("preprocess")
    if preprocess is None:
        logger.warning("neither checkpoint nor dataset card records preprocessing; "
                       "using the service defaults with %d points", num_points)
        preprocess = PreprocessParams(num_points=num_points).to_dict()
    preprocess = PreprocessParams.from_dict(dict(preprocess)).to_dict()
    preprocess["num_points"] = num_points

    evaluation_file = Path(evaluation_path) if evaluation_path else _first_existing(
        checkpoint_path.parent, EVALUATION_FILES)
    metrics: dict[str, float] = {}
    baseline: dict[str, float] = {}
    metrics_source: str | None = None
    if evaluation_file is not None:
        evaluation = json.loads(evaluation_file.read_text(encoding="utf-8"))
        metrics, baseline = evaluation_metrics(evaluation, cfg.name)
        metrics_source = (f"`{evaluation_file.name}` (model_export.evaluate, split "
                          f"`{evaluation.get('split', '?')}`)")
    elif isinstance(checkpoint.get("metrics"), dict):
        metrics = numeric_metrics(checkpoint["metrics"], "val.")
        metrics_source = (f"the checkpoint's last validation pass (split `{cfg.data.val_split}`, "
                          f"step {checkpoint.get('step', '?')}); no evaluation file was found")
    label_threshold = (card or {}).get("positive_threshold", checkpoint.get("quality_threshold"))

    info = ExportInputs(
        num_points=num_points,
        preprocess=preprocess,
        cup_radius_m=float(recorded("cup_radius_m") or DEFAULT_CUP_RADIUS_M),
        positive_threshold=float(cfg.classifier.decision_threshold),
        label_quality_threshold=float(label_threshold) if label_threshold is not None else None,
        training_config=cfg.to_dict(),
        name=name,
        version=version,
        metrics=metrics,
        metrics_source=metrics_source,
        baseline_metrics=baseline,
        dataset_card_sha256=card_sha,
        dataset_description=_describe_dataset(card, root, split),
        training={**_training_facts(checkpoint), "checkpoint": checkpoint_path.name},
        candidates=candidates,
    )
    if scenes is None:
        scenes = synthetic_scenes(num_points, parity_scenes)
    return export_model(net, out_dir, info, scenes, source)
