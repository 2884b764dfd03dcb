"""The training loop: checkpoints with exact resume, JSON-lines logs, a progress bar,
PNG plots, fixed seeds, and DistributedDataParallel over gloo (``torchrun``).

Everything random is a pure function of (seed, step, rank) - the batch order
(``train_data.stream_indices``), the augmentation, the single-point candidates and the
selection sampler's relaxation noise - so a run resumed from a checkpoint (model,
optimiser, scheduler, step; RNG states are saved and restored too) continues exactly as
the uninterrupted run would have.

Output directory layout::

    config.yaml           the typed config of the run
    log.jsonl             {"kind": "train" | "val", "step": ..., ...} one per line
    last.pt, best.pt      the latest checkpoint, the best by ``best_metric`` on validation
    step_000200.pt ...    the last ``KEEP_CHECKPOINTS`` periodic checkpoints
    loss.png, precision_recall_val.png
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from model_export.config import OptimConfig, TrainConfig
from model_export.evaluate import evaluate_network, network_rows
from model_export.losses import total_loss
from model_export.metrics import precision_recall_curve
from model_export.nets.grasp_net import GraspTrainModule
from model_export.nets.pointnet2 import CONTEXT_CHANNELS
from model_export.nets.samplers import relaxation_bound
from model_export.plots import plot_loss_curves, plot_precision_recall
from model_export.train_data import (
    CachedPoints,
    SceneSource,
    batch_context,
    collate,
    open_source,
    positive_threshold,
    step_rng,
    stream_indices,
)

logger = logging.getLogger(__name__)

#: Periodic checkpoints kept on disk (besides last.pt and best.pt).
KEEP_CHECKPOINTS = 3
CONFIG_FILE = "config.yaml"
LOG_FILE = "log.jsonl"
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
#: Independent random streams drawn per (step, rank).
BATCH_STREAM, NOISE_STREAM = 0, 1


@dataclass
class TrainResult:
    step: int
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    train_terms: dict[str, float] = field(default_factory=dict)
    val_metrics: dict[str, float] = field(default_factory=dict)
    mean_step_time_s: float = float("nan")


def init_distributed() -> tuple[int, int, bool]:
    """(rank, world size, whether this call created the process group) from torchrun's
    environment; a plain process is rank 0 of 1."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, False
    dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size(), True


def build_optimizer(params, cfg: OptimConfig) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum,
                               weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig):
    """Linear warm-up, then cosine decay to ``min_lr_ratio`` of the rate at ``steps``."""
    warmup, total, floor = cfg.optim.warmup_steps, cfg.steps, cfg.optim.min_lr_ratio

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _rng_states() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate()}


def _restore_rng(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])


def _card_facts(source: SceneSource) -> dict[str, Any]:
    """What the export manifest takes from the dataset card, when it has it."""
    card = getattr(source, "card", {}) or {}
    facts: dict[str, Any] = {"quality_threshold": positive_threshold(source)}
    if "cup_radius_m" in card:
        facts["cup_radius_m"] = float(card["cup_radius_m"])
    if isinstance(card.get("preprocess"), dict):
        facts["preprocess"] = card["preprocess"]
    return facts


def save_checkpoint(path: Path, module: GraspTrainModule, optimizer, scheduler, cfg: TrainConfig,
                    step: int, extra: dict[str, Any]) -> None:
    """Atomically write a checkpoint (a temporary file renamed into place)."""
    payload = {
        "config": cfg.to_dict(),
        "model": module.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": _rng_states(),
        "step": step,
        **extra,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _bundle_state(path: str | Path, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """The network of model bundle ``path`` as a train-module state dict, its folded norms
    calibrated on the run's own training scenes (``model_export.import_bundle``)."""
    from model_export.export import ExportError, scenes_from_records
    from model_export.import_bundle import (
        DEFAULT_CALIBRATION_SCENES,
        checkpoint_payload,
        import_bundle,
    )

    # The main root's scenes (synthetic), not the extra roots' recorded frames.
    source = open_source(cfg, cfg.data.train_split,
                         root=cfg.data.root if cfg.data.kind == "shards" else None)
    scenes = scenes_from_records((source[i] for i in range(len(source))),
                                 cfg.backbone.num_points, DEFAULT_CALIBRATION_SCENES)
    try:
        result = import_bundle(path, scenes)
    except ExportError as exc:
        raise ValueError(f"init_from {path}: {exc}") from exc
    state: dict[str, torch.Tensor] = checkpoint_payload(result)["model"]
    return state


#: The stem's first layer: the only tensor whose input width the object context changes.
STEM_WEIGHT = "net.backbone.stem.linears.0.weight"


def _widened_stem(own: dict[str, torch.Tensor], saved: dict[str, torch.Tensor]
                  ) -> dict[str, torch.Tensor]:
    """The stem's first weight of a network without the object-context input, widened to a
    run with it: the saved columns first (xyz, normals: the stem's input order), zeros
    for the context channels, so the run starts at the saved network's function and
    learns from there how to use the context."""
    mine, theirs = own.get(STEM_WEIGHT), saved.get(STEM_WEIGHT)
    if (mine is None or theirs is None or mine.ndim != 2 or theirs.ndim != 2
            or mine.shape[0] != theirs.shape[0]
            or mine.shape[1] - theirs.shape[1] != CONTEXT_CHANNELS):
        return {}
    widened = torch.zeros_like(mine)
    widened[:, :theirs.shape[1]] = theirs
    return {STEM_WEIGHT: widened}


def initialise_from(module: GraspTrainModule, path: str | Path, cfg: TrainConfig | None = None
                    ) -> int:
    """Copy into ``module`` every tensor of checkpoint ``path`` whose name and shape
    match (``TrainConfig.init_from``); returns how many were copied. A run with the
    object-context input starts from a network without it: the stem's first weight
    gets zero columns for the context (``_widened_stem``), the same function at step 0.

    ``path`` may also be a model bundle directory: its network is rebuilt from the graph
    (``model_export.import_bundle``, calibrated on ``cfg``'s training scenes) and must be
    the run's network, tensor for tensor.

    Raises:
        ValueError: a part the run freezes would not be wholly copied, so it would stay
            frozen at random weights; or a bundle's network is not the run's.
    """
    from model_export.import_bundle import NET_PREFIX, is_bundle

    bundle = is_bundle(path)
    if bundle:
        if cfg is None:
            raise ValueError(f"init_from {path}: a model bundle needs the run's config")
        saved = _bundle_state(path, cfg)
    else:
        saved = torch.load(path, map_location="cpu", weights_only=False)["model"]
    own = module.state_dict()
    matching = {k: v for k, v in saved.items() if k in own and own[k].shape == v.shape}
    matching.update(_widened_stem(own, saved))
    if bundle:
        differ = [k for k in own if k.startswith(NET_PREFIX) and k not in matching]
        if differ:
            raise ValueError(f"init_from {path}: the run's network differs from the bundle's "
                             f"(its manifest's training_config), e.g. at {differ[0]} "
                             f"({len(differ)} tensors)")
    for part in module.frozen:
        prefix = f"net.{part}."
        missing = [k for k in own if k.startswith(prefix) and k not in matching]
        if missing:
            raise ValueError(f"init_from {path}: frozen part {part!r} lacks {missing[0]} "
                             f"(and {len(missing) - 1} more) with a matching shape")
    module.load_state_dict(matching, strict=False)
    return len(matching)


def validation_metrics(module: GraspTrainModule, cfg: TrainConfig, source: SceneSource
                       ) -> tuple[dict[str, float], tuple[np.ndarray, np.ndarray]]:
    """Flat validation metrics (``classifier_f1``, ``sampler_coverage``, ...) and the
    pooled (scores, labels) for a precision-recall curve."""
    result = evaluate_network(module, cfg, source, cfg.data.max_val_scenes)
    flat = {}
    for row, values in network_rows("val", result).items():
        head = row.split("/", 1)[1]
        for key, value in values.items():
            flat[f"{head}_{key}"] = value
    module.train()
    return flat, (result.pr_scores, result.pr_labels)


def _check_replicas_agree(module: torch.nn.Module) -> None:
    """Raise if DDP replicas ended with different weights (they must stay identical)."""
    flat = torch.cat([p.detach().reshape(-1) for p in module.parameters()]).double()
    low, high = flat.clone(), flat.clone()
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    if not torch.equal(low, high):
        raise RuntimeError("DDP replicas diverged: parameters differ between ranks")


def _local_worker(rank: int, world_size: int, port: int, cfg_dict: dict[str, Any],
                  resume: str | None) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world_size)})
    train(TrainConfig.from_dict(cfg_dict), resume=resume)


def spawn_local(cfg: TrainConfig, world_size: int, resume: str | None = None) -> None:
    """Train with ``world_size`` local processes (DDP over gloo) without torchrun."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_local_worker, args=(world_size, port, cfg.to_dict(), resume), nprocs=world_size,
             join=True)


def _json_line(record: dict[str, Any]) -> str:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in record.items()}
    return json.dumps(clean)


def train(cfg: TrainConfig, resume: str | Path | None = None,
          train_source: SceneSource | None = None,
          val_source: SceneSource | None = None, stop_at_step: int | None = None,
          max_minutes: float | None = None) -> TrainResult:
    """Train ``cfg`` to ``cfg.steps`` steps, resuming from ``resume`` (a checkpoint path,
    or "auto" for ``output_dir/last.pt`` when it exists).

    ``stop_at_step`` / ``max_minutes`` end this session early (a checkpoint is written
    where it stops) without changing the schedule, which always spans ``cfg.steps``; a
    later call with ``resume="auto"`` continues exactly where this one stopped.
    """
    session_start = time.perf_counter()
    rank, world, created_group = init_distributed()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    elif world > 1:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    out_dir = Path(cfg.output_dir)
    is_main = rank == 0
    torch.manual_seed(cfg.seed)
    module = GraspTrainModule(cfg)
    if resume == "auto":
        resume = out_dir / LAST_CHECKPOINT if (out_dir / LAST_CHECKPOINT).is_file() else None
    if resume is None and cfg.init_from is not None:
        copied = initialise_from(module, cfg.init_from, cfg)
        if is_main:
            logger.info("started %d tensors from %s", copied, cfg.init_from)
    optimizer = build_optimizer([p for p in module.parameters() if p.requires_grad], cfg.optim)
    scheduler = build_scheduler(optimizer, cfg)
    start_step, wall_time_s, best_value = 0, 0.0, -math.inf
    if resume is not None:
        checkpoint = torch.load(resume, map_location="cpu", weights_only=False)
        saved = TrainConfig.from_dict(checkpoint["config"])
        if saved.model_copy(update={"steps": cfg.steps}) != cfg:
            logger.warning("resuming %s with a config that differs from the saved one", resume)
        module.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        _restore_rng(checkpoint["rng"])
        start_step = int(checkpoint["step"])
        wall_time_s = float(checkpoint.get("wall_time_s", 0.0))
        best_value = float(checkpoint.get("best_value", -math.inf))
        logger.info("resumed from %s at step %d", resume, start_step)
    model = DistributedDataParallel(module) if world > 1 else module

    if train_source is None:
        train_source = CachedPoints(open_source(cfg, cfg.data.train_split),
                                    cfg.data.cache_scenes)
    if val_source is None and is_main:
        val_source = open_source(cfg, cfg.data.val_split)
    if is_main and len(val_source) == 0:
        logger.warning("validation split %r is empty: no validation, no best.pt",
                       cfg.data.val_split)
    threshold = positive_threshold(train_source)
    facts = _card_facts(train_source)
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(out_dir / CONFIG_FILE)
    log_path = out_dir / LOG_FILE
    n_points = cfg.backbone.num_points
    candidates = cfg.single_point.candidates_per_scene if cfg.single_point.enabled else 0

    previous_best = out_dir / BEST_CHECKPOINT
    result = TrainResult(step=start_step, last_checkpoint=None,
                         best_checkpoint=previous_best if resume and previous_best.is_file()
                         else None)
    bar = tqdm(total=cfg.steps, initial=start_step, disable=not (is_main and cfg.progress_bar),
               dynamic_ncols=True, desc=cfg.name)
    step_times: list[float] = []
    window_start, window_steps = time.perf_counter(), 0
    module.train()
    for step in range(start_step, cfg.steps):
        t0 = time.perf_counter()
        rng = step_rng(cfg.seed, step, rank, BATCH_STREAM)
        indices = stream_indices(step, rank, world, cfg.batch_size, len(train_source), cfg.seed)
        batch = collate([train_source[i] for i in indices], threshold, rng, cfg.data, candidates)
        noise, gamma = None, 0.0
        if cfg.sampler == "selection":
            gamma = relaxation_bound(step, cfg.selection.relaxation_base,
                                     cfg.selection.relaxation_decay_steps)
            gen = torch.Generator().manual_seed(
                int(step_rng(cfg.seed, step, rank, NOISE_STREAM).integers(2**62)))
            noise = torch.rand(cfg.batch_size, cfg.selection.num_samples, n_points,
                               generator=gen) * gamma
        outputs = model(batch.points, batch.normals, noise, batch.candidates,
                        context=batch_context(batch, cfg))
        loss, terms = total_loss(outputs, batch.quality, batch.labels, cfg,
                                 batch.candidate_labels, batch.com_offset, batch.com_mask,
                                 batch.weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.optim.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        done = step + 1
        elapsed = time.perf_counter() - t0
        wall_time_s += elapsed
        step_times.append(elapsed)
        window_steps += 1
        result.step, result.train_terms = done, terms
        bar.update(1)
        bar.set_postfix(loss=f"{terms['loss']:.4f}")
        final = done == cfg.steps
        out_of_time = max_minutes is not None and (
            time.perf_counter() - session_start) > 60.0 * max_minutes
        if world > 1 and max_minutes is not None:
            flag = torch.tensor([float(out_of_time)])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out_of_time = bool(flag.item())
        stopping = out_of_time or (stop_at_step is not None and done >= stop_at_step)
        if is_main and (done % cfg.log_every == 0 or final):
            record = {"kind": "train", "step": done, **terms,
                      "lr": scheduler.get_last_lr()[0], "gamma": gamma,
                      "step_time_s": (time.perf_counter() - window_start) / window_steps,
                      "scenes_seen": done * cfg.batch_size * world}
            with log_path.open("a") as fh:
                fh.write(_json_line(record) + "\n")
            window_start, window_steps = time.perf_counter(), 0
        if is_main and val_source is not None and len(val_source) > 0 and (
                done % cfg.eval_every == 0 or final or stopping):
            val, (scores, labels) = validation_metrics(module, cfg, val_source)
            result.val_metrics = val
            with log_path.open("a") as fh:
                fh.write(_json_line({"kind": "val", "step": done, **val}) + "\n")
            if cfg.best_metric not in val:
                raise ValueError(f"best_metric {cfg.best_metric!r} is not a validation figure "
                                 f"of this run; it has: {', '.join(sorted(val))}")
            value = val[cfg.best_metric]
            precision, recall, _ = precision_recall_curve(scores, labels)
            plot_precision_recall({f"step {done}": (precision, recall)},
                                  out_dir / "precision_recall_val.png")
            if math.isfinite(value) and value > best_value:
                best_value = value
                result.best_checkpoint = out_dir / BEST_CHECKPOINT
                save_checkpoint(result.best_checkpoint, module, optimizer, scheduler, cfg, done,
                                {**facts, "wall_time_s": wall_time_s, "best_value": best_value,
                                 "metrics": val})
        if done % cfg.checkpoint_every == 0 or final or stopping:
            if is_main:
                extra = {**facts, "wall_time_s": wall_time_s, "best_value": best_value,
                         "scenes_seen": done * cfg.batch_size * world,
                         "metrics": result.val_metrics}
                periodic = out_dir / f"step_{done:06d}.pt"
                save_checkpoint(periodic, module, optimizer, scheduler, cfg, done, extra)
                save_checkpoint(out_dir / LAST_CHECKPOINT, module, optimizer, scheduler, cfg,
                                done, extra)
                result.last_checkpoint = out_dir / LAST_CHECKPOINT
                for old in sorted(out_dir.glob("step_*.pt"))[:-KEEP_CHECKPOINTS]:
                    old.unlink()
            if world > 1:
                dist.barrier()
        if stopping and not final:
            logger.info("stopping this session at step %d of %d", done, cfg.steps)
            break
    bar.close()
    if world > 1:
        _check_replicas_agree(module)
    if step_times:
        result.mean_step_time_s = float(np.mean(step_times))
    if is_main:
        plot_loss_curves(log_path, out_dir / "loss.png")
    if created_group:
        # Tear down together: a rank that leaves while rank 0 still writes its plots can
        # abort in gloo's teardown ("terminate called without an active exception").
        dist.barrier()
        dist.destroy_process_group()
    return result
