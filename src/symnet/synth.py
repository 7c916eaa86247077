"""Synthetic BOP datasets: procedural symmetric objects and cluttered scenes (``symnet synth``).

:func:`make_dataset` writes a complete BOP dataset folder::

    OUT/models/{obj_XXXXXX.ply, models_info.json}
    OUT/{train_pbr,test}/SCENE/{rgb,depth,mask,mask_visib}/, scene_camera.json, scene_gt.json,
                               scene_gt_info.json
      (25 images per scene; as in BOP, train_pbr scenes are numbered from 0 and test
      scenes from 1)
    OUT/test_targets_bop19.json, OUT/camera.json
    OUT/parts.json   (built-in objects only: the parts-file entry of the mixture object)

Built-in objects (generated here with numpy, mm, model frame; each annotated with its exact
group of proper rotations, the way BOP annotates symmetries):

1. ``continuous``: a tapered cup with a flange rim at the top (surface of revolution about z,
   96 segments; the rim is only at the top, so no flip): ``symmetries_continuous`` z axis.
2. ``2-fold``: a 96 x 56 x 36 box with a centred 32 x 16 boss on top: only the half turn about
   z (the boss breaks the half turns about x and y): one ``symmetries_discrete`` matrix.
3. ``6-fold``: a hexagonal prism with a hexagonal boss on top: the five turns by k * 60 deg
   about z (the boss breaks every flip): five ``symmetries_discrete`` matrices.
4. ``mixture`` (the paper's "almost symmetric" case): a cylinder with a box knob on its side.
   Its exact symmetry group is trivial, and it is annotated with *no* symmetry (as BOP does for
   objects whose small feature breaks the symmetry, e.g. the YCB-V mug), so evaluation
   stays exact; the body is described in ``OUT/parts.json`` (a parts file for
   :mod:`symnet.symmetry`: the turns about z with the half turn about x as one extra candidate, the
   knob region ``none``) for
   SymCode to use (``symnet encode OUT`` reads it by default; ``--no-parts`` ignores it).
5. ``asymmetric``: an L-block with a notch cut from one corner: no symmetry.

Scenes: 3-8 instances per image (objects drawn with repetition), poses uniformly random in
rotation, depth t_z in 500-900 mm, spread around a cluster centre so that they occlude each
other and some are truncated by the image border; bounding spheres never intersect (no
interpenetration). T-LESS-like camera (720 x 540, fx ~ 1075, principal point as T-LESS; scaled
with the image size), one to three random lights, per-object colours (a function of the object id, the same in every dataset) jittered per image,
procedural noise/stripe backgrounds, sensor-like pixel noise. Background depth is 0 (no
measurement). Depth PNGs are uint16 with ``depth_scale`` 0.1 (mm = value * 0.1).

Ground truth follows the BOP toolkit (``calc_gt_masks.py``, ``calc_gt_info.py``): ``mask`` is
the object's silhouette alone, ``mask_visib`` the silhouette pixels whose distance is at most
15 mm behind the depth image (or where the depth image is 0); ``px_count_all`` and
``bbox_obj`` count the whole silhouette including the part outside the image (within one
image size beyond each border, as the toolkit renders it), boxes are ``[x, y, w, h]`` with the
toolkit's ``w = x_max - x_min``, ``[-1, -1, -1, -1]`` when empty; ``px_count_valid`` counts
silhouette pixels (inside the image) with non-zero depth; ``visib_fract = px_count_visib /
px_count_all``. ``test_targets_bop19.json`` lists per test image and object the number of
instances with ``visib_fract >= 0.1`` (objects with none are not listed).

Determinism: every image draws from its own generator seeded by ``(seed, split, image)`` and
every file is written by deterministic encoders, so the same arguments give a byte-identical
dataset on the same machine and driver.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import roma  # noqa: F401  (before any GL context; see symnet.render)

from symnet import bop
from symnet.render import Renderer, vertex_normals

BUILTIN_NAMES = {1: "continuous", 2: "2-fold", 3: "6-fold", 4: "mixture", 5: "asymmetric"}
IMAGES_PER_SCENE = 25
DEPTH_SCALE = 0.1
VISIB_DELTA_MM = 15.0  # BOP toolkit default for calc_gt_masks / calc_gt_info
TLESS_K_720x540 = np.array([[1075.65, 0.0, 373.07], [0.0, 1073.90, 255.72], [0.0, 0.0, 1.0]])

# --------------------------------------------------------------------------------------
# Procedural meshes


def _orient(vertices: np.ndarray, faces: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Flip faces whose winding normal points against ``outward`` (M, 3); returns faces."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("md,md->m", n, outward) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


def ring_points(n_sides: int, subdiv: int = 1) -> np.ndarray:
    """(n_sides * subdiv, 2) points of a regular polygon of circumradius 1 (a corner on +x),
    ``subdiv`` points per side spaced evenly along the straight side."""
    ang = 2.0 * np.pi * np.arange(n_sides) / n_sides
    corners = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    f = (np.arange(subdiv) / subdiv)[None, :, None]
    pts = corners[:, None] * (1 - f) + np.roll(corners, -1, axis=0)[:, None] * f
    return pts.reshape(-1, 2)


def lathe(profile: Sequence[tuple[float, float]], ring: np.ndarray, step_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Solid of revolution about z: ``profile`` (r, z) points (mm) from the axis at the bottom,
    outwards, up and back to the axis at the top; ``ring`` (S, 2) unit cross-section.

    Each profile segment is its own band of vertices (sharp edges keep sharp normals), split
    every ``step_mm``. Returns vertices (N, 3) float64 and outward-wound faces (M, 3) int64.
    """
    prof = np.asarray(profile, dtype=np.float64)
    S = len(ring)
    verts, faces, normals = [], [], []
    n0 = 0
    for (r0, z0), (r1, z1) in zip(prof[:-1], prof[1:]):
        length = math.hypot(r1 - r0, z1 - z0)
        m = max(1, math.ceil(length / step_mm))
        s = np.linspace(0.0, 1.0, m + 1)
        rows_r, rows_z = r0 + (r1 - r0) * s, z0 + (z1 - z0) * s
        idx = []  # vertex indices per row (one vertex for a row on the axis)
        for r, z in zip(rows_r, rows_z):
            if r <= 1e-9:
                verts.append(np.array([[0.0, 0.0, z]]))
                idx.append(np.full(S, n0))
                n0 += 1
            else:
                verts.append(np.column_stack([r * ring, np.full(S, z)]))
                idx.append(n0 + np.arange(S))
                n0 += S
        seg_n = np.array([z1 - z0, -(r1 - r0)])  # outward normal in the (r, z) half-plane
        for a, b in zip(idx[:-1], idx[1:]):
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            quads = [np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)]
            for q in quads:
                keep = (q[:, 0] != q[:, 1]) & (q[:, 1] != q[:, 2]) & (q[:, 0] != q[:, 2])
                faces.append(q[keep])
                mid_ring = (ring + np.roll(ring, -1, axis=0))[keep]
                mid_ring /= np.linalg.norm(mid_ring, axis=1, keepdims=True)
                normals.append(np.column_stack([seg_n[0] * mid_ring, np.full(len(mid_ring), seg_n[1])]))
    v = np.vstack(verts)
    f = np.vstack(faces).astype(np.int64)
    return v, _orient(v, f, np.vstack(normals))


def voxel_solid(boxes_add: Sequence[tuple], boxes_cut: Sequence[tuple] = (), grid_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Boundary mesh of a union of axis-aligned boxes minus others, on a ``grid_mm`` grid.

    Boxes are ``((x0, y0, z0), (x1, y1, z1))`` in mm (multiples of ``grid_mm``). Every grid
    face between a filled and an empty cell becomes two triangles (no internal faces; shared
    vertices). Returns vertices (N, 3) float64 and outward-wound faces (M, 3) int64.
    """
    allb = np.array([b for b in boxes_add], dtype=np.float64)
    lo = allb[:, 0].min(axis=0)
    hi = allb[:, 1].max(axis=0)
    shape = np.round((hi - lo) / grid_mm).astype(int)
    occ = np.zeros(shape + 2, dtype=bool)  # one empty cell of padding on each side

    def cells(box):
        a = np.round((np.asarray(box[0], np.float64) - lo) / grid_mm).astype(int) + 1
        b = np.round((np.asarray(box[1], np.float64) - lo) / grid_mm).astype(int) + 1
        return tuple(slice(a[k], b[k]) for k in range(3))

    for b in boxes_add:
        occ[cells(b)] = True
    for b in boxes_cut:
        occ[cells(b)] = False
    quads, normals = [], []
    unit = np.eye(3, dtype=int)
    for axis in range(3):
        u_ax, v_ax = [k for k in range(3) if k != axis]
        for sign in (1, -1):
            nb = np.roll(occ, -sign, axis=axis)
            face_cells = np.argwhere(occ & ~nb)  # filled cell, empty neighbour along +-axis
            base = face_cells + (unit[axis] if sign == 1 else 0)  # grid corner on that face
            q = np.stack([base, base + unit[u_ax], base + unit[u_ax] + unit[v_ax], base + unit[v_ax]], axis=1)
            quads.append(q)
            normals.append(np.tile(sign * unit[axis], (len(q), 1)))
    q = np.vstack(quads)  # (Q, 4, 3) integer grid corners
    nrm = np.vstack(normals).astype(np.float64)
    uniq, inv = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    qi = inv.reshape(-1, 4)
    f = np.vstack([qi[:, [0, 1, 2]], qi[:, [0, 2, 3]]]).astype(np.int64)
    v = (uniq - 1).astype(np.float64) * grid_mm + lo
    return v, _orient(v, f, np.vstack([nrm, nrm]))


def _merge(*meshes: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, n = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.vstack(vs), np.vstack(fs)


def _rz(deg: float) -> np.ndarray:
    """Row-major 4x4 rotation about z (exact for multiples of 30 degrees)."""
    exact = {0: (1.0, 0.0), 60: (0.5, math.sqrt(3) / 2), 120: (-0.5, math.sqrt(3) / 2), 180: (-1.0, 0.0),
             240: (-0.5, -math.sqrt(3) / 2), 300: (0.5, -math.sqrt(3) / 2), 90: (0.0, 1.0), 270: (0.0, -1.0)}
    c, s = exact.get(int(deg) % 360, (math.cos(math.radians(deg)), math.sin(math.radians(deg))))
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


KNOB_BOX_MM = ((24.0, -6.0, 8.0), (40.0, 6.0, 24.0))  # the mixture object's symmetry-breaking knob


def builtin_objects() -> dict[int, tuple[np.ndarray, np.ndarray, dict]]:
    """The five built-in objects: ``{obj_id: (vertices (N,3) float64 mm, faces (M,3) int64,
    symmetry annotation {symmetries_discrete / symmetries_continuous})}`` (see module doc)."""
    circle = ring_points(96)
    objs = {}
    v, f = lathe([(0, -40), (24, -40), (32, 30), (37, 30), (37, 36), (0, 36)], circle)
    objs[1] = (v, f, {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    v, f = voxel_solid([((-48, -28, -22), (48, 28, 14)), ((-16, -8, 14), (16, 8, 22))])
    objs[2] = (v, f, {"symmetries_discrete": [_rz(180).reshape(-1).tolist()]})
    v, f = lathe([(0, -25), (34, -25), (34, 15), (16, 15), (16, 25), (0, 25)], ring_points(6, 8))
    objs[3] = (v, f, {"symmetries_discrete": [_rz(60 * k).reshape(-1).tolist() for k in range(1, 6)]})
    body = lathe([(0, -40), (28, -40), (28, 40), (0, 40)], circle)
    knob = voxel_solid([KNOB_BOX_MM])
    v, f = _merge(body, knob)
    objs[4] = (v, f, {})
    v, f = voxel_solid([((-40, -18, -30), (40, 18, -6)), ((-40, -18, -6), (-14, 18, 30))],
                       [((10, 6, -16), (40, 18, -6))])
    v = v - (v.min(axis=0) + v.max(axis=0)) / 2  # centre the bounding box
    objs[5] = (v, f, {})
    return objs


def builtin_parts() -> dict:
    """Parts-file content (:mod:`symnet.symmetry` format) for the built-in mixture object 4."""
    lo, hi = KNOB_BOX_MM
    # the body is a plain cylinder: the turns about z and the half turn about x (its flip). Without the
    # flip SymCode's first bit split the body into top and bottom, which only the knob tells apart: on
    # the demos' fresh crops it stayed at 0.34-0.37 (BENCHMARKS "Where the codes stay at chance")
    flip_x = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]
    return {"4": {"symmetries": {"continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], "discrete": [flip_x]},
                  "regions": [{"name": "knob", "box": {"min": [lo[0] - 4.5, lo[1] - 0.5, lo[2] - 0.5],
                                                       "max": [hi[0] + 0.5, hi[1] + 0.5, hi[2] + 0.5]},
                               "assign": "none"}]}}


def model_info(vertices: np.ndarray, symmetry: dict) -> dict:
    """A models_info entry: exact diameter (largest vertex distance, over the convex hull),
    bounding box ``min_*``/``size_*`` (mm), and the symmetry annotation."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, np.float64)
    hull = v[ConvexHull(v).vertices]
    d2 = ((hull[:, None, :] - hull[None, :, :]) ** 2).sum(-1)
    lo, hi = v.min(axis=0), v.max(axis=0)
    info = {"diameter": float(np.sqrt(d2.max()))}
    for k, a in enumerate("xyz"):
        info[f"min_{a}"] = float(lo[k])
    for k, a in enumerate("xyz"):
        info[f"size_{a}"] = float(hi[k] - lo[k])
    info.update(symmetry)
    return info


def write_builtin_models(models_dir: str | os.PathLike, obj_ids: Sequence[int] | None = None) -> dict[int, dict]:
    """Write built-in objects as ``obj_XXXXXX.ply`` + ``models_info.json``; returns the infos."""
    objs = builtin_objects()
    ids = sorted(objs) if obj_ids is None else list(obj_ids)
    bad = [i for i in ids if i not in objs]
    if bad:
        raise ValueError(f"unknown built-in object id {bad[0]}; built-in ids are {sorted(objs)} ({BUILTIN_NAMES})")
    models_dir = Path(models_dir)
    infos = {}
    for i in ids:
        v, f, sym = objs[i]
        v32 = np.round(v, 6).astype(np.float32)
        path = models_dir / f"obj_{i:06d}.ply"
        bop.save_ply(path, v32, f, normals=vertex_normals(v32, f))
        infos[i] = model_info(bop.load_ply(path)[0], sym)  # of the vertices as written
    bop.save_models_info(models_dir / "models_info.json", infos)
    return infos


def copy_bop_models(src_dir: str | os.PathLike, dst_dir: str | os.PathLike,
                    obj_ids: Sequence[int] | None = None) -> dict[int, dict]:
    """Copy the PLYs and models_info entries (annotations unchanged) of a BOP models folder."""
    src_dir, dst_dir = Path(src_dir), Path(dst_dir)
    info = bop.load_models_info(src_dir / "models_info.json")
    ids = sorted(info) if obj_ids is None else list(obj_ids)
    for i in ids:  # every check before the first copy: an error leaves nothing behind
        if i not in info:
            raise ValueError(f"{src_dir / 'models_info.json'}: unknown obj_id {i} (have {sorted(info)})")
        # read, not only found: a bad mesh failed on the copy, naming it, after the dataset was begun
        bop.load_ply(src_dir / f"obj_{i:06d}.ply")
    for i in ids:
        src = src_dir / f"obj_{i:06d}.ply"
        bop.atomic_write_bytes(dst_dir / src.name, src.read_bytes())
    sel = {i: info[i] for i in ids}
    bop.save_models_info(dst_dir / "models_info.json", sel)
    return sel


# --------------------------------------------------------------------------------------
# Scenes


def camera_matrix(width: int, height: int) -> np.ndarray:
    """(3, 3) T-LESS-like intrinsics (the Primesense camera) scaled to ``width`` x ``height``."""
    K = TLESS_K_720x540.copy()
    K[0] *= width / 720.0
    K[1] *= height / 540.0
    return K


def background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 procedural background: multi-octave colour noise or noisy stripes."""
    import cv2

    kind = rng.integers(3)
    img = np.zeros((height, width, 3), np.float32)
    if kind < 2:  # value noise, three octaves
        for cells, amp in ((4, 1.0), (16, 0.5), (64, 0.25)):
            g = rng.random((cells * height // width + 2, cells + 2, 3)).astype(np.float32)
            img += amp * cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)
        img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    else:  # stripes / checker of two random colours
        c0, c1 = rng.random(3), rng.random(3)
        period = rng.uniform(8, 64)
        ang = rng.uniform(0, np.pi)
        vv, uu = np.mgrid[0:height, 0:width].astype(np.float32)
        s = np.sin((uu * np.cos(ang) + vv * np.sin(ang)) * (2 * np.pi / period))
        if rng.random() < 0.5:
            s = s * np.sin((-uu * np.sin(ang) + vv * np.cos(ang)) * (2 * np.pi / period))
        a = (s > 0).astype(np.float32)[..., None]
        img = a * c0 + (1 - a) * c1
    img *= rng.uniform(0.4, 1.0, size=3).astype(np.float32)
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def sample_poses(rng: np.random.Generator, radii: np.ndarray, K: np.ndarray, width: int, height: int,
                 z_range: tuple[float, float] = (500.0, 900.0)) -> tuple[np.ndarray, np.ndarray]:
    """Poses of instances with bounding-sphere radii ``radii`` (n,) mm: R (n, 3, 3), t (n, 3).

    Centres are placed by :func:`place_centres` around a random cluster centre (uniform in the
    middle 40% of the image in each direction); rotations are uniform.
    """
    from symnet.geometry import random_rotation

    centre = np.array([rng.uniform(0.3, 0.7) * width, rng.uniform(0.3, 0.7) * height])
    ts = place_centres(rng, radii, centre, K, width, height, z_range)
    return random_rotation(rng, len(radii)), ts


def place_centres(rng: np.random.Generator, radii: np.ndarray, centre_px: np.ndarray, K: np.ndarray,
                  width: int, height: int, z_range: tuple[float, float] = (500.0, 900.0),
                  placed: list[tuple[float, np.ndarray]] = ()) -> np.ndarray:
    """Camera-frame centres t (n, 3) mm of instances with bounding-sphere radii ``radii`` (n,) mm.

    Each centre projects to ``centre_px`` (2,) px plus N(0, 0.22 x width) px in each direction
    (clipped to 5% beyond the image, so that instances overlap and some leave it), at a depth
    uniform in ``z_range``; a placement whose sphere meets an earlier one, or one of ``placed``
    ((radius mm, t (3,) mm) pairs already in the scene), is drawn again (up to 200 times).
    """
    Kinv = np.linalg.inv(K)
    occupied = [(float(r), np.asarray(t, float)) for r, t in placed]
    ts: list[np.ndarray] = []
    for r_i in np.asarray(radii, float):
        for _ in range(200):
            uv = centre_px + rng.normal(0.0, 0.22 * width, size=2)
            uv = np.clip(uv, [-0.05 * width, -0.05 * height], [1.05 * width, 1.05 * height])
            z = rng.uniform(*z_range)
            t = z * (Kinv @ np.array([uv[0], uv[1], 1.0]))
            if all(np.linalg.norm(t - tj) >= r_i + rj for rj, tj in occupied):
                break
        occupied.append((r_i, t))
        ts.append(t)
    return np.array(ts).reshape(len(ts), 3)


def _bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP toolkit ``calc_2d_bbox``: ``[x_min, y_min, x_max - x_min, y_max - y_min]``."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


def _full_silhouette(renderer: Renderer, key: int, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                     vertices: np.ndarray, width: int, height: int) -> tuple[int, list[int]]:
    """(px_count_all, bbox_obj) of an instance that leaves the image: its silhouette rendered
    on the same pixel grid over the toolkit's area, one image size beyond each border."""
    uv = (vertices @ R.T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    u0 = int(np.clip(np.floor(uv[:, 0].min()) - 2, -width, 2 * width - 1))
    v0 = int(np.clip(np.floor(uv[:, 1].min()) - 2, -height, 2 * height - 1))
    u1 = int(np.clip(np.ceil(uv[:, 0].max()) + 2, -width, 2 * width - 1))
    v1 = int(np.clip(np.ceil(uv[:, 1].max()) + 2, -height, 2 * height - 1))
    w = -(-(u1 - u0 + 1) // 64) * 64  # round up: fewer framebuffer sizes
    h = -(-(v1 - v0 + 1) // 64) * 64
    Kc = K.copy()
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    m = renderer.render([(key, R, t)], Kc, width=w, height=h, modes=("mask",)).amodal_masks[0]
    m = m[: v1 - v0 + 1, : u1 - u0 + 1]
    ys, xs = np.nonzero(m)
    return int(len(xs)), _bbox(xs + u0, ys + v0)


def gt_info_and_masks(renderer: Renderer, instances: list[tuple[int, np.ndarray, np.ndarray]],
                      K: np.ndarray, width: int, height: int, inst_depth_mm: np.ndarray,
                      depth_image_mm: np.ndarray, vertices: dict[int, np.ndarray]) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """BOP toolkit ground truth of one image (module doc): ``(gt_info list, amodal masks (n,H,W)
    bool, visible masks (n,H,W) bool)``. ``inst_depth_mm`` (n, H, W): each instance's depth
    alone; ``depth_image_mm`` (H, W): the depth image as written (quantised)."""
    ray_len = _ray_lengths(K, width, height)
    dist_im = depth_image_mm.astype(np.float32) * ray_len
    infos, amodal, visib = [], inst_depth_mm > 0, np.zeros(inst_depth_mm.shape, bool)
    for i, (key, R, t) in enumerate(instances):
        dist_gt = inst_depth_mm[i] * ray_len
        visib[i] = amodal[i] & ((dist_gt - dist_im <= VISIB_DELTA_MM) | (dist_im == 0))
        m = amodal[i]
        leaves = m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any() or not m.any()
        if leaves:  # (partly) outside the image: count the whole silhouette
            px_all, bbox_obj = _full_silhouette(renderer, key, R, t, K, vertices[key], width, height)
        else:
            ys, xs = np.nonzero(m)
            px_all, bbox_obj = int(len(xs)), _bbox(xs, ys)
        ys, xs = np.nonzero(visib[i])
        px_visib = int(len(xs))
        infos.append({
            "bbox_obj": bbox_obj,
            "bbox_visib": _bbox(xs, ys),
            "px_count_all": px_all,
            "px_count_valid": int(np.count_nonzero(dist_im[m] > 0)),
            "px_count_visib": px_visib,
            "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
        })
    return infos, amodal, visib


def object_colour(obj_id: int) -> np.ndarray:
    """(3,) base RGB in [0.25, 0.95] of an object: a function of its id only.

    An object's colour is a property of the object, like its shape: datasets made with other
    seeds (a fresh test set) show the same objects, not recoloured ones. (Before, the colour
    was drawn from the dataset seed, so a network that used colour to tell objects apart failed
    on every other seed's images: amodal IoU 0.04 for object 5 on a seed-4242 test set.)"""
    return np.random.default_rng([int(obj_id), 7]).uniform(0.25, 0.95, size=3)


def render_image(renderer: Renderer, rng: np.random.Generator, obj_ids: Sequence[int],
                 radii: dict[int, float], colours: dict[int, np.ndarray], K: np.ndarray,
                 width: int, height: int, n_range: tuple[int, int] = (3, 8)) -> dict:
    """One synthetic image: ``{instances, rgb (H,W,3) uint8, depth_mm (H,W) float32,
    inst_depth_mm (n,H,W) float32}`` with instances ``(obj_id, R, t_mm)``."""
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    ids = rng.choice(np.asarray(obj_ids), size=n, replace=True)
    Rs, ts = sample_poses(rng, np.array([radii[i] for i in ids]), K, width, height)
    instances = [(int(i), R, t) for i, R, t in zip(ids, Rs, ts)]
    n_lights = int(rng.integers(1, 4))
    lights = rng.normal(size=(n_lights, 3))
    lights[:, 2] = -np.abs(lights[:, 2]) - 0.5  # from the camera's side
    cols = [np.clip(colours[int(i)] + rng.normal(0, 0.04, 3), 0, 1) for i in ids]
    out = renderer.render(instances, K, width=width, height=height, modes=("depth", "mask", "rgb"),
                          light_dirs=lights, obj_colors=cols, ambient=float(rng.uniform(0.2, 0.45)))
    img = background(rng, height, width)
    fg = out.inst_index >= 0
    img[fg] = out.rgb[fg]
    noisy = img.astype(np.float32) + 2.0 * rng.standard_normal(size=img.shape, dtype=np.float32)
    rgb = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
    return {"instances": instances, "rgb": rgb, "depth_mm": out.depth_mm, "inst_depth_mm": out.inst_depth_mm}


def _save_rgb_png(path: Path, rgb: np.ndarray) -> None:
    """RGB PNG via OpenCV, zlib level 1 with run-length strategy: noisy synthetic images barely
    compress, and this is about 4x faster than PIL's default and smaller (deterministic)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    bop.atomic_write_bytes(path, buf.tobytes())


def _ray_lengths(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 |K^-1 (u, v, 1)|: camera depth -> distance along the pixel's ray."""
    vv, uu = np.mgrid[0:height, 0:width]
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ np.linalg.inv(K).T
    return np.linalg.norm(rays, axis=-1).astype(np.float32)


@dataclass(frozen=True)
class SceneJob:
    """One scene of a split to write: ``n_images`` is the split's image count (the scene holds
    images ``scene_index * 25 ..`` of it), scenes numbered from ``first_scene``."""

    split: str
    split_index: int
    scene_index: int
    first_scene: int
    n_images: int


def scene_jobs(split: str, split_index: int, n_images: int, first_scene: int = 0) -> list[SceneJob]:
    return [SceneJob(split, split_index, k, first_scene, n_images) for k in range(-(-n_images // IMAGES_PER_SCENE))]


class SceneWriter:
    """Renders and writes scenes of the dataset at ``root`` (its models folder already written);
    one per process, each with its own renderer (GL context)."""

    def __init__(self, root: str | os.PathLike, obj_ids: Sequence[int], width: int, height: int, seed: int):
        self.root, self.ids, self.width, self.height, self.seed = Path(root), list(obj_ids), width, height, seed
        models = bop.load_object_models(self.root / "models", self.ids)
        self.K = camera_matrix(width, height)
        self.renderer = Renderer(width, height)
        for i, m in models.items():
            self.renderer.add_model(i, m.vertices, m.faces)
        self.colours = {int(i): object_colour(i) for i in self.ids}
        self.radii = {i: float(np.linalg.norm(m.vertices.astype(np.float64), axis=1).max()) for i, m in models.items()}
        self.verts = {i: m.vertices.astype(np.float64) for i, m in models.items()}

    def __call__(self, job: SceneJob) -> list[dict]:
        """Write the scene; returns its test targets. An image's content depends on its index in
        the split, not on the scene numbering or on which process writes it."""
        scene_id = job.first_scene + job.scene_index
        d = self.root / job.split / f"{scene_id:06d}"
        K, width, height = self.K, self.width, self.height
        cams, gts, infos, targets = {}, {}, {}, []
        first = job.scene_index * IMAGES_PER_SCENE
        for im_id in range(min(IMAGES_PER_SCENE, job.n_images - first)):
            rng = np.random.default_rng([self.seed, job.split_index, first + im_id])
            im = render_image(self.renderer, rng, self.ids, self.radii, self.colours, K, width, height)
            depth_q = np.round(im["depth_mm"].astype(np.float64) / DEPTH_SCALE)
            depth_written = (depth_q * DEPTH_SCALE).astype(np.float32)
            info, amodal, visib = gt_info_and_masks(self.renderer, im["instances"], K, width, height,
                                                    im["inst_depth_mm"], depth_written, self.verts)
            _save_rgb_png(d / "rgb" / f"{im_id:06d}.png", im["rgb"])
            bop.save_depth(d / "depth" / f"{im_id:06d}.png", im["depth_mm"], DEPTH_SCALE)
            for gt_id in range(len(im["instances"])):
                bop.save_mask(d / "mask" / f"{im_id:06d}_{gt_id:06d}.png", amodal[gt_id])
                bop.save_mask(d / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", visib[gt_id])
            cams[im_id] = {"cam_K": K, "depth_scale": DEPTH_SCALE}
            gts[im_id] = [{"obj_id": o, "cam_R_m2c": R, "cam_t_m2c": t} for o, R, t in im["instances"]]
            infos[im_id] = info
            counts: dict[int, int] = {}
            for (o, _, _), inf in zip(im["instances"], info):
                if inf["visib_fract"] >= 0.1:
                    counts[o] = counts.get(o, 0) + 1
            targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": c}
                        for o, c in sorted(counts.items())]
        bop.save_scene_camera(d / "scene_camera.json", cams)
        bop.save_scene_gt(d / "scene_gt.json", gts)
        bop.save_scene_gt_info(d / "scene_gt_info.json", infos)
        return targets


_WRITER: SceneWriter | None = None


def _writer_init(args: tuple) -> None:
    global _WRITER
    _WRITER = SceneWriter(*args)


def _writer_run(job: SceneJob) -> list[dict]:
    return _WRITER(job)


def write_scenes(jobs: list[SceneJob], writer_args: tuple, workers: int = 1) -> list[list[dict]]:
    """Run :class:`SceneWriter` (built from ``writer_args``) on ``jobs``, in this process or in
    ``workers`` fresh ones (:func:`symnet.render.map_in_fresh_processes`, each its own GL
    context); returns each job's targets, in order."""
    if not jobs:  # no GL context for a split without images
        return []
    if workers <= 1 or len(jobs) <= 1:
        writer = SceneWriter(*writer_args)
        return [writer(j) for j in jobs]
    from symnet.render import map_in_fresh_processes

    return list(map_in_fresh_processes(_writer_run, jobs, min(int(workers), len(jobs)), _writer_init, (writer_args,)))


DATASET_ENTRIES = ("models", "train_pbr", "test", "camera.json", "parts.json", "test_targets_bop19.json")


def make_dataset(out_dir: str | os.PathLike, models_dir: str | os.PathLike | None = None,
                 obj_ids: Sequence[int] | None = None, n_train: int = 50, n_test: int = 10,
                 seed: int = 0, width: int = 720, height: int = 540, verbose: bool = False,
                 workers: int = 1) -> Path:
    """Write a synthetic BOP dataset to ``out_dir`` (module doc) and return its path.

    ``models_dir``: a BOP models folder (its PLYs and ``models_info.json`` annotations are
    copied); default: the built-in objects 1-5. ``obj_ids``: a subset (default all).
    ``n_train``/``n_test``: images in ``train_pbr``/``test`` (25 per scene; ``train_pbr``
    scenes numbered from 0, ``test`` scenes from 1, as in BOP). ``workers`` > 1 writes the
    scenes in that many spawned processes. Same arguments, same bytes, for any ``workers``.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if n_train < 0 or n_test < 0:
        raise ValueError(f"image counts must be >= 0, got n_train={n_train}, n_test={n_test}")
    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16x16, got {width}x{height}")
    if seed < 0:  # numpy takes no negative seed: it failed after the models were written
        raise ValueError(f"seed must be >= 0, got {seed}")
    if obj_ids is not None and len(obj_ids) == 0:
        raise ValueError("obj_ids: give at least one object id")
    root = Path(out_dir)
    held = [n for n in DATASET_ENTRIES if (root / n).exists()]
    if held:
        raise ValueError(f"{root}: already holds {', '.join(held)}: a dataset written here would leave the old "
                         f"files beside the new ones; give a new or empty folder")
    t0 = time.perf_counter()
    if models_dir is None:
        infos = write_builtin_models(root / "models", obj_ids)
        ids = sorted(infos)
        if 4 in ids:
            bop.save_json(root / "parts.json", builtin_parts())
    else:
        infos = copy_bop_models(models_dir, root / "models", obj_ids)
        ids = sorted(infos)
    K = camera_matrix(width, height)
    bop.save_json(root / "camera.json", {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": DEPTH_SCALE,
                                         "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                                         "height": int(height), "width": int(width)})
    # BOP numbers test scenes from 1 (the toolkit hard-codes e.g. T-LESS's test scene ids);
    # train_pbr scenes from 0, as BOP's PBR splits do
    jobs = scene_jobs("train_pbr", 0, n_train) + scene_jobs("test", 1, n_test, first_scene=1)
    results = write_scenes(jobs, (str(root), ids, width, height, seed), workers)
    targets = [t for job, r in zip(jobs, results) if job.split == "test" for t in r]
    bop.save_test_targets(root / "test_targets_bop19.json", targets)
    if verbose:
        dt = time.perf_counter() - t0
        print(f"synth: {n_train + n_test} images in {dt:.1f} s ({(n_train + n_test) / max(dt, 1e-9):.2f} images/s)")
    return root
