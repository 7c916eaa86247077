"""Learning experiments: train on a BOP dataset and print validation curves on fixed crops.

    python benchmarks/learning.py --dataset DS --val-dataset DS2 --steps 500 --val-every 250 \
        --out runs/exp_name [--seed 0] [--val-jitter 0.25] [key=value ...]

Trains ``cpu_small`` (plus the overrides) on ``--dataset`` with validation (per-bit error in the
GT amodal mask, amodal IoU, median symmetric rotation error, ADD(-S) recall) on crops of
``--val-dataset``'s test split (GT boxes, no augmentation: crops the training never saw), and
prints one row per validation step; ``--val-jitter S`` then also validates with the GT boxes
jittered by S (a detector's boxes). ``--ema-decays 0.99,0.998`` keeps exponential moving averages
of the weights beside the run (``train.ema_decay``'s update, which the run itself does not read,
so its trajectory is unchanged) and validates each at the end: one run compares several decays
with the plain weights. The figures of BENCHMARKS.md "Learning" come from it.
"""

from __future__ import annotations

import argparse
import copy
import csv
import sys
import time
from pathlib import Path

import torch


def _figures(v: dict) -> str:
    """A validation result (``symnet.train.validate``) as one row: IoU, bits 1-3, bit 1 in the
    visible mask, rotation median, depth error median (diameters), ADD(-S) recall."""
    return (f"{v['amodal_iou']:.3f} {v['bit_err_1']:.3f} {v['bit_err_2']:.3f} {v['bit_err_3']:.3f} "
            f"{v['bit_err_1_visib']:.3f} {v['rot_err_med_deg']:.1f} {v['t_z_err_med_diam']:.3f} {v['adds_recall']:.3f}")


def print_per_object(model, val: list[dict], objects: dict, obj_ids: list[int]) -> None:
    """Validation figures of ``model`` per object on the crops ``val``, then over all of them."""
    from symnet.train import validate

    print("per object (val crops): obj type n amodal_iou b1 b2 b3 b1v rot_med_deg tz_med_diam adds")
    for k, oid in enumerate(obj_ids):
        sub = [c for c in val if int(c["obj_index"]) == k]
        if sub:
            print(f"  {oid} {objects[oid].symmetry_type:>10} {len(sub):>3} {_figures(validate(model, sub, objects, obj_ids))}")
    print(f"  all {'':>10} {len(val):>3} {_figures(validate(model, val, objects, obj_ids))}")


def stop_at_step(step: int):
    """A ``symnet.train.Hook`` that ends the run after ``step`` steps (the schedule is not changed)."""
    from symnet.train import Hook

    class StopAtStep(Hook):
        def after_step(self, state) -> None:
            if state.step >= step:
                state.stop = f"--stop-at {step}"

    return StopAtStep()


def shadow_averages(decays: list[float]) -> list:
    """``symnet.train.Hook`` objects, one per decay, each keeping its own moving average of the
    weights (``.model``; :func:`symnet.train.ema_update` at :func:`symnet.train.ema_decay_at`, as
    ``train.ema_decay`` does) without touching the run; a resumed run restarts them."""
    from symnet.train import Hook, ema_decay_at, ema_update

    class ShadowAverage(Hook):
        def __init__(self, decay: float):
            self.decay, self.model = float(decay), None

        def before_train(self, state) -> None:
            self.model = copy.deepcopy(state.model).requires_grad_(False)

        def after_step(self, state) -> None:
            ema_update(self.model, state.model, ema_decay_at(self.decay, state.step))

    return [ShadowAverage(d) for d in decays]


def add_common_args(ap: argparse.ArgumentParser, steps: int, val_every: int) -> None:
    """The options both learning benchmarks take."""
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--config", default="cpu_small")
    ap.add_argument("--steps", type=int, default=steps)
    ap.add_argument("--val-every", type=int, default=val_every)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("overrides", nargs="*")


def print_curves(metrics_csv: Path, bits: int) -> None:
    """One row per validation step of a run's metrics.csv: IoU, every bit (amodal mask), bits
    1-3 in the visible mask, rotation error median, depth error median (diameters), ADD(-S) recall."""
    cols = ["val_amodal_iou", *(f"val_bit_err_{i + 1}" for i in range(bits)),
            *(f"val_bit_err_{i + 1}_visib" for i in range(min(3, bits))), "val_rot_err_med_deg",
            "val_t_z_err_med_diam", "val_adds_recall"]
    print("step  " + " ".join(c.replace("val_", "").replace("bit_err_", "b").replace("_visib", "v") for c in cols))
    with open(metrics_csv, newline="") as f:
        for r in csv.DictReader(f):
            if r.get("val_amodal_iou"):
                print(f"{r['step']:>5} " + " ".join(f"{float(r[c]):.3f}" for c in cols))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap, steps=500, val_every=250)
    ap.add_argument("--val-dataset", type=Path, default=None, help="default: --dataset")
    ap.add_argument("--val-crops", type=int, default=256)
    ap.add_argument("--val-jitter", type=float, default=None, metavar="S",
                    help="at the end, also validate on the same instances with boxes jittered by scale and "
                         "shift S (geometry.dzi_box): how the model takes a detector's imprecise boxes")
    ap.add_argument("--minutes", type=float, default=None,
                    help="train for this many minutes of wall time (train.max_minutes; with the config's "
                         "train.schedule_span=minutes the cosine spans the steps that fit, --steps caps them): "
                         "runs compared at equal time, as the demo trains")
    ap.add_argument("--stop-at", type=int, default=None,
                    help="stop after this many steps while the LR schedule spans --steps (what the demo's "
                         "time budget does when it stops before train.max_steps)")
    ap.add_argument("--ema-decays", default=None, metavar="D1,D2",
                    help="also keep moving averages of the weights with these decays and validate each at "
                         "the end (the run itself is unchanged)")
    a = ap.parse_args(argv)
    decays = [float(d) for d in a.ema_decays.split(",")] if a.ema_decays else []
    if any(not 0.0 <= d < 1.0 for d in decays):
        ap.error(f"--ema-decays: every decay must be in [0, 1), got {a.ema_decays}")
    torch.set_num_threads(a.threads)
    from symnet.config import load_config
    from symnet.data import build_train_data, build_val_crops
    from symnet.train import fit

    cfg = load_config(a.config, a.overrides)
    cfg.train.max_steps, cfg.train.seed, cfg.train.val_every = a.steps, a.seed, a.val_every
    cfg.train.val_crops, cfg.train.max_minutes = a.val_crops, a.minutes
    t0 = time.perf_counter()
    data = build_train_data(a.dataset, cfg, progress=False)
    val = build_val_crops(a.val_dataset or a.dataset, cfg, progress=False, code_dir=data.code_dir)
    t1 = time.perf_counter()
    averages = shadow_averages(decays)
    res = fit(data, cfg, a.out, val_crops=val, hooks=([stop_at_step(a.stop_at)] if a.stop_at else []) + averages)
    t2 = time.perf_counter()
    print(f"# {' '.join(a.overrides) or 'baseline'} seed {a.seed}: data {t1 - t0:.0f} s, train {t2 - t1:.0f} s, "
          f"{res.step} steps")
    print_curves(a.out / "metrics.csv", cfg.model.bits)
    crop_sets = [("", val)]
    if a.val_jitter is not None:
        crop_sets.append((f"boxes jittered by scale and shift {a.val_jitter}", build_val_crops(
            a.val_dataset or a.dataset, cfg, progress=False, code_dir=data.code_dir,
            box_jitter=(a.val_jitter, a.val_jitter))))
    for label, crops in crop_sets:
        if label:
            print(f"# {label}:")
        print_per_object(res.model, crops, data.objects, data.obj_ids)
        for h in averages:
            print(f"# {label + ', ' if label else ''}moving average of the weights, decay {h.decay}:")
            print_per_object(h.model, crops, data.objects, data.obj_ids)
    return 0


if __name__ == "__main__":
    sys.exit(main())
