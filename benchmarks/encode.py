"""Benchmark: SymCode generation speed (issue 3).

    .venv/bin/python benchmarks/encode.py [--vertices 100000] [--bits 16] [--baseline-levels 16]
                                          [--objects 1-30 | --no-dataset] [--smoke]

Prints:

1. a 100k-vertex model (T-LESS obj 5 densified to >= --vertices, then encoded without further
   densification) at d = 16: the whole ``encode_object`` time (classification, main vertices,
   codes) and the level-wise code generation alone;
2. a recursive scikit-learn ``KMeans(n_clusters=2)`` baseline on the same main vertices (one
   call per group, as ZebraPose's reference code does), measured in the same run, and the
   ratio. ``--baseline-levels L`` runs only the first L levels and extrapolates the remaining
   ones from the measured time per call at level L (calls at deeper levels get smaller, so
   this over-estimates a little); the output says when it extrapolates;
3. ``encode_dataset`` on all 30 T-LESS models (default density), total and per object.

Targets: (1) <= 3 s on the 2-core machine; (3) <= 2 minutes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from symnet.bop import ObjectModel, load_object_models
from symnet.encoding import encode_dataset, encode_object, hierarchical_codes
from symnet.symmetry import densify

ROOT = Path(__file__).resolve().parents[1]
TLESS = ROOT.parent / "shared" / "data" / "tless" / "models"


def sklearn_recursive(points: np.ndarray, bits: int, levels: int) -> tuple[float, list[float], list[int]]:
    """Recursive 2-means with sklearn for ``levels`` levels; (seconds, per-level seconds,
    per-level number of KMeans calls)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    # one BLAS/OpenMP thread: on the shared 2-core machine sklearn's default thread pool
    # spins (measured ~250-1000 ms per tiny KMeans call instead of ~2 ms)
    limiter = threadpool_limits(1)
    groups = [np.arange(len(points))]
    per_level, calls = [], []
    t0 = time.perf_counter()
    for _ in range(min(levels, bits)):
        tl = time.perf_counter()
        nxt, n_calls = [], 0
        for idx in groups:
            if len(idx) < 2:
                nxt += [idx, idx[:0]]
                continue
            lab = KMeans(n_clusters=2, n_init=1, random_state=0).fit_predict(points[idx])
            n_calls += 1
            nxt += [idx[lab == 0], idx[lab == 1]]
        groups = nxt
        per_level.append(time.perf_counter() - tl)
        calls.append(n_calls)
    limiter.unregister()
    return time.perf_counter() - t0, per_level, calls


def bench_100k(n_vertices: int, bits: int, baseline_levels: int) -> None:
    m = load_object_models(TLESS, [5])[5]
    v, f = densify(m.vertices, m.faces, n_vertices)
    model = ObjectModel(obj_id=5, vertices=v, faces=f, info=m.info)
    print(f"model: T-LESS obj 5 densified to {len(v)} vertices, {len(f)} faces; d = {bits}")
    encode_object(model, bits, min_vertices=len(v))  # warm-up (imports, caches)
    t0, c0 = time.perf_counter(), time.process_time()
    table = encode_object(model, bits, min_vertices=len(v))
    t_all, c_all = time.perf_counter() - t0, time.process_time() - c0
    s = table.summary["time_s"]
    print(f"SymCode encode_object: {t_all:.2f} s wall, {c_all:.2f} s CPU (classify {s['classify_s']:.2f}, main "
          f"{s['main_s']:.2f}, codes {s['codes_s']:.2f}); {table.summary['num_correspondence_sets']} "
          f"correspondence sets, {len(table.code_values)} codes  [target <= 3 s]")
    # the same hierarchy, generation alone, on the unique main vertices and on raw vertices
    mains = np.unique(table.main_vertices, axis=0)
    t0 = time.perf_counter()
    hierarchical_codes(mains, bits)
    t_codes = time.perf_counter() - t0
    raw = np.unique(v, axis=0)
    t0 = time.perf_counter()
    hierarchical_codes(raw, bits)
    t_raw = time.perf_counter() - t0
    print(f"level-wise balanced 2-means: {len(mains)} main vertices {t_codes:.2f} s; "
          f"{len(raw)} raw vertices (ZebraPose) {t_raw:.2f} s")
    t_base, per_level, calls = sklearn_recursive(raw, bits, baseline_levels)
    if baseline_levels >= bits:
        print(f"recursive sklearn KMeans baseline on the raw vertices: {t_base:.1f} s "
              f"({sum(calls)} calls); ratio {t_base / t_raw:.1f}x")
    else:
        # per-level time = a + b * calls (a: the work on all points, b: per-call overhead),
        # least squares over the measured levels, summed over the levels not run
        A = np.column_stack([np.ones(len(calls)), calls])
        (a0, b0), *_ = np.linalg.lstsq(A, np.asarray(per_level), rcond=None)
        a0, b0 = max(a0, 0.0), max(b0, 0.0)
        rest_calls = [min(2**lv, len(raw) // 2) for lv in range(baseline_levels, bits)]
        est = t_base + sum(a0 + b0 * c for c in rest_calls)
        print(f"recursive sklearn KMeans baseline: {baseline_levels} of {bits} levels measured "
              f"({t_base:.1f} s, {sum(calls)} calls); EXTRAPOLATED to {bits} levels with "
              f"{a0:.2f} s/level + {b0 * 1e3:.2f} ms/call x {sum(rest_calls)} more calls: "
              f"~{est:.0f} s; ratio ~{est / t_raw:.0f}x")


def bench_dataset(obj_ids: list[int]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        encode_dataset(TLESS, obj_ids=obj_ids, out_dir=Path(tmp) / "symcode", verbose=True)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0]
    print(f"encode_dataset, {len(obj_ids)} T-LESS models: {total:.1f} s wall, {cpu:.1f} s CPU "
          f"({total / len(obj_ids):.2f} s per object; load average {load:.1f} on "
          f"{os.cpu_count()} cores)  [target for 30: <= 120 s]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--bits", type=int, default=16)
    ap.add_argument("--baseline-levels", type=int, default=16)
    ap.add_argument("--objects", default="1-30")
    ap.add_argument("--no-dataset", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes; runs in seconds")
    a = ap.parse_args()
    if a.smoke:
        a.vertices, a.bits, a.baseline_levels, a.objects = 20_000, 8, 5, "19"
    lo, _, hi = a.objects.partition("-")
    ids = list(range(int(lo), int(hi or lo) + 1))
    bench_100k(a.vertices, a.bits, a.baseline_levels)
    if not a.no_dataset:
        bench_dataset(ids)


if __name__ == "__main__":
    main()
