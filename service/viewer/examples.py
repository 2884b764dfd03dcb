"""The viewer's bundled example frames, rendered by ``service.geometry.synthetic``.

``python -m service.viewer.examples`` rewrites ``static/examples/``: per frame a 16-bit
millimetre PNG and a JSON with its intrinsics and ``camera_to_base`` (the viewer's
"example" picker lists ``static/examples/index.json``). Deterministic: same files each run.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from PIL import Image

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import Box, Cylinder, Scene, look_at, render_depth
from service.viewer import static_dir

INTRINSICS = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
EYE_M = np.array([0.05, -0.32, 0.72])


def clutter_scene() -> Scene:
    """Boxes and cans of several sizes, some touching, on a table at z = 0."""
    return Scene(
        table_z_m=0.0,
        boxes=(
            Box(center_m=(-0.10, 0.02, 0.04), size_m=(0.16, 0.11, 0.08)),
            Box(center_m=(0.04, -0.08, 0.025), size_m=(0.09, 0.07, 0.05)),
            Box(center_m=(0.10, 0.09, 0.07), size_m=(0.08, 0.12, 0.14)),
            Box(center_m=(-0.02, 0.14, 0.015), size_m=(0.12, 0.06, 0.03)),
        ),
        cylinders=(
            Cylinder(center_xy_m=(0.15, -0.05), radius_m=0.035, height_m=0.11),
            Cylinder(center_xy_m=(-0.16, -0.10), radius_m=0.045, height_m=0.06),
            Cylinder(center_xy_m=(0.00, 0.04), radius_m=0.025, height_m=0.09),
        ),
    )


def write_examples(out_dir: Path) -> list[dict[str, object]]:
    out_dir.mkdir(parents=True, exist_ok=True)
    T = look_at(EYE_M, np.zeros(3))
    depth_m = render_depth(clutter_scene(), INTRINSICS, T)
    depth_mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16)
    buffer = io.BytesIO()
    Image.fromarray(depth_mm).save(buffer, format="PNG", optimize=True)
    (out_dir / "clutter.png").write_bytes(buffer.getvalue())
    i = INTRINSICS
    meta = {"name": "Synthetic clutter (7 objects on a table)", "depth": "clutter.png",
            "scale": 0.001,
            "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width,
                           "height": i.height},
            "camera_to_base": np.round(T, 9).tolist()}
    (out_dir / "clutter.json").write_text(json.dumps(meta, indent=1) + "\n")
    index = [{"id": "clutter", "name": meta["name"], "meta": "clutter.json"}]
    (out_dir / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return index


if __name__ == "__main__":
    write_examples(static_dir() / "examples")
