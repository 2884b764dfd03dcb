"""The thesis's metrics (METHOD.md §6, thesis 7.1) on numpy arrays, one scene at a time.

Conventions:
* "best labelled point(s)": the points whose quality equals the scene's maximum (ties
  count, so a flat top with many perfect points does not pick one arbitrarily).
* "labelled grasp points": the positives, quality >= the dataset's threshold.
* top-k distance: the smallest distance from any of the k best-ranked points to the
  nearest best labelled point (so top-5 <= top-1, as in the thesis's 0.3 vs 0.7 cm).
* MAE: the mean distance (metres) from each sampled point to its nearest labelled grasp
  point (the thesis's "mean absolute error sampled point vs label"); ``score_mae`` is
  the mean |predicted score - true quality| over the sampled points.
* pick success @k: whether any of the first k distinct ranked points is a positive of
  the true geometry (the service's fallback order: retry the next point on failure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Coverage radius of the thesis, metres.
COVERAGE_RADIUS_M = 0.025
#: Quality within this of the scene's maximum counts as the best labelled point.
BEST_QUALITY_TOLERANCE = 1e-6


@dataclass(frozen=True)
class ClassificationCounts:
    """Confusion counts of a binary per-point classification."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    @classmethod
    def from_predictions(cls, predicted: np.ndarray, actual: np.ndarray) -> ClassificationCounts:
        """predicted, actual: (K,) bool."""
        predicted = np.asarray(predicted, dtype=bool)
        actual = np.asarray(actual, dtype=bool)
        return cls(tp=int(np.sum(predicted & actual)), fp=int(np.sum(predicted & ~actual)),
                   fn=int(np.sum(~predicted & actual)), tn=int(np.sum(~predicted & ~actual)))

    def __add__(self, other: ClassificationCounts) -> ClassificationCounts:
        return ClassificationCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn,
                                    self.tn + other.tn)

    @property
    def total(self) -> int:
        return self.tp + self.fp + self.fn + self.tn

    @property
    def accuracy(self) -> float:
        return (self.tp + self.tn) / self.total if self.total else 0.0

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0

    def as_dict(self) -> dict[str, float]:
        return {"accuracy": self.accuracy, "precision": self.precision, "recall": self.recall,
                "f1": self.f1}


def best_point_mask(quality: np.ndarray) -> np.ndarray:
    """(N,) quality -> (N,) bool, the best labelled point(s); all False if max is 0."""
    quality = np.asarray(quality)
    best = float(quality.max()) if quality.size else 0.0
    if best <= 0:
        return np.zeros(quality.shape, dtype=bool)
    return quality >= best - BEST_QUALITY_TOLERANCE


def nearest_distance(queries_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """(K, 3), (T, 3) -> (K,) distance from each query to its nearest target; inf if T = 0."""
    queries_m = np.asarray(queries_m, dtype=np.float64).reshape(-1, 3)
    targets_m = np.asarray(targets_m, dtype=np.float64).reshape(-1, 3)
    if len(targets_m) == 0:
        return np.full(len(queries_m), np.inf)
    diff = queries_m[:, None, :] - targets_m[None, :, :]
    return np.sqrt((diff * diff).sum(-1)).min(axis=1)


def top_k_distance(points_m: np.ndarray, ranked: np.ndarray, quality: np.ndarray,
                   k: int) -> float:
    """Smallest distance (m) from the first k ranked points to a best labelled point;
    NaN when the scene has no graspable point."""
    best = best_point_mask(quality)
    if not best.any():
        return float("nan")
    return float(nearest_distance(points_m[np.asarray(ranked)[:k]], points_m[best]).min())


def coverage(points_m: np.ndarray, samples: np.ndarray, positives: np.ndarray,
             radius_m: float = COVERAGE_RADIUS_M) -> float:
    """Fraction of sampled points within ``radius_m`` of a labelled grasp point (eq. 7.5);
    NaN without positives."""
    if not np.any(positives) or len(samples) == 0:
        return float("nan")
    d = nearest_distance(points_m[np.asarray(samples)], points_m[np.asarray(positives, bool)])
    return float(np.mean(d <= radius_m))


def sample_mae_m(points_m: np.ndarray, samples: np.ndarray, positives: np.ndarray) -> float:
    """Mean distance (m) from each sampled point to its nearest labelled grasp point."""
    if not np.any(positives) or len(samples) == 0:
        return float("nan")
    d = nearest_distance(points_m[np.asarray(samples)], points_m[np.asarray(positives, bool)])
    return float(np.mean(d))


def unique_fraction(samples: np.ndarray) -> float:
    """Distinct indices / indices drawn (eq. 7.6)."""
    samples = np.asarray(samples)
    return float(len(np.unique(samples)) / len(samples)) if len(samples) else float("nan")


def first_unique(samples: np.ndarray, count: int | None = None) -> np.ndarray:
    """Distinct indices in order of first appearance, at most ``count`` of them."""
    _, first = np.unique(np.asarray(samples), return_index=True)
    ordered = np.asarray(samples)[np.sort(first)]
    return ordered if count is None else ordered[:count]


def rank_by_score(indices: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Distinct ``indices`` ordered by their ``scores``, best first (stable on ties)."""
    indices = np.asarray(indices)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    return first_unique(indices[order])


def pick_success(ranked: np.ndarray, labels: np.ndarray, attempts: int) -> float:
    """1.0 if any of the first ``attempts`` distinct ranked points is a positive."""
    ranked = first_unique(ranked, attempts)
    return float(np.any(np.asarray(labels, bool)[ranked]))


def precision_recall_curve(scores: np.ndarray, labels: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Precision and recall at every distinct score threshold, and average precision.

    Returns:
        precision (T,), recall (T,) for thresholds from the highest score down, and
        AP = sum over thresholds of (recall step) * precision.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    positives = int(labels.sum())
    if positives == 0 or scores.size == 0:
        return np.zeros(1), np.zeros(1), float("nan")
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    last_of_threshold = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]
    tp, fp = tp[last_of_threshold], fp[last_of_threshold]
    precision = tp / (tp + fp)
    recall = tp / positives
    ap = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    return precision, recall, ap


def best_f1(precision: np.ndarray, recall: np.ndarray) -> float:
    """The largest F1 over the thresholds of a precision-recall curve (0 when none is
    positive): what the classifier reaches at its best decision threshold."""
    p, r = np.asarray(precision, np.float64), np.asarray(recall, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
    return float(np.max(f1)) if f1.size else 0.0


def nanmean(values: list[float]) -> float:
    """Mean over the finite values; NaN when there are none."""
    arr = np.asarray(values, dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(arr.mean()) if arr.size else float("nan")
