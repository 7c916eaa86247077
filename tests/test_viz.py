"""symnet.viz: overlays of estimated poses and code pictures are written as PNGs."""

from __future__ import annotations

import numpy as np
import pytest

from symnet import bop


def _png_size(path):
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def test_look_at_rotation_is_proper_and_looks_at_the_model():
    from symnet.viz import look_at_rotation, view_poses

    poses, K = view_poses(100.0, n_views=4, size_px=128)
    for R, t in poses:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert np.allclose(t[:2], 0) and t[2] > 100  # model origin on the optical axis, in front
    R = look_at_rotation(np.array([1.0, 0.0, 0.0]))
    assert np.allclose(R[2], [1, 0, 0])  # camera z along the view direction
    assert R[1] @ np.array([0, 0, 1.0]) < 0  # image up (-y) is the model's +z


def test_vertex_of_pixels_takes_the_largest_barycentric_weight():
    from symnet.viz import vertex_of_pixels

    faces = np.array([[0, 1, 2], [3, 4, 5]])
    tri = np.array([[0, 1], [-1, 1]])
    bary = np.array([[[0.2, 0.7, 0.1], [0.6, 0.3, 0.1]], [[0, 0, 0], [0.1, 0.1, 0.8]]])
    assert vertex_of_pixels(faces, tri, bary).tolist() == [[1, 3], [-1, 5]]


def test_viz_overlay_writes_pngs(bop_fixture_dir, tmp_path):
    from symnet.viz import viz_overlay

    ds_dir = bop_fixture_dir / "tless"
    out = viz_overlay(bop_fixture_dir / "results" / "noisy_tless-test.csv", ds_dir, split="test_primesense",
                      out_dir=tmp_path / "ov", max_images=2)
    pngs = sorted(out.glob("overlay_*.png"))
    assert len(pngs) == 2
    w, h = _png_size(pngs[0])
    assert w > 600 and h > 150


def test_draw_poses_marks_the_object(bop_fixture_dir):
    """The GT pose drawn over a black image colours exactly the GT mask's neighbourhood."""
    from symnet.render import Renderer
    from symnet.viz import draw_poses

    ds = bop.BopDataset(bop_fixture_dir / "tless")
    split = "test_primesense"
    gt = ds.scene_gt(split, 1)[0][0]
    K = ds.scene_camera(split, 1)[0]["cam_K"]
    model = bop.load_object_models(ds.models_dir("models_cad"), [gt["obj_id"]])[gt["obj_id"]]
    mask = bop.load_mask(ds.mask_path(split, 1, 0, 0))
    r = Renderer(mask.shape[1], mask.shape[0])
    r.add_model(gt["obj_id"], model.vertices, model.faces)
    img = draw_poses(r, np.zeros((*mask.shape, 3), np.uint8), [(gt["obj_id"], gt["cam_R_m2c"], gt["cam_t_m2c"])], K)
    drawn = img.max(axis=2) > 0
    iou = (drawn & mask).sum() / (drawn | mask).sum()
    assert iou > 0.85


def test_viz_overlay_bad_csv(bop_fixture_dir, tmp_path):
    from symnet.viz import viz_overlay

    bad = tmp_path / "bad.csv"
    bad.write_text(bop.RESULTS_HEADER + "\n1,0,4,1.0,1 0 0 0 1 0 0 0,0 0 500,1\n")
    with pytest.raises(bop.BopFormatError, match="line 2"):
        viz_overlay(bad, bop_fixture_dir / "tless", split="test_primesense", out_dir=tmp_path / "o")


def test_viz_overlay_checks_every_image_before_the_first_picture(bop_fixture_dir, tmp_path):
    from symnet.viz import viz_overlay

    # a row for a scene the split lacks, after a good one: the good image's picture was written, then the error
    rows = (bop_fixture_dir / "results" / "noisy_tless-test.csv").read_text().splitlines()[:2]
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows + ["77," + rows[1].split(",", 1)[1]]) + "\n")
    with pytest.raises(bop.BopFormatError, match=r"bad.csv: estimates for scene 77, which split 'test_primesense'"):
        viz_overlay(bad, bop_fixture_dir / "tless", split="test_primesense", out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_viz_code_writes_model_and_crop_pictures(bop_fixture_dir, tmp_path):
    """Code tables of two T-LESS fixture models (continuous and discrete symmetry, coarse mesh
    for speed) -> model views and per-bit crop maps from the fixture's split."""
    from PIL import Image

    from symnet.encoding import encode_dataset
    from symnet.viz import viz_code

    ds_dir = bop_fixture_dir / "tless"
    codes = encode_dataset(ds_dir, models_dir_name="models_cad", obj_ids=[4, 27], bits=8,
                           out_dir=tmp_path / "codes", min_vertices=3000, verbose=False)
    out = viz_code(ds_dir, tmp_path / "viz", code_dir=codes, split="test_primesense", n_crops=1)
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["crops_obj_000004.png", "crops_obj_000027.png", "models_obj_000004.png",
                     "models_obj_000027.png"]
    im = np.asarray(Image.open(out / "models_obj_000027.png").convert("RGB")).astype(int)
    assert im.std() > 20  # not a blank picture
    with pytest.raises(FileNotFoundError, match="code table"):
        viz_code(ds_dir, tmp_path / "v2", obj_ids=[19], code_dir=codes)


def test_counts_out_of_range_are_refused(tmp_path):
    from symnet.labels import cache_labels
    from symnet.viz import viz_code, viz_overlay

    with pytest.raises(ValueError, match="n_crops must be >= 0"):
        viz_code(tmp_path, tmp_path / "pictures", n_crops=-1)
    with pytest.raises(ValueError, match=r"split 'nope' is where the training crops come from, and n_crops \(--crops\) is 0"):
        viz_code(tmp_path, tmp_path / "pictures", split="nope", n_crops=0)
    with pytest.raises(ValueError, match=r"obj_ids: give at least one object id"):
        viz_code(tmp_path, tmp_path / "pictures", obj_ids=[])
    assert not (tmp_path / "pictures").exists()
    with pytest.raises(ValueError, match="max_images must be >= 1, got 0"):
        viz_overlay(tmp_path / "r.csv", tmp_path, max_images=0)
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        cache_labels(tmp_path, workers=0)
    assert not (tmp_path / "pictures").exists()
