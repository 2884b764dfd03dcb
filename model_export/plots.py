"""PNG plots of training and evaluation (matplotlib, headless Agg backend)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: Log keys that are not loss terms.
_NON_LOSS_KEYS = {"kind", "step", "lr", "step_time_s", "gamma", "wall_time_s", "scenes_seen"}


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def read_log(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_loss_curves(log_path: str | Path, out_path: str | Path) -> None:
    """Every training loss term against step, plus validation F1 and top-1 distance."""
    records = read_log(log_path)
    train = [r for r in records if r.get("kind") == "train"]
    val = [r for r in records if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    terms = sorted({k for r in train for k in r} - _NON_LOSS_KEYS)
    for term in terms:
        pts = [(r["step"], r[term]) for r in train if term in r]
        if pts:
            steps, values = zip(*pts, strict=True)
            axes[0].plot(steps, values, label=term, linewidth=2 if term == "loss" else 1)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].set_yscale("symlog", linthresh=1e-2)
    _legend(axes[0])
    axes[0].set_title("training losses")
    for key in ("classifier_f1", "sampler_coverage", "classifier_pick_success_top1"):
        pts = [(r["step"], r[key]) for r in val if r.get(key) is not None]
        if pts:
            steps, values = zip(*pts, strict=True)
            axes[1].plot(steps, values, marker="o", label=key)
    axes[1].set_xlabel("step")
    axes[1].set_ylim(0, 1)
    _legend(axes[1])
    axes[1].set_title("validation")
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def plot_precision_recall(curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                          out_path: str | Path) -> None:
    """One precision-recall curve per model: name -> (precision, recall)."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for name, (precision, recall) in curves.items():
        ax.plot(recall, precision, label=name)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title("per-point precision-recall")
    _legend(ax)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def plot_bars(rows: Mapping[str, Mapping[str, float]], keys: Sequence[str],
              out_path: str | Path, title: str) -> None:
    """Grouped bars of ``keys`` for every row that has them."""
    names = [n for n, r in rows.items() if any(np.isfinite(r.get(k, np.nan)) for k in keys)]
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(names) + 2), 4))
    width = 0.8 / max(1, len(keys))
    for j, key in enumerate(keys):
        values = [rows[n].get(key, np.nan) for n in names]
        ax.bar(np.arange(len(names)) + j * width, values, width, label=key)
    ax.set_xticks(np.arange(len(names)) + width * (len(keys) - 1) / 2)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_title(title)
    _legend(ax)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
