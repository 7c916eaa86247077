"""Pose geometry: rigid transforms, projection, rotations (6D, about an axis, allocentric /
egocentric), SITE, DZI crops forward and inverse (linear and nearest-neighbour).

The one home of these maps: every other module transforms, projects and crops through them.

Conventions (BOP / OpenCV): ``x_cam = R @ x_model + t`` with t in mm; pixel centres at
integer coordinates; ``K`` is the 3x3 pinhole matrix.

Rotation 6D is the first two COLUMNS of R, ``r6d = [R[:,0], R[:,1]]`` (Zhou et al., GDR-Net),
turned back into a matrix with :func:`roma.special_gramschmidt`.

SITE (scale-invariant translation, CDPN / GDR-Net) for a square zoomed-in box with centre
``c = (cx, cy)`` and side ``s`` pixels, resampled to ``out_size`` pixels:
``site = ((u - cx) / s, (v - cy) / s, t_z / r)`` where ``(u, v) = project(t)`` and
``r = out_size / s`` is the zoom ratio.

Functions taking torch tensors work on batches ``(..., ...)``; the numpy ones on single poses
or stacked arrays as documented.
"""

from __future__ import annotations

import numpy as np
import roma
import torch

# --------------------------------------------------------------------------------------
# Projection


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform ``R @ x + t`` of (N, 3) points (mm), float64.

    R (3, 3) and t (3,) give (N, 3); a stack R (K, 3, 3) and t (K, 3) gives (K, N, 3), point
    set n under transform k at ``[k, n]``.
    """
    p = np.asarray(points, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(R.shape[:-2] + (3,))
    return p @ np.swapaxes(R, -1, -2) + t[..., None, :]


def project_points(points: np.ndarray, K: np.ndarray, R: np.ndarray | None = None,
                   t: np.ndarray | None = None) -> np.ndarray:
    """Project (..., N, 3) points (model frame if R, t are given, else camera frame, mm) to
    (..., N, 2) px: ``(K x)[:2] / (K x)[2]``; R, t as in :func:`transform_points`."""
    p = np.asarray(points, dtype=np.float64)
    if R is not None:
        p = transform_points(p, R, t)
    uvw = p @ np.asarray(K, dtype=np.float64).reshape(3, 3).T
    return uvw[..., :2] / uvw[..., 2:3]


def backproject_depth(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth in mm -> (H, W, 3) camera-frame points in mm (zero where depth is 0)."""
    h, w = depth_mm.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Kinv = np.linalg.inv(K)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T
    return rays * depth_mm[..., None]


# --------------------------------------------------------------------------------------
# Rotation 6D


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 6): first column then second column."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot6d_to_matrix(r6d: torch.Tensor) -> torch.Tensor:
    """(..., 6) [col0, col1] -> (..., 3, 3) rotation via roma's special Gram-Schmidt."""
    M = torch.stack([r6d[..., 0:3], r6d[..., 3:6]], dim=-1)  # (..., 3, 2)
    return roma.special_gramschmidt(M)


# --------------------------------------------------------------------------------------
# Allocentric <-> egocentric


def _ray_rotation_torch(t: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(..., 3) translation -> (..., 3, 3) rotation taking the camera z axis onto the ray to t."""
    z = torch.zeros_like(t)
    z[..., 2] = 1.0
    ray = t / t.norm(dim=-1, keepdim=True).clamp_min(eps)
    axis = torch.cross(z, ray, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (z * ray).sum(-1, keepdim=True)
    angle = torch.atan2(sin, cos)
    unit = axis / sin.clamp_min(eps)
    rotvec = torch.where(sin > eps, unit * angle, torch.zeros_like(axis))
    return roma.rotvec_to_rotmat(rotvec)


def allo_to_ego(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Allocentric (..., 3, 3) + translation (..., 3) -> egocentric rotation (..., 3, 3).

    The allocentric rotation is the object's orientation as seen from a camera looking
    straight at it; ``R_ego = R_ray(t) @ R_allo`` where ``R_ray`` takes +z onto ``t/|t|``.
    """
    return _ray_rotation_torch(t) @ R_allo


def ego_to_allo(R_ego: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`allo_to_ego`: ``R_allo = R_ray(t)^T @ R_ego``."""
    return _ray_rotation_torch(t).transpose(-1, -2) @ R_ego


def _ray_rotation_np(t: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """:func:`_ray_rotation_torch` in numpy, float64 (..., 3) -> (..., 3, 3): Rodrigues' formula
    ``I + [a]x + (1 - cos) / |a|^2 [a]x^2`` with ``a = z x ray``, ``cos = z . ray``. The data path calls
    it once per sample, where torch's per-op overhead on 3-vectors cost ~0.3 ms (a third of a sample)."""
    t = np.asarray(t, np.float64)
    ray = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), eps)
    zero = np.zeros(ray.shape[:-1])
    ax, ay = -ray[..., 1], ray[..., 0]  # z x ray = (-ray_y, ray_x, 0)
    skew = np.stack([np.stack([zero, zero, ay], -1), np.stack([zero, zero, -ax], -1),
                     np.stack([-ay, ax, zero], -1)], -2)
    sin2 = ax * ax + ay * ay
    k = np.where(sin2 > eps * eps, (1.0 - ray[..., 2]) / np.maximum(sin2, eps * eps), 0.0)
    on = (sin2 > eps * eps)[..., None, None]
    return np.eye(3) + np.where(on, skew + k[..., None, None] * (skew @ skew), 0.0)


def allo_to_ego_np(R_allo: np.ndarray, t: np.ndarray) -> np.ndarray:
    """:func:`allo_to_ego` in numpy, float64."""
    return _ray_rotation_np(t) @ np.asarray(R_allo, np.float64)


def ego_to_allo_np(R_ego: np.ndarray, t: np.ndarray) -> np.ndarray:
    """:func:`ego_to_allo` in numpy, float64."""
    return np.swapaxes(_ray_rotation_np(t), -1, -2) @ np.asarray(R_ego, np.float64)


# --------------------------------------------------------------------------------------
# SITE translation


def site_focal(K: torch.Tensor) -> torch.Tensor:
    """(...,) the focal length (px) SITE's depth is normalised by: sqrt(fx * fy) of K (..., 3, 3)."""
    return torch.sqrt(K[..., 0, 0] * K[..., 1, 1])


def site_encode(t_mm: torch.Tensor, K: torch.Tensor, box_center: torch.Tensor,
                box_size: torch.Tensor) -> torch.Tensor:
    """Translation (..., 3) mm -> SITE (..., 3) for square boxes (centre (..., 2), side (...,)) px.

    (dx, dy) = (projected centre - box centre) / side, as CDPN / GDR-Net. The depth term is
    ``t_z * side / f`` (mm; f = :func:`site_focal`): the metric side of the box at the object's
    depth. GDR-Net's ``t_z / r`` with zoom ratio ``r = S_out / side`` is this times ``f / S_out``,
    the same up to a constant for one camera; without the focal length the target would depend
    on the camera, which the crop does not show (a test camera with another f than training's
    got every depth wrong by the focal ratio: issue-9 run FOC, BENCHMARKS.md "Learning").
    """
    uvw = (K @ t_mm.unsqueeze(-1)).squeeze(-1)
    uv = uvw[..., :2] / uvw[..., 2:3]
    d_uv = (uv - box_center) / box_size.unsqueeze(-1)
    return torch.cat([d_uv, (t_mm[..., 2] * box_size / site_focal(K)).unsqueeze(-1)], dim=-1)


def site_decode(site: torch.Tensor, K: torch.Tensor, box_center: torch.Tensor,
                box_size: torch.Tensor) -> torch.Tensor:
    """SITE (..., 3) -> translation (..., 3) mm; inverse of :func:`site_encode`."""
    uv = site[..., :2] * box_size.unsqueeze(-1) + box_center
    tz = site[..., 2] * site_focal(K) / box_size
    uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    ray = (torch.linalg.inv(K) @ uv1.unsqueeze(-1)).squeeze(-1)
    return ray / ray[..., 2:3] * tz.unsqueeze(-1)


# --------------------------------------------------------------------------------------
# Dynamic zoom-in and crops


def dzi_box(bbox_xywh: np.ndarray, rng: np.random.Generator | None = None, scale_limit: float = 0.25,
            shift_limit: float = 0.25, pad: float = 1.5) -> tuple[np.ndarray, float]:
    """Square zoom-in box around a box [x, y, w, h] (px).

    With ``rng`` the box is jittered (dynamic zoom-in, GDR-Net): scale ``1 + U(-scale_limit,
    scale_limit)``, centre shift ``U(-shift_limit, shift_limit)`` times (w, h). Returns
    ``(centre (2,) float64 px, side float px)``; side = ``max(w, h) * pad * scale``.
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    cx, cy = x + 0.5 * w, y + 0.5 * h
    scale = 1.0
    if rng is not None:
        scale = 1.0 + scale_limit * (2.0 * rng.random() - 1.0)
        sx, sy = shift_limit * (2.0 * rng.random(2) - 1.0)
        cx, cy = cx + w * sx, cy + h * sy
    side = max(w, h) * pad * scale
    return np.array([cx, cy]), float(max(side, 1.0))


def crop_affine(center: np.ndarray, side: float, out_size: int) -> np.ndarray:
    """2x3 affine map image px -> crop px for a square box resampled to ``out_size``.

    Pixel centres are integers in both images, so the box covers ``[c - s/2, c + s/2]`` and the
    crop ``[-0.5, out - 0.5]``: ``u = (x - cx) * out / s + (out - 1) / 2``.
    Use with ``cv2.warpAffine(img, A, (out, out))``.
    """
    k = out_size / float(side)
    cx, cy = float(center[0]), float(center[1])
    c_out = 0.5 * (out_size - 1)
    return np.array([[k, 0.0, c_out - k * cx],
                     [0.0, k, c_out - k * cy]])


def crop_camera(K: np.ndarray, center: np.ndarray, side: float, out_size: int) -> np.ndarray:
    """Intrinsics (3, 3) of the crop: ``A3 @ K`` with A the image->crop affine map."""
    A = np.vstack([crop_affine(center, side, out_size), [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def crop_image(image: np.ndarray, center: np.ndarray, side: float, out_size: int,
               interpolation: str = "linear", border_value: float = 0) -> np.ndarray:
    """Resample a square box of an image (H, W[, C]) to (out, out[, C]).

    ``interpolation``: 'linear' for images, 'nearest' for labels (masks, codes: never
    interpolate between codes).
    """
    import cv2

    A = crop_affine(center, side, out_size)
    flag = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
    return cv2.warpAffine(image, A, (out_size, out_size), flags=flag,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)


def rotation_about_axis(angles: np.ndarray | float, axis: np.ndarray) -> np.ndarray:
    """(K, 3, 3) float64 rotations by ``angles`` (K,) radians (a scalar gives K = 1) about
    ``axis`` (3,), normalised here; Rodrigues' formula through :func:`roma.rotvec_to_rotmat`."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    th = np.atleast_1d(np.asarray(angles, dtype=np.float64))
    rotvec = torch.as_tensor(th[:, None] * a[None, :])
    return roma.rotvec_to_rotmat(rotvec).numpy()


def nearest_crop(array: np.ndarray, center: np.ndarray, side: float, out_size: int,
                 fill: int | float = 0) -> np.ndarray:
    """Nearest-neighbour resampling of a square box of ``array`` (H, W[, C], any dtype: codes,
    masks) to (out, out[, C]); the pixel-centre convention of :func:`crop_affine` (crop pixel
    ``u`` samples image ``x = (u - (out - 1) / 2) * side / out + cx``); ``fill`` outside."""
    k = float(side) / out_size
    grid = (np.arange(out_size) - 0.5 * (out_size - 1)) * k
    xs = np.floor(grid + float(center[0]) + 0.5).astype(np.int64)
    ys = np.floor(grid + float(center[1]) + 0.5).astype(np.int64)
    h, w = array.shape[:2]
    vx = (xs >= 0) & (xs < w)
    vy = (ys >= 0) & (ys < h)
    out = array[np.clip(ys, 0, h - 1)[:, None], np.clip(xs, 0, w - 1)[None, :]]
    outside = ~(vy[:, None] & vx[None, :])
    if outside.any():
        out[outside] = fill
    return out


def crop_to_image_px(uv_crop: np.ndarray, center: np.ndarray, side: float,
                     out_size: int) -> np.ndarray:
    """(N, 2) crop pixel coordinates -> (N, 2) image px: the inverse of :func:`crop_affine`."""
    k = out_size / float(side)
    c_out = 0.5 * (out_size - 1)
    return (np.asarray(uv_crop, dtype=np.float64) - c_out) / k + np.asarray(center, dtype=np.float64)


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform random rotation(s): (3, 3) or (n, 3, 3) float64."""
    q = rng.normal(size=(1 if n is None else n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = roma.unitquat_to_rotmat(torch.as_tensor(q)).numpy()
    return R[0] if n is None else R


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (deg) of ``R_a^T R_b`` for (..., 3, 3) arrays."""
    tr = np.einsum("...ji,...ji->...", R_a, R_b)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
