"""Synthetic BOP datasets: exact symmetry annotations of the built-in objects, every BOP file
present and consistent (masks vs gt_info vs depth vs poses), byte determinism, --models, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import roma  # noqa: F401  (before any GL context)
import trimesh
from scipy.spatial import cKDTree

from symnet import bop, synth
from symnet.cli import main
from symnet.geometry import rotation_about_axis
from symnet.render import Renderer

W, H = 160, 120


def _tree_hash(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return synth.make_dataset(tmp_path_factory.mktemp("synth") / "ds", n_train=4, n_test=4, seed=3,
                              width=W, height=H)


def _rot(axis: str, deg: float) -> np.ndarray:
    return rotation_about_axis(np.deg2rad(deg), {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis])[0]


def _mismatch(v: np.ndarray, R: np.ndarray, tree: cKDTree) -> float:
    """Largest distance (mm) from a rotated vertex to the nearest original vertex."""
    return float(tree.query(v @ R.T)[0].max())


def test_builtin_objects_have_exactly_their_annotated_symmetries():
    objs = synth.builtin_objects()
    assert sorted(objs) == [1, 2, 3, 4, 5]
    cube_group = [_rot(a, d) for a in "xyz" for d in (90, 180, 270)]
    for obj_id, (v, f, sym) in objs.items():
        mesh = trimesh.Trimesh(v, f)
        assert mesh.is_watertight and mesh.volume > 0, f"object {obj_id}: not a closed outward-wound solid"
        size = np.ptp(v, axis=0)
        assert 40 <= np.linalg.norm(size) and size.max() <= 120 and 1000 <= len(v) <= 10000
        tree = cKDTree(v)
        info = {"diameter": 1.0, **sym}
        Rs, ts = bop.symmetry_transformations(info, max_sym_disc_step=np.deg2rad(3.75) / 2 + 1e-9)
        for R, t in zip(Rs, ts):
            assert np.allclose(t, 0) and _mismatch(v, R, tree) < 1e-3, f"object {obj_id}: annotated symmetry is not one"
        # rotations that are not in the annotation move the surface by millimetres
        others = cube_group + [_rot("z", 30), _rot("z", 45), _rot("x", 180) @ _rot("z", 60)]
        for R in others:
            if any(np.allclose(R, Rk, atol=1e-6) for Rk in Rs):
                continue
            if obj_id == 1 and np.allclose(R[2], [0, 0, 1]):
                continue  # a turn about z of the continuous object is a symmetry (off the 96-grid)
            assert _mismatch(v, R, tree) > 2.0, f"object {obj_id}: unannotated symmetry"
    assert bop.symmetry_type(objs[1][2]) == "continuous"
    assert len(objs[2][2]["symmetries_discrete"]) == 1 and len(objs[3][2]["symmetries_discrete"]) == 5
    assert not objs[4][2] and not objs[5][2]


def test_models_folder(ds):
    info = bop.load_models_info(ds / "models" / "models_info.json")
    models = bop.load_object_models(ds / "models")
    assert sorted(info) == [1, 2, 3, 4, 5]
    for obj_id, m in models.items():
        v = m.vertices.astype(np.float64)
        d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max() if len(v) < 3000 else None
        if d is not None:
            assert info[obj_id]["diameter"] == pytest.approx(d, abs=1e-6)
        assert info[obj_id]["min_x"] == pytest.approx(v[:, 0].min(), abs=1e-6)
        assert info[obj_id]["size_z"] == pytest.approx(np.ptp(v[:, 2]), abs=1e-6)
    assert [models[i].symmetry_type for i in range(1, 6)] == ["continuous", "discrete", "discrete", "none", "none"]
    from symnet.symmetry import validate_parts

    parts = validate_parts(json.loads((ds / "parts.json").read_text()))
    lo, hi = (np.array(parts[4]["regions"][0]["box"][k]) for k in ("min", "max"))
    v4 = models[4].vertices
    assert np.all((v4 >= lo) & (v4 <= hi), axis=1).sum() > 10  # the knob region holds vertices


def test_scenes_are_complete_and_consistent(ds):
    dset = bop.BopDataset(ds)
    assert set(dset.splits()) == {"train_pbr", "test"}
    models = bop.load_object_models(ds / "models")
    r = Renderer(W, H)
    for i, m in models.items():
        r.add_model(i, m.vertices, m.faces)
    cam = json.loads((ds / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (W, H)
    n_inst = []
    for split in ("train_pbr", "test"):
        for scene_id in dset.scene_ids(split):
            cams, gts, infos = (dset.scene_camera(split, scene_id), dset.scene_gt(split, scene_id),
                                dset.scene_gt_info(split, scene_id))
            assert sorted(cams) == sorted(gts) == sorted(infos) == list(range(4))
            raw_info = json.loads((dset.scene_dir(split, scene_id) / "scene_gt_info.json").read_text())
            for im_id, gt in gts.items():
                K, scale = cams[im_id]["cam_K"], cams[im_id]["depth_scale"]
                assert scale == 0.1 and 3 <= len(gt) <= 8
                n_inst.append(len(gt))
                assert dset.rgb_path(split, scene_id, im_id).suffix == ".png"
                rgb = bop.load_image(dset.rgb_path(split, scene_id, im_id))
                depth = bop.load_depth(dset.depth_path(split, scene_id, im_id), scale)
                assert rgb.shape == (H, W, 3) and depth.shape == (H, W)
                inst = [(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gt]
                for g in gt:
                    assert np.allclose(g["cam_R_m2c"] @ g["cam_R_m2c"].T, np.eye(3), atol=1e-6)
                    assert 500 <= g["cam_t_m2c"][2] <= 900
                ren = r.render(inst, K, modes=("depth", "mask"))
                # depth image = rendered GT scene depth, quantised to 0.1 mm
                np.testing.assert_allclose(depth, ren.depth_mm, atol=0.051)
                union = np.zeros((H, W), bool)
                for gt_id, inf in enumerate(infos[im_id]):
                    raw = raw_info[str(im_id)][gt_id]
                    assert set(raw) == set(bop.GT_INFO_KEYS)
                    assert all(isinstance(raw[k], int) for k in bop.GT_INFO_KEYS if k.startswith("px_"))
                    assert all(isinstance(x, int) for k in ("bbox_obj", "bbox_visib") for x in raw[k])
                    amodal = bop.load_mask(dset.mask_path(split, scene_id, im_id, gt_id))
                    visib = bop.load_mask(dset.mask_visib_path(split, scene_id, im_id, gt_id))
                    union |= amodal
                    np.testing.assert_array_equal(amodal, ren.amodal_masks[gt_id])
                    assert not np.any(visib & ~amodal)
                    # toolkit visibility: exact visible pixels plus those within 15 mm behind
                    assert not np.any(ren.visib_masks[gt_id] & ~visib)
                    assert inf["px_count_visib"] == visib.sum()
                    assert inf["px_count_valid"] == np.count_nonzero(depth[amodal] > 0)
                    assert inf["px_count_all"] >= amodal.sum()
                    assert inf["visib_fract"] == pytest.approx(inf["px_count_visib"] / max(inf["px_count_all"], 1))
                    ys, xs = np.nonzero(visib)
                    exp = [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()] if len(xs) else [-1] * 4
                    assert inf["bbox_visib"] == exp
                    ys, xs = np.nonzero(amodal)
                    border = amodal[0].any() or amodal[-1].any() or amodal[:, 0].any() or amodal[:, -1].any()
                    if len(xs) and not border:
                        assert inf["px_count_all"] == amodal.sum()
                        assert inf["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                assert np.array_equal(union, depth > 0)
    assert max(n_inst) > min(n_inst)


def test_truncated_silhouette_counts_match_a_large_render(ds):
    """px_count_all / bbox_obj of truncated instances = the toolkit's 3x-size render."""
    dset = bop.BopDataset(ds)
    models = bop.load_object_models(ds / "models")
    r = Renderer(3 * W, 3 * H)
    for i, m in models.items():
        r.add_model(i, m.vertices, m.faces)
    checked = 0
    for split in ("train_pbr", "test"):
        scene = dset.scene_ids(split)[0]
        cams, gts, infos = (dset.scene_camera(split, scene), dset.scene_gt(split, scene),
                            dset.scene_gt_info(split, scene))
        for im_id, gt in gts.items():
            for gt_id, g in enumerate(gt):
                inf = infos[im_id][gt_id]
                amodal = bop.load_mask(dset.mask_path(split, scene, im_id, gt_id))
                if inf["px_count_all"] == amodal.sum():
                    continue
                K = cams[im_id]["cam_K"].copy()
                K[0, 2] += W
                K[1, 2] += H
                big = r.render([(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"])], K, modes=("mask",)).amodal_masks[0]
                ys, xs = np.nonzero(big)
                assert inf["px_count_all"] == len(xs)
                assert inf["bbox_obj"] == [xs.min() - W, ys.min() - H, xs.max() - xs.min(), ys.max() - ys.min()]
                checked += 1
    assert checked > 0, "no truncated instance in the tiny dataset"


def test_targets(ds):
    dset = bop.BopDataset(ds)
    targets = bop.load_test_targets(ds / "test_targets_bop19.json")
    expected = []
    for scene_id in dset.scene_ids("test"):
        gts, infos = dset.scene_gt("test", scene_id), dset.scene_gt_info("test", scene_id)
        for im_id in sorted(gts):
            counts: dict[int, int] = {}
            for g, inf in zip(gts[im_id], infos[im_id]):
                if inf["visib_fract"] >= 0.1:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
            expected += [(scene_id, im_id, o, c) for o, c in sorted(counts.items())]
    got = [(t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"]) for t in targets]
    assert got == expected and len(got) > 0


def test_scenes_numbered_as_in_bop(tmp_path):
    """test scenes from 1 (BOP test splits; the toolkit hard-codes e.g. T-LESS's test scene ids
    1-20), train_pbr scenes from 0; 25 images per scene, the image index restarting at 0 in
    each scene; the test targets name the test scenes."""
    out = synth.make_dataset(tmp_path / "n", obj_ids=[2, 5], n_train=26, n_test=27, seed=0, width=48, height=36)
    dset = bop.BopDataset(out)
    assert dset.scene_ids("train_pbr") == [0, 1] and dset.scene_ids("test") == [1, 2]
    assert sorted(p.name for p in (out / "test").iterdir()) == ["000001", "000002"]
    assert sorted(dset.scene_gt("test", 1)) == list(range(25)) and sorted(dset.scene_gt("test", 2)) == [0, 1]
    assert sorted(dset.scene_gt("train_pbr", 1)) == [0]
    targets = bop.load_test_targets(out / "test_targets_bop19.json")
    assert {t["scene_id"] for t in targets} == {1, 2}
    # the numbering does not change the images: test image k is drawn from the same seed as before
    small = synth.make_dataset(tmp_path / "s", obj_ids=[2, 5], n_train=0, n_test=2, seed=0, width=48, height=36)
    for im_id in range(2):
        assert (small / "test" / "000001" / "rgb" / f"{im_id:06d}.png").read_bytes() == \
            (out / "test" / "000001" / "rgb" / f"{im_id:06d}.png").read_bytes()


def test_same_seed_same_bytes(tmp_path):
    kw = dict(n_train=2, n_test=1, width=96, height=72, obj_ids=[2, 3])
    a = synth.make_dataset(tmp_path / "a", seed=5, **kw)
    b = synth.make_dataset(tmp_path / "b", seed=5, **kw)
    c = synth.make_dataset(tmp_path / "c", seed=6, **kw)
    ha, hb, hc = _tree_hash(a), _tree_hash(b), _tree_hash(c)
    assert ha == hb and len(ha) > 10
    assert ha != hc and ha["models/models_info.json"] == hc["models/models_info.json"]


def test_workers_write_the_same_bytes(tmp_path):
    """Scenes written by spawned processes are the single process's, file for file (two train
    scenes and one test scene spread over two workers)."""
    kw = dict(n_train=27, n_test=2, width=48, height=36, obj_ids=[1, 4], seed=2)
    one = synth.make_dataset(tmp_path / "one", **kw)
    two = synth.make_dataset(tmp_path / "two", workers=2, **kw)
    h1, h2 = _tree_hash(one), _tree_hash(two)
    assert h1 == h2 and "train_pbr/000001/rgb/000001.png" in h1 and "test/000001/scene_gt.json" in h1
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        synth.make_dataset(tmp_path / "bad", workers=0, **kw)


def test_negative_seed_refused_before_anything_is_written(tmp_path):
    # it failed inside numpy ("expected non-negative integer") after the models, parts and camera were
    # written, and the half-made folder then refused the next run
    with pytest.raises(ValueError, match="seed must be >= 0, got -1"):
        synth.make_dataset(tmp_path / "neg", n_train=1, n_test=1, width=48, height=36, seed=-1)
    assert not (tmp_path / "neg").exists()


def test_no_jobs_no_renderer(tmp_path, monkeypatch):
    """A split without images builds no renderer (no GL context) and writes nothing."""
    def no_writer(*args):
        raise AssertionError("a SceneWriter was built for an empty job list")

    monkeypatch.setattr(synth, "SceneWriter", no_writer)
    assert synth.write_scenes([], (str(tmp_path), [1], 48, 36, 0), workers=1) == []
    assert synth.write_scenes([], (str(tmp_path), [1], 48, 36, 0), workers=2) == []
    assert synth.scene_jobs("test", 1, 0) == [] and list(tmp_path.iterdir()) == []


def test_bop_models_folder(tless_models_dir, tmp_path):
    out = synth.make_dataset(tmp_path / "tl", models_dir=tless_models_dir, obj_ids=[1, 5], n_train=2,
                             n_test=2, seed=0, width=W, height=H)
    src = bop.load_models_info(tless_models_dir / "models_info.json")
    got = bop.load_models_info(out / "models" / "models_info.json")
    assert got == {1: src[1], 5: src[5]}
    assert (out / "models" / "obj_000001.ply").read_bytes() == (tless_models_dir / "obj_000001.ply").read_bytes()
    ids = {g["obj_id"] for gts in bop.load_scene_gt(out / "test" / "000001" / "scene_gt.json").values() for g in gts}
    assert ids <= {1, 5}
    assert not (out / "parts.json").exists()
    with pytest.raises(ValueError, match="unknown obj_id 99"):
        synth.make_dataset(tmp_path / "bad", models_dir=tless_models_dir, obj_ids=[1, 99], n_train=1, n_test=0)
    assert not (tmp_path / "bad" / "models" / "obj_000001.ply").exists()  # nothing copied before the check
    with pytest.raises(ValueError, match=r"tl: already holds models, train_pbr, test, camera.json"):
        synth.make_dataset(out, models_dir=tless_models_dir, obj_ids=[1], n_train=1, n_test=0)


def test_bad_model_of_a_models_folder_refused_before_anything_is_written(tmp_path):
    # a NaN vertex failed on the copy (naming the copy, not the source) after models_info.json,
    # the PLY and camera.json of the new dataset were written
    src = tmp_path / "src"
    synth.write_builtin_models(src, [1, 5])
    text = (src / "obj_000005.ply").read_text().splitlines()
    row = text.index("end_header") + 1
    text[row] = "nan " + text[row].split(" ", 1)[1]
    (src / "obj_000005.ply").write_text("\n".join(text) + "\n")
    with pytest.raises(bop.BopFormatError, match=r"src/obj_000005.ply: 1 vertices have non-finite coordinates"):
        synth.make_dataset(tmp_path / "ds", models_dir=src, obj_ids=[1, 5], n_train=1, n_test=0, width=W, height=H)
    assert not (tmp_path / "ds").exists()


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", str(out), "--objects", "1,5", "--train-images", "1", "--test-images", "1",
               "--width", "96", "--height", "72", "--seed", "1"])
    assert rc == 0 and str(out) in capsys.readouterr().out
    assert sorted(bop.load_models_info(out / "models" / "models_info.json")) == [1, 5]
    assert (out / "test" / "000001" / "rgb" / "000000.png").is_file()
    rc = main(["synth", str(tmp_path / "bad"), "--objects", "9", "--train-images", "1"])
    assert rc == 2 and "unknown built-in object id 9" in capsys.readouterr().err


def test_object_colour_is_a_property_of_the_object_not_of_the_seed():
    from symnet.synth import object_colour

    a, b = object_colour(5), object_colour(5)
    assert np.array_equal(a, b) and a.shape == (3,) and ((0.25 <= a) & (a <= 0.95)).all()
    assert not np.allclose(object_colour(1), object_colour(2))


def test_placed_centres_keep_spheres_apart_and_avoid_what_is_placed():
    K = synth.camera_matrix(640, 480)
    rng = np.random.default_rng(5)
    target = (60.0, np.array([0.0, 0.0, 700.0]))
    radii = rng.uniform(20.0, 50.0, 6)
    ts = synth.place_centres(rng, radii, np.array([320.0, 240.0]), K, 640, 480, placed=[target])
    assert ts.shape == (6, 3)
    spheres = [target, *zip(radii, ts)]
    for i, (ri, ti) in enumerate(spheres):
        for rj, tj in spheres[:i]:
            assert np.linalg.norm(ti - tj) >= ri + rj
    uv = ts @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert np.all(uv >= [-0.05 * 640 - 1e-6, -0.05 * 480 - 1e-6]) and np.all(uv <= [1.05 * 640 + 1e-6, 1.05 * 480 + 1e-6])
    assert np.all((ts[:, 2] >= 500.0) & (ts[:, 2] <= 900.0))
    assert synth.place_centres(rng, np.zeros(0), np.array([320.0, 240.0]), K, 640, 480).shape == (0, 3)
