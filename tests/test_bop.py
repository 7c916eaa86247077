"""symnet.bop: round trips of every BOP file, symmetry discretisation, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from symnet import bop
from symnet.bop import BopFormatError


def test_symmetry_transformations_match_fixture_counts(bop_fixture_dir):
    info = bop.load_models_info(bop_fixture_dir / "tless" / "models_eval" / "models_info.json")
    counts = {k: len(bop.symmetry_transformations(v, 0.01)[0]) for k, v in info.items()}
    assert counts == {4: 315, 6: 2, 19: 2, 27: 4}  # the fixture README's table


def test_symmetry_transformations_properties():
    info = {"diameter": 10.0, "symmetries_continuous": [{"axis": [1, 1, 0], "offset": [5, 0, 0]}],
            "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}
    R, t = bop.symmetry_transformations(info, 0.1)
    n = int(np.ceil(np.pi / 0.1))
    assert R.shape == (2 * n, 3, 3) and t.shape == (2 * n, 3)
    assert np.allclose(R[0], np.eye(3)) and np.allclose(t[0], 0)  # identity first
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    # points on the axis through the offset are fixed by the continuous part
    axis = np.array([1, 1, 0]) / np.sqrt(2)
    p = np.array([5.0, 0, 0]) + 3.0 * axis
    assert np.allclose(R[:n] @ p + t[:n], p, atol=1e-9)
    # steps are 2 pi / n apart
    ang = np.degrees(np.arccos(np.clip((np.trace(R[1]) - 1) / 2, -1, 1)))
    assert abs(ang - 360.0 / n) < 1e-6


def test_models_info_round_trip_and_tless(tless_models_dir, tmp_path):
    info = bop.load_models_info(tless_models_dir / "models_info.json")
    assert len(info) == 30
    types = {k: bop.symmetry_type(v) for k, v in info.items()}
    assert types[1] == "continuous" and types[5] == "discrete" and types[18] == "none"
    bop.save_models_info(tmp_path / "models_info.json", info)
    again = bop.load_models_info(tmp_path / "models_info.json")
    assert again == info


def test_models_info_errors(tmp_path):
    p = tmp_path / "models_info.json"
    with pytest.raises(BopFormatError, match="file not found"):
        bop.load_models_info(p)
    p.write_text("{\"1\": {\"diameter\": 10,}")
    with pytest.raises(BopFormatError, match=r"models_info.json: not valid JSON \(line 1"):
        bop.load_models_info(p)
    p.write_text(json.dumps({"1": {"min_x": 0}}))
    with pytest.raises(BopFormatError, match="object 1: missing key 'diameter'"):
        bop.load_models_info(p)
    shear = [1, 0.5, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    p.write_text(json.dumps({"1": {"diameter": 5, "symmetries_discrete": [shear]}}))
    with pytest.raises(BopFormatError, match=r"symmetries_discrete\[0\]: symmetry matrix is not a rigid motion"):
        bop.load_models_info(p)
    p.write_text(json.dumps({"1": {"diameter": 5, "symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}}))
    with pytest.raises(BopFormatError, match="axis has zero length"):
        bop.load_models_info(p)
    p.write_text(json.dumps({"x": {"diameter": 5}}))
    with pytest.raises(BopFormatError, match="key 'x' is not an integer id"):
        bop.load_models_info(p)


def test_ply_round_trip_and_errors(tmp_path, rng):
    v = rng.normal(size=(10, 3)).astype(np.float32)
    f = rng.integers(0, 10, size=(7, 3))
    c = rng.integers(0, 255, size=(10, 3)).astype(np.uint8)
    bop.save_ply(tmp_path / "m.ply", v, f, colors=c)
    v2, f2, c2 = bop.load_ply(tmp_path / "m.ply")
    assert np.allclose(v2, v, atol=1e-5) and np.array_equal(f2, f) and np.array_equal(c2, c)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    with pytest.raises(BopFormatError, match="bad.ply"):
        bop.load_ply(tmp_path / "bad.ply")
    with pytest.raises(BopFormatError, match="PLY file not found"):
        bop.load_ply(tmp_path / "missing.ply")


_TET_HEADER = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
               "element face {}\nproperty list uchar int vertex_indices\nend_header\n")
_TET_FACES = "3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n"


@pytest.mark.parametrize("name, text, message", [
    # each was read: the NaN vertex failed much later in encode ("could not densify the mesh"), the
    # truncated file came back with 1 of its 4 faces, the vertex-only file was said to have no vertices
    ("nan.ply", _TET_HEADER.format(4) + "0 0 0\nnan 0 0\n0 10 0\n0 0 10\n" + _TET_FACES,
     r"nan.ply: 1 vertices have non-finite coordinates \(first: vertex 1, \[nan, 0.0, 0.0\]\)"),
    ("inf.ply", _TET_HEADER.format(4) + "0 0 0\n10 0 0\n0 -inf 0\n0 0 10\n" + _TET_FACES,
     r"inf.ply: 1 vertices have non-finite coordinates \(first: vertex 2,"),
    ("cut.ply", _TET_HEADER.format(4) + "0 0 0\n10 0 0\n0 10 0\n0 0 10\n3 0 1 2\n3 0 1",
     r"cut.ply: PLY header declares 4 vertex and 4 face rows \(8\), the file has 6: cut short\?"),
    ("points.ply", _TET_HEADER.format(0) + "0 0 0\n10 0 0\n0 10 0\n0 0 10\n",
     r"points.ply: PLY has 4 vertices and no faces \(expected a triangle mesh\)"),
])
def test_ply_bad_bodies_named(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(BopFormatError, match=message):
        bop.load_ply(tmp_path / name)


def test_binary_ply_with_nan_vertex_named(tmp_path):
    import trimesh

    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, np.nan]])
    trimesh.Trimesh(v, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], process=False).export(
        tmp_path / "b.ply", encoding="binary")
    with pytest.raises(BopFormatError, match=r"b.ply: 1 vertices have non-finite coordinates \(first: vertex 3"):
        bop.load_ply(tmp_path / "b.ply")


def _trimesh_ply(path):
    import trimesh

    mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    colors = mesh.visual.vertex_colors[:, :3] if mesh.visual.kind == "vertex" else None
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int64), colors


def test_ascii_ply_read_by_numpy_equals_trimesh(tless_models_dir, tmp_path, rng):
    import trimesh

    v = (rng.normal(size=(50, 3)) * 30).astype(np.float32)
    f = rng.integers(0, 50, size=(80, 3))
    bop.save_ply(tmp_path / "c.ply", v, f, colors=rng.integers(0, 255, size=(50, 3)).astype(np.uint8),
                 normals=rng.normal(size=(50, 3)))
    paths = [tmp_path / "c.ply"] + [tless_models_dir / f"obj_{i:06d}.ply" for i in (1, 18)
                                    if (tless_models_dir / f"obj_{i:06d}.ply").is_file()]
    for path in paths:
        assert bop._ascii_triangle_ply(path) is not None, path  # the numpy path is taken
        for got, ref in zip(bop.load_ply(path), _trimesh_ply(path)):
            assert (got is None and ref is None) or (np.array_equal(got, ref) and got.dtype == ref.dtype), path
    # binary and non-triangle files go through trimesh, with the same arrays
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "b.ply", encoding="binary")
    assert bop._ascii_triangle_ply(tmp_path / "b.ply") is None
    assert np.array_equal(bop.load_ply(tmp_path / "b.ply")[0], v)
    text = (tmp_path / "c.ply").read_text()
    (tmp_path / "q.ply").write_text(text.replace("\n3 ", "\n4 0 ", 1))  # one quad face
    assert bop._ascii_triangle_ply(tmp_path / "q.ply") is None
    bop.save_ply(tmp_path / "oob.ply", v, np.vstack([f, [[0, 1, 50]]]))
    with pytest.raises(BopFormatError, match=r"oob.ply: face vertex indices outside 0..49"):
        bop.load_ply(tmp_path / "oob.ply")
    (tmp_path / "short.ply").write_text(text[: len(text) // 2])  # cut in the middle of the body
    with pytest.raises(BopFormatError, match="short.ply"):
        bop.load_ply(tmp_path / "short.ply")
    (tmp_path / "head.ply").write_text(text[: text.index("end_header") + len("end_header")])  # no body
    with pytest.raises(BopFormatError, match="head.ply"):
        bop.load_ply(tmp_path / "head.ply")


def test_load_object_models_unknown_id(tless_models_dir):
    models = bop.load_object_models(tless_models_dir, [18])
    assert models[18].vertices.dtype == np.float32 and models[18].faces.shape[1] == 3
    with pytest.raises(BopFormatError, match="unknown obj_id 99"):
        bop.load_object_models(tless_models_dir, [99])


def test_scene_files_round_trip(bop_fixture_dir, tmp_path):
    scene = bop_fixture_dir / "tless" / "test_primesense" / "000001"
    cam = bop.load_scene_camera(scene / "scene_camera.json")
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    info = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    assert cam[0]["cam_K"].shape == (3, 3) and cam[0]["depth_scale"] == 0.1
    assert gt[0][0]["obj_id"] == 27 and gt[0][0]["cam_R_m2c"].shape == (3, 3)
    assert abs(info[0][0]["visib_fract"] - 0.6964660846832548) < 1e-12
    bop.save_scene_camera(tmp_path / "c.json", cam)
    bop.save_scene_gt(tmp_path / "g.json", gt)
    bop.save_scene_gt_info(tmp_path / "i.json", info)
    cam2, gt2 = bop.load_scene_camera(tmp_path / "c.json"), bop.load_scene_gt(tmp_path / "g.json")
    assert all(np.array_equal(cam[k]["cam_K"], cam2[k]["cam_K"]) for k in cam)
    assert all(np.array_equal(a["cam_R_m2c"], b["cam_R_m2c"]) and np.array_equal(a["cam_t_m2c"], b["cam_t_m2c"])
               for k in gt for a, b in zip(gt[k], gt2[k]))
    assert bop.load_scene_gt_info(tmp_path / "i.json") == info
    targets = bop.load_test_targets(bop_fixture_dir / "tless" / "test_targets_bop19.json")
    assert sum(t["inst_count"] for t in targets) == 19 and len(targets) == 17
    bop.save_test_targets(tmp_path / "t.json", targets)
    assert bop.load_test_targets(tmp_path / "t.json") == targets


def test_scene_gt_errors(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(BopFormatError, match="image 0, instance 0: cam_R_m2c must be 9 finite numbers, got 3"):
        bop.load_scene_gt(p)


def test_images_round_trip(bop_fixture_dir, tmp_path, rng):
    ds = bop.BopDataset(bop_fixture_dir / "tless")
    assert ds.find_split("test") == "test_primesense"
    depth = bop.load_depth(ds.depth_path("test_primesense", 1, 0), 0.1)
    assert depth.dtype == np.float32 and depth.shape == (540, 720) and 500 < depth[depth > 0].min() < 900
    bop.save_depth(tmp_path / "d.png", depth, 0.1)
    assert np.allclose(bop.load_depth(tmp_path / "d.png", 0.1), depth, atol=1e-3)
    mask = bop.load_mask(ds.mask_visib_path("test_primesense", 1, 0, 0))
    assert mask.dtype == bool and mask.sum() == 14919  # px_count_visib of the fixture
    rgb = rng.integers(0, 255, (20, 30, 3)).astype(np.uint8)
    bop.save_image(tmp_path / "x.png", rgb)
    assert np.array_equal(bop.load_image(tmp_path / "x.png"), rgb)
    assert ds.rgb_path("test_primesense", 1, 0).name == "000000.png"
    assert ds.models_dir(preference=bop.EVAL_MODEL_DIR_NAMES).name == "models_eval"


def test_results_csv_round_trip(bop_fixture_dir, tmp_path):
    rows = bop.load_results_csv(bop_fixture_dir / "results" / "mixed_tless-test.csv")
    assert rows and rows[0].R.shape == (3, 3) and rows[0].t_mm.shape == (3,)
    bop.save_results_csv(tmp_path / "r_tless-test.csv", rows)
    again = bop.load_results_csv(tmp_path / "r_tless-test.csv")
    assert len(again) == len(rows)
    for a, b in zip(rows, again):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time_s) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time_s)
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm)
    text = (tmp_path / "r_tless-test.csv").read_text().splitlines()
    assert text[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(text[1].split(",")) == 7 and len(text[1].split(",")[4].split()) == 9


def test_results_csv_errors(tmp_path):
    p = tmp_path / "x.csv"
    R = "1 0 0 0 1 0 0 0 1"
    p.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n1,0,4,0.9,{R},0 0 700,0.1\n1,0,4,0.9,{R},700,0.1\n")
    with pytest.raises(BopFormatError, match=r"x.csv: line 3: t must have 3 values \(mm\), got 1"):
        bop.load_results_csv(p)
    p.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n1,0,4,0.9,{R},0 0 700\n")
    with pytest.raises(BopFormatError, match="line 2: expected 7 comma-separated fields"):
        bop.load_results_csv(p)
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,4,0.9,1 0 0,0 0 700,0.1\n")
    with pytest.raises(BopFormatError, match="line 2: R must have 9 values"):
        bop.load_results_csv(p)
    # the header, non-finite numbers, and the writer's refusal of them
    p.write_text(f"scene_id,obj_id,im_id,score,R,t,time\n1,0,4,0.9,{R},0 0 700,0.1\n")
    with pytest.raises(BopFormatError, match=r"x.csv: line 1: header .*expected 'scene_id,im_id,obj_id,score,R,t,time'"):
        bop.load_results_csv(p)
    p.write_text(f"\ufeffscene_id,im_id,obj_id,score,R,t,time\n1,0,4,0.9,{R},0 0 700,0.1\n", encoding="utf-8")
    assert len(bop.load_results_csv(p)) == 1  # a byte-order mark before the header is fine
    for score, time_s in (("nan", "0.1"), ("0.9", "inf")):
        p.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n1,0,4,{score},{R},0 0 700,{time_s}\n")
        with pytest.raises(BopFormatError, match="line 2: score and time must be finite"):
            bop.load_results_csv(p)
    est = bop.PoseEstimate(1, 0, 4, 0.9, np.eye(3), np.array([0.0, 0.0, np.nan]), 0.1)
    with pytest.raises(ValueError, match=r"o.csv: estimate 0 \(scene 1, image 0, obj 4\) has a non-finite"):
        bop.save_results_csv(tmp_path / "o.csv", [est])
    assert not (tmp_path / "o.csv").exists()


_ROW = {"scene_id": "1", "im_id": "0", "obj_id": "4", "score": "0.9", "R": "1 0 0 0 1 0 0 0 1", "t": "0 0 700",
        "time": "0.1"}


@pytest.mark.parametrize("column, value, message", [
    # a scaled, a reflected and a non-orthonormal matrix were evaluated as rotations
    ("R", "2 0 0 0 2 0 0 0 2", r"line 2: R is not a rotation: .* \(det=8, max \|R R\^T - I\| = 3\)"),
    ("R", "-1 0 0 0 1 0 0 0 1", r"line 2: R is not a rotation: .*determinant \+1 \(det=-1,"),
    ("R", "1 0.1 0 0 1 0 0 0 1", r"line 2: R is not a rotation"),
    # each named no column nor value ("scene_id, im_id, obj_id must be integers and score, time numbers")
    ("scene_id", "1.5", r"line 2: scene_id must be an integer, got '1.5'"),
    ("obj_id", "four", r"line 2: obj_id must be an integer, got 'four'"),
    ("score", "high", r"line 2: score must be a number, got 'high'"),
    ("time", "", r"line 2: time must be a number, got ''"),
])
def test_results_csv_bad_value_named(tmp_path, column, value, message):
    p = tmp_path / "x.csv"
    p.write_text(bop.RESULTS_HEADER + "\n" + ",".join({**_ROW, column: value}.values()) + "\n")
    with pytest.raises(BopFormatError, match=r"x.csv: " + message):
        bop.load_results_csv(p)


def test_results_csv_rotation_printed_with_few_digits_is_read(tmp_path):
    p = tmp_path / "x.csv"
    c, s = np.cos(0.3), np.sin(0.3)
    R = " ".join(f"{x:.4f}" for x in (c, -s, 0, s, c, 0, 0, 0, 1))
    p.write_text(bop.RESULTS_HEADER + "\n" + ",".join({**_ROW, "R": R}.values()) + "\n")
    (row,) = bop.load_results_csv(p)
    assert row.R[0, 1] == pytest.approx(-s, abs=1e-4)


def test_results_csv_skipped_rows_in_line_order_with_the_first_bad_rotation_raised(tmp_path):
    """The rotation check runs over all rows at once: without ``skipped`` the first bad line is named; with it,
    the non-rotations join the malformed rows in line order and only the good rows are returned."""
    p = tmp_path / "x.csv"
    rows = [_ROW, {**_ROW, "R": "2 0 0 0 2 0 0 0 2"}, {**_ROW, "t": "0 0"}, _ROW, {**_ROW, "R": "-1 0 0 0 1 0 0 0 1"}]
    p.write_text(bop.RESULTS_HEADER + "\n" + "".join(",".join(r.values()) + "\n" for r in rows))
    with pytest.raises(BopFormatError, match="line 4: t must have 3 values"):
        bop.load_results_csv(p)  # the row-format errors are raised while reading, before the rotation check
    del rows[2]
    p.write_text(bop.RESULTS_HEADER + "\n" + "".join(",".join(r.values()) + "\n" for r in rows))
    with pytest.raises(BopFormatError, match=r"x.csv: line 3: R is not a rotation"):
        bop.load_results_csv(p)
    rows.insert(2, {**_ROW, "t": "0 0"})
    p.write_text(bop.RESULTS_HEADER + "\n" + "".join(",".join(r.values()) + "\n" for r in rows))
    skipped: list = [(99, "from an earlier file")]
    kept = bop.load_results_csv(p, skipped=skipped)
    assert len(kept) == 2 and all(np.array_equal(e.R, np.eye(3)) for e in kept)
    assert [n for n, _ in skipped] == [99, 3, 4, 6]
    assert "R is not a rotation" in skipped[1][1] and "t must have 3 values" in skipped[2][1]


def test_detections_round_trip_and_errors(tmp_path):
    dets = [bop.Detection(1, 0, 4, np.array([10.0, 20.0, 30.0, 40.0]), 0.9, 0.05)]
    bop.save_detections(tmp_path / "d.json", dets)
    raw = json.loads((tmp_path / "d.json").read_text())
    assert set(raw[0]) == {"scene_id", "image_id", "category_id", "bbox", "score", "time"}
    again = bop.load_detections(tmp_path / "d.json")
    assert again[0].obj_id == 4 and np.array_equal(again[0].bbox_xywh, dets[0].bbox_xywh)
    raw[0]["bbox"] = [10, 20, -5, 40]
    (tmp_path / "d.json").write_text(json.dumps(raw))
    with pytest.raises(BopFormatError, match=r"d.json: detection 0: bbox \[x, y, w, h\] must have positive w and h"):
        bop.load_detections(tmp_path / "d.json")
    raw[0]["bbox"] = [-10, 20, 5, 40]
    (tmp_path / "d.json").write_text(json.dumps(raw))
    with pytest.raises(BopFormatError, match="must not be negative"):
        bop.load_detections(tmp_path / "d.json")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with bop.atomic_write(target) as f:
            f.write("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_find_models_dir(tmp_path):
    (tmp_path / "models_cad").mkdir()
    (tmp_path / "models_cad" / "models_info.json").write_text("{}")
    assert bop.find_models_dir(tmp_path).name == "models_cad"
    with pytest.raises(BopFormatError, match="no models_info.json in the requested models folder"):
        bop.find_models_dir(tmp_path, "models")
    with pytest.raises(BopFormatError, match="dataset folder not found"):
        bop.BopDataset(tmp_path / "nope")


def _copy_scene(src, dst):
    dst.mkdir(parents=True)
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        (dst / name).write_text((src / name).read_text())


def test_iter_gt_instances_records_and_checks(bop_fixture_dir, tmp_path):
    ds = bop.BopDataset(bop_fixture_dir / "tless")
    split = "test_primesense"
    recs = list(bop.iter_gt_instances(ds, split))
    n = sum(len(v) for s in ds.scene_ids(split) for v in ds.scene_gt(split, s).values())
    assert len(recs) == n > 0
    r = recs[0]
    gt = ds.scene_gt(split, r.scene_id)[r.im_id][r.gt_id]
    info = ds.scene_gt_info(split, r.scene_id)[r.im_id][r.gt_id]
    cam = ds.scene_camera(split, r.scene_id)[r.im_id]
    assert r.obj_id == gt["obj_id"] and np.array_equal(r.R, gt["cam_R_m2c"]) and np.array_equal(r.t_mm, gt["cam_t_m2c"])
    assert np.array_equal(r.K, cam["cam_K"]) and r.depth_scale == cam["depth_scale"]
    assert r.bbox_visib.tolist() == info["bbox_visib"] and r.visib_fract == info["visib_fract"]
    assert r.px_count_visib == info["px_count_visib"] and r.has_visible_box
    assert r.mask_visib_path == ds.mask_visib_path(split, r.scene_id, r.im_id, r.gt_id)
    images = list(bop.iter_gt_images(ds, split))
    flat = [g for im in images for g in im.instances]
    assert [(g.scene_id, g.im_id, g.gt_id) for g in flat] == [(g.scene_id, g.im_id, g.gt_id) for g in recs]
    assert all(g.gt_id == i for im in images for i, g in enumerate(im.instances))
    # a copy without the info entries' boxes, then with one entry missing, then without the file
    scene = sorted(ds.scene_ids(split))[0]
    root = tmp_path / "ds"
    _copy_scene(ds.scene_dir(split, scene), root / split / f"{scene:06d}")
    p = root / split / f"{scene:06d}" / "scene_gt_info.json"
    raw = json.loads(p.read_text())
    for lst in raw.values():
        for e in lst:
            e.pop("bbox_visib")
    p.write_text(json.dumps(raw))
    assert all(r.bbox_visib.tolist() == [-1, -1, -1, -1] and not r.has_visible_box
               for r in bop.iter_gt_instances(root, split))
    im = next(iter(raw))
    raw[im] = raw[im][:-1]
    p.write_text(json.dumps(raw))
    with pytest.raises(BopFormatError, match=f"image {im}: expected .* entries like scene_gt.json"):
        list(bop.iter_gt_instances(root, split))
    p.unlink()
    with pytest.raises(BopFormatError, match="scene_gt_info.json: file not found"):
        list(bop.iter_gt_instances(root, split))
    recs = list(bop.iter_gt_instances(root, split, require_info=False))
    assert recs and all(r.visib_fract is None and r.px_count_all is None for r in recs)


def test_image_size_reads_the_header(bop_fixture_dir):
    ds = bop.BopDataset(bop_fixture_dir / "tless")
    r = next(bop.iter_gt_instances(ds, "test_primesense"))
    w, h = bop.image_size(ds, "test_primesense", r.scene_id, r.im_id)
    assert bop.load_image(ds.rgb_path("test_primesense", r.scene_id, r.im_id)).shape[:2] == (h, w)
    assert ds.image_size("test_primesense", r.scene_id, r.im_id) == (w, h)


def test_sixteen_bit_grey_images_are_scaled_not_clipped(tmp_path, rng):
    from PIL import Image

    grey16 = rng.integers(0, 65536, size=(6, 9)).astype(np.uint16)
    Image.fromarray(grey16).save(tmp_path / "g16.png")
    im = bop.load_image(tmp_path / "g16.png")
    assert im.shape == (6, 9, 3) and im.dtype == np.uint8
    np.testing.assert_array_equal(im[..., 0], np.round(grey16 * (255 / 65535)).astype(np.uint8))
    assert (im[..., 0] == im[..., 2]).all() and 0 < im.mean() < 255
    Image.fromarray(rng.random((4, 4)).astype(np.float32)).save(tmp_path / "f.tiff")
    with pytest.raises(BopFormatError, match=r"f.tiff: a floating-point image"):
        bop.load_image(tmp_path / "f.tiff")


@pytest.mark.parametrize("K", [[0, 0, 3, 0, 5, 4, 0, 0, 1], [5, 0, 3, 0, -5, 4, 0, 0, 1],
                               [5, 0, 3, 0, 5, 4, 0, 0, 0], [5, 0, 3, 2, 5, 4, 0, 0, 1]])
def test_cameras_that_are_not_pinhole_matrices_are_refused(tmp_path, K):
    cams = {"0": {"cam_K": K, "depth_scale": 0.1}}
    (tmp_path / "scene_camera.json").write_text(json.dumps(cams))
    with pytest.raises(BopFormatError, match=r"scene_camera.json: image 0.*cam_K must be finite with fx > 0"):
        bop.load_scene_camera(tmp_path / "scene_camera.json")
    with pytest.raises(BopFormatError, match="cam_K must be finite"):
        bop.check_camera_K("K.json", "camera", np.asarray(K, float))


def test_atomic_write_gives_files_the_usual_mode_and_refuses_a_folder(tmp_path):
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    bop.save_json(tmp_path / "a.json", {"x": 1})  # the mode open() gives (mkstemp's is 0600)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask
    os.chmod(tmp_path / "a.json", 0o640)
    bop.save_json(tmp_path / "a.json", {"x": 2})  # a replaced file keeps its mode
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    (tmp_path / "d").mkdir()
    with pytest.raises(BopFormatError, match="is a folder"):
        bop.save_json(tmp_path / "d", {})
    with pytest.raises(ValueError, match=r"b.json: cannot be written as JSON.*NaN or infinite"):
        bop.save_json(tmp_path / "b.json", {"x": float("nan")})
    assert not (tmp_path / "b.json").exists()



@pytest.mark.parametrize("target", [{"scene_id": 1, "im_id": 0, "obj_id": 4, "inst_count": 0},
                                    {"scene_id": 1, "im_id": 0, "obj_id": 4.5, "inst_count": 1},
                                    {"scene_id": 1, "im_id": "0", "obj_id": 4, "inst_count": 1}])
def test_test_targets_need_integer_ids_and_a_positive_count(tmp_path, target):
    (tmp_path / "t.json").write_text(json.dumps([target]))
    with pytest.raises(BopFormatError, match=r"t.json: target 0: .*inst_count an integer >= 1"):
        bop.load_test_targets(tmp_path / "t.json")


def test_detections_fields_of_the_wrong_type_are_named(tmp_path):
    det = {"scene_id": 1, "image_id": 0, "category_id": 4, "bbox": [1, 2, 3, 4], "score": 0.5, "time": 0.1}
    (tmp_path / "d.json").write_text(json.dumps([{**det, "category_id": 4.0}]))
    assert bop.load_detections(tmp_path / "d.json")[0].obj_id == 4  # an integral float is an id
    for key, value, message in (("category_id", "x", "must be an integer"), ("image_id", 1.5, "must be an integer"),
                                ("time", "x", "must be a finite number"), ("score", None, "must be a finite number")):
        (tmp_path / "d.json").write_text(json.dumps([{**det, key: value}]))
        with pytest.raises(BopFormatError, match=rf"d.json: detection 0: '{key}' {message}"):
            bop.load_detections(tmp_path / "d.json")


def test_models_info_misspelt_symmetry_keys_are_refused(tmp_path):
    for info, message in (({"diameter": 10.0, "symmetries_discret": []}, "unknown key 'symmetries_discret'"),
                          ({"diameter": 10.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0],
                                                                         "axsi": 1}]}, r"unknown keys \['axsi'\]"),
                          ({"diameter": float("inf")}, "'diameter' must be a finite positive number")):
        (tmp_path / "models_info.json").write_text(json.dumps({"1": info}))
        with pytest.raises(BopFormatError, match=r"models_info.json: object 1: .*" + message):
            bop.load_models_info(tmp_path / "models_info.json")


_R9, _K9 = [1, 0, 0, 0, 1, 0, 0, 0, 1], [1000, 0, 320, 0, 1000, 240, 0, 0, 1]


@pytest.mark.parametrize("name, content, message", [
    # an obj_id of 27.9 was read as 27, None or "abc" raised a bare TypeError / ValueError
    ("scene_gt.json", {"0": [{"obj_id": 27.9, "cam_R_m2c": _R9, "cam_t_m2c": [0, 0, 700]}]},
     r"image 0, instance 0: 'obj_id' must be an integer, got 27.9"),
    ("scene_gt.json", {"0": [{"obj_id": None, "cam_R_m2c": _R9, "cam_t_m2c": [0, 0, 700]}]},
     r"image 0, instance 0: 'obj_id' must be an integer, got None"),
    # numbers written as strings or booleans were converted ("1" -> 1.0, true -> 1.0)
    ("scene_gt.json", {"0": [{"obj_id": 1, "cam_R_m2c": [str(v) for v in _R9], "cam_t_m2c": [0, 0, 700]}]},
     r"image 0, instance 0: cam_R_m2c must be a list of 9 numbers"),
    ("scene_camera.json", {"0": {"cam_K": [True, *_K9[1:]], "depth_scale": 0.1}},
     r"image 0: cam_K must be a list of 9 numbers"),
    # a depth_scale of -0.1, 0 or NaN was kept (negative or NaN depths in VSD); None raised TypeError
    ("scene_camera.json", {"0": {"cam_K": _K9, "depth_scale": -0.1}}, r"image 0: 'depth_scale' must be > 0"),
    ("scene_camera.json", {"0": {"cam_K": _K9, "depth_scale": None}}, r"image 0: 'depth_scale' must be a finite number"),
    # visib_fract None, out of [0, 1], bad boxes and counts were kept, to fail later without the file
    ("scene_gt_info.json", {"0": [{"visib_fract": None}]}, r"image 0, instance 0: 'visib_fract' must be a finite number"),
    ("scene_gt_info.json", {"0": [{"visib_fract": 2.0}]}, r"image 0, instance 0: 'visib_fract' must be in \[0, 1\]"),
    ("scene_gt_info.json", {"0": [{"visib_fract": 0.5, "bbox_visib": [1, 2]}]},
     r"image 0, instance 0: bbox_visib \[x, y, w, h\] must be 4 finite numbers, got 2"),
    ("scene_gt_info.json", {"0": [{"visib_fract": 0.5, "px_count_all": "x"}]},
     r"image 0, instance 0: 'px_count_all' must be an integer"),
])
def test_scene_file_fields_of_the_wrong_type_are_named(tmp_path, name, content, message):
    loader = {"scene_gt.json": bop.load_scene_gt, "scene_camera.json": bop.load_scene_camera,
              "scene_gt_info.json": bop.load_scene_gt_info}[name]
    (tmp_path / name).write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match=rf"{name}: {message}"):
        loader(tmp_path / name)


def test_repeated_json_keys_and_targets_are_refused(tmp_path):
    """json keeps the last of two equal keys, so a scene_gt.json image given twice lost its first
    entry without a word; a target given twice counted its instances twice in every recall."""
    p = tmp_path / "scene_gt.json"
    gt = json.dumps([{"obj_id": 1, "cam_R_m2c": _R9, "cam_t_m2c": [0, 0, 700]}])
    p.write_text(f'{{"0": {gt}, "1": {gt}, "0": []}}')
    with pytest.raises(BopFormatError, match=r"scene_gt.json: key '0' given twice"):
        bop.load_scene_gt(p)
    p = tmp_path / "test_targets_bop19.json"
    target = {"scene_id": 1, "im_id": 0, "obj_id": 4, "inst_count": 1}
    p.write_text(json.dumps([target, {**target, "obj_id": 6}, target]))
    with pytest.raises(BopFormatError, match=r"test_targets_bop19.json: target 2: scene 1, image 0, object 4 "
                                             r"is already target 0"):
        bop.load_test_targets(p)


@pytest.mark.parametrize("key, value", [("symmetries_discrete", None), ("symmetries_continuous", 5),
                                        ("symmetries_continuous", {"axis": [0, 0, 1], "offset": [0, 0, 0]})])
def test_models_info_symmetries_that_are_not_lists_are_named(tmp_path, key, value):
    """null or a number raised a bare TypeError; one symmetry without its list was read as its keys."""
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0, key: value}}))
    with pytest.raises(BopFormatError, match=rf"models_info.json: object 1: '{key}' must be a list of symmetries"):
        bop.load_models_info(tmp_path / "models_info.json")
