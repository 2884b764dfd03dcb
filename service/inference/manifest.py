"""The model bundle: ``model.onnx`` beside a ``manifest.json`` that describes it.

A bundle is a directory written by ``model_export.export``. The manifest names the
model, pins the ONNX file by sha256, states the graph's input and output tensors, and
carries everything the service needs to feed the network exactly as it was trained:
the point count, the preprocessing parameters, the cup radius and the score threshold.
``load_bundle`` refuses a bundle whose file does not match its hash or whose graph does
not have the inputs and outputs the manifest promises, so a server never reports ready
with a model other than the one it claims to serve.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.errors import ModelError
from service.inference.session import GraspSession, SessionConfig, TensorSignature

logger = logging.getLogger(__name__)

#: File names inside a bundle directory.
MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"
MODEL_CARD_FILE = "MODEL_CARD.md"

#: Version of the manifest layout; bump on incompatible changes.
MANIFEST_FORMAT_VERSION = 1

#: The network's fixed tensor names (the I/O contract of ``GraspNet.forward``).
INPUT_POINTS = "points"
INPUT_NORMALS = "normals"
OUTPUT_POINT_SCORES = "point_scores"
OUTPUT_SAMPLE_INDICES = "sample_indices"
OUTPUT_SAMPLE_SCORES = "sample_scores"
#: Optional third input of a network trained with object context (B, N, C) float32:
#: ``service.scene.context.object_context`` of the same points.
INPUT_CONTEXT = "context"
INPUT_NAMES = (INPUT_POINTS, INPUT_NORMALS)
INPUT_NAMES_WITH_CONTEXT = (INPUT_POINTS, INPUT_NORMALS, INPUT_CONTEXT)
OUTPUT_NAMES = (OUTPUT_POINT_SCORES, OUTPUT_SAMPLE_INDICES, OUTPUT_SAMPLE_SCORES)

_HASH_CHUNK_BYTES = 1 << 20


class BundleError(ModelError):
    """A model bundle cannot be served: missing, malformed, tampered or mismatched."""


class ManifestError(BundleError):
    """``manifest.json`` is missing or does not follow the manifest schema."""


class IntegrityError(BundleError):
    """``model.onnx`` is not the file the manifest's sha256 pins."""


class SignatureMismatchError(BundleError):
    """The ONNX graph's inputs or outputs differ from the manifest's."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=(), frozen=True)


class TensorSpec(_Strict):
    """One graph input or output: name, element type and shape (ints; strings = dynamic)."""

    name: str
    dtype: str = Field(description="numpy name of the element type: 'float32', 'int64', ...")
    shape: list[int | str]

    def as_signature(self) -> TensorSignature:
        return TensorSignature(self.name, self.dtype, tuple(self.shape))


class ParityReport(_Strict):
    """How closely onnxruntime reproduced torch when the bundle was exported."""

    scenes: int = Field(ge=1)
    source: str = Field(description="Where the scenes came from: 'dataset:<split>' or 'synthetic'.")
    max_abs_point_score_diff: float
    max_abs_sample_score_diff: float
    sample_indices_equal: bool
    tolerance: float


class Manifest(_Strict):
    """Everything ``model.onnx`` needs to be served as it was trained."""

    format_version: int = MANIFEST_FORMAT_VERSION
    name: str = Field(min_length=1)
    version: str = Field(min_length=1)
    created: str = Field(description="UTC time of export, ISO 8601.")
    file: str = Field(default=MODEL_FILE, pattern=r"^[A-Za-z0-9._-]+\.onnx$",
                      description="The ONNX file's name inside the bundle directory.")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    num_points: int = Field(gt=0, description="Points per network input (N).")
    num_samples: int = Field(gt=0, description="Points the sampler returns (M).")
    preprocess: dict[str, Any] = Field(
        description="service.geometry.preprocess.PreprocessParams.to_dict() used in training."
    )
    cup_radius_m: float = Field(gt=0.0)
    positive_threshold: float = Field(
        ge=0.0, le=1.0, description="Score at or above which the network calls a point graspable."
    )
    label_quality_threshold: float | None = Field(
        default=None, description="Quality (seal x wrench) at or above which a training label "
        "was positive (METHOD.md section 7)."
    )
    training_config: dict[str, Any]
    training_config_sha256: str
    dataset_card_sha256: str | None = None
    metrics: dict[str, float] = Field(default_factory=dict)
    metrics_source: str | None = Field(
        default=None, description="Where ``metrics`` come from (evaluation file and split, "
        "or the checkpoint's last validation)."
    )
    baseline_metrics: dict[str, float] = Field(
        default_factory=dict,
        description="The analytic policy's metrics on the same evaluation split, for comparison.",
    )
    opset: int
    onnxruntime_version: str
    torch_version: str
    parity: ParityReport
    exporter: dict[str, Any] = Field(default_factory=dict)
    training: dict[str, Any] = Field(
        default_factory=dict, description="Checkpoint facts: steps, epochs, wall time."
    )
    context: dict[str, Any] | None = Field(
        default=None, description="The object-context input, when the graph takes one: "
        "its definition's version, channel count and channel names "
        "(service.scene.context)."
    )

    @property
    def takes_context(self) -> bool:
        """Whether the graph declares the third input ``context``."""
        return any(spec.name == INPUT_CONTEXT for spec in self.inputs)

    def to_json(self) -> str:
        data = self.model_dump(mode="json")
        if data.get("context") is None:
            # A graph without context writes the same manifest as before the field existed.
            data.pop("context", None)
        return json.dumps(data, indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str) -> Manifest:
        return cls.model_validate_json(text)


@dataclass(frozen=True)
class ModelBundle:
    """A verified, loaded model: its manifest, its directory and a warmed-up session."""

    manifest: Manifest
    directory: Path
    session: GraspSession

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def sha256(self) -> str:
        return self.manifest.sha256


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(_HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def canonical_json_sha256(obj: Any) -> str:
    """sha256 of ``obj`` as canonical JSON (sorted keys, no spaces): a config's identity."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return sha256_bytes(text.encode("utf-8"))


def read_manifest(directory: Path) -> Manifest:
    """Parse ``directory/manifest.json``; raises ``ManifestError`` with the reason."""
    path = Path(directory) / MANIFEST_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ManifestError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        return Manifest.from_json(text)
    except ValidationError as exc:
        raise ManifestError(f"{path} does not follow the manifest schema: {exc}") from exc


def verify_signature(manifest: Manifest, session: GraspSession) -> None:
    """Raise ``SignatureMismatchError`` unless the graph's I/O equal the manifest's."""
    problems: list[str] = []
    for kind, promised, actual in (
        ("input", manifest.inputs, session.inputs),
        ("output", manifest.outputs, session.outputs),
    ):
        want = [spec.as_signature() for spec in promised]
        have = list(actual)
        if [s.name for s in want] != [s.name for s in have]:
            problems.append(
                f"{kind} names {[s.name for s in have]} != manifest {[s.name for s in want]}"
            )
            continue
        for w, h in zip(want, have, strict=True):
            if w.dtype != h.dtype:
                problems.append(f"{kind} '{w.name}' dtype {h.dtype} != manifest {w.dtype}")
            if tuple(w.shape) != tuple(h.shape):
                problems.append(
                    f"{kind} '{w.name}' shape {list(h.shape)} != manifest {list(w.shape)}"
                )
    names_in = tuple(s.name for s in manifest.inputs)
    names_out = tuple(s.name for s in manifest.outputs)
    if names_in not in (INPUT_NAMES, INPUT_NAMES_WITH_CONTEXT) or names_out != OUTPUT_NAMES:
        problems.append(
            f"the service runs graphs with inputs {list(INPUT_NAMES)} (or "
            f"{list(INPUT_NAMES_WITH_CONTEXT)}) and outputs {list(OUTPUT_NAMES)}; manifest "
            f"has {list(names_in)} -> {list(names_out)}"
        )
    if names_in == INPUT_NAMES_WITH_CONTEXT and manifest.context is None:
        problems.append("the graph takes a context input, but the manifest does not say "
                        "which (its 'context' entry is missing)")
    if problems:
        raise SignatureMismatchError("; ".join(problems))


def load_bundle(directory: str | Path, config: SessionConfig | None = None) -> ModelBundle:
    """Load, verify and warm up the bundle in ``directory``.

    Order matters: the manifest is parsed, the model's bytes are read once and hashed,
    the session is built from those same bytes (so the file cannot change between the
    check and the load), the graph's I/O are compared with the manifest, and one
    warm-up inference runs. Any failure raises a ``BundleError`` subclass whose message
    says what was wrong and where.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    model_path = directory / manifest.file
    try:
        model_bytes = model_path.read_bytes()
    except OSError as exc:
        raise IntegrityError(f"cannot read {model_path}: {exc.strerror or exc}") from exc
    digest = sha256_bytes(model_bytes)
    if digest != manifest.sha256:
        raise IntegrityError(
            f"{model_path} has sha256 {digest}, but {directory / MANIFEST_FILE} pins "
            f"{manifest.sha256}: the model file was modified or replaced; refusing to load it"
        )
    try:
        session = GraspSession(model_bytes, config or SessionConfig())
    except Exception as exc:  # onnxruntime raises its own unexported exception types
        raise BundleError(f"onnxruntime cannot load {model_path}: {exc}") from exc
    verify_signature(manifest, session)
    warmup_ms = session.warm_up(manifest.num_points)
    logger.info(
        "loaded model %s version %s sha256 %s from %s (%d points, warm-up %.1f ms)",
        manifest.name, manifest.version, manifest.sha256[:12], directory,
        manifest.num_points, warmup_ms,
    )
    return ModelBundle(manifest=manifest, directory=directory, session=session)
