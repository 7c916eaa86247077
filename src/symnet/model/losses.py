"""SymNet training losses (paper Sec. III-D, Eq. ``Loss = L_masks + L_code + L_params + L_ADD-S``).

Terms and defaults (``symnet.config.LossConfig``; every weight defaults to 1, as the paper sums
the four terms without weights):

- ``L_masks``: L1 between the sigmoid probabilities and the GT visible and amodal masks (paper:
  "L1 loss for both the visible mask, amodal mask and SymCode maps"), mean over pixels, the two
  masks summed; or BCE on the logits (``mask_loss='bce'``, not in the paper: L1's optimum is the
  median, so edge pixels that are on less than half the time go to 0 and the masks' total
  probability falls short of the object's area, which CPR reads as depth). Weight ``mask_weight``.
- ``L_code``: L1 (paper) or BCE (``code_loss='bce'``, ZebraPose) between the d code bit
  probabilities and the GT bits, averaged over the pixels of the GT amodal mask (default, as
  GDR-Net / ZebraPose supervise the full silhouette), the GT visible mask, or the predicted
  visible mask (``code_mask``). Optional ZebraPose hierarchical per-bit weighting
  (``bit_weighting``): ``lambda_i = exp(sigma * min(H_i, 0.5 - H_i))`` with ``H_i`` the batch
  error rate of bit i, normalised to mean 1 (no gradient; ZebraPose's code uses sigma 3 and smooths
  ``H_i`` over batches with an EMA of 0.95, here each batch's own ``H_i``). Weight ``code_weight``.
  Or, with ``model.code_cells``, the cross-entropy of the softmax over the 2^d code cells against the
  GT cell (``code_loss='ce'``, not in the paper), divided by d: by the chain rule
  ``-log P(b_1..b_d) = sum_k -log P(b_k | b_<k)``, so it is a mean over the bits as BCE's is.
- ``L_params``: L1 on R6d (allocentric) and on t_SITE (GDR-Net / CDPN). The rotation target is
  the symmetric equivalent of the GT closest to the prediction (GDR-Net): ``R_allo_gt @ S_k``
  over the object's discrete symmetries and its continuous ones discretised at
  ``sym_disc_step`` rad. SITE z is compared in the head's units (``site_z / z_scale``).
  Weights ``rot_weight``, ``trans_weight``.
- ``L_xyz`` (auxiliary, not in the paper; ``xyz_weight``, default 0): L1 between the
  ``model.xyz_head`` maps and the centre of each pixel's code cell (``code_main_points`` of the
  table, centred and divided by the object's extent), averaged over the GT amodal mask and the
  three channels. A smooth target for the same surface partition the bits encode.
- ``L_deep`` (deep supervision, not in the paper; ``deep_weight``, default 0): BCE between the
  ``model.deep_heads`` coarse code logits and soft targets, see :func:`deep_code_loss`.
- ``L_ADD-S`` (PoseCNN's ShapeMatch-Loss): symmetry-aware point matching, the minimum over the
  symmetric GT poses of the mean distance between model points under the predicted and the GT
  rotation, points (and symmetry offsets) divided by the object's extent so that every object
  weighs the same. Weight ``pm_weight``.

``hidden_part_px`` (not in the paper; 0 = off): the symmetries of those two pose terms for a
mixture object (a parts file's symmetric body with parts that break its symmetry, e.g. a cylinder
with a knob) depend on what the crop shows. A crop whose GT visible mask has fewer than
``hidden_part_px`` pixels of codes that only the breaking parts carry (:func:`hidden_part_tables`)
takes the body's symmetries: nothing in it tells those poses apart. A crop that shows the parts
takes the annotation's. With the annotation's alone, an L1 target that the image cannot decide
pulls the prediction to the median of its modes (for a cylinder whose knob is hidden, R6d columns
near 0 and an arbitrary orthonormalised rotation).

The per-object tables come from ``bop.ObjectModel`` (this module does not import bop) and, for
``hidden_part_px``, from the code tables (``symnet.encoding.CodeTable``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from symnet.config import LossConfig
from symnet.geometry import matrix_to_rot6d, rot6d_to_matrix


def object_tables(objects: list, sym_disc_step: float, n_points: int, seed: int = 0
                  ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[float]]:
    """Loss tables from ``bop.ObjectModel``-like objects (``.vertices``, ``.info``, ``.sym_transforms``).

    Returns per object (in the given order): symmetry rotations (K_i,3,3) and offsets (K_i,3) mm
    (identity first), ``n_points`` model points (n_points,3) mm (a seeded subset of vertices),
    and the extent (mm, the largest side of the bounding box).
    """
    rng = np.random.default_rng(seed)
    sym_R, sym_t, points, extents = [], [], [], []
    for obj in objects:
        R, t = obj.sym_transforms(sym_disc_step)
        sym_R.append(torch.as_tensor(R, dtype=torch.float32))
        sym_t.append(torch.as_tensor(t, dtype=torch.float32))
        v = np.asarray(obj.vertices, dtype=np.float32)
        idx = rng.choice(len(v), size=n_points, replace=len(v) < n_points)
        points.append(torch.as_tensor(v[idx]))
        extents.append(float((v.max(0) - v.min(0)).max()))
    return sym_R, sym_t, points, extents


def hidden_part_tables(tables: list, bits: int, sym_disc_step: float
                       ) -> tuple[list[tuple[torch.Tensor, torch.Tensor] | None], torch.Tensor]:
    """The body symmetries and breaking-part codes of ``loss.hidden_part_px``, per code table.

    tables: ``symnet.encoding.CodeTable`` per object (the run's order), with their group fields.
    An object's body is the symmetric group (``group_kind`` not none) holding most of its
    vertices; when its table has vertices in other groups too (a mixture object), the body's
    transforms are ``(R (K,3,3), t (K,3) mm)`` float32 as BOP discretises them
    (:func:`symnet.bop.symmetry_transformations` of the group's discrete part and axis, at
    ``sym_disc_step`` rad), else None. Returns those and ``part_codes`` (n, 2^bits) bool: the codes
    of the first ``bits`` bits that vertices outside the body carry and none of the body's does.
    """
    from symnet.bop import symmetry_transformations
    from symnet.symmetry import SYM_CONTINUOUS, SYM_NONE

    bodies, part_codes = [], torch.zeros(len(tables), 2 ** int(bits), dtype=torch.bool)
    for i, table in enumerate(tables):
        table.require_groups()
        present = [int(g) for g in table.groups_present()]
        symmetric = [g for g in present if table.group_kind[g] != SYM_NONE]
        if len(present) < 2 or not symmetric:
            bodies.append(None)
            continue
        counts = np.bincount(table.group_id.astype(np.int64), minlength=len(table.group_kind))
        body = max(symmetric, key=lambda g: counts[g])
        R, t = table.group_transforms_Rt(body)
        m = np.tile(np.eye(4), (len(R), 1, 1))
        m[:, :3, :3], m[:, :3, 3] = R, t
        info = {"symmetries_discrete": [x.reshape(-1).tolist() for x in m[1:]]}
        if table.group_kind[body] == SYM_CONTINUOUS:
            info["symmetries_continuous"] = [{"axis": table.group_axis[body].tolist(),
                                              "offset": table.group_offset[body].tolist()}]
        bR, bt = symmetry_transformations(info, sym_disc_step)
        bodies.append((torch.as_tensor(bR, dtype=torch.float32), torch.as_tensor(bt, dtype=torch.float32)))
        prefix = table.codes.astype(np.int64) >> (int(table.bits) - int(bits))
        in_body = table.group_id == body
        only_parts = np.setdiff1d(np.unique(prefix[~in_body]), np.unique(prefix[in_body]))
        part_codes[i, torch.as_tensor(only_parts)] = True
    return bodies, part_codes


def _pad_stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    """Stack (K_i, ...) tensors to (n, K_max, ...), padding with each one's first entry (the
    identity for symmetry tables: a duplicate never changes a minimum)."""
    k = max(t.shape[0] for t in tensors)
    out = []
    for t in tensors:
        pad = t[:1].expand(k - t.shape[0], *t.shape[1:])
        out.append(torch.cat([t, pad], dim=0))
    return torch.stack(out)


def code_cell_index(code_bits: torch.Tensor) -> torch.Tensor:
    """(B, H, W) int64 cell index ``sum_k b_k 2^(d-1-k)`` of code bits (B, d, H, W) in {0, 1} (bit 0
    the most significant, as in :mod:`symnet.encoding`)."""
    d = code_bits.shape[1]
    weights = 2 ** torch.arange(d - 1, -1, -1, device=code_bits.device)
    return (code_bits.round().long() * weights.view(1, d, 1, 1)).sum(dim=1)


def bit_weights(code_prob: torch.Tensor, code_bits: torch.Tensor, mask: torch.Tensor,
                sigma: float = 3.0) -> torch.Tensor:
    """ZebraPose hierarchical weights (d,): ``exp(sigma * min(H_i, 0.5 - H_i))`` normalised to mean 1.

    code_prob, code_bits (B,d,H,W); mask (B,1,H,W). ``H_i``: fraction of wrong bit i in the mask.
    Bits the network already gets right (H near 0) or cannot learn yet (H near 0.5) weigh less
    than those it is learning.
    """
    with torch.no_grad():
        wrong = ((code_prob > 0.5).float() != code_bits).float() * mask
        h = wrong.sum(dim=(0, 2, 3)) / mask.sum().clamp_min(1.0)
        w = torch.exp(sigma * torch.minimum(h, 0.5 - h))
        return w / w.mean()


def deep_code_loss(deep_logits: list[torch.Tensor], code_bits: torch.Tensor, amodal: torch.Tensor) -> torch.Tensor:
    """Deep supervision of the coarse code maps (scalar, summed over the levels).

    deep_logits: [(B, d, h, w) logits]; code_bits (B, d, H, W) {0, 1}; amodal (B, 1, H, W) {0, 1},
    H a multiple of every h. For each level, with average pooling to h x w,
    ``c = pool(amodal)`` (the cell's object coverage) and ``y = pool(bits * amodal) / c`` (the
    fraction of the cell's object pixels whose bit is 1):
    ``L = sum_cells,bits c * BCE(logit, y) / (d * sum_cells c)`` per level, summed over levels.
    """
    total = code_bits.new_zeros(())
    for logits in deep_logits:
        h, w = logits.shape[-2:]
        cover = nn.functional.adaptive_avg_pool2d(amodal, (h, w))
        target = (nn.functional.adaptive_avg_pool2d(code_bits * amodal, (h, w)) / cover.clamp_min(1e-6)).clamp(0.0, 1.0)
        bce = nn.functional.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
        total = total + (bce * cover).sum() / (cover.sum().clamp_min(1e-6) * logits.shape[1])
    return total


class SymNetLoss(nn.Module):
    """All training losses; per-object tables indexed by ``obj_index``.

    sym_R: list of (K_i,3,3) symmetry rotations per object (identity first); sym_t: list of
    (K_i,3) offsets in mm (None: zeros); points: list of (P,3) model points in mm (same P);
    extents: per-object scale in mm. z_scale: the SITE depth unit of the model
    (``symnet.model.SITE_Z_UNIT_MM``).
    """

    def __init__(self, cfg: LossConfig, sym_R: list[torch.Tensor], points: list[torch.Tensor],
                 extents: list[float], z_scale: float, sym_t: list[torch.Tensor] | None = None,
                 hidden_parts: tuple[list, torch.Tensor] | None = None):
        super().__init__()
        if not (len(sym_R) == len(points) == len(extents)):
            raise ValueError("SymNetLoss: sym_R, points and extents need one entry per object")
        if sym_t is None:
            sym_t = [torch.zeros(r.shape[0], 3) for r in sym_R]
        if cfg.code_loss == "ce" and cfg.bit_weighting:
            raise ValueError("loss.bit_weighting weighs bits, and loss.code_loss='ce' has one term over the "
                             "cells: use code_loss 'bce' or 'l1' with bit_weighting, or bit_weighting false")
        self.cfg = cfg
        self.z_scale = float(z_scale)
        ext = torch.as_tensor(extents, dtype=torch.float32).clamp_min(1e-6)
        sym_R = [torch.as_tensor(r, dtype=torch.float32) for r in sym_R]
        sym_t = [torch.as_tensor(t, dtype=torch.float32) for t in sym_t]
        n = len(sym_R)
        if cfg.hidden_part_px > 0:
            # hidden_parts: hidden_part_tables' (bodies, part_codes); the bodies' tables stacked after
            # the annotation's, all padded to one K
            if hidden_parts is None:
                raise ValueError("loss.hidden_part_px > 0 needs the code tables' bodies (hidden_part_tables)")
            bodies, part_codes = hidden_parts
            sym_R = sym_R + [sym_R[i] if b is None else b[0] for i, b in enumerate(bodies)]
            sym_t = sym_t + [sym_t[i] if b is None else b[1] for i, b in enumerate(bodies)]
            self.register_buffer("part_codes", torch.as_tensor(part_codes, dtype=torch.bool))
        rows_ext = ext.repeat(len(sym_R) // n)  # the extent of each row's object
        self.register_buffer("sym_R", _pad_stack(sym_R))
        self.register_buffer("sym_t", _pad_stack(sym_t) / rows_ext[:, None, None])
        self.n_objects = n
        self.register_buffer("points", torch.stack([torch.as_tensor(p, dtype=torch.float32) for p in points])
                             / ext[:, None, None])

    def symmetry_rows(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B,) int64 row of each sample's symmetry table: its object's annotation, or with
        ``hidden_part_px`` its body's (row ``n_objects + obj_index``) when the GT visible mask shows
        fewer than ``hidden_part_px`` pixels of the object's breaking-part codes."""
        obj = batch["obj_index"]
        if self.cfg.hidden_part_px <= 0:
            return obj
        cells = code_cell_index(batch["code_bits"].float()).flatten(1)  # (B, HW)
        shown = torch.gather(self.part_codes[obj], 1, cells) & (batch["mask_visib"].flatten(1) > 0.5)
        hidden = shown.sum(dim=1) < int(self.cfg.hidden_part_px)
        return torch.where(hidden, obj + self.n_objects, obj)

    def closest_symmetric(self, R_pred: torch.Tensor, R_gt: torch.Tensor, obj_index: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """Index (B,) and rotation (B,3,3) of the symmetric GT ``R_gt @ S_k`` closest to ``R_pred``
        (Frobenius distance, i.e. smallest rotation angle). ``obj_index``: rows of the symmetry
        tables (:meth:`symmetry_rows`; the object's index without ``hidden_part_px``)."""
        S = self.sym_R[obj_index]  # (B,K,3,3)
        cand = R_gt.unsqueeze(1) @ S
        d = (cand - R_pred.detach().unsqueeze(1)).pow(2).sum(dim=(-1, -2))
        k = d.argmin(dim=1)
        return k, cand[torch.arange(len(k), device=k.device), k]

    def point_matching(self, R_pred: torch.Tensor, R_gt: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        """(B,) ADD-S style distance: min over k of mean_p |R_pred x_p - R_gt (S_k x_p + t_k)|
        in object extents. ``obj_index``: rows of the symmetry tables, as in :meth:`closest_symmetric`."""
        x = self.points[obj_index % self.n_objects]  # (B,P,3)
        S = self.sym_R[obj_index]  # (B,K,3,3)
        t = self.sym_t[obj_index]  # (B,K,3)
        # The minimum's gradient reaches only its argmin, so the K candidates are compared without
        # autograd and only the chosen one is differentiated: the same loss and gradient, but no
        # (B,K,P,3) tensors saved for the backward pass (with cpu_small's 32 candidates of a continuous
        # symmetry, to which every table is padded, 12-17 ms of a step against 3.5-3.8: BENCHMARKS "Training").
        # R_pred x - R_gt (S_k x + t_k) = (R_pred - R_gt S_k) x - R_gt t_k.
        with torch.no_grad():
            B, K = S.shape[:2]
            lin = R_pred.detach().unsqueeze(1) - R_gt.unsqueeze(1) @ S  # (B,K,3,3)
            off = (R_gt.unsqueeze(1) @ t.unsqueeze(-1)).squeeze(-1)  # (B,K,3)
            # one (P,3) @ (3,3K) product per sample rather than B*K tiny ones
            diff = (x @ lin.transpose(-1, -2).permute(0, 2, 1, 3).reshape(B, 3, K * 3)).view(B, -1, K, 3)
            k = (diff - off.unsqueeze(1)).norm(dim=-1).mean(dim=1).argmin(dim=1)  # (B,)
        rows = torch.arange(len(k), device=k.device)
        gt = (x @ S[rows, k].transpose(-1, -2) + t[rows, k].unsqueeze(1)) @ R_gt.transpose(1, 2)  # (B,P,3)
        return (x @ R_pred.transpose(1, 2) - gt).norm(dim=-1).mean(dim=-1)

    def forward(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Loss terms and their weighted sum ``loss`` (scalars).

        out: the model's output dict; batch: a collated training batch (``docs/interfaces.md``).
        """
        c = self.cfg
        vis = batch["mask_visib"].unsqueeze(1).float()
        amo = batch["mask_amodal"].unsqueeze(1).float()
        # data.mask_supersample: the masks' targets are sub-pixel shares (the code terms keep the hard masks)
        vis_t = batch["mask_visib_soft"].unsqueeze(1).float() if "mask_visib_soft" in batch else vis
        amo_t = batch["mask_amodal_soft"].unsqueeze(1).float() if "mask_amodal_soft" in batch else amo
        p_vis = torch.sigmoid(out["mask_visib_logits"].float())
        p_amo = torch.sigmoid(out["mask_amodal_logits"].float())
        # loss.hidden_amodal_weight: the amodal term's weight on the GT hidden pixels (amodal, not visible)
        w_amo = 1.0 + (c.hidden_amodal_weight - 1.0) * (amo * (1.0 - vis)) if c.hidden_amodal_weight != 1.0 else None
        if c.mask_loss == "l1":
            err_amo = (p_amo - amo_t).abs()
            l_mask = (p_vis - vis_t).abs().mean() + (err_amo if w_amo is None else err_amo * w_amo).mean()
        else:
            bce = nn.functional.binary_cross_entropy_with_logits
            l_mask = bce(out["mask_visib_logits"].float(), vis_t) + bce(out["mask_amodal_logits"].float(), amo_t, weight=w_amo)

        logits = out["code_logits"].float()
        bits = batch["code_bits"].float()
        target = batch["code_soft"].float() if "code_soft" in batch else bits  # data.code_supersample
        p_code = torch.sigmoid(logits)
        m = {"amodal": amo, "visible": vis, "predicted": (p_vis.detach() > 0.5).float()}[c.code_mask]
        if c.code_loss == "ce":
            if "code_cell_logits" not in out:
                raise ValueError("loss.code_loss='ce' needs the code head's cell logits: set model.code_cells=true")
            ce = nn.functional.cross_entropy(out["code_cell_logits"].float(), code_cell_index(bits), reduction="none")
            l_code = (ce[:, None] * m).sum() / (m.sum().clamp_min(1.0) * bits.shape[1])
        else:
            if c.code_loss == "l1":
                per_px = (p_code - target).abs()
            else:
                per_px = nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
            per_bit = (per_px * m).sum(dim=(0, 2, 3)) / m.sum().clamp_min(1.0)  # (d,)
            if c.bit_weighting:
                per_bit = per_bit * bit_weights(p_code, bits, m, c.bit_weight_sigma)
            l_code = per_bit.mean()

        R_allo_gt = batch["R_allo"].float()
        R_allo_pred = out["R_allo"] if "R_allo" in out else rot6d_to_matrix(out["r6d"])
        rows = self.symmetry_rows(batch)
        _, R_target = self.closest_symmetric(R_allo_pred, R_allo_gt, rows)
        l_rot = (out["r6d"] - matrix_to_rot6d(R_target)).abs().mean()
        site_t = batch["site"].float()
        site_p = out["site"]
        w_z = float(self.cfg.depth_weight)
        scale = site_p.new_tensor([1.0, 1.0, w_z / self.z_scale]).expand_as(site_p)
        if self.cfg.depth_loss == "relative":  # |t_z / t_z,gt - 1|: SITE's z is t_z times s / f
            scale = torch.cat([scale[:, :2], w_z / site_t[:, 2:].clamp_min(1e-6)], dim=1)
        l_trans = ((site_p - site_t) * scale).abs().mean()
        l_pm = self.point_matching(R_allo_pred, R_allo_gt, rows).mean()

        l_xyz = logits.new_zeros(())
        if c.xyz_weight > 0:
            l_xyz = ((out["xyz"].float() - batch["code_xyz"].float()).abs() * amo).sum() / (3.0 * amo.sum().clamp_min(1.0))

        l_deep = logits.new_zeros(())
        if c.deep_weight > 0:
            l_deep = deep_code_loss(out["deep_code_logits"], bits, amo)

        loss = (c.mask_weight * l_mask + c.code_weight * l_code + c.rot_weight * l_rot
                + c.trans_weight * l_trans + c.pm_weight * l_pm + c.xyz_weight * l_xyz + c.deep_weight * l_deep)
        return {"loss": loss, "mask": l_mask.detach(), "code": l_code.detach(), "rot": l_rot.detach(),
                "trans": l_trans.detach(), "pm": l_pm.detach(), "xyz": l_xyz.detach(), "deep": l_deep.detach()}


def build_loss(cfg: LossConfig, objects: list, z_scale: float, tables: list | None = None,
               bits: int | None = None) -> SymNetLoss:
    """:class:`SymNetLoss` for ``objects`` (``bop.ObjectModel``, in the run's obj_ids order);
    ``loss.hidden_part_px`` also needs their code tables and the bits trained (``model.bits``)."""
    sym_R, sym_t, points, extents = object_tables(objects, cfg.sym_disc_step, cfg.pm_points)
    hidden = None
    if cfg.hidden_part_px > 0:
        if tables is None or bits is None:
            raise ValueError("loss.hidden_part_px > 0 needs the objects' code tables and model.bits")
        hidden = hidden_part_tables(tables, bits, cfg.sym_disc_step)
    return SymNetLoss(cfg, sym_R, points, extents, z_scale, sym_t=sym_t, hidden_parts=hidden)
