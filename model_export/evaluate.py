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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export import metrics as mx
from model_export.config import TrainConfig
from model_export.nets.grasp_net import GraspTrainModule
from model_export.nets.samplers import SelectionSampler, unique_argmax
from model_export.train_data import SceneSource, collate, draw_candidates, positive_threshold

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
    """Everything evaluated for one checkpoint."""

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


@torch.no_grad()
def evaluate_network(module: GraspTrainModule, cfg: TrainConfig, source: SceneSource,
                     max_scenes: int = 0) -> NetworkResult:
    """Run the exported graph (``module.net``) and the single-point scorer over scenes."""
    module.eval()
    threshold = positive_threshold(source)
    decision = cfg.classifier.decision_threshold
    count = len(source) if max_scenes <= 0 else min(max_scenes, len(source))
    classifier, sampler_acc = MethodAccumulator(), MethodAccumulator()
    single = MethodAccumulator() if module.single_point is not None else None
    pr_scores, pr_labels, sampler_scenes = [], [], []
    sampler = module.net.sampler
    # A selection sampler is also scored with the other decoding of its matrix.
    greedy = MethodAccumulator() if isinstance(sampler, SelectionSampler) else None
    alternate = ("sampler-argmax" if isinstance(sampler, SelectionSampler)
                 and sampler.unique_at_inference else "sampler-unique")
    rng = np.random.default_rng(SINGLE_POINT_EVAL_SEED)
    for start in range(0, count, EVAL_BATCH):
        scenes = [source[i] for i in range(start, min(start + EVAL_BATCH, count))]
        batch = collate(scenes, threshold)
        scores, samples, sample_scores = (t.numpy() for t in module.net(batch.points,
                                                                        batch.normals))
        greedy_picks = None
        if greedy is not None:
            assert isinstance(sampler, SelectionSampler)
            features = module.net.backbone(batch.points, batch.normals)
            logits = sampler.logits(features)
            greedy_picks = (logits.argmax(dim=-1) if sampler.unique_at_inference
                            else unique_argmax(logits)).numpy()
        for b in range(len(scenes)):
            points = batch.points[b].numpy()
            quality = batch.quality[b].numpy()
            labels = batch.labels[b].numpy()
            s = scores[b]
            pr_scores.append(s)
            pr_labels.append(labels)
            classifier.counts = classifier.counts + mx.ClassificationCounts.from_predictions(
                s >= decision, labels)
            ranked = np.argsort(-s, kind="stable")
            _ranking_metrics(classifier, points, ranked, quality, labels)
            m = cfg.num_samples
            _sample_metrics(classifier, points, ranked[:m], s[ranked[:m]], quality, labels)
            if module.net.sampler is not None:
                picks, pick_scores = samples[b], sample_scores[b]
                sampler_acc.counts = sampler_acc.counts + mx.ClassificationCounts.from_predictions(
                    pick_scores >= decision, labels[picks])
                _ranking_metrics(sampler_acc, points, mx.rank_by_score(picks, pick_scores),
                                 quality, labels)
                _sample_metrics(sampler_acc, points, picks, pick_scores, quality, labels)
                sampler_scenes.append((points, picks, labels))
            if greedy is not None and greedy_picks is not None:
                picks = greedy_picks[b]
                greedy.counts = greedy.counts + mx.ClassificationCounts.from_predictions(
                    s[picks] >= decision, labels[picks])
                _ranking_metrics(greedy, points, mx.rank_by_score(picks, s[picks]), quality,
                                 labels)
                _sample_metrics(greedy, points, picks, s[picks], quality, labels)
        if single is not None:
            cands = np.stack([draw_candidates(lab.numpy(), cfg.single_point.candidates_per_scene,
                                              rng) for lab in batch.labels])
            cands_t = torch.from_numpy(cands)
            logits = module.single_point(batch.points, batch.normals, cands_t).numpy()
            truth = np.take_along_axis(batch.labels.numpy(), cands, axis=1)
            single.counts = single.counts + mx.ClassificationCounts.from_predictions(
                logits >= 0.0, truth)
            for _ in range(len(scenes)):
                single.add(candidates=float(cands.shape[1]))
    return NetworkResult(classifier, sampler_acc if module.net.sampler is not None else None,
                         single, greedy, np.concatenate(pr_scores), np.concatenate(pr_labels),
                         sampler_scenes, alternate)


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

    picks: MethodAccumulator
    pr_scores: np.ndarray
    pr_labels: np.ndarray

    def row(self) -> dict[str, float]:
        row = self.picks.summary()
        precision, recall, ap = mx.precision_recall_curve(self.pr_scores, self.pr_labels)
        row["average_precision"] = ap
        row["best_f1"] = mx.best_f1(precision, recall)
        return row


def analytic_baseline(source: SceneSource, max_scenes: int = 0) -> AnalyticResult:
    """The service's analytic policy (``AnalyticPolicy.candidates``) on each scene's
    network input cloud, judged like the networks: its candidates ranked by score for
    the ranking metrics; its quality at every point, against the label's threshold, for
    accuracy / precision / recall / F1 and the precision-recall curve."""
    from service.policies.analytic import AnalyticPolicy

    policy = AnalyticPolicy()
    threshold = positive_threshold(source)
    acc = MethodAccumulator()
    pr_scores, pr_labels = [], []
    count = len(source) if max_scenes <= 0 else min(max_scenes, len(source))
    for i in range(count):
        scene = source[i]
        points = np.asarray(scene.points_base_m, dtype=np.float64)
        quality = np.asarray(scene.quality)
        labels = (quality >= threshold) & ~np.asarray(scene.collision, bool)
        cloud = record_cloud(scene)
        every = analytic_point_scores(policy, cloud)
        pr_scores.append(every)
        pr_labels.append(labels)
        acc.counts = acc.counts + mx.ClassificationCounts.from_predictions(
            every >= threshold, labels)
        if not labels.any():
            continue
        cands = policy.candidates(cloud)
        if len(cands.indices) == 0:
            acc.add(pick_success_top1=0.0, **{f"pick_success_any_of_{FALLBACK_ATTEMPTS}": 0.0})
            continue
        ranked = mx.rank_by_score(np.asarray(cands.indices), np.asarray(cands.scores))
        _ranking_metrics(acc, points, ranked, quality, labels)
        acc.add(candidates=float(len(ranked)))
    if not pr_scores:
        return AnalyticResult(acc, np.zeros(0, np.float32), np.zeros(0, bool))
    return AnalyticResult(acc, np.concatenate(pr_scores), np.concatenate(pr_labels))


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
    if analytic_result is not None:
        rows["analytic"] = analytic_result.row()
    # Each model's rows, with the analytic policy's on the same scenes, beside its
    # checkpoint (where the export finds them for the manifest and model card).
    for path, model_rows in own.items():
        if "analytic" in rows:
            model_rows = {**model_rows, "analytic": rows["analytic"]}
        beside = Path(path).parent / "evaluation.json"
        beside.write_text(json.dumps({"split": split, "checkpoint": Path(path).name,
                                      "rows": model_rows}, indent=2, allow_nan=True) + "\n")
    report = {"split": split, "checkpoints": [str(Path(c).name) for c in checkpoints],
              "models": models, "rows": rows}
    (out_dir / "evaluation.json").write_text(json.dumps(report, indent=2) + "\n")
    curves = {name: mx.precision_recall_curve(r.pr_scores, r.pr_labels)[:2]
              for name, r in results.items()}
    if analytic_result is not None and analytic_result.pr_labels.any():
        curves["analytic"] = mx.precision_recall_curve(analytic_result.pr_scores,
                                                       analytic_result.pr_labels)[:2]
    plot_precision_recall(curves, out_dir / "precision_recall.png")
    plot_bars(rows, ("pick_success_top1", f"pick_success_any_of_{FALLBACK_ATTEMPTS}"),
              out_dir / "pick_success.png", "simulated pick success")
    md = [f"# Evaluation on split `{split}`", "",
          "Thesis metrics (METHOD.md §6); distances in metres.", "",
          *[f"- `{name}`: `{m['checkpoint']}` (step {m['step']})" for name, m in models.items()],
          "", markdown_table(rows), "",
          "![precision-recall](precision_recall.png)", "", "![pick success](pick_success.png)",
          ""]
    (out_dir / "report.md").write_text("\n".join(md))
    return report


def _unique_name(name: str, taken: dict[str, Any]) -> str:
    candidate, k = name, 2
    while candidate in taken:
        candidate, k = f"{name}-{k}", k + 1
    return candidate
