"""Renderer correctness: depth on the surface, object coordinates re-project to their pixel,
barycentrics reproduce the points, masks agree with depth ordering (T-LESS models)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from symnet.bop import load_object_models
from symnet.geometry import backproject_depth, project_points, random_rotation
from symnet.render import Renderer, projection_matrix, render_depth

W, H = 160, 120
K = np.array([[260.0, 0.0, 79.3], [0.0, 262.0, 61.7], [0.0, 0.0, 1.0]])
OBJ_IDS = (1, 4, 11, 27)  # cylinder-like, box-like, symmetric and asymmetric parts


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 8) -> np.ndarray:
    """Exact point-to-mesh distance (P,) mm: point-to-triangle distances to the k faces with
    the nearest centroids give an upper bound d; every face that could be nearer (centroid
    within d + its circumradius) is then checked too."""
    tri = np.asarray(vertices, np.float64)[faces]
    cen = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1)
    tree = cKDTree(cen)
    _, idx = tree.query(points, k=k)
    rep = np.repeat(points, k, axis=0)
    cp = trimesh.triangles.closest_point(tri[idx.reshape(-1)], rep)
    d = np.linalg.norm(cp - rep, axis=1).reshape(-1, k).min(axis=1)
    for i, near in enumerate(tree.query_ball_point(points, d + rad.max())):
        near = np.asarray(near, dtype=np.int64)
        near = near[np.linalg.norm(cen[near] - points[i], axis=1) - rad[near] < d[i]]
        if len(near):
            cp = trimesh.triangles.closest_point(tri[near], np.repeat(points[i:i + 1], len(near), 0))
            d[i] = min(d[i], np.linalg.norm(cp - points[i], axis=1).min())
    return d


@pytest.fixture(scope="module")
def tless(tless_models_dir):
    return load_object_models(tless_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def renderer(tless):
    r = Renderer(W, H)
    for k, m in tless.items():
        r.add_model(k, m.vertices, m.faces)
    return r


def _pose(rng: np.random.Generator, z: float = 350.0) -> tuple[np.ndarray, np.ndarray]:
    return random_rotation(rng), np.array([rng.uniform(-15, 15), rng.uniform(-10, 10), z])


def test_projection_maps_pixel_centres():
    P = projection_matrix(K, W, H, 10.0, 1000.0)
    x = np.array([[12.0, -7.0, 300.0], [-30.0, 20.0, 500.0]])
    u = project_points(x, K)
    clip = np.hstack([x, np.ones((2, 1))]) @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    np.testing.assert_allclose((ndc[:, 0] + 1) / 2 * W - 0.5, u[:, 0], atol=1e-9)
    np.testing.assert_allclose((ndc[:, 1] + 1) / 2 * H - 0.5, u[:, 1], atol=1e-9)
    assert np.all(np.abs(ndc[:, 2]) < 1)


def test_depth_on_surface_and_xyz_reprojects(tless, renderer):
    rng = np.random.default_rng(1)
    for obj_id, m in tless.items():
        R, t = _pose(rng)
        out = renderer.render([(obj_id, R, t)], K)
        v, u = np.nonzero(out.inst_index == 0)
        assert len(u) > 200, f"object {obj_id} barely visible"
        # back-projected depth lies on the surface
        pts_cam = backproject_depth(out.depth_mm, K)[v, u]
        pts_model = (pts_cam - t) @ R
        sub = rng.choice(len(u), size=min(300, len(u)), replace=False)
        dist = surface_distance(pts_model[sub], m.vertices, m.faces)
        assert dist.max() <= 0.5, f"object {obj_id}: depth {dist.max():.3f} mm off the surface"
        # object coordinates re-project to their own pixel centre
        uv = project_points(out.xyz[v, u].astype(np.float64), K, R, t)
        err = np.abs(uv - np.stack([u, v], axis=1)).max()
        assert err <= 0.01, f"object {obj_id}: xyz re-projects {err:.4f} px from its pixel"
        # depth is the camera z of xyz
        z = out.xyz[v, u].astype(np.float64) @ R[2] + t[2]
        np.testing.assert_allclose(out.depth_mm[v, u], z, atol=1e-3)
        # barycentric-weighted corners of the reported face are xyz
        tri = out.tri_id[v, u]
        assert tri.min() >= 0 and tri.max() < len(m.faces)
        b = out.bary[v, u].astype(np.float64)
        assert b.min() >= 0 and np.allclose(b.sum(axis=1), 1, atol=1e-5)
        rec = np.einsum("pk,pkd->pd", b, m.vertices[m.faces[tri]].astype(np.float64))
        np.testing.assert_allclose(rec, out.xyz[v, u], atol=1e-3)
        # background is empty everywhere
        bg = out.inst_index < 0
        assert np.all(out.depth_mm[bg] == 0) and np.all(out.tri_id[bg] == -1) and np.all(out.rgb[bg] == 0)


def test_culling_matches_no_culling(tless):
    rng = np.random.default_rng(2)
    r_cull, r_all = Renderer(W, H, cull_back_faces=True), Renderer(W, H, cull_back_faces=False)
    for obj_id, m in tless.items():
        r_cull.add_model(obj_id, m.vertices, m.faces)
        r_all.add_model(obj_id, m.vertices, m.faces)
        R, t = _pose(rng)
        a = r_cull.render([(obj_id, R, t)], K, modes=("depth",)).depth_mm
        b = r_all.render([(obj_id, R, t)], K, modes=("depth",)).depth_mm
        assert np.mean(np.abs(a - b) > 1e-3) < 1e-3


def test_masks_agree_with_depth_ordering(tless, renderer):
    rng = np.random.default_rng(3)
    ids = list(tless)
    inst = []
    for i in range(5):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-25, 25), rng.uniform(-20, 20), 330.0 + 25.0 * i])
        inst.append((ids[i % len(ids)], R, t))
    out = renderer.render(inst, K)
    n = len(inst)
    assert out.visib_masks.shape == (n, H, W) and out.amodal_masks.shape == (n, H, W)
    # visible within amodal; visible masks are disjoint and cover the foreground
    assert np.all(out.amodal_masks | ~out.visib_masks)
    assert np.all(out.visib_masks.sum(axis=0) == (out.inst_index >= 0))
    assert np.any(out.visib_masks.sum(axis=(1, 2)) < out.amodal_masks.sum(axis=(1, 2))), "no occlusion in the scene"
    # the visible instance is the nearest of those covering the pixel
    alone = np.where(out.amodal_masks, out.inst_depth_mm, np.inf)
    fg = out.inst_index >= 0
    np.testing.assert_array_equal(fg, np.isfinite(alone).any(axis=0))
    v, u = np.nonzero(fg)
    nearest = alone[:, v, u].min(axis=0)
    own = alone[out.inst_index[v, u], v, u]
    assert np.all(own <= nearest + 1e-2)
    np.testing.assert_allclose(out.depth_mm[v, u], own, atol=1e-3)
    # each instance alone equals rendering it as the only instance
    for i in range(n):
        single = renderer.render([inst[i]], K, modes=("depth", "mask"))
        np.testing.assert_array_equal(single.amodal_masks[0], out.amodal_masks[i])
        np.testing.assert_allclose(single.depth_mm, out.inst_depth_mm[i], atol=1e-4)


def test_modes_crop_size_and_render_depth(tless, renderer):
    rng = np.random.default_rng(4)
    R, t = _pose(rng)
    full = renderer.render([(1, R, t)], K, modes=("depth",))
    assert full.xyz is None and full.rgb is None and full.visib_masks is None
    # a crop is the same camera with shifted principal point: same depth on the overlap
    Kc = K.copy()
    Kc[0, 2] -= 40
    Kc[1, 2] -= 30
    crop = renderer.render([(1, R, t)], Kc, width=64, height=48, modes=("depth",))
    np.testing.assert_allclose(crop.depth_mm, full.depth_mm[30:78, 40:104], atol=1e-3)
    m = tless[1]
    d = render_depth(m.vertices, m.faces, R, t, K, W, H)
    np.testing.assert_allclose(d, full.depth_mm, atol=1e-4)


def test_rgb_shading_and_colours(tless, renderer):
    R, t = np.eye(3), np.array([0.0, 0.0, 300.0])
    red = renderer.render([(4, R, t)], K, obj_colors=[(1.0, 0.0, 0.0)], modes=("rgb", "mask"))
    fg = red.visib_masks[0]
    assert np.all(red.rgb[fg][:, 1:] == 0) and red.rgb[fg][:, 0].max() > 200
    dark = renderer.render([(4, R, t)], K, obj_colors=[(1.0, 0.0, 0.0)], modes=("rgb",),
                           light_dirs=np.array([[0.0, 0.0, 1.0]]), ambient=0.2)  # light from behind
    assert dark.rgb[fg][:, 0].max() <= round(0.2 * 255) + 1


def test_vertex_colours_and_bad_input():
    r = Renderer(W, H)
    box = trimesh.creation.box(extents=(40, 40, 40))
    colors = np.tile(np.array([[0, 255, 0]], np.uint8), (len(box.vertices), 1))
    r.add_model(7, box.vertices, box.faces, colors)
    out = r.render([(7, np.eye(3), np.array([0.0, 0.0, 300.0]))], K, modes=("rgb", "mask"), ambient=1.0)
    assert np.all(out.rgb[out.visib_masks[0]] == (0, 255, 0))
    empty = r.render([], K)
    assert empty.visib_masks.shape == (0, H, W) and not empty.depth_mm.any() and np.all(empty.tri_id == -1)
    with pytest.raises(KeyError, match="model key 8"):
        r.render([(8, np.eye(3), np.zeros(3))], K)
    with pytest.raises(ValueError, match="unknown render modes"):
        r.render([(7, np.eye(3), np.array([0.0, 0.0, 300.0]))], K, modes=("normals",))
    with pytest.raises(ValueError, match="face indices"):
        r.add_model(9, box.vertices, box.faces + 100)


def test_gpu_resolve_matches_float64_reference(tless, renderer):
    """The resolve shader (float32) agrees with the numpy float64 reference of it."""
    from symnet.render import intersect_faces, pixel_rays, snap_to_faces

    rng = np.random.default_rng(5)
    for obj_id, m in tless.items():
        R, t = _pose(rng)
        out = renderer.render([(obj_id, R, t)], K, modes=("xyz", "tri", "mask"))
        v, u = np.nonzero(out.inst_index == 0)
        corners = m.vertices.astype(np.float64)[m.faces[out.tri_id[v, u]]]
        b = intersect_faces(corners, -R.T @ t, pixel_rays(u, v, K) @ R)
        miss = ~np.all(b >= 0, axis=1)
        b[miss] = snap_to_faces(corners[miss] @ R.T + t, np.stack([u, v], 1)[miss].astype(np.float64), K)
        xyz = np.einsum("pk,pkd->pd", b, corners)
        err = np.linalg.norm(xyz - out.xyz[v, u], axis=1)
        assert np.median(err) < 1e-3 and err.max() < 0.05, f"object {obj_id}: {err.max():.4f} mm"


_FORK_SCRIPT = """
import os, sys
import numpy as np, trimesh
from symnet.render import Renderer
r = Renderer(64, 48)
box = trimesh.creation.box(extents=(40, 40, 40))
r.add_model(1, box.vertices, box.faces)
K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
inst = [(1, np.eye(3), np.array([0, 0, 200.0]))]
if sys.argv[1] == "after_render":
    r.render(inst, K)
pid = os.fork()
if pid == 0:
    try:
        d = r.render(inst, K).depth_mm
        os._exit(0 if abs(d.max() - 180.0) < 1e-3 else 1)
    except RuntimeError as e:
        os._exit(3 if "spawn" in str(e) else 4)
_, status = os.waitpid(pid, 0)
sys.exit(os.waitstatus_to_exitcode(status))
"""


@pytest.mark.parametrize("case, expected", [("before_render", 0), ("after_render", 3)])
def test_forked_workers(case, expected):
    """A renderer made (not used) in the parent renders in a forked child; after the parent
    rendered, the child gets a clear error instead of hanging in llvmpipe."""
    import subprocess
    import sys

    from symnet.render import get_context

    if expected == 3 and "llvmpipe" not in get_context().info["GL_RENDERER"]:
        pytest.skip("the fork restriction is Mesa llvmpipe's")
    rc = subprocess.run([sys.executable, "-c", _FORK_SCRIPT, case], timeout=120).returncode
    assert rc == expected


def test_amodal_where_instance_boxes_meet_partly_or_not(tless, renderer):
    """Amodal masks and per-instance depth come from the scene pass where no other instance's
    screen box reaches (alone draws only over the overlaps): they must still equal rendering
    each instance as the only one, for an isolated instance and for partly overlapping ones."""
    from symnet.render import _clip_box, _overlap_box, _screen_box

    rng = np.random.default_rng(7)
    z = 900.0
    # (object, pixel of its centre): isolated, a partly overlapping pair, isolated
    placed = [(1, 15.0, 15.0), (4, 80.0, 62.0), (27, 95.0, 66.0), (11, 145.0, 105.0)]
    inst = [(obj, random_rotation(rng),
             np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z + 10.0 * i]))
            for i, (obj, u, v) in enumerate(placed)]
    boxes = [_clip_box(_screen_box(K, t, renderer._models[k].radius, W, H), W, H) for k, _, t in inst]
    overlaps = [_overlap_box(boxes, i) for i in range(len(inst))]
    assert overlaps[0] is None and overlaps[3] is None
    assert all(overlaps[i] is not None and overlaps[i][2] * overlaps[i][3] < boxes[i][2] * boxes[i][3] for i in (1, 2))
    out = renderer.render(inst, K, modes=("depth", "mask", "rgb"))
    assert np.any(out.visib_masks[1:3].sum(axis=(1, 2)) < out.amodal_masks[1:3].sum(axis=(1, 2))), "no occlusion"
    for i in range(len(inst)):
        single = renderer.render([inst[i]], K, modes=("depth", "mask"))
        assert single.amodal_masks[0].any()
        np.testing.assert_array_equal(single.amodal_masks[0], out.amodal_masks[i])
        np.testing.assert_allclose(single.depth_mm, out.inst_depth_mm[i], atol=1e-4)


def test_map_in_fresh_processes_keeps_order_passes_errors_and_refuses_an_unguarded_script(tmp_path):
    from symnet.render import map_in_fresh_processes

    assert list(map_in_fresh_processes(abs, [3, -1, -4, 1, -5], 2)) == [3, 1, 4, 1, 5]
    with pytest.raises(ValueError, match="invalid literal"):
        list(map_in_fresh_processes(int, ["1", "x"], 2))
    # a script that calls it at import time: every worker re-imports it and dies; Pool used to hang
    script = tmp_path / "unguarded.py"
    script.write_text("from symnet.render import map_in_fresh_processes\n"
                      "print(list(map_in_fresh_processes(abs, [1, -2], 2)))\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert run.returncode != 0
    assert "put the call under `if __name__ == \"__main__\":`" in run.stderr, run.stderr[-2000:]
