"""Training: one loop from a single CPU to many GPUs (``torchrun``, PyTorch DDP).

``symnet train DATASET_DIR --config CFG --out RUN_DIR [--max-steps N] [--seed S] [--resume]
[key=value ...]`` calls :func:`train`. A run folder holds

- ``config.yaml``: the full resolved config (every value, defaults included);
- ``metrics.csv``: one row every ``train.log_every`` steps (losses, lr, samples/s; validation rows with
  ``val_*`` columns, and the end-of-run validation of a run stopped on a logged step in a row of its own
  whose training columns are empty), plus
  TensorBoard events in ``tb/`` when ``train.metrics=tensorboard`` and tensorboard is installed;
- ``checkpoints/step_XXXXXXX.pt`` every ``train.ckpt_every`` steps and at the end, and
  ``last.pt``, written atomically (temp file + rename), loadable with
  ``torch.load(weights_only=True)``: ``{'model', 'optimizer', 'scheduler', 'scaler', 'step',
  'rng', 'config', 'obj_ids', 'scheme', 'bits', 'code_dir', 'schedule_anchor'}``, and ``'ema'`` (the averaged
  weights, which :func:`load_checkpoint` returns) with ``train.ema_decay`` (:class:`EMAHook`).

Exact resume (``--resume``): model, optimiser, scheduler, grad scaler, step and the python /
numpy / torch RNG states come back from ``last.pt``, and the data order is a pure function of
(seed, step): batch ``j`` of epoch ``e`` is slice ``j`` of this rank's share of
``DistributedSampler(seed, epoch=e)``, and sample ``k = e * len + i`` is produced with the
global RNGs seeded from ``(seed, k)`` (``symnet.data`` itself draws from
``default_rng((seed, epoch, i))``). So a run killed with SIGKILL and resumed reaches the weights
of an uninterrupted run (to float tolerance; same thread count on CPU).

Distributed: under ``torchrun`` (env ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``) the process group
uses NCCL on GPU and gloo on CPU; ``train.batch_size`` is per process; only rank 0 logs and
writes. ``train.precision`` bf16 / fp16 turns on autocast (fp16 with a GradScaler) and
``train.compile`` uses ``torch.compile``, both on CUDA only. ``train.max_minutes`` stops on wall
time (checked by all ranks together); the LR schedule spans ``train.max_steps``, or with
``train.schedule_span=minutes`` the steps that fit in the time (:class:`ScheduleToBudgetHook`).
"""

from __future__ import annotations

import copy
import csv
import io
import math
import os
import random
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from symnet.bop import atomic_write, atomic_write_bytes
from symnet.config import (
    Config,
    check_choice,
    check_non_negative,
    check_probability,
    config_from_dict,
    load_config,
    validate_config,
)
from symnet.model import SymNet, build_model
from symnet.model.losses import build_loss
from symnet.model.net import blur_maps, gt_cpr_maps

CKPT_KEYS = ("model", "step", "config", "obj_ids")
# the pose head's depth target (geometry.site_encode): "focal" = t_z * box / f. Checkpoints without
# this key regressed t_z * box / S_out, tied to their training camera's focal length: refused
# rather than decoded wrong
SITE_DEPTH = "focal"
METRIC_KEYS = ("loss", "mask", "code", "rot", "trans", "pm", "xyz", "deep")


# --------------------------------------------------------------------------------------
# Checkpoints


def _rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states as tensors / plain lists (weights_only loadable)."""
    py = random.getstate()
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"python": [py[0], list(py[1]), py[2]],
             "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "gauss": float(gauss)},
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """``torch.save`` into a temporary file beside ``path``, then rename (never half-written)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict; clear errors for a missing, truncated or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # zip reader errors, EOFError, UnpicklingError ...
        raise ValueError(f"{path}: cannot read the checkpoint: the file is truncated or corrupt "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CKPT_KEYS):
        have = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: not a SymNet checkpoint (expected keys {list(CKPT_KEYS)}, found {have})")
    if ckpt.get("site_depth") != SITE_DEPTH:
        raise ValueError(f"{path}: the checkpoint's pose head regresses the depth as t_z * box / S_out, which "
                         f"ties it to the training camera's focal length; symnet now regresses t_z * box / f "
                         f"(site_depth {SITE_DEPTH!r}, geometry.site_encode): retrain it")
    return ckpt


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[SymNet, dict[str, Any]]:
    """A trained :class:`SymNet` (eval mode, on ``device``) and its metadata: the averaged
    weights (``'ema'``) when the run kept them (``train.ema_decay``), else the trained ones.

    meta: ``config`` (dict), ``cfg`` (:class:`symnet.config.Config`), ``obj_ids``, ``scheme``,
    ``bits``, ``code_dir``, ``step``.
    """
    ckpt = read_checkpoint(path, "cpu")
    try:
        cfg = config_from_dict(ckpt["config"], source=f"{path}: config")
    except ValueError as e:
        raise ValueError(f"{path}: the stored config is not valid ({e})") from None
    model = SymNet(cfg.model, list(ckpt["obj_ids"]))
    try:
        model.load_state_dict(ckpt["ema"] if ckpt.get("ema") is not None else ckpt["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not match the stored config ({str(e).splitlines()[0]})") from None
    if cfg.model.channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.to(device).eval()
    meta = {k: ckpt.get(k) for k in ("config", "obj_ids", "scheme", "bits", "code_dir", "step")}
    meta["cfg"] = cfg
    return model, meta


# --------------------------------------------------------------------------------------
# Data order


class SeededSamples(torch.utils.data.Dataset):
    """Wraps a dataset indexed by absolute sample number ``k = epoch * len + i``.

    Before each item the python / numpy / torch global RNGs are seeded from ``(seed, k)``, so any
    randomness a dataset draws from them depends only on the sample, not on worker or resume.
    Datasets following ``symnet.data`` accept ``k >= len`` directly; others get ``k % len``.
    """

    def __init__(self, dataset, seed: int):
        self.dataset = dataset
        self.seed = int(seed)
        self.absolute = hasattr(dataset, "set_epoch")  # symnet.data.TrainDataset convention

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, k: int):
        k = int(k)
        s = int(np.random.SeedSequence([self.seed, k]).generate_state(1)[0])
        random.seed(s)
        np.random.seed(s)
        # the CPU generator only: torch.manual_seed also queues the CUDA / MPS / XPU seeds, 75 us a sample here
        torch.default_generator.manual_seed(s)
        return self.dataset[k if self.absolute else k % len(self.dataset)]


class ResumableBatchSampler(torch.utils.data.Sampler):
    """Endless batches of absolute sample numbers for one rank, starting at ``start_step``.

    Epoch ``e`` uses ``DistributedSampler(n, world, rank, shuffle=True, seed, drop_last=True)``
    with ``set_epoch(e)``; batch ``j`` of the epoch is its slice ``j``. Step ``s`` is batch
    ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``: a function of (seed, step) only.
    """

    def __init__(self, n: int, batch_size: int, world: int, rank: int, seed: int, start_step: int = 0):
        self.n, self.batch, self.world, self.rank, self.seed = n, batch_size, world, rank, seed
        self.start_step = start_step
        self.steps_per_epoch = (n // world) // batch_size
        if self.steps_per_epoch < 1:
            raise ValueError(f"the dataset has {n} samples, fewer than one batch per process "
                             f"(train.batch_size {batch_size} x {world} processes); lower train.batch_size")

    def __len__(self) -> int:
        return sys.maxsize

    def epoch_indices(self, epoch: int) -> list[int]:
        from torch.utils.data.distributed import DistributedSampler

        s = DistributedSampler(range(self.n), num_replicas=self.world, rank=self.rank, shuffle=True,
                               seed=self.seed, drop_last=True)
        s.set_epoch(epoch)
        return list(s)

    def __iter__(self):
        step = self.start_step
        epoch, idx = -1, None
        while True:
            e, j = divmod(step, self.steps_per_epoch)
            if e != epoch:
                epoch, idx = e, self.epoch_indices(e)
            yield [e * self.n + i for i in idx[j * self.batch:(j + 1) * self.batch]]
            step += 1


# --------------------------------------------------------------------------------------
# Helpers


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_pref: str) -> tuple[DistInfo, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))
    want_cuda = device_pref in ("auto", "cuda") and torch.cuda.is_available()
    if device_pref.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.device={device_pref} but CUDA is not available")
    if want_cuda or device_pref.startswith("cuda:"):
        device = torch.device(device_pref if device_pref.startswith("cuda:") else f"cuda:{info.local_rank}")
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info, device


def schedule_progress(step: int, warmup: int, total: int, anchor: tuple[int, float] | None = None) -> float:
    """How far the cosine is at ``step``, in [0, 1]: ``(step - warmup) / (total - warmup)``, or after
    a horizon refit at step ``s0`` where the progress was ``p0`` (``anchor = (s0, p0)``,
    :class:`ScheduleToBudgetHook`) ``p0 + (1 - p0) * (step - s0) / (total - s0)``: the LR goes on
    from where it was at ``s0`` and reaches 0 at the new ``total`` instead of jumping."""
    s0, p0 = (int(warmup), 0.0) if anchor is None else (int(anchor[0]), float(anchor[1]))
    return min(1.0, max(0.0, p0 + (1.0 - p0) * (step - s0) / max(1, total - s0)))


def lr_lambda_factory(warmup: int, total: int, schedule: str, anchor: tuple[int, float] | None = None):
    """LR factor for step s: linear warm-up over ``warmup`` steps, then cosine to 0 at ``total``
    (``schedule='cosine'``: ``0.5 * (1 + cos(pi * p))``, p = :func:`schedule_progress` with
    ``anchor``) or constant; another ``schedule`` raises ValueError (config's check)."""
    check_choice("optim.schedule", schedule, "lr_lambda_factory")  # a plain str, not a validated config

    def f(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        if schedule == "constant":
            return 1.0
        return 0.5 * (1.0 + math.cos(math.pi * schedule_progress(step, warmup, total, anchor)))
    return f


def param_groups(model: torch.nn.Module | Iterable[torch.nn.Parameter], lr: float, cpr_lr_scale: float) -> list[dict]:
    """The optimiser's parameter groups: CPR's parameters at ``lr * cpr_lr_scale``, the rest at ``lr``
    (one group when the scale is 1). The LR schedule multiplies each group's own LR. ``model``: a
    :class:`SymNet`, or any module or iterable of parameters when the scale is 1."""
    if cpr_lr_scale == 1.0:
        return [{"params": list(model.parameters() if isinstance(model, torch.nn.Module) else model), "lr": lr}]
    if not hasattr(model, "cpr"):
        raise ValueError(f"optim.cpr_lr_scale = {cpr_lr_scale}: needs the SymNet (its .cpr), got {type(model).__name__}")
    cpr = {id(p) for p in model.cpr.parameters()}
    rest = [p for p in model.parameters() if id(p) not in cpr]
    return [{"params": rest, "lr": lr}, {"params": list(model.cpr.parameters()), "lr": lr * cpr_lr_scale}]


def _optimizer(cfg: Config, model: torch.nn.Module | Iterable[torch.nn.Parameter]) -> torch.optim.Optimizer:
    """The run's optimiser over ``model`` (a module, or its parameters: :func:`param_groups`)."""
    o = cfg.optim  # o.optimizer is one of config's Literal values: the config checked it when built
    params = param_groups(model, o.lr, o.cpr_lr_scale)
    if o.optimizer == "sgd":
        return torch.optim.SGD(params, lr=o.lr, momentum=0.9, weight_decay=o.weight_decay)
    cls = {"adamw": torch.optim.AdamW, "adam": torch.optim.Adam}[o.optimizer]
    try:
        # the fused kernel: the same update in one pass, 2.4 ms against 8 ms a step for cpu_small on 2 cores
        # (BENCHMARKS "Training"); a torch without it for the parameters' device (CPU before 2.4) raises
        # RuntimeError and gets the default loop
        return cls(params, lr=o.lr, weight_decay=o.weight_decay, fused=True)
    except RuntimeError:
        return cls(params, lr=o.lr, weight_decay=o.weight_decay)


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def metric_fields(bits: int) -> tuple[str, ...]:
    """Columns of ``metrics.csv`` for ``bits`` code bits (validation columns empty on rows
    without validation)."""
    bit_cols = [f"bit_err_{i + 1}" for i in range(int(bits))]
    val = ["amodal_iou", "visib_iou", *bit_cols, *(f"{c}_visib" for c in bit_cols), "rot_err_med_deg",
           "t_xy_err_med_diam", "t_z_err_med_diam", "adds_recall", "adds_recall_none",
           "adds_recall_discrete", "adds_recall_continuous"]
    return ("step", "epoch", *METRIC_KEYS, "train_amodal_iou", *(f"train_{c}" for c in bit_cols), "lr",
            "grad_norm", "grad_clipped", "samples_per_s", "elapsed_s", *(f"val_{c}" for c in val))


class _Metrics:
    """Rank-0 metrics: CSV rows (and TensorBoard scalars when asked and available)."""

    def __init__(self, run_dir: Path, start_step: int, tensorboard: bool, bits: int):
        self.FIELDS = metric_fields(bits)
        self.path = run_dir / "metrics.csv"
        rows = []
        if start_step > 0 and self.path.is_file():  # resume: keep the rows up to the checkpoint
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= start_step]
        with atomic_write(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, self.FIELDS)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in self.FIELDS} for r in rows)
        self.file = open(self.path, "a", newline="")
        self.writer = csv.DictWriter(self.file, self.FIELDS)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except Exception:  # tensorboard not installed
                print("train.metrics=tensorboard but tensorboard is not installed; writing CSV only",
                      file=sys.stderr)

    def write(self, row: dict) -> None:
        self.writer.writerow({k: row.get(k, "") for k in self.FIELDS})
        self.file.flush()
        if self.tb is not None:
            for k in self.FIELDS[2:]:
                if isinstance(row.get(k), float):
                    self.tb.add_scalar(k, row[k], row["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------------------
# The loop (a short loop; checkpoints, metrics, validation, time budget and the non-finite
# guard are hooks, detectron2-style)


@dataclass
class FitResult:
    run_dir: Path
    step: int
    model: torch.nn.Module  # the bare SymNet (not the DDP / compiled wrapper); the average with train.ema_decay
    stopped_on_time: bool = False


@dataclass
class LoopState:
    """What hooks see: the run's objects and the last step's data.

    ``losses``: detached loss terms of the last step (scalars); ``out`` / ``batch``: that step's
    model output and batch; ``extra``: values hooks add to the next metrics row (validation);
    ``stop``: set by a hook to end the run after this step (its reason); ``ema_model``: the
    averaged weights (``train.ema_decay``, :class:`EMAHook`), None when off; ``schedule_anchor``:
    ``(step, progress)`` of the LR schedule's last horizon refit (:func:`schedule_progress`), None
    before one."""

    cfg: Config
    model: SymNet
    optimizer: torch.optim.Optimizer
    scheduler: Any
    scaler: Any
    dinfo: DistInfo
    device: torch.device
    run_dir: Path
    payload_extra: dict
    total: int
    start: int
    steps_per_epoch: int
    step: int = 0
    losses: dict | None = None
    out: dict | None = None
    batch: dict | None = None
    extra: dict = field(default_factory=dict)
    stop: str | None = None
    ema_model: SymNet | None = None
    schedule_anchor: tuple[int, float] | None = None  # the cosine's last refit (schedule_progress)
    grad_norm: torch.Tensor | None = None  # the last step's total gradient norm before clipping (None: no clip)

    @property
    def eval_model(self) -> SymNet:
        """The weights that validation and predict use: the average when kept, else the model."""
        return self.ema_model if self.ema_model is not None else self.model

    def payload(self) -> dict[str, Any]:
        """The checkpoint dict (module docstring) at the current step."""
        ema = {"ema": self.ema_model.state_dict()} if self.ema_model is not None else {}
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(),
                "step": self.step, "rng": _rng_state(), "config": self.cfg.to_dict(), "site_depth": SITE_DEPTH,
                "schedule_anchor": None if self.schedule_anchor is None else list(self.schedule_anchor),
                **ema, **self.payload_extra}


class Hook:
    """Called by :func:`fit` in list order: ``before_train`` once, ``after_loss`` before each
    backward pass, ``after_step`` after each optimiser step, ``after_train`` once (also after a
    hook stopped the run). Every method may read and change the :class:`LoopState`."""

    def before_train(self, state: LoopState) -> None: ...
    def after_loss(self, state: LoopState) -> None: ...
    def after_step(self, state: LoopState) -> None: ...
    def after_train(self, state: LoopState) -> None: ...


class NonFiniteGuard(Hook):
    """Stops training at the first non-finite loss term, before the step can spoil the weights
    (so no checkpoint ever holds them)."""

    def after_loss(self, state: LoopState) -> None:
        vals = torch.stack([state.losses[k].detach().float() for k in METRIC_KEYS])
        if not bool(torch.isfinite(vals).all()):
            bad = [f"{k}={v:g}" for k, v in zip(METRIC_KEYS, vals.tolist()) if not math.isfinite(v)]
            raise FloatingPointError(f"step {state.step + 1}: non-finite loss ({', '.join(bad)}); the weights of "
                                     f"step {state.step} are kept in the checkpoints (lower optim.lr or check the data)")


def ema_decay_at(decay: float, step: int) -> float:
    """The averaging decay after optimiser step ``step`` (1-based): ``min(decay, (1 + step) /
    (10 + step))``, so the first steps' weights, far from any later ones, weigh little for long."""
    return min(float(decay), (1.0 + step) / (10.0 + step))


def ema_update(average: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """``average <- decay * average + (1 - decay) * model`` for every floating-point parameter
    and buffer (BN running statistics included); integer buffers (BN's batch counts) are copied."""
    with torch.no_grad():
        pairs = list(zip(average.state_dict().values(), model.state_dict().values()))
        floats = [(a, m) for a, m in pairs if a.is_floating_point()]
        if floats:
            torch._foreach_lerp_([a for a, _ in floats], [m for _, m in floats], 1.0 - float(decay))
        for a, m in pairs:
            if not a.is_floating_point():
                a.copy_(m)


class EMAHook(Hook):
    """``train.ema_decay``: after every optimiser step, moves ``state.ema_model`` towards the
    weights (:func:`ema_update` at :func:`ema_decay_at`). It runs before validation, which reads
    the average, and the checkpoints hold it (exact resume)."""

    def __init__(self, decay: float):
        self.decay = float(decay)

    def after_step(self, state: LoopState) -> None:
        ema_update(state.ema_model, state.model, ema_decay_at(self.decay, state.step))


class CheckpointHook(Hook):
    """``last.pt`` and ``step_XXXXXXX.pt`` every ``every`` steps and at the end (rank 0).

    ``last.pt`` is written first: a kill between the two writes leaves ``last.pt`` at the new
    step, and :func:`find_resume_checkpoint` also takes a newer step file when ``last.pt`` is
    missing or unreadable -- every instant leaves a resumable run."""

    def __init__(self, ckpt_dir: Path, every: int):
        self.dir, self.every = Path(ckpt_dir), max(1, int(every))

    def save(self, state: LoopState) -> None:
        if not state.dinfo.main:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save(state.payload(), buf)
        atomic_write_bytes(self.dir / "last.pt", buf.getvalue())
        atomic_write_bytes(self.dir / f"step_{state.step:07d}.pt", buf.getvalue())

    def after_step(self, state: LoopState) -> None:
        if state.step % self.every == 0 and state.step < state.total:
            self.save(state)

    def after_train(self, state: LoopState) -> None:
        self.save(state)


class TimeBudgetHook(Hook):
    """Stops after ``max_minutes`` of wall time (all ranks decide together)."""

    def __init__(self, max_minutes: float):
        self.max_s = 60.0 * float(max_minutes)

    def before_train(self, state: LoopState) -> None:
        self.t0 = time.monotonic()

    def after_step(self, state: LoopState) -> None:
        flag = torch.tensor([float(time.monotonic() - self.t0 > self.max_s)], device=state.device)
        if state.dinfo.world > 1:
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if flag.item() > 0:
            state.stop = f"stopped on train.max_minutes={state.cfg.train.max_minutes} at step {state.step}/{state.total}"


class ScheduleToBudgetHook(Hook):
    """``train.schedule_span='minutes'``: times steps ``first``..``last`` of a fresh run and sets
    the schedule's horizon to the steps that fit in ``train.max_minutes`` (at most
    ``train.max_steps``), so that the LR has annealed when the time is up rather than being
    stopped mid-schedule. The horizon becomes ``state.total`` and ``cfg.train.max_steps``: the
    checkpoints hold it and a resumed run keeps it. Fixed inside the warm-up (``last`` <=
    ``optim.warmup_steps``), where the LR factor does not depend on the horizon, the schedule is
    exactly that of a run started with this ``max_steps`` (default_hooks: ``last`` = the warm-up
    clipped to 15..40 steps).

    A few dozen steps time a noisy machine badly (the demo's steps 5-40 took 0.27 s each, its
    whole run 0.22 s, so it ended 2.4 of its 12 minutes early), and a shared machine changes speed
    during a run (the demo of 2026-12-21 13:24 UTC ran 0.150 s a step up to step 1,145 and 0.127
    after, and with refits only up to a quarter of the run it ended 1.9 of its 11.4 minutes
    early). So the horizon is refitted when the run reaches each of ``refit_fractions`` (once each)
    of the horizon in force, from the mean step time since the previous fit (validation included;
    a machine that slows down is seen sooner than in the mean since ``first``), when that moves it
    by more than ``refit_tolerance``. A refit after the warm-up anchors the cosine at the current
    step and progress (:func:`schedule_progress`, ``state.schedule_anchor``, held by the
    checkpoints): the LR goes on from its current value and only its rate of decay changes, so
    refits can go on until late in the run. ``margin`` leaves room for what the timing does not
    predict, and TimeBudgetHook still stops the run on time. A run resumed from a checkpoint keeps
    the horizon and anchor that checkpoint holds and is not refitted."""

    def __init__(self, max_minutes: float, first: int = 5, last: int = 40, margin: float = 0.97,
                 refit_fractions: tuple[float, ...] = (0.1, 0.25, 0.4, 0.55, 0.7, 0.85),
                 refit_tolerance: float = 0.03):
        self.max_s, self.first, self.last, self.margin = 60.0 * float(max_minutes), int(first), int(last), margin
        self.refit_fractions, self.refit_tolerance = tuple(refit_fractions), float(refit_tolerance)
        self.t_first: float | None = None

    def before_train(self, state: LoopState) -> None:
        self.t0, self.active = time.monotonic(), state.start == 0
        self.cap, self.next_refit = state.total, 0
        self.fractions_left = sorted(self.refit_fractions)

    def after_step(self, state: LoopState) -> None:
        if not self.active:
            return
        if state.step == self.first:
            self.t_first, self.step_first = time.monotonic(), state.step
        elif state.step == self.last and self.t_first is not None:
            self._fit(state, first_fit=True)
        elif self.next_refit and state.step == self.next_refit:
            self._fit(state, first_fit=False)

    def _fit(self, state: LoopState, first_fit: bool) -> None:
        now = time.monotonic()
        per_step = (now - self.t_first) / (state.step - self.step_first)
        window = f"{self.step_first}-{state.step}"
        self.t_first, self.step_first = now, state.step  # the next fit times the steps from here
        fit_steps = state.step + int(self.margin * max(0.0, self.max_s - (now - self.t0)) / per_step)
        horizon = torch.tensor([float(min(self.cap, max(fit_steps, state.step + 1)))], device=state.device)
        if state.dinfo.world > 1:
            dist.all_reduce(horizon, op=dist.ReduceOp.MIN)
        new_total, old_total = int(horizon.item()), state.total
        if first_fit or abs(new_total - state.total) > self.refit_tolerance * state.total:
            o = state.cfg.optim
            if state.step > int(o.warmup_steps):  # inside the warm-up the cosine has not started: no anchor
                state.schedule_anchor = (state.step, schedule_progress(state.step, int(o.warmup_steps), old_total,
                                                                       state.schedule_anchor))
            state.total = state.cfg.train.max_steps = new_total
            state.scheduler.lr_lambdas = [lr_lambda_factory(int(o.warmup_steps), state.total, o.schedule,
                                                            state.schedule_anchor)
                                          for _ in state.scheduler.lr_lambdas]
            if state.dinfo.main:
                print(f"train.schedule_span=minutes: {per_step:.3f} s/step over steps {window}; "
                      f"the LR schedule spans {state.total} steps", flush=True)
        # a fraction fires once: a refit that moved the horizon up also moves its own mark past this step,
        # and firing there again would time a window of a few dozen steps (the demo of 2026-12-21: 739 and 788)
        self.fractions_left = [f for f in self.fractions_left if int(f * old_total) > state.step]
        later = [s for s in (int(f * state.total) for f in self.fractions_left) if s > state.step]
        self.next_refit = min(later) if later else 0


def cpr_teacher_probability(p_start: float, p_end: float | None, step: int, total: int) -> float:
    """The teacher-forcing probability at ``step`` of a ``total``-step schedule: ``p_start``
    (``loss.cpr_gt_maps``) at step 0, moving linearly to ``p_end`` (``loss.cpr_gt_maps_end``) at the
    last step, ``p_start`` throughout when ``p_end`` is None; held at ``p_end`` past the horizon.

    p(step) = p_start + (p_end - p_start) * min(step / max(total - 1, 1), 1)"""
    check_probability("loss.cpr_gt_maps", p_start)
    check_probability("loss.cpr_gt_maps_end", p_end)
    if p_end is None:
        return p_start
    return p_start + (p_end - p_start) * min(step / max(total - 1, 1), 1.0)


def cpr_teacher_maps(batch: dict, p: float, seed: int, step: int, rank: int, blur_sigma_px: float = 0.0,
                     region: str = "all") -> tuple[torch.Tensor, torch.Tensor] | None:
    """``loss.cpr_gt_maps`` = ``p``: SymNet's ``teacher_maps`` for a training batch (the GT maps,
    blurred by ``blur_sigma_px`` output pixels (``loss.cpr_gt_maps_blur``, :func:`blur_maps`), and
    which samples' CPR reads them, each with probability p), or None when p is 0. The draw
    depends only on (seed, step, rank), so a resumed run draws the same.

    ``region`` (``loss.cpr_gt_maps_region``): ``all``, use (B,) bool, a chosen sample's CPR reads
    every GT map; ``visible``, use (B, 2 + d, So, So) bool, it reads the GT visible mask and the GT
    code bits inside the GT visible mask, and keeps the predicted amodal mask and the predicted bits
    of the hidden and outside pixels (what the image does not show)."""
    check_probability("loss.cpr_gt_maps", p)
    check_non_negative("loss.cpr_gt_maps_blur", blur_sigma_px)
    check_choice("loss.cpr_gt_maps_region", region, "cpr_teacher_maps")
    if p == 0:
        return None
    g = torch.Generator().manual_seed(int(np.random.SeedSequence([seed, step, rank, 4099]).generate_state(1)[0]))
    use = (torch.rand(batch["obj_index"].shape[0], generator=g) < p).to(batch["obj_index"].device)
    maps = blur_maps(gt_cpr_maps(batch), blur_sigma_px)
    if region == "visible":
        shown = batch["mask_visib"][:, None] > 0.5
        use = torch.cat([use[:, None, None, None].expand_as(shown), torch.zeros_like(shown),
                         (use[:, None, None, None] & shown).expand(-1, maps.shape[1] - 2, -1, -1)], dim=1)
    return maps, use


def bit_error_counts(code_logits: torch.Tensor, code_bits: torch.Tensor, mask: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """((d,) number of wrong bits inside ``mask``, () number of mask pixels), over the batch.

    code_logits, code_bits (B,d,H,W); mask (B,H,W) or (B,1,H,W) in {0,1}."""
    m = mask.reshape(mask.shape[0], 1, *mask.shape[-2:]).float()
    wrong = ((code_logits > 0).float() != code_bits.float()).float() * m
    return wrong.sum(dim=(0, 2, 3)), m.sum()


def batch_bit_errors(code_logits: torch.Tensor, code_bits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(d,) fraction of wrong bits inside ``mask``, pooled over the batch (shapes as
    :func:`bit_error_counts`)."""
    wrong, n = bit_error_counts(code_logits, code_bits, mask)
    return wrong / n.clamp_min(1.0)


def mask_iou(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B,) IoU of ``logits > 0`` with a {0,1} target; logits (B,1,H,W), target (B,H,W)."""
    p = (logits[:, 0] > 0)
    t = target > 0.5
    inter = (p & t).flatten(1).sum(1).float()
    union = (p | t).flatten(1).sum(1).float()
    return inter / union.clamp_min(1.0)


class MetricsHook(Hook):
    """Rank 0: a ``metrics.csv`` row every ``every`` steps (mean loss terms, training-batch
    amodal IoU and per-bit errors in the GT amodal mask, lr, the mean gradient norm before clipping
    and the share of steps clipped (empty without ``optim.grad_clip``; steps whose norm is not
    finite, fp16 overflows that the scaler skips, are left out), samples/s) and whenever a hook put
    values into ``state.extra`` (validation); TensorBoard scalars too when asked; progress bar."""

    def __init__(self, run_dir: Path, every: int, bits: int, tensorboard: bool):
        self.run_dir, self.every, self.bits, self.tensorboard = run_dir, max(1, int(every)), int(bits), tensorboard

    def before_train(self, state: LoopState) -> None:
        # loss terms, IoU, bit errors, then grad norm (finite steps), clipped, finite (counts)
        self.acc = torch.zeros(len(METRIC_KEYS) + 1 + self.bits + 3, device=state.device)
        self.n, self.t_log, self.t0 = 0, time.monotonic(), time.monotonic()
        self.metrics = _Metrics(self.run_dir, state.start, self.tensorboard, self.bits) if state.dinfo.main else None
        self.bar = None
        if state.dinfo.main:
            from tqdm import tqdm

            self.bar = tqdm(total=state.total, initial=state.start, desc="train", unit="step",
                            dynamic_ncols=True, mininterval=1.0)

    def after_step(self, state: LoopState) -> None:
        out, b = state.out, state.batch
        with torch.no_grad():
            iou = mask_iou(out["mask_amodal_logits"], b["mask_amodal"]).mean()
            errs = batch_bit_errors(out["code_logits"], b["code_bits"], b["mask_amodal"])
            grad = torch.zeros(3, device=state.device)
            if state.grad_norm is not None:
                norm = state.grad_norm.detach().float()
                finite = torch.isfinite(norm)
                grad = torch.stack([torch.where(finite, norm, 0.0), (finite & (norm > state.cfg.optim.grad_clip)).float(),
                                    finite.float()])
        self.acc += torch.cat([torch.stack([state.losses[k].detach().float() for k in METRIC_KEYS]),
                               iou.reshape(1), errs.float(), grad])
        self.n += 1
        if self.bar is not None:
            if self.bar.total != state.total:  # a hook refitted the horizon (ScheduleToBudgetHook)
                self.bar.total = state.total
            self.bar.update(1)
        # the decision to reduce must be the same on every rank: only rank 0 validates, so a validation
        # between logged steps gets a row of its own (no collective) and the training figures wait
        if state.step % self.every == 0 or state.step == state.total:
            self.flush(state)
        elif state.extra:
            self.write_row(state, None, 0.0)

    def flush(self, state: LoopState) -> None:
        """The training figures averaged since the last flush (all ranks reduce, or none: ``n`` is the
        same on every rank) and what hooks put into ``state.extra``, as one row."""
        vals = None
        if self.n > 0:
            vals = self.acc / self.n
            if state.dinfo.world > 1:
                dist.all_reduce(vals)
                vals /= state.dinfo.world
        now = time.monotonic()
        sps = self.n * int(state.cfg.train.batch_size) * state.dinfo.world / max(now - self.t_log, 1e-9)
        self.write_row(state, vals, sps)
        self.acc.zero_()
        self.t_log, self.n = now, 0

    def write_row(self, state: LoopState, vals: torch.Tensor | None, sps: float) -> None:
        """Rank 0: a ``metrics.csv`` row of ``state.extra`` and, unless ``vals`` is None, the training
        figures; a row without either is not written. ``state.extra`` is emptied on every rank."""
        # a row without training figures carries what hooks added (a validation between logged steps, or
        # the end-of-run one of a run whose last step was already logged); its training columns stay empty
        if state.dinfo.main and (vals is not None or state.extra):
            row = {"step": state.step, "epoch": (state.step - 1) // state.steps_per_epoch,
                   "lr": state.scheduler.get_last_lr()[0], "elapsed_s": round(time.monotonic() - self.t0, 1),
                   **state.extra}
            post = {}
            if vals is not None:
                *v, norm_sum, clipped, finite = vals.tolist()
                grad = {"grad_norm": norm_sum / finite, "grad_clipped": clipped / finite} if finite > 0 else {}
                row.update({**dict(zip(METRIC_KEYS, v)), "train_amodal_iou": v[len(METRIC_KEYS)],
                            **{f"train_bit_err_{i + 1}": e for i, e in enumerate(v[len(METRIC_KEYS) + 1:])},
                            **grad, "samples_per_s": round(sps, 2)})
                post = {"loss": f"{row['loss']:.4f}", "bit1": f"{row['train_bit_err_1']:.2f}", "sps": f"{sps:.1f}"}
            self.metrics.write(row)
            if "val_bit_err_1" in state.extra:
                post["val_bit1"] = f"{state.extra['val_bit_err_1']:.2f}"
            if post:
                self.bar.set_postfix(**post)
        state.extra = {}

    def after_train(self, state: LoopState) -> None:
        if self.n > 0 or state.extra:
            self.flush(state)
        if self.bar is not None:
            self.bar.close()
        if self.metrics is not None:
            self.metrics.close()


class ValidationHook(Hook):
    """Every ``every`` steps and at the end: :func:`validate` on fixed crops (rank 0); the
    figures go into ``state.extra`` (so into ``metrics.csv``) with the prefix ``val_``."""

    def __init__(self, crops, objects: dict, obj_ids: list[int], every: int, batch_size: int):
        self.crops, self.objects, self.obj_ids = crops, objects, obj_ids
        self.every, self.batch_size = max(1, int(every)), int(batch_size)
        self.done_at = -1

    def run(self, state: LoopState) -> None:
        if state.dinfo.main and self.done_at != state.step:
            res = validate(state.eval_model, self.crops, self.objects, self.obj_ids, self.batch_size, state.device)
            state.extra.update({f"val_{k}": v for k, v in res.items()})
            self.done_at = state.step

    def after_step(self, state: LoopState) -> None:
        if state.step % self.every == 0 or state.step == state.total:
            self.run(state)

    def after_train(self, state: LoopState) -> None:
        self.run(state)


@dataclass
class PoseErrors:
    """Per-crop pose errors (:func:`pose_errors`), arrays of length B: ``rot_deg`` float64 (angle to
    the closest symmetric GT rotation), ``add_rel`` float64 (ADD(-S) in object diameters),
    ``sym_type`` str (``none`` / ``discrete`` / ``continuous``), ``t_xy_rel`` and ``t_z_rel`` float64
    (|t_xy - t_xy_gt| and |t_z - t_z_gt| in object diameters, camera frame)."""

    rot_deg: np.ndarray
    add_rel: np.ndarray
    sym_type: np.ndarray
    t_xy_rel: np.ndarray
    t_z_rel: np.ndarray


def pose_errors(R_pred: torch.Tensor, t_pred_mm: torch.Tensor, batch: dict, objects: dict, obj_ids: list[int],
                sym_R: dict[int, np.ndarray]) -> PoseErrors:
    """The pose errors of each crop of a collated ``batch`` (:class:`PoseErrors`): R_pred (B,3,3)
    and t_pred_mm (B,3) against the batch's ``R`` / ``t_mm``; rotations compared over ``sym_R[obj_id]``
    (K,3,3); ADD-S (:func:`symnet.eval.adi`) for symmetric objects, ADD (:func:`symnet.eval.add`) otherwise."""
    from symnet.eval import add, adi
    from symnet.geometry import rotation_angle_deg

    R_p, t_p = R_pred.double().cpu().numpy(), t_pred_mm.double().cpu().numpy()
    R_g, t_g = batch["R"].double().cpu().numpy(), batch["t_mm"].double().cpu().numpy()
    oids = [obj_ids[int(i)] for i in batch["obj_index"]]
    objs = [objects[o] for o in oids]
    rot = [float(np.min(rotation_angle_deg(R_p[j][None], R_g[j] @ sym_R[o]))) for j, o in enumerate(oids)]
    add_mm = [(adi if o.symmetry_type != "none" else add)(R_p[j], t_p[j], R_g[j], t_g[j], o.vertices)
              for j, o in enumerate(objs)]
    diam = np.array([o.diameter for o in objs], dtype=np.float64)
    dt = (t_p - t_g) / diam[:, None]
    return PoseErrors(np.array(rot, dtype=np.float64), np.array(add_mm, dtype=np.float64) / diam,
                      np.array([o.symmetry_type for o in objs]), np.linalg.norm(dt[:, :2], axis=1), np.abs(dt[:, 2]))


def validate(model: SymNet, crops: list[dict], objects: dict, obj_ids: list[int], batch_size: int = 64,
             device: torch.device | str = "cpu") -> dict[str, float]:
    """Masks, codes and poses of ``model`` on fixed crops (sample dicts of docs/interfaces.md).

    Returns ``amodal_iou``, ``visib_iou`` (mean per crop), ``bit_err_i`` (i = 1..d: fraction of
    wrong bits inside the GT amodal mask, pooled; the training target), ``bit_err_i_visib`` (the
    same inside the GT visible mask: what the image shows), ``rot_err_med_deg`` (median over crops of the
    angle to the closest symmetric GT rotation; continuous symmetries at 1 degree),
    ``t_xy_err_med_diam`` / ``t_z_err_med_diam`` (medians of |t_xy - t_xy_gt| and |t_z - t_z_gt|
    in object diameters, camera frame: the depth alone keeps ADD < 0.1 d out of reach once it is
    off by 0.1 d) and ``adds_recall`` (ADD(-S) < 0.1 d: ADD-S for symmetric objects, ADD otherwise,
    the functions of :mod:`symnet.eval`), plus ``adds_recall_<type>`` per symmetry type present.
    """
    was_training = model.training
    model.eval()
    ious_a, ious_v, errs = [], [], []
    counts = {"amodal": [0.0, 0.0], "visib": [0.0, 0.0]}  # mask -> [wrong bits (d,), mask pixels]
    sym_R = {o: objects[o].sym_transforms(math.radians(1.0))[0] for o in obj_ids}
    with torch.no_grad():
        for i in range(0, len(crops), batch_size):
            b = _to_device(torch.utils.data.default_collate(crops[i:i + batch_size]), torch.device(device))
            out = model(b["image"], b["obj_index"], b["box_center"], b["box_size"], b["K"])
            ious_a.append(mask_iou(out["mask_amodal_logits"], b["mask_amodal"]).cpu())
            ious_v.append(mask_iou(out["mask_visib_logits"], b["mask_visib"]).cpu())
            for name in counts:
                w, n = bit_error_counts(out["code_logits"], b["code_bits"], b[f"mask_{name}"])
                counts[name] = [counts[name][0] + w.cpu(), counts[name][1] + float(n)]
            errs.append(pose_errors(out["R"], out["t_mm"], b, objects, obj_ids, sym_R))
    model.train(was_training)
    err = {k: np.concatenate([getattr(e, k) for e in errs]) for k in (f.name for f in fields(PoseErrors))}
    ok_a, types_a = err["add_rel"] < 0.1, err["sym_type"]
    res = {"amodal_iou": float(torch.cat(ious_a).mean()), "visib_iou": float(torch.cat(ious_v).mean()),
           **{f"bit_err_{k + 1}{sfx}": float(v) / max(counts[name][1], 1.0)
              for name, sfx in (("amodal", ""), ("visib", "_visib")) for k, v in enumerate(counts[name][0].tolist())},
           "rot_err_med_deg": float(np.median(err["rot_deg"])),
           "t_xy_err_med_diam": float(np.median(err["t_xy_rel"])), "t_z_err_med_diam": float(np.median(err["t_z_rel"])),
           "adds_recall": float(np.mean(ok_a))}
    for t in ("none", "discrete", "continuous"):
        if (types_a == t).any():
            res[f"adds_recall_{t}"] = float(ok_a[types_a == t].mean())
    return res


def find_resume_checkpoint(ckpt_dir: str | os.PathLike) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint of a run: ``(path, raw dict)``, or None when there is none.

    Candidates are ``last.pt`` and every ``step_XXXXXXX.pt``, newest step first; an unreadable
    one is reported on stderr and skipped, so a run killed at any instant resumes from the last
    step that reached the disk."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return None
    last = ckpt_dir / "last.pt"
    found = []
    last_ckpt = None
    if last.is_file():
        try:
            last_ckpt = read_checkpoint(last, "cpu")
            found.append((int(last_ckpt["step"]), 1, last))
        except ValueError as e:
            print(f"--resume: skipping {last}: {e}", file=sys.stderr)
    for p in ckpt_dir.glob("step_*.pt"):
        tail = p.stem[len("step_"):]
        if tail.isdigit():
            found.append((int(tail), 0, p))
    for _step, _, path in sorted(found, reverse=True):
        if path == last:
            return path, last_ckpt
        try:
            ckpt = read_checkpoint(path, "cpu")
        except ValueError as e:
            print(f"--resume: skipping {path}: {e}", file=sys.stderr)
            continue
        print(f"--resume: {last} is {'older' if last_ckpt is not None else 'missing or unreadable'}; "
              f"resuming from {path}", file=sys.stderr)
        return path, ckpt
    return None


def _with_run_args(cfg: Config, seed: int | None, max_steps: int | None, where: str) -> Config:
    """``cfg`` with train()'s ``seed`` and ``max_steps`` (None: kept), checked like the config's own
    keys: they are set after its check, so ``max_steps=0`` or ``seed=-1`` went through unchecked
    and ``max_steps=2.5`` was cut to 2."""
    for key, value in (("seed", seed), ("max_steps", max_steps)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{where}: {key} must be an integer, got {value!r}")
        setattr(cfg.train, key, int(value))
    validate_config(cfg, where)
    return cfg


def _resolve_config(config: str | os.PathLike | Config | None, overrides: list[str] | None) -> Config:
    if isinstance(config, Config):
        if overrides:
            from symnet.config import apply_overrides

            return apply_overrides(config, overrides)
        validate_config(config, "config")  # a Config built in Python gets the same checks as a file
        return config
    return load_config(config, overrides)


def build_training_model(cfg: Config, data) -> SymNet:
    """A new SymNet for ``data`` (``symnet.data.TrainData``-like: ``.obj_ids``, and with
    ``model.cpr_xyz`` ``.dataset.tables``, whose code-cell centres it then holds)."""
    obj_ids = [int(i) for i in data.obj_ids]
    model = build_model(cfg.model, obj_ids)
    if cfg.model.cpr_xyz:
        from symnet.data import code_prefix_centres

        tables = getattr(data.dataset, "tables", None)
        if tables is None:
            raise ValueError("model.cpr_xyz needs the code tables of the training data (data.dataset.tables)")
        bits = int(cfg.model.bits)
        model.set_code_centres(torch.from_numpy(np.stack([code_prefix_centres(tables[i], bits) for i in obj_ids])))
    return model


def build_training_loss(cfg: Config, data, z_scale: float) -> torch.nn.Module:
    """The run's :class:`symnet.model.losses.SymNetLoss` for ``data`` (``.obj_ids``, ``.objects``,
    and ``.dataset.tables`` where it has them, which ``loss.hidden_part_px`` needs)."""
    obj_ids = [int(i) for i in data.obj_ids]
    tables = getattr(data.dataset, "tables", None)
    return build_loss(cfg.loss, [data.objects[i] for i in obj_ids], z_scale,
                      None if tables is None else [tables[i] for i in obj_ids], int(cfg.model.bits))


def _build_state(data, cfg: Config, run_dir: Path, dinfo: DistInfo, device: torch.device,
                 ckpt: dict | None, steps_per_epoch: int) -> tuple[LoopState, Any]:
    """Model, loss, optimiser, schedule and scaler, restored from ``ckpt`` when given."""
    obj_ids = [int(i) for i in data.obj_ids]
    seed = int(cfg.train.seed)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
    model = build_training_model(cfg, data).to(device)
    loss_fn = build_training_loss(cfg, data, model.z_scale).to(device)
    optimizer = _optimizer(cfg, model)
    total = int(cfg.train.max_steps)
    # a run whose horizon was refitted after its warm-up goes on from the refit's anchor (checkpoints
    # before the key existed, and runs never refitted, hold none)
    stored_anchor = None if ckpt is None else ckpt.get("schedule_anchor")
    anchor = None if stored_anchor is None else (int(stored_anchor[0]), float(stored_anchor[1]))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda_factory(int(cfg.optim.warmup_steps), total, cfg.optim.schedule, anchor))
    cuda = device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=cuda and cfg.train.precision == "fp16")
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        start = int(ckpt["step"])
        _set_rng_state(ckpt["rng"])
    ema_model = None
    if cfg.train.ema_decay is not None:
        ema_model = copy.deepcopy(model).requires_grad_(False)
        if ckpt is not None:
            if ckpt.get("ema") is None:  # resume_config refuses a changed ema_decay: a foreign file
                raise ValueError(f"{run_dir}: the checkpoint has no 'ema' weights but train.ema_decay is set")
            ema_model.load_state_dict(ckpt["ema"])
    extra = {"obj_ids": obj_ids, "scheme": str(getattr(data, "scheme", cfg.data.scheme)),
             "bits": int(getattr(data, "bits", cfg.model.bits)),
             "code_dir": str(data.code_dir) if data.code_dir is not None else None}
    state = LoopState(cfg=cfg, model=model, optimizer=optimizer, scheduler=scheduler, scaler=scaler, dinfo=dinfo,
                      device=device, run_dir=run_dir, payload_extra=extra, total=total, start=start,
                      steps_per_epoch=steps_per_epoch, step=start, ema_model=ema_model, schedule_anchor=anchor)
    return state, loss_fn


def default_hooks(cfg: Config, run_dir: Path, val_crops: list | None = None, data=None) -> list[Hook]:
    """The hooks of a run from its config: non-finite guard, weight average (``train.ema_decay``),
    validation (when ``val_crops``), metrics, time budget, checkpoints -- in that order (the
    average is what validation reads, validation feeds the metrics row; the checkpoint comes last
    so that it holds the step every other hook has seen)."""
    hooks: list[Hook] = [NonFiniteGuard()]
    if cfg.train.ema_decay is not None:
        hooks.append(EMAHook(cfg.train.ema_decay))
    if val_crops:
        hooks.append(ValidationHook(val_crops, data.objects, [int(i) for i in data.obj_ids],
                                    cfg.train.val_every, max(int(cfg.train.batch_size), 32)))
    hooks.append(MetricsHook(run_dir, cfg.train.log_every, cfg.model.bits, cfg.train.metrics == "tensorboard"))
    if cfg.train.max_minutes is not None:
        hooks.append(TimeBudgetHook(cfg.train.max_minutes))
        if cfg.train.schedule_span == "minutes":
            hooks.append(ScheduleToBudgetHook(cfg.train.max_minutes, last=max(15, min(40, int(cfg.optim.warmup_steps)))))
    hooks.append(CheckpointHook(run_dir / "checkpoints", cfg.train.ckpt_every))
    return hooks


def fit(data, cfg: Config, out_dir: str | os.PathLike, resume: bool = False, *,
        val_crops: list | None = None, hooks: list[Hook] | None = None,
        resume_from: tuple[Path, dict[str, Any]] | None = None) -> FitResult:
    """Train on ``data`` (a ``symnet.data.TrainData``-like object: ``.dataset``, ``.obj_ids``,
    ``.objects``, ``.code_dir``, optional ``.scheme`` / ``.bits``) into ``out_dir``.

    ``resume``: continue from the newest readable checkpoint of ``out_dir/checkpoints`` (the
    caller passes the config it holds; :func:`train` does). ``val_crops``: fixed validation
    samples (:func:`symnet.data.build_val_crops`), evaluated every ``train.val_every`` steps.
    ``hooks``: extra :class:`Hook` objects, run after the default ones. ``resume_from``: the
    ``(path, checkpoint)`` that :func:`find_resume_checkpoint` already returned (read once).
    """
    dinfo, device = _init_distributed(cfg.train.device)
    run_dir = Path(out_dir)
    found = resume_from if resume_from is not None else (
        find_resume_checkpoint(run_dir / "checkpoints") if resume else None)
    dataset, sampler, state, loss_fn = _start_run(data, cfg, run_dir, dinfo, device, found, resume)
    cuda = device.type == "cuda"
    net = _training_network(state.model, cfg, dinfo, device)
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.train.precision) if cuda else None
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=int(cfg.data.num_workers),
                                         pin_memory=cuda, persistent_workers=False)
    all_hooks = default_hooks(cfg, run_dir, val_crops, data) + list(hooks or [])
    for h in all_hooks:
        h.before_train(state)
    state.model.train()
    it = iter(loader)
    while state.step < state.total and state.stop is None:
        state.batch = b = _to_device(next(it), device)
        with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            # the schedule's horizon is state.total (the demo refits it to its time budget)
            p_teacher = cpr_teacher_probability(cfg.loss.cpr_gt_maps, cfg.loss.cpr_gt_maps_end, state.step, state.total)
            state.out = net(b["image"], b["obj_index"], b["box_center"], b["box_size"], b["K"],
                            teacher_maps=cpr_teacher_maps(b, p_teacher, cfg.train.seed, state.step, dinfo.rank,
                                                         cfg.loss.cpr_gt_maps_blur, cfg.loss.cpr_gt_maps_region))
        state.losses = loss_fn(state.out, b)
        for h in all_hooks:
            h.after_loss(state)
        state.optimizer.zero_grad(set_to_none=True)
        state.scaler.scale(state.losses["loss"]).backward()
        if cfg.optim.grad_clip and cfg.optim.grad_clip > 0:
            state.scaler.unscale_(state.optimizer)
            state.grad_norm = torch.nn.utils.clip_grad_norm_(state.model.parameters(), cfg.optim.grad_clip)
        state.scaler.step(state.optimizer)
        state.scaler.update()
        state.scheduler.step()
        state.step += 1
        for h in all_hooks:
            h.after_step(state)
    for h in all_hooks:
        h.after_train(state)
    if state.stop and dinfo.main:
        print(state.stop, file=sys.stderr)
    del it
    if dinfo.world > 1:
        # parameters are identical by construction (DDP averages gradients); BN running stats
        # are per rank between DDP's start-of-forward broadcasts: hand back rank 0's everywhere
        for buf in [*state.model.buffers(), *(state.ema_model.buffers() if state.ema_model is not None else [])]:
            dist.broadcast(buf, 0)
        dist.barrier()
    return FitResult(run_dir=run_dir, step=state.step, model=state.eval_model, stopped_on_time=state.stop is not None)


def _start_run(data, cfg: Config, run_dir: Path, dinfo: DistInfo, device: torch.device,
               found: tuple[Path, dict[str, Any]] | None, resume: bool):
    """The run's folder and saved config, the seeded samples and their resumable sampler, and the
    training state (fresh, or restored from the checkpoint ``found``); says which on stderr.
    Returns ``(dataset, sampler, state, loss_fn)``."""
    ckpt = found[1] if found else None
    if dinfo.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if ckpt is None:
            with atomic_write(run_dir / "config.yaml") as f:
                f.write(cfg.to_yaml())
    obj_ids = [int(i) for i in data.obj_ids]
    if ckpt is not None and [int(i) for i in ckpt["obj_ids"]] != obj_ids:
        raise ValueError(f"{found[0]}: trained for objects {ckpt['obj_ids']} but the data has {obj_ids}")
    seed = int(cfg.train.seed)
    dataset = SeededSamples(data.dataset, seed)
    sampler = ResumableBatchSampler(len(dataset), int(cfg.train.batch_size), dinfo.world, dinfo.rank, seed,
                                    int(ckpt["step"]) if ckpt is not None else 0)
    state, loss_fn = _build_state(data, cfg, run_dir, dinfo, device, ckpt, sampler.steps_per_epoch)
    if dinfo.main:
        if ckpt is not None:
            print(f"resuming {run_dir} at step {state.start} ({found[0].name})", file=sys.stderr)
        elif resume:
            print(f"--resume: no checkpoint in {run_dir / 'checkpoints'}, starting from step 0", file=sys.stderr)
    return dataset, sampler, state, loss_fn


def _training_network(model: torch.nn.Module, cfg: Config, dinfo: DistInfo, device: torch.device) -> torch.nn.Module:
    """The module the loop calls: ``model`` itself, wrapped in DDP with several ranks and
    compiled when asked on CUDA (the optimizer and checkpoints always hold ``model``)."""
    cuda = device.type == "cuda"
    net: torch.nn.Module = model
    if dinfo.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if cuda else None)
    if cfg.train.compile and cuda:
        net = torch.compile(net)
    return net


# settings a resumed run may change: they alter neither the weights' history nor the data order
RESUME_SAFE_KEYS = frozenset({"train.max_steps", "train.max_minutes", "train.log_every", "train.ckpt_every",
                              "train.val_every", "train.metrics", "data.num_workers"})


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def resume_config(stored: Config, requested: Config, where: str) -> Config:
    """The config of a resumed run: the stored one with the requested values of
    :data:`RESUME_SAFE_KEYS`; any other difference is a ValueError listing the keys."""
    a, b = _flat(stored.to_dict()), _flat(requested.to_dict())
    unsafe = sorted(k for k in a if a[k] != b.get(k) and k not in RESUME_SAFE_KEYS)
    if unsafe:
        diffs = ", ".join(f"{k}: {a[k]!r} in the run, {b.get(k)!r} asked" for k in unsafe)
        raise ValueError(f"{where}: --resume continues the stored config; these settings differ ({diffs}). "
                         f"Drop them, or start a new run with another --out. Only "
                         f"{', '.join(sorted(RESUME_SAFE_KEYS))} may change on resume")
    from symnet.config import config_from_dict as _from

    merged = stored.to_dict()
    for k in RESUME_SAFE_KEYS:
        sec, key = k.split(".")
        merged[sec][key] = requested.to_dict()[sec][key]
    return _from(merged, source=where)


def resume_request(stored: Config, config: str | os.PathLike | Config | None, overrides: list[str] | None,
                   seed: int | None, max_steps: int | None, where: str) -> Config:
    """The config a resume asks for: ``config`` (None: the stored one) with ``overrides``,
    ``seed`` and ``max_steps``. A run whose horizon was fitted to its time
    (``train.schedule_span=minutes``) keeps its stored ``max_steps`` unless ``max_steps`` or a
    ``train.max_steps`` override asks for another: a config file's ``max_steps`` is only a cap
    and must not stretch the resumed schedule."""
    base = config_from_dict(stored.to_dict(), source=where) if config is None else config  # a copy
    requested = _with_run_args(_resolve_config(base, overrides), seed, max_steps, "train")
    if max_steps is None and stored.train.schedule_span == "minutes" and not any(
            o.split("=", 1)[0].strip() == "train.max_steps" for o in overrides or []):
        requested.train.max_steps = stored.train.max_steps
    return requested


def train(dataset_dir: str | os.PathLike, config: str | os.PathLike | Config | None = None,
          out_dir: str | os.PathLike = "runs/symnet", max_steps: int | None = None, seed: int | None = None,
          resume: bool = False, overrides: list[str] | None = None) -> Path:
    """Train SymNet on a BOP dataset (see the module docstring); returns the run folder.

    ``config``: a YAML path, a shipped name (``cpu_small``, ``tless_pbr``) or a Config (None:
    ``cpu_small``, or on resume the stored one); ``overrides``: ``section.key=value`` strings;
    ``max_steps`` / ``seed`` override ``train.max_steps`` / ``train.seed``. With ``resume`` and a
    checkpoint in ``out_dir/checkpoints`` the stored config is used: only
    :data:`RESUME_SAFE_KEYS` may differ (e.g. ``max_steps`` extends the run), anything else asked
    is an error naming the keys. With ``train.val_every > 0`` the run validates on fixed crops
    of ``train.val_split`` (:func:`symnet.data.build_val_crops`).
    """
    from symnet.data import build_train_data, build_val_crops

    out = Path(out_dir)
    found = find_resume_checkpoint(out / "checkpoints") if resume else None
    if found is not None:
        where = f"{found[0]}: config"
        stored = config_from_dict(found[1]["config"], source=where)
        cfg = resume_config(stored, resume_request(stored, config, overrides, seed, max_steps, where), where)
    else:
        if not resume and (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("*.pt")):
            raise ValueError(f"{out}: the run folder already has checkpoints; pass --resume to continue it "
                             f"or choose another --out")
        cfg = _with_run_args(_resolve_config("cpu_small" if config is None else config, overrides), seed,
                             max_steps, "train")
    main = int(os.environ.get("RANK", "0")) == 0
    data = build_train_data(dataset_dir, cfg, progress=main)
    val = None
    if cfg.train.val_every > 0 and main:
        val = build_val_crops(dataset_dir, cfg, progress=main)
    res = fit(data, cfg, out, resume=resume, val_crops=val, resume_from=found)
    if dist.is_initialized():
        dist.destroy_process_group()
    return res.run_dir


__all__ = ["train", "fit", "load_checkpoint", "read_checkpoint", "save_checkpoint", "FitResult",
           "ResumableBatchSampler", "SeededSamples", "lr_lambda_factory", "schedule_progress", "Hook", "LoopState", "CheckpointHook",
           "MetricsHook", "ValidationHook", "EMAHook", "ema_update", "ema_decay_at", "TimeBudgetHook", "ScheduleToBudgetHook", "NonFiniteGuard", "validate", "pose_errors", "PoseErrors", "default_hooks",
           "find_resume_checkpoint", "resume_config", "resume_request", "RESUME_SAFE_KEYS", "metric_fields"]
