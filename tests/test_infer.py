"""symnet.infer: code decoding, correspondences, EPnP-RANSAC, and predict end to end."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from symnet import bop
from symnet.geometry import (
    crop_camera,
    dzi_box,
    project_points,
    random_rotation,
    rotation_angle_deg,
)
from symnet.infer import (
    code_lookup,
    correspondences_from_maps,
    decode_code_bits,
    solve_epnp_ransac,
)

K_FULL = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])


def test_decode_code_bits_round_trip(rng):
    bits = 11
    codes = rng.integers(0, 2 ** bits, size=(2, 5, 7))
    planes = np.stack([(codes >> (bits - 1 - k)) & 1 for k in range(bits)], axis=1).astype(np.float32)
    probs = np.where(planes > 0, 0.9, 0.1)
    assert np.array_equal(decode_code_bits(probs), codes)
    import torch

    assert np.array_equal(decode_code_bits(torch.from_numpy(probs)), codes)


def _table(values, offsets, points, main, bits):
    return SimpleNamespace(bits=bits, obj_id=1, code_values=np.asarray(values, np.uint32),
                           code_point_offsets=np.asarray(offsets, np.int64),
                           code_point_values=np.asarray(points, np.float32),
                           code_main_points=np.asarray(main, np.float32))


def test_code_lookup_truncation_merges_sorted_codes():
    # 3-bit codes 0b000, 0b001, 0b110 with 1, 2, 3 members
    pts = np.arange(18, dtype=np.float64).reshape(6, 3)
    main = np.array([[0.0, 0, 0], [3.0, 0, 0], [10.0, 0, 0]])
    tab = _table([0, 1, 6], [0, 1, 3, 6], pts, main, 3)
    lk = code_lookup(tab, 2)  # 00 (codes 0, 1) and 11 (code 6)
    assert lk.values.tolist() == [0, 3]
    assert lk.offsets.tolist() == [0, 3, 6]
    assert np.allclose(lk.main_points[0], [(0 * 1 + 3 * 2) / 3, 0, 0])
    assert np.allclose(lk.main_points[1], [10, 0, 0])
    with pytest.raises(ValueError, match="bits"):
        code_lookup(tab, 4)


def test_correspondences_members_and_unknown_codes():
    pts = np.arange(18, dtype=np.float64).reshape(6, 3)
    tab = _table([2, 5], [0, 1, 6], pts, [[1.0, 1, 1], [2.0, 2, 2]], 3)
    lk = code_lookup(tab)
    mask = np.zeros((4, 4), bool)
    mask[1, 2] = mask[3, 0] = mask[0, 0] = True
    codes = np.full((4, 4), 7)
    codes[1, 2], codes[3, 0] = 2, 5  # (0, 0) has code 7: not in the table -> dropped
    p2, p3 = correspondences_from_maps(mask, codes, lk, np.array([50.0, 60.0]), 8.0)
    assert p2.shape == (2, 2) and p3.tolist() == [[1, 1, 1], [2, 2, 2]]
    # crop (u=2, v=1) of a 4 px crop of an 8 px box centred at (50, 60): scale 2, centre 1.5
    assert np.allclose(p2[0], [50 + (2 - 1.5) * 2, 60 + (1 - 1.5) * 2])
    p2m, p3m = correspondences_from_maps(mask, codes, lk, np.array([50.0, 60.0]), 8.0, members=True, max_members=3)
    assert len(p2m) == 1 + 3
    assert p3m[0].tolist() == pts[0].tolist()
    assert {tuple(p) for p in p3m[1:]} <= {tuple(p) for p in pts[1:6]}
    assert np.allclose(p2m[1:], p2[1])


def _asym_mesh():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5)
    v = np.asarray(m.vertices) * np.array([45.0, 30.0, 18.0])
    v[:, 2] += 0.01 * v[:, 0] ** 2 + 0.2 * v[:, 1]  # no symmetry left
    return v.astype(np.float32), np.asarray(m.faces, np.int64)


def test_epnp_ransac_recovers_pose_from_gt_code_maps(rng):
    """One-to-one code map (each vertex its own code) rendered at a GT pose -> EPnP -> GT pose."""
    from symnet.render import Renderer
    from symnet.viz import vertex_of_pixels

    v, f = _asym_mesh()
    n = len(v)
    tab = _table(np.arange(n), np.arange(n + 1), v, v, 16)
    lk = code_lookup(tab)
    r = Renderer(64, 64)
    r.add_model(1, v, f)
    for trial in range(3):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(400, 700)])
        uv = project_points(v, K_FULL, R, t)
        lo, hi = uv.min(0), uv.max(0)
        centre, side = dzi_box(np.array([lo[0], lo[1], *(hi - lo)]), None)
        S = 64
        out = r.render([(1, R, t)], crop_camera(K_FULL, centre, side, S), width=S, height=S, modes=("tri", "mask"))
        vidx = vertex_of_pixels(f, out.tri_id, out.bary)
        mask = vidx >= 0
        p2, p3 = correspondences_from_maps(mask, np.maximum(vidx, 0), lk, centre, side)
        assert len(p2) > 300
        ok, R_est, t_est, n_inl = solve_epnp_ransac(p2, p3, K_FULL)
        assert ok and n_inl > 0.8 * len(p2)
        assert rotation_angle_deg(R_est, R) < 1.5, trial
        assert np.linalg.norm(t_est - t) < 5.0, trial  # mm at ~0.5 m
        reproj = np.abs(project_points(v, K_FULL, R_est, t_est) - uv).max()
        assert reproj < 2.0


def test_epnp_ransac_reports_failure_on_too_few_points():
    ok, R, t, n = solve_epnp_ransac(np.zeros((3, 2)), np.zeros((3, 3)), K_FULL)
    assert not ok and n == 0 and np.allclose(R, np.eye(3))


def test_epnp_ransac_counts_inliers_at_the_pose_it_returns(rng, monkeypatch):
    """OpenCV's final EPnP refit on a near-degenerate consensus set can return a pose far off its
    inliers: the inliers are counted again, over all points, at the returned pose."""
    import cv2

    R = random_rotation(rng)
    t = np.array([10.0, -20.0, 600.0])
    p3 = rng.uniform(-40, 40, (200, 3))
    p2 = project_points(p3, K_FULL, R, t)
    rvec = cv2.Rodrigues(R)[0]

    def opencv_returns(t_out, inliers):
        def fake(obj, img, K, dist, **kw):
            return True, rvec.copy(), np.asarray(t_out, np.float64).reshape(3, 1), inliers.reshape(-1, 1)
        monkeypatch.setattr(cv2, "solvePnPRansac", fake)

    opencv_returns(t, np.arange(20))  # the right pose, a partial consensus: every point is an inlier
    ok, R_est, t_est, n = solve_epnp_ransac(p2, p3, K_FULL)
    assert ok and n == 200 and rotation_angle_deg(R_est, R) < 1e-6 and np.allclose(t_est, t, atol=1e-6)
    for far in ([1e3, -2e3, 1e13], [0.0, 0.0, 3e4]):  # far off: no point within 3 px
        opencv_returns(far, np.arange(200))
        ok, R_est, t_est, n = solve_epnp_ransac(p2, p3, K_FULL)
        assert not ok and n < 6 and np.allclose(R_est, np.eye(3)) and not t_est.any()
    opencv_returns([0.0, 0.0, -600.0], np.arange(200))  # behind the camera
    assert not solve_epnp_ransac(p2, p3, K_FULL)[0]


# --------------------------------------------------------------------------------------
# predict end to end (a tiny synthetic dataset and an untrained tiny checkpoint)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, bop_fixture_dir):
    """An untrained tiny SymNet checkpoint for the BOP fixture's T-LESS objects, with code tables
    (coarse meshes for speed), in the checkpoint format of ``symnet.train``."""
    import torch

    from symnet.config import load_config
    from symnet.encoding import encode_dataset
    from symnet.model.net import build_model
    from symnet.train import SITE_DEPTH, save_checkpoint

    data = bop_fixture_dir / "tless"
    root = tmp_path_factory.mktemp("infer")
    obj_ids = [4, 6, 19, 27]
    codes = encode_dataset(data, models_dir_name="models_cad", obj_ids=obj_ids, bits=8,
                           out_dir=root / "codes", min_vertices=3000, verbose=False)
    cfg = load_config("cpu_small", ["model.bits=8", "model.backbone_layers=2", "model.decoder_channels=16",
                                    "model.cpr_channels=16", "model.cpr_fc=32"])
    torch.manual_seed(0)
    model = build_model(cfg.model, obj_ids)
    ckpt = root / "last.pt"
    save_checkpoint(ckpt, {"model": model.state_dict(), "step": 0, "config": cfg.to_dict(),
                           "obj_ids": obj_ids, "scheme": "symcode", "bits": 8, "code_dir": str(codes),
                           "site_depth": SITE_DEPTH})
    return SimpleNamespace(data=data, ckpt=ckpt, root=root, split="test_primesense")


@pytest.mark.parametrize("solver", ["cpr", "epnp-ransac"])
def test_predict_round_trip(tiny_run, solver):
    from symnet.infer import gt_box_detections, predict

    stats: dict = {}
    out = predict(tiny_run.ckpt, tiny_run.data, split=tiny_run.split, gt_boxes=True,
                  out=tiny_run.root / f"res_{solver}.csv", solver=solver, progress=False, stats=stats)
    ests = bop.load_results_csv(out)
    dets = gt_box_detections(tiny_run.data, tiny_run.split)
    assert stats["crops"] == len(dets) > 0
    assert len(ests) == len(dets) - stats["epnp_failures"]
    assert stats["epnp_failures"] == 0 or solver == "epnp-ransac"
    lines = out.read_text().strip().splitlines()
    assert lines[0] == bop.RESULTS_HEADER
    for line in lines[1:]:
        parts = line.split(",")
        assert len(parts[4].split()) == 9 and len(parts[5].split()) == 3
    times: dict = {}
    for e in ests:
        assert np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-5) and np.linalg.det(e.R) > 0
        times.setdefault((e.scene_id, e.im_id), set()).add(e.time_s)
        assert e.time_s > 0
    assert all(len(s) == 1 for s in times.values())


def test_predict_bad_inputs(tiny_run, tmp_path):
    from symnet.infer import predict

    split = tiny_run.split
    ests = bop.load_results_csv(predict(tiny_run.ckpt, tiny_run.data, split=split, gt_boxes=True,
                                        out=tmp_path / "r.csv", progress=False))
    e = ests[0]
    box = np.array([10.0, 10.0, 30.0, 30.0])
    empty = tmp_path / "empty.json"
    bop.save_detections(empty, [])
    with pytest.raises(ValueError, match="empty"):
        predict(tiny_run.ckpt, tiny_run.data, split=split, detections=empty, out=tmp_path / "x.csv")
    missing = tmp_path / "missing.json"
    bop.save_detections(missing, [bop.Detection(e.scene_id, 999, e.obj_id, box)])
    with pytest.raises(bop.BopFormatError, match=f"scene {e.scene_id} image 999"):
        predict(tiny_run.ckpt, tiny_run.data, split=split, detections=missing, out=tmp_path / "x.csv")
    other = tmp_path / "other.json"
    bop.save_detections(other, [bop.Detection(e.scene_id, e.im_id, 977, box)])
    with pytest.raises(ValueError, match="knows objects"):
        predict(tiny_run.ckpt, tiny_run.data, split=split, detections=other, out=tmp_path / "x.csv")
    mixed = tmp_path / "mixed.json"
    bop.save_detections(mixed, [bop.Detection(e.scene_id, e.im_id, 977, box, 0.5, 0.25),
                                bop.Detection(e.scene_id, e.im_id, e.obj_id, box, 0.7, 0.25)])
    with pytest.warns(UserWarning, match="977"):
        out = predict(tiny_run.ckpt, tiny_run.data, split=split, detections=mixed, out=tmp_path / "m.csv",
                      progress=False)
    (row,) = bop.load_results_csv(out)
    assert row.obj_id == e.obj_id and row.score == pytest.approx(0.7) and row.time_s > 0.25
    # a box off the image named no file, and its index counted that image's detections only
    outside = tmp_path / "outside.json"
    bop.save_detections(outside, [bop.Detection(e.scene_id, e.im_id, e.obj_id, np.array([5000.0, 10, 30, 30]))])
    with pytest.raises(ValueError, match=rf"outside.json: detection 0 of scene {e.scene_id} image {e.im_id} "
                                         rf"\(obj {e.obj_id}\): bbox .* lies outside the"):
        predict(tiny_run.ckpt, tiny_run.data, split=split, detections=outside, out=tmp_path / "o.csv", progress=False)
    assert not (tmp_path / "o.csv").exists()


def test_gt_box_detections_follow_targets_and_jitter(bop_fixture_dir):
    from symnet.infer import gt_box_detections

    data = bop_fixture_dir / "tless"
    targets = bop.load_test_targets(data / "test_targets_bop19.json")
    dets = gt_box_detections(data, "test_primesense")
    assert {(d.scene_id, d.im_id, d.obj_id) for d in dets} <= {(t["scene_id"], t["im_id"], t["obj_id"]) for t in targets}
    assert len(dets) >= sum(t["inst_count"] for t in targets) * 0.9
    a = gt_box_detections(data, "test_primesense", box_noise=0.1, seed=3)
    b = gt_box_detections(data, "test_primesense", box_noise=0.1, seed=3)
    assert all(np.array_equal(x.bbox_xywh, y.bbox_xywh) for x, y in zip(a, b))
    for d, j in zip(dets, a):
        x, y, w, h = d.bbox_xywh
        cj = j.bbox_xywh[:2] + j.bbox_xywh[2:] / 2
        assert not np.array_equal(d.bbox_xywh, j.bbox_xywh)
        assert np.all(np.abs(cj - (x + w / 2, y + h / 2)) <= 0.1 * np.array([w, h]) + 1e-6) or j.bbox_xywh[:2].min() == 0
        assert np.all(np.abs(j.bbox_xywh[2:] / (w, h) - 1) <= 0.1 + 1e-9)


def test_cli_predict_empty_detections_is_one_clear_line(tiny_run, tmp_path, capsys):
    from symnet.cli import main

    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    rc = main(["predict", str(tiny_run.ckpt), "--dataset", str(tiny_run.data), "--split", tiny_run.split,
               "--detections", str(empty), "--out", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "empty" in err and "Traceback" not in err


def test_cli_predict_box_seed_seeds_the_box_noise(tiny_run, tmp_path, capsys):
    """--box-seed: the same seed gives the same jittered boxes (and poses), another seed others;
    without --box-noise it is refused, not ignored."""
    from symnet.cli import main

    base = ["predict", str(tiny_run.ckpt), "--dataset", str(tiny_run.data), "--split", tiny_run.split, "--gt-boxes"]
    rows = {}
    for name, extra in (("a", ["--box-seed", "3"]), ("b", ["--box-seed", "3"]), ("c", ["--box-seed", "4"]),
                        ("d", [])):
        out = tmp_path / f"{name}.csv"
        assert main(base + ["--box-noise", "0.2", *extra, "--out", str(out)]) == 0
        rows[name] = bop.load_results_csv(out)
    t = {k: np.stack([e.t_mm for e in v]) for k, v in rows.items()}
    assert np.array_equal(t["a"], t["b"]) and not np.allclose(t["a"], t["c"]) and not np.allclose(t["c"], t["d"])
    capsys.readouterr()
    assert main(base + ["--box-seed", "3", "--out", str(tmp_path / "e.csv")]) == 2
    assert "--box-seed seeds the jitter of --box-noise" in capsys.readouterr().err
    assert not (tmp_path / "e.csv").exists()


def test_epnp_ransac_with_symcode_of_the_asymmetric_builtin_object(rng):
    """SymCode of the notched L-block (no symmetry: a one-to-one code) -> GT code map at a crop
    -> code_main_points correspondences -> EPnP-RANSAC: the GT pose within 1.5 deg / 3 mm
    (measured here: 0.4 deg, 0.1 mm)."""
    from scipy.spatial.distance import pdist

    from symnet.encoding import encode_object
    from symnet.render import Renderer
    from symnet.synth import builtin_objects
    from symnet.viz import vertex_of_pixels

    v, f, sym = builtin_objects()[5]
    info = {"diameter": float(pdist(v).max()), **sym}
    table = encode_object(bop.ObjectModel(5, v.astype(np.float32), f, info), bits=10, min_vertices=8000)
    lk = code_lookup(table)
    r = Renderer(96, 96)
    r.add_model(5, table.vertices, table.faces)
    S = 96
    for trial in range(2):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-50, 50), rng.uniform(-40, 40), rng.uniform(450, 650)])
        uv = project_points(table.vertices, K_FULL, R, t)
        lo, hi = uv.min(0), uv.max(0)
        centre, side = dzi_box(np.array([lo[0], lo[1], *(hi - lo)]), None)
        out = r.render([(5, R, t)], crop_camera(K_FULL, centre, side, S), width=S, height=S, modes=("tri", "mask"))
        vidx = vertex_of_pixels(table.faces, out.tri_id, out.bary)
        codes = np.where(vidx >= 0, np.asarray(table.codes, np.int64)[np.maximum(vidx, 0)], -1)
        p2, p3 = correspondences_from_maps(vidx >= 0, codes, lk, centre, side)
        ok, R_est, t_est, _ = solve_epnp_ransac(p2, p3, K_FULL)
        assert ok
        err_deg, err_mm = rotation_angle_deg(R_est, R), np.linalg.norm(t_est - t)
        assert err_deg < 1.5 and err_mm < 3.0, (trial, err_deg, err_mm)


def test_predictor_predict_is_what_predict_writes(tiny_run, tmp_path):
    from symnet.infer import Predictor, gt_box_detections, predict

    out = predict(tiny_run.ckpt, tiny_run.data, split=tiny_run.split, gt_boxes=True, out=tmp_path / "r.csv",
                  progress=False)
    rows = bop.load_results_csv(out)
    ds = bop.BopDataset(tiny_run.data)
    dets = gt_box_detections(tiny_run.data, tiny_run.split)
    predictor = Predictor.from_checkpoint(tiny_run.ckpt, "cpu")
    scene_id, im_id = dets[0].scene_id, dets[0].im_id
    im_dets = [d for d in dets if (d.scene_id, d.im_id) == (scene_id, im_id)]
    image = bop.load_image(ds.rgb_path(tiny_run.split, scene_id, im_id))
    K = ds.scene_camera(tiny_run.split, scene_id)[im_id]["cam_K"]
    poses = predictor.predict(image, K, im_dets)
    ref = [r for r in rows if (r.scene_id, r.im_id) == (scene_id, im_id)]
    assert len(poses) == len(ref) == len(im_dets)
    for p, r, d in zip(poses, ref, im_dets):
        assert (p.obj_id, p.score) == (d.obj_id, d.score) and p.time_s > 0
        assert np.allclose(p.R, r.R, atol=1e-12) and np.allclose(p.t_mm, r.t_mm, atol=1e-9)
    with pytest.raises(ValueError, match="does not know objects \\[977\\]"):
        predictor.predict(image, K, [bop.Detection(scene_id, im_id, 977, np.array([1.0, 1, 9, 9]))])


def test_epnp_failures_get_no_estimate_and_the_rest_keep_their_order(tiny_run, monkeypatch):
    """A crop where EPnP-RANSAC fails gets no estimate (BOP scores a miss), never another
    solver's pose; the others keep their detection's order, ids and score."""
    import symnet.infer as infer

    ds = bop.BopDataset(tiny_run.data)
    dets = infer.gt_box_detections(tiny_run.data, tiny_run.split)
    scene_id, im_id = dets[0].scene_id, dets[0].im_id
    im_dets = [d for d in dets if (d.scene_id, d.im_id) == (scene_id, im_id)]
    assert len(im_dets) >= 2
    im_dets = [bop.Detection(d.scene_id, d.im_id, d.obj_id, d.bbox_xywh, score=0.5 + 0.1 * k)
               for k, d in enumerate(im_dets)]
    image = bop.load_image(ds.rgb_path(tiny_run.split, scene_id, im_id))
    K = ds.scene_camera(tiny_run.split, scene_id)[im_id]["cam_K"]
    calls = iter(range(100))
    R_ok, t_ok = random_rotation(np.random.default_rng(3)), np.array([1.0, 2.0, 700.0])

    def every_other(p2, p3, K, reproj_error_px=3.0):
        k = next(calls)
        return (True, R_ok, t_ok + k, 50) if k % 2 == 0 else (False, np.eye(3), np.zeros(3), 0)

    monkeypatch.setattr(infer, "solve_epnp_ransac", every_other)
    predictor = infer.Predictor.from_checkpoint(tiny_run.ckpt, "cpu", solver="epnp-ransac")
    res = predictor.predict_image(image, K, im_dets)
    kept = im_dets[::2]
    assert res.epnp_failures == len(im_dets) - len(kept)
    assert [(e.obj_id, e.score) for e in res.estimates] == [(d.obj_id, d.score) for d in kept]
    for k, e in enumerate(res.estimates):
        assert np.allclose(e.R, R_ok) and np.allclose(e.t_mm, t_ok + 2 * k)


def test_cli_predict_own_images_with_boxes_or_detections(tiny_run, tmp_path, capsys):
    import json
    import shutil

    from symnet.cli import main
    from symnet.infer import Predictor, gt_box_detections

    ds = bop.BopDataset(tiny_run.data)
    dets = gt_box_detections(tiny_run.data, tiny_run.split)
    keys = sorted({(d.scene_id, d.im_id) for d in dets})[:2]
    scene_id = keys[0][0]
    K = ds.scene_camera(tiny_run.split, scene_id)[keys[0][1]]["cam_K"]
    images = tmp_path / "photos"
    images.mkdir()
    boxes: dict = {}
    for name, key in zip(("b_photo.png", "a_photo.png"), keys):  # sorted: a -> id 0, b -> id 1
        shutil.copy(ds.rgb_path(tiny_run.split, *key), images / name)
        boxes[name] = [{"obj_id": d.obj_id, "bbox": d.bbox_xywh.tolist(), "score": 0.5}
                       for d in dets if (d.scene_id, d.im_id) == key]
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    (tmp_path / "K.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                                  "width": 640, "height": 480}))
    out = tmp_path / "mine.csv"
    rc = main(["predict", str(tiny_run.ckpt), "--images", str(images), "--camera", str(tmp_path / "K.json"),
               "--boxes", str(tmp_path / "boxes.json"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = bop.load_results_csv(out)
    assert sorted({(r.scene_id, r.im_id) for r in rows}) == [(0, 0), (0, 1)]
    assert len(rows) == sum(len(v) for v in boxes.values()) and all(r.score == 0.5 for r in rows)
    predictor = Predictor.from_checkpoint(tiny_run.ckpt)
    a = [bop.Detection(0, 0, b["obj_id"], np.array(b["bbox"]), 0.5) for b in boxes["a_photo.png"]]
    poses = predictor.predict(bop.load_image(images / "a_photo.png"), K, a)
    for p, r in zip(poses, [r for r in rows if r.im_id == 0]):
        assert np.allclose(p.R, r.R, atol=1e-12) and np.allclose(p.t_mm, r.t_mm, atol=1e-9)
    # a BOP detections file and K as cam_K: the same poses
    bop.save_detections(tmp_path / "dets.json", a)
    (tmp_path / "K2.json").write_text(json.dumps({"cam_K": K.reshape(-1).tolist()}))
    rc = main(["predict", str(tiny_run.ckpt), "--images", str(images), "--camera", str(tmp_path / "K2.json"),
               "--detections", str(tmp_path / "dets.json"), "--out", str(tmp_path / "d.csv")])
    assert rc == 0
    rows_d = bop.load_results_csv(tmp_path / "d.csv")
    assert [(r.im_id, r.obj_id) for r in rows_d] == [(0, d.obj_id) for d in a]
    assert all(np.allclose(x.R, y.R, atol=1e-12) for x, y in zip(rows_d, poses))
    # clear one-line errors: a box for an image not in the folder; --boxes with --dataset
    (tmp_path / "bad.json").write_text(json.dumps({"nope.png": boxes["a_photo.png"]}))
    rc = main(["predict", str(tiny_run.ckpt), "--images", str(images), "--camera", str(tmp_path / "K.json"),
               "--boxes", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "'nope.png' is not in the image folder" in err and "Traceback" not in err
    rc = main(["predict", str(tiny_run.ckpt), "--dataset", str(tiny_run.data), "--boxes", str(tmp_path / "boxes.json"),
               "--out", str(tmp_path / "x.csv")])
    assert rc == 2 and "--boxes and --camera are for --images" in capsys.readouterr().err


def test_list_images_ids_and_load_camera_errors(tmp_path):
    from symnet.infer import list_images, load_camera

    for name in ("000007.png", "000003.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert {i: p.name for i, p in list_images(tmp_path).items()} == {3: "000003.jpg", 7: "000007.png"}
    (tmp_path / "x.png").write_bytes(b"")
    assert {i: p.name for i, p in list_images(tmp_path).items()} == {0: "000003.jpg", 1: "000007.png", 2: "x.png"}
    cam = tmp_path / "K.json"
    cam.write_text('{"cam_K": [1, 0, 2, 0, 3, 4, 0, 0, 1]}')
    assert load_camera(cam).tolist() == [[1, 0, 2], [0, 3, 4], [0, 0, 1]]
    cam.write_text('{"f": 1}')
    with pytest.raises(bop.BopFormatError, match="cam_K"):
        load_camera(cam)


def test_boxes_files_and_image_inputs_are_checked(tmp_path):
    from symnet.infer import _check_image_input, load_boxes

    images = {0: tmp_path / "IMG_0001.png"}
    box = {"obj_id": 1, "bbox": [8, 0, 158, 76]}
    for bad, message in (({**box, "scroe": 0.3}, r"unknown keys \['scroe'\]"),
                         ({**box, "obj_id": 1.7}, "'obj_id' must be an integer, got 1.7"),
                         ({**box, "obj_id": "abc"}, "'obj_id' must be an integer, got 'abc'"),
                         ({**box, "score": "high"}, "'score' must be a finite number, got 'high'"),
                         ({**box, "score": float("nan")}, "'score' must be a finite number, got nan")):
        (tmp_path / "b.json").write_text(json.dumps({"IMG_0001.png": [bad]}))
        with pytest.raises(bop.BopFormatError, match=r"b.json: image 'IMG_0001.png', box 0: .*" + message):
            load_boxes(tmp_path / "b.json", images)
    (tmp_path / "b.json").write_text(json.dumps({"IMG_0001.png": [{**box, "score": 0.5}]}))
    (det,) = load_boxes(tmp_path / "b.json", images)
    assert det.obj_id == 1 and det.score == 0.5
    image = np.zeros((540, 720, 3), np.uint8)
    _check_image_input(image, K_FULL, [det])
    for img, message in ((image.astype(np.float32) / 255, "uint8 RGB array"), (image[..., 0], "uint8 RGB array")):
        with pytest.raises(ValueError, match=message):
            _check_image_input(img, K_FULL, [det])
    with pytest.raises(ValueError, match=r"K: expected a \(3, 3\) camera matrix"):
        _check_image_input(image, K_FULL.reshape(-1), [det])
    K_hd = K_FULL.copy()
    K_hd[0, 2], K_hd[1, 2] = 960.0, 540.0  # a 1920x1080 calibration on a 720x540 frame
    with pytest.raises(ValueError, match=r"K \(scene 0, image 0\): principal point \(960, 540\) px lies "
                                         r"outside the 720x540 image"):
        _check_image_input(image, K_hd, [det])
    outside = bop.Detection(0, 0, 1, np.array([5000.0, 5000.0, 100.0, 100.0]), 1.0, 0.0)
    with pytest.raises(ValueError, match=r"detection 0 .*lies outside the 720x540 image"):
        _check_image_input(image, K_FULL, [outside])


def test_predict_refuses_box_noise_it_would_not_use_and_an_output_folder(tmp_path):
    from symnet.infer import predict

    for noise, message in ((-0.5, "finite fraction >= 0"), (float("nan"), "finite fraction >= 0")):
        with pytest.raises(ValueError, match=message):
            predict("ck.pt", tmp_path, gt_boxes=True, box_noise=noise)
    with pytest.raises(ValueError, match="box_noise jitters the GT boxes: it needs gt_boxes=True"):
        predict("ck.pt", tmp_path, detections="d.json", box_noise=0.5)
    with pytest.raises(bop.BopFormatError, match="is a folder"):
        predict("ck.pt", tmp_path, gt_boxes=True, out=tmp_path)
    # cpr reads no code table: the folder was ignored without a word
    for kwargs in ({"code_dir": tmp_path}, {"members": True}):
        with pytest.raises(ValueError, match=r"code_dir \(--code-dir\) and members are for solver 'epnp-ransac'; "
                                             r"solver 'cpr' uses no code tables"):
            predict("ck.pt", tmp_path, gt_boxes=True, **kwargs)
