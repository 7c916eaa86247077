"""Training data (symnet.data): the sample contract, targets that decode back, labels that
match the rendered ones, determinism, filters, augmentation, caches, pre-render, workers."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import roma  # noqa: F401  (before any GL context)
import torch

from symnet import bop, geometry
from symnet import labels as lbl
from symnet.config import Config, replace
from symnet.data import build_train_data, color_augment
from symnet.geometry import nearest_crop

W, H = 160, 120
S_IN, S_OUT, BITS = 64, 32, 8


@pytest.fixture(scope="module")
def synth_ds(tmp_path_factory) -> Path:
    from symnet.encoding import encode_dataset
    from symnet.synth import make_dataset

    root = tmp_path_factory.mktemp("data") / "synth"
    make_dataset(root, n_train=4, n_test=0, seed=0, width=W, height=H)
    encode_dataset(root, bits=BITS, scheme="symcode", min_vertices=4096, verbose=False)
    return root


def _cfg(**data) -> Config:
    d = {"color_aug": False, "occlusion_aug": 0.0, "label_source": "render"}
    d.update(data)
    return replace(Config(), model={"input_size": S_IN, "output_size": S_OUT, "bits": BITS}, data=d)


def test_sample_contract(synth_ds):
    td = build_train_data(synth_ds, _cfg(color_aug=True, occlusion_aug=0.5), progress=False)
    assert td.obj_ids == sorted(td.tables) and set(td.objects) == set(td.obj_ids)
    assert td.code_dir == synth_ds / "symcode" and td.bits == BITS
    ds = td.dataset
    assert len(ds) > 0
    shapes = {"image": ((3, S_IN, S_IN), torch.float32), "obj_index": ((), torch.int64),
              "obj_id": ((), torch.int64), "mask_visib": ((S_OUT, S_OUT), torch.float32),
              "mask_amodal": ((S_OUT, S_OUT), torch.float32), "code_bits": ((BITS, S_OUT, S_OUT), torch.float32),
              "R": ((3, 3), torch.float32), "R_allo": ((3, 3), torch.float32), "t_mm": ((3,), torch.float32),
              "site": ((3,), torch.float32), "box_center": ((2,), torch.float32), "box_size": ((), torch.float32),
              "K": ((3, 3), torch.float32)}
    for i in range(min(len(ds), 6)):
        s = ds[i]
        assert set(s) == set(shapes)
        for k, (shape, dtype) in shapes.items():
            assert tuple(s[k].shape) == shape and s[k].dtype == dtype, k
        assert 0 <= s["image"].min() and s["image"].max() <= 1
        for k in ("mask_visib", "mask_amodal", "code_bits"):
            assert set(torch.unique(s[k]).tolist()) <= {0.0, 1.0}
        assert torch.all(s["code_bits"] * (1 - s["mask_amodal"]) == 0)  # no code outside the silhouette
        assert td.obj_ids[int(s["obj_index"])] == int(s["obj_id"])
        R = s["R"].double()
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
        R_ego = geometry.allo_to_ego(s["R_allo"].double(), s["t_mm"].double())
        assert torch.allclose(R_ego, R, atol=1e-5)


def test_site_target_decodes_to_translation(synth_ds):
    ds = build_train_data(synth_ds, _cfg(), progress=False).dataset
    for i in range(min(len(ds), 5)):
        s = ds[i]
        t = geometry.site_decode(s["site"].double(), s["K"].double(), s["box_center"].double(),
                                 s["box_size"].double())
        assert torch.allclose(t, s["t_mm"].double(), rtol=1e-5, atol=1e-3)


def test_code_bits_match_rendered_labels(synth_ds):
    """The sample's code bits are the bits (docs order: bit k = (c >> (d-1-k)) & 1) of the code
    map rendered for its DZI box, and their coarse bits agree with the full-resolution map."""
    from symnet.render import Renderer

    td = build_train_data(synth_ds, _cfg(), progress=False)
    ds, r = td.dataset, Renderer(W, H)
    checked = 0
    for i in range(min(len(ds), 4)):
        s = ds[i]
        _, _, insts, _ = ds.index.images[int(ds.index.image[i])]
        K, gt_id = ds.index.K[i], int(ds.index.gt_id[i])
        center, side = s["box_center"].double().numpy(), float(s["box_size"])
        Kc = geometry.crop_camera(K, center, side, S_OUT)
        crop = lbl.render_labels(r, td.tables, insts, Kc, S_OUT, S_OUT, targets=[gt_id])[0]
        bits = np.stack([(crop.code_map >> (BITS - 1 - k)) & 1 for k in range(BITS)]) * (crop.code_map >= 0)
        assert np.mean(bits == s["code_bits"].numpy()) > 0.99
        assert np.mean(crop.amodal_mask == (s["mask_amodal"].numpy() > 0)) > 0.99
        full = lbl.render_labels(r, td.tables, insts, K, W, H, targets=[gt_id])[0]
        ref = nearest_crop(full.code_map, center, side, S_OUT, -1)
        both = (ref >= 0) & (crop.code_map >= 0)
        if both.sum() < 20:
            continue
        assert np.mean((ref[both] >> (BITS - 1)) == (crop.code_map[both] >> (BITS - 1))) > 0.9
        checked += 1
    assert checked >= 2


def test_cache_and_render_give_the_same_labels(synth_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    lbl.cache_labels(root, "train_pbr", progress=False)
    cached = build_train_data(root, _cfg(label_source="cache"), progress=False)
    assert cached.label_cache == root / "labels_symcode" / "train_pbr"
    rendered = build_train_data(root, _cfg(label_source="render"), progress=False).dataset
    auto = build_train_data(root, _cfg(label_source="auto"), progress=False)
    assert auto.label_cache == cached.label_cache
    for i in range(min(len(rendered), 4)):
        a, b = cached.dataset[i], rendered[i]
        assert torch.equal(a["image"], b["image"]) and torch.equal(a["box_center"], b["box_center"])
        # the cache samples the nearest image pixel centre, rendering the crop's own pixel
        # centres: fine codes may differ by one image pixel's shift, coarse ones and masks agree
        per_bit = (a["code_bits"] == b["code_bits"]).float().mean(dim=(1, 2))
        print("cache vs render, agreement per bit", [round(float(x), 3) for x in per_bit])
        assert per_bit[0] > 0.95 and per_bit[1] > 0.9
        assert (a["mask_visib"] == b["mask_visib"]).float().mean() > 0.95
        assert (a["mask_amodal"] == b["mask_amodal"]).float().mean() > 0.95


def test_the_three_label_sources_agree_on_the_same_box(synth_ds, tmp_path):
    """Render, cache and pre-rendered crops (from the cache) for the same rows and boxes: image
    crops equal (render, cache) or close (pre-rendered: resampled twice), labels within the
    tolerance of the cache-vs-render test above (nearest image pixel centre vs the crop's own)."""
    from symnet.data import CacheSource, PreRenderedSource, RenderSource

    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    lbl.cache_labels(root, "train_pbr", progress=False)
    render = build_train_data(root, _cfg(label_source="render"), progress=False).dataset
    cache = build_train_data(root, _cfg(label_source="cache"), progress=False).dataset
    pre = build_train_data(root, _cfg(label_source="cache", pre_render=6), progress=False).dataset
    assert isinstance(render.source, RenderSource) and isinstance(cache.source, CacheSource)
    assert isinstance(pre.source, PreRenderedSource)
    for i in range(len(pre)):
        s, row = pre[i], int(pre.sample_rows[i])
        center, side = s["box_center"].numpy().astype(np.float64), float(s["box_size"])  # a DZI box
        R, t = pre.index.R[row], pre.index.t_mm[row]
        img = {k: d.source.image_crop(row, center, side, S_IN) for k, d in
               (("render", render), ("cache", cache), ("pre", pre))}
        assert np.array_equal(img["render"], img["cache"])
        assert np.abs(img["pre"] - img["render"]).mean() < 0.02
        ref = render.source.labels(row, center, side, S_OUT, R, t, False)
        ref_alpha = render.source.visib_alpha(row, center, side, S_IN, None)
        for other in (cache, pre):
            lab = other.source.labels(row, center, side, S_OUT, R, t, False)
            per_bit = (_code_bits(lab.code) == _code_bits(ref.code)).mean(axis=(1, 2))
            alpha = other.source.visib_alpha(row, center, side, S_IN, None)
            assert per_bit[0] > 0.95 and per_bit[1] > 0.9
            assert np.mean(lab.amodal == ref.amodal) > 0.95 and np.mean(lab.visib == ref.visib) > 0.95
            assert np.abs(alpha - ref_alpha).mean() < 0.05


def _code_bits(code: np.ndarray) -> np.ndarray:
    """(BITS, S, S) bits of a code map, 0 where there is no code (as in a sample's code_bits)."""
    return np.stack([(code >> (BITS - 1 - k)) & 1 for k in range(BITS)]) * (code >= 0)


def test_deterministic_for_a_seed_and_fresh_every_epoch(synth_ds):
    cfg = _cfg(color_aug=True, occlusion_aug=0.5)
    a = build_train_data(synth_ds, cfg, progress=False).dataset
    b = build_train_data(synth_ds, cfg, progress=False).dataset
    for i in range(3):
        x, y = a[i], b[i]
        assert all(torch.equal(x[k], y[k]) for k in x)
    n = len(a)
    assert not torch.equal(a[0]["box_center"], a[n]["box_center"])  # index n = sample 0 of epoch 1
    a.set_epoch(1)
    assert torch.equal(a[0]["image"], b[n]["image"])
    other = build_train_data(synth_ds, replace(cfg, train={"seed": 1}), progress=False).dataset
    assert not torch.equal(other[0]["image"], b[0]["image"])


def test_visible_fraction_filter(synth_ds):
    infos = {}
    for p in sorted((synth_ds / "train_pbr").glob("*/scene_gt_info.json")):
        for im_id, lst in bop.load_scene_gt_info(p).items():
            infos[(int(p.parent.name), im_id)] = lst
    fr = np.array([x["visib_fract"] for lst in infos.values() for x in lst])
    for thr in (0.0, 0.5, 0.9):
        idx = build_train_data(synth_ds, _cfg(visib_fract_min=thr), progress=False).dataset.index
        assert np.all(idx.visib_fract >= thr)
        assert len(idx) == int(np.sum((fr >= thr) & (fr > 0)))


def test_missing_code_tables_say_run_encode(synth_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root, ignore=shutil.ignore_patterns("symcode"))
    with pytest.raises(FileNotFoundError, match="symnet encode"):
        build_train_data(root, _cfg(), progress=False)
    with pytest.raises(FileNotFoundError, match="symnet encode .*--scheme zebrapose"):
        build_train_data(root, replace(_cfg(), data={"scheme": "zebrapose"}), progress=False)
    with pytest.raises(FileNotFoundError, match="symnet labels"):
        build_train_data(synth_ds, _cfg(label_source="cache"), progress=False)


def test_fewer_model_bits_take_the_coarse_prefix(synth_ds):
    full = build_train_data(synth_ds, _cfg(), progress=False).dataset
    cfg4 = replace(_cfg(), model={"bits": 4})
    coarse = build_train_data(synth_ds, cfg4, progress=False).dataset
    assert torch.equal(coarse[0]["code_bits"], full[0]["code_bits"][:4])
    with pytest.raises(ValueError, match="bits"):
        build_train_data(synth_ds, replace(_cfg(), model={"bits": 12}), progress=False)


def test_occlusion_only_removes_visible_pixels(synth_ds):
    plain = build_train_data(synth_ds, _cfg(), progress=False).dataset
    occ = build_train_data(synth_ds, _cfg(occlusion_aug=1.0), progress=False).dataset
    removed = 0
    for i in range(min(len(plain), 8)):
        a, b = plain[i], occ[i]
        assert torch.equal(a["box_center"], b["box_center"])  # the same DZI draw
        assert torch.all(b["mask_visib"] <= a["mask_visib"])
        assert torch.equal(a["mask_amodal"], b["mask_amodal"]) and torch.equal(a["code_bits"], b["code_bits"])
        removed += int((a["mask_visib"] - b["mask_visib"]).sum())
        assert not torch.equal(a["image"], b["image"])
    assert removed > 0


def test_background_replacement_keeps_the_object(synth_ds):
    plain = build_train_data(synth_ds, _cfg(), progress=False).dataset
    bg = build_train_data(synth_ds, _cfg(background_aug=True), progress=False).dataset
    a, b = plain[0], bg[0]
    import cv2

    vis_in = cv2.resize(a["mask_visib"].numpy(), (S_IN, S_IN), interpolation=cv2.INTER_NEAREST) > 0
    inner = cv2.erode(vis_in.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    outer = cv2.dilate(vis_in.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    diff = (a["image"] - b["image"]).abs().sum(0).numpy()
    if inner.any():
        assert diff[inner].mean() < 0.05
    assert diff[outer].mean() > 0.05


def test_plain_background_is_one_colour_outside_the_object(synth_ds):
    plain = build_train_data(synth_ds, _cfg(), progress=False).dataset
    flat = build_train_data(synth_ds, _cfg(plain_background_p=1.0), progress=False).dataset
    never = build_train_data(synth_ds, _cfg(plain_background_p=0.0), progress=False).dataset
    for i in range(min(len(plain), 4)):
        a, b = plain[i], flat[i]
        assert torch.equal(a["image"], never[i]["image"])  # p = 0 is no augmentation at all
        assert torch.equal(a["box_center"], b["box_center"]) and torch.equal(a["code_bits"], b["code_bits"])
        alpha = flat.source.visib_alpha(int(flat.sample_rows[i]), b["box_center"].numpy().astype(np.float64),
                                        float(b["box_size"]), S_IN, None)
        inside, outside = alpha > 0.999, alpha < 1e-6
        assert inside.any() and outside.any()
        assert torch.allclose(a["image"][:, torch.from_numpy(inside)], b["image"][:, torch.from_numpy(inside)], atol=1e-3)
        assert np.ptp(b["image"].numpy()[:, outside], axis=1).max() < 1e-6  # one colour
    with pytest.raises(ValueError, match="plain_background_p"):
        build_train_data(synth_ds, _cfg(plain_background_p=1.5), progress=False)


def test_color_augment_is_vectorised_and_bounded():
    rng = np.random.default_rng(0)
    img = rng.random((S_IN, S_IN, 3)).astype(np.float32)
    out = [color_augment(img.copy(), np.random.default_rng(k)) for k in range(8)]
    assert all(o.shape == img.shape and o.dtype == np.float32 and o.min() >= 0 and o.max() <= 1 for o in out)
    assert sum(not np.allclose(o, img) for o in out) >= 6


def test_sym_aware_labels_map_to_the_canonical_equivalent(synth_ds):
    """ZebraPoseSAT: R is a symmetric equivalent of the GT and its allocentric rotation is the
    one closest to identity among the equivalents."""
    td = build_train_data(synth_ds, _cfg(sym_aware_labels=True), progress=False)
    ds = td.dataset
    seen_sym = 0
    for i in range(len(ds)):
        obj = td.objects[int(ds.index.obj_id[i])]
        if obj.symmetry_type == "none":
            continue
        s = ds[i]
        R_gt, t_gt = ds.index.R[i], ds.index.t_mm[i]
        SR, St = obj.sym_transforms(0.01)
        cand_R = R_gt @ SR
        k = int(np.argmin(np.linalg.norm(cand_R - s["R"].double().numpy(), axis=(1, 2))))
        assert np.linalg.norm(cand_R[k] - s["R"].numpy()) < 0.02  # an equivalent (up to the 0.01 rad grid)
        assert np.allclose(s["t_mm"].numpy(), R_gt @ St[k] + t_gt, atol=0.5)
        allo = np.stack([geometry.ego_to_allo_np(Rc, t_gt) for Rc in cand_R])
        best = np.min(np.linalg.norm(allo - np.eye(3), axis=(1, 2)))
        assert np.linalg.norm(s["R_allo"].double().numpy() - np.eye(3)) <= best + 0.02
        seen_sym += 1
        if seen_sym >= 4:
            break
    assert seen_sym > 0


def test_pre_render_keeps_dzi_and_matches_rendered_labels(synth_ds):
    cfg = _cfg(pre_render=10)
    td = build_train_data(synth_ds, cfg, progress=False)
    ds = td.dataset
    assert len(ds) == 10
    fresh = build_train_data(synth_ds, _cfg(), progress=False).dataset
    centers = set()
    for i in range(len(ds)):
        s = ds[i]
        centers.add(tuple(s["box_center"].tolist()))
        row = int(ds.sample_rows[i])
        # the labels resampled from the base crop agree with labels rendered for this very box
        lab = fresh.source.labels(row, s["box_center"].numpy().astype(np.float64), float(s["box_size"]), S_OUT,
                                  ds.index.R[row], ds.index.t_mm[row], False)
        assert np.mean((lab.code >= 0) == (s["mask_amodal"].numpy() > 0)) > 0.9
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["box_center"], build_train_data(synth_ds, cfg, progress=False).dataset[0]["box_center"])


def test_zebrapose_codes_train_the_same_network_inputs(synth_ds, tmp_path):
    from symnet.encoding import encode_dataset

    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    encode_dataset(root, bits=BITS, scheme="zebrapose", min_vertices=4096, verbose=False)
    zp = build_train_data(root, replace(_cfg(), data={"scheme": "zebrapose"}), progress=False)
    sc = build_train_data(root, _cfg(), progress=False)
    a, b = zp.dataset[0], sc.dataset[0]
    assert zp.code_dir == root / "zebrapose"
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    # ZebraPoseSAT: where the mapping moves the pose, the one-to-one code map is re-rendered at
    # the mapped pose (it changes), while the silhouette stays the same
    sat = build_train_data(root, replace(_cfg(sym_aware_labels=True), data={"scheme": "zebrapose"}),
                           progress=False).dataset
    moved = 0
    for i in range(len(sat)):
        if not sat._pose(i)[2]:
            continue
        x, y = sat[i], zp.dataset[i]
        assert (x["mask_amodal"] == y["mask_amodal"]).float().mean() > 0.97
        if x["mask_amodal"].sum() > 30:
            assert (x["code_bits"] != y["code_bits"]).float().mean() > 0.02
            moved += 1
    assert moved > 0


def test_dataloader_with_two_spawn_workers(synth_ds):
    ds = build_train_data(synth_ds, _cfg(occlusion_aug=0.5, color_aug=True), progress=False).dataset
    dl = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, multiprocessing_context="spawn")
    batches = list(dl)
    assert sum(len(b["image"]) for b in batches) == len(ds)
    ref = [ds[i] for i in range(4)]
    for k in ("image", "code_bits", "mask_visib", "site"):
        assert torch.equal(batches[0][k], torch.stack([r[k] for r in ref]))


def test_code_xyz_target_is_the_code_cell_centre():
    from types import SimpleNamespace

    from symnet.data import code_centre_lut, make_sample

    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 40]], np.float32)
    table = SimpleNamespace(vertices=verts, code_values=np.array([3, 7, 9]),
                            code_main_points=np.array([[0, 0, 0], [10, 20, 40], [5, 10, 20]], np.float32))
    values, centres = code_centre_lut(table)
    assert np.allclose(centres, [[-0.125, -0.25, -0.5], [0.125, 0.25, 0.5], [0.0, 0.0, 0.0]])
    code = np.array([[3, 7], [-1, 9]])
    s = make_sample(np.zeros((4, 4, 3), np.float32), code, code >= 0, code >= 0, np.eye(3), np.array([0, 0, 500.0]),
                    np.diag([500.0, 500.0, 1.0]), np.array([2.0, 2.0]), 4.0, 0, 1, 4, 4, (values, centres))
    xyz = s["code_xyz"].numpy()
    assert xyz.shape == (3, 2, 2)
    assert np.allclose(xyz[:, 0, 1], centres[1]) and np.allclose(xyz[:, 1, 1], 0) and np.allclose(xyz[:, 1, 0], 0)
    assert "code_xyz" not in make_sample(np.zeros((4, 4, 3), np.float32), code, code >= 0, code >= 0, np.eye(3),
                                         np.array([0, 0, 500.0]), np.eye(3), np.array([2.0, 2.0]), 4.0, 0, 1, 4, 4)


def test_code_prefix_centres_are_the_mean_main_vertex_of_each_prefix():
    from types import SimpleNamespace

    from symnet.data import code_centre_lut, code_prefix_centres

    rng = np.random.default_rng(4)
    verts = rng.uniform(-30, 50, (200, 3)).astype(np.float32)
    main = (verts * [1.0, 0.0, 1.0]).astype(np.float32)  # a folded surface: main vertices on a half-plane
    codes = rng.integers(0, 2 ** 5, 200).astype(np.uint32)
    codes[codes >> 3 == 2] = 0  # one 2-bit prefix that no vertex has
    values = np.unique(codes)
    code_main = np.stack([main[codes == v].mean(0) for v in values])
    table = SimpleNamespace(vertices=verts, codes=codes, bits=5, main_vertices=main, code_values=values,
                            code_main_points=code_main, obj_id=9)
    full = code_prefix_centres(table, 5)
    assert np.allclose(full[values], code_centre_lut(table)[1], atol=1e-6)
    two = code_prefix_centres(table, 2)
    assert two.shape == (4, 3) and two.dtype == np.float32 and np.array_equal(two[2], np.zeros(3))
    lo, hi = verts.min(0), verts.max(0)
    for p in (0, 1, 3):
        want = (main[codes >> 3 == p].mean(0) - (lo + hi) / 2) / (hi - lo).max()
        assert np.allclose(two[p], want, atol=1e-6)
    with pytest.raises(ValueError, match="obj 9: 6 code bits asked of a table with 5"):
        code_prefix_centres(table, 6)


def test_color_augment_takes_its_probabilities_and_ranges_from_the_config():
    from symnet.config import DataConfig

    img = np.random.default_rng(0).random((16, 16, 3)).astype(np.float32)
    off = DataConfig(aug_brightness_p=0, aug_contrast_p=0, aug_saturation_p=0, aug_gain_p=0, aug_blur_p=0,
                     aug_noise_p=0)
    assert np.array_equal(color_augment(img.copy(), np.random.default_rng(1), off), img)
    always_dark = DataConfig(aug_brightness_p=1.0, aug_brightness=0.0, aug_contrast_p=0, aug_saturation_p=0,
                             aug_gain_p=0, aug_blur_p=0, aug_noise_p=0)
    assert np.allclose(color_augment(img.copy(), np.random.default_rng(1), always_dark), img)
    only_gain = DataConfig(aug_brightness_p=0, aug_contrast_p=0, aug_saturation_p=0, aug_gain_p=1.0, aug_gain=0.5,
                           aug_blur_p=0, aug_noise_p=0)
    ratio = color_augment(img.copy(), np.random.default_rng(2), only_gain)[img > 0.1] / img[img > 0.1]
    assert ratio.min() >= 0.5 - 1e-5 and ratio.max() <= 1.5 + 1e-5 and np.ptp(ratio) > 0.05


def test_pre_render_with_a_partial_auto_cache_makes_no_gl_context_here(synth_ds, tmp_path):
    """Rows an `auto` cache lacks are rendered; the pre-render must then run in spawned processes
    so that the calling process stays free of GL contexts (fork DataLoader workers hang otherwise)."""
    import subprocess
    import sys

    root = tmp_path / "ds"
    shutil.copytree(synth_ds, root)
    cache = lbl.cache_labels(root, "train_pbr", progress=False)
    markers = sorted(cache.glob("*/*.json"))
    assert len(markers) >= 2
    markers[0].unlink()  # one image's labels missing: a partial cache
    script = (
        "import roma, sys\n"
        "from symnet.config import replace\n"
        "from symnet import render\n"
        "from symnet.config import Config\n"
        "from symnet.data import PreRenderedSource, build_train_data\n"
        f"cfg = replace(Config(), model={{'input_size': {S_IN}, 'output_size': {S_OUT}, 'bits': {BITS}}},\n"
        "              data={'color_aug': False, 'label_source': 'auto', 'pre_render': 12})\n"
        "ds = build_train_data(sys.argv[1], cfg, progress=False).dataset\n"
        "assert isinstance(ds.source, PreRenderedSource)\n"
        "print('gl context in parent:', render._CTX is not None)\n")
    out = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "gl context in parent: False" in out.stdout


def test_val_crops_gt_boxes_or_seeded_jitter_within_its_bounds(synth_ds):
    from symnet.data import build_val_crops

    cfg = replace(_cfg(), train={"val_split": "train_pbr", "val_crops": 6})
    gt = build_val_crops(synth_ds, cfg, progress=False)
    jit = build_val_crops(synth_ds, cfg, progress=False, box_jitter=(0.2, 0.1))
    assert len(gt) == len(jit) == 6
    index = build_train_data(synth_ds, _cfg(), progress=False).dataset.index
    pad = cfg.data.dzi_pad
    by_centre = {}
    for r in range(len(index.obj_id)):
        x, y, w, h = index.bbox_visib[r]
        by_centre[(round(x + w / 2, 3), round(y + h / 2, 3))] = (w, h)
    moved = 0
    for g, j in zip(gt, jit):
        c = g["box_center"].double()
        w, h = by_centre[tuple(round(float(v), 3) for v in c)]  # GT crops: the visible box's centre
        assert float(g["box_size"]) == pytest.approx(max(w, h) * pad, rel=1e-5)
        assert torch.equal(g["t_mm"], j["t_mm"])  # the same instances, in the same order
        d = (j["box_center"].double() - c).abs()
        assert d[0] <= 0.1 * w + 1e-3 and d[1] <= 0.1 * h + 1e-3
        assert 0.8 - 1e-5 <= float(j["box_size"]) / float(g["box_size"]) <= 1.2 + 1e-5
        moved += int(not torch.equal(g["box_center"], j["box_center"]))
    assert moved == len(gt)
    again = build_val_crops(synth_ds, cfg, progress=False, box_jitter=(0.2, 0.1))
    assert all(torch.equal(a["image"], b["image"]) for a, b in zip(jit, again))
    with pytest.raises(ValueError, match="box_jitter"):
        build_val_crops(synth_ds, cfg, progress=False, box_jitter=(1.5, 0.0))


def test_val_crops_do_not_follow_the_training_visibility_filter(synth_ds):
    """Runs that train with another data.visib_fract_min are validated on the same crops: those of
    BOP 2019's targets (visible fraction >= VAL_VISIB_FRACT_MIN), low-visibility ones included."""
    from symnet.data import VAL_VISIB_FRACT_MIN, build_val_crops

    cfg = replace(_cfg(), train={"val_split": "train_pbr", "val_crops": 100000})
    base = build_val_crops(synth_ds, replace(cfg, data={"visib_fract_min": VAL_VISIB_FRACT_MIN}), progress=False)
    strict = build_val_crops(synth_ds, replace(cfg, data={"visib_fract_min": 0.9}), progress=False)
    assert len(strict) == len(base) > 0
    assert all(torch.equal(a["t_mm"], b["t_mm"]) and torch.equal(a["image"], b["image"]) for a, b in zip(base, strict))
    trained = build_train_data(synth_ds, replace(cfg, data={"split": "train_pbr", "visib_fract_min": 0.9}),
                               progress=False).dataset.index
    assert len(trained.obj_id) < len(base)  # the training's own filter leaves some of them out


def test_val_crops_take_the_given_code_tables(synth_ds, tmp_path):
    """Validation on another dataset scores against the training code book (``code_dir``):
    a ZebraPose code book of the same objects gives other bits for the same crops."""
    from symnet.data import build_val_crops
    from symnet.encoding import encode_dataset

    cfg = replace(_cfg(), train={"val_split": "train_pbr", "val_crops": 4})
    own = build_val_crops(synth_ds, cfg, progress=False)
    other_dir = tmp_path / "zebra"
    encode_dataset(synth_ds, bits=BITS, scheme="zebrapose", min_vertices=4096, verbose=False, out_dir=other_dir)
    other = build_val_crops(synth_ds, replace(cfg, data={"scheme": "zebrapose"}), progress=False,
                            code_dir=other_dir)
    assert all(torch.equal(a["t_mm"], b["t_mm"]) and torch.equal(a["mask_amodal"], b["mask_amodal"])
               for a, b in zip(own, other))  # the same instances and masks
    assert any(not torch.equal(a["code_bits"], b["code_bits"]) for a, b in zip(own, other))
    with pytest.raises(FileNotFoundError, match="missing_tables"):
        build_val_crops(synth_ds, cfg, progress=False, code_dir=tmp_path / "missing_tables")


def test_soft_code_targets_are_the_sub_pixel_bit_fractions(synth_ds):
    """data.code_supersample = k: ``code_soft`` is, per output pixel, the share of its k x k
    sub-pixels (labels of the same box rendered k times finer) whose bit is 1; it is in [0, 1],
    equals the hard bits wherever the sub-pixels agree, differs only near the bits' boundaries,
    and the validation crops keep the hard labels."""
    from symnet.data import build_val_crops, code_bit_planes

    k = 2
    ds = build_train_data(synth_ds, _cfg(code_supersample=k), progress=False).dataset
    hard_ds = build_train_data(synth_ds, _cfg(), progress=False).dataset
    s, s_hard = ds[3], hard_ds[3]
    assert torch.equal(s["code_bits"], s_hard["code_bits"]) and torch.equal(s["image"], s_hard["image"])
    soft = s["code_soft"].numpy()
    assert soft.shape == (BITS, S_OUT, S_OUT) and soft.min() >= 0.0 and soft.max() <= 1.0
    row = int(ds.sample_rows[3])
    fine = ds.source.labels(row, s["box_center"].numpy().astype(np.float64), float(s["box_size"]), k * S_OUT,
                            ds.index.R[row], ds.index.t_mm[row], False).code
    planes = code_bit_planes(fine, ds.table_bits, BITS).reshape(BITS, S_OUT, k, S_OUT, k)
    has = (fine >= 0).reshape(S_OUT, k, S_OUT, k)
    full = has.all(axis=(1, 3))
    expected = planes.sum(axis=(2, 4)) / k**2
    np.testing.assert_allclose(soft[:, full], expected[:, full], atol=1e-6)
    hard = s["code_bits"].numpy()
    mixed = (soft > 0) & (soft < 1)
    assert mixed[0].any() and mixed.mean() < 0.5  # soft on boundaries only
    agree = (planes.min(axis=(2, 4)) == planes.max(axis=(2, 4))) & full
    np.testing.assert_array_equal(soft[agree], hard[agree])
    # pre-rendered crops give the same kind of target
    pre = build_train_data(synth_ds, _cfg(code_supersample=k, pre_render=4), progress=False).dataset[0]["code_soft"]
    assert pre.shape == (BITS, S_OUT, S_OUT) and ((pre > 0) & (pre < 1)).any()
    cfg = replace(_cfg(code_supersample=k), train={"val_split": "train_pbr", "val_crops": 3})
    assert all("code_soft" not in c for c in build_val_crops(synth_ds, cfg, progress=False))
    with pytest.raises(ValueError, match="code_supersample"):
        build_train_data(synth_ds, _cfg(code_supersample=0), progress=False)


def test_soft_masks_are_the_sub_pixel_mask_shares(synth_ds):
    """data.mask_supersample = k: ``mask_amodal_soft`` / ``mask_visib_soft`` are, per output pixel, the
    share of its k x k sub-pixels inside each mask; in [0, 1], equal to the hard masks wherever the
    sub-pixels agree, an occluder's cover removes visible share, CPR's teacher maps read them, and the
    validation crops keep the hard masks."""
    from torch.utils.data import default_collate

    from symnet.data import build_val_crops
    from symnet.model.net import gt_cpr_maps

    k = 3
    ds = build_train_data(synth_ds, _cfg(mask_supersample=k, occlusion_aug=1.0), progress=False).dataset
    hard_ds = build_train_data(synth_ds, _cfg(occlusion_aug=1.0), progress=False).dataset
    n_lost = 0
    for i in range(4):
        s, s_hard = ds[i], hard_ds[i]
        assert torch.equal(s["mask_visib"], s_hard["mask_visib"]) and torch.equal(s["image"], s_hard["image"])
        row = int(ds.sample_rows[i])
        fine = ds.source.labels(row, s["box_center"].numpy().astype(np.float64), float(s["box_size"]), k * S_OUT,
                                ds.index.R[row], ds.index.t_mm[row], False)
        amodal = fine.amodal.reshape(S_OUT, k, S_OUT, k)
        visib = fine.visib.reshape(S_OUT, k, S_OUT, k)
        amo, vis = s["mask_amodal_soft"].numpy(), s["mask_visib_soft"].numpy()
        assert amo.shape == vis.shape == (S_OUT, S_OUT) and amo.dtype == np.float32
        np.testing.assert_allclose(amo, amodal.mean(axis=(1, 3)), atol=1e-6)
        assert ((amo > 0) & (amo < 1)).any()  # sub-pixel extent on the silhouette
        agree = amodal.min(axis=(1, 3)) == amodal.max(axis=(1, 3))
        np.testing.assert_array_equal(amo[agree], s["mask_amodal"].numpy()[agree])
        assert (vis <= visib.mean(axis=(1, 3)) + 1e-6).all()  # the cover only takes visible share away
        # the occluder's cover: the hard visible mask lost pixels, and so did the soft one, there
        lost = (visib.mean(axis=(1, 3)) == 1) & (s["mask_visib"].numpy() == 0)
        n_lost += int(lost.sum())
        assert vis[lost].sum() <= 0.5 * lost.sum()
        batch = default_collate([s])
        maps = gt_cpr_maps(batch)
        assert torch.equal(maps[0, 0], s["mask_visib_soft"]) and torch.equal(maps[0, 1], s["mask_amodal_soft"])
    assert n_lost > 0  # the occluders did cover visible pixels
    cfg = replace(_cfg(mask_supersample=k), train={"val_split": "train_pbr", "val_crops": 3})
    assert all("mask_visib_soft" not in c for c in build_val_crops(synth_ds, cfg, progress=False))
    with pytest.raises(ValueError, match="mask_supersample"):
        build_train_data(synth_ds, _cfg(mask_supersample=0), progress=False)
