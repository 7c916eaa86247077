"""BOP 2019 pose evaluation (VSD, MSSD, MSPD, AR), reimplemented from the protocol.

The protocol (Hodan et al., BOP challenge 2019/2020), as reproduced on the fixture in
``../shared/data/bop_fixture`` to the toolkit's values:

* Errors, for every evaluated estimate against every GT instance of the same object in the
  image (valid or not):

  - VSD: per tau, on the estimate's and the GT's rendered depth and the test depth image
    (``delta`` mm visibility tolerance, step cost, normalised by the object diameter).
    Short-cut: 1.0 for every tau, without rendering, when the image projections of the two
    bounding spheres (radius = diameter / 2) do not overlap.
  - MSSD (mm): maximum vertex distance, minimised over the symmetry transformations.
    Short-cut: +inf when ``||t_est - t_gt|| >= diameter``.
  - MSPD (px): maximum vertex projection distance, minimised over the symmetries.

* Scoring, per (scene, image, object) target with ``inst_count`` instances:

  - only the ``inst_count`` highest-scored estimates are evaluated (``n_top = -1``);
  - only the ``inst_count`` most visible GT instances (``visib_fract``) are valid
    (``visib_gt_min = -1``);
  - greedy matching in order of decreasing score: each estimate is matched to the not yet
    matched valid GT instance with the lowest error that is strictly below the threshold;
  - errors are normalised before the threshold: VSD as is, MSSD / diameter,
    MSPD * 640 / image width.

* Recall = matched valid GT instances / sum of ``inst_count``; AR_VSD is the mean recall
  over 10 taus x 10 thresholds (0.05..0.5), AR_MSSD over 10 thresholds (0.05..0.5 of the
  diameter), AR_MSPD over 10 thresholds (5..50 px); AR = mean of the three.

Pixel convention of the VSD depth renders: the BOP toolkit's renderer samples pixel
``(i, j)`` at image coordinates ``(i + 0.5, j + 0.5)`` of its ``K`` (GL window coordinates
equal ``K @ x / z``), while ``symnet.render`` samples pixel ``(i, j)`` at ``(i, j)``. To
reproduce the toolkit, VSD renders with ``cx - 0.5, cy - 0.5`` (see :func:`_toolkit_render_K`);
the distance images use integer pixel coordinates, as the toolkit's do.

Besides the BOP numbers, :func:`evaluate` reports the paper's Table I figure (recall of
``e_VSD < 0.3`` with tau = 20 mm, not normalised, delta as for BOP), per object and averaged
by symmetry type, and the ADD(-S) recall at 0.1 diameter (ADI for objects with symmetries).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from symnet import bop
from symnet.geometry import project_points, transform_points

# --------------------------------------------------------------------------------------
# Settings (the BOP toolkit's eval_bop19_pose.py defaults)

VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter (normalized_by_diameter)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # px at image width 640
MAX_SYM_DISC_STEP = 0.01
# VSD visibility tolerance delta (mm) per BOP dataset; 15 mm for any other dataset.
VSD_DELTA_MM = {"lm": 15.0, "lmo": 15.0, "tless": 15.0, "tudl": 15.0, "tyol": 15.0,
                "ruapc": 15.0, "icmi": 15.0, "icbin": 15.0, "hb": 15.0, "ycbv": 15.0,
                "hope": 15.0, "itodd": 5.0}
VSD_DELTA_DEFAULT_MM = 15.0
# The paper's Table I: recall of e_VSD < 0.3 with tau = 20 mm (absolute).
PAPER_VSD_TAU_MM = 20.0
PAPER_VSD_THRESHOLD = 0.3
ADDS_THRESHOLD = 0.1  # fraction of the diameter
REFERENCE_WIDTH_PX = 640.0  # MSPD thresholds are for a 640 px wide image


def vsd_delta_mm(dataset_name: str) -> float:
    """The BOP VSD delta (mm) of a dataset by its folder name (15 mm when unknown)."""
    return VSD_DELTA_MM.get(dataset_name.lower(), VSD_DELTA_DEFAULT_MM)


def th_key(x: float) -> str:
    """Threshold / tau key as the toolkit formats it: ``'%.3f'``."""
    return f"{float(x):.3f}"


# --------------------------------------------------------------------------------------
# Single-pose errors over plain arrays


def _f64(a: Any, shape: tuple[int, ...]) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).reshape(shape)


def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotation error (deg): ``acos(clip((trace(R_est R_gt^-1) - 1) / 2, -1, 1))``.

    R_est, R_gt: (3, 3) rotation matrices (model-to-camera).
    """
    R_est, R_gt = _f64(R_est, (3, 3)), _f64(R_gt, (3, 3))
    cos = float(0.5 * (np.trace(R_est @ np.linalg.inv(R_gt)) - 1.0))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translation error (mm): ``||t_gt - t_est||_2``; t: (3,) mm."""
    return float(np.linalg.norm(_f64(t_gt, (3,)) - _f64(t_est, (3,))))


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
        pts: np.ndarray) -> float:
    """ADD (mm): ``mean_x ||(R_est x + t_est) - (R_gt x + t_gt)||`` over model points x (N, 3) mm."""
    d = transform_points(pts, R_est, t_est) - transform_points(pts, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
        pts: np.ndarray) -> float:
    """ADI / ADD-S (mm): ``mean_{x_gt} min_{x_est} ||x_gt - x_est||`` where ``x_gt = R_gt x + t_gt``
    and ``x_est = R_est x + t_est`` range over the transformed model points (N, 3) mm."""
    from scipy.spatial import cKDTree

    p_est = transform_points(pts, R_est, t_est)
    p_gt = transform_points(pts, R_gt, t_gt)
    dist, _ = cKDTree(p_est).query(p_gt, k=1, workers=-1)
    return float(dist.mean())


def _sym_gt_poses(R_gt: np.ndarray, t_gt: np.ndarray, sym_R: np.ndarray,
                  sym_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GT pose composed with every symmetry S: ``(R_gt S_R, R_gt S_t + t_gt)``; (K,3,3), (K,3)."""
    R_gt, t_gt = _f64(R_gt, (3, 3)), _f64(t_gt, (3,))
    sym_R = np.asarray(sym_R, dtype=np.float64).reshape(-1, 3, 3)
    sym_t = np.asarray(sym_t, dtype=np.float64).reshape(-1, 3)
    return R_gt @ sym_R, sym_t @ R_gt.T + t_gt


_CHUNK_ELEMS = 1 << 22  # symmetries x points per block: bounds memory for big models


def _max_sq_distances(x_est: np.ndarray, pts: np.ndarray, Rs: np.ndarray, ts: np.ndarray,
                      K: np.ndarray | None) -> np.ndarray:
    """``max_n ||x_est[n] - f(Rs[k] pts[n] + ts[k])||^2`` for every k: (k,) float64; blocks of
    symmetries ((k, N, 3) float64 at a time, k * N <= 4M)."""
    step = max(1, _CHUNK_ELEMS // max(1, len(pts)))
    out = np.empty(len(Rs))
    for i in range(0, len(Rs), step):
        x_gt = transform_points(pts, Rs[i:i + step], ts[i:i + step])  # (k, N, 3)
        if K is not None:
            x_gt = project_points(x_gt, K)
        x_gt -= x_est[None]
        out[i:i + step] = np.einsum("kni,kni->kn", x_gt, x_gt).max(axis=1)  # squared: sqrt is monotone
    return out


def _min_max_distance(x_est: np.ndarray, pts: np.ndarray, Rs: np.ndarray, ts: np.ndarray,
                      K: np.ndarray | None) -> float:
    """``min_k max_n ||x_est[n] - f(Rs[k] pts[n] + ts[k])||`` with f = identity (K None) or
    the projection by K; x_est (N, 3) camera points or (N, 2) pixels.

    Exact, with pruning: the maximum over a fixed subset of ~512 points is a lower bound of the
    maximum over all of them, so the symmetries are evaluated in full in the order of their
    bounds, and the search stops at the first bound that is not below the best full value. A
    continuous symmetry discretised into hundreds of rotations then costs a few full passes.
    """
    stride = len(pts) // 512
    if stride <= 1:  # a small model: the bounds would be the full maxima already
        return math.sqrt(float(_max_sq_distances(x_est, pts, Rs, ts, K).min()))
    lower = _max_sq_distances(x_est[::stride], pts[::stride], Rs, ts, K)
    order = np.argsort(lower, kind="stable")
    block = max(1, min(16, _CHUNK_ELEMS // max(1, len(pts))))
    best_sq = math.inf
    for i in range(0, len(order), block):
        ks = order[i:i + block]
        ks = ks[lower[ks] < best_sq]
        if not len(ks):
            break  # sorted bounds: none of the rest can be below the best either
        best_sq = min(best_sq, float(_max_sq_distances(x_est, pts, Rs[ks], ts[ks], K).min()))
    return math.sqrt(best_sq)


def mssd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
         pts: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray) -> float:
    """MSSD (mm): ``min_S max_x ||(R_est x + t_est) - (R_gt (S_R x + S_t) + t_gt)||``.

    pts: (N, 3) model points mm; sym_R (K, 3, 3), sym_t (K, 3) mm: the object's symmetry
    transformations (model frame, identity included), e.g. ``ObjectModel.sym_transforms``.
    Vectorised over symmetries and points.
    """
    pts = np.asarray(pts, dtype=np.float64)
    Rs, ts = _sym_gt_poses(R_gt, t_gt, sym_R, sym_t)
    return _min_max_distance(transform_points(pts, R_est, t_est), pts, Rs, ts, None)


def mspd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
         K: np.ndarray, pts: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray) -> float:
    """MSPD (px): ``min_S max_x ||proj(R_est x + t_est) - proj(R_gt (S_R x + S_t) + t_gt)||``.

    ``proj(p) = (K p)[:2] / (K p)[2]`` with K (3, 3) px; pts (N, 3) mm; symmetries as in
    :func:`mssd`. Raw pixels (not rescaled to a 640 px wide image).
    """
    pts = np.asarray(pts, dtype=np.float64)
    Rs, ts = _sym_gt_poses(R_gt, t_gt, sym_R, sym_t)
    uv_est = project_points(pts, K, R_est, t_est)
    return _min_max_distance(uv_est, pts, Rs, ts, _f64(K, (3, 3)))


def sphere_projections_overlap(t_est: np.ndarray, t_gt: np.ndarray, radius: float) -> bool:
    """Whether the image projections of two spheres (centres t (3,) mm, ``radius`` mm) overlap,
    approximately as the toolkit decides it: in normalised image coordinates the centres
    ``t[:2] / t[2]`` are closer than ``radius (1 / z_est + 1 / z_gt)``."""
    t_est, t_gt = _f64(t_est, (3,)), _f64(t_gt, (3,))
    with np.errstate(divide="ignore", invalid="ignore"):  # an estimate at z = 0 overlaps nothing (NaN < x is False)
        dist = np.linalg.norm(t_est[:2] / t_est[2] - t_gt[:2] / t_gt[2])
        return bool(dist < radius * (1.0 / t_est[2] + 1.0 / t_gt[2]))


def depth_to_dist(depth_mm: np.ndarray, K: np.ndarray, rows: np.ndarray | None = None,
                  cols: np.ndarray | None = None) -> np.ndarray:
    """Distance (mm) from the camera centre of the points seen in a depth image.

    depth_mm: (H, W) camera z (mm), 0 = none; returns (H, W) float64
    ``sqrt(X^2 + Y^2 + z^2)`` with ``X = (u - cx) z / fx``, ``Y = (v - cy) z / fy`` at
    integer pixel coordinates (u = column, v = row), as the toolkit computes it. With
    ``rows``/``cols`` (P,) only those pixels: (P,) values of ``depth_mm[rows, cols]``.
    """
    K = _f64(K, (3, 3))
    if rows is None:
        h, w = depth_mm.shape
        cols, rows = np.meshgrid(np.arange(w), np.arange(h))
        z = depth_mm
    else:
        z = depth_mm[rows, cols]
    x = np.multiply(cols - K[0, 2], z) * (1.0 / K[0, 0])
    y = np.multiply(rows - K[1, 2], z) * (1.0 / K[1, 1])
    return np.sqrt(x ** 2 + y ** 2 + z.astype(np.float64) ** 2)


def vsd_from_depths(depth_est_mm: np.ndarray, depth_gt_mm: np.ndarray, depth_test_mm: np.ndarray,
                    K: np.ndarray, delta: float, taus: Sequence[float],
                    normalized_by_diameter: bool, diameter: float,
                    cost: str = "step") -> list[float]:
    """VSD (one value per tau) from rendered depths of the estimate and the GT.

    depth_*_mm: (H, W) camera z in mm (float32; 0 = no surface); depth_test_mm is the test
    image's depth; K (3, 3). All of it in distance-from-camera images (:func:`depth_to_dist`):

    * ``visib_gt = (d_gt - d_test <= delta or d_test == 0) and d_gt > 0``
    * ``visib_est = ((d_est - d_test <= delta or d_test == 0) and d_est > 0)
      or (visib_gt and d_est > 0)``
    * on ``inter = visib_gt & visib_est``: ``c = |d_gt - d_est|`` (/ diameter if
      ``normalized_by_diameter``); step cost ``c >= tau``, 'tlinear' cost ``min(1, c / tau)``
    * ``e = (sum cost + |union| - |inter|) / |union|``, 1.0 when the union is empty.

    Differences ``d - d_test`` are taken in float32, as in the toolkit.
    """
    if cost not in ("step", "tlinear"):
        raise ValueError(f"VSD cost must be 'step' or 'tlinear', got {cost!r}")
    depth_est_mm = np.asarray(depth_est_mm)
    depth_gt_mm = np.asarray(depth_gt_mm)
    depth_test_mm = np.asarray(depth_test_mm)
    if not (depth_est_mm.shape == depth_gt_mm.shape == depth_test_mm.shape):
        raise ValueError(f"VSD: depth images differ in size: est {depth_est_mm.shape}, "
                         f"gt {depth_gt_mm.shape}, test {depth_test_mm.shape}")
    # Only pixels covered by either render can be visible: work on those alone.
    rows, cols = np.nonzero((depth_est_mm > 0) | (depth_gt_mm > 0))
    d_est = depth_to_dist(depth_est_mm, K, rows, cols)
    d_gt = depth_to_dist(depth_gt_mm, K, rows, cols)
    d_test = depth_to_dist(depth_test_mm, K, rows, cols)
    d_test32 = d_test.astype(np.float32)
    no_test = d_test == 0
    visib_gt = ((d_gt.astype(np.float32) - d_test32 <= delta) | no_test) & (d_gt > 0)
    visib_est = ((d_est.astype(np.float32) - d_test32 <= delta) | no_test) & (d_est > 0)
    visib_est |= visib_gt & (d_est > 0)
    inter = visib_gt & visib_est
    n_union = int((visib_gt | visib_est).sum())
    n_comp = n_union - int(inter.sum())
    dists = np.abs(d_gt[inter] - d_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    out = []
    for tau in taus:
        if n_union == 0:
            out.append(1.0)
            continue
        if cost == "step":
            c = float(np.count_nonzero(dists >= tau))
        else:
            c = float(np.minimum(dists / tau, 1.0).sum())
        out.append((c + n_comp) / float(n_union))
    return out


def _toolkit_render_K(K: np.ndarray) -> np.ndarray:
    """Intrinsics that make ``symnet.render`` (pixel (i, j) sampled at (i, j)) sample the
    image points the BOP toolkit's renderer samples, (i + 0.5, j + 0.5): cx, cy - 0.5."""
    K2 = _f64(K, (3, 3)).copy()
    K2[0, 2] -= 0.5
    K2[1, 2] -= 0.5
    return K2


class _VsdRenderer:
    """Depth renders for VSD with ``symnet.render`` in the toolkit's pixel convention, one
    renderer for every image, every face drawn (no back-face culling: the toolkit draws them
    all); GT renders cached per (scene, image, gt_id) for the current image only: a GT render
    of another image drops the cache, and :meth:`end_image` frees it (bounded memory however
    many images are evaluated). ``meshes``: key -> (vertices, faces)."""

    def __init__(self, meshes: dict[Any, tuple[np.ndarray, np.ndarray]]):
        self.meshes = dict(meshes)
        self._renderer = None
        self._keys: dict[Any, int] = {}
        self._gt_cache: dict[tuple[int, int, int], np.ndarray] = {}
        self._gt_image: tuple[int, int] | None = None

    def depth(self, key: Any, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
              height: int) -> np.ndarray:
        """(H, W) float32 camera z (mm) of mesh ``key`` at pose (R (3,3), t (3,) mm)."""
        if self._renderer is None:
            from symnet.render import Renderer

            self._renderer = Renderer(width, height, cull_back_faces=False)
        if key not in self._keys:
            self._keys[key] = len(self._keys)
            self._renderer.add_model(self._keys[key], *self.meshes[key])
        out = self._renderer.render([(self._keys[key], R, t)], _toolkit_render_K(K), width=width,
                                    height=height, modes=("depth",))
        return out.depth_mm

    def gt_depth(self, cache_key: tuple[int, int, int], key: Any, R: np.ndarray, t: np.ndarray,
                 K: np.ndarray, width: int, height: int) -> np.ndarray:
        if tuple(cache_key[:2]) != self._gt_image:  # another image: its renders are not needed again
            self.end_image()
            self._gt_image = tuple(cache_key[:2])
        if cache_key not in self._gt_cache:
            self._gt_cache[cache_key] = self.depth(key, R, t, K, width, height)
        return self._gt_cache[cache_key]

    def end_image(self) -> None:
        """Free the GT renders of the current image."""
        self._gt_cache.clear()
        self._gt_image = None


_POSE_RENDERER: _VsdRenderer | None = None


def render_depth_toolkit(vertices: np.ndarray, faces: np.ndarray, R: np.ndarray,
                         t_mm: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 camera z (mm) of one object rendered like the toolkit's VSD renders
    (pixel-centre shift of :func:`_toolkit_render_K`, every face drawn, no culling).
    Meshes are uploaded once, recognised by a hash of their arrays."""
    global _POSE_RENDERER
    if _POSE_RENDERER is None:
        _POSE_RENDERER = _VsdRenderer({})
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    key = hashlib.blake2b(v.tobytes() + b"|" + f.tobytes(), digest_size=8).hexdigest()
    _POSE_RENDERER.meshes.setdefault(key, (v, f))
    return _POSE_RENDERER.depth(key, R, t_mm, K, width, height)


def vsd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
        depth_test_mm: np.ndarray, K: np.ndarray, delta: float, taus: Sequence[float],
        normalized_by_diameter: bool, diameter: float, vertices: np.ndarray, faces: np.ndarray,
        cost: str = "step") -> list[float]:
    """VSD of one pose (one value per tau): renders the object (vertices (N, 3) mm, faces
    (M, 3)) at both poses with :func:`render_depth_toolkit` at the size of ``depth_test_mm``
    (H, W) mm, then :func:`vsd_from_depths`. No bounding-sphere short-cut."""
    h, w = np.asarray(depth_test_mm).shape
    d_est = render_depth_toolkit(vertices, faces, R_est, t_est, K, w, h)
    d_gt = render_depth_toolkit(vertices, faces, R_gt, t_gt, K, w, h)
    return vsd_from_depths(d_est, d_gt, depth_test_mm, K, delta, taus, normalized_by_diameter,
                           diameter, cost)


# --------------------------------------------------------------------------------------
# Per-estimate errors


@dataclass
class EstimateErrors:
    """Errors of one evaluated estimate against every GT instance of its object in the image.

    ``est_id``: 0-based index of the row among the results rows with the same
    (scene_id, im_id, obj_id), in file order. ``errors[gt_id]``: ``{'vsd': [n_taus] or None,
    'mssd': mm (inf by the short-cut), 'mspd': px, 'add': mm, 'adi': mm, 'vsd_paper': value
    at tau 20 mm or None}`` (raw, not normalised).
    """

    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    errors: dict[int, dict[str, Any]] = field(default_factory=dict)


@dataclass
class _Target:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _pair_errors(est: bop.PoseEstimate, gt: bop.GtInstance, model: bop.ObjectModel, K: np.ndarray,
                 vsd_depths: tuple[np.ndarray, np.ndarray, np.ndarray] | None, delta: float,
                 taus: np.ndarray) -> dict[str, Any]:
    """Every error of one estimate against one GT instance (with the toolkit's short-cuts).

    vsd_depths: (est render, GT render, test depth), each (H, W) mm, or None without depth.
    The caller checks the sphere short-cut before rendering (:func:`sphere_projections_overlap`)
    and passes ``()`` when the spheres do not overlap.
    """
    R_e, t_e = est.R, est.t_mm
    R_g, t_g = gt.R, gt.t_mm
    pts = model.vertices.astype(np.float64)
    sym_R, sym_t = model.sym_transforms(MAX_SYM_DISC_STEP)
    diam = model.diameter
    out: dict[str, Any] = {}
    if np.linalg.norm(t_e - t_g) >= diam:  # bounding spheres do not overlap
        out["mssd"] = math.inf
    else:
        out["mssd"] = mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t)
    out["mspd"] = mspd(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t)
    out["add"] = add(R_e, t_e, R_g, t_g, pts)
    out["adi"] = adi(R_e, t_e, R_g, t_g, pts)
    out["vsd"] = out["vsd_paper"] = None
    if vsd_depths is not None and len(vsd_depths) == 0:
        out["vsd"] = [1.0] * len(taus)
        out["vsd_paper"] = 1.0
    elif vsd_depths is not None:
        d_e, d_g, d_test = vsd_depths
        out["vsd"] = vsd_from_depths(d_e, d_g, d_test, K, delta, taus, True, diam)
        out["vsd_paper"] = vsd_from_depths(d_e, d_g, d_test, K, delta, [PAPER_VSD_TAU_MM], False, diam)[0]
    return out


def _estimate_errors(est: bop.PoseEstimate, gts: list[bop.GtInstance], model: bop.ObjectModel,
                     K: np.ndarray, depth_test: np.ndarray | None, renderer: _VsdRenderer | None,
                     delta: float) -> dict[int, dict[str, Any]]:
    """``{gt_id: errors}`` of one estimate against the GT instances ``gts``; the estimate is
    rendered at most once, and only if some GT's bounding-sphere projection overlaps."""
    errs: dict[int, dict[str, Any]] = {}
    d_est = None
    for g in gts:
        vsd_depths: tuple | None = None
        if depth_test is not None and renderer is not None:
            if not sphere_projections_overlap(est.t_mm, g.t_mm, 0.5 * model.diameter):
                vsd_depths = ()
            else:
                h, w = depth_test.shape
                if d_est is None:
                    d_est = renderer.depth(model.obj_id, est.R, est.t_mm, K, w, h)
                d_gt = renderer.gt_depth((g.scene_id, g.im_id, g.gt_id), model.obj_id, g.R, g.t_mm, K, w, h)
                vsd_depths = (d_est, d_gt, depth_test)
        errs[g.gt_id] = _pair_errors(est, g, model, K, vsd_depths, delta, VSD_TAUS)
    return errs


# --------------------------------------------------------------------------------------
# Scoring


def greedy_match(errors: np.ndarray, valid: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy matching of estimates to GT instances of one object in one image.

    errors: (E, G) normalised errors, rows = estimates in order of decreasing score, columns
    = GT instances in GT order (inf where not computed); valid: (G,) bool. Each estimate in
    turn takes the not yet matched valid GT with the lowest error strictly below
    ``threshold`` (the first such GT on ties). Returns (E,) int64: GT column or -1.
    """
    E, G = errors.shape
    taken = np.zeros(G, dtype=bool)
    out = np.full(E, -1, dtype=np.int64)
    for e in range(E):
        row = errors[e]
        cand = valid & ~taken & (row < threshold)
        if cand.any():
            idx = np.flatnonzero(cand)
            g = int(idx[np.argmin(row[idx])])
            taken[g] = True
            out[e] = g
    return out


@dataclass
class _Group:
    """One target: its evaluated estimates (by decreasing score), its GT instances."""

    target: _Target
    est_ids: list[int]  # est_id of each evaluated estimate, decreasing score
    gt_ids: list[int]  # every GT instance of the object in the image, GT order
    valid: np.ndarray  # (G,) bool
    errors: list[dict[int, dict[str, Any]]]  # per estimate: gt_id -> errors


def _valid_gt_mask(visib_fracts: Sequence[float], inst_count: int) -> np.ndarray:
    """(G,) bool: the ``inst_count`` most visible instances (stable on ties: GT order)."""
    order = sorted(range(len(visib_fracts)), key=lambda i: -float(visib_fracts[i]))
    valid = np.zeros(len(visib_fracts), dtype=bool)
    valid[order[:inst_count]] = True
    return valid


def _error_matrix(group: _Group, getter: Callable[[dict[str, Any]], float]) -> np.ndarray:
    m = np.full((len(group.est_ids), len(group.gt_ids)), np.inf)
    for i, errs in enumerate(group.errors):
        for j, gt_id in enumerate(group.gt_ids):
            if gt_id in errs:
                v = getter(errs[gt_id])
                m[i, j] = np.inf if v is None else float(v)
    return m


def _recall(groups: list[_Group], mats: list[np.ndarray], threshold: float) -> dict[str, Any]:
    """Matches, recall and per-object recalls of one error type at one threshold."""
    tp_obj: dict[int, int] = defaultdict(int)
    tgt_obj: dict[int, int] = defaultdict(int)
    matches = []
    for g, m in zip(groups, mats):
        tgt_obj[g.target.obj_id] += g.target.inst_count
        if m.shape[0] == 0:
            continue
        col = greedy_match(m, g.valid, threshold)
        for e, c in enumerate(col):
            if c >= 0:
                tp_obj[g.target.obj_id] += 1
                matches.append([g.target.scene_id, g.target.im_id, g.gt_ids[c], g.est_ids[e]])
    n_targets = sum(tgt_obj.values())
    tp = sum(tp_obj.values())
    return {
        "recall": tp / n_targets if n_targets else 0.0,
        "tp_count": tp,
        "targets_count": n_targets,
        "obj_recalls": {o: tp_obj[o] / n for o, n in sorted(tgt_obj.items()) if n > 0},
        "tp_matches": matches,
    }


def _by_symmetry(obj_recalls: dict[int, float], sym_types: dict[int, str]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for kind in ("none", "continuous", "discrete"):
        vals = [r for o, r in obj_recalls.items() if sym_types.get(o) == kind]
        out[kind] = float(np.mean(vals)) if vals else None
    return out


def score_groups(groups: list[_Group], diameters: dict[int, float], image_widths: dict[tuple[int, int], int],
                 sym_types: dict[int, str], with_vsd: bool) -> dict[str, Any]:
    """All BOP19 recalls plus Table I and ADD(-S) from per-target errors.

    Returns ``{'vsd': {tau_key: {th_key: result}}, 'mssd': {th_key: result}, 'mspd': ...,
    'vsd_paper': result, 'add_s': result, 'ar_vsd', 'ar_mssd', 'ar_mspd', 'ar'}`` where a
    result is :func:`_recall`'s dict.
    """
    def diam(g: _Group) -> float:
        return diameters[g.target.obj_id]

    out: dict[str, Any] = {"mssd": {}, "mspd": {}, "vsd": {} if with_vsd else None}
    mssd_m = [_error_matrix(g, lambda e: e["mssd"]) / diam(g) for g in groups]
    mspd_m = [_error_matrix(g, lambda e: e["mspd"])
              * (REFERENCE_WIDTH_PX / image_widths[(g.target.scene_id, g.target.im_id)]) for g in groups]
    for th in MSSD_THRESHOLDS:
        out["mssd"][th_key(th)] = _recall(groups, mssd_m, th)
    for th in MSPD_THRESHOLDS:
        out["mspd"][th_key(th)] = _recall(groups, mspd_m, th)
    out["ar_mssd"] = float(np.mean([r["recall"] for r in out["mssd"].values()]))
    out["ar_mspd"] = float(np.mean([r["recall"] for r in out["mspd"].values()]))

    def adds(g: _Group) -> np.ndarray:
        key = "add" if sym_types[g.target.obj_id] == "none" else "adi"
        return _error_matrix(g, lambda e: e[key]) / diam(g)

    out["add_s"] = _recall(groups, [adds(g) for g in groups], ADDS_THRESHOLD)
    out["add_s"]["by_symmetry"] = _by_symmetry(out["add_s"]["obj_recalls"], sym_types)
    if with_vsd:
        vals = []
        for i, tau in enumerate(VSD_TAUS):
            mats = [_error_matrix(g, lambda e, i=i: e["vsd"][i] if e["vsd"] is not None else None)
                    for g in groups]
            per_th = {th_key(th): _recall(groups, mats, th) for th in VSD_THRESHOLDS}
            out["vsd"][th_key(tau)] = per_th
            vals += [r["recall"] for r in per_th.values()]
        out["ar_vsd"] = float(np.mean(vals))
        out["vsd_paper"] = _recall(groups, [_error_matrix(g, lambda e: e["vsd_paper"]) for g in groups],
                                   PAPER_VSD_THRESHOLD)
        out["vsd_paper"]["by_symmetry"] = _by_symmetry(out["vsd_paper"]["obj_recalls"], sym_types)
        out["ar"] = float(np.mean([out["ar_vsd"], out["ar_mssd"], out["ar_mspd"]]))
    else:
        out["ar_vsd"] = out["ar"] = None
        out["vsd_paper"] = None
    return out


# --------------------------------------------------------------------------------------
# Loading: results, targets, models, GT (the first part of an evaluation)


@dataclass
class EvalInputs:
    """Everything an evaluation reads, checked (:func:`load_inputs`): the input of
    :func:`target_errors`.

    ``rows_by_key[(scene_id, im_id, obj_id)]``: ``(est_id, estimate)`` of the results rows of
    that key in file order; ``images``: the GT of every target image; ``sizes``: (width,
    height) px of every target image; ``row_counts``: rows_* counts of :func:`evaluate`;
    ``no_depth``: target images without a depth image (VSD is computed only when it is empty).
    """

    results_csv: Path
    dataset: bop.BopDataset
    split: str
    models_dir: Path
    targets_path: Path
    targets: list[_Target]
    estimates: list[bop.PoseEstimate]
    average_time: float
    models: dict[int, bop.ObjectModel]
    images: dict[tuple[int, int], bop.GtImage]
    sizes: dict[tuple[int, int], tuple[int, int]]
    rows_by_key: dict[tuple[int, int, int], list[tuple[int, bop.PoseEstimate]]]
    row_counts: dict[str, int]
    no_depth: list[tuple[int, int]]
    delta: float
    warnings: list[str]

    @property
    def with_vsd(self) -> bool:
        return not self.no_depth


def _average_time(path: Path, ests: list[bop.PoseEstimate]) -> float:
    """Mean over images of the per-image time (-1 when some row has a negative time)."""
    times: dict[tuple[int, int], float] = {}
    for e in ests:
        if e.time_s < 0:
            return -1.0
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time_s) > 0.001:
            raise bop.BopFormatError(
                f"{path}: scene {e.scene_id} image {e.im_id}: the time differs between rows "
                f"({times[key]} vs {e.time_s}); BOP requires one time per image on every row")
        times.setdefault(key, e.time_s)
    return float(np.mean(list(times.values()))) if times else -1.0


def _load_results(results_csv: Path, skip_invalid_rows: bool,
                  warnings: list[str]) -> tuple[list[bop.PoseEstimate], int, float]:
    """``(rows, number of invalid rows skipped, average time per image)``."""
    skipped: list[tuple[int, str]] | None = [] if skip_invalid_rows else None
    ests = bop.load_results_csv(results_csv, skipped=skipped)
    average_time = _average_time(results_csv, ests)
    if skipped:
        first = skipped[0][1].split(": ", 1)[-1]  # the message without the file name
        msg = (f"{results_csv}: skipped {len(skipped)} invalid rows (--skip-invalid-rows), lines "
               f"{', '.join(str(n) for n, _ in skipped)} (first: {first})")
        warnings.append(msg)
        print(f"warning: {msg}", file=sys.stderr)
    return ests, len(skipped or ()), average_time


def _load_models(models_dir: Path, targets: list[_Target],
                 targets_path: Path) -> tuple[set[int], dict[int, bop.ObjectModel]]:
    """``(ids in models_info.json, the models of the target objects)``."""
    info = bop.load_models_info(models_dir / "models_info.json")
    missing_models = sorted({t.obj_id for t in targets} - set(info))
    if missing_models:
        raise bop.BopFormatError(f"{targets_path}: targets for objects {missing_models} that "
                                 f"{models_dir / 'models_info.json'} does not have")
    return set(info), bop.load_object_models(models_dir, sorted({t.obj_id for t in targets}))


def _load_gt_images(ds: bop.BopDataset, split: str, targets: list[_Target],
                    targets_path: Path) -> dict[tuple[int, int], bop.GtImage]:
    """The GT of every target image (:func:`symnet.bop.iter_gt_images` of the target scenes)."""
    scene_ids = sorted({t.scene_id for t in targets})
    known_scenes = set(ds.scene_ids(split))
    for s in scene_ids:
        if s not in known_scenes:
            raise bop.BopFormatError(f"{targets_path}: targets for scene {s}, which "
                                     f"{ds.split_dir(split)} does not have")
    images = {(g.scene_id, g.im_id): g for g in bop.iter_gt_images(ds, split, scene_ids=scene_ids)}
    for t in targets:
        if (t.scene_id, t.im_id) not in images:
            raise bop.BopFormatError(
                f"{ds.scene_dir(split, t.scene_id) / 'scene_gt.json'}: no image {t.im_id}, "
                f"which {targets_path} names as a target")
    return images


def _index_rows(ests: list[bop.PoseEstimate], targets: list[_Target], known_objects: set[int],
                where: tuple[Path, Path, Path], warnings: list[str]) -> tuple[dict, dict[str, int]]:
    """Results rows by (scene, image, object) with est_id = index among the rows of the same key
    in file order; counts (and warns about) the rows that are for no target.
    ``where``: (results file, models folder, targets file), named in the warnings."""
    results_csv, models_dir, targets_path = where
    rows_by_key: dict[tuple[int, int, int], list[tuple[int, bop.PoseEstimate]]] = defaultdict(list)
    for e in ests:
        key = (e.scene_id, e.im_id, e.obj_id)
        rows_by_key[key].append((len(rows_by_key[key]), e))
    target_keys = {(t.scene_id, t.im_id, t.obj_id) for t in targets}
    target_images = {(t.scene_id, t.im_id) for t in targets}
    unknown_obj = [k for k in rows_by_key if k not in target_keys and k[2] not in known_objects]
    unknown_im = [k for k in rows_by_key if k not in target_keys and k[2] in known_objects
                  and (k[0], k[1]) not in target_images]
    n_obj = sum(len(rows_by_key[k]) for k in unknown_obj)
    n_im = sum(len(rows_by_key[k]) for k in unknown_im)
    n_other = sum(len(v) for k, v in rows_by_key.items() if k not in target_keys) - n_obj - n_im
    if n_obj:
        warnings.append(f"{results_csv}: {n_obj} rows for objects not in "
                        f"{models_dir.name}/models_info.json ({sorted({k[2] for k in unknown_obj})}); "
                        "not evaluated")
    if n_im:
        ims = sorted({(k[0], k[1]) for k in unknown_im})
        warnings.append(f"{results_csv}: {n_im} rows for images without targets in "
                        f"{targets_path.name} (scene, image: {ims[:5]}{' ...' if len(ims) > 5 else ''}); "
                        "not evaluated")
    # rows_object_not_in_image: a known object not annotated in a target image
    return rows_by_key, {"rows_unknown_object": n_obj, "rows_unknown_image": n_im,
                         "rows_object_not_in_image": n_other}


def _images_without_depth(ds: bop.BopDataset, split: str, targets: list[_Target],
                          warnings: list[str]) -> list[tuple[int, int]]:
    """Target images without a depth image; VSD needs all of them (else it is not reported)."""
    no_depth = sorted({(t.scene_id, t.im_id) for t in targets
                       if not ds.depth_path(split, t.scene_id, t.im_id).is_file()})
    if no_depth:
        warnings.append(f"{ds.split_dir(split)}: no depth images for {len(no_depth)} target images "
                        f"(e.g. scene {no_depth[0][0]} image {no_depth[0][1]}): VSD cannot be "
                        "computed; AR_VSD and AR are not reported, MSSD and MSPD are")
    return no_depth


def load_inputs(results_csv: str | os.PathLike, dataset_dir: str | os.PathLike,
                split: str | None = None, models_dir_name: str | None = None,
                targets_path: str | os.PathLike | None = None,
                skip_invalid_rows: bool = False) -> EvalInputs:
    """Read and check the results, targets, models and GT of an evaluation (defaults as in
    :func:`evaluate`); a malformed results row raises naming the file and line unless
    ``skip_invalid_rows`` (then counted and listed in ``warnings`` and on stderr)."""
    results_csv = Path(results_csv)
    ds = bop.BopDataset(dataset_dir)
    split = split or ds.find_split("test")
    ds.split_dir(split)
    models_dir = ds.models_dir(models_dir_name, preference=bop.EVAL_MODEL_DIR_NAMES)
    targets_path = Path(targets_path) if targets_path is not None else ds.test_targets_path()
    raw_targets = bop.load_test_targets(targets_path)
    warnings: list[str] = []
    ests, n_skipped, average_time = _load_results(results_csv, skip_invalid_rows, warnings)
    targets = [_Target(t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"]) for t in raw_targets]
    known_objects, models = _load_models(models_dir, targets, targets_path)
    images = _load_gt_images(ds, split, targets, targets_path)
    rows_by_key, row_counts = _index_rows(ests, targets, known_objects,
                                          (results_csv, models_dir, targets_path), warnings)
    row_counts["rows_invalid_skipped"] = n_skipped
    no_depth = _images_without_depth(ds, split, targets, warnings)
    sizes = {k: bop.image_size(ds, split, *k) for k in sorted({(t.scene_id, t.im_id) for t in targets})}
    return EvalInputs(results_csv, ds, split, models_dir, targets_path, targets, ests, average_time,
                      models, images, sizes, rows_by_key, row_counts, no_depth,
                      vsd_delta_mm(ds.root.name), warnings)


# --------------------------------------------------------------------------------------
# Per-target errors (the second part)


def _test_depth(inputs: EvalInputs, key: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 depth (mm) of a target image, checked against the image size."""
    path = inputs.dataset.depth_path(inputs.split, *key)
    if inputs.images[key].depth_scale is None:
        cams = inputs.dataset.scene_camera_path(inputs.split, key[0])
        raise bop.BopFormatError(f"{cams}: image {key[1]}: no 'depth_scale' (mm per depth PNG unit), which VSD "
                                 f"needs to read {path}")
    depth = bop.load_depth(path, inputs.images[key].depth_scale)
    width, height = inputs.sizes[key]
    if depth.shape != (height, width):
        raise bop.BopFormatError(f"{path}: size {depth.shape[::-1]} differs from the image size")
    return depth


def _target_group(inputs: EvalInputs, t: _Target, depth_test: np.ndarray | None,
                  renderer: _VsdRenderer | None) -> tuple[_Group, list[EstimateErrors]]:
    """Errors of the ``inst_count`` best-scored estimates of one target against every GT
    instance of its object in the image."""
    image = inputs.images[(t.scene_id, t.im_id)]
    model = inputs.models[t.obj_id]
    gts = [g for g in image.instances if g.obj_id == t.obj_id]
    valid = _valid_gt_mask([g.visib_fract for g in gts], t.inst_count)
    rows = inputs.rows_by_key.get((t.scene_id, t.im_id, t.obj_id), [])
    # Highest scores first; Python's sort is stable, so ties keep file order.
    rows = sorted(rows, key=lambda r: -r[1].score)[: t.inst_count]
    errors = [_estimate_errors(e, gts, model, image.K, depth_test, renderer, inputs.delta)
              for _, e in rows]
    group = _Group(t, [est_id for est_id, _ in rows], [g.gt_id for g in gts], valid, errors)
    return group, [EstimateErrors(t.scene_id, t.im_id, t.obj_id, est_id, e.score, errs)
                   for (est_id, e), errs in zip(rows, errors)]


def target_errors(inputs: EvalInputs, progress: bool = True) -> tuple[list[_Group], list[EstimateErrors]]:
    """Per target, the errors of its evaluated estimates (image by image: one test depth and
    the GT renders of one image in memory at a time). Returns ``(groups, estimate errors)``."""
    from tqdm import tqdm

    renderer = None
    if inputs.with_vsd:
        renderer = _VsdRenderer({o: (m.vertices, m.faces) for o, m in inputs.models.items()})
    by_image: dict[tuple[int, int], list[_Target]] = defaultdict(list)
    for t in inputs.targets:
        by_image[(t.scene_id, t.im_id)].append(t)
    groups: list[_Group] = []
    est_errors: list[EstimateErrors] = []
    bar = tqdm(total=len(inputs.targets), desc="eval targets", unit="target", disable=not progress,
               file=sys.stderr, leave=False)
    for key, im_targets in sorted(by_image.items()):
        depth_test = _test_depth(inputs, key) if inputs.with_vsd else None
        for t in im_targets:
            group, errs = _target_group(inputs, t, depth_test, renderer)
            groups.append(group)
            est_errors += errs
            bar.update(1)
        if renderer is not None:  # the image's renders are freed: memory does not grow with images
            renderer.end_image()
        del depth_test
    bar.close()
    return groups, est_errors


@dataclass
class ErrorData:
    """The per-target errors of an evaluation (:func:`compute_errors`): the input of
    :func:`score_groups` plus what the scores report beside the recalls.

    ``groups``: one :class:`_Group` per target; ``estimates``: every evaluated estimate's
    :class:`EstimateErrors`; ``image_widths[(scene_id, im_id)]`` px; ``no_depth``: target images
    without depth; ``counts``, ``warnings``, ``settings``, ``average_time``: as in the scores.
    """

    groups: list[_Group]
    estimates: list[EstimateErrors]
    diameters: dict[int, float]
    sym_types: dict[int, str]
    image_widths: dict[tuple[int, int], int]
    with_vsd: bool
    no_depth: list[tuple[int, int]]
    warnings: list[str]
    average_time: float
    counts: dict[str, int]
    settings: dict[str, Any]


def _counts(inputs: EvalInputs, groups: list[_Group]) -> dict[str, int]:
    ests = inputs.estimates
    n_beyond = sum(max(0, len(inputs.rows_by_key.get((t.scene_id, t.im_id, t.obj_id), [])) - t.inst_count)
                   for t in inputs.targets)
    rc = inputs.row_counts
    return {
        "rows": len(ests), "rows_evaluated": sum(len(g.est_ids) for g in groups),
        "rows_invalid_skipped": rc["rows_invalid_skipped"],
        "rows_beyond_inst_count": n_beyond, "rows_unknown_object": rc["rows_unknown_object"],
        "rows_unknown_image": rc["rows_unknown_image"],
        "rows_object_not_in_image": rc["rows_object_not_in_image"],
        "targets": sum(t.inst_count for t in inputs.targets), "target_entries": len(inputs.targets),
        "gt_instances": sum(len(inputs.images[k].instances) for k in inputs.sizes),
    }


def _settings(inputs: EvalInputs) -> dict[str, Any]:
    return {
        "results": str(inputs.results_csv), "dataset": str(inputs.dataset.root), "split": inputs.split,
        "models_dir": str(inputs.models_dir), "targets": str(inputs.targets_path),
        "vsd_delta_mm": inputs.delta, "vsd_taus": [float(x) for x in VSD_TAUS],
        "vsd_normalized_by_diameter": True, "vsd_cost": "step",
        "max_sym_disc_step": MAX_SYM_DISC_STEP, "n_top": -1, "visib_gt_min": -1,
        "image_widths_px": sorted({v[0] for v in inputs.sizes.values()}),
        "paper_vsd_tau_mm": PAPER_VSD_TAU_MM, "paper_vsd_threshold": PAPER_VSD_THRESHOLD,
        "adds_threshold_diameter": ADDS_THRESHOLD,
    }


def compute_errors(results_csv: str | os.PathLike, dataset_dir: str | os.PathLike,
                   split: str | None = None, models_dir_name: str | None = None,
                   targets_path: str | os.PathLike | None = None, progress: bool = True,
                   skip_invalid_rows: bool = False) -> ErrorData:
    """:func:`load_inputs` then :func:`target_errors`: the per-estimate errors of the evaluated
    estimates, as an :class:`ErrorData` (arguments as in :func:`evaluate`)."""
    inputs = load_inputs(results_csv, dataset_dir, split, models_dir_name, targets_path,
                         skip_invalid_rows)
    groups, est_errors = target_errors(inputs, progress)
    counts = _counts(inputs, groups)
    warnings = list(inputs.warnings)
    if not inputs.estimates:
        warnings.append(f"{inputs.results_csv}: no result rows; every recall is 0")
    elif counts["rows_evaluated"] == 0:
        warnings.append(f"{inputs.results_csv}: none of its {len(inputs.estimates)} rows is for a target of "
                        f"{inputs.targets_path} (wrong dataset or split?); every recall is 0")
    return ErrorData(
        groups, est_errors, {o: m.diameter for o, m in inputs.models.items()},
        {o: m.symmetry_type for o, m in inputs.models.items()},
        {k: v[0] for k, v in inputs.sizes.items()}, inputs.with_vsd, inputs.no_depth, warnings,
        inputs.average_time, counts, _settings(inputs))


# --------------------------------------------------------------------------------------
# Recalls and scores (the third part)


def _json_recalls(scored: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "mssd": {k: r["recall"] for k, r in scored["mssd"].items()},
        "mspd": {k: r["recall"] for k, r in scored["mspd"].items()},
    }
    if scored["vsd"] is not None:
        out["vsd"] = {tk: {k: r["recall"] for k, r in per.items()} for tk, per in scored["vsd"].items()}
    else:
        out["vsd"] = None
    return out


def _obj_result(r: dict[str, Any] | None) -> dict[str, Any] | None:
    if r is None:
        return None
    return {"recall": r["recall"], "tp_count": r["tp_count"], "targets_count": r["targets_count"],
            "obj_recalls": {str(o): v for o, v in r["obj_recalls"].items()},
            "by_symmetry": r["by_symmetry"]}


def evaluate(results_csv: str | os.PathLike, dataset_dir: str | os.PathLike, split: str | None = None,
             models_dir_name: str | None = None, targets_path: str | os.PathLike | None = None,
             out: str | os.PathLike | None = None, progress: bool = True,
             skip_invalid_rows: bool = False) -> dict[str, Any]:
    """BOP 2019 scores of a results CSV on a dataset split (see the module docstring).

    Defaults: ``split`` = the dataset's test split (``BopDataset.find_split('test')``),
    models = the first of models_eval, models_cad, models; targets =
    ``DATASET_DIR/test_targets_bop19.json``. Writes ``out`` (SCORES.json) when given.
    ``skip_invalid_rows``: evaluate the valid rows of a results file with malformed ones (they
    are counted and listed in ``warnings``; default: the first one raises, naming its line).
    Returns the scores dict: the toolkit's ``bop19_*`` keys (``bop19_average_recall`` and
    ``bop19_average_recall_vsd`` are None without depth), ``recalls`` (per error type,
    tau and threshold), ``paper_vsd_tau20mm_recall_0.3`` and ``adds_recall_0.1d`` (per object
    and by symmetry type), ``counts``, ``warnings``, ``settings``.
    """
    if out is not None:
        bop.check_output_file(out)
    data = compute_errors(results_csv, dataset_dir, split, models_dir_name, targets_path, progress,
                          skip_invalid_rows=skip_invalid_rows)
    scored = score_groups(data.groups, data.diameters, data.image_widths, data.sym_types, data.with_vsd)
    scores = {
        "bop19_average_recall": scored["ar"],
        "bop19_average_recall_vsd": scored["ar_vsd"],
        "bop19_average_recall_mssd": scored["ar_mssd"],
        "bop19_average_recall_mspd": scored["ar_mspd"],
        "bop19_average_time_per_image": data.average_time,
        "paper_vsd_tau20mm_recall_0.3": _obj_result(scored["vsd_paper"]),
        "adds_recall_0.1d": _obj_result(scored["add_s"]),
        "recalls": _json_recalls(scored),
        "symmetry_types": {str(o): s for o, s in sorted(data.sym_types.items())},
        "counts": data.counts,
        "warnings": data.warnings,
        "settings": data.settings,
    }
    if out is not None:
        with bop.atomic_write(out) as f:
            json.dump(scores, f, indent=2, sort_keys=False)
            f.write("\n")
    return scores


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4f}"


def format_scores(scores: dict[str, Any]) -> str:
    """A short human-readable table of :func:`evaluate`'s scores."""
    lines = [
        f"AR      {_fmt(scores['bop19_average_recall'])}",
        f"AR_VSD  {_fmt(scores['bop19_average_recall_vsd'])}",
        f"AR_MSSD {_fmt(scores['bop19_average_recall_mssd'])}",
        f"AR_MSPD {_fmt(scores['bop19_average_recall_mspd'])}",
        f"time per image [s] {scores['bop19_average_time_per_image']:.4f}",
    ]
    for key, title in (("paper_vsd_tau20mm_recall_0.3", "recall e_VSD < 0.3 (tau 20 mm)"),
                       ("adds_recall_0.1d", "recall ADD(-S) < 0.1 d")):
        r = scores.get(key)
        if r is None:
            lines.append(f"{title}: n/a (no depth)")
            continue
        by = ", ".join(f"{k} {_fmt(v)}" for k, v in r["by_symmetry"].items() if v is not None)
        lines.append(f"{title}: {_fmt(r['recall'])}  (by symmetry: {by})")
        objs = "  ".join(f"obj {o}: {v:.3f}" for o, v in r["obj_recalls"].items())
        lines.append(f"    {objs}")
    c = scores["counts"]
    lines.append(f"rows {c['rows']}, evaluated {c['rows_evaluated']}, targets {c['targets']}, "
                 f"GT instances {c['gt_instances']}")
    for w in scores["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
