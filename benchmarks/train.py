"""Training throughput: full SymNet step vs the bare encoder+decoder, and the data loader alone.

For each configuration (``cpu_small`` and the paper's ResNet-34 256 -> 128, d = 16) it times

- ``bare``: encoder + decoder + head forward, an L1 on the dense maps, backward, optimiser step
  (the cost any dense-prediction network of this shape pays);
- ``full``: the real training step: SymNet forward incl. CPR and pose decoding, every
  :class:`symnet.model.losses.SymNetLoss` term (symmetry-aware targets, point matching),
  backward, gradient clipping, optimiser step;

on random crops already in memory, and prints samples/s and the ratio full / bare (the target:
the pipeline costs at most 20% over the bare network). With ``--dataset DIR`` it also times the
loader alone (``symnet.data.build_train_data`` + DataLoader, ``data.num_workers``), which must
outrun the full step. On CUDA it reports peak GPU memory too.

usage: python benchmarks/train.py [--smoke] [--device cpu|cuda] [--dataset DIR] [--batch N]
       [--steps N] [--configs cpu_small,paper] [--precision fp32|bf16] [--threads N]
       [--set model.cpr_channels=64 ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from symnet.config import config_from_dict, load_config  # noqa: E402
from symnet.geometry import site_encode  # noqa: E402
from symnet.model import build_model  # noqa: E402
from symnet.model.losses import SymNetLoss  # noqa: E402
from symnet.train import _optimizer  # noqa: E402

PAPER = {"model": {"backbone": "resnet34", "backbone_layers": 4, "input_size": 256, "output_size": 128,
                   "bits": 16, "decoder_channels": 128}}


OVERRIDES: list[str] = []


def _config(name: str, smoke: bool = False):
    from symnet.config import apply_overrides

    return apply_overrides(_base_config(name, smoke), OVERRIDES) if OVERRIDES else _base_config(name, smoke)


def _base_config(name: str, smoke: bool = False):
    if name == "paper":
        cfg = load_config("tless_pbr")
        d = cfg.to_dict()
        d["model"].update(PAPER["model"])
        if smoke:  # same network, smaller crops: the smoke run only checks that everything runs
            d["model"].update(input_size=64, output_size=32)
        return config_from_dict(d)
    return load_config(name)


def _batch(cfg, b: int, n_obj: int, device: torch.device, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    s_in, s_out, d = cfg.model.input_size, cfg.model.output_size, cfg.model.bits
    mask = (torch.rand(b, s_out, s_out, generator=g) > 0.5).float()
    K = torch.tensor([[572.4, 0, 320], [0, 573.6, 240], [0, 0, 1.0]]).expand(b, 3, 3).clone()
    c = torch.rand(b, 2, generator=g) * 100 + 270
    s = torch.rand(b, generator=g) * 80 + 100
    t = torch.cat([torch.rand(b, 2, generator=g) * 100 - 50, torch.rand(b, 1, generator=g) * 300 + 600], 1)
    q = torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1)
    import roma

    R = roma.unitquat_to_rotmat(q)
    batch = {"image": torch.rand(b, 3, s_in, s_in, generator=g), "obj_index": torch.arange(b) % n_obj,
             "mask_visib": mask, "mask_amodal": mask, "code_bits": (torch.rand(b, d, s_out, s_out, generator=g) > 0.5).float(),
             "R_allo": R, "R": R, "t_mm": t, "K": K, "box_center": c, "box_size": s,
             "site": site_encode(t, K, c, s)}
    return {k: v.to(device) for k, v in batch.items()}


def _loss_tables(cfg, n_obj: int):
    # T-LESS-like tables: object 0 continuous (126 discretised rotations), others 2-fold
    step = cfg.loss.sym_disc_step
    n = int(torch.ceil(torch.tensor(torch.pi / step)))
    ang = torch.arange(n) * 2 * torch.pi / n
    cz, sz = torch.cos(ang), torch.sin(ang)
    cont = torch.zeros(n, 3, 3)
    cont[:, 0, 0], cont[:, 0, 1], cont[:, 1, 0], cont[:, 1, 1], cont[:, 2, 2] = cz, -sz, sz, cz, 1
    two = torch.stack([torch.eye(3), torch.diag(torch.tensor([-1.0, -1.0, 1.0]))])
    sym = [cont] + [two] * (n_obj - 1)
    pts = [torch.randn(cfg.loss.pm_points, 3) * 30 for _ in range(n_obj)]
    hidden = None
    if cfg.loss.hidden_part_px > 0:
        # as `hidden_part_tables` gives them: the last object a mixture (a 2-fold body whose
        # breaking part carries an eighth of the codes), the others none, so the step pays for
        # the hidden-part test as training does
        bodies = [None] * (n_obj - 1) + [(two, torch.zeros(2, 3))]
        part_codes = torch.zeros(n_obj, 2 ** cfg.model.bits, dtype=torch.bool)
        part_codes[-1, : max(1, 2 ** cfg.model.bits // 8)] = True
        hidden = (bodies, part_codes)
    return sym, pts, [100.0] * n_obj, hidden


def bench_steps(name: str, b: int, steps: int, device: torch.device, precision: str, n_obj: int = 3,
                warmup: int = 2, smoke: bool = False) -> dict:
    cfg = _config(name, smoke)
    torch.manual_seed(0)
    model = build_model(cfg.model, list(range(1, n_obj + 1))).to(device).train()
    sym, pts, ext, hidden = _loss_tables(cfg, n_obj)
    loss_fn = SymNetLoss(cfg.loss, sym, pts, ext, model.z_scale, hidden_parts=hidden).to(device)
    opt = _optimizer(cfg, model.parameters())  # the training loop's optimiser (fused where torch has it)
    batch = _batch(cfg, b, n_obj, device)
    amp = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    targets = torch.cat([batch["mask_visib"][:, None], batch["mask_amodal"][:, None], batch["code_bits"]], 1)

    def bare():
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            img = batch["image"].contiguous(memory_format=torch.channels_last)
            dense = model.dense(img, batch["obj_index"])
        loss = (torch.sigmoid(dense.float()) - targets).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def full():
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            out = model(batch["image"], batch["obj_index"], batch["box_center"], batch["box_size"], batch["K"])
        loss = loss_fn(out, batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    # interleave the two (bare, full, bare, full, ...) and take medians: on a shared machine the
    # load drifts, and timing one after the other would charge the drift to one of them
    for _ in range(warmup):
        bare()
        full()
    times: dict[str, list[float]] = {"bare": [], "full": []}
    res = {}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for _ in range(steps):
        for key, fn in (("bare", bare), ("full", full)):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[key].append(time.perf_counter() - t0)
    for key in times:
        res[key] = b / float(np.median(times[key]))
    if device.type == "cuda":
        res["peak_mem_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return res


def bench_loader(dataset: Path, name: str, b: int, batches: int) -> float:
    from symnet.data import build_train_data
    from symnet.train import ResumableBatchSampler, SeededSamples

    cfg = _config(name)
    data = build_train_data(dataset, cfg, progress=False)
    ds = SeededSamples(data.dataset, 0)
    sampler = ResumableBatchSampler(len(ds), b, 1, 0, 0)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, num_workers=cfg.data.num_workers)
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return b * batches / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny batches, 1 step: checks it runs (seconds)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dataset", type=Path, default=None, help="BOP dataset with code tables: time the loader")
    ap.add_argument("--batch", type=int, default=None, help="batch (default 32; paper on CPU: 4)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--configs", default="cpu_small,paper")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"])
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every config, e.g. model.cpr_channels=64")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    global OVERRIDES
    OVERRIDES = list(a.set)
    device = torch.device(a.device)
    print(f"device {device} ({torch.cuda.get_device_name(device) if device.type == 'cuda' else 'CPU'}), "
          f"torch threads {torch.get_num_threads()}, precision {a.precision}")
    for name in a.configs.split(","):
        b = a.batch or (1 if a.smoke else (4 if name == "paper" and device.type == "cpu" else 32))
        steps = a.steps or (1 if a.smoke else (3 if name == "paper" and device.type == "cpu" else 10))
        r = bench_steps(name, b, steps, device, a.precision, warmup=1 if a.smoke else 2, smoke=a.smoke)
        mem = f", peak GPU memory {r['peak_mem_gib']:.2f} GiB" if "peak_mem_gib" in r else ""
        print(f"{name:10s} batch {b:3d}: bare encoder+decoder {r['bare']:8.1f} samples/s, full step "
              f"{r['full']:8.1f} samples/s, full/bare cost {r['bare'] / r['full']:.2f}x{mem}")
        if a.dataset is not None:
            lb = 4 if a.smoke else 8
            sps = bench_loader(a.dataset, name, b, lb)
            print(f"{name:10s} loader alone ({_config(name).data.num_workers} workers): {sps:8.1f} samples/s")


if __name__ == "__main__":
    main()
