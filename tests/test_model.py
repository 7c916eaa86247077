"""SymNet network: shapes, gradients of every output, object conditioning, pose decoding, CPR."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from _synth_crops import (
    BITS,
    BoxObject,
    SynthCrops,
    make_sample,
    random_poses,
    sym_rotation_error_deg,
)

from symnet.config import LossConfig, ModelConfig
from symnet.geometry import allo_to_ego, rot6d_to_matrix, site_decode
from symnet.model import CPR, SymNet
from symnet.model.losses import build_loss


@pytest.fixture(autouse=True)
def _one_thread():
    # the test machine is shared by several jobs: one thread avoids oversubscription stalls
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


TINY = dict(backbone="resnet18", backbone_layers=3, input_size=64, output_size=32, bits=BITS,
            decoder_channels=32, cpr_channels=32, cpr_fc=64, channels_last=False)


def _inputs(b: int, s: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[572.4, 0, 320], [0, 573.6, 240], [0, 0, 1.0]]).expand(b, 3, 3).clone()
    return (torch.rand(b, 3, s, s, generator=g), torch.arange(b) % 3,
            torch.rand(b, 2, generator=g) * 200 + 200, torch.rand(b, generator=g) * 100 + 80, K)


@pytest.mark.parametrize("kw", [
    {}, {"obj_conditioning": "embedding"}, {"output_size": 64}, {"output_size": 16, "cpr_coords": False},
    {"dilated": True, "backbone_layers": 4}, {"backbone": "resnet50", "backbone_layers": 2}, {"norm": "group"},
    {"backbone_width": 16}, {"backbone": "resnet50", "backbone_layers": 3, "backbone_width": 8},
    {"cpr_amodal_depth": True, "cpr_mask_moments": True},
    {"code_cells": True}, {"code_cells": True, "obj_conditioning": "embedding", "deep_heads": True},
    {"cpr_split_fc": True}, {"cpr_strides": 2}, {"cpr_strides": 1, "output_size": 16},
])
def test_shapes_and_gradients_of_every_output(kw):
    torch.manual_seed(0)
    cfg = ModelConfig(**{**TINY, **kw})
    model = SymNet(cfg, [1, 5, 7])
    img, obj, c, s, K = _inputs(2, cfg.input_size)
    img.requires_grad_(True)
    out = model(img, obj, c, s, K)
    so, b = cfg.output_size, 2
    shapes = {"mask_visib_logits": (b, 1, so, so), "mask_amodal_logits": (b, 1, so, so),
              "code_logits": (b, BITS, so, so), "r6d": (b, 6), "site": (b, 3), "R": (b, 3, 3),
              "R_allo": (b, 3, 3), "t_mm": (b, 3)}
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
        assert torch.isfinite(out[key]).all(), key
        model.zero_grad()
        img.grad = None
        out = model(img, obj, c, s, K)
        out[key].float().pow(2).sum().backward()
        # end to end: every output reaches the image and the first encoder conv
        assert img.grad is not None and img.grad.abs().sum() > 0, key
        assert model.encoder.stem[0].weight.grad.abs().sum() > 0, key
    R = out["R"].detach()
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(b, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(b), atol=1e-5)


def test_group_norm_makes_each_sample_independent_of_its_batch():
    # model.norm=group: no BatchNorm left, so in training mode a sample's outputs are the same
    # alone or in a batch (with BatchNorm they depend on the batch's statistics)
    torch.manual_seed(0)
    model = SymNet(ModelConfig(**TINY, norm="group"), [1, 5, 7]).train()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    img, obj, c, s, K = _inputs(3, TINY["input_size"])
    full = model(img, obj, c, s, K)
    alone = model(img[1:2], obj[1:2], c[1:2], s[1:2], K[1:2])
    for key in ("code_logits", "mask_amodal_logits", "r6d", "t_mm"):
        assert torch.allclose(full[key][1:2], alone[key], atol=1e-4), key
    bn = SymNet(ModelConfig(**TINY), [1, 5, 7]).train()
    assert not torch.allclose(bn(img, obj, c, s, K)["code_logits"][1:2],
                              bn(img[1:2], obj[1:2], c[1:2], s[1:2], K[1:2])["code_logits"], atol=1e-4)


def test_pose_outputs_are_decoded_from_r6d_and_site():
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY)
    model = SymNet(cfg, [3]).eval()
    img, obj, c, s, K = _inputs(3, 64)
    obj = torch.zeros(3, dtype=torch.long)
    with torch.no_grad():
        out = model(img, obj, c, s, K)
    t = site_decode(out["site"], K, c, s)
    assert torch.allclose(out["t_mm"], t)
    assert torch.allclose(out["R"], allo_to_ego(rot6d_to_matrix(out["r6d"]), t), atol=1e-6)
    # the head starts near a sensible pose: identity rotation, depth of a few hundred mm
    assert (out["t_mm"][:, 2] > 100).all()


def test_object_channels_select_each_samples_object():
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY)
    model = SymNet(cfg, [1, 2]).eval()
    img, _, c, s, K = _inputs(1, 64)
    img2 = img.expand(2, -1, -1, -1)
    with torch.no_grad():
        a = model(img2, torch.tensor([0, 1]), c.expand(2, 2), s.expand(2), K.expand(2, 3, 3))
    # same image, different objects: the object-specific channels differ
    assert not torch.allclose(a["code_logits"][0], a["code_logits"][1])
    with torch.no_grad():
        b = model(img, torch.tensor([1]), c, s, K)
    assert torch.allclose(a["code_logits"][1], b["code_logits"][0], atol=1e-5)
    # the per-sample 1x1 conv equals the full multi-object conv followed by a gather
    with torch.no_grad():
        x = (img2 - model.mean) / model.std
        full = model.head[1](model.head[0](model.decoder(model.encoder(x))))
        full = full.view(2, 2, 2 + BITS, *full.shape[-2:])
        gathered = torch.stack([full[0, 0], full[1, 1]])
        assert torch.allclose(model.dense(img2, torch.tensor([0, 1])), gathered, atol=1e-5)


@pytest.mark.parametrize("conditioning", ["channels", "embedding"])
def test_deep_heads_add_coarse_code_maps_and_change_nothing_else(conditioning):
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY, obj_conditioning=conditioning, deep_heads=True)
    model = SymNet(cfg, [1, 5, 7]).eval()
    plain = SymNet(ModelConfig(**TINY, obj_conditioning=conditioning), [1, 5, 7]).eval()
    missing, unexpected = plain.load_state_dict(model.state_dict(), strict=False)
    assert not missing and all(k.startswith("deep_heads.") for k in unexpected) and unexpected
    img, obj, c, s, K = _inputs(3, cfg.input_size)
    with torch.no_grad():
        out, ref = model(img, obj, c, s, K), plain(img, obj, c, s, K)
    for key in ("code_logits", "mask_amodal_logits", "r6d", "t_mm"):
        assert torch.equal(out[key], ref[key]), key
    # TINY: encoder to layer3 (stride 16) -> the decoder's entry (4x4) and its stride-8 level (8x8)
    deep = out["deep_code_logits"]
    assert [tuple(d.shape) for d in deep] == [(3, BITS, 4, 4), (3, BITS, 8, 8)]
    # each sample gets its own object's channels of the multi-object 1x1 conv
    with torch.no_grad():
        levels = model.decoder.levels(model.encoder((img - model.mean) / model.std))
        for d, j, head in zip(deep, model.deep_levels, model.deep_heads):
            full = head(levels[j]).view(3, 3, BITS, *d.shape[-2:])
            assert torch.allclose(d, full[torch.arange(3), obj], atol=1e-6)
    # and their loss trains the encoder
    model.train()
    model(img, obj, c, s, K)["deep_code_logits"][0].pow(2).sum().backward()
    assert model.encoder.stem[0].weight.grad.abs().sum() > 0


def test_missing_pretrained_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="pretrained_path"):
        SymNet(ModelConfig(**TINY, pretrained_path=str(tmp_path / "none.pth")), [1])
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth"):
        SymNet(ModelConfig(**TINY, pretrained_path=str(bad)), [1])


def test_pretrained_backbone_weights_are_loaded(tmp_path):
    import torchvision

    torch.manual_seed(1)
    ref = torchvision.models.resnet18(weights=None)
    torch.save(ref.state_dict(), tmp_path / "r18.pth")
    model = SymNet(ModelConfig(**TINY, pretrained_path=str(tmp_path / "r18.pth")), [1])
    assert torch.equal(model.encoder.stem[0].weight, ref.conv1.weight)
    assert torch.equal(model.encoder.layers[2][0].conv1.weight, ref.layer3[0].conv1.weight)


@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_backbone_width_scales_every_stage_and_keeps_torchvisions_layout(backbone):
    import torchvision

    from symnet.model.net import Encoder

    ref = getattr(torchvision.models, backbone)(weights=None)
    ref_shapes = {k: v.shape for k, v in ref.state_dict().items() if not k.startswith("fc.")}
    enc = Encoder(ModelConfig(**{**TINY, "backbone": backbone, "backbone_layers": 4, "backbone_width": 32}))
    # same module tree (names, block counts); every weight's channel counts halved
    def torchvision_name(key):
        key = key.replace("stem.0.", "conv1.").replace("stem.1.", "bn1.")
        return re.sub(r"^layers\.(\d)\.", lambda m: f"layer{int(m[1]) + 1}.", key)

    shapes = {torchvision_name(k): v.shape for k, v in enc.state_dict().items()}
    assert shapes.keys() == ref_shapes.keys()
    for key, shape in ref_shapes.items():
        half = tuple(n // 2 if n > 3 else n for n in shape[:2]) + tuple(shape[2:])
        assert tuple(shapes[key]) == half, key
    feats = enc(torch.randn(2, 3, 64, 64))
    assert [f.shape[1] for f in feats] == enc.channels
    assert enc.channels == [c // 2 for c in Encoder(ModelConfig(**{**TINY, "backbone": backbone,
                                                                     "backbone_layers": 4})).channels]
    # torchvision's initialisation: BatchNorm at identity, conv weights with kaiming fan_out std
    conv = enc.layers[1][0].conv1
    std = (2.0 / (conv.out_channels * conv.kernel_size[0] * conv.kernel_size[1])) ** 0.5
    assert abs(conv.weight.std().item() / std - 1) < 0.1
    assert torch.all(enc.stem[1].weight == 1) and torch.all(enc.stem[1].bias == 0)


def test_bad_backbone_width_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="backbone_width must be a positive multiple of 8, got 12"):
        SymNet(ModelConfig(**{**TINY, "backbone_width": 12}), [1])
    with pytest.raises(ValueError, match="pretrained_path needs model.backbone_width 64"):
        SymNet(ModelConfig(**{**TINY, "backbone_width": 32}, pretrained_path=str(tmp_path / "r18.pth")), [1])


def test_teacher_maps_replace_cprs_input_only_for_the_chosen_samples():
    from symnet.model.net import gt_cpr_maps

    torch.manual_seed(0)
    cfg = ModelConfig(**TINY)
    model = SymNet(cfg, [1, 5]).eval()  # BatchNorm in eval: each sample independent of the batch
    img, obj, c, s, K = _inputs(2, cfg.input_size)
    so, g = cfg.output_size, torch.Generator().manual_seed(3)
    batch = {"mask_visib": (torch.rand(2, so, so, generator=g) > 0.5).float(),
             "mask_amodal": (torch.rand(2, so, so, generator=g) > 0.3).float(),
             "code_bits": (torch.rand(2, BITS, so, so, generator=g) > 0.5).float()}
    gt = gt_cpr_maps(batch)
    assert gt.shape == (2, 2 + BITS, so, so)
    assert torch.equal(gt[:, 0], batch["mask_visib"]) and torch.equal(gt[:, 2:], batch["code_bits"])
    with torch.no_grad():
        plain = model(img, obj, c, s, K)
        mixed = model(img, obj, c, s, K, teacher_maps=(gt, torch.tensor([True, False])))
        on_gt = model.pose_from_maps(gt, obj, c, s, K)
    for key in ("mask_visib_logits", "mask_amodal_logits", "code_logits"):
        assert torch.equal(mixed[key], plain[key]), key  # the dense maps never change
    for key in ("r6d", "site", "R", "t_mm"):
        assert torch.allclose(mixed[key][0], on_gt[key][0], atol=1e-5), key  # sample 0 reads the GT
        assert torch.allclose(mixed[key][1], plain[key][1], atol=1e-5), key  # sample 1 its predictions
    assert not torch.allclose(plain["r6d"][0], on_gt["r6d"][0], atol=1e-3)
    # per-pixel use (loss.cpr_gt_maps_region): CPR reads the GT where use, its prediction elsewhere
    use = torch.rand(gt.shape, generator=g) > 0.5
    with torch.no_grad():
        pixelwise = model(img, obj, c, s, K, teacher_maps=(gt, use))
        pred = torch.sigmoid(torch.cat([plain["mask_visib_logits"], plain["mask_amodal_logits"], plain["code_logits"]], 1))
        on_mix = model.pose_from_maps(torch.where(use, gt, pred), obj, c, s, K)
    for key in ("r6d", "site", "R", "t_mm"):
        assert torch.allclose(pixelwise[key], on_mix[key], atol=1e-5), key


@pytest.mark.parametrize("detach", [False, True])
def test_cpr_detach_maps_stops_only_the_pose_gradient_into_the_dense_heads(detach):
    torch.manual_seed(0)
    model = SymNet(ModelConfig(**{**TINY, "cpr_detach_maps": detach}), [1, 5])
    img, obj, c, s, K = _inputs(2, 64, seed=1)
    out = model(img, obj, c, s, K)
    out["r6d"].square().sum().backward()  # a pose-only loss
    head = [p for n, p in model.named_parameters() if n.startswith(("encoder.", "decoder.", "head."))]
    cpr = [p for n, p in model.named_parameters() if n.startswith("cpr.")]
    assert head and any(p.grad is not None and p.grad.abs().sum() > 0 for p in cpr)  # CPR always learns
    reached = any(p.grad is not None and p.grad.abs().sum() > 0 for p in head)
    assert reached != detach
    # the forward outputs are the same either way
    twin = SymNet(ModelConfig(**{**TINY, "cpr_detach_maps": not detach}), [1, 5])
    twin.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b = model.eval()(img, obj, c, s, K), twin.eval()(img, obj, c, s, K)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("cpr_coords", [True, False])
def test_pose_from_maps_is_the_forward_pose_of_the_dense_maps(cpr_coords):
    """forward's pose is CPR on the sigmoid of its own mask and code logits (what
    benchmarks/cpr_oracle.py replaces by the GT maps)."""
    torch.manual_seed(0)
    model = SymNet(ModelConfig(**{**TINY, "cpr_coords": cpr_coords}), [3, 5, 7]).eval()
    img, obj, c, s, K = _inputs(4, 64, seed=2)
    with torch.no_grad():
        out = model(img, obj, c, s, K)
        maps = torch.sigmoid(torch.cat([out["mask_visib_logits"], out["mask_amodal_logits"], out["code_logits"]], 1))
        pose = model.pose_from_maps(maps, obj, c, s, K)
    assert set(pose) == {"r6d", "site", "R_allo", "R", "t_mm"}
    for k, v in pose.items():
        assert torch.allclose(v, out[k], atol=1e-6), k
    # and it depends on the maps: other maps, another pose
    with torch.no_grad():
        other = model.pose_from_maps(1.0 - maps, obj, c, s, K)
    assert not torch.allclose(other["r6d"], pose["r6d"])


def test_cpr_regresses_pose_of_rendered_code_maps():
    """CPR alone, fed GT masks + code bits of analytic renderings, learns the rotation
    (symmetry-aware) of crops it has not seen far better than chance."""
    torch.manual_seed(0)
    train = [make_sample(R, t, 64, 32) for R, t in random_poses(384, seed=1)]
    test = [make_sample(R, t, 64, 32) for R, t in random_poses(64, seed=2)]

    def maps(samples):
        x = torch.stack([torch.cat([s["mask_visib"][None], s["mask_amodal"][None], s["code_bits"]])
                         for s in samples])
        return x, torch.stack([s["R_allo"] for s in samples])

    x_tr, R_tr = maps(train)
    x_te, R_te = maps(test)
    cpr = CPR(2 + BITS, 32, 1, channels=64, fc=256)
    loss_fn = build_loss(LossConfig(), [BoxObject()], z_scale=1.0)
    opt = torch.optim.Adam(cpr.parameters(), 2e-3)
    obj = torch.zeros(len(x_tr), dtype=torch.long)
    g = torch.Generator().manual_seed(0)
    for _ in range(400):
        idx = torch.randint(0, len(x_tr), (64,), generator=g)
        r6d, _ = cpr(x_tr[idx], obj[idx])
        R = rot6d_to_matrix(r6d)
        _, target = loss_fn.closest_symmetric(R, R_tr[idx], obj[idx])
        loss = loss_fn.point_matching(R, R_tr[idx], obj[idx]).mean() + (R - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        R_pred = rot6d_to_matrix(cpr(x_te, torch.zeros(len(x_te), dtype=torch.long))[0]).numpy()
    err = sym_rotation_error_deg(R_pred, R_te.numpy())
    # chance (identity for every crop, 4 symmetries) is about 90 degrees median
    chance = sym_rotation_error_deg(np.tile(np.eye(3), (len(R_te), 1, 1)), R_te.numpy())
    assert np.median(chance) > 60
    print("CPR held-out median rotation error (deg):", float(np.median(err)))
    assert np.median(err) < 12, np.median(err)


def test_dataset_helper_matches_the_sample_contract():
    s = SynthCrops(1)[0]
    assert s["image"].shape == (3, 64, 64) and 0 <= s["image"].min() and s["image"].max() <= 1
    assert s["code_bits"].shape == (BITS, 32, 32)
    assert (s["code_bits"] * (1 - s["mask_amodal"])).sum() == 0


def test_decoder_coords_are_pixel_centres_and_reach_every_fuse():
    from symnet.config import ModelConfig
    from symnet.model.net import SymNet, pixel_coords

    c = pixel_coords(torch.zeros(2, 5, 3, 4))
    assert c.shape == (2, 2, 3, 4)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-1.0, -1 / 3, 1 / 3, 1.0]))
    assert torch.allclose(c[1, 1, :, 0], torch.tensor([-1.0, 0.0, 1.0]))
    cfg = dict(backbone="resnet18", backbone_layers=3, input_size=64, output_size=32, bits=4,
               decoder_channels=32, cpr_channels=32, cpr_fc=32, channels_last=False)
    plain, coords = SymNet(ModelConfig(**cfg), [1]), SymNet(ModelConfig(**cfg, decoder_coords=True), [1])
    for f0, f1 in zip(plain.decoder.fuse, coords.decoder.fuse):
        assert f1[0].in_channels == f0[0].in_channels + 2
    # a constant image gives position-dependent maps only through the coordinates
    torch.manual_seed(0)
    coords.eval()
    with torch.no_grad():
        y = coords.dense(torch.full((1, 3, 64, 64), 0.5), torch.zeros(1, dtype=torch.long))
    assert y.shape == (1, 2 + 4, 32, 32) and (y[0, :, 16, 2] - y[0, :, 16, 29]).abs().max() > 1e-4


def test_blur_maps_matches_opencv_and_keeps_mass_and_constants():
    import cv2

    from symnet.model.net import blur_maps

    g = torch.Generator().manual_seed(3)
    maps = (torch.rand(2, 3, 20, 17, generator=g) > 0.6).float()
    assert blur_maps(maps, 0.0) is maps
    for sigma in (0.4, 0.8, 1.7):
        out = blur_maps(maps, sigma)
        r = max(1, int(np.ceil(3 * sigma)))
        ref = np.stack([[cv2.GaussianBlur(m.numpy(), (2 * r + 1, 2 * r + 1), sigma, borderType=cv2.BORDER_REPLICATE)
                         for m in sample] for sample in maps])
        assert out.shape == maps.shape and np.abs(out.numpy() - ref).max() < 1e-5
    blob = torch.zeros(1, 1, 24, 24)
    blob[..., 9:14, 8:12] = 1.0  # away from the border: the blur only moves mass
    assert float(blur_maps(blob, 1.0).sum()) == pytest.approx(20.0, abs=1e-4)
    assert torch.allclose(blur_maps(torch.full((1, 2, 6, 6), 0.7), 1.2), torch.full((1, 2, 6, 6), 0.7))
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        blur_maps(maps, -0.5)


def _option_and_plain(option: str, inputs_seed: int, maps_seed: int):
    """A model with the weightless CPR ``option`` on, its plain twin with the same weights, four
    samples' inputs (objects 0/1) and random CPR input maps (B, 2 + d, So, So)."""
    torch.manual_seed(0)
    with_option = SymNet(ModelConfig(**{**TINY, option: True}), [3, 5]).eval()
    plain = SymNet(ModelConfig(**TINY), [3, 5]).eval()
    plain.load_state_dict(with_option.state_dict())  # the option has no weights
    img, obj, c, s, K = _inputs(4, 64, seed=inputs_seed)
    g = torch.Generator().manual_seed(maps_seed)
    maps = torch.rand(4, 2 + TINY["bits"], TINY["output_size"], TINY["output_size"], generator=g)
    return with_option, plain, (obj % 2, c, s, K), maps


def test_cpr_gate_codes_is_cpr_on_the_codes_times_the_amodal_mask():
    gated, plain, (obj, c, s, K), maps = _option_and_plain("cpr_gate_codes", inputs_seed=4, maps_seed=1)
    masked = torch.cat([maps[:, :2], maps[:, 2:] * maps[:, 1:2]], dim=1)
    with torch.no_grad():
        a = gated.pose_from_maps(maps, obj, c, s, K)
        b = plain.pose_from_maps(masked, obj, c, s, K)
        assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
        assert not torch.allclose(plain.pose_from_maps(maps, obj, c, s, K)["r6d"], a["r6d"])
        # GT maps have no code outside the amodal mask: the gate leaves them as they are
        amodal = (maps[:, 1:2] > 0.5).float()
        gt = torch.cat([maps[:, :1], amodal, (maps[:, 2:] > 0.5).float() * amodal], dim=1)
        a, b = gated.pose_from_maps(gt, obj, c, s, K), plain.pose_from_maps(gt, obj, c, s, K)
        assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_expected_code_centres_agree_with_the_sum_over_every_code():
    import itertools

    from symnet.model.net import expected_code_centres

    g = torch.Generator().manual_seed(3)
    d = 3
    prob = torch.rand(2, d, 5, 4, generator=g, dtype=torch.float64)
    centres = torch.rand(2, 2 ** d, 3, generator=g, dtype=torch.float64) - 0.5
    ref = torch.zeros(2, 3, 5, 4, dtype=torch.float64)
    for bits in itertools.product((0, 1), repeat=d):  # bit 0 the most significant
        c = sum(b << (d - 1 - k) for k, b in enumerate(bits))
        p = torch.ones(2, 5, 4, dtype=torch.float64)
        for k, b in enumerate(bits):
            p = p * (prob[:, k] if b else 1 - prob[:, k])
        ref += p[:, None] * centres[:, c, :, None, None]
    assert torch.allclose(expected_code_centres(prob, centres), ref, atol=1e-12)
    # hard bits: exactly the centre of each pixel's code
    hard = (prob > 0.5).double()
    code = sum(hard[:, k].long() << (d - 1 - k) for k in range(d))  # (2, 5, 4)
    want = torch.stack([centres[i][code[i]] for i in range(2)]).permute(0, 3, 1, 2)
    assert torch.equal(expected_code_centres(hard, centres), want)
    with pytest.raises(ValueError, match="8 code centres for 2 bits"):
        expected_code_centres(prob[:, :2], centres)


def test_cpr_xyz_reads_the_code_centres_of_each_sample_object():
    from symnet.model.net import expected_code_centres

    torch.manual_seed(0)
    cfg = ModelConfig(**{**TINY, "cpr_xyz": True})
    model = SymNet(cfg, [3, 5]).eval()
    assert model.cpr.convs[0].in_channels == 2 + TINY["bits"] + 2 + 3
    g = torch.Generator().manual_seed(2)
    centres = torch.rand(2, 2 ** TINY["bits"], 3, generator=g) - 0.5
    model.set_code_centres(centres)
    with pytest.raises(ValueError, match=re.escape(f"expected (2, {2 ** TINY['bits']}, 3)")):
        model.set_code_centres(centres[:1])
    with pytest.raises(ValueError, match="needs model.cpr_xyz=true"):
        SymNet(ModelConfig(**TINY), [3]).set_code_centres(centres[:1])
    img, obj, c, s, K = _inputs(4, 64, seed=5)
    obj = obj % 2
    maps = torch.rand(4, 2 + TINY["bits"], TINY["output_size"], TINY["output_size"], generator=g)
    cpr_in = model._cpr_maps(maps, obj)
    xyz = expected_code_centres(maps[:, 2:], centres[obj]) * maps[:, 1:2]
    assert torch.allclose(cpr_in[:, 2 + TINY["bits"]:-2], xyz, atol=1e-6)
    # the centres are part of the checkpoint, and the pose depends on them
    twin = SymNet(cfg, [3, 5]).eval()
    twin.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b = model.pose_from_maps(maps, obj, c, s, K), twin.pose_from_maps(maps, obj, c, s, K)
        assert all(torch.equal(a[k], b[k]) for k in a)
        twin.set_code_centres(centres.flip(1))
        assert not torch.allclose(twin.pose_from_maps(maps, obj, c, s, K)["r6d"], a["r6d"])


def _soft_disc(size: int, radius_px: float, centre_px: tuple[float, float], supersample: int = 8) -> torch.Tensor:
    """(1, 1, size, size) coverage of a disc by each pixel (supersampled)."""
    n = size * supersample
    xy = (torch.arange(n, dtype=torch.float64) + 0.5) / supersample
    yy, xx = torch.meshgrid(xy, xy, indexing="ij")
    inside = ((xx - centre_px[0]) ** 2 + (yy - centre_px[1]) ** 2 <= radius_px ** 2).double()
    return inside.view(size, supersample, size, supersample).mean(dim=(1, 3))[None, None].float()


@pytest.mark.parametrize("radius_px,side_mm", [(20.0, 150.0), (11.5, 260.0), (27.0, 111.0)])
def test_amodal_depth_factor_gives_the_box_side_from_the_silhouette_area(radius_px, side_mm):
    # a disc of metric radius r_mm seen in a crop box of metric side Z covers r_px = r_mm / Z * So
    # pixels: Z = sqrt(A / a) with A = pi r_mm^2, whatever the size, to the soft mask's sub-pixel area
    from symnet.model.net import AMODAL_AREA_REF, amodal_depth_factor

    size = 64
    r_mm = radius_px / size * side_mm
    disc = _soft_disc(size, radius_px, (31.3, 33.8))
    area_mm2 = math.pi * r_mm ** 2
    side = amodal_depth_factor(disc) * math.sqrt(area_mm2 / AMODAL_AREA_REF)
    assert side.shape == (1, 1)
    assert abs(float(side) / side_mm - 1) < 2e-3
    assert torch.isfinite(amodal_depth_factor(torch.zeros(2, 1, 8, 8))).all()  # an empty mask: clamped


def test_cpr_amodal_depth_scales_the_raw_depth_by_the_amodal_area():
    from symnet.model.net import amodal_depth_factor

    scaled, plain, (obj, c, s, K), maps = _option_and_plain("cpr_amodal_depth", inputs_seed=2, maps_seed=3)
    maps[:, 1] *= torch.tensor([0.2, 0.5, 0.8, 1.0])[:, None, None]  # amodal masks of other areas
    with torch.no_grad():
        a, b = scaled.pose_from_maps(maps, obj, c, s, K), plain.pose_from_maps(maps, obj, c, s, K)
    raw = b["site"][:, 2] / plain.z_scale
    z = plain.z_scale * torch.exp(raw - 1) * amodal_depth_factor(maps[:, 1:2])[:, 0]
    assert torch.allclose(a["site"][:, 2], z, rtol=1e-5)
    assert torch.allclose(a["site"][:, :2], b["site"][:, :2]) and torch.allclose(a["R"], b["R"])
    assert torch.allclose(a["t_mm"], site_decode(a["site"], K, c, s))
    # a mask covering 4x the crop at the same raw output: half the depth
    quad = maps.clone()
    quad[:, 1] = 0.1
    quad2 = maps.clone()
    quad2[:, 1] = 0.4
    with torch.no_grad():
        scaled.cpr.head_site.weight.zero_()  # the raw depth then no longer depends on the maps
        z1 = scaled.pose_from_maps(quad, obj, c, s, K)["site"][:, 2]
        z4 = scaled.pose_from_maps(quad2, obj, c, s, K)["site"][:, 2]
    assert torch.allclose(z1 / z4, torch.full_like(z1, 2.0), rtol=1e-5)


@pytest.mark.parametrize("radius_px,centre_px", [(9.0, (20.3, 35.1)), (14.5, (32.0, 30.5))])
def test_mask_moments_of_a_disc_are_its_area_centre_and_inertia(radius_px, centre_px):
    from symnet.model.net import MASK_MOMENTS, mask_moments

    size = 64
    disc = _soft_disc(size, radius_px, centre_px)
    empty = torch.zeros_like(disc)
    m = mask_moments(torch.cat([disc, empty], dim=1))
    assert m.shape == (1, 2 * MASK_MOMENTS)
    px = 2.0 / (size - 1)  # pixel_coords: pixel centres x + 0.5 at -1 ... 1
    log_a, mu_u, mu_v, m_uu, m_vv, m_uv = m[0, :MASK_MOMENTS].tolist()
    assert log_a == pytest.approx(math.log(math.pi * radius_px ** 2 / size ** 2), abs=2e-3)
    assert mu_u == pytest.approx(-1 + (centre_px[0] - 0.5) * px, abs=1e-3)
    assert mu_v == pytest.approx(-1 + (centre_px[1] - 0.5) * px, abs=1e-3)
    assert m_uu == pytest.approx(radius_px ** 2 / 4 * px ** 2, rel=5e-3)
    assert m_vv == pytest.approx(radius_px ** 2 / 4 * px ** 2, rel=5e-3)
    assert abs(m_uv) < 1e-4
    assert m[0, MASK_MOMENTS:].tolist() == pytest.approx([math.log(1e-3), 0, 0, 0, 0, 0])


def test_cpr_mask_moments_reach_the_pose_and_nothing_else_changes():
    torch.manual_seed(0)
    cfg = ModelConfig(**{**TINY, "cpr_mask_moments": True})
    model = SymNet(cfg, [3, 5]).eval()
    img, obj, c, s, K = _inputs(3, 64, seed=5)
    obj = obj % 2
    g = torch.Generator().manual_seed(6)
    maps = torch.rand(3, 2 + TINY["bits"], TINY["output_size"], TINY["output_size"], generator=g)
    with torch.no_grad():
        base = model.pose_from_maps(maps, obj, c, s, K)
        # the FC weights that read the moments are the last columns of its first layer
        model.cpr.fc[0].weight[:, -model.cpr.n_global:] = 0
        cut = model.pose_from_maps(maps, obj, c, s, K)
    assert not torch.allclose(base["r6d"], cut["r6d"])
    plain = SymNet(ModelConfig(**TINY), [3, 5]).eval()
    state = model.state_dict()
    state["cpr.fc.0.weight"] = state["cpr.fc.0.weight"][:, :-model.cpr.n_global]
    plain.load_state_dict(state)
    with torch.no_grad():
        ref = plain.pose_from_maps(maps, obj, c, s, K)
    assert all(torch.allclose(cut[k], ref[k], atol=1e-6) for k in ref)
    with pytest.raises(ValueError, match="global_features of shape"):
        model.cpr(model._cpr_maps(maps, obj), obj)


@pytest.mark.parametrize("d", [1, 3, 5])
def test_cell_bit_logits_are_the_marginals_of_the_cell_softmax(d):
    import itertools

    from symnet.model.net import cell_bit_logits

    g = torch.Generator().manual_seed(d)
    cells = torch.randn(2, 2 ** d, 3, 4, generator=g, dtype=torch.float64) * 3
    p = cells.softmax(dim=1)
    got = torch.sigmoid(cell_bit_logits(cells).double())
    for k in range(d):
        ones = [sum(b << (d - 1 - j) for j, b in enumerate(bits))
                for bits in itertools.product((0, 1), repeat=d) if bits[k]]  # bit 0 the most significant
        assert torch.allclose(got[:, k], p[:, ones].sum(dim=1), atol=1e-6)
    # a softmax that factorises over the bits (l_c = sum_k b_k(c) a_k) has the a_k as its marginal logits
    a = torch.randn(2, d, 3, 4, generator=g, dtype=torch.float64)
    c = torch.arange(2 ** d)
    bit_of_cell = ((c[None, :] >> torch.arange(d - 1, -1, -1)[:, None]) & 1).double()  # (d, 2^d)
    factorised = torch.einsum("bkhw,kc->bchw", a, bit_of_cell)
    assert torch.allclose(cell_bit_logits(factorised).double(), a, atol=1e-5)
    with pytest.raises(ValueError, match="2\\^d >= 2 channels, got 12"):
        cell_bit_logits(torch.zeros(1, 12, 2, 2))


def test_code_cells_head_gives_cell_logits_and_their_marginals_as_code_logits():
    from symnet.model.net import cell_bit_logits

    torch.manual_seed(0)
    cfg = ModelConfig(**{**TINY, "code_cells": True})
    model = SymNet(cfg, [1, 5, 7]).eval()
    img, obj, c, s, K = _inputs(3, cfg.input_size)
    with torch.no_grad():
        out = model(img, obj, c, s, K)
        dense = model.dense(img, obj)
    cells = out["code_cell_logits"]
    assert tuple(cells.shape) == (3, 2 ** BITS, cfg.output_size, cfg.output_size)
    assert torch.allclose(out["code_logits"], cell_bit_logits(cells), atol=1e-6)
    assert torch.allclose(dense[:, 2:], out["code_logits"], atol=1e-6)
    assert torch.allclose(dense[:, :1], out["mask_visib_logits"], atol=1e-6)
    # the plain head has no cell logits
    assert "code_cell_logits" not in SymNet(ModelConfig(**TINY), [1, 5, 7])(img, obj, c, s, K)
    with pytest.raises(ValueError, match="model.code_cells needs 1 <= model.bits <= 8"):
        SymNet(ModelConfig(**{**TINY, "code_cells": True, "bits": 9}), [1])


def test_cpr_split_fc_gives_the_site_head_its_own_trunk():
    torch.manual_seed(0)
    cpr = CPR(7, 32, 3, channels=32, fc=64, split_fc=True)
    maps, obj = torch.rand(4, 7, 32, 32), torch.tensor([0, 1, 2, 1])
    r6d, site = cpr(maps, obj)
    with torch.no_grad():  # the SITE trunk's weights move the translation only ...
        for p in cpr.fc_site.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    r6d2, site2 = cpr(maps, obj)
    assert torch.equal(r6d, r6d2) and not torch.allclose(site, site2)
    r6d2.pow(2).sum().backward()  # ... and the rotation's gradient never reaches it
    assert all(p.grad is None for p in cpr.fc_site.parameters())
    assert cpr.fc[0].weight.grad.abs().sum() > 0
    # off: one trunk serves both heads, as the paper's CPR
    assert CPR(7, 32, 3, channels=32, fc=64).fc_site is None


@pytest.mark.parametrize("map_size", [32, 30])
def test_cpr_strides_set_the_map_side_its_fc_layers_read(map_size):
    """strides=k: the first k convolutions halve the map (rounding up), the others keep it, and the first
    FC layer reads channels * side^2 + the object embedding."""
    from symnet.model.net import OBJ_EMBED_DIM

    for strides in (1, 2, 3):
        cpr = CPR(7, map_size, 3, channels=32, fc=64, strides=strides)
        side = map_size
        for _ in range(strides):
            side = (side + 1) // 2
        feats = cpr.convs(torch.rand(2, 7, map_size, map_size))
        assert tuple(feats.shape) == (2, 32, side, side)
        assert cpr.fc[0].in_features == 32 * side * side + OBJ_EMBED_DIM
        assert [m.stride for m in cpr.convs if isinstance(m, torch.nn.Conv2d)] == \
            [(2, 2)] * strides + [(1, 1)] * (3 - strides)
    with pytest.raises(ValueError, match="strides must be 1, 2 or 3"):
        CPR(7, map_size, 3, strides=0)
