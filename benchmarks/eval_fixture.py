"""symnet eval on the BOP fixture: time per method and the worst deviations from the toolkit.

Usage: .venv/bin/python benchmarks/eval_fixture.py [FIXTURE_DIR]
(default ../shared/data/bop_fixture). Prints, per method, the time of compute_errors and the
largest |ours - toolkit| of per-pose VSD / MSSD / MSPD and of every recall.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from symnet import eval as ev

METHODS = ("exact", "symmetric", "noisy", "mixed", "flipped")


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    fixture = Path(sys.argv[1]) if len(sys.argv) > 1 else root.parent / "shared" / "data" / "bop_fixture"
    t0 = time.perf_counter()
    import symnet.render  # noqa: F401  (import cost of roma/torch, reported separately)

    print(f"import symnet.render: {time.perf_counter() - t0:.1f} s")
    worst_all = {"vsd": 0.0, "mssd": 0.0, "mspd": 0.0, "recall": 0.0}
    for m in METHODS:
        t0 = time.perf_counter()
        data = ev.compute_errors(fixture / "results" / f"{m}_tless-test.csv", fixture / "tless", progress=False)
        t_err = time.perf_counter() - t0
        scored = ev.score_groups(data.groups, data.diameters, data.image_widths,
                                 data.sym_types, data.with_vsd)
        exp = json.loads((fixture / "expected" / f"errors_{m}.json").read_text())["estimates"]
        mine = {(e.scene_id, e.im_id, e.obj_id, e.est_id): e.errors for e in data.estimates}
        worst = {"vsd": 0.0, "mssd": 0.0, "mspd": 0.0, "recall": 0.0}
        for e in exp:
            errs = mine[(e["scene_id"], e["im_id"], e["obj_id"], e["est_id"])]
            for gt_id, ref in e["errors"].items():
                got = errs[int(gt_id)]
                worst["vsd"] = max(worst["vsd"], float(np.max(np.abs(np.array(got["vsd"]) - ref["vsd"]))))
                if ref["mssd"] is not None:
                    worst["mssd"] = max(worst["mssd"], abs(got["mssd"] - ref["mssd"]))
                worst["mspd"] = max(worst["mspd"], abs(got["mspd"] - ref["mspd"]))
        sc = json.loads((fixture / "expected" / f"scores_{m}.json").read_text())["scores"]
        for err in ("mssd", "mspd"):
            for th, r in sc[err].items():
                worst["recall"] = max(worst["recall"], abs(scored[err][th.split("=")[1]]["recall"] - r["recall"]))
        for tau, per in sc["vsd"].items():
            for th, r in per.items():
                got = scored["vsd"][tau.split("=")[1]][th.split("=")[1]]["recall"]
                worst["recall"] = max(worst["recall"], abs(got - r["recall"]))
        n_pairs = sum(len(e.errors) for e in data.estimates)
        print(f"{m:10s} errors {t_err:5.2f} s ({len(data.estimates)} estimates, {n_pairs} pairs)  "
              f"AR {scored['ar']:.6f}  worst |dVSD| {worst['vsd']:.2e}  |dMSSD| {worst['mssd']:.2e} mm  "
              f"|dMSPD| {worst['mspd']:.2e} px  |d recall| {worst['recall']:.1e}")
        for k in worst:
            worst_all[k] = max(worst_all[k], worst[k])
    print("worst over methods:", {k: f"{v:.2e}" for k, v in worst_all.items()})


if __name__ == "__main__":
    main()
