"""Training: one loop from a single CPU to many GPUs (``torchrun``, PyTorch DDP).

``symnet train DATASET_DIR --config CFG --out RUN_DIR [--max-steps N] [--seed S] [--resume]
[key=value ...]`` calls :func:`train`. A run folder holds

- ``config.yaml``: the full resolved config (every value, defaults included);
- ``metrics.csv``: one row every ``train.log_every`` steps (losses, lr, samples/s), plus
  TensorBoard events in ``tb/`` when ``train.metrics=tensorboard`` and tensorboard is installed;
- ``checkpoints/step_XXXXXXX.pt`` every ``train.ckpt_every`` steps and at the end, and
  ``last.pt``, written atomically (temp file + rename), loadable with
  ``torch.load(weights_only=True)``: ``{'model', 'optimizer', 'scheduler', 'scaler', 'step',
  'rng', 'config', 'obj_ids', 'scheme', 'bits', 'code_dir'}``.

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
time (checked by all ranks together); the LR schedule still spans ``train.max_steps``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from symnet.bop import atomic_write, atomic_write_bytes
from symnet.config import Config, config_from_dict, load_config
from symnet.model import SymNet, build_model
from symnet.model.losses import build_loss

CKPT_KEYS = ("model", "step", "config", "obj_ids")
METRIC_KEYS = ("loss", "mask", "code", "rot", "trans", "pm")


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
    return ckpt


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[SymNet, dict[str, Any]]:
    """A trained :class:`SymNet` (eval mode, on ``device``) and its metadata.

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
        model.load_state_dict(ckpt["model"])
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
        torch.manual_seed(s)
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


def lr_lambda_factory(warmup: int, total: int, schedule: str):
    """LR factor for step s: linear warm-up over ``warmup`` steps, then cosine to 0 at ``total``
    (or constant)."""
    def f(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        if schedule == "constant":
            return 1.0
        p = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.5 * (1.0 + math.cos(math.pi * p))
    return f


def _optimizer(cfg: Config, params) -> torch.optim.Optimizer:
    o = cfg.optim
    name = o.optimizer.lower()
    if name == "adamw":
        return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay)
    if name == "adam":
        return torch.optim.Adam(params, lr=o.lr, weight_decay=o.weight_decay)
    if name == "sgd":
        return torch.optim.SGD(params, lr=o.lr, momentum=0.9, weight_decay=o.weight_decay)
    raise ValueError(f"optim.optimizer must be adamw, adam or sgd, got {o.optimizer!r}")


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


class _Metrics:
    """Rank-0 metrics: CSV rows (and TensorBoard scalars when asked and available)."""

    FIELDS = ("step", "epoch", *METRIC_KEYS, "lr", "samples_per_s", "elapsed_s")

    def __init__(self, run_dir: Path, start_step: int, tensorboard: bool):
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
            for k in (*METRIC_KEYS, "lr", "samples_per_s"):
                self.tb.add_scalar(k, row[k], row["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------------------
# The loop


@dataclass
class FitResult:
    run_dir: Path
    step: int
    model: torch.nn.Module  # the bare SymNet (not the DDP / compiled wrapper)
    stopped_on_time: bool = False


def _resolve_config(config: str | os.PathLike | Config | None, overrides: list[str] | None) -> Config:
    if isinstance(config, Config):
        if overrides:
            from symnet.config import apply_overrides

            return apply_overrides(config, overrides)
        return config
    return load_config(config, overrides)


def fit(data, cfg: Config, out_dir: str | os.PathLike, resume: bool = False) -> FitResult:
    """Train on ``data`` (a ``symnet.data.TrainData``-like object: ``.dataset``, ``.obj_ids``,
    ``.objects``, ``.code_dir``, optional ``.scheme`` / ``.bits``) into ``out_dir``.

    ``resume``: continue from ``out_dir/checkpoints/last.pt`` (the caller passes the config that
    checkpoint holds; :func:`train` does).
    """
    dinfo, device = _init_distributed(cfg.train.device)
    run_dir = Path(out_dir)
    ckpt_dir = run_dir / "checkpoints"
    last = ckpt_dir / "last.pt"
    ckpt = read_checkpoint(last, "cpu") if resume and last.is_file() else None
    if dinfo.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if ckpt is None:
            with atomic_write(run_dir / "config.yaml") as f:
                f.write(cfg.to_yaml())

    obj_ids = [int(i) for i in data.obj_ids]
    if ckpt is not None and [int(i) for i in ckpt["obj_ids"]] != obj_ids:
        raise ValueError(f"{last}: trained for objects {ckpt['obj_ids']} but the data has {obj_ids}")
    seed = int(cfg.train.seed)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
    model = build_model(cfg.model, obj_ids).to(device)
    loss_fn = build_loss(cfg.loss, [data.objects[i] for i in obj_ids], model.z_scale).to(device)
    optimizer = _optimizer(cfg, model.parameters())
    total = int(cfg.train.max_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda_factory(int(cfg.optim.warmup_steps), total, cfg.optim.schedule))
    cuda = device.type == "cuda"
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.train.precision) if cuda else None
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
        if dinfo.main:
            print(f"resuming {run_dir} at step {start}", file=sys.stderr)
    elif resume and dinfo.main:
        print(f"--resume: no checkpoint in {ckpt_dir}, starting from step 0", file=sys.stderr)

    net: torch.nn.Module = model
    if dinfo.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if cuda else None)
    if cfg.train.compile and cuda:
        net = torch.compile(net)

    dataset = SeededSamples(data.dataset, seed)
    sampler = ResumableBatchSampler(len(dataset), int(cfg.train.batch_size), dinfo.world, dinfo.rank, seed, start)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=int(cfg.data.num_workers),
                                         pin_memory=cuda, persistent_workers=False)

    def payload(step: int) -> dict[str, Any]:
        return {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict(), "step": step,
                "rng": _rng_state(), "config": cfg.to_dict(), "obj_ids": obj_ids,
                "scheme": str(getattr(data, "scheme", cfg.data.scheme)),
                "bits": int(getattr(data, "bits", cfg.model.bits)),
                "code_dir": str(data.code_dir) if data.code_dir is not None else None}

    def checkpoint(step: int) -> None:
        if dinfo.main:
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            buf = io.BytesIO()
            torch.save(payload(step), buf)
            atomic_write_bytes(ckpt_dir / f"step_{step:07d}.pt", buf.getvalue())
            atomic_write_bytes(last, buf.getvalue())

    metrics = _Metrics(run_dir, start, cfg.train.metrics == "tensorboard") if dinfo.main else None
    bar = None
    if dinfo.main:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True, mininterval=1.0)

    t_start = time.monotonic()
    t_log, n_log = t_start, 0
    acc = torch.zeros(len(METRIC_KEYS), device=device)
    step, stopped = start, False
    log_every, ckpt_every = max(1, int(cfg.train.log_every)), max(1, int(cfg.train.ckpt_every))
    max_s = None if cfg.train.max_minutes is None else 60.0 * float(cfg.train.max_minutes)
    model.train()
    it = iter(loader)
    while step < total:
        batch = _to_device(next(it), device)
        with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = net(batch["image"], batch["obj_index"], batch["box_center"], batch["box_size"], batch["K"])
        losses = loss_fn(out, batch)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(losses["loss"]).backward()
        if cfg.optim.grad_clip and cfg.optim.grad_clip > 0:
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        scaler.step(optimizer)
        scaler.update()
        scheduler.step()
        step += 1
        acc += torch.stack([losses[k].detach().float() for k in METRIC_KEYS])
        n_log += 1

        if bar is not None:
            bar.update(1)
        if step % log_every == 0 or step == total:
            vals = acc / n_log
            if dinfo.world > 1:
                dist.all_reduce(vals)
                vals /= dinfo.world
            now = time.monotonic()
            sps = n_log * int(cfg.train.batch_size) * dinfo.world / max(now - t_log, 1e-9)
            if dinfo.main:
                row = {"step": step, "epoch": (step - 1) // sampler.steps_per_epoch,
                       **{k: float(v) for k, v in zip(METRIC_KEYS, vals.tolist())},
                       "lr": scheduler.get_last_lr()[0], "samples_per_s": round(sps, 2),
                       "elapsed_s": round(now - t_start, 1)}
                metrics.write(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{sps:.1f}")
            acc.zero_()
            t_log, n_log = now, 0
        if step % ckpt_every == 0 and step < total:
            checkpoint(step)
        if max_s is not None:
            flag = torch.tensor([float(time.monotonic() - t_start > max_s)], device=device)
            if dinfo.world > 1:
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            if flag.item() > 0:
                stopped = True
                break
    checkpoint(step)
    if bar is not None:
        bar.close()
        if stopped:
            print(f"stopped on train.max_minutes={cfg.train.max_minutes} at step {step}/{total}", file=sys.stderr)
    if metrics is not None:
        metrics.close()
    del it
    if dinfo.world > 1:
        # parameters are identical by construction (DDP averages gradients); BN running stats
        # are per rank between DDP's start-of-forward broadcasts: hand back rank 0's everywhere
        for buf in model.buffers():
            dist.broadcast(buf, 0)
        dist.barrier()
    return FitResult(run_dir=run_dir, step=step, model=model, stopped_on_time=stopped)


def train(dataset_dir: str | os.PathLike, config: str | os.PathLike | Config | None = "cpu_small",
          out_dir: str | os.PathLike = "runs/symnet", max_steps: int | None = None, seed: int | None = None,
          resume: bool = False, overrides: list[str] | None = None) -> Path:
    """Train SymNet on a BOP dataset (see the module docstring); returns the run folder.

    ``config``: a YAML path, a shipped name (``cpu_small``, ``tless_pbr``) or a Config;
    ``overrides``: ``section.key=value`` strings; ``max_steps`` / ``seed`` override
    ``train.max_steps`` / ``train.seed``. With ``resume`` and a ``last.pt`` in
    ``out_dir/checkpoints`` the stored config is used (``max_steps`` may still extend it).
    """
    from symnet.data import build_train_data

    out = Path(out_dir)
    last = out / "checkpoints" / "last.pt"
    if resume and last.is_file():
        cfg = config_from_dict(read_checkpoint(last)["config"], source=f"{last}: config")
    else:
        if not resume and last.is_file():
            raise ValueError(f"{out}: the run folder already has checkpoints; pass --resume to continue it "
                             f"or choose another --out")
        cfg = _resolve_config(config, overrides)
        if seed is not None:
            cfg.train.seed = int(seed)
    if max_steps is not None:
        cfg.train.max_steps = int(max_steps)
    main = int(os.environ.get("RANK", "0")) == 0
    data = build_train_data(dataset_dir, cfg, progress=main)
    res = fit(data, cfg, out, resume=resume)
    if dist.is_initialized():
        dist.destroy_process_group()
    return res.run_dir


__all__ = ["train", "fit", "load_checkpoint", "read_checkpoint", "save_checkpoint", "FitResult",
           "ResumableBatchSampler", "SeededSamples", "lr_lambda_factory"]
