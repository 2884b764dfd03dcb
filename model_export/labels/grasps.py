"""Whether a returned grasp would work, judged on the TRUE meshes of a scene.

A grasp is a position and an approach direction (base frame), nothing else: it need not
be a point of any cloud. The cup travels along the approach from the pre-grasp point
(``SEARCH_BEHIND_M`` back) to at most ``SEARCH_BEYOND_M`` past the position; the first
true surface it meets is the contact. A contact on the table or bin, or none at all,
is a ``background`` grasp. On an object, the labeller's suction model
(``labels.labeller.score_contacts``: seal on ray-cast samples of the true meshes,
wrench about the object's true centre of mass, the cup body's collision) scores the
cup approaching along the RETURNED approach, not the true normal; the angle between
the two is reported as the approach error. Success = seal * wrench >= 0.5 and no
collision, the labels' positive threshold.

One failure cause per grasp, the first that applies: ``background``, ``seal`` (seal <
0.5), ``wrench`` (seal * wrench < 0.5), ``collision``. ``near_edge`` marks contacts
within a cup radius of an object edge: a ring of rays at the cup radius around the
contact, along the approach, finds another object, the support or nothing, or a step
of more than the seal's 5 mm intrusion limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model_export.labels.labeller import DEFAULT_POSITIVE_THRESHOLD, score_contacts
from model_export.labels.surface import tangent_frames
from model_export.render.raycast import NO_HIT
from model_export.scenes.scene import Scene
from service.pose.grasp_pose import DEFAULT_STANDOFF_M
from service.types import DEFAULT_CUP_RADIUS_M

#: The cup starts from the pre-grasp point, this far back along the approach (metres).
SEARCH_BEHIND_M = DEFAULT_STANDOFF_M
#: ... and stops this far past the returned position (metres): the compliance of a
#: bellows cup. A grasp with no true surface within it meets nothing.
SEARCH_BEYOND_M = 0.01
#: Rays of the edge test, around the contact at the cup radius.
EDGE_RAYS = 36
#: A ring ray landing more than this above or below the contact is a step (metres): the
#: seal model's intrusion limit.
EDGE_STEP_M = 0.005
#: The edge rays start this far in front of the contact (metres), as the seal rays do.
EDGE_RAY_START_M = 0.012
CAUSES = ("background", "seal", "wrench", "collision")


@dataclass(frozen=True)
class GraspJudgement:
    """Outcomes of M grasps; arrays (M,) or (M, 3), base frame.

    ``instance`` is the object the cup meets (-1: the support or nothing), ``contact_m``
    where (NaN: nothing), ``angle_error_deg`` the angle between the returned approach
    and the true inward normal there (NaN off objects), ``cause`` "" for successes.
    """

    success: np.ndarray  # bool
    quality: np.ndarray  # float32
    seal: np.ndarray  # float32
    wrench: np.ndarray  # float32
    collision: np.ndarray  # bool
    instance: np.ndarray  # int16
    contact_m: np.ndarray  # float64 (M, 3)
    angle_error_deg: np.ndarray  # float64
    near_edge: np.ndarray  # bool
    cause: tuple[str, ...]


def _first_hits(scene: Scene, positions: np.ndarray, approaches: np.ndarray):
    origins = positions - SEARCH_BEHIND_M * approaches
    hits = scene.raycaster().cast(origins, approaches)
    reach = SEARCH_BEHIND_M + SEARCH_BEYOND_M
    met = (hits.geometry != NO_HIT) & (hits.t <= reach)
    contacts = np.where(met[:, None], origins + approaches * hits.t[:, None], np.nan)
    normals = hits.normals.astype(np.float64)
    # Stored face normals may point either way: the true surface faces the cup.
    normals[np.sum(normals * approaches, axis=1) > 0] *= -1.0
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    geometry = np.where(met, hits.geometry, NO_HIT)
    return contacts, normals, scene.instance_of_geometry(geometry)


def near_object_edge(scene: Scene, contacts_m: np.ndarray, approaches: np.ndarray,
                     instance: np.ndarray, cup_radius_m: float) -> np.ndarray:
    """(M,) bool: a contact on ``instance`` within a cup radius of that object's edge
    (see module doc); False off objects."""
    on = np.flatnonzero(instance >= 0)
    out = np.zeros(len(contacts_m), dtype=bool)
    if len(on) == 0:
        return out
    a = approaches[on]
    t1, t2 = tangent_frames(-a)
    theta = np.arange(EDGE_RAYS) * (2 * np.pi / EDGE_RAYS)
    ring = (np.cos(theta)[None, :, None] * t1[:, None, :]
            + np.sin(theta)[None, :, None] * t2[:, None, :]) * cup_radius_m
    origins = contacts_m[on][:, None, :] - EDGE_RAY_START_M * a[:, None, :] + ring
    dirs = np.broadcast_to(a[:, None, :], origins.shape)
    hits = scene.raycaster().cast(origins.reshape(-1, 3), dirs.reshape(-1, 3))
    same = scene.instance_of_geometry(hits.geometry).reshape(len(on), EDGE_RAYS) \
        == instance[on][:, None]
    step = np.abs(hits.t.reshape(len(on), EDGE_RAYS) - EDGE_RAY_START_M) > EDGE_STEP_M
    out[on] = np.any(~same | step, axis=1)
    return out


def judge_grasps(
    scene: Scene,
    positions_base_m: np.ndarray,
    approaches_base: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
    threshold: float = DEFAULT_POSITIVE_THRESHOLD,
) -> GraspJudgement:
    """Judge M grasps (positions (M, 3), unit approaches (M, 3), base frame) on the
    scene's true meshes (see module doc)."""
    positions = np.asarray(positions_base_m, np.float64).reshape(-1, 3)
    approaches = np.asarray(approaches_base, np.float64).reshape(-1, 3)
    approaches = approaches / np.maximum(np.linalg.norm(approaches, axis=1, keepdims=True),
                                         1e-12)
    contacts, normals, instance = _first_hits(scene, positions, approaches)
    on = instance >= 0
    safe_contacts = np.where(on[:, None], contacts, 0.0)
    # The cup approaches along the returned approach: the scorer's "normal" is -approach.
    quality, seal, wrench, collision = score_contacts(
        scene, safe_contacts, -approaches, instance, cup_radius_m)
    cos = np.clip(np.sum(-approaches * normals, axis=1), -1.0, 1.0)
    angle = np.where(on, np.rad2deg(np.arccos(cos)), np.nan)
    edge = near_object_edge(scene, safe_contacts, approaches, instance, cup_radius_m)
    success = on & (quality >= threshold) & ~collision
    causes = []
    for i in range(len(positions)):
        if success[i]:
            causes.append("")
        elif not on[i]:
            causes.append("background")
        elif seal[i] < threshold:
            causes.append("seal")
        elif seal[i] * wrench[i] < threshold:
            causes.append("wrench")
        else:
            causes.append("collision")
    return GraspJudgement(
        success=success, quality=quality, seal=seal, wrench=wrench, collision=collision,
        instance=instance, contact_m=contacts, angle_error_deg=angle, near_edge=edge,
        cause=tuple(causes),
    )
