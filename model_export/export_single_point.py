"""Export the single-point scorer of a training checkpoint to a verified ONNX bundle.

The bundle (``service.inference.single_point``) goes beside the grasp network, as
``<model bundle>/single_point/``, and serves ``POST /v1/score``'s learned ``score``.
Same conventions as ``model_export.export``: one self-contained ``model.onnx``, written
only after onnxruntime reproduces torch on held-out scenes (every probability within
``PARITY_TOLERANCE``, torch breaking neighbour ties as ONNX TopK does; with the
exporter's optimiser, else without it, else with exact distances), a
``manifest.json`` pinning it by sha256, and a ``MODEL_CARD.md``.

    python -m model_export.export_single_point --checkpoint runs/single-point/best.pt \\
        --out service/models/default/single_point --data data/scenes3 --split val
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import onnxruntime as ort
import torch

from model_export.export import (
    BUNDLE_FILE_MODE,
    DATASET_CARD_FILE,
    EXPORT_OPSET,
    PARITY_SEED,
    PARITY_TOLERANCE,
    ExportError,
    ParityError,
    _single_file_model_bytes,
)
from model_export.nets.pointnet2 import exact_distances, lowest_index_ties
from service.inference.manifest import TensorSpec, canonical_json_sha256, sha256_bytes, sha256_file
from service.inference.single_point import (
    INPUT_CANDIDATES,
    INPUT_NORMALS,
    INPUT_POINTS,
    OUTPUT_SCORES,
    SINGLE_POINT_INPUTS,
    SinglePointManifest,
    SinglePointParity,
    load_single_point,
)

logger = logging.getLogger(__name__)

#: Query slots of the exported graph: POST /v1/score's most points per request.
NUM_QUERIES = 256
DEFAULT_NAME = "suction-single-point"
PARITY_SCENES = 8


class ProbabilityScorer(torch.nn.Module):
    """The trained ``SinglePointScorer`` with its sigmoid: probabilities out."""

    def __init__(self, scorer: torch.nn.Module) -> None:
        super().__init__()
        self.scorer = scorer

    def forward(self, points: torch.Tensor, normals: torch.Tensor,
                candidates: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.scorer(points, normals, candidates))


def parity_inputs(records: list[Any], num_points: int, seed: int = PARITY_SEED
                  ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(points, normals (N + Q, 3), candidates (Q,)) per record: its network input, then
    ``NUM_QUERIES`` of its own points appended as queries, as the service feeds it."""
    rng = np.random.default_rng(seed)
    out = []
    for record in records:
        points = np.asarray(record.points_base_m, dtype=np.float32)[:num_points]
        normals = np.asarray(record.normals_base, dtype=np.float32)[:num_points]
        if len(points) < num_points:
            continue
        picks = rng.integers(0, num_points, NUM_QUERIES)
        out.append((np.concatenate([points, points[picks]]),
                    np.concatenate([normals, normals[picks]]),
                    num_points + np.arange(NUM_QUERIES, dtype=np.int64)))
    return out


def export_graph(model: torch.nn.Module, num_points: int, optimize: bool) -> bytes:
    total = num_points + NUM_QUERIES
    gen = torch.Generator().manual_seed(PARITY_SEED)
    examples = (torch.rand((1, total, 3), generator=gen) * 0.25,
                torch.nn.functional.normalize(torch.randn((1, total, 3), generator=gen), dim=-1),
                (num_points + torch.arange(NUM_QUERIES))[None])
    with contextlib.redirect_stdout(io.StringIO()), torch.no_grad():
        try:
            program = torch.onnx.export(
                model, examples, f=None, dynamo=True, external_data=False, optimize=optimize,
                opset_version=EXPORT_OPSET, input_names=list(SINGLE_POINT_INPUTS),
                output_names=[OUTPUT_SCORES], verbose=False)
        except Exception as exc:  # the exporter raises many unrelated types
            raise ExportError(f"torch.onnx.export failed: {exc}") from exc
    return _single_file_model_bytes(program)


def check_parity(model: torch.nn.Module, onnx_bytes: bytes,
                 inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float:
    """Largest |torch - onnxruntime| probability; raises ``ParityError`` past tolerance."""
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    for points, normals, candidates in inputs:
        with torch.no_grad(), lowest_index_ties():
            ref = model(torch.from_numpy(points)[None], torch.from_numpy(normals)[None],
                        torch.from_numpy(candidates)[None])[0].numpy()
        (got,) = session.run([OUTPUT_SCORES], {INPUT_POINTS: points[None],
                                               INPUT_NORMALS: normals[None],
                                               INPUT_CANDIDATES: candidates[None]})
        if not (np.all(np.isfinite(ref)) and np.all(np.isfinite(got))):
            raise ParityError("non-finite probabilities")
        worst = max(worst, float(np.max(np.abs(ref - got[0]))))
    if worst > PARITY_TOLERANCE:
        raise ParityError(f"probability difference {worst:.3g} > {PARITY_TOLERANCE:g}")
    return worst


def _specs(onnx_bytes: bytes) -> tuple[list[TensorSpec], list[TensorSpec]]:
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    kinds = {"tensor(float)": "float32", "tensor(int64)": "int64"}

    def spec(arg: Any) -> TensorSpec:
        return TensorSpec(name=arg.name, dtype=kinds.get(arg.type, arg.type),
                          shape=list(arg.shape))

    return ([spec(a) for a in session.get_inputs()], [spec(a) for a in session.get_outputs()])


def export_single_point(checkpoint_path: Path, out_dir: Path, data_root: Path | None,
                        split: str = "val", name: str = DEFAULT_NAME) -> SinglePointManifest:
    """Export, check parity, write and reload the bundle; returns its manifest. Parity
    runs on ``data_root``/``split`` scenes, or on synthetic clouds without a data root."""
    from model_export.dataset import ShardDataset
    from model_export.evaluate import load_module
    from model_export.export import synthetic_scenes
    from service.geometry.preprocess import PreprocessParams

    module, cfg, checkpoint = load_module(checkpoint_path)
    if module.single_point is None:
        raise ExportError(f"{checkpoint_path} has no single-point scorer")
    model = ProbabilityScorer(module.single_point).eval()
    num_points = cfg.backbone.num_points
    records: list[Any]
    if data_root is not None:
        dataset = ShardDataset(data_root, split)
        records = [dataset[i] for i in range(min(len(dataset), PARITY_SCENES))]
        source = f"dataset:{split}"
        card: dict[str, Any] = dict(dataset.card)
        card_path: Path | None = data_root / DATASET_CARD_FILE
        if card_path is not None and card_path.is_file():
            card = json.loads(card_path.read_text())
        else:
            card_path = None
    else:
        records = [SimpleNamespace(points_base_m=s.points_m, normals_base=s.normals)
                   for s in synthetic_scenes(num_points, PARITY_SCENES)]
        source, card, card_path = "synthetic", {}, None
    inputs = parity_inputs(records, num_points)
    if not inputs:
        raise ExportError(f"no parity scenes with {num_points} points ({source})")
    errors, chosen = [], None
    for exact in (False, True):
        for optimize in (True, False):
            with exact_distances() if exact else contextlib.nullcontext():
                onnx_bytes = export_graph(model, num_points, optimize)
                try:
                    worst = check_parity(model, onnx_bytes, inputs)
                except ParityError as exc:
                    errors.append(f"optimize={optimize} exact={exact}: {exc}")
                    continue
            chosen = (onnx_bytes, worst, optimize, exact)
            break
        if chosen is not None:
            break
    if chosen is None:
        raise ParityError(" | ".join(errors))
    onnx_bytes, worst, optimize, exact = chosen
    preprocess = PreprocessParams.from_dict(dict(card.get("preprocess") or {})).to_dict() \
        if card.get("preprocess") else PreprocessParams(num_points=num_points).to_dict()
    preprocess["num_points"] = num_points
    metrics = {k[len("val.single_point_"):]: float(v)
               for k, v in (checkpoint.get("metrics") or {}).items()
               if k.startswith("val.single_point_") and isinstance(v, int | float)}
    if not metrics:
        metrics = {k[len("single_point_"):]: float(v)
                   for k, v in (checkpoint.get("metrics") or {}).items()
                   if k.startswith("single_point_") and isinstance(v, int | float)}
    ins, outs = _specs(onnx_bytes)
    created = datetime.now(UTC)
    digest = sha256_bytes(onnx_bytes)
    sp = cfg.single_point
    manifest = SinglePointManifest(
        name=name, version=f"{created:%Y.%m.%d}-{digest[:8]}",
        created=created.isoformat(timespec="seconds"), sha256=digest, inputs=ins,
        outputs=outs, num_points=num_points, num_queries=NUM_QUERIES,
        patch_points=sp.patch_points, patch_radius_m=sp.patch_radius_m,
        neighbourhood_radius_m=sp.neighbourhood_radius_m, preprocess=preprocess,
        cup_radius_m=float(card.get("cup_radius_m") or 0.01),
        training_config=cfg.to_dict(), training_config_sha256=canonical_json_sha256(
            cfg.to_dict()),
        dataset_card_sha256=(sha256_file(card_path) if card_path is not None
                             else canonical_json_sha256(card) if card else None),
        metrics=metrics,
        metrics_source=(f"the checkpoint's last validation pass (split "
                        f"`{cfg.data.val_split}`, step {checkpoint.get('step', '?')})"),
        opset=EXPORT_OPSET, onnxruntime_version=ort.__version__,
        torch_version=torch.__version__,
        parity=SinglePointParity(scenes=len(inputs), source=source,
                                 max_abs_score_diff=worst, tolerance=PARITY_TOLERANCE),
        training={"step": checkpoint.get("step"), "optimized_graph": optimize,
                  "exact_distances": exact},
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    card_text = render_card(manifest)
    for file_name, payload in (("model.onnx", onnx_bytes), ("MODEL_CARD.md", card_text.encode()),
                               ("manifest.json", (manifest.model_dump_json(indent=2) + "\n")
                                .encode())):
        with tempfile.NamedTemporaryFile(dir=out_dir, delete=False) as handle:
            handle.write(payload)
        Path(handle.name).chmod(BUNDLE_FILE_MODE)
        Path(handle.name).replace(out_dir / file_name)
    load_single_point(out_dir)  # the service's own verification, before reporting success
    return manifest


def render_card(manifest: SinglePointManifest) -> str:
    metrics = ", ".join(f"{k} {v:.3f}" for k, v in sorted(manifest.metrics.items())) or "none"
    return (
        f"# {manifest.name} {manifest.version}\n\n"
        "The single-point scorer (METHOD.md §5, thesis §6.1.1) that answers `score` in "
        "`POST /v1/score`: the probability that a suction at one given point seals and "
        "holds, from a PointNet over its local patch "
        f"({manifest.patch_points} nearest points within {manifest.patch_radius_m} m).\n\n"
        f"- sha256 `{manifest.sha256}`; opset {manifest.opset}; parity against torch on "
        f"{manifest.parity.scenes} scenes ({manifest.parity.source}): max |Δp| "
        f"{manifest.parity.max_abs_score_diff:.2g} (tolerance {manifest.parity.tolerance:g})\n"
        f"- validation: {metrics} ({manifest.metrics_source})\n"
        f"- input: {manifest.num_points} network-input points + {manifest.num_queries} query "
        "slots, base frame\n\n"
        "Trained briefly on a small synthesised set (configs/single_point.yaml); the analytic "
        "seal / wrench / collision beside it in the same answer is the reference.\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=None,
                        help="shard root for the parity scenes (default: synthetic clouds)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--name", default=DEFAULT_NAME)
    args = parser.parse_args(argv)
    manifest = export_single_point(args.checkpoint, args.out, args.data, args.split, args.name)
    print(f"wrote {args.out}: {manifest.name} {manifest.version} sha256 {manifest.sha256}; "
          f"parity max |dp| {manifest.parity.max_abs_score_diff:.2g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
