"""SymNet losses: symmetry-aware rotation targets and point matching, masked code losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _synth_crops import SYM_R, BoxObject

from symnet.bop import symmetry_transformations
from symnet.config import LossConfig
from symnet.geometry import matrix_to_rot6d, random_rotation
from symnet.model.losses import SymNetLoss, bit_weights, build_loss, code_cell_index, deep_code_loss


class _Cylinder:
    """Continuous symmetry about z (BOP annotation), points on a cylinder of radius 30, height 40."""

    def __init__(self):
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        z = np.linspace(-20, 20, 8)
        aa, zz = np.meshgrid(a, z)
        self.vertices = np.stack([30 * np.cos(aa), 30 * np.sin(aa), zz], -1).reshape(-1, 3).astype(np.float32)
        self.info = {"diameter": 72.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}

    def sym_transforms(self, step):
        return symmetry_transformations(self.info, step)


def _loss(cfg=None, objects=None) -> SymNetLoss:
    return build_loss(cfg or LossConfig(pm_points=256), objects or [BoxObject()], z_scale=1000.0)


def _batch_out(R_gt, R_pred, b_size=8, seed=0, obj_index=None):
    g = torch.Generator().manual_seed(seed)
    n = len(R_gt)
    mask = (torch.rand(n, b_size, b_size, generator=g) > 0.5).float()
    bits = (torch.rand(n, 4, b_size, b_size, generator=g) > 0.5).float() * mask[:, None]
    site = torch.tensor([[0.01, -0.02, 700.0]]).expand(n, 3)
    batch = {"obj_index": torch.zeros(n, dtype=torch.long) if obj_index is None else obj_index,
             "mask_visib": mask, "mask_amodal": mask, "code_bits": bits, "R_allo": R_gt, "site": site}
    big = 20.0
    out = {"mask_visib_logits": (mask[:, None] * 2 - 1) * big, "mask_amodal_logits": (mask[:, None] * 2 - 1) * big,
           "code_logits": (bits * 2 - 1) * big, "r6d": matrix_to_rot6d(R_pred), "R_allo": R_pred,
           "site": site.clone()}
    return out, batch


def test_perfect_prediction_of_any_symmetric_equivalent_has_zero_loss(rng):
    R = torch.as_tensor(random_rotation(rng, 4), dtype=torch.float32)
    loss = _loss()
    for S in SYM_R:
        out, batch = _batch_out(R, R @ torch.as_tensor(S, dtype=torch.float32))
        terms = loss(out, batch)
        for k in ("mask", "code", "rot", "trans", "pm"):
            assert terms[k] < 1e-5, (k, terms[k])


def test_closest_symmetric_target_and_point_matching_agree_with_brute_force(rng):
    loss = _loss()
    R_gt = torch.as_tensor(random_rotation(rng, 6), dtype=torch.float32)
    R_pred = torch.as_tensor(random_rotation(rng, 6), dtype=torch.float32)
    obj = torch.zeros(6, dtype=torch.long)
    k, target = loss.closest_symmetric(R_pred, R_gt, obj)
    from symnet.geometry import rotation_angle_deg

    angles = np.stack([rotation_angle_deg(R_gt.numpy() @ S, R_pred.numpy()) for S in SYM_R], 1)  # (6, K)
    assert (k.numpy() == angles.argmin(1)).all()
    # ADD-S style: min over symmetries of mean point distance, in object extents
    x = loss.points[0].numpy()
    ref = []
    for i in range(6):
        d = [np.linalg.norm(x @ R_pred[i].numpy().T - x @ (R_gt[i].numpy() @ S).T, axis=1).mean() for S in SYM_R]
        ref.append(min(d))
    got = loss.point_matching(R_pred, R_gt, obj).numpy()
    assert np.allclose(got, ref, atol=1e-5)
    extent = float((BoxObject().vertices.max(0) - BoxObject().vertices.min(0)).max())
    assert abs(np.abs(x).max() * 2 - 1.0) < 0.05 and extent == pytest.approx(60.0, abs=5)


def _point_matching_reference(loss: SymNetLoss, R_pred, R_gt, obj):
    """The loss's formula with autograd through every candidate: min over k of the mean distance."""
    x, S, t = loss.points[obj], loss.sym_R[obj], loss.sym_t[obj]
    gt_sym = (x.unsqueeze(1) @ S.transpose(-1, -2) + t.unsqueeze(2)) @ R_gt.transpose(1, 2).unsqueeze(1)
    dist = ((x @ R_pred.transpose(1, 2)).unsqueeze(1) - gt_sym).norm(dim=-1).mean(dim=-1)
    return dist.min(dim=1).values


def test_point_matching_value_and_gradient_equal_autograd_through_every_candidate(rng):
    """Only the argmin candidate is differentiated; the loss and its gradient must not change.
    Objects with different K (padded tables), random offsets t_k, random rotations."""
    loss = _loss(LossConfig(pm_points=128, sym_disc_step=0.2), [BoxObject(), _Cylinder(), BoxObject()])
    g = torch.Generator().manual_seed(3)
    loss.sym_t[2] = torch.randn(loss.sym_t.shape[1], 3, generator=g) * 0.1  # offsets in extents
    n = 12
    R_gt = torch.as_tensor(random_rotation(rng, n), dtype=torch.float32)
    r6 = matrix_to_rot6d(torch.as_tensor(random_rotation(rng, n), dtype=torch.float32))
    obj = torch.as_tensor(rng.integers(0, 3, n))
    from symnet.geometry import rot6d_to_matrix

    grads = []
    for f in (loss.point_matching, lambda R, Rg, o: _point_matching_reference(loss, R, Rg, o)):
        leaf = r6.clone().requires_grad_(True)
        value = f(rot6d_to_matrix(leaf), R_gt, obj)
        (value * torch.arange(1.0, n + 1)).sum().backward()
        grads.append((value.detach(), leaf.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-6)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-5)
    assert grads[0][1].abs().sum() > 0


def test_continuous_symmetry_discretised_at_the_loss_step():
    step = 0.05
    loss = _loss(LossConfig(pm_points=256, sym_disc_step=step), [_Cylinder()])
    assert loss.sym_R.shape[1] == math.ceil(math.pi / step)
    angle = 1.234  # any rotation about the axis is (almost) the GT
    c, s = math.cos(angle), math.sin(angle)
    Rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    R_gt = torch.eye(3)[None]
    out, batch = _batch_out(R_gt, (R_gt @ Rz))
    terms = loss(out, batch)
    # the nearest discretised symmetry is at most half a step (2 pi / n) away
    half_step = math.pi / math.ceil(math.pi / step)
    assert terms["pm"] < 0.5 * half_step + 1e-4  # radius 30 / extent 60 = 0.5
    assert terms["rot"] < half_step / 2
    tilt = torch.tensor([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)], [0, math.sin(0.3), math.cos(0.3)]])
    out, batch = _batch_out(R_gt, R_gt @ tilt)
    assert loss(out, batch)["pm"] > 0.05  # a tilt of the axis is a real error


def test_code_loss_counts_only_pixels_in_the_chosen_mask():
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    # wrong codes outside the amodal mask do not count ...
    out["code_logits"] = torch.where(batch["mask_amodal"][:, None] > 0, out["code_logits"], -out["code_logits"] + 5)
    loss = _loss()
    assert loss(out, batch)["code"] < 1e-6
    # ... but they do with the visible mask when that one is larger
    batch_v = dict(batch, mask_visib=torch.ones_like(batch["mask_visib"]))
    loss_v = _loss(LossConfig(pm_points=256, code_mask="visible"))
    assert loss_v(out, batch_v)["code"] > 0.1
    # L1 value on a hand example: all probabilities 0.5 -> |0.5 - b| = 0.5 everywhere
    out["code_logits"] = torch.zeros_like(out["code_logits"])
    assert loss(out, batch)["code"] == pytest.approx(0.5, abs=1e-6)
    bce = _loss(LossConfig(pm_points=256, code_loss="bce"))(out, batch)["code"]
    assert bce == pytest.approx(math.log(2), abs=1e-5)


def test_code_cell_index_is_the_code_the_inference_decodes():
    from symnet.infer import decode_code_bits

    g = torch.Generator().manual_seed(5)
    bits = (torch.rand(3, 6, 4, 5, generator=g) > 0.5).float()
    assert torch.equal(code_cell_index(bits), torch.as_tensor(decode_code_bits(bits)))


def test_cell_cross_entropy_is_the_masked_mean_of_minus_log_p_of_the_gt_cell_over_d():
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    d = batch["code_bits"].shape[1]
    loss = _loss(LossConfig(pm_points=256, code_loss="ce"))
    g = torch.Generator().manual_seed(2)
    cells = torch.randn(2, 2 ** d, 8, 8, generator=g)
    out["code_cell_logits"] = cells
    logp = cells.log_softmax(dim=1)
    idx = code_cell_index(batch["code_bits"])
    m = batch["mask_amodal"]
    want = -(logp.gather(1, idx[:, None])[:, 0] * m).sum() / (m.sum() * d)
    assert loss(out, batch)["code"] == pytest.approx(want.item(), rel=1e-5)
    # uniform cells: log(2^d) / d = log 2, BCE's value at chance
    out["code_cell_logits"] = torch.zeros_like(cells)
    assert loss(out, batch)["code"] == pytest.approx(math.log(2), abs=1e-6)
    # the GT cell far ahead: ~0
    out["code_cell_logits"] = _one_hot(idx, 2 ** d) * 40.0
    assert loss(out, batch)["code"] < 1e-6
    del out["code_cell_logits"]
    with pytest.raises(ValueError, match="set model.code_cells=true"):
        loss(out, batch)
    with pytest.raises(ValueError, match="bit_weighting"):
        _loss(LossConfig(pm_points=256, code_loss="ce", bit_weighting=True))


def _one_hot(idx: torch.Tensor, n: int) -> torch.Tensor:
    """(B, H, W) int64 -> (B, n, H, W) float one-hot."""
    return torch.nn.functional.one_hot(idx, n).permute(0, 3, 1, 2).float()


def test_mask_loss_l1_and_bce_values_and_the_bce_optimum_is_calibrated():
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    zero = {k: torch.zeros_like(out[k]) for k in ("mask_visib_logits", "mask_amodal_logits")}
    l1 = _loss()({**out, **zero}, batch)["mask"]
    assert l1 == pytest.approx(1.0, abs=1e-6)  # |0.5 - m| = 0.5 per pixel, two masks
    bce_loss = _loss(LossConfig(pm_points=256, mask_loss="bce"))
    assert bce_loss({**out, **zero}, batch)["mask"] == pytest.approx(2 * math.log(2), abs=1e-5)
    assert bce_loss(out, batch)["mask"] < 1e-6  # confident and right
    # a pixel that is on 30% of the time: BCE's best probability is 0.3, L1's is 0 (the median)
    target = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]).view(10, 1, 1)
    for kind, best in (("bce", 0.3), ("l1", 0.0)):
        logit = torch.zeros(1, 1, 1, 1, requires_grad=True)
        opt = torch.optim.SGD([logit], lr=0.5)
        for _ in range(400):
            o = {**out, "mask_visib_logits": logit.expand(10, 1, 1, 1), "mask_amodal_logits": logit.expand(10, 1, 1, 1)}
            b = {**batch, "mask_visib": target, "mask_amodal": target, "obj_index": torch.zeros(10, dtype=torch.long),
                 "code_bits": torch.zeros(10, 4, 1, 1), "R_allo": torch.eye(3)[None].repeat(10, 1, 1),
                 "site": batch["site"][:1].expand(10, 3)}
            o = {**o, "code_logits": torch.zeros(10, 4, 1, 1), "r6d": out["r6d"][:1].expand(10, 6),
                 "R_allo": b["R_allo"], "site": b["site"]}
            opt.zero_grad()
            _loss(LossConfig(pm_points=256, mask_loss=kind))(o, b)["loss"].backward()  # only the mask term depends on it
            opt.step()
        assert float(torch.sigmoid(logit.detach())) == pytest.approx(best, abs=0.03), kind


def test_hierarchical_bit_weights():
    bits = torch.zeros(1, 3, 4, 4)
    prob = torch.zeros(1, 3, 4, 4)
    prob[0, 1, :2] = 1.0  # bit 1: half wrong -> H = 0.5; bit 0 right; bit 2 a quarter wrong
    prob[0, 2, :1] = 1.0
    w = bit_weights(prob, bits, torch.ones(1, 1, 4, 4))  # sigma 3, ZebraPose's
    raw = torch.exp(3.0 * torch.tensor([0.0, 0.0, 0.25]))  # exp(sigma * min(H, 0.5 - H))
    assert torch.allclose(w, raw / raw.mean(), atol=1e-6)
    assert w.mean() == pytest.approx(1.0)


def test_gradients_reach_every_prediction(rng):
    R_gt = torch.as_tensor(random_rotation(rng, 3), dtype=torch.float32)
    out, batch = _batch_out(R_gt, torch.as_tensor(random_rotation(rng, 3), dtype=torch.float32))
    for k in ("mask_visib_logits", "mask_amodal_logits", "code_logits", "r6d", "site", "R_allo"):
        out[k] = (out[k] * 0.01).requires_grad_(True)
    out["site"] = out["site"] + torch.tensor([0.1, 0.1, 50.0])
    out["site"].retain_grad()
    _loss()(out, batch)["loss"].backward()
    for k in ("mask_visib_logits", "mask_amodal_logits", "code_logits", "r6d", "site", "R_allo"):
        assert out[k].grad is not None and out[k].grad.abs().sum() > 0, k


def _deep_reference(logits: torch.Tensor, bits: torch.Tensor, amodal: torch.Tensor) -> float:
    """deep_code_loss of one level written cell by cell."""
    b, d, h, w = logits.shape
    f = bits.shape[-1] // w
    num = den = 0.0
    for i in range(b):
        for y in range(h):
            for x in range(w):
                m = amodal[i, 0, y * f:(y + 1) * f, x * f:(x + 1) * f]
                cover = float(m.float().mean())
                if cover == 0:
                    continue
                den += cover
                for k in range(d):
                    target = float((bits[i, k, y * f:(y + 1) * f, x * f:(x + 1) * f] * m).sum() / m.sum())
                    p = float(torch.sigmoid(logits[i, k, y, x]))
                    num += cover * -(target * math.log(p) + (1 - target) * math.log(1 - p))
    return num / (den * d)


def test_deep_code_loss_matches_a_cell_by_cell_reference():
    g = torch.Generator().manual_seed(3)
    bits = (torch.rand(2, 3, 16, 16, generator=g) > 0.5).float()
    amodal = torch.zeros(2, 1, 16, 16)
    amodal[0, 0, 2:11, 3:14] = 1.0
    amodal[1, 0, 5:16, 0:7] = 1.0
    levels = [torch.randn(2, 3, 4, 4, generator=g), torch.randn(2, 3, 8, 8, generator=g)]
    got = deep_code_loss(levels, bits, amodal)
    want = sum(_deep_reference(lv, bits, amodal) for lv in levels)
    assert float(got) == pytest.approx(want, rel=1e-5)
    # cells without object pixels do not count
    empty = torch.nn.functional.adaptive_avg_pool2d(amodal, 4) == 0
    moved = torch.where(empty, levels[0] + 7.0, levels[0])
    assert float(deep_code_loss([moved], bits, amodal)) == pytest.approx(float(deep_code_loss(levels[:1], bits, amodal)))
    # the minimum is at the logits of each cell's fraction of 1-bits: zero gradient there
    frac = (torch.nn.functional.adaptive_avg_pool2d(bits * amodal, 4)
            / torch.nn.functional.adaptive_avg_pool2d(amodal, 4).clamp_min(1e-6)).clamp(1e-4, 1 - 1e-4)
    best = torch.logit(frac).requires_grad_(True)
    deep_code_loss([best], bits, amodal).backward()
    assert best.grad.abs().max() < 1e-5


def test_deep_weight_adds_the_deep_term_to_the_loss():
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    so = out["code_logits"].shape[-1]
    out["deep_code_logits"] = [torch.zeros(2, out["code_logits"].shape[1], so // 4, so // 4)]
    plain = _loss()(out, batch)
    deep = _loss(LossConfig(pm_points=256, deep_weight=2.0))(out, batch)
    assert float(deep["deep"]) > 0 and float(plain["deep"]) == 0.0
    assert float(deep["loss"]) == pytest.approx(float(plain["loss"]) + 2.0 * float(deep["deep"]), rel=1e-6)


@pytest.mark.parametrize("kind", ["l1", "bce"])
def test_hidden_amodal_weight_weighs_only_the_amodal_terms_hidden_pixels(kind):
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    g = torch.Generator().manual_seed(5)
    amodal = torch.ones_like(batch["mask_visib"])
    batch = {**batch, "mask_amodal": amodal}
    hidden = (amodal * (1 - batch["mask_visib"]))[:, None]
    logits = torch.randn(out["mask_amodal_logits"].shape, generator=g)
    out = {**out, "mask_amodal_logits": logits}
    p, t = torch.sigmoid(logits), amodal[:, None]
    per_px = (p - t).abs() if kind == "l1" else torch.nn.functional.binary_cross_entropy_with_logits(logits, t, reduction="none")
    vis_term = float(_loss(LossConfig(pm_points=256, mask_loss=kind))({**out, "mask_amodal_logits": torch.full_like(logits, 20.0)}, batch)["mask"])
    for w in (1.0, 4.0):
        got = float(_loss(LossConfig(pm_points=256, mask_loss=kind, hidden_amodal_weight=w))(out, batch)["mask"])
        assert got == pytest.approx(vis_term + float((per_px * (1 + (w - 1) * hidden)).mean()), abs=1e-5), (kind, w)


def test_relative_depth_loss_is_the_mean_relative_depth_error_whatever_the_box_side():
    R = torch.eye(3)[None].repeat(4, 1, 1)
    out, batch = _batch_out(R, R)
    rel_err = torch.tensor([0.02, -0.05, 0.10, 0.0])
    for side in (1.0, 0.4):  # SITE's z is t_z * s / f: a smaller (occluded) box, the same depth error
        batch["site"] = torch.tensor([[0.01, -0.02, 700.0 * side]]).repeat(4, 1)
        out["site"] = batch["site"].clone()
        out["site"][:, 2] *= 1 + rel_err
        site = _loss()(out, batch)["trans"]
        rel = _loss(LossConfig(pm_points=256, depth_loss="relative"))(out, batch)["trans"]
        assert float(rel) == pytest.approx(float(rel_err.abs().mean()) / 3, rel=1e-5)
        assert float(site) == pytest.approx(float((700.0 * side * rel_err).abs().mean()) / 1000.0 / 3, rel=1e-5)
        # depth_weight scales the depth term alone, beside the centre terms
        out["site"][:, 0] += 0.03
        for form in ("site", "relative"):
            one, two = (_loss(LossConfig(pm_points=256, depth_loss=form, depth_weight=w))(out, batch)["trans"]
                        for w in (1.0, 2.0))
            assert float(two - one) == pytest.approx(float(one) - 0.03 / 3, rel=1e-5)


def test_table_length_mismatch_is_an_error():
    with pytest.raises(ValueError, match="one entry per object"):
        SymNetLoss(LossConfig(), [torch.eye(3)[None]], [], [1.0], 1.0)


@pytest.fixture(scope="module")
def mixture_object(tmp_path_factory):
    """The built-in mixture object 4 (a cylinder with a knob) and its 4-bit SymCode table with the
    built-in parts file (body: turns about z and the half turn about x; knob: no symmetry)."""
    from symnet import bop
    from symnet.encoding import encode_object
    from symnet.symmetry import validate_parts
    from symnet.synth import builtin_parts, write_builtin_models

    models = tmp_path_factory.mktemp("mixture") / "models"
    write_builtin_models(models, [4])
    model = bop.load_object_models(models, [4])[4]
    return model, encode_object(model, 4, parts=validate_parts(builtin_parts())[4], min_vertices=20000)


def test_hidden_part_tables_give_the_mixture_bodys_group_and_the_codes_only_its_parts_carry(mixture_object):
    from symnet.encoding import encode_object
    from symnet.model.losses import hidden_part_tables

    model, table = mixture_object
    (body,), part_codes = hidden_part_tables([table], 4, 0.1)
    R, t = body
    assert R.shape == (2 * math.ceil(math.pi / 0.1), 3, 3) and torch.allclose(t, torch.zeros_like(t), atol=1e-9)
    # each transform keeps the axis line (z to +-z) and is a rotation
    assert torch.allclose(R[:, 2, 2].abs(), torch.ones(len(R)), atol=1e-6)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R)), atol=1e-6)
    codes = np.asarray(table.codes)
    in_body = np.asarray(table.group_id) == np.bincount(table.group_id).argmax()
    shown = part_codes[0].nonzero().flatten().numpy()
    assert len(shown) > 0 and not np.isin(codes[in_body], shown).any() and np.isin(codes[~in_body], shown).any()
    # one-group objects (no parts file) have no body to switch to
    (none,), none_codes = hidden_part_tables([encode_object(model, 4, min_vertices=20000)], 4, 0.1)
    assert none is None and not none_codes.any()


def test_hidden_part_px_takes_the_body_symmetries_only_where_the_crop_shows_no_part(mixture_object):
    model, table = mixture_object
    rng = np.random.default_rng(3)
    R_gt = torch.as_tensor(random_rotation(rng, 2), dtype=torch.float32)
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0]))  # the body's half turn about x
    out, batch = _batch_out(R_gt, R_gt @ flip, b_size=8)
    part_code = int(np.flatnonzero(_part_codes(table))[0])
    body_code = int(np.setdiff1d(np.arange(16), np.flatnonzero(_part_codes(table)))[0])
    vis = torch.ones(2, 8, 8)
    cells = torch.full((2, 8, 8), body_code)
    cells[1, :2, :3] = part_code  # crop 1 shows 6 pixels of the knob's codes, crop 0 none
    batch.update(mask_visib=vis, mask_amodal=vis, code_bits=((cells[:, None] >> torch.arange(3, -1, -1)[None, :, None, None]) & 1).float())
    cfg = LossConfig(pm_points=128, sym_disc_step=0.1, hidden_part_px=4)
    # two objects (the same model twice), so that rows n + i of the body tables are exercised
    loss = build_loss(cfg, [model, model], z_scale=1000.0, tables=[table, table], bits=4)
    batch["obj_index"] = torch.tensor([1, 1])
    assert loss.symmetry_rows(batch).tolist() == [3, 1]  # body row for crop 0, annotation row for crop 1
    assert loss.points.shape == (2, 128, 3) and loss.sym_t.shape[0] == 4
    pm = loss.point_matching(out["R_allo"], R_gt, loss.symmetry_rows(batch))
    assert pm[0] < 1e-5 < 0.1 < pm[1]  # the flip is free only where the knob is hidden
    off = build_loss(LossConfig(pm_points=128, sym_disc_step=0.1), [model], z_scale=1000.0)
    assert (off.point_matching(out["R_allo"], R_gt, torch.zeros(2, dtype=torch.long)) > 0.1).all()
    with pytest.raises(ValueError, match="code tables"):
        build_loss(cfg, [model], z_scale=1000.0)


def _part_codes(table) -> np.ndarray:
    from symnet.model.losses import hidden_part_tables

    return hidden_part_tables([table], 4, 0.1)[1][0].numpy()


def test_code_loss_takes_the_soft_target_when_the_batch_has_one():
    """``code_soft`` (data.code_supersample) replaces the hard bits as the code term's target: BCE
    is minimal where the probabilities equal it, and its value is the masked mean of BCE(p, y)."""
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    g = torch.Generator().manual_seed(1)
    soft = torch.rand(batch["code_bits"].shape, generator=g)
    loss = _loss(LossConfig(pm_points=256, code_loss="bce"))
    out["code_logits"] = torch.logit(soft)
    at_soft = loss(out, dict(batch, code_soft=soft))["code"]
    m = batch["mask_amodal"][:, None]
    entropy = -(soft * soft.log() + (1 - soft) * (1 - soft).log())
    assert at_soft == pytest.approx(float((entropy * m).sum() / (m.sum() * soft.shape[1])), rel=1e-5)
    assert loss(out, batch)["code"] > at_soft + 0.1  # the same logits against the hard bits
    out["code_logits"] = torch.logit(soft * 0.8 + 0.1)
    assert loss(out, dict(batch, code_soft=soft))["code"] > at_soft


def test_mask_loss_takes_the_soft_masks_when_the_batch_has_them():
    """``mask_visib_soft`` / ``mask_amodal_soft`` (data.mask_supersample) replace the hard masks as the
    mask term's targets (BCE minimal at them, its value their mean entropy), while the code term keeps
    the hard amodal mask as its region."""
    R = torch.eye(3)[None].repeat(2, 1, 1)
    out, batch = _batch_out(R, R)
    g = torch.Generator().manual_seed(2)
    vis, amo = (torch.rand(batch["mask_amodal"].shape, generator=g).clamp(0.02, 0.98) for _ in range(2))
    soft = dict(batch, mask_visib_soft=vis, mask_amodal_soft=amo)
    loss = _loss(LossConfig(pm_points=256, mask_loss="bce"))
    out["mask_visib_logits"], out["mask_amodal_logits"] = torch.logit(vis)[:, None], torch.logit(amo)[:, None]
    at_soft = loss(out, soft)
    entropy = sum(float(-(p * p.log() + (1 - p) * (1 - p).log()).mean()) for p in (vis, amo))
    assert at_soft["mask"] == pytest.approx(entropy, rel=1e-5)
    assert loss(out, batch)["mask"] > at_soft["mask"] + 0.1  # the same logits against the hard masks
    assert at_soft["code"] == pytest.approx(float(loss(out, batch)["code"]))
