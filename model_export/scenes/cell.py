"""A synthetic robot cell: frames the data engine renders, picks judged on the true meshes.

``SyntheticCell.frame(index)`` makes scene ``index`` (``make_scene``), and returns what
its camera reports (``observe``: the noiseless render through the sensor model) with
the scene itself; ``judge`` says whether each returned grasp would have picked, by the
labeller on the TRUE meshes (``labels.grasps.judge_grasps``). This is the robot of the
feedback loop (``benchmarks/feedback_loop.py``): it sends the frames to the service,
tries the grasps and reports what the true geometry says happened.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model_export.dataset.generate import SynthConfig, observe
from model_export.dataset.splits import ObjectSplit, build_object_split
from model_export.labels.grasps import judge_grasps
from model_export.objects.catalog import ObjectCatalog
from model_export.objects.meshes import available_real_meshes
from model_export.scenes.scene import Scene, make_scene
from service.geometry.transform import transform_directions, transform_points


@dataclass(frozen=True)
class CellFrame:
    """One frame of the cell and the scene it shows."""

    scene: Scene
    depth_mm: np.ndarray  # (H, W) uint16 millimetres, 0 = no reading

    @property
    def intrinsics(self) -> dict[str, Any]:
        k = self.scene.intrinsics
        return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                "height": k.height}

    @property
    def T_base_cam(self) -> np.ndarray:  # noqa: N802 (the frame names of the codebase)
        return np.asarray(self.scene.T_base_cam, np.float64)

    @property
    def workspace(self) -> dict[str, list[float]]:
        lo, hi = self.scene.workspace_base_m
        return {"min": [float(v) for v in lo], "max": [float(v) for v in hi]}


class SyntheticCell:
    """Scenes of one object split, seeded by (seed, index); see module doc."""

    def __init__(self, config: SynthConfig, mesh_dir: Path | None = None,
                 split: ObjectSplit | None = None) -> None:
        self.config = config
        self.split = split or build_object_split(available_real_meshes(mesh_dir),
                                                 catalog_seed=config.catalog_seed)
        self.catalog = ObjectCatalog(config.catalog_seed, mesh_dir)

    def frame(self, index: int, split: str = "test") -> CellFrame:
        """Scene ``index`` drawn from ``split``'s objects, as its camera sees it."""
        pool = self.split.pool(split)
        last: Exception | None = None
        for attempt in range(8):
            rng = np.random.default_rng([self.config.seed, index, attempt])
            try:
                scene = make_scene(f"cell-{self.config.seed}-{index}", self.config.kind, pool,
                                   self.catalog, rng, presets=self.config.presets())
                _, _, depth_mm = observe(scene, rng)
            except (RuntimeError, ValueError) as exc:  # an unplaceable draw: try again
                last = exc
                continue
            return CellFrame(scene, depth_mm)
        raise RuntimeError(f"cell frame {index}: no scene in 8 attempts ({last})")


def judge(frame: CellFrame, grasps: list[Any], answer_frame: str) -> np.ndarray:
    """(len(grasps),) bool: would each grasp (SDK ``Grasp``: ``position``, ``approach``
    in ``answer_frame``) pick, on the frame's true meshes."""
    if not grasps:
        return np.zeros(0, bool)
    positions = np.array([g.position for g in grasps], np.float64)
    approaches = np.array([g.approach for g in grasps], np.float64)
    if answer_frame == "camera":
        positions = transform_points(frame.T_base_cam, positions)
        approaches = transform_directions(frame.T_base_cam, approaches)
    return np.asarray(judge_grasps(frame.scene, positions, approaches).success, bool)
