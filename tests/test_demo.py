"""symnet.demo: the whole pipeline end to end with a tiny budget writes the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from symnet import bop


def test_chordal_mean_rotation(rng):
    from symnet.demo import chordal_mean_rotation
    from symnet.geometry import random_rotation, rotation_angle_deg

    R0 = random_rotation(rng)
    # small perturbations about R0: their chordal mean is close to R0
    import roma
    import torch

    noise = roma.rotvec_to_rotmat(torch.as_tensor(rng.normal(scale=0.05, size=(200, 3)))).numpy()
    M = chordal_mean_rotation(R0 @ noise)
    assert np.linalg.det(M) > 0 and rotation_angle_deg(M, R0) < 1.0


def test_report_tables_and_files(tmp_path):
    from symnet.demo import score_rows, write_report

    s = {"bop19_average_recall": 0.5, "bop19_average_recall_vsd": None, "bop19_average_recall_mssd": 0.4,
         "bop19_average_recall_mspd": 0.6, "bop19_average_time_per_image": 0.01,
         "adds_recall_0.1d": {"recall": 0.7, "by_symmetry": {"none": 0.8, "continuous": 0.6, "discrete": None},
                              "obj_recalls": {"1": 0.8, "2": 0.6}},
         "paper_vsd_tau20mm_recall_0.3": None, "symmetry_types": {"1": "none", "2": "continuous"}}
    header, rows = score_rows([("a", s)])
    assert rows[0][:5] == ["a", "0.500", "n/a", "0.400", "0.600"]
    assert rows[0][header.index("ADD(-S) continuous")] == "0.600"
    (tmp_path / "figures").mkdir()
    png = tmp_path / "figures" / "x.png"
    png.write_bytes(b"")
    report = write_report(tmp_path, {"k": "v"}, [("a", s), ("b", s)], {"loss": [png]})
    text = report.read_text()
    assert "figures/x.png" in text and "<table>" in text
    assert "| object | symmetry | ADD(-S) a | ADD(-S) b |" in (tmp_path / "report.md").read_text()


def test_demo_end_to_end(tmp_path):
    """The whole pipeline at a tiny size: report sections and files, and results that are for
    the dataset's test targets and were scored."""
    from symnet.demo import run_demo

    report = run_demo(tmp_path / "demo", minutes=0.2, seed=0, n_train=3, n_test=2, width=200, height=150,
                      overrides=["model.input_size=64", "model.output_size=16", "model.backbone=resnet18",
                                 "model.backbone_layers=2", "model.bits=8", "train.batch_size=4",
                                 "train.log_every=1", "data.pre_render=0", "train.val_every=1",
                                 "train.val_crops=4"], max_overlays=1,
                      encode_min_vertices=3000)
    html = report.read_text()
    for section in ("Scores", "trivial baseline", "SymNet (CPR)", "Training curves", "Code maps",
                    "Estimated poses"):
        assert section in html, section
    assert (report.parent / "report.md").is_file()
    for sub in ("figures/loss_curves.png", "figures/bit_errors.png", "figures/overlay", "figures/code"):
        assert (report.parent / sub).exists(), sub
    assert list((report.parent / "figures" / "overlay").glob("*.png"))
    import csv

    rows = list(csv.DictReader(open(report.parent / "run" / "metrics.csv")))
    assert rows and all(r["val_bit_err_1"] != "" for r in rows)  # validated at every step here
    ests = bop.load_results_csv(report.parent / "results_cpr.csv")
    base = bop.load_results_csv(report.parent / "results_baseline.csv")
    assert len(ests) == len(base) > 0
    targets = bop.load_test_targets(report.parent / "dataset" / "test_targets_bop19.json")
    target_keys = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in targets}
    assert min(t["scene_id"] for t in targets) == 1  # BOP numbering of test scenes
    for rows, name in ((ests, "cpr"), (base, "baseline")):
        assert {(e.scene_id, e.im_id, e.obj_id) for e in rows} <= target_keys
        scores = json.loads((report.parent / f"scores_{name}.json").read_text())
        assert scores["counts"]["rows"] == len(rows) and scores["counts"]["rows_evaluated"] > 0
        assert 0.0 <= scores["bop19_average_recall"] <= 1.0


def test_demo_marker_is_written_atomically(tmp_path, monkeypatch):
    from symnet import demo

    written = []
    real = bop.atomic_write
    monkeypatch.setattr(bop, "atomic_write", lambda path, *a, **k: written.append(path) or real(path, *a, **k))
    demo._prepare_out_dir(tmp_path / "demo")
    assert written == [tmp_path / "demo" / demo.DEMO_MARKER]  # it was written in place
    assert (tmp_path / "demo" / demo.DEMO_MARKER).read_text().startswith("written by `symnet demo`")


def test_demo_refuses_bad_options_before_any_work(tmp_path):
    from symnet.demo import run_demo

    # a negative seed failed inside numpy after the output folder was made
    for kwargs, message in (({"minutes": -1.0}, "^minutes must be a finite number > 0"),
                            ({"seed": -1}, "^seed must be a finite number >= 0, got -1"),
                            ({"overrides": ["optim.lr=abc"]}, "optim.lr")):
        with pytest.raises(ValueError, match=message):
            run_demo(tmp_path / "demo", **kwargs)
    assert not (tmp_path / "demo").exists()
