"""How good can CPR be? Train the pose head alone on the GT maps and print its validation curves.

    python benchmarks/cpr_oracle.py --dataset DS --val-dataset DS2 --steps 4000 --val-every 1000 \
        --out runs/oracle [--seed 0] [--bits-kept K] [--flip P1,P2,...] [--batch 32] [key=value ...]

SymNet's CPR regresses the pose from the predicted masks and code maps. Here it gets the GT
maps of the training crops instead (visible mask, amodal mask, code bits at ``model.output_size``,
the crops and DZI jitter of ``cpu_small`` plus the overrides) and only its weights train, with
the pose losses of training (rotation, SITE, point matching). ``--bits-kept K`` sets the code bits
after the first K to 0.5 (no information, as when a network has learned only the coarse bits);
``--flip P1,P2,...`` flips bit k of every pixel with probability P_k (the last rate for the bits
beyond the list: i.i.d. bit errors at a network's measured rates, ``speed.corrupt_bits``). Validation
on the GT boxes of ``--val-dataset``'s test split, with the same corruption drawn once: rotation
error median (closest symmetric GT), ADD(-S) < 0.1 d per symmetry type, the depth error |dz| / z
(median) and the share of crops whose translation error is below 0.1 d. It separates what the
pose head cannot learn from what the predicted maps do not give it (BENCHMARKS.md "Learning").
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from speed import corrupt_bits


def gt_maps(batch: dict, bits_kept: int, flip: list[float], rng: np.random.Generator) -> torch.Tensor:
    """(B, 2 + d, So, So) float32 CPR input maps from a collated batch's GT: visible mask, amodal
    mask, code bits, bit k flipped with probability ``flip[k]`` (:func:`speed.corrupt_bits`, draws
    from ``rng``), then the bits after the first ``bits_kept`` set to 0.5."""
    from symnet.model.net import gt_cpr_maps

    maps = gt_cpr_maps(batch)
    if any(r > 0 for r in flip):
        maps[:, 2:] = torch.from_numpy(corrupt_bits(maps[:, 2:].numpy(), flip, rng))
    maps[:, 2 + bits_kept:] = 0.5
    return maps


def pose_figures(model, val_batches: list[tuple[dict, torch.Tensor]], objects: dict, obj_ids: list[int]) -> dict:
    """Rotation median (deg), ADD(-S) recall (all, per symmetry type), |dz| / z median, in-plane
    translation error median (d) and the share with |t - t_gt| < 0.1 d, on the validation batches."""
    from symnet.train import pose_errors

    sym_R = {o: objects[o].sym_transforms(math.radians(1.0))[0] for o in obj_ids}
    rot, e_rel, types, dz, dxy, t_ok = [], [], [], [], [], []
    model.eval()
    with torch.no_grad():
        for b, maps in val_batches:
            p = model.pose_from_maps(maps, b["obj_index"], b["box_center"], b["box_size"], b["K"])
            e = pose_errors(p["R"], p["t_mm"], b, objects, obj_ids, sym_R)
            rot += e.rot_deg.tolist()
            e_rel += e.add_rel.tolist()
            types += e.sym_type.tolist()
            dz += ((p["t_mm"][:, 2].double() - b["t_mm"][:, 2].double()).abs() / b["t_mm"][:, 2].double()).tolist()
            dxy += e.t_xy_rel.tolist()
            t_ok += (np.hypot(e.t_xy_rel, e.t_z_rel) < 0.1).tolist()
    model.train()
    ok, types = np.asarray(e_rel) < 0.1, np.asarray(types)
    res = {"rot_med_deg": float(np.median(rot)), "adds": float(ok.mean()), "dz_rel_med": float(np.median(dz)),
           "dxy_med_d": float(np.median(dxy)), "t_within_0.1d": float(np.mean(t_ok))}
    for t in ("continuous", "discrete", "none"):
        res[f"adds_{t}"] = float(ok[types == t].mean()) if (types == t).any() else float("nan")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--val-dataset", type=Path, default=None, help="default: --dataset")
    ap.add_argument("--config", default="cpu_small")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--val-crops", type=int, default=512)
    ap.add_argument("--batch", type=int, default=None, help="default: the config's train.batch_size")
    ap.add_argument("--bits-kept", type=int, default=None, help="default: all of model.bits")
    ap.add_argument("--flip", default="0", help="per-bit flip probabilities, comma separated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    try:
        flip = [float(v) for v in a.flip.split(",")]
    except ValueError:
        ap.error(f"--flip: expected comma-separated probabilities, got {a.flip!r}")
    if not all(0.0 <= r <= 1.0 for r in flip):
        ap.error(f"--flip: expected probabilities in [0, 1], got {a.flip!r}")
    torch.set_num_threads(a.threads)
    from symnet.config import load_config
    from symnet.data import build_train_data, build_val_crops
    from symnet.train import (
        SeededSamples,
        build_training_loss,
        build_training_model,
        lr_lambda_factory,
    )

    # the dense losses see the GT maps and weigh nothing: only CPR's pose losses train
    cfg = load_config(a.config, [*a.overrides, "loss.mask_weight=0", "loss.code_weight=0", "loss.deep_weight=0",
                                 "model.deep_heads=false"])
    cfg.train.seed, cfg.train.val_crops = a.seed, a.val_crops
    bits_kept = cfg.model.bits if a.bits_kept is None else a.bits_kept
    if not 0 <= bits_kept <= cfg.model.bits:
        ap.error(f"--bits-kept: expected 0..{cfg.model.bits} (model.bits), got {bits_kept}")
    batch_size = a.batch or cfg.train.batch_size
    torch.manual_seed(a.seed)
    t0 = time.perf_counter()
    data = build_train_data(a.dataset, cfg, progress=False)
    val = build_val_crops(a.val_dataset or a.dataset, cfg, progress=False, code_dir=data.code_dir)
    rng = np.random.default_rng(a.seed + 1)
    collate = torch.utils.data.default_collate
    val_batches = [(b, gt_maps(b, bits_kept, flip, rng)) for b in (collate(val[i:i + 256]) for i in range(0, len(val), 256))]
    model = build_training_model(cfg, data)
    loss_fn = build_training_loss(cfg, data, model.z_scale)
    opt = torch.optim.Adam(model.cpr.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda_factory(cfg.optim.warmup_steps, a.steps, cfg.optim.schedule))
    samples = SeededSamples(data.dataset, a.seed)
    t1 = time.perf_counter()
    a.out.mkdir(parents=True, exist_ok=True)
    print(f"# cpr_oracle {' '.join(a.overrides) or 'baseline'} bits_kept {bits_kept} flip {a.flip} seed {a.seed} "
          f"batch {batch_size}: data {t1 - t0:.0f} s, {len(val)} val crops")
    cols = ("rot_med_deg", "adds", "adds_continuous", "adds_discrete", "adds_none", "dz_rel_med", "dxy_med_d",
            "t_within_0.1d")
    print("step loss " + " ".join(cols))
    rows = []
    for step in range(1, a.steps + 1):
        b = collate([samples[(step - 1) * batch_size + i] for i in range(batch_size)])
        maps = gt_maps(b, bits_kept, flip, rng)
        out = model.pose_from_maps(maps, b["obj_index"], b["box_center"], b["box_size"], b["K"])
        logits = (maps * 2.0 - 1.0) * 10.0  # the dense terms' inputs; their weights are 0
        out.update(mask_visib_logits=logits[:, 0:1], mask_amodal_logits=logits[:, 1:2], code_logits=logits[:, 2:])
        loss = loss_fn(out, b)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.cpr.parameters(), cfg.optim.grad_clip)
        opt.step()
        sched.step()
        if step % a.val_every == 0 or step == a.steps:
            f = pose_figures(model, val_batches, data.objects, data.obj_ids)
            rows.append({"step": step, "loss": float(loss.detach()), **f})
            print(f"{step} {float(loss.detach()):.3f} " + " ".join(f"{f[c]:.3f}" for c in cols), flush=True)
    print(f"# train {time.perf_counter() - t1:.0f} s")
    from symnet.bop import atomic_write

    with atomic_write(a.out / "oracle.csv") as fh:
        fh.write(",".join(rows[0]) + "\n" + "".join(",".join(f"{v}" for v in r.values()) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
