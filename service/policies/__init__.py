"""Grasp policies: what turns a preprocessed ``Cloud`` into scored candidate points.

A policy is any object with:

- ``name``: the wire name ("analytic", "learned");
- ``identity``: the ``ModelIdentity`` reported in every answer;
- ``preprocess_params``: the ``PreprocessParams`` its input must be prepared with (a
  learned model's come from its manifest, so serving prepares data as training did);
- ``candidates(cloud, timings, *, scene) -> candidates``: rows of the cloud and their
  prior scores; ``scene`` is the frame's ``service.scene.Scene``, built once by the
  predictor (a policy builds it with ``build_scene`` itself when called without one).

The result needs ``indices`` (K,) int64 rows of the cloud, ``scores`` (K,) in [0, 1]
and ``num_points`` (points that reached the policy); it may also carry ``normals_cam``
(K, 3) (the normal the policy scored each candidate with, camera frame; else the
cloud's normal is used) and ``warnings``. A policy that also uses per-request options
(e.g. the cup radius) implements ``candidates_for_request(cloud, params, timings, *,
scene)``, which the predictor then prefers. The predictor verifies and refines the
candidates (``service.scoring.verify``) whatever the policy, and needs nothing else, so
a new kind of policy plugs in without changes to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from service.geometry.preprocess import Cloud, PreprocessParams
from service.scene import Scene
from service.types import ModelIdentity, PredictParams


class CandidatesLike(Protocol):
    indices: np.ndarray
    scores: np.ndarray
    num_points: int


@dataclass(frozen=True)
class PolicyCandidates:
    """Scored candidates of one cloud (see the module docstring)."""

    indices: np.ndarray
    scores: np.ndarray
    num_points: int
    normals_cam: np.ndarray | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)


@runtime_checkable
class Policy(Protocol):
    name: str
    identity: ModelIdentity
    preprocess_params: PreprocessParams

    def candidates(
        self, cloud: Cloud, timings: dict[str, float] | None = None, *,
        scene: Scene | None = None,
    ) -> CandidatesLike: ...


@runtime_checkable
class RequestAwarePolicy(Protocol):
    def candidates_for_request(
        self, cloud: Cloud, params: PredictParams, timings: dict[str, float] | None = None,
        *, scene: Scene | None = None,
    ) -> CandidatesLike: ...
