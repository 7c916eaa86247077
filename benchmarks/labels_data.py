"""Benchmark: label rendering (instance labels/s at 720x540) and the training loader (samples/s).

    .venv/bin/python benchmarks/labels_data.py [--out /tmp/symnet_bench_labels] [--images 20]
        [--label-mode canonical|vertex] [--no-loader]

Makes a synthetic BOP dataset (``symnet.synth.make_dataset``) at 720x540, encodes it
(SymCode, 16 bits), then prints:

- ``cache_labels`` instance labels per second (serial, then 2 worker processes), from scratch;
- ``render_labels`` instance labels per second at full resolution (one call per image), for
  both label modes (``canonical``: original mesh's xyz + ``codes_of_points``; ``vertex``:
  densified mesh's face ids), measured in the same run;
- loader samples/s alone (no model), one process, for 64 px input (32 px output) and 256 px
  input (128 px output), with labels from the cache, rendered on the fly, and pre-rendered.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np
import roma  # noqa: F401  (before any GL context)
import torch  # noqa: F401


def _loader_rate(dataset_dir: Path, s_in: int, s_out: int, source: str, n: int,
                 pre_render: int = 0) -> tuple[float, float]:
    from symnet.config import Config, replace
    from symnet.data import build_train_data

    cfg = replace(Config(), model={"input_size": s_in, "output_size": s_out, "bits": 16},
                  data={"label_source": source, "occlusion_aug": 0.3, "pre_render": pre_render})
    ds = build_train_data(dataset_dir, cfg, progress=False).dataset
    for i in range(5):  # warm-up: GL context, image cache
        ds[i]
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        ds[i + 5]
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("/tmp/symnet_bench_labels"))
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--label-mode", choices=["canonical", "vertex"], default="canonical",
                    help="label mode of cache_labels (render_labels is timed in both)")
    ap.add_argument("--no-loader", action="store_true", help="skip the loader figures")
    a = ap.parse_args()

    from symnet import bop
    from symnet import labels as lbl
    from symnet.encoding import encode_dataset
    from symnet.render import Renderer
    from symnet.synth import make_dataset

    root = a.out / "synth720"
    if not (root / "symcode").is_dir():
        shutil.rmtree(root, ignore_errors=True)
        make_dataset(root, n_train=a.images, n_test=0, seed=0, width=720, height=540)
        encode_dataset(root, bits=16, scheme="symcode")

    n_inst = sum(len(bop.load_scene_gt(p)[k]) for p in sorted((root / "train_pbr").glob("*/scene_gt.json"))
                 for k in bop.load_scene_gt(p))
    print(f"dataset: {root} ({a.images} images 720x540, {n_inst} instances)")
    for workers in (1, 2):
        shutil.rmtree(root / "labels_symcode", ignore_errors=True)
        t0, c0 = time.perf_counter(), time.process_time()
        lbl.cache_labels(root, "train_pbr", workers=workers, progress=False, label_mode=a.label_mode)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        cpu = f", {n_inst / dc:.1f} per CPU-second of this process" if workers == 1 else ""
        print(f"cache_labels workers={workers} label_mode={a.label_mode}: {n_inst / dt:.1f} instance labels/s "
              f"({dt:.2f} s, incl. start-up{cpu})")

    tables = lbl.load_code_tables(root / "symcode")
    r = Renderer(720, 540)
    imgs = lbl.list_images(root, "train_pbr")
    scene_cache: dict = {}
    calls = []
    for sid, iid in imgs:
        if sid not in scene_cache:
            d = root / "train_pbr" / f"{sid:06d}"
            scene_cache[sid] = (bop.load_scene_gt(d / "scene_gt.json"), bop.load_scene_camera(d / "scene_camera.json"))
        gts, cams = scene_cache[sid]
        calls.append(([(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gts[iid]], cams[iid]["cam_K"]))
    for mode in ("vertex", "canonical"):
        for inst, K in calls:  # warm-up: meshes, KD-trees
            lbl.render_labels(r, tables, inst, K, 720, 540, label_mode=mode)
        t0, c0 = time.perf_counter(), time.process_time()
        count = sum(len(lbl.render_labels(r, tables, inst, K, 720, 540, label_mode=mode)) for inst, K in calls)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        print(f"render_labels full 720x540 (visibility included) label_mode={mode}: {count / dt:.1f} "
              f"instance labels/s ({count / dc:.1f} per CPU-second)")
    if a.no_loader:
        print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        return

    for s_in, s_out in ((64, 32), (256, 128)):
        for source in ("cache", "render"):
            rate, cpu = _loader_rate(root, s_in, s_out, source, a.samples)
            print(f"loader {s_in}->{s_out} labels={source}: {rate:.1f} samples/s (1 process; {cpu:.1f} per CPU-second)")
        rate, cpu = _loader_rate(root, s_in, s_out, "cache", a.samples, pre_render=100)
        print(f"loader {s_in}->{s_out} pre_render=100: {rate:.1f} samples/s (1 process; {cpu:.1f} per CPU-second)")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; numpy {np.__version__}")


if __name__ == "__main__":
    main()
