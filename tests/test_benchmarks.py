"""The benchmarks still execute (their --smoke pass); their figures live in BENCHMARKS.md."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], timeout: int = 300) -> str:
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_speed_smoke():
    out = _run(["benchmarks/speed.py", "--smoke"])
    # the figures are timings (not asserted: the machines are shared); the format is fixed
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(r"CPR vs EPnP-RANSAC: \d+\.\dx", last), last
    assert "pose step per RoI: CPR head" in out and "per image, batched RoIs" in out


def test_speed_corrupted_maps_flip_bits_at_the_given_rates():
    import numpy as np

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from speed import corrupt_bits, ransac_iterations

    bits = np.zeros((4, 3, 50, 50), np.int64)
    out = corrupt_bits(bits, [0.0, 0.25], np.random.default_rng(0))
    rates = out.mean(axis=(0, 2, 3))
    assert rates[0] == 0.0 and abs(rates[1] - 0.25) < 0.02 and abs(rates[2] - 0.25) < 0.02
    assert ransac_iterations(100, 100) == 1 and ransac_iterations(10, 100) == 150
    assert ransac_iterations(80, 100) == 12  # log(0.01) / log(1 - 0.8^5) = 11.6


def test_train_throughput_smoke():
    # both configs as shipped: the step builds its loss as training does (e.g. cpu_small's hidden-part
    # tables), so a new default that needs more of the loss cannot leave the benchmark broken
    out = _run(["benchmarks/train.py", "--smoke", "--threads", "1"])
    lines = [ln for ln in out.strip().splitlines() if "full/bare cost" in ln]
    assert [ln.split()[0] for ln in lines] == ["cpu_small", "paper"], out
    assert all(re.search(r"full step +\d+\.\d samples/s, full/bare cost \d+\.\d\dx", ln) for ln in lines), out


def test_eval_memory_smoke():
    out = _run(["benchmarks/eval_memory.py", "--smoke"])
    lines = out.strip().splitlines()
    assert sum(bool(re.match(r"\s*\d+ images: .* peak +\d+ MiB", ln)) for ln in lines) == 2
    assert re.fullmatch(r"peak RSS 4 vs 2 images: \d+\.\d{3}x \(.*\)", lines[-1]), lines[-1]


def test_ablation_smoke_then_more_seeds_re_use_the_runs(tless_models_dir, tmp_path):
    """One seed of every variant (the paper-layout table), then a second seed of SymCode in the same
    --out: only the new seed is trained and scored, the mean ± std tables come back from
    ablation.json alone, and the same command again trains and scores nothing."""
    if not (tless_models_dir / "obj_000018.ply").is_file():
        pytest.skip("T-LESS models incomplete")
    abl = tmp_path / "abl"
    out = _run(["benchmarks/ablation.py", "--smoke", "--out", str(abl), "--models", str(tless_models_dir)],
               timeout=600)
    table = out.strip().splitlines()[-8:]
    assert table[0].startswith("| codes | solver | AR |")
    rows = [r for r in table[2:] if r.startswith("| ")]
    assert {r.split("|")[1].strip() for r in rows} == {"SymCode", "ZebraPose", "ZebraPoseSAT"}
    assert (abl / "ablation.json").is_file()

    def made() -> dict:
        return {p: p.stat().st_mtime_ns for p in abl.glob("**/*") if p.suffix == ".pt" or p.name.endswith(".scores.json")}

    one_seed = made()
    seeds = ["benchmarks/ablation.py", "--smoke", "--out", str(abl), "--seeds", "0,1", "--variants", "SymCode",
             "--models", str(tless_models_dir)]
    out = _run(seeds, timeout=600)
    table = out.strip().splitlines()[-4:]
    assert table[0].startswith("| codes | solver | seeds | AR |")
    rows = [r.split("|") for r in table[2:]]
    assert [(r[1].strip(), r[2].strip(), r[3].strip()) for r in rows] == [("SymCode", "cpr", "2"),
                                                                          ("SymCode", "epnp-ransac", "2")]
    assert all(re.fullmatch(r" \d\.\d{3} ± \d\.\d{3} ", r[4]) for r in rows)
    # the share of crops given no pose: CPR always gives one, EPnP-RANSAC's failures are a share
    assert rows[0][9].strip() == "0.000 ± 0.000" and re.fullmatch(r" [01]\.\d{3} ± \d\.\d{3} ", rows[1][9])
    assert (abl / "run_SymCode_s0").is_dir() and (abl / "run_SymCode_s1").is_dir()
    assert {p: p.stat().st_mtime_ns for p in one_seed} == one_seed  # seed 0 re-used, not made again
    assert re.search(r"^\| codes \| solver \| obj 1 \(continuous\) \| obj 5 \(discrete\) \| obj 18 \(none\) \|$",
                     out, re.M)
    assert re.search(r"^CPR - EPnP-RANSAC, SymCode: AR [+-]\d\.\d{3} \(seed std", out, re.M)
    again = _run(["benchmarks/ablation.py", "--report", "--out", str(abl)])
    assert again.strip().splitlines()[-4:] == table  # the tables come back from ablation.json alone
    # the same command again goes on where it stopped: nothing finished is trained or scored again
    both = made()
    rerun = _run(seeds, timeout=600)
    assert rerun.strip().splitlines()[-4:] == table
    assert len([p for p in both if p.suffix == ".pt"]) >= 4 and len(both) >= 12
    assert {p: p.stat().st_mtime_ns for p in both} == both


def test_ablation_compare_is_beyond_spread_only_without_overlap():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from ablation import compare

    def runs(*ars):
        return [{"bop19_average_recall": v} for v in ars]

    def ar(r):
        return r["bop19_average_recall"]

    diff, sa, sb, beyond = compare(runs(0.30, 0.32, 0.34), runs(0.10, 0.12, 0.14), ar)
    assert diff == pytest.approx(0.20) and beyond
    assert not compare(runs(0.10, 0.30), runs(0.15, 0.20), ar)[3]  # overlapping seed ranges


def test_cpr_oracle_maps_keep_the_first_bits_and_flip_at_the_given_rates():
    import numpy as np
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from cpr_oracle import gt_maps

    g = torch.Generator().manual_seed(0)
    batch = {"mask_visib": (torch.rand(4, 40, 40, generator=g) > 0.5).float(),
             "mask_amodal": (torch.rand(4, 40, 40, generator=g) > 0.3).float(),
             "code_bits": (torch.rand(4, 5, 40, 40, generator=g) > 0.5).float()}
    exact = gt_maps(batch, 5, [0.0], np.random.default_rng(0))
    assert torch.equal(exact, torch.cat([batch["mask_visib"][:, None], batch["mask_amodal"][:, None],
                                         batch["code_bits"]], 1))
    maps = gt_maps(batch, 3, [0.0, 0.3], np.random.default_rng(0))
    assert torch.equal(maps[:, :3], exact[:, :3])  # masks and bit 1 (rate 0) untouched
    wrong = (maps[:, 3:5] != exact[:, 3:5]).float().mean(dim=(0, 2, 3))
    assert abs(float(wrong[0]) - 0.3) < 0.03  # bits 2 and 3 flipped at the last rate
    assert (maps[:, 5:] == 0.5).all()  # bits 4 and 5 carry nothing


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory) -> Path:
    """A 2 + 2 image synth dataset with 8-bit SymCode tables."""
    from symnet.encoding import encode_dataset
    from symnet.synth import make_dataset

    ds = tmp_path_factory.mktemp("bench") / "ds"
    make_dataset(ds, n_train=2, n_test=2, seed=3, width=160, height=120)
    encode_dataset(ds, bits=8, scheme="symcode", min_vertices=4096, verbose=False,
                   parts_path=ds / "parts.json")
    return ds


def test_cpr_oracle_smoke(tiny_ds, tmp_path):
    out = _run(["benchmarks/cpr_oracle.py", "--dataset", str(tiny_ds), "--steps", "4", "--val-every", "2",
                "--val-crops", "6", "--batch", "4", "--threads", "1", "--flip", "0.1", "--bits-kept", "3",
                "--out", str(tmp_path / "o"), "data.pre_render=8"], timeout=600)
    rows = [ln.split() for ln in out.splitlines() if re.match(r"\d+ ", ln)]
    assert [r[0] for r in rows] == ["2", "4"] and all(len(r) == 10 for r in rows)
    csv_rows = (tmp_path / "o" / "oracle.csv").read_text().splitlines()
    assert csv_rows[0].startswith("step,loss,rot_med_deg,adds,") and len(csv_rows) == 3


def test_learning_on_a_time_budget_stops_on_time_and_validates(tiny_ds, tmp_path):
    # --minutes: the run is cut by wall time long before --steps, and still ends with a validation
    out = _run(["benchmarks/learning.py", "--dataset", str(tiny_ds), "--steps", "100000", "--val-every", "100000",
                "--val-crops", "6", "--threads", "1", "--minutes", "0.1", "--out", str(tmp_path / "o"),
                "data.pre_render=8", "train.batch_size=4"], timeout=600)
    steps = int(re.search(r"^# .* seed 0: .* (\d+) steps$", out, re.M).group(1))
    assert 15 < steps < 100000
    curves = out.split("per object (val crops)")[0].splitlines()
    rows = [ln.split() for ln in curves if re.match(r"\s*\d+ ", ln)]
    assert rows and int(rows[-1][0]) == steps  # the last row is the end-of-run validation


def test_learning_ema_decays_leave_the_run_unchanged_and_decay_zero_is_the_weights(tiny_ds, tmp_path):
    args = ["benchmarks/learning.py", "--dataset", str(tiny_ds), "--steps", "4", "--val-every", "2",
            "--val-crops", "6", "--threads", "1", "data.pre_render=8", "train.batch_size=4"]
    plain = _run([*args, "--out", str(tmp_path / "a")], timeout=600)
    both = _run([*args, "--out", str(tmp_path / "b"), "--ema-decays", "0,0.9"], timeout=600)

    def section(out: str, title: str) -> list[str]:
        return out.split(title)[1].split("#")[0].strip().splitlines()

    curves = [ln for ln in plain.split("per object")[0].splitlines() if re.match(r"\s*\d+ ", ln)]
    assert len(curves) == 2 and curves == [ln for ln in both.split("per object")[0].splitlines()
                                           if re.match(r"\s*\d+ ", ln)]
    weights = section(both, "per object (val crops)")
    assert weights == section(plain, "per object (val crops)")
    zero = section(both, "# moving average of the weights, decay 0.0:")
    assert zero[1:] == weights[1:] and zero[-1].split()[0] == "all"  # decay 0 copies the weights
    assert section(both, "# moving average of the weights, decay 0.9:")[-1].split()[0] == "all"
    bad = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "c"), "--ema-decays", "1.0"], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--ema-decays: every decay must be in [0, 1), got 1.0" in bad.stderr
