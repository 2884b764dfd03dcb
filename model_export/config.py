"""Typed training configuration: networks, losses, optimiser, data and schedule.

One ``TrainConfig`` describes a whole run. It is loaded from YAML or JSON, validated
by pydantic (unknown keys are errors, so a typo never silently falls back to a
default), saved beside every checkpoint, and round-trips through ``to_dict`` /
``TrainConfig.from_dict`` so the export manifest can carry it verbatim.

Lengths are metres; the network works on the cloud centred on its mean.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Samplers a run can train on top of the backbone.
SamplerKind = Literal["selection", "chamfer", "none"]
#: Parts of the network a run can keep fixed at the weights it starts from.
FrozenPart = Literal["backbone", "classifier"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SetAbstractionConfig(_Strict):
    """One multi-scale-grouping level: the first ``num_centroids`` points of the
    (farthest-point-ordered) input are its centroids; one ball query per radius."""

    num_centroids: int = Field(gt=0)
    radii_m: tuple[float, ...] = Field(min_length=1)
    num_samples: tuple[int, ...] = Field(min_length=1)
    mlp_widths: tuple[int, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _scales_match(self) -> SetAbstractionConfig:
        if len(self.radii_m) != len(self.num_samples):
            raise ValueError("radii_m and num_samples need one entry per scale")
        if any(r <= 0 for r in self.radii_m) or any(k <= 0 for k in self.num_samples):
            raise ValueError("radii and sample counts must be positive")
        return self


class BackboneConfig(_Strict):
    """PointNet++ MSG backbone (METHOD.md §2), sized for a 2-core CPU."""

    num_points: int = Field(default=2048, gt=0)
    use_normals: bool = True
    #: Object-context input (``service.scene.context``: offset to the instance's centre
    #: of mass, height above the support, the instance's size, on-object flag),
    #: concatenated to the per-point features at the stem; the exported graph then
    #: takes a third input ``context`` (B, N, 8).
    context_features: bool = False
    stem_widths: tuple[int, ...] = (32,)
    levels: tuple[SetAbstractionConfig, ...] = (
        SetAbstractionConfig(num_centroids=512, radii_m=(0.02, 0.04), num_samples=(16, 32),
                             mlp_widths=(32, 64)),
        SetAbstractionConfig(num_centroids=128, radii_m=(0.04, 0.08), num_samples=(16, 32),
                             mlp_widths=(64, 128)),
    )
    #: Widths of the feature-propagation MLPs, coarsest level first; one per level.
    fp_widths: tuple[tuple[int, ...], ...] = ((128, 128), (128, 64))
    interpolation_k: int = Field(default=3, gt=0)

    @model_validator(mode="after")
    def _levels_nest(self) -> BackboneConfig:
        counts = [self.num_points] + [lv.num_centroids for lv in self.levels]
        if any(b > a for a, b in zip(counts, counts[1:], strict=False)):
            raise ValueError("centroid counts must not grow from one level to the next")
        if len(self.fp_widths) != len(self.levels):
            raise ValueError("fp_widths needs one MLP per set-abstraction level")
        if not self.stem_widths or any(not w for w in self.fp_widths):
            raise ValueError("stem and feature-propagation MLPs need at least one layer")
        return self

    @property
    def feature_width(self) -> int:
        return self.fp_widths[-1][-1]


class ClassifierConfig(_Strict):
    """Per-point head (METHOD.md §3): conv-BN-ReLU layers, then a 2-class conv."""

    hidden_widths: tuple[int, ...] = (64, 32)
    #: Probability above which a point is called graspable.
    decision_threshold: float = Field(default=0.5, gt=0.0, lt=1.0)


class SelectionSamplerConfig(_Strict):
    """LSNet-style selection matrix (METHOD.md §4)."""

    num_samples: int = Field(default=64, gt=0)
    local_widths: tuple[int, ...] = (64,)
    #: Hidden layers after the local+global concatenation; the output layer (-> M) follows.
    head_widths: tuple[int, ...] = (64,)
    temperature: float = Field(default=0.033, gt=0.0)
    #: r of gamma = r ** (step / decay_steps), the bound of the uniform relaxation noise.
    relaxation_base: float = Field(default=0.5, ge=0.0, le=1.0)
    relaxation_decay_steps: int = Field(default=500, gt=0)
    #: Inference: rows pick in turn, each the best point not yet picked (all M distinct);
    #: off = the thesis's independent argmax per row, which can repeat points.
    unique_at_inference: bool = False


class ChamferSamplerConfig(_Strict):
    """SampleNet-style generator with soft projection (METHOD.md §4)."""

    num_samples: int = Field(default=64, gt=0)
    local_widths: tuple[int, ...] = (64, 128)
    fc_widths: tuple[int, ...] = (256, 256, 256)
    projection_k: int = Field(default=7, gt=0)
    #: Distances inside the projection softmax are measured in this unit.
    projection_length_m: float = Field(default=0.01, gt=0.0)
    initial_temperature: float = Field(default=1.0, gt=0.0)
    #: What the simplification (Chamfer) loss compares the generated points with.
    chamfer_reference: Literal["positives", "cloud"] = "positives"


class SinglePointConfig(_Strict):
    """Local-patch PointNet scoring one candidate point (METHOD.md §5)."""

    enabled: bool = False
    patch_points: int = Field(default=64, gt=1)
    patch_radius_m: float = Field(default=0.03, gt=0.0)
    #: Points within this distance of the candidate get the one-hot channel set.
    neighbourhood_radius_m: float = Field(default=0.01, gt=0.0)
    point_widths: tuple[int, ...] = (32, 64, 128)
    fc_widths: tuple[int, ...] = (64,)
    candidates_per_scene: int = Field(default=16, gt=0)


class LossConfig(_Strict):
    """Weights of the loss terms (``model_export.losses``)."""

    positive_class_weight: float = Field(default=2.0, gt=0.0)
    #: Weight of the soft-target term: binary cross-entropy of the classifier's positive
    #: probability against the continuous label quality (0 = off).
    quality_weight: float = Field(default=0.0, ge=0.0)
    top_m: int = Field(default=5, gt=0)
    top_m_weight: float = Field(default=1.0, ge=0.0)
    #: Squared distances in the MSE terms are divided by this length squared.
    distance_scale_m: float = Field(default=0.02, gt=0.0)
    sample_ce_weight: float = Field(default=1.0, ge=0.0)
    sample_mse_weight: float = Field(default=1.0, ge=0.0)
    sampling_weight: float = Field(default=1.0, ge=0.0)
    #: Weight of the reverse of the sample MSE: each labelled grasp point against its
    #: nearest sampled point, so the M samples spread over every grasp region.
    sample_spread_weight: float = Field(default=0.0, ge=0.0)
    simplification_weight: float = Field(default=1.0, ge=0.0)
    projection_weight: float = Field(default=0.1, ge=0.0)
    single_point_weight: float = Field(default=1.0, ge=0.0)
    #: Weight of the auxiliary centre-of-mass term: a training-only head regresses each
    #: object point's offset to its object's centre of mass, which the wrench part of the
    #: label depends on (0 = off, no head; the exported graph never has it).
    com_offset_weight: float = Field(default=0.0, ge=0.0)


class OptimConfig(_Strict):
    optimizer: Literal["adam", "adamw", "sgd"] = "adam"
    lr: float = Field(default=1e-3, gt=0.0)
    weight_decay: float = Field(default=0.0, ge=0.0)
    momentum: float = Field(default=0.9, ge=0.0, lt=1.0)
    warmup_steps: int = Field(default=100, ge=0)
    #: Cosine decay to lr * min_lr_ratio over the run.
    min_lr_ratio: float = Field(default=0.05, ge=0.0, le=1.0)
    grad_clip_norm: float = Field(default=5.0, gt=0.0)


class DataConfig(_Strict):
    """Where scenes come from: the data engine's shards, or procedural boxes."""

    kind: Literal["shards", "procedural"] = "shards"
    #: Shard root, relative to the working directory (kind = shards).
    root: str = "data/scenes"
    #: Further shard roots made with the same settings (preprocessing, points, label
    #: threshold); every split reads the scenes of ``root`` then of each of these.
    extra_roots: list[str] = Field(default_factory=list)
    #: Share of the training stream the extra roots' train scenes make (listed again as
    #: often as needed, e.g. a few hundred recorded robot frames beside thousands of
    #: synthetic scenes); None: each scene once.
    extra_fraction: float | None = Field(default=None, gt=0.0, lt=1.0)
    train_split: str = "train"
    val_split: str = "val"
    #: Procedural scenes (kind = procedural).
    procedural_train_scenes: int = Field(default=64, gt=0)
    procedural_val_scenes: int = Field(default=16, gt=0)
    #: Random rotation about the base z axis (keeps gravity, hence the labels).
    augment_rotate_z: bool = True
    #: Gaussian jitter of the input points, metres (labels stay with the points).
    augment_jitter_m: float = Field(default=0.0, ge=0.0)
    #: Cap on validation scenes per evaluation pass (0: all).
    max_val_scenes: int = Field(default=64, ge=0)
    #: Training scenes whose point arrays are kept in memory (~60 kB each at 2048 points).
    cache_scenes: int = Field(default=20000, ge=0)


class TrainConfig(_Strict):
    """A whole training run."""

    name: str = "graspnet"
    seed: int = 0
    output_dir: str = "runs/default"
    sampler: SamplerKind = "selection"
    backbone: BackboneConfig = BackboneConfig()
    classifier: ClassifierConfig = ClassifierConfig()
    selection: SelectionSamplerConfig = SelectionSamplerConfig()
    chamfer: ChamferSamplerConfig = ChamferSamplerConfig()
    single_point: SinglePointConfig = SinglePointConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    batch_size: int = Field(default=8, gt=0)
    steps: int = Field(default=2000, gt=0)
    log_every: int = Field(default=10, gt=0)
    eval_every: int = Field(default=200, gt=0)
    checkpoint_every: int = Field(default=200, gt=0)
    progress_bar: bool = True
    #: Validation metric (higher is better) that picks best.pt: a key of the flat
    #: validation record, e.g. ``classifier_average_precision`` or ``sampler_coverage``.
    best_metric: str = "classifier_average_precision"
    num_threads: int = Field(default=0, ge=0)  # 0: leave torch's default
    #: A checkpoint whose weights start the run: every tensor whose name and shape match
    #: is copied, the rest starts fresh (e.g. a trained backbone and classifier under a
    #: new sampler). Ignored when resuming, whose checkpoint holds every weight.
    init_from: str | None = None
    #: Parts kept at their starting weights: no gradient, batch norm in eval mode.
    freeze: tuple[FrozenPart, ...] = ()

    @model_validator(mode="after")
    def _frozen_parts_are_trained(self) -> TrainConfig:
        if self.freeze and self.init_from is None:
            raise ValueError("freeze needs init_from: frozen parts would keep random weights")
        return self

    @property
    def num_samples(self) -> int:
        """M, the number of points the inference graph returns."""
        if self.sampler == "selection":
            return self.selection.num_samples
        if self.sampler == "chamfer":
            return self.chamfer.num_samples
        return self.loss.top_m

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        return json.loads(self.model_dump_json())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return cls.model_validate(data)

    def save(self, path: str | Path) -> None:
        """Write as YAML (``.yaml``/``.yml``) or JSON (anything else)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix in (".yaml", ".yml"):
            path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        else:
            path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")


#: Config key naming another config file (relative to this one) to start from.
BASE_KEY = "base"


def _deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_tree(path: Path, depth: int = 0) -> dict[str, Any]:
    if depth > 8:
        raise ValueError(f"config {path}: '{BASE_KEY}' chain too deep")
    text = path.read_text()
    data = (yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)) or {}
    base = data.pop(BASE_KEY, None)
    if base is not None:
        data = _deep_merge(_read_tree(path.parent / base, depth + 1), data)
    return data


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read a YAML or JSON config; a ``base: other.yaml`` key starts from that file
    (nested sections merge key by key); ``overrides`` maps dotted keys to values."""
    data = _read_tree(Path(path))
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return TrainConfig.from_dict(data)
