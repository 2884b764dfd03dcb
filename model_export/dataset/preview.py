"""Preview PNGs: sensor depth, per-point label heat map, and instances of one scene."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from model_export.dataset.record import SceneRecord  # noqa: E402

_FIGURE_INCHES = (15, 4.6)
_DPI = 90
_POINT_SIZE = 6


def write_preview(record: SceneRecord, path: Path, threshold: float) -> Path:
    """Three panels: depth (mm, 0 = none shown dark), quality of every network input
    point drawn at its pixel (positives at ``threshold`` ringed), and instance ids."""
    fig, axes = plt.subplots(1, 3, figsize=_FIGURE_INCHES, dpi=_DPI)
    depth = record.depth_mm.astype(float)
    depth[depth == 0] = float("nan")
    im = axes[0].imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=axes[0], fraction=0.035, label="depth (mm)")
    axes[0].set_title(f"{record.scene_id}: {record.meta.get('sensor_preset')}")
    u, v = record.pixels_uv[:, 0], record.pixels_uv[:, 1]
    axes[1].imshow(depth, cmap="gray")
    sc = axes[1].scatter(u, v, c=record.quality, s=_POINT_SIZE, cmap="inferno", vmin=0, vmax=1)
    pos = record.quality >= threshold
    axes[1].scatter(u[pos], v[pos], s=_POINT_SIZE * 4, facecolors="none", edgecolors="cyan",
                    linewidths=0.6)
    fig.colorbar(sc, ax=axes[1], fraction=0.035, label="quality")
    axes[1].set_title(f"labels ({int(pos.sum())} positive of {len(pos)})")
    axes[2].imshow(depth, cmap="gray")
    axes[2].scatter(u, v, c=record.instance_ids, s=_POINT_SIZE, cmap="tab10")
    axes[2].set_title(f"{record.meta.get('kind')} on {record.meta.get('support')}: "
                      f"{len(record.object_ids)} objects")
    for ax in axes:
        ax.set_axis_off()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
