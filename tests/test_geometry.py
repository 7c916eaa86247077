"""Property tests for symnet.geometry: round trips, SITE, DZI crops."""

from __future__ import annotations

import math

import numpy as np
import torch

from symnet import geometry as g


def _random_K(rng: np.random.Generator) -> np.ndarray:
    f = rng.uniform(400, 1500)
    return np.array([[f, 0, rng.uniform(200, 500)], [0, f * rng.uniform(0.95, 1.05), rng.uniform(150, 400)], [0, 0, 1]])


def test_rot6d_round_trip(rng):
    R = torch.as_tensor(g.random_rotation(rng, 200))
    r6 = g.matrix_to_rot6d(R)
    assert r6.shape == (200, 6)
    # 6D is the first two columns
    assert torch.allclose(r6[:, :3], R[:, :, 0]) and torch.allclose(r6[:, 3:], R[:, :, 1])
    assert torch.allclose(g.rot6d_to_matrix(r6), R, atol=1e-6)


def test_rot6d_to_matrix_is_rotation_for_any_input(rng):
    r6 = torch.as_tensor(rng.normal(size=(100, 6)))
    R = g.rot6d_to_matrix(r6)
    eye = torch.eye(3, dtype=R.dtype).expand(100, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-6)
    assert torch.allclose(torch.linalg.det(R), torch.ones(100, dtype=R.dtype), atol=1e-6)


def test_allo_ego_round_trip_and_centre_case(rng):
    R = torch.as_tensor(g.random_rotation(rng, 100))
    t = torch.as_tensor(np.c_[rng.uniform(-300, 300, (100, 2)), rng.uniform(300, 1500, 100)])
    assert torch.allclose(g.allo_to_ego(g.ego_to_allo(R, t), t), R, atol=1e-6)
    # on the optical axis allocentric == egocentric
    t0 = torch.tensor([[0.0, 0.0, 700.0]], dtype=torch.float64)
    assert torch.allclose(g.allo_to_ego(R[:1], t0), R[:1], atol=1e-9)


def test_numpy_allo_ego_equal_torch_including_the_axis_cases(rng):
    """The data path's numpy twins agree with the torch functions to float64 rounding: random
    translations (batched and single), on and near the optical axis, behind the camera, and t_z = 0."""
    n = 300
    R = g.random_rotation(rng, n)
    t = np.c_[rng.uniform(-400, 400, (n, 2)), rng.uniform(-1500, 1500, n)]
    t[:5] = [[0, 0, 700], [1e-9, -1e-9, 700], [0, 0, -700], [3, 4, 0], [1e-7, 0, -5]]
    Rt, tt = torch.as_tensor(R), torch.as_tensor(t)
    assert np.allclose(g.ego_to_allo_np(R, t), g.ego_to_allo(Rt, tt).numpy(), rtol=0, atol=1e-12)
    assert np.allclose(g.allo_to_ego_np(R, t), g.allo_to_ego(Rt, tt).numpy(), rtol=0, atol=1e-12)
    one = g.ego_to_allo_np(R[7], t[7])
    assert one.shape == (3, 3) and np.allclose(one, g.ego_to_allo(Rt[7], tt[7]).numpy(), rtol=0, atol=1e-12)
    assert np.allclose(g.allo_to_ego_np(g.ego_to_allo_np(R, t), t), R, rtol=0, atol=1e-12)


def test_allocentric_rotation_is_appearance_invariant(rng):
    """Two objects with the same allocentric rotation look the same from their rays: the
    ray rotation maps the camera z axis onto the object centre direction."""
    t = torch.as_tensor(np.c_[rng.uniform(-300, 300, (50, 2)), rng.uniform(300, 1500, 50)])
    Rray = g.allo_to_ego(torch.eye(3, dtype=torch.float64).expand(50, 3, 3), t)
    z = Rray[:, :, 2]
    assert torch.allclose(z, t / t.norm(dim=1, keepdim=True), atol=1e-9)


def test_site_round_trip_random_boxes_and_K(rng):
    n = 500
    K = torch.as_tensor(np.stack([_random_K(rng) for _ in range(n)]))
    t = torch.as_tensor(np.c_[rng.uniform(-200, 200, (n, 2)), rng.uniform(300, 1500, n)])
    c = torch.as_tensor(rng.uniform(0, 700, (n, 2)))
    s = torch.as_tensor(rng.uniform(20, 400, n))
    site = g.site_encode(t, K, c, s)
    assert torch.allclose(g.site_decode(site, K, c, s), t, rtol=0, atol=1e-6 * 1500)


def test_site_is_scale_invariant(rng):
    """A box centred on the projected centre gives dx = dy = 0, and the depth term is the
    metric side of the box at the object's depth: t_z * s / f."""
    K = torch.as_tensor(_random_K(rng))
    t = torch.tensor([10.0, -20.0, 800.0], dtype=torch.float64)
    uv = K @ t
    uv = uv[:2] / uv[2]
    site = g.site_encode(t, K, uv, torch.tensor(100.0, dtype=torch.float64))
    assert torch.allclose(site[:2], torch.zeros(2, dtype=torch.float64), atol=1e-9)
    f = math.sqrt(float(K[0, 0] * K[1, 1]))
    assert abs(float(site[2]) - 800.0 * 100 / f) < 1e-9


def test_site_of_the_same_crop_is_the_same_for_every_camera(rng):
    """The crop an object makes (its pixels relative to the box) depends on f / t_z only: a camera
    with k times the focal length sees the same crop at k times the depth (the box k times larger
    at the same depth, equally). SITE, the regression target, must then not change: CPR sees
    only the crop, never K."""
    K = torch.as_tensor(_random_K(rng))
    t = torch.tensor([30.0, -40.0, 700.0], dtype=torch.float64)
    c, s = torch.tensor([300.0, 260.0], dtype=torch.float64), torch.tensor(120.0, dtype=torch.float64)
    site = g.site_encode(t, K, c, s)
    uv = K @ t
    for k in (0.8, 1.125, 1.6):
        K2 = K.clone()
        K2[:2, :2] *= k  # focal lengths scaled, principal point kept
        t2 = k * t  # k times farther: the same size in pixels
        uv2 = K2 @ t2
        shift = uv2[:2] / uv2[2] - uv[:2] / uv[2]  # the box follows the object's image
        site2 = g.site_encode(t2, K2, c + shift, s)
        assert torch.allclose(site2, site, atol=1e-9), k
        assert torch.allclose(g.site_decode(site, K2, c + shift, s), t2, atol=1e-6)


def test_project_and_backproject(rng):
    K = _random_K(rng)
    depth = np.full((30, 40), 750.0)
    pts = g.backproject_depth(depth, K)
    uv = g.project_points(pts.reshape(-1, 3), K)
    v, u = np.mgrid[0:30, 0:40]
    assert np.allclose(uv, np.c_[u.ravel(), v.ravel()], atol=1e-9)


def test_crop_affine_maps_box_to_crop_and_camera_agrees(rng):
    K = _random_K(rng)
    center, side = np.array([321.3, 210.7]), 97.0
    A = g.crop_affine(center, side, 64)
    # the box centre goes to the crop centre (pixel-centre convention)
    assert np.allclose(A @ [*center, 1.0], [31.5, 31.5])
    # corners of the box go to the crop's outer pixel edges
    assert np.allclose(A @ [*(center - side / 2), 1.0], [-0.5, -0.5])
    # projecting with the crop camera == projecting then mapping with A
    Kc = g.crop_camera(K, center, side, 64)
    p = np.c_[rng.uniform(-50, 50, (20, 2)), rng.uniform(500, 900, 20)]
    uv = g.project_points(p, K)
    assert np.allclose(g.project_points(p, Kc), (A @ np.c_[uv, np.ones(20)].T).T, atol=1e-9)


def test_crop_image_nearest_keeps_label_values(rng):
    labels = rng.integers(0, 2**16, size=(120, 160)).astype(np.uint16)
    crop = g.crop_image(labels, np.array([80.0, 60.0]), 50.0, 32, interpolation="nearest")
    assert crop.shape == (32, 32)
    assert set(np.unique(crop)) <= set(np.unique(labels)) | {0}


def test_crop_image_identity_when_unscaled(rng):
    img = rng.integers(0, 255, size=(64, 64, 3)).astype(np.uint8)
    crop = g.crop_image(img, np.array([31.5, 31.5]), 64.0, 64)
    assert np.array_equal(crop, img)


def test_dzi_box_limits(rng):
    bbox = np.array([100.0, 50.0, 80.0, 40.0])
    c0, s0 = g.dzi_box(bbox)
    assert np.allclose(c0, [140, 70]) and s0 == 80 * 1.5
    for _ in range(200):
        c, s = g.dzi_box(bbox, rng, 0.25, 0.25, 1.5)
        assert 0.75 * 120 - 1e-9 <= s <= 1.25 * 120 + 1e-9
        assert abs(c[0] - 140) <= 0.25 * 80 + 1e-9 and abs(c[1] - 70) <= 0.25 * 40 + 1e-9


def test_rotation_angle(rng):
    R = g.random_rotation(rng)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    assert abs(g.rotation_angle_deg(R, R @ Rz) - 90.0) < 1e-6


def test_transform_and_project_batched(rng):
    K = _random_K(rng)
    pts = rng.normal(size=(30, 3)) * 40
    Rs = g.random_rotation(rng, 5)
    ts = np.c_[rng.uniform(-50, 50, (5, 2)), rng.uniform(500, 900, 5)]
    moved = g.transform_points(pts, Rs, ts)
    assert moved.shape == (5, 30, 3)
    uv = g.project_points(pts, K, Rs, ts)
    for k in range(5):
        assert np.allclose(moved[k], pts @ Rs[k].T + ts[k], atol=1e-9)
        assert np.array_equal(g.transform_points(pts, Rs[k], ts[k]), pts @ Rs[k].T + ts[k][None])
        p = moved[k] @ K.T
        assert np.allclose(uv[k], p[:, :2] / p[:, 2:], atol=1e-9)
        assert np.array_equal(uv[k], g.project_points(pts, K, Rs[k], ts[k]))


def test_rotation_about_axis_is_rodrigues(rng):
    axis = rng.normal(size=3)
    angles = np.r_[0.0, 1e-8, rng.uniform(-7, 7, 20)]
    Rs = g.rotation_about_axis(angles, axis)
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    for th, R in zip(angles, Rs):
        ref = np.cos(th) * np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * np.outer(a, a)
        assert np.allclose(R, ref, atol=1e-12)
    assert np.array_equal(Rs[0], np.eye(3))
    assert np.allclose(Rs @ a, a, atol=1e-12)  # the axis is fixed
    assert g.rotation_about_axis(0.3, axis).shape == (1, 3, 3)


def test_nearest_crop_keeps_values_and_fills_outside(rng):
    labels = rng.integers(-1, 2**20, size=(40, 50)).astype(np.int64)
    # unscaled, centred on a pixel grid: the crop is the array's window
    crop = g.nearest_crop(labels, np.array([20.5, 15.5]), 16.0, 16, -7)
    assert np.array_equal(crop, labels[8:24, 13:29])
    # half the box outside: filled there
    crop = g.nearest_crop(labels, np.array([0.0, 0.0]), 20.0, 10, -7)
    assert (crop[:5] == -7).all() and (crop[:, :5] == -7).all()
    assert np.array_equal(crop[5:, 5:], labels[1:10:2, 1:10:2])  # samples x = 1, 3, .., 9
    zoomed = g.nearest_crop(labels, np.array([25.0, 20.0]), 33.0, 64)
    assert zoomed.dtype == labels.dtype and set(np.unique(zoomed)) <= set(np.unique(labels))


def test_crop_to_image_px_inverts_crop_affine(rng):
    centre, side, S = np.array([301.3, 222.7]), 97.0, 64
    xy = rng.uniform(0, 600, size=(20, 2))
    A = g.crop_affine(centre, side, S)
    uv = xy @ A[:, :2].T + A[:, 2]
    assert np.allclose(g.crop_to_image_px(uv, centre, side, S), xy, atol=1e-9)
