"""Analytic training crops for the model/loss/train tests (no renderer, no GL).

The object is a box of sides ``SIDES_MM`` centred at the origin: it has the three 180-degree
rotations about its axes as discrete symmetries. Its surface is sampled on a dense grid and
splatted with a z-buffer into the crop. Colours and the 8 code bits are functions of
``|x|, |y|, |z|`` and of the face axis only, so they are invariant under the symmetries (an
analytic SymCode): bits 0-1 the face axis, then 2 bits each for quantised ``|x|, |y|, |z|``.
A sample is a dict exactly as ``docs/interfaces.md`` "A training sample".
"""

from __future__ import annotations

import numpy as np
import torch

from symnet.geometry import crop_camera, ego_to_allo, random_rotation, site_encode

SIDES_MM = np.array([60.0, 40.0, 24.0])
K_FULL = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])
BITS = 8
SYM_R = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                  np.diag([-1.0, -1.0, 1.0])])


class BoxObject:
    """Minimal ``bop.ObjectModel`` stand-in for the loss tables."""

    obj_id = 1
    symmetry_type = "discrete"

    def __init__(self):
        self.vertices = surface_points(4.0)[0].astype(np.float32)
        self.info = {"diameter": float(np.linalg.norm(SIDES_MM))}

    @property
    def diameter(self) -> float:
        return self.info["diameter"]

    def sym_transforms(self, step: float = 0.01):
        return SYM_R.copy(), np.zeros((4, 3))


def surface_points(spacing_mm: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    """Grid points on the box faces (N,3) mm and their face axis (N,) int (0, 1, 2)."""
    pts, axis = [], []
    h = SIDES_MM / 2
    for a in range(3):
        b, c = [i for i in range(3) if i != a]
        ub = np.arange(-h[b], h[b], spacing_mm) + spacing_mm / 2
        uc = np.arange(-h[c], h[c], spacing_mm) + spacing_mm / 2
        gb, gc = np.meshgrid(ub, uc, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((gb.size, 3))
            p[:, a] = sign * h[a]
            p[:, b] = gb.ravel()
            p[:, c] = gc.ravel()
            pts.append(p)
            axis.append(np.full(gb.size, a))
    return np.concatenate(pts), np.concatenate(axis)


_PTS, _AXIS = surface_points()


def point_codes(points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(N,) int codes, 8 bits, invariant under the box symmetries."""
    q = np.clip((np.abs(points) / (SIDES_MM / 2) * 4).astype(int), 0, 3)  # (N,3) in 0..3
    return (axis << 6) | (q[:, 0] << 4) | (q[:, 1] << 2) | q[:, 2]


_CODES = point_codes(_PTS, _AXIS)


def _splat(R: np.ndarray, t: np.ndarray, Kc: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-point index per pixel (size*size,) (-1 background) and the camera points."""
    cam = _PTS @ R.T + t
    uvw = cam @ Kc.T
    u = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int)
    v = np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    pix = v[ok] * size + u[ok]
    ids = np.nonzero(ok)[0]
    order = np.lexsort((cam[ids, 2], pix))
    pix, ids = pix[order], ids[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    out = np.full(size * size, -1)
    out[pix[first]] = ids[first]
    return out, cam


def make_sample(R: np.ndarray, t_mm: np.ndarray, s_in: int = 64, s_out: int = 32,
                obj_index: int = 0, obj_id: int = 1) -> dict[str, torch.Tensor]:
    """One crop of the box at pose (R, t_mm): a training-sample dict (interfaces.md)."""
    uv = K_FULL @ t_mm
    center = uv[:2] / uv[2]
    side = float(np.linalg.norm(SIDES_MM) * K_FULL[0, 0] / t_mm[2] * 1.2)
    sample = {}
    for size, key in ((s_in, "in"), (s_out, "out")):
        Kc = crop_camera(K_FULL, center, side, size)
        idx, cam = _splat(R, t_mm, Kc, size)
        hit = idx >= 0
        if key == "in":
            rgb = np.zeros((size * size, 3))
            p = np.abs(_PTS[idx[hit]]) / (SIDES_MM / 2)
            shade = 0.4 + 0.6 * (_AXIS[idx[hit]] + 1) / 3.0
            rgb[hit] = 0.2 + 0.8 * p * shade[:, None]
            sample["image"] = torch.as_tensor(rgb.reshape(size, size, 3).transpose(2, 0, 1), dtype=torch.float32)
        else:
            code = np.where(hit, _CODES[np.maximum(idx, 0)], 0)
            bits = (code[None, :] >> (BITS - 1 - np.arange(BITS))[:, None]) & 1
            bits = bits * hit[None]
            mask = torch.as_tensor(hit.reshape(size, size), dtype=torch.float32)
            sample["mask_visib"] = mask
            sample["mask_amodal"] = mask.clone()
            sample["code_bits"] = torch.as_tensor(bits.reshape(BITS, size, size), dtype=torch.float32)
    Rt = torch.as_tensor(R, dtype=torch.float32)
    tt = torch.as_tensor(t_mm, dtype=torch.float32)
    Kt = torch.as_tensor(K_FULL, dtype=torch.float32)
    c = torch.as_tensor(center, dtype=torch.float32)
    s = torch.tensor(side, dtype=torch.float32)
    sample.update(obj_index=torch.tensor(obj_index), obj_id=torch.tensor(obj_id), R=Rt,
                  R_allo=ego_to_allo(Rt, tt), t_mm=tt, site=site_encode(tt, Kt, c, s),
                  box_center=c, box_size=s, K=Kt)
    return sample


def random_poses(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    Rs = random_rotation(rng, n)
    ts = np.stack([rng.uniform(-60, 60, n), rng.uniform(-40, 40, n), rng.uniform(450, 650, n)], 1)
    return list(zip(Rs, ts))


class SynthCrops(torch.utils.data.Dataset):
    """n fixed analytic crops (poses from ``seed``); ``delay_s`` slows __getitem__ (kill tests)."""

    def __init__(self, n: int, seed: int = 0, s_in: int = 64, s_out: int = 32, delay_s: float = 0.0):
        self.samples = [make_sample(R, t, s_in, s_out) for R, t in random_poses(n, seed)]
        self.delay_s = delay_s

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if self.delay_s:
            import time

            time.sleep(self.delay_s)
        # a little randomness from the global RNGs, so resume tests check their restoring
        s = dict(self.samples[int(i)])
        s["image"] = (s["image"] + 0.01 * torch.rand(1)).clamp(0, 1)
        return s


def sym_rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """(B,) min over the box symmetries of the angle between R_pred and R_gt @ S."""
    from symnet.geometry import rotation_angle_deg

    errs = np.stack([rotation_angle_deg(R_pred, R_gt @ S) for S in SYM_R], 0)
    return errs.min(0)
