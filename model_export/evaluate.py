"""Evaluation of trained checkpoints with the thesis's metrics (METHOD.md §6), side by
side with the service's analytic policy on the same scenes.

Rows (one per method):
* ``<name>/classifier``: the per-point classifier alone, points ranked by score, its
  top-M (M of the run) as the "sampled" set;
* ``<name>/sampler``: the learned sampler's picks, ranked by the classifier's score;
* ``<name>/sampler-unique`` or ``<name>/sampler-argmax``: a selection sampler's matrix
  decoded the other way: greedily to M distinct points (``selection.unique_at_inference``)
  when the run uses the thesis's independent argmax, and vice versa;
* ``<name>/sampler@U``: the same picks cut to their first U distinct points, U the
  smallest mean unique count of all samplers evaluated together (the thesis's fair
  comparison at an equal number of unique points);
* ``analytic``: the service's analytic policy on the scene's depth image: its ranked
  candidates for the ranking metrics, and its seal-and-wrench quality at every point,
  thresholded like the labels, for the classification metrics and the PR curve (how much
  of the true-geometry label the observed cloud gives a hand-written scorer);
* ``<name>/single_point``: the single-point scorer on fixed balanced candidates.

The analytic policy runs on the same input cloud as the networks (the scene's points,
estimated normals and full depth image, as the service's preprocessing gives them), so
its picks are rows of that cloud and carry their true-geometry labels.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export import metrics as mx
from model_export.config import TrainConfig
from model_export.nets.grasp_net import GraspTrainModule
from model_export.nets.samplers import SelectionSampler, unique_argmax
from model_export.train_data import (
    SceneSource,
    batch_context,
    collate,
    draw_candidates,
    positive_threshold,
)

logger = logging.getLogger(__name__)

#: Scenes per forward pass during evaluation.
EVAL_BATCH = 4
#: Pick success is reported after this many attempts too (the service's fallback).
FALLBACK_ATTEMPTS = 3
#: Top-k distance is reported for these k.
TOP_K = (1, 5)
#: Seed of the single-point candidates drawn for evaluation.
SINGLE_POINT_EVAL_SEED = 12345


@dataclass
class MethodAccumulator:
    """Per-scene metric values of one method, reduced by ``summary``."""

    counts: mx.ClassificationCounts = field(default_factory=mx.ClassificationCounts)
    per_scene: dict[str, list[float]] = field(default_factory=dict)

    def add(self, **values: float) -> None:
        for key, value in values.items():
            self.per_scene.setdefault(key, []).append(float(value))

    def add_counts(self, predicted: np.ndarray, actual: np.ndarray) -> None:
        """Add one scene's per-point predictions to the confusion counts."""
        self.counts = self.counts + mx.ClassificationCounts.from_predictions(predicted, actual)

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.counts.total:
            out.update(self.counts.as_dict())
        for key, values in self.per_scene.items():
            out[key] = mx.nanmean(values)
        out["scenes"] = float(max((len(v) for v in self.per_scene.values()), default=0))
        return out


def load_module(checkpoint_path: str | Path) -> tuple[GraspTrainModule, TrainConfig, dict]:
    """The trained module (eval mode), its config and the raw checkpoint dict."""
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    cfg = TrainConfig.from_dict(checkpoint["config"])
    module = GraspTrainModule(cfg)
    module.load_state_dict(checkpoint["model"])
    return module.eval(), cfg, checkpoint


def _ranking_metrics(acc: MethodAccumulator, points: np.ndarray, ranked: np.ndarray,
                     quality: np.ndarray, labels: np.ndarray) -> None:
    if not labels.any():
        return
    values = {f"top{k}_distance_m": mx.top_k_distance(points, ranked, quality, k) for k in TOP_K}
    values["pick_success_top1"] = mx.pick_success(ranked, labels, 1)
    values[f"pick_success_any_of_{FALLBACK_ATTEMPTS}"] = mx.pick_success(ranked, labels,
                                                                        FALLBACK_ATTEMPTS)
    acc.add(**values)


def _sample_metrics(acc: MethodAccumulator, points: np.ndarray, samples: np.ndarray,
                    sample_scores: np.ndarray, quality: np.ndarray, labels: np.ndarray) -> None:
    if not labels.any():
        return
    acc.add(coverage=mx.coverage(points, samples, labels),
            unique=mx.unique_fraction(samples),
            unique_count=float(len(np.unique(samples))),
            mae_m=mx.sample_mae_m(points, samples, labels),
            score_mae=float(np.mean(np.abs(sample_scores - quality[samples]))))


@dataclass
class NetworkResult:
    """Everything evaluated for one checkpoint (or one kind of scene of it)."""

    classifier: MethodAccumulator
    sampler: MethodAccumulator | None
    single_point: MethodAccumulator | None
    #: A selection sampler's matrix decoded the other way (greedy distinct picks when
    #: the run uses independent argmax, and vice versa).
    sampler_alternate: MethodAccumulator | None
    pr_scores: np.ndarray
    pr_labels: np.ndarray
    #: Per scene (points, sampler picks in sampler order, labels), for the fair cut.
    sampler_scenes: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    #: Row suffix of ``sampler_alternate``: "sampler-unique" or "sampler-argmax".
    alternate_name: str = ""
    #: The same figures over the scenes of each kind (the data engine's ``meta["kind"]``:
    #: "single" object or "clutter"); empty where the scenes record no kind.
    by_kind: dict[str, NetworkResult] = field(default_factory=dict)


def scene_kind(scene: Any) -> str | None:
    """The kind of scene the data engine made ("single", "clutter"), or None."""
    kind = (getattr(scene, "meta", None) or {}).get("kind")
    return str(kind) if kind is not None else None


@dataclass
class _Accumulators:
    """The accumulators of one ``NetworkResult``, filled scene by scene."""

    has_sampler: bool
    has_alternate: bool
    has_single: bool
    classifier: MethodAccumulator = field(default_factory=MethodAccumulator)
    sampler: MethodAccumulator = field(default_factory=MethodAccumulator)
    alternate: MethodAccumulator = field(default_factory=MethodAccumulator)
    single: MethodAccumulator = field(default_factory=MethodAccumulator)
    pr_scores: list[np.ndarray] = field(default_factory=list)
    pr_labels: list[np.ndarray] = field(default_factory=list)
    sampler_scenes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=list)

    def result(self, alternate_name: str) -> NetworkResult:
        return NetworkResult(
            self.classifier, self.sampler if self.has_sampler else None,
            self.single if self.has_single else None,
            self.alternate if self.has_alternate else None,
            np.concatenate(self.pr_scores) if self.pr_scores else np.zeros(0, np.float32),
            np.concatenate(self.pr_labels) if self.pr_labels else np.zeros(0, bool),
            self.sampler_scenes, alternate_name)


def _add_scene(acc: _Accumulators, m: int, decision: float, points: np.ndarray,
               quality: np.ndarray, labels: np.ndarray, s: np.ndarray,
               picks: np.ndarray | None, pick_scores: np.ndarray | None,
               alternate_picks: np.ndarray | None,
               single: tuple[np.ndarray, np.ndarray] | None) -> None:
    """One scene's figures into ``acc``: scores ``s`` (N,), the sampler's picks and their
    scores, the other decoding's picks, and the single-point (logits, truth)."""
    acc.pr_scores.append(s)
    acc.pr_labels.append(labels)
    acc.classifier.add_counts(s >= decision, labels)
    ranked = np.argsort(-s, kind="stable")
    _ranking_metrics(acc.classifier, points, ranked, quality, labels)
    _sample_metrics(acc.classifier, points, ranked[:m], s[ranked[:m]], quality, labels)
    if picks is not None and pick_scores is not None:
        acc.sampler.add_counts(pick_scores >= decision, labels[picks])
        _ranking_metrics(acc.sampler, points, mx.rank_by_score(picks, pick_scores), quality,
                         labels)
        _sample_metrics(acc.sampler, points, picks, pick_scores, quality, labels)
        acc.sampler_scenes.append((points, picks, labels))
    if alternate_picks is not None:
        alt = alternate_picks
        acc.alternate.add_counts(s[alt] >= decision, labels[alt])
        _ranking_metrics(acc.alternate, points, mx.rank_by_score(alt, s[alt]), quality, labels)
        _sample_metrics(acc.alternate, points, alt, s[alt], quality, labels)
    if single is not None:
        logits, truth = single
        acc.single.add_counts(logits >= 0.0, truth)
        acc.single.add(candidates=float(len(logits)))


@torch.no_grad()
def evaluate_network(module: GraspTrainModule, cfg: TrainConfig, source: SceneSource,
                     max_scenes: int = 0) -> NetworkResult:
    """Run the exported graph (``module.net``) and the single-point scorer over scenes;
    the figures over all scenes, and over each kind of scene in ``by_kind``."""
    module.eval()
    threshold = positive_threshold(source)
    decision = cfg.classifier.decision_threshold
    count = len(source) if max_scenes <= 0 else min(max_scenes, len(source))
    sampler = module.net.sampler
    # A selection sampler is also scored with the other decoding of its matrix.
    has_alternate = isinstance(sampler, SelectionSampler)
    alternate = ("sampler-argmax" if isinstance(sampler, SelectionSampler)
                 and sampler.unique_at_inference else "sampler-unique")
    fresh = partial(_Accumulators, sampler is not None, has_alternate,
                    module.single_point is not None)
    everything = fresh()
    kinds: dict[str, _Accumulators] = {}
    rng = np.random.default_rng(SINGLE_POINT_EVAL_SEED)
    for start in range(0, count, EVAL_BATCH):
        scenes = [source[i] for i in range(start, min(start + EVAL_BATCH, count))]
        batch = collate(scenes, threshold)
        context = batch_context(batch, cfg)
        scores, samples, sample_scores = (t.numpy() for t in module.net(
            batch.points, batch.normals, context))
        alternate_picks = None
        if isinstance(sampler, SelectionSampler):
            features = module.net.backbone(batch.points, batch.normals, context)
            logits = sampler.logits(features)
            alternate_picks = (logits.argmax(dim=-1) if sampler.unique_at_inference
                               else unique_argmax(logits)).numpy()
        single = None
        if module.single_point is not None:
            cands = np.stack([draw_candidates(lab.numpy(), cfg.single_point.candidates_per_scene,
                                              rng) for lab in batch.labels])
            single = (module.single_point(batch.points, batch.normals,
                                          torch.from_numpy(cands)).numpy(),
                      np.take_along_axis(batch.labels.numpy(), cands, axis=1))
        for b, scene in enumerate(scenes):
            args = (cfg.num_samples, decision, batch.points[b].numpy(),
                    batch.quality[b].numpy(), batch.labels[b].numpy(), scores[b],
                    samples[b] if sampler is not None else None,
                    sample_scores[b] if sampler is not None else None,
                    alternate_picks[b] if alternate_picks is not None else None,
                    (single[0][b], single[1][b]) if single is not None else None)
            _add_scene(everything, *args)
            kind = scene_kind(scene)
            if kind is not None:
                _add_scene(kinds.setdefault(kind, fresh()), *args)
    result = everything.result(alternate)
    result.by_kind = {kind: acc.result(alternate) for kind, acc in sorted(kinds.items())}
    return result


def equal_unique_rows(results: dict[str, NetworkResult]) -> dict[str, dict[str, float]]:
    """Coverage and MAE of every sampler over its first U distinct picks per scene, U the
    smallest mean number of distinct picks among the samplers (at least 1)."""
    samplers = {name: r for name, r in results.items() if r.sampler is not None}
    if len(samplers) < 2:
        return {}
    unique_counts = [r.sampler.summary().get("unique_count", float("nan"))
                     for r in samplers.values()]
    u = max(1, int(np.floor(np.nanmin(unique_counts))))
    rows = {}
    for name, r in samplers.items():
        acc = MethodAccumulator()
        for points, picks, labels in r.sampler_scenes:
            cut = mx.first_unique(picks, u)
            if labels.any():
                acc.add(coverage=mx.coverage(points, cut, labels),
                        mae_m=mx.sample_mae_m(points, cut, labels),
                        unique_count=float(len(cut)))
        rows[f"{name}/sampler@{u}"] = acc.summary()
    return rows


def record_cloud(scene: Any):
    """The network's input points of a scene as a service ``Cloud`` (base frame), with the
    scene's full depth image behind it, so the analytic policy scores exactly the points
    the network scores and each pick has its true label."""
    from service.geometry.camera import CameraIntrinsics
    from service.geometry.preprocess import Cloud

    T = np.asarray(scene.T_base_cam, dtype=np.float64)
    rot, trans = T[:3, :3], T[:3, 3]
    points_base = np.asarray(scene.points_base_m, dtype=np.float32)
    normals_base = np.asarray(scene.normals_base, dtype=np.float32)
    depth_mm = np.asarray(scene.depth_mm)
    valid = depth_mm > 0
    depth_m = np.where(valid, depth_mm.astype(np.float32) / 1000.0, np.nan).astype(np.float32)
    height, width = depth_m.shape
    return Cloud(
        points_cam_m=((points_base - trans) @ rot).astype(np.float32),
        points_base_m=points_base,
        normals_cam=(normals_base @ rot).astype(np.float32),
        normals_base=normals_base,
        pixels_uv=np.asarray(scene.pixels_uv, dtype=np.float32),
        T_base_cam=T,
        frame="base",
        intrinsics=CameraIntrinsics.from_matrix(scene.K, width, height),
        depth_m=depth_m,
        valid_mask=valid,
        num_valid_pixels=int(valid.sum()),
    )


def analytic_point_scores(policy: Any, cloud: Any) -> np.ndarray:
    """The analytic seal-and-wrench quality of every point of ``cloud`` (N,): the
    policy's scorer run on all its eligible points instead of its FPS candidates, and
    -1 where it scores nothing (the support, points without a usable normal)."""
    from dataclasses import replace

    exhaustive = type(policy)(replace(policy.params, num_candidates=len(cloud),
                                      min_quality=-np.inf), policy.preprocess_params)
    cands = exhaustive.candidates(cloud)
    scores = np.full(len(cloud), -1.0, np.float32)
    scores[np.asarray(cands.indices)] = cands.scores
    return scores


@dataclass
class AnalyticResult:
    """The analytic policy's picks, and its quality at every point as a classifier."""

    picks: MethodAccumulator = field(default_factory=MethodAccumulator)
    pr_scores: list[np.ndarray] = field(default_factory=list)
    pr_labels: list[np.ndarray] = field(default_factory=list)
    #: The same over the scenes of each kind (see ``NetworkResult.by_kind``).
    by_kind: dict[str, AnalyticResult] = field(default_factory=dict)

    def curve_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.pr_scores:
            return np.zeros(0, np.float32), np.zeros(0, bool)
        return np.concatenate(self.pr_scores), np.concatenate(self.pr_labels)

    def row(self) -> dict[str, float]:
        row = self.picks.summary()
        precision, recall, ap = mx.precision_recall_curve(*self.curve_inputs())
        row["average_precision"] = ap
        row["best_f1"] = mx.best_f1(precision, recall)
        return row

    def add_scene(self, threshold: float, every: np.ndarray, labels: np.ndarray,
                  ranking: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        """One scene: the quality at every point (N,), the labels, and (points, ranked
        candidates, label quality) when the scene has a positive."""
        self.pr_scores.append(every)
        self.pr_labels.append(labels)
        self.picks.add_counts(every >= threshold, labels)
        if ranking is None:
            return
        points, ranked, quality = ranking
        if len(ranked) == 0:
            self.picks.add(pick_success_top1=0.0,
                           **{f"pick_success_any_of_{FALLBACK_ATTEMPTS}": 0.0})
            return
        _ranking_metrics(self.picks, points, ranked, quality, labels)
        self.picks.add(candidates=float(len(ranked)))


def analytic_baseline(source: SceneSource, max_scenes: int = 0) -> AnalyticResult:
    """The service's analytic policy (``AnalyticPolicy.candidates``) on each scene's
    network input cloud, judged like the networks: its candidates ranked by score for
    the ranking metrics; its quality at every point, against the label's threshold, for
    accuracy / precision / recall / F1 and the precision-recall curve."""
    from service.policies.analytic import AnalyticPolicy

    policy = AnalyticPolicy()
    threshold = positive_threshold(source)
    result = AnalyticResult()
    count = len(source) if max_scenes <= 0 else min(max_scenes, len(source))
    for i in range(count):
        scene = source[i]
        points = np.asarray(scene.points_base_m, dtype=np.float64)
        quality = np.asarray(scene.quality)
        labels = (quality >= threshold) & ~np.asarray(scene.collision, bool)
        cloud = record_cloud(scene)
        every = analytic_point_scores(policy, cloud)
        ranking = None
        if labels.any():
            cands = policy.candidates(cloud)
            ranked = mx.rank_by_score(np.asarray(cands.indices), np.asarray(cands.scores))
            ranking = (points, ranked, quality)
        result.add_scene(threshold, every, labels, ranking)
        kind = scene_kind(scene)
        if kind is not None:
            result.by_kind.setdefault(kind, AnalyticResult()).add_scene(threshold, every,
                                                                        labels, ranking)
    result.by_kind = dict(sorted(result.by_kind.items()))
    return result


def network_rows(name: str, result: NetworkResult) -> dict[str, dict[str, float]]:
    rows = {f"{name}/classifier": result.classifier.summary()}
    precision, recall, ap = mx.precision_recall_curve(result.pr_scores, result.pr_labels)
    rows[f"{name}/classifier"]["average_precision"] = ap
    rows[f"{name}/classifier"]["best_f1"] = mx.best_f1(precision, recall)
    if result.sampler is not None:
        rows[f"{name}/sampler"] = result.sampler.summary()
    if result.sampler_alternate is not None:
        rows[f"{name}/{result.alternate_name}"] = result.sampler_alternate.summary()
    if result.single_point is not None:
        rows[f"{name}/single_point"] = result.single_point.summary()
    return rows


#: Columns of the markdown report, in order, with their display formats.
REPORT_COLUMNS = (
    ("accuracy", "{:.1%}"), ("precision", "{:.1%}"), ("recall", "{:.1%}"), ("f1", "{:.1%}"),
    ("best_f1", "{:.1%}"), ("average_precision", "{:.3f}"),
    ("top1_distance_m", "{:.4f}"), ("top5_distance_m", "{:.4f}"), ("coverage", "{:.1%}"),
    ("unique", "{:.1%}"), ("unique_count", "{:.1f}"), ("mae_m", "{:.4f}"),
    ("pick_success_top1", "{:.1%}"), (f"pick_success_any_of_{FALLBACK_ATTEMPTS}", "{:.1%}"),
    ("scenes", "{:.0f}"),
)


def markdown_table(rows: dict[str, dict[str, float]]) -> str:
    header = "| method | " + " | ".join(c for c, _ in REPORT_COLUMNS) + " |"
    lines = [header, "|---" * (len(REPORT_COLUMNS) + 1) + "|"]
    for name, row in rows.items():
        cells = []
        for column, fmt in REPORT_COLUMNS:
            value = row.get(column)
            cells.append("–" if value is None or not np.isfinite(value) else fmt.format(value))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate_checkpoints(checkpoints: Sequence[str | Path], data_root: str | None, split: str,
                         out_dir: str | Path, max_scenes: int = 0,
                         analytic: bool = True) -> dict[str, Any]:
    """Evaluate checkpoints on one split; write ``evaluation.json``, ``report.md`` and
    plots into ``out_dir`` and each model's own ``evaluation.json`` beside its checkpoint."""
    from model_export.plots import plot_bars, plot_precision_recall
    from model_export.train_data import open_source

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, NetworkResult] = {}
    rows: dict[str, dict[str, float]] = {}
    own: dict[str | Path, dict[str, dict[str, float]]] = {}
    models: dict[str, dict[str, Any]] = {}
    source = None
    for path in checkpoints:
        module, cfg, checkpoint = load_module(path)
        source = open_source(cfg, split, data_root)
        name = _unique_name(cfg.name, results)
        logger.info("evaluating %s (%s, step %s) on %d scenes", name, path,
                    checkpoint.get("step"), len(source))
        result = evaluate_network(module, cfg, source, max_scenes)
        results[name] = result
        models[name] = {"checkpoint": str(path), "step": checkpoint.get("step")}
        own[path] = network_rows(name, result)
        rows.update(own[path])
    rows.update(equal_unique_rows(results))
    has_depth = source is not None and len(source) > 0 and hasattr(source[0], "depth_mm")
    analytic_result = None
    if analytic and has_depth and source is not None:
        analytic_result = analytic_baseline(source, max_scenes)
        rows["analytic"] = analytic_result.row()
    # Each model's rows, with the analytic policy's on the same scenes, beside its
    # checkpoint (where the export finds them for the manifest and model card).
    for path, model_rows in own.items():
        if "analytic" in rows:
            model_rows = {**model_rows, "analytic": rows["analytic"]}
        beside = Path(path).parent / "evaluation.json"
        beside.write_text(json.dumps({"split": split, "checkpoint": Path(path).name,
                                      "rows": model_rows}, indent=2, allow_nan=True) + "\n")
    by_kind = rows_by_kind(results, analytic_result)
    report = {"split": split, "checkpoints": [str(Path(c).name) for c in checkpoints],
              "models": models, "rows": rows, "rows_by_kind": by_kind}
    (out_dir / "evaluation.json").write_text(json.dumps(report, indent=2) + "\n")
    curves = {name: mx.precision_recall_curve(r.pr_scores, r.pr_labels)[:2]
              for name, r in results.items()}
    if analytic_result is not None and analytic_result.curve_inputs()[1].any():
        curves["analytic"] = mx.precision_recall_curve(*analytic_result.curve_inputs())[:2]
    plot_precision_recall(curves, out_dir / "precision_recall.png")
    plot_bars(rows, ("pick_success_top1", f"pick_success_any_of_{FALLBACK_ATTEMPTS}"),
              out_dir / "pick_success.png", "simulated pick success")
    md = [f"# Evaluation on split `{split}`", "",
          "Thesis metrics (METHOD.md §6); distances in metres.", "",
          *[f"- `{name}`: `{m['checkpoint']}` (step {m['step']})" for name, m in models.items()],
          "", markdown_table(rows), ""]
    for kind, kind_rows in by_kind.items():
        md += [f"## Scenes of kind `{kind}`", "", markdown_table(kind_rows), ""]
    md += ["![precision-recall](precision_recall.png)", "",
           "![pick success](pick_success.png)", ""]
    (out_dir / "report.md").write_text("\n".join(md))
    return report


def rows_by_kind(results: dict[str, NetworkResult], analytic: AnalyticResult | None
                 ) -> dict[str, dict[str, dict[str, float]]]:
    """Every model's rows (and the analytic policy's) over the scenes of each kind: the
    thesis's figures are for single objects, the service's cells are mostly clutter."""
    kinds = sorted({k for r in results.values() for k in r.by_kind}
                   | set(analytic.by_kind if analytic is not None else ()))
    out: dict[str, dict[str, dict[str, float]]] = {}
    for kind in kinds:
        rows: dict[str, dict[str, float]] = {}
        for name, result in results.items():
            if kind in result.by_kind:
                rows.update(network_rows(name, result.by_kind[kind]))
        if analytic is not None and kind in analytic.by_kind:
            rows["analytic"] = analytic.by_kind[kind].row()
        out[kind] = rows
    return out


def _unique_name(name: str, taken: dict[str, Any]) -> str:
    candidate, k = name, 2
    while candidate in taken:
        candidate, k = f"{name}-{k}", k + 1
    return candidate
