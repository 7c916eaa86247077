"""Renderer and synthetic-data throughput (prints figures; not a test).

    .venv/bin/python benchmarks/render.py [--repeats N] [--synth-images N]

1. renders/s of a 100k-triangle model (a torus, 250 x 200 segments) at 640x480, random
   rotations, t_z = 500 mm: all modes (depth, xyz, tri, mask, rgb) and depth only;
2. renders/s of 128x128 crops of the same model (crop intrinsics around its projection):
   all modes and the label modes (tri + mask);
3. renders/s of a 640x480 scene of 5 overlapping instances of it (depth + mask + rgb, as
   ``symnet synth`` renders: amodal masks need each occluded instance drawn alone too);
4. synthetic images/s of ``make_dataset`` (built-in objects, 720x540, PNG files written).

Each figure is given per wall-clock second, per CPU second of this process (llvmpipe's
threads included) and for the fastest round of 10 calls (wall clock): on a shared machine the
last two are the steadier ones.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import roma  # noqa: F401  (before any GL context)
import trimesh

from symnet.geometry import crop_camera, random_rotation
from symnet.render import ALL_MODES, Renderer, get_context
from symnet.synth import make_dataset


def _rate(fn, n: int, round_size: int = 10) -> tuple[float, float, float]:
    """(calls per wall-clock second, calls per CPU second of this process, all threads; and
    calls per wall-clock second of the fastest round of ``round_size`` calls, the least
    disturbed by other processes on a shared machine)."""
    fn(0)  # warm-up (upload, framebuffers)
    t0, c0 = time.perf_counter(), time.process_time()
    best = np.inf
    for start in range(0, n, round_size):
        r0 = time.perf_counter()
        for i in range(start, min(start + round_size, n)):
            fn(i)
        best = min(best, (time.perf_counter() - r0) / (min(start + round_size, n) - start))
    return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9), 1.0 / best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=60)
    p.add_argument("--synth-images", type=int, default=20)
    a = p.parse_args()

    torus = trimesh.creation.torus(major_radius=50, minor_radius=20, major_sections=250, minor_sections=200)
    rng = np.random.default_rng(0)
    Rs = random_rotation(rng, a.repeats + 1)
    t = np.array([0.0, 0.0, 500.0])
    K = np.array([[1075.0, 0.0, 319.5], [0.0, 1075.0, 239.5], [0.0, 0.0, 1.0]])
    r = Renderer(640, 480)
    r.add_model(0, torus.vertices, torus.faces)
    ctx = get_context()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"GL: {ctx.info['GL_RENDERER']}")
    print(f"model: {len(torus.faces)} triangles, {len(torus.vertices)} vertices")
    for label, modes in (("640x480 all modes", ALL_MODES), ("640x480 depth only", ("depth",))):
        fps, cps, best = _rate(lambda i, m=modes: r.render([(0, Rs[i % len(Rs)], t)], K, modes=m), a.repeats)
        cov = (r.render([(0, Rs[0], t)], K, modes=("depth",)).depth_mm > 0).mean()
        print(f"{label:28s} {fps:7.1f} renders/s  {cps:7.1f} per CPU-s  {best:7.1f} best round"
              f"  (object covers {100 * cov:.0f}% of the image)")
    Kc = crop_camera(K, np.array([319.5, 239.5]), 330.0, 128)
    for label, modes in (("128x128 crop all modes", ALL_MODES), ("128x128 crop tri+mask", ("tri", "mask"))):
        fps, cps, best = _rate(lambda i, m=modes: r.render([(0, Rs[i % len(Rs)], t)], Kc, width=128, height=128,
                                                          modes=m), 2 * a.repeats)
        print(f"{label:28s} {fps:7.1f} renders/s  {cps:7.1f} per CPU-s  {best:7.1f} best round")
    xs = np.array([-90.0, -45.0, 0.0, 45.0, 90.0])

    def scene(i: int) -> list:
        return [(0, Rs[(i + j) % len(Rs)], np.array([x, 0.3 * x, 600.0 + 40 * j])) for j, x in enumerate(xs)]

    fps, cps, best = _rate(lambda i: r.render(scene(i), K, modes=("depth", "mask", "rgb")), a.repeats // 2, 5)
    print(f"{'640x480 5 instances d+m+rgb':28s} {fps:7.1f} renders/s  {cps:7.1f} per CPU-s  {best:7.1f} best round")
    with tempfile.TemporaryDirectory() as d:
        n_test = max(1, a.synth_images // 5)
        t0, c0 = time.perf_counter(), time.process_time()
        make_dataset(Path(d) / "ds", n_train=a.synth_images - n_test, n_test=n_test, seed=0)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    print(f"{'make_dataset 720x540':28s} {a.synth_images / dt:7.2f} images/s  {a.synth_images / dc:7.2f} per CPU-s"
          f"  ({a.synth_images} images, files included)")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
