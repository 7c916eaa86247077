"""Training labels (symnet.labels): code maps from face vertices only, masks, the PNG cache
(resumable, sharded, parallel == serial) and the symmetry property that SymCode exists for."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import roma  # noqa: F401  (before any GL context)

from symnet import bop, geometry
from symnet import labels as lbl

W, H = 160, 120


@pytest.fixture(scope="module")
def synth_ds(tmp_path_factory) -> Path:
    from symnet.encoding import encode_dataset
    from symnet.synth import make_dataset

    root = tmp_path_factory.mktemp("labels") / "synth"
    make_dataset(root, n_train=4, n_test=0, seed=0, width=W, height=H)
    encode_dataset(root, bits=8, scheme="symcode", min_vertices=4096, verbose=False)
    return root


@pytest.fixture(scope="module")
def renderer():
    from symnet.render import Renderer

    return Renderer(W, H)


def _image(root: Path, im_index: int = 0):
    (scene_id, im_id) = lbl.list_images(root, "train_pbr")[im_index]
    d = root / "train_pbr" / f"{scene_id:06d}"
    gt = bop.load_scene_gt(d / "scene_gt.json")[im_id]
    K = bop.load_scene_camera(d / "scene_camera.json")[im_id]["cam_K"]
    return scene_id, im_id, [(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gt], K


def _tree_bytes(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_code_map_takes_face_vertex_codes(synth_ds, renderer):
    """label_mode='vertex': every code of a map is the code of one vertex of the covering face
    (never interpolated): the one with the largest barycentric weight at the pixel's surface
    point."""
    tables = lbl.load_code_tables(synth_ds / "symcode")
    _, _, instances, K = _image(synth_ds)
    labels = lbl.render_labels(renderer, tables, instances, K, W, H, label_mode="vertex")
    assert len(labels) == len(instances)
    for (obj_id, R, t), lab in zip(instances, labels):
        table = tables[obj_id]
        assert lab.code_map.dtype == np.int64 and lab.code_map.shape == (H, W)
        codes = lab.code_map[lab.amodal_mask]
        assert np.all(codes >= 0) and np.all(lab.code_map[~lab.amodal_mask] == -1)
        assert np.isin(codes, table.codes).all()
        # an independent look at the same pixels: face id and surface point of the instance alone
        key = lbl._mesh_key(renderer, table)
        r = renderer.render([(key, R, t)], K, modes=("tri", "xyz"))
        cov = r.tri_id >= 0
        np.testing.assert_array_equal(cov, lab.amodal_mask)
        face_v = table.faces[r.tri_id[cov]]  # (P, 3) vertex ids
        face_codes = table.codes[face_v].astype(np.int64)
        assert np.all((face_codes == lab.code_map[cov][:, None]).any(axis=1))
        # barycentric weights recomputed from the surface point (least squares in the face plane)
        tri = table.vertices[face_v].astype(np.float64)  # (P, 3 corners, 3)
        E = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], axis=2)  # (P, 3, 2)
        rhs = r.xyz[cov].astype(np.float64) - tri[:, 0]
        uv = np.linalg.solve(np.einsum("pki,pkj->pij", E, E), np.einsum("pki,pk->pi", E, rhs)[..., None])[..., 0]
        w = np.column_stack([1 - uv.sum(1), uv])
        top = np.sort(w, axis=1)
        clear = top[:, 2] - top[:, 1] > 0.02  # not a near-tie between two corners
        expect = face_codes[np.arange(len(w)), np.argmax(w, axis=1)]
        assert clear.sum() > 0.8 * len(w)
        assert np.mean(expect[clear] == lab.code_map[cov][clear]) > 0.995


def test_canonical_code_map_is_codes_of_surface_points(synth_ds, renderer):
    """label_mode='canonical' (default): each covered pixel takes codes_of_points of its surface
    point; the original mesh it renders covers the same pixels as the densified one (same
    surface), and every code is a code of the table."""
    from symnet.encoding import codes_of_points

    tables = lbl.load_code_tables(synth_ds / "symcode")
    for k in range(2):
        _, _, instances, K = _image(synth_ds, k)
        labels = lbl.render_labels(renderer, tables, instances, K, W, H)
        for (obj_id, R, t), lab in zip(instances, labels):
            table = tables[obj_id]
            assert len(table.original_faces) <= len(table.faces)
            codes = lab.code_map[lab.amodal_mask]
            assert np.all(codes >= 0) and np.all(lab.code_map[~lab.amodal_mask] == -1)
            assert np.isin(codes, table.codes).all()
            r = renderer.render([(lbl._mesh_key(renderer, table), R, t)], K, modes=("xyz", "depth"))
            cov = r.depth_mm > 0
            if cov.sum() < 20:
                continue
            assert (cov ^ lab.amodal_mask).sum() <= max(3, 0.01 * cov.sum())
            both = cov & lab.amodal_mask
            assert np.mean(codes_of_points(table, r.xyz[both]) == lab.code_map[both]) > 0.97
    with pytest.raises(ValueError, match="label_mode"):
        lbl.render_labels(renderer, tables, instances, K, W, H, label_mode="nearest")


def test_canonical_mode_needs_new_tables(synth_ds, renderer, tmp_path):
    """A code table written before the group fields existed loads, but canonical labels ask to
    re-run `symnet encode`; the vertex mode still works with it."""
    from symnet.encoding import _GROUP_FIELDS

    code_dir = tmp_path / "old"
    code_dir.mkdir()
    for p in sorted((synth_ds / "symcode").glob("obj_*.npz")):
        z = {k: v for k, v in np.load(p, allow_pickle=False).items() if k not in _GROUP_FIELDS}
        np.savez(code_dir / p.name, **z)
    tables = lbl.load_code_tables(code_dir)
    _, _, instances, K = _image(synth_ds)
    with pytest.raises(ValueError, match="re-run `symnet encode`"):
        lbl.render_labels(renderer, tables, instances, K, W, H)
    assert lbl.render_labels(renderer, tables, instances, K, W, H, label_mode="vertex")[0].amodal_mask.any()


def test_masks_nest_and_agree_with_dataset(synth_ds, renderer):
    tables = lbl.load_code_tables(synth_ds / "symcode")
    for k in range(2):
        scene_id, im_id, instances, K = _image(synth_ds, k)
        labels = lbl.render_labels(renderer, tables, instances, K, W, H)
        ds = bop.BopDataset(synth_ds)
        for gt_id, lab in enumerate(labels):
            assert not np.any(lab.visib_mask & ~lab.amodal_mask)  # amodal contains visible
            mv = bop.load_mask(ds.mask_visib_path("train_pbr", scene_id, im_id, gt_id))
            ma = bop.load_mask(ds.mask_path("train_pbr", scene_id, im_id, gt_id))
            for ours, theirs in ((lab.amodal_mask, ma), (lab.visib_mask, mv)):
                union = (ours | theirs).sum()
                if union:
                    assert (ours & theirs).sum() / union > 0.95


def test_crop_labels_match_full_resolution(synth_ds, renderer):
    """Rendering "directly for a crop" (crop intrinsics) agrees with cropping the full map."""
    from symnet.geometry import nearest_crop

    tables = lbl.load_code_tables(synth_ds / "symcode")
    _, _, instances, K = _image(synth_ds)
    full = lbl.render_labels(renderer, tables, instances, K, W, H)
    big = [k for k, lab in enumerate(full) if lab.amodal_mask.sum() > 200]
    assert big
    gi = big[0]
    ys, xs = np.nonzero(full[gi].amodal_mask)
    cx, cy = xs.mean(), ys.mean()
    S = 32
    # boxes whose crop pixels sample image pixel centres exactly: 1:1 and 2:1
    for side, center in ((S, np.array([np.round(cx) + 15.5, np.round(cy) + 15.5])),
                         (2 * S, np.array([np.round(cx), np.round(cy)]))):
        Kc = geometry.crop_camera(K, center, side, S)
        crop = lbl.render_labels(renderer, tables, instances, Kc, S, S, targets=[gi])[0]
        ref = nearest_crop(full[gi].code_map, center, side, S, -1)
        assert (ref >= 0).sum() > 50
        assert np.mean(ref == crop.code_map) > 0.99
        ref_vis = nearest_crop(full[gi].visib_mask, center, side, S, False)
        assert np.mean(ref_vis == crop.visib_mask) > 0.99


def test_cache_contents_and_reader(synth_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    out = lbl.cache_labels(root, "train_pbr", progress=False)
    assert out == root / "labels_symcode" / "train_pbr"
    info = lbl.read_labels_info(out)
    assert info["bits"] == 8 and info["scheme"] == "symcode" and info["label_mode"] == "canonical"
    tables = lbl.load_code_tables(root / "symcode")
    from symnet.render import Renderer

    r = Renderer(W, H)
    scene_id, im_id, instances, K = _image(root)
    full = lbl.render_labels(r, tables, instances, K, W, H)
    marker = lbl.read_marker(out, scene_id, im_id)
    assert marker["fingerprint"] == lbl.tables_fingerprint(tables)
    for rec in marker["instances"]:
        code, mask = lbl.read_cached_instance(out, scene_id, im_id, rec["gt_id"], 8)
        x0, y0, w, h = rec["window"]
        lab = full[rec["gt_id"]]
        # the cache's window may differ from render_labels' own (it also holds the dataset
        # mask): the same pixel centres, rasterised in another viewport
        assert np.mean(code == lab.code_map[y0:y0 + h, x0:x0 + w]) > 0.995
        # the window holds the whole silhouette
        assert abs(int(lab.amodal_mask.sum()) - int(((mask & lbl.MASK_BIT_CODE) > 0).sum())) <= 3
        assert rec["mask_source"] == "dataset"  # synth writes mask/ and mask_visib/
        mv = bop.load_mask(bop.BopDataset(root).mask_visib_path("train_pbr", scene_id, im_id, rec["gt_id"]))
        np.testing.assert_array_equal((mask & lbl.MASK_BIT_VISIB) > 0, mv[y0:y0 + h, x0:x0 + w])
        assert rec["px_visib"] == mv.sum()


def test_cache_resumes_after_a_kill(synth_ds, tmp_path, monkeypatch):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    out = lbl.cache_labels(root, "train_pbr", progress=False)
    reference = _tree_bytes(out)
    shutil.rmtree(root / "labels_symcode")

    # a run that dies while writing the second image's marker: image 1 complete, image 2's
    # instance PNGs written but no marker
    real_save = bop.save_json
    markers = []

    def dying_save(path, obj):
        if Path(path).name != "labels_info.json":
            markers.append(path)
            if len(markers) == 2:
                raise KeyboardInterrupt("killed")
        real_save(path, obj)

    monkeypatch.setattr(lbl.bop, "save_json", dying_save)
    with pytest.raises(KeyboardInterrupt):
        lbl.cache_labels(root, "train_pbr", progress=False)
    monkeypatch.setattr(lbl.bop, "save_json", real_save)
    partial = _tree_bytes(out)
    assert sum(k.endswith(".json") for k in partial) == 2  # labels_info + one marker
    assert not any(k.endswith(".tmp") for k in partial)
    lbl.cache_labels(root, "train_pbr", progress=False)
    assert _tree_bytes(out) == reference
    # a complete cache is skipped: nothing is rewritten
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    lbl.cache_labels(root, "train_pbr", progress=False)
    assert mtimes == {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}


def test_shards_partition_the_images(synth_ds, tmp_path):
    images = [(s, i) for s in range(3) for i in range(7)]
    for n in (1, 2, 3, 5):
        parts = [lbl.shard_images(images, (k, n)) for k in range(n)]
        flat = [x for p in parts for x in p]
        assert sorted(flat) == images and len(flat) == len(set(flat))
    with pytest.raises(ValueError, match="shard"):
        lbl.shard_images(images, (2, 2))

    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    out = lbl.cache_labels(root, "train_pbr", progress=False)
    reference = _tree_bytes(out)
    shutil.rmtree(root / "labels_symcode")
    lbl.cache_labels(root, "train_pbr", shard=(0, 2), progress=False)
    first = _tree_bytes(out)
    n_markers = sum(k.endswith(".json") for k in first) - 1
    assert n_markers == len(lbl.shard_images(lbl.list_images(root, "train_pbr"), (0, 2)))
    lbl.cache_labels(root, "train_pbr", shard=(1, 2), progress=False)
    assert _tree_bytes(out) == reference


def test_parallel_workers_equal_serial(synth_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    out = lbl.cache_labels(root, "train_pbr", workers=1, progress=False)
    serial = _tree_bytes(out)
    shutil.rmtree(root / "labels_symcode")
    lbl.cache_labels(root, "train_pbr", workers=2, progress=False)
    assert _tree_bytes(out) == serial


def test_codes_wider_than_16_bits_round_trip(synth_ds, tmp_path):
    """d > 16: the high bits go to a second PNG and come back exactly."""
    from symnet.encoding import load_code_table

    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    code_dir = root / "wide"
    code_dir.mkdir()
    for p in sorted((root / "symcode").glob("obj_*.npz")):
        z = dict(np.load(p, allow_pickle=False))
        # spread the codes over 18 bits, deterministically, keeping equal codes equal
        z["codes"] = (z["codes"].astype(np.uint32) * np.uint32(997)) % np.uint32(1 << 18)
        z["bits"] = np.array(18)
        np.savez(code_dir / p.name, **z)
    assert load_code_table(next(code_dir.glob("*.npz"))).bits == 18
    out = lbl.cache_labels(root, "train_pbr", code_dir=code_dir, progress=False)
    tables = lbl.load_code_tables(code_dir)
    from symnet.render import Renderer

    scene_id, im_id, instances, K = _image(root)
    full = lbl.render_labels(Renderer(W, H), tables, instances, K, W, H)
    marker = lbl.read_marker(out, scene_id, im_id)
    assert any((out / f"{scene_id:06d}" / f"{im_id:06d}_{r['gt_id']:06d}_codehi.png").is_file()
               for r in marker["instances"])
    for rec in marker["instances"]:
        code, _ = lbl.read_cached_instance(out, scene_id, im_id, rec["gt_id"], 18)
        x0, y0, w, h = rec["window"]
        assert np.mean(code == full[rec["gt_id"]].code_map[y0:y0 + h, x0:x0 + w]) > 0.995
        assert code.max() >= 1 << 16


def test_missing_code_tables_say_run_encode(tmp_path, synth_ds):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root, ignore=shutil.ignore_patterns("symcode"))
    with pytest.raises(FileNotFoundError, match="symnet encode"):
        lbl.cache_labels(root, "train_pbr", progress=False)
    with pytest.raises(FileNotFoundError, match="symnet encode .*--scheme zebrapose"):
        lbl.cache_labels(root, "train_pbr", scheme="zebrapose", progress=False)


# --------------------------------------------------------------------------------------
# The reason SymCode exists: labels at symmetric poses agree (T-LESS models)


@pytest.fixture(scope="module")
def tless_tables(tless_models_dir, tmp_path_factory):
    """SymCode and ZebraPose tables (16 bits) of a continuous (obj 1) and a discrete (obj 5)
    T-LESS object."""
    from symnet.encoding import encode_dataset

    out = {}
    base = tmp_path_factory.mktemp("tless_codes")
    for scheme in ("symcode", "zebrapose"):
        d = base / scheme
        encode_dataset(tless_models_dir.parent, obj_ids=[1, 5], bits=16, scheme=scheme, out_dir=d, verbose=False)
        out[scheme] = lbl.load_code_tables(d, scheme=scheme)
    return out


def _agreement(tables, models, obj_id, first_bits, renderer, rng, n=4) -> tuple[float, float]:
    """Fraction of pixels covered at both poses whose first ``first_bits`` bits agree: over all
    such pixels, and over those where the two renders see symmetric images of one surface point
    (|S q - p| < 0.5% of the diameter: where the mesh really has the symmetry)."""
    table, model = tables[obj_id], models[obj_id]
    key = lbl._mesh_key(renderer, table)
    K = np.array([[900.0, 0, 159.5], [0, 900.0, 119.5], [0, 0, 1]])
    if model.symmetry_type == "continuous":
        SR, St = model.sym_transforms(0.05)
        pick = lambda: int(rng.integers(len(SR) // 8, len(SR) - len(SR) // 8))  # noqa: E731  (not ~identity)
    else:
        SR, St = model.sym_transforms()
        pick = lambda: int(rng.integers(1, len(SR)))  # noqa: E731
    shift = int(table.bits) - first_bits
    counts = np.zeros(4)
    for _ in range(n):
        R = geometry.random_rotation(rng)
        t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 500.0])
        k = pick()
        a = lbl.render_labels(renderer, tables, [(obj_id, R, t)], K, 320, 240, visib=False)[0].code_map
        b = lbl.render_labels(renderer, tables, [(obj_id, R @ SR[k], R @ St[k] + t)], K, 320, 240,
                              visib=False)[0].code_map
        xa = renderer.render([(key, R, t)], K, width=320, height=240, modes=("xyz",)).xyz
        xb = renderer.render([(key, R @ SR[k], R @ St[k] + t)], K, width=320, height=240, modes=("xyz",)).xyz
        both = (a >= 0) & (b >= 0)
        same = both & (np.linalg.norm(xb @ SR[k].T + St[k] - xa, axis=-1) < 0.005 * model.diameter)
        eq = (a >> shift) == (b >> shift)
        counts += [np.sum(eq & both), both.sum(), np.sum(eq & same), same.sum()]
    assert counts[1] > 1000 and counts[3] > 0.5 * counts[1]
    return counts[0] / counts[1], counts[2] / counts[3]


@pytest.mark.parametrize("obj_id,first_bits", [(5, 8), (1, 4)])
def test_code_maps_at_symmetric_poses_agree_for_symcode_not_zebrapose(tless_tables, tless_models_dir, obj_id,
                                                                       first_bits):
    """Issue 3's label property on T-LESS obj 5 (discrete, first 8 bits) and obj 1 (continuous,
    first 4 bits), canonical labels (the default), 16-bit tables: >= 98% of the pixels covered
    at both poses where the mesh has the symmetry agree; ZebraPose fails. Measured: see the
    printed figures (SymCode 1.000 / 1.000 on the symmetric surface; with label_mode='vertex'
    0.96 / 0.99, the triangulation not being exactly symmetric)."""
    from symnet.render import Renderer

    models = bop.load_object_models(tless_models_dir, [obj_id])
    r = Renderer(320, 240)
    sym_all, sym_same = _agreement(tless_tables["symcode"], models, obj_id, first_bits, r, np.random.default_rng(0))
    zeb_all, zeb_same = _agreement(tless_tables["zebrapose"], models, obj_id, first_bits, r, np.random.default_rng(0))
    print(f"obj {obj_id}, first {first_bits} bits agree at symmetric poses: SymCode {sym_all:.4f} "
          f"(same surface {sym_same:.4f}), ZebraPose {zeb_all:.4f} (same surface {zeb_same:.4f})")
    assert sym_same >= 0.98 and sym_all >= 0.9
    assert zeb_all < 0.5 and zeb_same < 0.5  # one-to-one codes differ between poses that look alike
    assert sym_same - zeb_same > 0.5


def test_cache_is_redone_for_other_tables_or_label_mode(synth_ds, tmp_path):
    """The fingerprint in every done marker tells caches apart: a cache made with other code
    tables or another label mode is redone, never mixed in -- byte for byte what a fresh run
    writes -- and going back restores the first cache exactly."""
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    tables = lbl.load_code_tables(root / "symcode")
    fp = lbl.tables_fingerprint(tables)
    assert fp == lbl.tables_fingerprint(lbl.load_code_tables(root / "symcode"))
    assert lbl.tables_fingerprint(tables, "vertex") != fp
    first = min(tables)  # one object's codes changed (last bit flipped): another cache
    other = {**tables, first: dataclasses.replace(tables[first], codes=tables[first].codes ^ np.uint32(1))}
    assert lbl.tables_fingerprint(other) != fp

    out = lbl.cache_labels(root, "train_pbr", progress=False)
    canonical = _tree_bytes(out)
    lbl.cache_labels(root, "train_pbr", label_mode="vertex", progress=False)
    vertex = _tree_bytes(out)
    markers = [k for k in vertex if k.endswith(".json") and k != "labels_info.json"]
    assert len(markers) == len(lbl.list_images(root, "train_pbr"))
    fp_vertex = lbl.tables_fingerprint(tables, "vertex")
    assert all(lbl.read_marker(out, *map(int, Path(k).with_suffix("").parts))["fingerprint"] == fp_vertex
               for k in markers)
    assert vertex != canonical and any(vertex[k] != canonical[k] for k in vertex if k.endswith("_code.png"))
    assert lbl.read_labels_info(out)["label_mode"] == "vertex"
    fresh = tmp_path / "fresh"
    shutil.copytree(synth_ds, fresh)
    fresh_vertex = _tree_bytes(lbl.cache_labels(fresh, "train_pbr", label_mode="vertex", progress=False))
    del fresh_vertex["labels_info.json"], vertex["labels_info.json"]  # names its own code folder
    assert fresh_vertex == vertex
    lbl.cache_labels(root, "train_pbr", progress=False)
    assert _tree_bytes(out) == canonical
