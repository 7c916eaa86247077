"""Peak memory of ``symnet eval`` against the number of test images (prints figures; not a test).

    .venv/bin/python benchmarks/eval_memory.py [--images 50,200] [--width 320 --height 240]
                                              [--dataset DIR] [--seed 0] [--smoke]

Writes a synthetic BOP dataset (``symnet.synth.make_dataset``, the five built-in objects,
``max(--images)`` test images, no training images) unless ``--dataset`` names one made before,
and a results CSV per image count: every GT instance of the first N test images (scene, image
order) with its pose perturbed (rotation by N(0, 4 deg) about a random axis, translation by
N(0, 4 mm) per axis; a quarter of the rows by 10x that), random scores. Each count is evaluated
with ``symnet.eval.evaluate`` (VSD included: the images have depth) in a fresh process, whose
peak RSS (``ru_maxrss``) is printed next to its RSS before the evaluation (imports and data
loaded). Bounded memory means the peak does not grow with N: the last line prints the ratio.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _rss_mb() -> float:
    """Current resident set size of this process (MiB)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _axis_angle(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def write_inputs(dataset: Path, n_images: int, out_dir: Path, seed: int) -> tuple[Path, Path]:
    """(results CSV, targets JSON) for the first ``n_images`` test images of ``dataset``."""
    from symnet import bop

    ds = bop.BopDataset(dataset)
    images = [(s, i) for s in ds.scene_ids("test") for i in sorted(ds.scene_gt("test", s))]
    if len(images) < n_images:
        raise SystemExit(f"{dataset}: {len(images)} test images, fewer than {n_images}")
    keep = set(images[:n_images])
    targets = [t for t in bop.load_test_targets(dataset / "test_targets_bop19.json")
               if (t["scene_id"], t["im_id"]) in keep]
    rng = np.random.default_rng(seed)
    rows = []
    for s, i in images[:n_images]:
        for g in ds.scene_gt("test", s)[i]:
            scale = 10.0 if rng.random() < 0.25 else 1.0
            R = _axis_angle(rng, np.deg2rad(4.0 * scale * rng.normal())) @ g["cam_R_m2c"]
            t = g["cam_t_m2c"] + rng.normal(scale=4.0 * scale, size=3)
            rows.append(bop.PoseEstimate(s, i, g["obj_id"], float(rng.random()), R, t, 0.1))
    results = out_dir / f"perturbed_{n_images}_synth-test.csv"
    targets_path = out_dir / f"targets_{n_images}.json"
    bop.save_results_csv(results, rows)
    bop.save_test_targets(targets_path, targets)
    return results, targets_path


def child(dataset: str, results: str, targets: str) -> None:
    """Evaluate once in this (fresh) process and print one JSON line of figures."""
    import symnet.render  # noqa: F401  (roma/torch: part of every evaluation's memory)
    from symnet import bop
    from symnet.eval import evaluate

    n_rows = len(bop.load_results_csv(results))
    before = _rss_mb()
    t0 = time.perf_counter()
    scores = evaluate(results, dataset, targets_path=targets, progress=False)
    dt = time.perf_counter() - t0
    print(json.dumps({"rows": n_rows, "targets": scores["counts"]["targets"], "seconds": dt,
                      "rss_before_mb": before, "rss_after_mb": _rss_mb(), "peak_rss_mb": _peak_mb(),
                      "ar": scores["bop19_average_recall"]}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", default="50,200", help="comma-separated test image counts")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--dataset", type=Path, default=None, help="a synthetic dataset made before (reused)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--smoke", action="store_true", help="2 and 4 images at 64x48 (checks the script runs)")
    p.add_argument("--child", nargs=3, metavar=("DATASET", "RESULTS", "TARGETS"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        child(*a.child)
        return
    if a.smoke:
        a.images, a.width, a.height = "2,4", 64, 48
    counts = sorted(int(x) for x in a.images.split(","))
    with tempfile.TemporaryDirectory(prefix="symnet_eval_memory_") as tmp:
        tmp = Path(tmp)
        dataset = a.dataset
        if dataset is None or not (dataset / "test_targets_bop19.json").is_file():
            from symnet.synth import make_dataset

            dataset = dataset or tmp / "synth"
            t0 = time.perf_counter()
            make_dataset(dataset, n_train=0, n_test=counts[-1], seed=a.seed, width=a.width, height=a.height)
            print(f"synthetic dataset: {counts[-1]} test images at {a.width}x{a.height} in "
                  f"{time.perf_counter() - t0:.0f} s ({dataset})", flush=True)
        figures = {}
        for n in counts:
            results, targets = write_inputs(dataset, n, tmp, a.seed)
            proc = subprocess.run([sys.executable, __file__, "--child", str(dataset), str(results), str(targets)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                sys.exit(f"evaluation of {n} images failed:\n{proc.stderr[-3000:]}")
            f = json.loads(proc.stdout.strip().splitlines()[-1])
            figures[n] = f
            print(f"{n:4d} images: {f['rows']:5d} rows, {f['targets']:5d} targets, {f['seconds']:6.1f} s, "
                  f"RSS before {f['rss_before_mb']:6.0f} MiB, after {f['rss_after_mb']:6.0f} MiB, "
                  f"peak {f['peak_rss_mb']:6.0f} MiB (AR {f['ar']:.3f})", flush=True)
    lo, hi = figures[counts[0]]["peak_rss_mb"], figures[counts[-1]]["peak_rss_mb"]
    print(f"peak RSS {counts[-1]} vs {counts[0]} images: {hi / lo:.3f}x "
          f"({'flat within 10%' if hi <= 1.1 * lo else 'NOT flat: grows with the number of images'})")


if __name__ == "__main__":
    main()
