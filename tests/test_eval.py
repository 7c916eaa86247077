"""symnet.eval against the BOP toolkit's values on ../shared/data/bop_fixture.

Every recall of every fixture method to 1e-6, every per-pose error to 1e-3 (VSD) / 1e-4 mm
(MSSD) / 1e-4 px (MSPD), the single-pose cases, the scoring rules on hand-made inputs, and bad
input (malformed rows, unknown objects and images, a split without depth, inconsistent times).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from symnet import bop
from symnet import eval as ev
from symnet.geometry import rotation_about_axis

METHODS = ("exact", "symmetric", "noisy", "mixed", "flipped")
VSD_TOL = 1e-3
MSSD_TOL_MM = 1e-4
MSPD_TOL_PX = 1e-4
RECALL_TOL = 1e-6


def _results(fixture: Path, method: str) -> Path:
    return fixture / "results" / f"{method}_tless-test.csv"


@pytest.fixture(scope="module")
def computed(bop_fixture_dir):
    """Per method: compute_errors' data and score_groups' scores (computed once)."""
    out = {}
    for m in METHODS:
        data = ev.compute_errors(_results(bop_fixture_dir, m), bop_fixture_dir / "tless", progress=False)
        scored = ev.score_groups(data.groups, data.diameters, data.image_widths,
                                 data.sym_types, data.with_vsd)
        out[m] = (data, scored)
    return out


def _expected(fixture: Path, kind: str, method: str):
    name = f"{kind}_{method}.json" if kind else f"{method}.json"
    with open(fixture / "expected" / name) as f:
        return json.load(f)


def _key(k: str) -> str:
    return k.split("=")[1]


# --------------------------------------------------------------------------------------
# Fixture equalities


@pytest.mark.parametrize("method", METHODS)
def test_per_pose_errors_match_toolkit(bop_fixture_dir, computed, method):
    data, _ = computed[method]
    exp = _expected(bop_fixture_dir, "errors", method)
    assert np.allclose(exp["vsd_taus"], ev.VSD_TAUS)
    exp_by = {(e["scene_id"], e["im_id"], e["obj_id"], e["est_id"]): e for e in exp["estimates"]}
    mine = {(e.scene_id, e.im_id, e.obj_id, e.est_id): e for e in data.estimates}
    assert set(mine) == set(exp_by), "evaluated estimates (top inst_count per target) differ"
    for key, e in exp_by.items():
        m = mine[key]
        assert m.score == pytest.approx(e["score"], abs=1e-12)
        assert set(m.errors) == {int(g) for g in e["errors"]}, key
        for gt_id, err in e["errors"].items():
            got = m.errors[int(gt_id)]
            assert np.max(np.abs(np.array(got["vsd"]) - err["vsd"])) < VSD_TOL, (key, gt_id)
            if err["mssd"] is None:  # +inf by the centre-distance short-cut
                assert got["mssd"] == math.inf, (key, gt_id)
            else:
                assert abs(got["mssd"] - err["mssd"]) < MSSD_TOL_MM, (key, gt_id)
            assert abs(got["mspd"] - err["mspd"]) < MSPD_TOL_PX, (key, gt_id)


@pytest.mark.parametrize("method", METHODS)
def test_every_recall_matches_toolkit(bop_fixture_dir, computed, method):
    data, scored = computed[method]
    exp = _expected(bop_fixture_dir, "scores", method)
    valid = sorted([g.target.im_id, gid] for g in data.groups
                   for gid, v in zip(g.gt_ids, g.valid) if v)
    assert valid == sorted(exp["valid_gt"])
    any_result = next(iter(exp["scores"]["mssd"].values()))
    assert data.counts["gt_instances"] == any_result["gt_count"]

    def check(mine, ref, where):
        assert abs(mine["recall"] - ref["recall"]) < RECALL_TOL, where
        assert mine["tp_count"] == ref["tp_count"], where
        assert mine["targets_count"] == ref["targets_count"], where
        for o, r in ref["obj_recalls"].items():
            assert abs(mine["obj_recalls"][int(o)] - r) < RECALL_TOL, (where, o)
        assert sorted(m[1:] for m in mine["tp_matches"]) == sorted(ref["tp_matches"]), where

    for err in ("mssd", "mspd"):
        assert len(exp["scores"][err]) == 10
        for th, ref in exp["scores"][err].items():
            check(scored[err][_key(th)], ref, (err, th))
    assert len(exp["scores"]["vsd"]) == 10
    for tau, per in exp["scores"]["vsd"].items():
        for th, ref in per.items():
            check(scored["vsd"][_key(tau)][_key(th)], ref, ("vsd", tau, th))

    bop19 = _expected(bop_fixture_dir, "", method)
    assert abs(scored["ar"] - bop19["bop19_average_recall"]) < RECALL_TOL
    assert abs(scored["ar_vsd"] - bop19["bop19_average_recall_vsd"]) < RECALL_TOL
    assert abs(scored["ar_mssd"] - bop19["bop19_average_recall_mssd"]) < RECALL_TOL
    assert abs(scored["ar_mspd"] - bop19["bop19_average_recall_mspd"]) < RECALL_TOL
    assert abs(data.average_time - bop19["bop19_average_time_per_image"]) < 1e-9


@pytest.mark.parametrize("method", ("noisy", "mixed", "flipped"))
def test_scoring_alone_with_toolkit_vsd_errors(bop_fixture_dir, computed, method):
    """The toolkit's own VSD values through our scoring give its VSD recalls exactly (scoring
    tested independently of our renderer)."""
    data, _ = computed[method]
    exp = _expected(bop_fixture_dir, "errors", method)
    exp_by = {(e["scene_id"], e["im_id"], e["obj_id"], e["est_id"]): e for e in exp["estimates"]}
    groups = []
    for g in data.groups:
        errs = []
        for est_id, per_gt in zip(g.est_ids, g.errors):
            e = exp_by[(g.target.scene_id, g.target.im_id, g.target.obj_id, est_id)]
            errs.append({gid: dict(v, vsd=e["errors"][str(gid)]["vsd"]) for gid, v in per_gt.items()})
        groups.append(ev._Group(g.target, g.est_ids, g.gt_ids, g.valid, errs))
    scored = ev.score_groups(groups, data.diameters, data.image_widths, data.sym_types, True)
    ref = _expected(bop_fixture_dir, "scores", method)["scores"]["vsd"]
    for tau, per in ref.items():
        for th, r in per.items():
            assert scored["vsd"][_key(tau)][_key(th)]["recall"] == pytest.approx(r["recall"], abs=1e-12)


def test_evaluate_writes_scores_json(bop_fixture_dir, tmp_path, capsys):
    from symnet.cli import main

    out = tmp_path / "SCORES.json"
    rc = main(["eval", str(_results(bop_fixture_dir, "mixed")), "--dataset",
               str(bop_fixture_dir / "tless"), "--out", str(out)])
    assert rc == 0
    scores = json.loads(out.read_text())
    ref = _expected(bop_fixture_dir, "", "mixed")
    for k, v in ref.items():
        assert abs(scores[k] - v) < RECALL_TOL, k
    assert scores["settings"]["split"] == "test_primesense"
    assert Path(scores["settings"]["models_dir"]).name == "models_eval"
    assert scores["settings"]["vsd_delta_mm"] == 15.0
    assert scores["settings"]["image_widths_px"] == [720]
    paper = scores["paper_vsd_tau20mm_recall_0.3"]
    ref_objs = _expected(bop_fixture_dir, "scores", "mixed")["scores"]["mssd"]["th=0.050"]["obj_recalls"]
    assert set(paper["obj_recalls"]) == set(ref_objs)
    info = bop.load_models_info(bop_fixture_dir / "tless" / "models_eval" / "models_info.json")
    for kind in ("none", "continuous", "discrete"):
        vals = [r for o, r in paper["obj_recalls"].items() if bop.symmetry_type(info[int(o)]) == kind]
        want = float(np.mean(vals)) if vals else None
        assert paper["by_symmetry"][kind] == (pytest.approx(want) if vals else None), kind
        assert scores["symmetry_types"] == {o: bop.symmetry_type(info[int(o)]) for o in ref_objs}
    assert 0.0 <= scores["adds_recall_0.1d"]["recall"] <= 1.0
    assert scores["recalls"]["vsd"]["0.050"]["0.050"] == pytest.approx(
        _expected(bop_fixture_dir, "scores", "mixed")["scores"]["vsd"]["tau=0.050"]["th=0.050"]["recall"])
    text = capsys.readouterr().out
    assert "AR_MSSD" in text and f"{ref['bop19_average_recall']:.4f}" in text


def test_exact_and_symmetric_get_full_paper_and_adds_recall(computed):
    for m in ("exact", "symmetric"):
        _, scored = computed[m]
        assert scored["vsd_paper"]["recall"] == 1.0
        assert scored["add_s"]["recall"] == 1.0  # ADI is symmetry-invariant (up to mesh detail)


def test_flipped_rows_are_far_and_exact_rows_are_zero(bop_fixture_dir, computed):
    """From rows_annotated.json: a 90 deg flip (not a symmetry) has MSSD >= 0.05 d to its GT,
    an exact row has MSSD and VSD 0."""
    rows = json.loads((bop_fixture_dir / "results" / "rows_annotated.json").read_text())["flipped"]
    data, _ = computed["flipped"]
    evaluated = {(e.im_id, e.obj_id, e.est_id): e.errors for e in data.estimates}
    est_ids: dict[tuple[int, int], int] = {}
    n_flipped = 0
    for r in sorted(rows, key=lambda r: r["csv_line"]):
        key = (r["im_id"], r["obj_id"])
        est_id = est_ids[key] = est_ids.get(key, -1) + 1  # index among rows of this image and object
        errs = evaluated.get((r["im_id"], r["obj_id"], est_id))
        if errs is None:  # not evaluated (beyond inst_count)
            continue
        err = errs[r["gt_id"]]
        if r["kind"] == "exact":
            assert err["mssd"] < 1e-6 and max(err["vsd"]) == 0.0, r
        else:
            n_flipped += 1
            assert err["mssd"] >= 0.05 * data.diameters[r["obj_id"]], r
    assert n_flipped > 0


# --------------------------------------------------------------------------------------
# Single-pose errors


def test_pose_error_cases(bop_fixture_dir):
    with open(bop_fixture_dir / "pose_error_cases.json") as f:
        spec = json.load(f)
    tless = bop_fixture_dir / "tless"
    models = bop.load_object_models(tless / "models_eval")
    cams = bop.load_scene_camera(tless / "test_primesense" / "000001" / "scene_camera.json")
    n_vsd = 0
    for c in spec["cases"]:
        m = models[c["obj_id"]]
        pts = m.vertices.astype(np.float64)
        sym_R, sym_t = m.sym_transforms(spec["max_sym_disc_step"])
        assert len(sym_R) == c["n_syms"] and len(pts) == c["n_model_pts"]
        R_e, t_e = np.reshape(c["R_est"], (3, 3)), np.array(c["t_est"])
        R_g, t_g = np.reshape(c["R_gt"], (3, 3)), np.array(c["t_gt"])
        K = np.reshape(c["K"], (3, 3))
        want = c["errors"]
        where = (c["case_id"], c["kind"])
        assert abs(ev.re(R_e, R_g) - want["re_deg"]) < 1e-6, where
        assert abs(ev.te(t_e, t_g) - want["te_mm"]) < 1e-6, where
        assert abs(ev.add(R_e, t_e, R_g, t_g, pts) - want["add_mm"]) < 1e-4, where
        assert abs(ev.adi(R_e, t_e, R_g, t_g, pts) - want["adi_mm"]) < 1e-4, where
        assert abs(ev.mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t) - want["mssd_mm"]) < MSSD_TOL_MM, where
        assert abs(ev.mspd(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t) - want["mspd_px"]) < MSPD_TOL_PX, where
        if "depth_image" in c:
            n_vsd += 1
            depth = bop.load_depth(bop_fixture_dir / c["depth_image"], cams[c["im_id"]]["depth_scale"])
            assert depth.shape[::-1] == tuple(spec["image_size"])
            got = ev.vsd(R_e, t_e, R_g, t_g, depth, K, spec["vsd_delta"], spec["vsd_taus"],
                         spec["vsd_normalized_by_diameter"], c["diameter"], m.vertices, m.faces,
                         cost=spec["vsd_cost_type"])
            assert np.max(np.abs(np.array(got) - want["vsd"])) < VSD_TOL, where
    assert n_vsd > 0


def test_renders_reproduce_fixture_depth(bop_fixture_dir):
    """Our toolkit-convention renders of the GT reproduce the fixture's depth images (vispy):
    same silhouettes, depth within the PNG's 0.1 mm quantisation (but for a stray pixel)."""
    ds = bop.BopDataset(bop_fixture_dir / "tless")
    split = ds.find_split("test")
    scene_id = ds.scene_ids(split)[0]
    models = bop.load_object_models(ds.models_dir("models_eval"))
    cams, gts = ds.scene_camera(split, scene_id), ds.scene_gt(split, scene_id)
    for im_id in sorted(gts)[:3]:
        cam = cams[im_id]
        depth = bop.load_depth(ds.depth_path(split, scene_id, im_id), cam["depth_scale"])
        h, w = depth.shape
        renders = np.stack([ev.render_depth_toolkit(models[g["obj_id"]].vertices, models[g["obj_id"]].faces,
                                                    g["cam_R_m2c"], g["cam_t_m2c"], cam["cam_K"], w, h)
                            for g in gts[im_id]])
        renders[renders == 0] = np.inf
        scene = renders.min(0)
        scene[np.isinf(scene)] = 0
        assert np.array_equal(scene > 0, depth > 0)
        both = (scene > 0) & (depth > 0)
        dz = np.abs(scene - depth)[both]
        assert np.mean(dz < 0.06) > 0.9999 and dz.max() < 0.5, (im_id, np.sort(dz)[-5:])


def _rot(angle: float, axis: np.ndarray) -> np.ndarray:
    return rotation_about_axis(angle, axis)[0]


def test_error_functions_properties(rng):
    pts = rng.normal(size=(200, 3)) * 30
    R = _rot(0.7, np.array([1.0, 2.0, 0.5]))
    t = np.array([10.0, -5.0, 700.0])
    Rz = _rot(np.pi, np.array([0.0, 0.0, 1.0]))
    sym_R, sym_t = np.stack([np.eye(3), Rz]), np.zeros((2, 3))
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    assert ev.re(R, R) == pytest.approx(0.0, abs=1e-6)
    assert ev.re(R @ Rz, R) == pytest.approx(180.0)
    # a pose equivalent by a symmetry has zero MSSD/MSPD but non-zero ADD
    assert ev.mssd(R @ Rz, t, R, t, pts, sym_R, sym_t) == pytest.approx(0.0, abs=1e-9)
    assert ev.mspd(R @ Rz, t, R, t, K, pts, sym_R, sym_t) == pytest.approx(0.0, abs=1e-9)
    assert ev.add(R @ Rz, t, R, t, pts) > 1.0
    # a pure translation offset d: ADD = MSSD = |d|, ADI <= ADD
    d = np.array([3.0, 4.0, 0.0])
    assert ev.add(R, t + d, R, t, pts) == pytest.approx(5.0)
    assert ev.mssd(R, t + d, R, t, pts, sym_R, sym_t) == pytest.approx(5.0)
    assert ev.adi(R, t + d, R, t, pts) <= 5.0 + 1e-9
    assert ev.te(t + d, t) == pytest.approx(5.0)


def test_mssd_mspd_blocks_give_the_same_value(rng, monkeypatch):
    pts = rng.normal(size=(300, 3)) * 40
    angles = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    sym_R = np.stack([_rot(a, np.array([0.0, 0.0, 1.0])) for a in angles])
    sym_t = np.zeros((50, 3))
    R, t = _rot(0.4, np.array([1.0, 0.0, 1.0])), np.array([0.0, 10.0, 650.0])
    R_e = _rot(0.05, np.array([0.0, 1.0, 0.0])) @ R
    K = np.array([[900.0, 0, 300], [0, 900.0, 200], [0, 0, 1]])
    whole = (ev.mssd(R_e, t + 2, R, t, pts, sym_R, sym_t), ev.mspd(R_e, t + 2, R, t, K, pts, sym_R, sym_t))
    monkeypatch.setattr(ev, "_CHUNK_ELEMS", 700)  # blocks of 2 symmetries
    assert (ev.mssd(R_e, t + 2, R, t, pts, sym_R, sym_t), ev.mspd(R_e, t + 2, R, t, K, pts, sym_R, sym_t)) == whole


def test_mssd_mspd_pruned_search_equals_every_symmetry_in_full(rng):
    """The pruned minimum over symmetries equals the brute-force one (every symmetry, every point)."""
    K = np.array([[900.0, 0, 300], [0, 900.0, 200], [0, 0, 1]])
    for n_pts, n_sym in ((3000, 120), (200, 7), (1500, 1)):
        pts = rng.normal(size=(n_pts, 3)) * [40.0, 25.0, 10.0]
        axis = rng.normal(size=3)
        sym_R = np.stack([_rot(a, axis) for a in np.linspace(0, 2 * np.pi, n_sym, endpoint=False)])
        sym_t = rng.normal(size=(n_sym, 3))
        R, t = _rot(rng.uniform(0, 3), rng.normal(size=3)), np.array([5.0, 10.0, 650.0])
        R_e, t_e = _rot(0.3, rng.normal(size=3)) @ R, t + rng.normal(size=3) * 4
        gt_R, gt_t = R @ sym_R, sym_t @ R.T + t
        x_e = pts @ R_e.T + t_e
        x_g = np.einsum("kij,nj->kni", gt_R, pts) + gt_t[:, None]
        brute_mssd = np.sqrt(((x_e[None] - x_g) ** 2).sum(-1)).max(1).min()
        uv = lambda x: (x @ K.T)[..., :2] / (x @ K.T)[..., 2:]  # noqa: E731
        brute_mspd = np.sqrt(((uv(x_e)[None] - uv(x_g)) ** 2).sum(-1)).max(1).min()
        assert ev.mssd(R_e, t_e, R, t, pts, sym_R, sym_t) == pytest.approx(brute_mssd, rel=1e-12)
        assert ev.mspd(R_e, t_e, R, t, K, pts, sym_R, sym_t) == pytest.approx(brute_mspd, rel=1e-12)


def test_vsd_from_depths_on_planes():
    K = np.array([[500.0, 0, 20], [0, 500.0, 15], [0, 0, 1]])
    gt = np.zeros((30, 40), np.float32)
    gt[5:25, 5:35] = 600.0
    test = gt.copy()
    # the same depth: error 0 for every tau; empty union: 1.0
    assert ev.vsd_from_depths(gt, gt, test, K, 15.0, [0.05, 0.5], True, 100.0) == [0.0, 0.0]
    empty = np.zeros_like(gt)
    assert ev.vsd_from_depths(empty, empty, test, K, 15.0, [0.1], True, 100.0) == [1.0]
    # est 10 mm behind: every pixel of the intersection costs when tau < 0.1 d (~10 mm)
    est = np.where(gt > 0, gt + 10.0, 0).astype(np.float32)
    e = ev.vsd_from_depths(est, gt, test, K, 15.0, [0.05, 0.2], True, 100.0)
    assert e[0] == pytest.approx(1.0) and e[1] == pytest.approx(0.0)
    # est shifted sideways by half its width: half of the union is not in the intersection
    est2 = np.zeros_like(gt)
    est2[5:25, 20:40] = 600.0
    e2 = ev.vsd_from_depths(est2, gt, test, K, 15.0, [0.5], True, 100.0)[0]
    union = ((gt > 0) | (est2 > 0)).sum()
    inter = ((gt > 0) & (est2 > 0)).sum()
    assert e2 == pytest.approx((union - inter) / union)


def test_greedy_match_rules():
    inf = np.inf
    # strict threshold; lowest error wins; an estimate takes only an unmatched GT
    errs = np.array([[0.3, 0.1, 0.2],
                     [0.1, 0.15, inf],
                     [0.2, inf, 0.25]])
    valid = np.array([True, True, True])
    assert ev.greedy_match(errs, valid, 0.3).tolist() == [1, 0, 2]
    assert ev.greedy_match(errs, valid, 0.2).tolist() == [1, 0, -1]  # 0.2 is not < 0.2
    # an invalid GT is never matched
    assert ev.greedy_match(errs, np.array([True, False, True]), 0.3).tolist() == [2, 0, -1]
    # ties go to the first GT
    assert ev.greedy_match(np.array([[0.1, 0.1]]), np.array([True, True]), 0.5).tolist() == [0]


def test_valid_gt_are_most_visible():
    assert ev._valid_gt_mask([0.2, 0.9, 0.5], 2).tolist() == [False, True, True]
    assert ev._valid_gt_mask([0.5, 0.5], 1).tolist() == [True, False]


# --------------------------------------------------------------------------------------
# Bad input


def test_malformed_row_names_file_and_line(bop_fixture_dir, tmp_path):
    lines = _results(bop_fixture_dir, "exact").read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 2)[0] + ",1 2,0.5"  # t with 2 values on line 4
    bad = tmp_path / "bad_tless-test.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(bop.BopFormatError, match=r"bad_tless-test\.csv: line 4"):
        ev.evaluate(bad, bop_fixture_dir / "tless", progress=False)
    from symnet.cli import main

    assert main(["eval", str(bad), "--dataset", str(bop_fixture_dir / "tless")]) == 2


def test_gt_renders_are_freed_per_image(bop_fixture_dir, monkeypatch):
    """Bounded memory on a full test set: the VSD GT renders of an image are freed when the
    image is done, so the cache never holds renders of two images and is empty at the end."""
    made, held = [], []
    real_init, real_gt = ev._VsdRenderer.__init__, ev._VsdRenderer.gt_depth

    def init(self, meshes):
        real_init(self, meshes)
        made.append(self)

    def gt_depth(self, cache_key, *args):
        out = real_gt(self, cache_key, *args)
        held.append({k[:2] for k in self._gt_cache})
        return out

    monkeypatch.setattr(ev._VsdRenderer, "__init__", init)
    monkeypatch.setattr(ev._VsdRenderer, "gt_depth", gt_depth)
    ev.compute_errors(_results(bop_fixture_dir, "noisy"), bop_fixture_dir / "tless", progress=False)
    images = {(t["scene_id"], t["im_id"]) for t in bop.load_test_targets(bop_fixture_dir / "tless" / "test_targets_bop19.json")}
    assert len(made) == 1 and made[0]._gt_cache == {}
    assert len(held) > len(images) and all(len(h) == 1 for h in held)
    assert set().union(*held) == images


def test_skip_invalid_rows_evaluates_the_rest(bop_fixture_dir, tmp_path, capsys):
    """--skip-invalid-rows (third-party files, e.g. ZebraPoseSAT's T-LESS submission with rows
    whose t has one value): the valid rows score exactly as the file without the broken ones;
    the skipped rows are counted and their line numbers listed in the JSON warnings and on
    stderr. Without the flag the first one still stops the evaluation."""
    from symnet.cli import main

    lines = _results(bop_fixture_dir, "mixed").read_text().splitlines()
    bad_lines = [4, 9, 17]
    broken = list(lines)
    broken[3] = broken[3].rsplit(",", 2)[0] + ",712.5,0.5"  # t with one value
    broken[8] = ",".join(broken[8].split(",")[:4] + ["1 0 0 0 1 0 0 0"] + broken[8].split(",")[5:])  # R: 8
    broken[16] = ",".join(broken[16].split(",")[:5] + ["nan 0 700"] + broken[16].split(",")[6:])
    bad = tmp_path / "broken_tless-test.csv"
    bad.write_text("\n".join(broken) + "\n")
    clean = tmp_path / "clean_tless-test.csv"
    clean.write_text("\n".join(ln for i, ln in enumerate(lines, start=1) if i not in bad_lines) + "\n")
    with pytest.raises(bop.BopFormatError, match=r"broken_tless-test\.csv: line 4: t must have 3 values"):
        ev.evaluate(bad, bop_fixture_dir / "tless", progress=False)

    out = tmp_path / "SCORES.json"
    capsys.readouterr()
    assert main(["eval", str(bad), "--dataset", str(bop_fixture_dir / "tless"), "--out", str(out),
                 "--skip-invalid-rows"]) == 0
    err = capsys.readouterr().err
    assert "skipped 3 invalid rows" in err and "lines 4, 9, 17" in err
    scores = json.loads(out.read_text())
    assert scores["counts"]["rows_invalid_skipped"] == 3
    assert scores["counts"]["rows"] == len(lines) - 1 - 3
    warning = [w for w in scores["warnings"] if "invalid rows" in w]
    assert len(warning) == 1 and "lines 4, 9, 17" in warning[0] and "t must have 3 values" in warning[0]
    ref = ev.evaluate(clean, bop_fixture_dir / "tless", progress=False)
    assert ref["counts"]["rows_invalid_skipped"] == 0
    for k in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
              "bop19_average_recall_mspd", "recalls", "paper_vsd_tau20mm_recall_0.3"):
        assert scores[k] == ref[k], k
    assert ref["bop19_average_recall"] < _expected(bop_fixture_dir, "", "mixed")["bop19_average_recall"]


def test_unknown_objects_and_images_are_reported(bop_fixture_dir, tmp_path):
    lines = _results(bop_fixture_dir, "exact").read_text().splitlines()
    row = lines[1].split(",")
    extra = [",".join([row[0], row[1], "99", *row[3:]]), ",".join([row[0], row[1], "99", *row[3:]]),
             ",".join([row[0], "77", *row[2:]])]
    csv = tmp_path / "extra_tless-test.csv"
    csv.write_text("\n".join(lines + extra) + "\n")
    scores = ev.evaluate(csv, bop_fixture_dir / "tless", progress=False)
    assert scores["counts"]["rows_unknown_object"] == 2
    assert scores["counts"]["rows_unknown_image"] == 1
    assert any("2 rows for objects not in" in w and "[99]" in w for w in scores["warnings"])
    assert any("1 rows for images without targets" in w for w in scores["warnings"])
    # the extra rows change nothing else (time of image 77 counts, as in the toolkit)
    assert scores["bop19_average_recall"] == pytest.approx(1.0)


def _fixture_view(fixture: Path, root: Path, leave_out: tuple[str, ...]) -> Path:
    """A view of the fixture dataset under ``root``: links to every scene entry but those named in
    ``leave_out``, which the caller may write itself."""
    src = fixture / "tless"
    split = bop.BopDataset(src).find_split("test")
    ds = root / "tless"
    ds.mkdir()
    for name in ("models_eval", "test_targets_bop19.json"):
        (ds / name).symlink_to(src / name)
    for scene_src in (src / split).iterdir():
        scene = ds / split / scene_src.name
        scene.mkdir(parents=True)
        for entry in scene_src.iterdir():
            if entry.name not in leave_out:
                (scene / entry.name).symlink_to(entry)
    return ds


def _dataset_without_depth(fixture: Path, root: Path) -> Path:
    """The fixture dataset without its depth images (and masks)."""
    return _fixture_view(fixture, root, ("depth", "mask", "mask_visib"))


def test_split_without_depth_reports_mssd_mspd(bop_fixture_dir, tmp_path):
    ds = _dataset_without_depth(bop_fixture_dir, tmp_path)
    out = tmp_path / "SCORES.json"
    scores = ev.evaluate(_results(bop_fixture_dir, "noisy"), ds, out=out, progress=False)
    ref = _expected(bop_fixture_dir, "", "noisy")
    assert scores["bop19_average_recall_vsd"] is None
    assert scores["bop19_average_recall"] is None
    assert scores["paper_vsd_tau20mm_recall_0.3"] is None
    assert abs(scores["bop19_average_recall_mssd"] - ref["bop19_average_recall_mssd"]) < RECALL_TOL
    assert abs(scores["bop19_average_recall_mspd"] - ref["bop19_average_recall_mspd"]) < RECALL_TOL
    assert any("VSD cannot be computed" in w for w in scores["warnings"])
    assert json.loads(out.read_text())["bop19_average_recall_vsd"] is None
    text = ev.format_scores(scores)
    assert "AR_VSD  n/a" in text and "VSD cannot be computed" in text


def test_results_for_no_target_say_so(bop_fixture_dir, tmp_path):
    lines = _results(bop_fixture_dir, "exact").read_text().splitlines()
    csv = tmp_path / "other_tless-test.csv"
    csv.write_text("\n".join([lines[0]] + [",".join(["9", *ln.split(",")[1:]]) for ln in lines[1:]]) + "\n")
    scores = ev.evaluate(csv, bop_fixture_dir / "tless", progress=False)
    assert scores["bop19_average_recall"] == 0.0
    assert any("wrong dataset or split" in w for w in scores["warnings"])
    empty = tmp_path / "empty_tless-test.csv"
    empty.write_text(lines[0] + "\n")
    scores = ev.evaluate(empty, bop_fixture_dir / "tless", progress=False)
    assert scores["bop19_average_recall"] == 0.0 and scores["bop19_average_time_per_image"] == -1.0
    assert any("no result rows" in w for w in scores["warnings"])


def test_inconsistent_time_per_image_is_an_error(bop_fixture_dir, tmp_path):
    lines = _results(bop_fixture_dir, "exact").read_text().splitlines()
    parts = lines[1].split(",")
    lines[1] = ",".join([*parts[:6], str(float(parts[6]) + 1.0)])
    csv = tmp_path / "time_tless-test.csv"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(bop.BopFormatError, match="time differs"):
        ev.evaluate(csv, bop_fixture_dir / "tless", progress=False)


def test_a_camera_without_depth_scale_is_named_when_vsd_reads_the_depth(bop_fixture_dir, tmp_path):
    """A scene_camera.json entry without depth_scale was read at 1.0 (T-LESS's is 0.1: VSD's depths 10x off)."""
    ds = _fixture_view(bop_fixture_dir, tmp_path, ("scene_camera.json",))
    for scene_src in (bop_fixture_dir / "tless" / bop.BopDataset(ds).find_split("test")).iterdir():
        cams = json.loads((scene_src / "scene_camera.json").read_text())
        (ds / scene_src.parent.name / scene_src.name / "scene_camera.json").write_text(json.dumps(
            {k: {f: v for f, v in cam.items() if f != "depth_scale"} for k, cam in cams.items()}))
    with pytest.raises(bop.BopFormatError, match=r"scene_camera.json: image \d+: no 'depth_scale' .*needs to read"):
        ev.evaluate(_results(bop_fixture_dir, "exact"), ds, progress=False)
