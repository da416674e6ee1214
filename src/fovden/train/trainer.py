"""The trainer: Adam + warm-up/cosine schedule, gradient clipping, checkpoints with resume,
CSV log, validation, mixed precision and ``torch.compile`` on CUDA, and DistributedDataParallel.

Run layout (``RUN`` = ``TrainConfig.out``)::

    RUN/config.json      the TrainConfig of the run (+ world size), written at start
    RUN/checkpoint.pt    model + optimizer + scheduler + GradScaler + step + RNG, every K steps
    RUN/log.csv          step, wall time, lr, train loss (total / spatial / temporal), grad norm,
                         validation loss (on validation rows)

Distributed: under ``torchrun`` (env ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``) the process
group is initialised with ``nccl`` on CUDA, ``gloo`` on CPU; the training unroll is wrapped
in :class:`torch.nn.parallel.DistributedDataParallel`; every epoch's clip order is one seeded
permutation sharded by rank (:func:`epoch_indices`, like ``DistributedSampler``); only rank 0
validates and writes checkpoints and logs. ``--batch-size`` is per process.

Verified on this project's CPU-only machine: fp32 training, DDP with gloo (``tests/test_ddp.py``).
Written but **unverified** (no GPU was available): the CUDA paths - ``--amp bf16|fp16``
(autocast, GradScaler for fp16), ``--compile`` and DDP with nccl.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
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
import torch.nn as nn

from ..errors import CheckpointError, FovdenError
from ..model.network import (MultiScaleDenoiser, NetworkConfig, load_checkpoint, read_checkpoint, save_checkpoint,
                             with_band_gain, with_history_length, with_input_std)
from ..report_format import format_number
from .data import SequenceClips, find_sequences
from .losses import LossConfig, clip_loss
from .unroll import FrameInputs, unroll

CHECKPOINT_NAME = "checkpoint.pt"
#: the weights of the best validation loss so far (the stop rule's pick)
BEST_NAME = "best.pt"
LOG_NAME = "log.csv"
CONFIG_NAME = "config.json"
AMP_MODES = ("none", "bf16", "fp16")


# ----------------------------------------------------------------------------- configuration

@dataclass
class TrainConfig:
    """One training run; saved to ``RUN/config.json`` and inside every checkpoint."""

    data: str                          # a sequence directory or a folder of them
    out: str                           # run folder
    val: str | None = None             # validation sequences (same forms as data)
    steps: int = 2000                  # optimizer steps in total (a resumed run continues to it)
    batch_size: int = 2                # clips per step and process
    crop: int = 128                    # square crop, px (issue #4: "e.g. 128 px"); 0 = whole frames
    frames: int = 6                    # clip length T (issue #4: T >= 6)
    lr: float = 1e-3                   # Adam peak learning rate (Kingma & Ba 2015)
    warmup_steps: int = 100            # linear warm-up, then cosine decay (Loshchilov & Hutter 2017)
    min_lr_ratio: float = 0.05         # cosine floor as a fraction of lr
    grad_clip: float = 1.0             # max global gradient L2 norm (fireflies give rare spikes)
    device: str | None = None          # "cpu" / "cuda"; None = cuda if available
    workers: int = 0                   # DataLoader worker processes (0: the frame cache persists across epochs)
    val_every: int = 250               # validation every M steps (0 = only at the end)
    ckpt_every: int = 100              # checkpoint every K steps (and at the end)
    keep_every: int = 0                # also keep step K, 2K, ..'s weights as RUN/stepN.pt (0: none)
    log_every: int = 10                # CSV row every this many steps
    val_clips: int = 8                 # validation clips (centre crops, non-overlapping)
    val_crop: int = 128                # validation crop, px (0 = whole frames)
    val_frames: int | None = None      # validation clip length (None: the training clip length)
    seed: int = 0
    amp: str = "none"                  # "none" | "bf16" | "fp16" (CUDA only)
    compile: bool = False              # torch.compile the network (CUDA only)
    threads: int | None = None         # torch intra-op threads (None = torch's default)
    cache_frames: int = 2000           # decoded frames cached per process (about 4 MB each at 256^2)
    detach_history: bool = False       # truncate back-propagation through the recurrent history
    channels_last: bool = True         # NHWC weights: 2-3x faster small convolutions with oneDNN on CPU
    freeze_scales: tuple[int, ...] = ()  # scales (1 = finest) whose UNet is not updated (fine-tuning)
    detach_coarse: bool = False        # each scale learns only from its own loss (MultiScaleDenoiser.forward)
    init: str | None = None            # weights to start a new run from (fine-tuning): fresh optimizer and schedule
    demodulation: str | None = None    # "per-scale" | "legacy": NetworkConfig.demodulate_per_scale, also
                                       # over --init's weights; None = the network's own
    history_length: bool | None = None # NetworkConfig.history_length; True over --init weights without it
                                       # adds the channel with zero weights (network.with_history_length:
                                       # the same outputs to start from); None = the network's own
    blank_albedo: bool | None = None   # NetworkConfig.unmodulated_blank_albedo, also over --init's weights
    accumulate_input: bool | None = None   # NetworkConfig.accumulate_input, also over --init's weights
                                       # (the same shapes: the UNets then filter the accumulated input)
    energy_window: int | None = None   # NetworkConfig.energy_window (0: off), also over --init's weights
                                       # (no new weights); None = the network's own
    energy_window_coarsest: int | None = None   # NetworkConfig.energy_window_coarsest, likewise
    input_std: bool | None = None      # NetworkConfig.input_std; True over --init weights without it adds
                                       # the accum.relstd input with zero weights (network.with_input_std)
    domain_mask: bool | None = None    # NetworkConfig.domain_mask (no weights: it only masks the kernels);
                                       # None: the --init / resumed weights' setting (new networks: on)
    exposure_key: float | None = None  # NetworkConfig.exposure_key (no weights; 0: off); None: the --init /
                                       # resumed weights' setting (new networks: 0.18)
    band_gain: bool | None = None      # NetworkConfig.band_gain; True over --init weights without it adds
                                       # the output with zero weights (network.with_band_gain: b = 0.953
                                       # to start from); None = the network's own
    thin_input: float = 0.0            # probability that a training clip's colour is thinned (data.thin_samples)
    thin_keep_min: float = 0.25        # the thinned clip's keep probability ~ U(thin_keep_min, 1)
    augment_exposure: float = 0.0      # stops: colour and reference of a training clip scaled by 2**U(-E, E)
    augment_colour: bool = False       # RGB of colour, albedo, reference permuted per training clip
    stop_patience: int = 0             # stop after this many validations without a gain (0: run to --steps)
    stop_min_delta: float = 0.005      # a "gain" lowers the best validation loss by this fraction
    network: NetworkConfig = field(default_factory=NetworkConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["network"] = self.network.to_dict()
        d["loss"] = self.loss.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        data = dict(data)
        data["network"] = NetworkConfig.from_dict(data.get("network", {}))
        data["loss"] = LossConfig(**data.get("loss", {}))
        data["freeze_scales"] = tuple(data.get("freeze_scales", ()))
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def check(self) -> None:
        """Raise :class:`FovdenError` for values that cannot work."""
        for name in ("steps", "batch_size", "frames", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise FovdenError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.keep_every < 0:
            raise FovdenError(f"--keep-every must be >= 0 (0 = keep no step snapshots), got {self.keep_every}")
        if self.frames < 2:
            raise FovdenError("--frames must be >= 2 for the recurrent unroll (issue #4 trains with >= 6)")
        if self.crop < 0 or self.val_crop < 0:
            raise FovdenError(f"--crop must be >= 0 (0 = whole frames), got {self.crop}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise FovdenError(f"--lr must be a positive number, got {self.lr}")
        bad = [k for k in self.freeze_scales if not 1 <= k <= self.network.n_scales]
        if bad:
            raise FovdenError(f"--freeze-scales: scale {bad[0]} does not exist (scales are 1..{self.network.n_scales})")
        if len(set(self.freeze_scales)) >= self.network.n_scales:
            raise FovdenError("--freeze-scales freezes every scale: nothing would be trained")
        if self.demodulation not in (None, "per-scale", "legacy"):
            raise FovdenError(f"--demodulation must be per-scale or legacy, got {self.demodulation!r}")
        if self.stop_patience < 0 or not 0 <= self.stop_min_delta < 1:
            raise FovdenError("--stop-patience must be >= 0 and --stop-min-delta in [0, 1)")
        if self.stop_patience and not (self.val and self.val_every > 0):
            raise FovdenError("--stop-patience needs --val (the selection set) and --val-every > 0")
        if not 0.0 <= self.thin_input <= 1.0 or not 0.0 < self.thin_keep_min <= 1.0:
            raise FovdenError(f"--thin-input takes a probability in [0, 1] (got {self.thin_input}) and "
                              f"--thin-keep-min one in (0, 1] (got {self.thin_keep_min}): e.g. "
                              "--thin-input 0.5 --thin-keep-min 0.25")
        if not 0.0 <= self.augment_exposure <= 20.0:
            raise FovdenError(f"--augment-exposure takes a range in stops in [0, 20] (got {self.augment_exposure}): "
                              "e.g. --augment-exposure 3 scales each clip's radiance by 1/8 .. 8")
        if self.amp not in AMP_MODES:
            raise FovdenError(f"--amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")


# ----------------------------------------------------------------------------- distributed

@dataclass
class DistContext:
    """Where this process sits: rank, world size, local rank (GPU index) and its device."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _resolve_device(name: str | None, local_rank: int) -> torch.device:
    if name is None:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise FovdenError("--device cuda was asked for but this PyTorch build sees no CUDA GPU; use --device cpu")
        return torch.device("cuda", local_rank)
    if name != "cpu":
        raise FovdenError(f"unknown --device {name!r}: use cpu or cuda")
    return torch.device("cpu")


def init_distributed(device: str | None) -> DistContext:
    """Join the ``torchrun`` process group when ``WORLD_SIZE`` > 1 (env://), else run alone."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = _resolve_device(device, local)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", init_method="env://")
    return DistContext(rank, world, local, dev)


def epoch_indices(n: int, epoch: int, seed: int, rank: int, world: int, batch: int) -> list[int]:
    """Clip indices of one epoch for one rank (a ``DistributedSampler`` with repetition).

    One permutation of ``range(n)`` seeded by ``(seed, epoch)``, shared by all ranks, repeated
    until every rank gets at least one batch, dealt out round-robin (rank r takes positions
    r, r + world, ...) and cut to a whole number of batches. Ranks never share a position.
    """
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    while len(perm) < world * batch:
        perm = perm + perm
    mine = perm[rank::world]
    per_rank = len(perm) // world
    mine = mine[:per_rank - per_rank % batch]
    return mine


# ----------------------------------------------------------------------------- model pieces

class TrainingUnroll(nn.Module):
    """The network plus its recurrent unroll and loss, as one module (what DDP wraps).

    ``forward(clip)`` takes a collated batch of :class:`~fovden.train.data.SequenceClips`
    (each value (N, T, ...)) and returns ``(total, spatial, temporal)`` scalar losses.
    :attr:`step` (set by :func:`train_step`) selects the loss warm-up
    (:class:`~fovden.train.losses.LossConfig` ``symmetric_steps``).
    """

    def __init__(self, model: nn.Module, loss: LossConfig, detach_history: bool = False,
                 detach_coarse: bool = False):
        super().__init__()
        self.model = model
        self.loss = loss
        self.detach_history = detach_history
        self.detach_coarse = detach_coarse
        self.step: int | None = None

    def forward(self, clip: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        frames = [FrameInputs.from_clip(clip, t) for t in range(clip["color"].shape[1])]
        records = unroll(self.model, frames, detach_history=self.detach_history,
                         detach_coarse=self.detach_coarse)
        terms = clip_loss(records, clip, self.loss, self.step)
        return terms.total, terms.spatial, terms.temporal


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up, then half-cosine to ``min_ratio``
    (Loshchilov & Hutter 2017, SGDR, without restarts)."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizer(model: nn.Module, config: TrainConfig):
    """Adam and its LambdaLR schedule (:func:`lr_factor`)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    total, warm, floor = config.steps, config.warmup_steps, config.min_lr_ratio
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warm, total, floor))
    return optimizer, scheduler


def autocast(config: TrainConfig, device: torch.device):
    """The autocast context of ``config.amp`` (a no-op for "none")."""
    if config.amp == "none":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16 if config.amp == "bf16" else torch.float16)


# ----------------------------------------------------------------------------- checkpoints

def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_training_checkpoint(path: Path, model: MultiScaleDenoiser, optimizer, scheduler, scaler,
                             step: int, wall_s: float, config: TrainConfig, data_log: list | None = None,
                             stop_state: dict | None = None) -> None:
    """Write everything needed to resume (atomic; see :func:`fovden.model.save_checkpoint`).

    ``data_log``: one entry per (re)start of the run, ``{"step", "sequences", "clips", "frames"}``
    of the training data it loaded (a resumed run re-scans ``--data``).
    """
    meta = {"step": step, "wall_s": wall_s, "train_config": config.to_dict(), "data_log": data_log or [],
            "stop_state": stop_state or {}}
    extra = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "scaler": scaler.state_dict(), "step": step, "rng": rng_state()}
    save_checkpoint(path, model, meta=meta, extra=extra)


def load_training_checkpoint(path: Path, model: MultiScaleDenoiser, optimizer, scheduler, scaler
                             ) -> tuple[int, float, dict[str, Any]]:
    """Restore a training checkpoint into the given objects; returns ``(step, wall_s, rng)``.

    Raises :class:`CheckpointError` when the file cannot resume this run.
    """
    payload = read_checkpoint(path)
    saved = NetworkConfig.from_dict(payload.get("config", {}))
    if saved != model.config:
        raise CheckpointError(f"{path}: was trained with network {saved}, not {model.config}; "
                              f"drop --config-widths to resume with the checkpoint's network")
    if "optimizer" not in payload or "step" not in payload:
        raise CheckpointError(f"{path}: holds weights only (no optimizer state / step), so it cannot be resumed; "
                              f"start a new run in another --out folder")
    try:
        model.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        if payload.get("scaler"):
            scaler.load_state_dict(payload["scaler"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: cannot be resumed by this fovden ({exc.__class__.__name__}: {exc})") from None
    return int(payload["step"]), float(payload.get("meta", {}).get("wall_s", 0.0)), payload.get("rng", {})


def checkpoint_network_config(path: Path) -> NetworkConfig:
    """The network config stored in a checkpoint (to rebuild the model before resuming)."""
    return NetworkConfig.from_dict(read_checkpoint(path).get("config", {}))


def export_weights(checkpoint: str | os.PathLike, out: str | os.PathLike, extra_meta: dict | None = None) -> Path:
    """Strip a training checkpoint to weights + config + meta (what ships as ``default.pt``)."""
    model, payload = load_checkpoint(checkpoint)
    meta = dict(payload.get("meta", {}))
    meta.update({"step": payload.get("step", meta.get("step")), "exported_from": str(checkpoint)})
    meta.update(extra_meta or {})
    save_checkpoint(out, model, meta=meta)
    return Path(out)


# ----------------------------------------------------------------------------- logging

LOG_FIELDS = ("step", "epoch", "wall_s", "lr", "loss", "spatial", "temporal", "grad_norm", "steps_per_s", "val_loss")


class CsvLog:
    """Append-only CSV of :data:`LOG_FIELDS`; on resume rows after the checkpoint are dropped."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.is_file():
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            self._rewrite(rows)
        elif not path.is_file() or resume_step is None:
            self._rewrite([])

    def _rewrite(self, rows: list[dict]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow({k: _csv_cell(row.get(k)) for k in LOG_FIELDS})


def _csv_cell(v: Any) -> str:
    """A ``log.csv`` cell: 6 significant digits, ``nan``/``inf`` as such (a diverged loss stays
    visible and ``float()`` reads every cell back), an empty cell for a missing value."""
    return "" if v is None else format_number(v, 6, "g")


# ----------------------------------------------------------------------------- steps

def train_step(module: nn.Module, clip: dict[str, torch.Tensor], optimizer, scheduler, scaler,
               ctx: DistContext, config: TrainConfig, step: int, params) -> dict[str, float]:
    """One optimizer step on one batch; returns the (rank-averaged) losses and the grad norm.

    Raises :class:`FovdenError` naming the step when the loss or the gradient is not finite.
    """
    clip = {k: v.to(ctx.device, non_blocking=True) for k, v in clip.items()}
    inner = module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module
    inner.step = step
    optimizer.zero_grad(set_to_none=True)
    with autocast(config, ctx.device):
        total, spatial, temporal = module(clip)
    stats = torch.stack([total.detach().float(), spatial.float(), temporal.float()])
    if ctx.distributed:
        dist.all_reduce(stats)
        stats /= ctx.world_size
    if not bool(torch.isfinite(stats).all()):
        raise FovdenError(f"training step {step + 1}: the loss is not finite ({stats.tolist()}); lower --lr, "
                          f"check the data for extreme values, or resume from the last checkpoint")
    scaler.scale(total).backward()
    scaler.unscale_(optimizer)
    gnorm = float(torch.nn.utils.clip_grad_norm_(params, config.grad_clip))
    if not math.isfinite(gnorm) and config.amp != "fp16":    # fp16: GradScaler skips the step
        raise FovdenError(f"training step {step + 1}: the gradient is not finite; lower --lr or resume "
                          f"from the last checkpoint")
    scaler.step(optimizer)
    scaler.update()
    scheduler.step()
    loss, sp, te = stats.tolist()
    return {"loss": loss, "spatial": sp, "temporal": te, "grad_norm": gnorm}


@torch.no_grad()
def validation_loss(model: nn.Module, dataset: SequenceClips, loss: LossConfig, device: torch.device) -> float:
    """Mean clip loss of ``model`` over every clip of ``dataset`` (fixed crops, no gradient)."""
    total = 0.0
    for i in range(len(dataset)):
        clip = {k: v.unsqueeze(0).to(device) for k, v in dataset[i].items()}
        frames = [FrameInputs.from_clip(clip, t) for t in range(clip["color"].shape[1])]
        total += float(clip_loss(unroll(model, frames), clip, loss).total)
    return total / max(1, len(dataset))


# ----------------------------------------------------------------------------- the run

@dataclass
class TrainResult:
    """What a finished :func:`train` call reports (rank 0's view)."""

    step: int
    wall_s: float
    loss: float | None
    val_loss: float | None
    checkpoint: Path
    model: MultiScaleDenoiser | None = None   # this process's trained network


@dataclass
class _Run:
    """Mutable state of a run shared by the helpers of :func:`train`."""

    config: TrainConfig
    ctx: DistContext
    out: Path
    model: MultiScaleDenoiser
    module: nn.Module
    optimizer: Any
    scheduler: Any
    scaler: Any
    step: int = 0
    wall_before: float = 0.0
    t_start: float = field(default_factory=time.time)
    log: CsvLog | None = None
    val_set: SequenceClips | None = None
    last_loss: float | None = None
    last_val: float | None = None
    data_log: list = field(default_factory=list)
    #: the stop rule's state: best validation loss, its step, validations since (kept in checkpoints)
    stop_state: dict = field(default_factory=dict)

    @property
    def wall_s(self) -> float:
        return self.wall_before + time.time() - self.t_start

    def checkpoint(self) -> None:
        if self.ctx.is_main:
            save_training_checkpoint(self.out / CHECKPOINT_NAME, self.model, self.optimizer, self.scheduler,
                                     self.scaler, self.step, self.wall_s, self.config, self.data_log,
                                     self.stop_state)

    def _weights_meta(self, **extra) -> dict:
        return {"step": self.step, "wall_s": self.wall_s, "train_config": self.config.to_dict(),
                "data_log": self.data_log, **extra}

    def keep(self) -> Path | None:
        """Save this step's weights as ``RUN/stepN.pt`` (weights + config + meta, loadable by
        ``--weights`` and ``--init``), so a checkpoint can be chosen on the selection set later."""
        if not self.ctx.is_main:
            return None
        path = self.out / f"step{self.step}.pt"
        save_checkpoint(path, self.model, meta=self._weights_meta())
        return path

    def track_best(self, value: float | None) -> None:
        """Update the stop rule with a validation loss; a new best is saved as ``RUN/best.pt``."""
        if value is None or not self.ctx.is_main:
            return
        best = self.stop_state.get("best_val")
        if best is None or value < best * (1.0 - self.config.stop_min_delta):
            self.stop_state.update(best_val=float(value), best_step=self.step, since_best=0)
            save_checkpoint(self.out / BEST_NAME, self.model, meta=self._weights_meta(val_loss=float(value)))
        else:
            self.stop_state["since_best"] = int(self.stop_state.get("since_best", 0)) + 1

    def should_stop(self) -> bool:
        """The stop rule: ``stop_patience`` validations in a row without a gain (same on every rank)."""
        stop = bool(self.config.stop_patience) and \
            int(self.stop_state.get("since_best", 0)) >= self.config.stop_patience
        if self.ctx.distributed:
            flag = torch.tensor([1.0 if stop else 0.0], device=self.ctx.device)
            dist.broadcast(flag, 0)
            stop = bool(flag.item())
        return stop

    def validate(self) -> float | None:
        """Rank 0 computes the validation loss; the other ranks wait for it."""
        value = None
        if self.ctx.is_main and self.val_set is not None:
            value = validation_loss(self.model, self.val_set, self.config.loss, self.ctx.device)
            self.last_val = value
        if self.ctx.distributed:
            dist.barrier()
        return value


def _check_device_flags(config: TrainConfig, device: torch.device) -> None:
    if device.type != "cuda" and (config.amp != "none" or config.compile):
        raise FovdenError("--amp and --compile are CUDA-only options (unverified on CPU); drop them or use --device cuda")


def _saved_network(requested: NetworkConfig, saved: NetworkConfig, what: str) -> NetworkConfig:
    """``saved``, the network of a checkpoint; an explicitly requested different one is an error."""
    if requested != NetworkConfig() and requested != saved:
        raise CheckpointError(f"{what} network {saved}, not the requested {requested}")
    return saved


def _build_run(config: TrainConfig, ctx: DistContext, resume: bool) -> _Run:
    out = Path(config.out)
    ckpt = out / CHECKPOINT_NAME
    if ckpt.is_file() and not resume:
        raise FovdenError(f"{ckpt} exists: pass --resume to continue that run, or choose another --out")
    resuming = resume and ckpt.is_file()
    init_weights = None
    if resuming:
        config.network = _saved_network(config.network, checkpoint_network_config(ckpt),
                                        f"{ckpt}: was trained with")
    elif config.init:
        init_model, _ = load_checkpoint(config.init)
        config.network = _saved_network(config.network, init_model.config, f"{config.init}: --init weights have")
        init_weights = init_model.state_dict()
    if config.demodulation is not None:
        want = config.demodulation == "per-scale"
        if resuming and want != config.network.demodulate_per_scale:
            raise CheckpointError(f"{ckpt}: was trained with {'per-scale' if not want else 'legacy'} "
                                  f"demodulation; --demodulation {config.demodulation} cannot resume it")
        config.network = dataclasses.replace(config.network, demodulate_per_scale=want)
    if config.history_length is not None:
        want = bool(config.history_length)
        if resuming and want != config.network.history_length:
            raise CheckpointError(f"{ckpt}: was trained {'without' if want else 'with'} the history length "
                                  f"channel; --{'' if want else 'no-'}history-length cannot resume it")
        if init_weights is not None and want != init_model.config.history_length:
            if not want:
                raise CheckpointError(f"{config.init}: these weights read the history length; "
                                      "--no-history-length cannot drop it from them")
            init_weights = with_history_length(init_model).state_dict()   # same outputs, zero new weights
        config.network = dataclasses.replace(config.network, history_length=want, feature_channels=None)
    if config.blank_albedo is not None and config.blank_albedo != config.network.unmodulated_blank_albedo:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained {'without' if config.blank_albedo else 'with'} "
                                  "--unmodulated-blank-albedo; it cannot resume with the other setting")
        config.network = dataclasses.replace(config.network, unmodulated_blank_albedo=config.blank_albedo)
    if config.accumulate_input is not None and config.accumulate_input != config.network.accumulate_input:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained {'without' if config.accumulate_input else 'with'} "
                                  "--accumulate-input; it cannot resume with the other setting")
        if config.accumulate_input and not config.network.history_length:
            raise CheckpointError("--accumulate-input needs the history length channel (--history-length)")
        config.network = dataclasses.replace(config.network, accumulate_input=config.accumulate_input)
    if config.input_std is not None and config.input_std != config.network.input_std:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained {'without' if config.input_std else 'with'} "
                                  "--input-std; it cannot resume with the other setting")
        if config.input_std and not config.network.accumulate_input:
            raise CheckpointError("--input-std needs the accumulated input (--accumulate-input)")
        if init_weights is not None:
            if not config.input_std:
                raise CheckpointError(f"{config.init}: these weights read accum.relstd; "
                                      "--no-input-std cannot drop it from them")
            plain = MultiScaleDenoiser(config.network)
            plain.load_state_dict(init_weights)
            init_weights = with_input_std(plain).state_dict()   # zero new weights: the same outputs
        config.network = dataclasses.replace(config.network, input_std=config.input_std, feature_channels=None)
    if config.domain_mask is not None and config.domain_mask != config.network.domain_mask:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained {'without' if config.domain_mask else 'with'} "
                                  "--domain-mask; it cannot resume with the other setting")
        config.network = dataclasses.replace(config.network, domain_mask=config.domain_mask)
    if config.exposure_key is not None and config.exposure_key != config.network.exposure_key:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained with exposure key {config.network.exposure_key}; "
                                  f"it cannot resume with --exposure-key {config.exposure_key}")
        config.network = dataclasses.replace(config.network, exposure_key=config.exposure_key)
    if config.band_gain is not None and config.band_gain != config.network.band_gain:
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained {'without' if config.band_gain else 'with'} "
                                  "--band-gain; it cannot resume with the other setting")
        if init_weights is not None:
            if not config.band_gain:
                raise CheckpointError(f"{config.init}: these weights predict the detail band gain; "
                                      "--no-band-gain cannot drop it from them")
            plain = MultiScaleDenoiser(config.network)
            plain.load_state_dict(init_weights)
            init_weights = with_band_gain(plain).state_dict()   # zero new weights: b = 0.953
        config.network = dataclasses.replace(config.network, band_gain=config.band_gain, output_channels=None)
    net = config.network
    energy = (net.energy_window if config.energy_window is None else config.energy_window,
              net.energy_window_coarsest if config.energy_window_coarsest is None else config.energy_window_coarsest)
    if energy != (net.energy_window, net.energy_window_coarsest):
        if resuming:
            raise CheckpointError(f"{ckpt}: was trained with --energy-window {net.energy_window} "
                                  f"--energy-window-coarsest {net.energy_window_coarsest}; it cannot resume "
                                  f"with {energy[0]} / {energy[1]}")
        config.network = dataclasses.replace(net, energy_window=energy[0], energy_window_coarsest=energy[1])
    model = MultiScaleDenoiser(config.network).to(ctx.device)
    if init_weights is not None:
        model.load_state_dict(init_weights)
    for k in config.freeze_scales:            # frozen UNets get no gradient; Adam skips them
        model.unets[k - 1].requires_grad_(False)
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer, scheduler = build_optimizer(model, config)
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=config.amp == "fp16")
    step, wall_before = 0, 0.0
    if resuming:
        step, wall_before, rng = load_training_checkpoint(ckpt, model, optimizer, scheduler, scaler)
        if ctx.is_main and rng:
            set_rng_state(rng)
        else:
            torch.manual_seed(config.seed * 7919 + ctx.rank * 104729 + step)
    net: nn.Module = torch.compile(model) if config.compile else model
    module: nn.Module = TrainingUnroll(net, config.loss, config.detach_history, config.detach_coarse)
    if ctx.distributed:                       # after loading: DDP broadcasts rank 0's weights
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        module = nn.parallel.DistributedDataParallel(module, device_ids=ids)
    return _Run(config, ctx, out, model, module, optimizer, scheduler, scaler, step=step, wall_before=wall_before)


def _write_config(run: _Run) -> None:
    payload = run.config.to_dict()
    payload["world_size"] = run.ctx.world_size
    tmp = run.out / (CONFIG_NAME + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, run.out / CONFIG_NAME)


def _loader(dataset: SequenceClips, run: _Run, epoch: int, skip_batches: int):
    c = run.config
    idx = epoch_indices(len(dataset), epoch, c.seed, run.ctx.rank, run.ctx.world_size, c.batch_size)
    idx = idx[skip_batches * c.batch_size:]
    return torch.utils.data.DataLoader(dataset, batch_size=c.batch_size, sampler=idx, num_workers=c.workers,
                                       drop_last=True, pin_memory=run.ctx.device.type == "cuda")


def _batches_per_epoch(n: int, config: TrainConfig, world: int) -> int:
    return len(epoch_indices(n, 0, config.seed, 0, world, config.batch_size)) // config.batch_size


def train(config: TrainConfig, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train (or resume) a run; under ``torchrun`` every process calls this.

    Raises :class:`FovdenError` for unusable data, options or checkpoints, and for a
    non-finite loss (naming the step).
    """
    config.check()
    ctx = init_distributed(config.device)
    try:
        return _train(config, ctx, resume, progress)
    finally:
        if ctx.distributed and dist.is_initialized():
            dist.destroy_process_group()


def _train(config: TrainConfig, ctx: DistContext, resume: bool, progress: bool) -> TrainResult:
    from tqdm import tqdm

    _check_device_flags(config, ctx.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed * 7919 + ctx.rank)
    train_set = SequenceClips(find_sequences(config.data), config.frames, config.crop, random=True,
                              cache_frames=config.cache_frames,
                              thin=(config.thin_input, config.thin_keep_min),
                              exposure_stops=config.augment_exposure, permute_colour=config.augment_colour)
    run = _build_run(config, ctx, resume)
    if run.step > 0:
        saved_meta = read_checkpoint(run.out / CHECKPOINT_NAME).get("meta", {})
        run.data_log = list(saved_meta.get("data_log", []))
        run.stop_state = {k: v for k, v in dict(saved_meta.get("stop_state", {})).items() if k != "stopped_at"}
    run.data_log.append({"step": run.step, "sequences": len(train_set.sequences), "clips": len(train_set),
                         "frames": sum(len(q) for q in train_set.sequences)})
    if ctx.is_main:
        run.out.mkdir(parents=True, exist_ok=True)
        _write_config(run)
        run.log = CsvLog(run.out / LOG_NAME, run.step if resume else None)
        if config.val:
            run.val_set = SequenceClips(find_sequences(config.val), config.val_frames or config.frames, config.val_crop,
                                        random=False, max_clips=config.val_clips, cache_frames=0)
    per_epoch = _batches_per_epoch(len(train_set), config, ctx.world_size)
    params = [p for p in run.model.parameters() if p.requires_grad]
    bar = tqdm(total=config.steps, initial=run.step, desc="training", unit="step",
               disable=not (progress and ctx.is_main), dynamic_ncols=True)
    epoch, skip = divmod(run.step, per_epoch)
    acc: list[dict[str, float]] = []
    t_log = time.time()
    while run.step < config.steps:
        for clip in _loader(train_set, run, epoch, skip):
            stats = train_step(run.module, clip, run.optimizer, run.scheduler, run.scaler, ctx, config,
                               run.step, params)
            run.step += 1
            run.last_loss = stats["loss"]
            acc.append(stats)
            bar.update(1)
            bar.set_postfix(loss=f"{stats['loss']:.4g}", lr=f"{run.scheduler.get_last_lr()[0]:.2e}")
            do_val = config.val_every > 0 and run.step % config.val_every == 0 and run.step < config.steps
            val = run.validate() if do_val else None
            run.track_best(val)
            if ctx.is_main and (run.step % config.log_every == 0 or val is not None):
                _log_row(run, acc, epoch, time.time() - t_log, val)
                acc, t_log = [], time.time()
            stop = do_val and run.should_stop()
            if run.step % config.ckpt_every == 0 or stop:
                run.checkpoint()
            if config.keep_every and run.step % config.keep_every == 0:
                run.keep()
            if stop:
                run.stop_state["stopped_at"] = run.step
                break
            if run.step >= config.steps:
                break
        if run.step < config.steps and "stopped_at" not in run.stop_state:
            epoch, skip = epoch + 1, 0
        elif "stopped_at" in run.stop_state:
            break
    bar.close()
    if "stopped_at" in run.stop_state:
        val = run.last_val
        if ctx.is_main:
            print(f"stopped at step {run.step}: no validation gain of {config.stop_min_delta:.1%} over the last "
                  f"{config.stop_patience} validations (best {run.stop_state['best_val']:.5g} at step "
                  f"{run.stop_state['best_step']}, saved as {run.out / BEST_NAME})", flush=True)
    else:
        val = run.validate()
        run.track_best(val)
    if ctx.is_main:
        _log_row(run, acc, epoch, time.time() - t_log, val)
    run.checkpoint()
    return TrainResult(run.step, run.wall_s, run.last_loss, run.last_val, run.out / CHECKPOINT_NAME, run.model)


def _log_row(run: _Run, acc: list[dict[str, float]], epoch: int, seconds: float, val: float | None) -> None:
    if run.log is None or (not acc and val is None):
        return
    mean = {k: sum(a[k] for a in acc) / len(acc) for k in acc[0]} if acc else {}
    run.log.write({"step": run.step, "epoch": epoch, "wall_s": run.wall_s, "lr": run.scheduler.get_last_lr()[0],
                   **mean, "steps_per_s": len(acc) / seconds if acc and seconds > 0 else None, "val_loss": val})
