"""SymNet (paper Sec. III-D, Fig. 5): ResNet encoder, U-Net style decoder, CPR pose head.

Given a zoomed-in RoI (a square DZI crop of side ``box_size`` px centred at ``box_center`` in
the full image, resampled to ``input_size`` px), the network predicts at ``output_size`` px

- the visible and the amodal mask (1 logit channel each),
- ``d = cfg.bits`` SymCode bit maps (logits; bit order of ``docs/interfaces.md``); with
  ``model.code_cells`` the head predicts a softmax over the 2^d code cells instead and the bit maps
  are its marginals (:func:`cell_bit_logits`),

and the Correspondence-based Pose Regression module (CPR) regresses the pose directly from
those maps: R as the 6D representation of the allocentric rotation (Zhou et al.) and t as
SITE (CDPN / GDR-Net). Everything is differentiable, so the pose losses train the encoder too.

One network serves many objects (the public reference code trains one per object):

- ``obj_conditioning='channels'``: the decoder head has ``2 + d`` output channels per object;
  the channels of each sample's object are gathered by ``obj_index``.
- ``obj_conditioning='embedding'``: a learned per-object embedding modulates the decoder
  features (FiLM: ``x * (1 + gamma) + beta``) before a shared ``2 + d`` channel head.

In both modes the CPR gets a learned object embedding appended to its flattened features, so
it knows which object's code book the maps refer to.

``model.deep_heads`` (deep supervision, not in the paper) adds a 1x1 conv with ``d`` channels per
object on every decoder level of stride >= 8; their coarse code maps are a training target only
(``losses.deep_code_loss``), never an input of CPR.

Images are normalised with the ImageNet mean/std inside the model: callers pass RGB in [0, 1].
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from symnet.config import MAX_CODE_CELL_BITS, ModelConfig
from symnet.geometry import allo_to_ego, rot6d_to_matrix, site_decode

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OBJ_EMBED_DIM = 32
DEEP_MIN_STRIDE = 8  # model.deep_heads: the decoder levels at this stride or coarser


SITE_Z_UNIT_MM = 64.0
"""Unit (mm) of the SITE head's raw depth output: SITE z (``t_z * box side / f``, the metric side of
the box at the object's depth, ``geometry.site_encode``) is about 50-400 mm for T-LESS-like
objects, so the head and its L1 loss see numbers of order one. 64: for a camera of f = 1000 px
the raw depth (and its weight in the L1 loss) is what the earlier, camera-dependent target gave
(``t_z[m] * side / 64`` at every output size)."""


# --------------------------------------------------------------------------------------
# Encoder


def _dilate_layer(layer: nn.Sequential, dilation: int) -> None:
    """Turn a torchvision ResNet stage into a stride-1 stage with dilated 3x3 convolutions.

    torchvision's BasicBlock (ResNet-18/34) refuses ``replace_stride_with_dilation``, so the
    stride-8 variant (ZebraPose) is made by editing the convolutions in place: the first
    block's stride-2 convs (3x3 and the 1x1 downsample) become stride 1 and every 3x3 conv gets
    ``dilation`` (padding = dilation keeps the size).
    """
    for m in layer.modules():
        if isinstance(m, nn.Conv2d):
            if m.stride == (2, 2):
                m.stride = (1, 1)
            if m.kernel_size == (3, 3):
                m.dilation = (dilation, dilation)
                m.padding = (dilation, dilation)


class Encoder(nn.Module):
    """torchvision ResNet trunk returning multi-scale features.

    forward(x (B,3,S,S) normalised) -> list of (feature (B,C_i,S/s_i,S/s_i), stride s_i), from the
    stem (stride 2) to the last kept stage (layer1..layer{backbone_layers}).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if not 2 <= cfg.backbone_layers <= 4:
            raise ValueError(f"model.backbone_layers must be 2, 3 or 4, got {cfg.backbone_layers}")
        net = _resnet(cfg.backbone, cfg.backbone_width, cfg.norm)
        if cfg.pretrained_path:
            if cfg.backbone_width != 64:
                raise ValueError(f"model.pretrained_path needs model.backbone_width 64 (torchvision's), "
                                 f"got {cfg.backbone_width}")
            load_pretrained_backbone(net, cfg.pretrained_path)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu)
        self.pool = net.maxpool
        layers = [net.layer1, net.layer2, net.layer3, net.layer4][: cfg.backbone_layers]
        strides = [4, 8, 16, 32][: cfg.backbone_layers]
        if cfg.dilated:
            # stride 8: layer3 dilation 2, layer4 dilation 4 (DeepLab / ZebraPose)
            for i, dil in ((2, 2), (3, 4)):
                if i < len(layers):
                    _dilate_layer(layers[i], dil)
                    strides[i] = 8
        self.layers = nn.ModuleList(layers)
        self.strides = [2, *strides]
        w, expansion = cfg.backbone_width, 4 if cfg.backbone == "resnet50" else 1
        self.channels = [w, *(w * expansion * 2**i for i in range(4))][: 1 + cfg.backbone_layers]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = [x]
        x = self.pool(x)
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


def _resnet(backbone: str, width: int, norm: str) -> torchvision.models.ResNet:
    """A torchvision ResNet whose stem and layer1 have ``width`` channels (64: torchvision's own),
    doubling per stage, with torchvision's initialisation and module names (so a width-64 net
    loads torchvision state_dicts)."""
    if width < 8 or width % 8:
        raise ValueError(f"model.backbone_width must be a positive multiple of 8, got {width}")
    ctor = {"resnet18": torchvision.models.resnet18, "resnet34": torchvision.models.resnet34,
            "resnet50": torchvision.models.resnet50}[backbone]
    net = ctor(weights=None, norm_layer=norm_layer(norm))  # never download: weights only from a local file
    if width == 64:
        return net
    # torchvision fixes 64; rebuild the trunk through its own _make_layer (same blocks, same names)
    block = type(net.layer1[0])
    depths = [len(net.layer1), len(net.layer2), len(net.layer3), len(net.layer4)]
    net.inplanes = width
    net.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
    net.bn1 = norm_layer(norm)(width)
    for i, depth in enumerate(depths):
        setattr(net, f"layer{i + 1}", net._make_layer(block, width * 2**i, depth, stride=1 if i == 0 else 2))
    net.fc = nn.Linear(width * 8 * block.expansion, net.fc.out_features)
    for m in net.modules():  # torchvision ResNet.__init__'s initialisation
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.constant_(m.weight, 1)
            nn.init.constant_(m.bias, 0)
    return net


def load_pretrained_backbone(net: nn.Module, path: str | Path) -> None:
    """Load a torchvision ResNet state_dict (e.g. ImageNet) from a local file; ``fc.*`` ignored."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model.pretrained_path does not exist (weights are never downloaded)")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for bad files
        raise ValueError(f"{path}: not a readable torch state_dict ({e})") from None
    if isinstance(sd, dict) and "state_dict" in sd:
        sd = sd["state_dict"]
    sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    missing, unexpected = net.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"{path}: state_dict does not match the backbone (missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]})")


# --------------------------------------------------------------------------------------
# Decoder


def norm_layer(kind: str):
    """``channels -> module`` for ``model.norm``: BatchNorm2d, or GroupNorm with groups of 8
    channels (at most 32 groups), which does not depend on the batch size."""
    # the allowed values are checked where every config is (ModelConfig's Literal annotation)
    return {"batch": nn.BatchNorm2d, "group": lambda c: nn.GroupNorm(max(1, min(32, c // 8)), c)}[kind]


def _conv_norm_relu(cin: int, cout: int, norm: str = "batch") -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), norm_layer(norm)(cout),
                         nn.ReLU(inplace=True))


def _decoder_width(stride: int, base: int) -> int:
    # full width at stride >= 8, halving per octave above: the high-resolution levels dominate
    # the cost (a 128x128 map at 128 channels would cost as much as the whole ResNet-34)
    return max(base * min(stride, 8) // 8, 16)


class Decoder(nn.Module):
    """Upsampling with skip connections from the deepest feature to stride ``out_stride``.

    At every encoder level with stride >= out_stride (deep to shallow) the running map is
    upsampled bilinearly to the level's size, concatenated with the skip feature and fused by a
    3x3 conv + norm (``norm``: ``model.norm``) + ReLU. Below the stem's stride (out_stride 1) it
    upsamples without skips. Output: (B, out_channels, S/out_stride, S/out_stride).
    :meth:`levels` returns the running map after the entry and after every block (deep to shallow),
    of strides ``level_strides`` and widths ``level_channels``; the last one is the output.
    """

    def __init__(self, enc_channels: list[int], enc_strides: list[int], out_stride: int, base: int,
                 coords: bool = False, norm: str = "batch"):
        super().__init__()
        self.coords = coords
        k = 2 if coords else 0  # CoordConv: crop pixel coordinates appended to every fuse input
        if out_stride not in (1, 2, 4, 8):
            raise ValueError(f"input_size / output_size must be 1, 2, 4 or 8, got {out_stride}")
        deep = len(enc_channels) - 1
        cur = _decoder_width(enc_strides[deep], base)
        self.entry = nn.Sequential(nn.Conv2d(enc_channels[deep], cur, 1, bias=False), norm_layer(norm)(cur),
                                   nn.ReLU(inplace=True))
        self.level_strides, self.level_channels = [enc_strides[deep]], [cur]
        self.skip_ids = [i for i in range(deep - 1, -1, -1) if enc_strides[i] >= out_stride]
        fuse = []
        for i in self.skip_ids:
            w = _decoder_width(enc_strides[i], base)
            fuse.append(_conv_norm_relu(cur + enc_channels[i] + k, w, norm))
            cur = w
            self.level_strides.append(enc_strides[i])
            self.level_channels.append(w)
        self.fuse = nn.ModuleList(fuse)
        extra = []
        s = self.level_strides[-1]
        while s > out_stride:
            s //= 2
            w = _decoder_width(s, base)
            extra.append(_conv_norm_relu(cur + k, w, norm))
            cur = w
            self.level_strides.append(s)
            self.level_channels.append(w)
        self.extra = nn.ModuleList(extra)
        self.out_channels = cur

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        return self.levels(feats)[-1]

    def levels(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """[(B, level_channels[j], S/level_strides[j], ...)]: the map after the entry and every block."""
        x = self.entry(feats[-1])
        out = [x]
        for i, fuse in zip(self.skip_ids, self.fuse):
            skip = feats[i]
            if x.shape[-1] != skip.shape[-1]:
                x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = fuse(torch.cat([x, skip, *self._coords(skip)], dim=1))
            out.append(x)
        for block in self.extra:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = block(torch.cat([x, *self._coords(x)], dim=1))
            out.append(x)
        return out

    def _coords(self, like: torch.Tensor) -> list[torch.Tensor]:
        """[(B,2,H,W) u, v in [-1, 1]] for the map ``like`` when coordinates are on, else []."""
        return [pixel_coords(like)] if self.coords else []


def expected_code_centres(code_prob: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Each pixel's expected code-cell centre: sum_c P(c) centre_c over the 2^d codes of d bits, with
    P(c) = prod_k p_k^b_k (1 - p_k)^(1 - b_k) (the bits independent; b_k bit k of c, bit 0 the
    most significant, as in :mod:`symnet.encoding`).

    code_prob (B, d, H, W) bit probabilities in [0, 1] (0/1 for GT bits: then exactly the centre of
    the pixel's code); centres (B, 2^d, 3) of each sample's object. Returns (B, 3, H, W)."""
    b, d, h, w = code_prob.shape
    if centres.shape[-2] != 2 ** d:
        raise ValueError(f"{centres.shape[-2]} code centres for {d} bits (expected {2 ** d})")
    prob = code_prob.new_ones(b, 1, h, w)
    for k in range(d):  # code index c -> 2c + b_k: the next bit is the least significant so far
        p = code_prob[:, k:k + 1]
        prob = torch.stack([prob * (1 - p), prob * p], dim=2).flatten(1, 2)
    return torch.einsum("bchw,bcx->bxhw", prob, centres)


def cell_bit_logits(cell_logits: torch.Tensor) -> torch.Tensor:
    """Bit logits (B, d, H, W) float32 of a softmax over the 2^d code cells (B, 2^d, H, W): bit k's
    marginal log-odds ``logsumexp_{c: b_k(c) = 1} l_c - logsumexp_{c: b_k(c) = 0} l_c``, bit 0 the most
    significant of the cell index c (the bit order of :mod:`symnet.encoding`), so that
    ``sigmoid(out[:, k])`` is the probability mass of the cells whose bit k is 1."""
    b, n, h, w = cell_logits.shape
    d = n.bit_length() - 1
    if n != 2 ** d or d == 0:
        raise ValueError(f"cell logits need 2^d >= 2 channels, got {n}")
    x = cell_logits.float()
    out = []
    for k in range(d):  # c = i * 2^(d-k) + b_k * 2^(d-1-k) + j
        lse = x.reshape(b, 2 ** k, 2, 2 ** (d - 1 - k), h, w).logsumexp(dim=(1, 3))
        out.append(lse[:, 1] - lse[:, 0])
    return torch.stack(out, dim=1)


AMODAL_AREA_REF = 0.45
"""``model.cpr_amodal_depth``: the share of the crop an unoccluded object's amodal mask typically covers
(a box ``dzi_pad`` = 1.2 times its side, filled ~65%); the raw depth 1 then means this share."""


def amodal_depth_factor(amodal: torch.Tensor, area_ref: float = AMODAL_AREA_REF) -> torch.Tensor:
    """sqrt(area_ref / a) (B, 1), a = mean over the crop of the amodal mask probabilities (B, 1, H, W).

    SITE's depth is the metric side Z of the crop box, and an object whose silhouette covers A mm^2
    at its depth fills a = A / Z^2 of the crop (weak perspective), so Z = sqrt(A / a). The soft sum is
    a sub-pixel measurement of a; A, the view's metric silhouette area, is what CPR then learns.
    a is clamped at 1e-3 (an empty mask would give an infinite depth)."""
    a = amodal.float().mean(dim=(1, 2, 3)).clamp_min(1e-3)
    return torch.sqrt(area_ref / a).unsqueeze(1)


MASK_MOMENTS = 6
"""``model.cpr_mask_moments``: numbers per mask from :func:`mask_moments`."""


def mask_moments(masks: torch.Tensor) -> torch.Tensor:
    """Sub-pixel shape measurements of soft masks (B, M, H, W) in [0, 1]: (B, 6 M) float32, per mask
    log a (a = the mean probability, clamped at 1e-3), the centroid (u, v) and the central second
    moments (uu, vv, uv) of the probability mass, in the crop coordinates of :func:`pixel_coords`
    ([-1, 1] at the pixel centres). An empty mask has centroid 0 and moments 0."""
    p = masks.float()
    uv = pixel_coords(p[:, :1]).float()  # (B, 2, H, W)
    u, v = uv[:, :1], uv[:, 1:]
    mass = p.sum(dim=(2, 3)).clamp_min(1e-6)  # (B, M)
    mu_u, mu_v = (p * u).sum(dim=(2, 3)) / mass, (p * v).sum(dim=(2, 3)) / mass
    du, dv = u - mu_u[..., None, None], v - mu_v[..., None, None]
    m_uu, m_vv, m_uv = ((p * d).sum(dim=(2, 3)) / mass for d in (du * du, dv * dv, du * dv))
    log_a = torch.log(p.mean(dim=(2, 3)).clamp_min(1e-3))
    return torch.stack([log_a, mu_u, mu_v, m_uu, m_vv, m_uv], dim=2).flatten(1)


def pixel_coords(like: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) crop pixel coordinates (u, v) in [-1, 1] (pixel centres at the ends) for a
    map ``like`` (B, C, H, W); same dtype and device."""
    b, _, h, w = like.shape
    v = torch.linspace(-1.0, 1.0, h, device=like.device, dtype=like.dtype)
    u = torch.linspace(-1.0, 1.0, w, device=like.device, dtype=like.dtype)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv]).unsqueeze(0).expand(b, -1, -1, -1)


# --------------------------------------------------------------------------------------
# CPR


class CPR(nn.Module):
    """Correspondence-based Pose Regression, as the paper states it.

    Three 3x3 convolutions (``channels``; the first ``strides`` of them stride 2, the paper's 3, the
    others stride 1), each followed by GroupNorm and ReLU; the
    flattened features (plus an object embedding) go through two fully connected layers, then
    two parallel FC heads: ``r6d`` (6, allocentric) and ``site_raw`` (3: dx, dy, z / z_scale).
    ``n_global`` > 0: a vector of that many per-sample numbers joins the FC input too.
    ``split_fc``: the SITE head has its own two FC layers (not in the paper), so that the rotation
    and the translation do not compete for one trunk's features.

    forward(maps (B, C_in, So, So), obj_index (B,), global_features (B, n_global) or None)
    -> (r6d (B,6), site_raw (B,3)).
    """

    def __init__(self, in_channels: int, map_size: int, n_objects: int, channels: int = 128,
                 fc: int = 256, n_global: int = 0, split_fc: bool = False, strides: int = 3):
        super().__init__()
        if not 1 <= strides <= 3:
            raise ValueError(f"CPR: strides must be 1, 2 or 3, got {strides}")
        groups = 32 if channels % 32 == 0 else 1
        convs = []
        cin = in_channels
        for i in range(3):
            convs += [nn.Conv2d(cin, channels, 3, stride=2 if i < strides else 1, padding=1, bias=False),
                      nn.GroupNorm(groups, channels), nn.ReLU(inplace=True)]
            cin = channels
        self.convs = nn.Sequential(*convs)
        side = map_size
        for _ in range(strides):
            side = (side + 1) // 2
        self.obj_embed = nn.Embedding(n_objects, OBJ_EMBED_DIM)
        self.n_global = n_global
        n_in = channels * side * side + OBJ_EMBED_DIM + n_global
        self.fc = self._trunk(n_in, fc)
        self.fc_site = self._trunk(n_in, fc) if split_fc else None
        self.head_r6d = nn.Linear(fc, 6)
        self.head_site = nn.Linear(fc, 3)
        # start at the identity rotation and a typical depth so early poses are sensible
        with torch.no_grad():
            self.head_r6d.weight.mul_(0.1)
            self.head_r6d.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
            self.head_site.weight.mul_(0.1)
            self.head_site.bias.copy_(torch.tensor([0.0, 0.0, 1.0]))

    def forward(self, maps: torch.Tensor, obj_index: torch.Tensor,
                global_features: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.convs(maps).flatten(1)
        parts = [x, self.obj_embed(obj_index)]
        if self.n_global:
            if global_features is None or tuple(global_features.shape) != (x.shape[0], self.n_global):
                got = None if global_features is None else tuple(global_features.shape)
                raise ValueError(f"CPR(n_global={self.n_global}) needs global_features of shape "
                                 f"({x.shape[0]}, {self.n_global}), got {got}")
            parts.append(global_features.to(x.dtype))
        x = torch.cat(parts, dim=1)
        x_rot = self.fc(x)
        x_site = x_rot if self.fc_site is None else self.fc_site(x)
        return self.head_r6d(x_rot), self.head_site(x_site)

    @staticmethod
    def _trunk(n_in: int, fc: int) -> nn.Sequential:
        return nn.Sequential(nn.Linear(n_in, fc), nn.ReLU(inplace=True), nn.Linear(fc, fc), nn.ReLU(inplace=True))


# --------------------------------------------------------------------------------------
# SymNet


class SymNet(nn.Module):
    """The whole network; see the module docstring and ``docs/interfaces.md`` "The model".

    ``SymNet(cfg, obj_ids)``: ``obj_index`` in :meth:`forward` indexes ``obj_ids``.
    """

    def __init__(self, cfg: ModelConfig, obj_ids: list[int]):
        super().__init__()
        if not obj_ids:
            raise ValueError("SymNet needs at least one object id")
        if cfg.input_size % cfg.output_size:
            raise ValueError(f"model.input_size ({cfg.input_size}) must be a multiple of "
                             f"model.output_size ({cfg.output_size})")
        self.cfg = cfg
        self.obj_ids = [int(i) for i in obj_ids]
        self.n_objects = len(self.obj_ids)
        self.bits = cfg.bits
        if cfg.code_cells and not 1 <= cfg.bits <= MAX_CODE_CELL_BITS:
            raise ValueError(f"model.code_cells needs 1 <= model.bits <= {MAX_CODE_CELL_BITS} "
                             f"(2^bits cell logits per pixel), got bits={cfg.bits}")
        self.n_code_out = 2 ** cfg.bits if cfg.code_cells else cfg.bits
        self.out_per_obj = 2 + self.n_code_out + (3 if cfg.xyz_head else 0)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.encoder = Encoder(cfg)
        out_stride = cfg.input_size // cfg.output_size
        self.decoder = Decoder(self.encoder.channels, self.encoder.strides, out_stride, cfg.decoder_channels,
                               coords=cfg.decoder_coords, norm=cfg.norm)
        c = self.decoder.out_channels
        n_head = self.out_per_obj * (self.n_objects if cfg.obj_conditioning == "channels" else 1)
        self.head = nn.Sequential(_conv_norm_relu(c, c, cfg.norm), nn.Conv2d(c, n_head, 1))
        if cfg.obj_conditioning == "embedding":
            self.film = nn.Embedding(self.n_objects, 2 * c)
            nn.init.zeros_(self.film.weight)  # start as the identity modulation
        if cfg.deep_heads:
            # deep supervision: the codes' first bits split the object into halves and quarters,
            # which the coarse maps can carry; a loss there reaches the deep features without
            # passing through the fine levels the masks' edges dominate (issue-9 runs DS1)
            self.deep_levels = [j for j, st in enumerate(self.decoder.level_strides) if st >= DEEP_MIN_STRIDE]
            if not self.deep_levels:
                raise ValueError(f"model.deep_heads: the decoder has no level of stride >= {DEEP_MIN_STRIDE}")
            self.deep_heads = nn.ModuleList([nn.Conv2d(self.decoder.level_channels[j], cfg.bits * self.n_objects, 1)
                                             for j in self.deep_levels])
        cpr_in = 2 + cfg.bits + (2 if cfg.cpr_coords else 0) + (3 if cfg.cpr_xyz else 0)
        if cfg.cpr_xyz:
            # each object's 2^d code-cell centres (:meth:`set_code_centres`); saved in checkpoints
            self.register_buffer("code_centres", torch.zeros(self.n_objects, 2 ** cfg.bits, 3))
        self.cpr = CPR(cpr_in, cfg.output_size, self.n_objects, cfg.cpr_channels, cfg.cpr_fc,
                       n_global=2 * MASK_MOMENTS if cfg.cpr_mask_moments else 0, split_fc=cfg.cpr_split_fc,
                       strides=cfg.cpr_strides)
        self.z_scale = SITE_Z_UNIT_MM

    # -- pieces, usable alone (the benchmarks time them) --------------------------------
    def dense(self, image: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        """Encoder + decoder + head: (B, 2 + d, So, So) logits of each sample's object (with
        ``model.code_cells`` the code bits' are the cell softmax's marginals)."""
        return self._dense_levels(image, obj_index)[0]

    def _dense_levels(self, image: torch.Tensor, obj_index: torch.Tensor
                      ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor | None]:
        """:meth:`dense`'s logits, the decoder's levels (:meth:`Decoder.levels`) and, with
        ``model.code_cells``, the (B, 2^d, So, So) float32 cell logits (else None)."""
        x = (image - self.mean) / self.std
        levels = self.decoder.levels(self.encoder(x))
        raw = self._head(levels[-1], obj_index)
        if not self.cfg.code_cells:
            return raw, levels, None
        n = self.n_code_out
        cells = raw[:, 2:2 + n].float()
        dense = torch.cat([raw[:, :2].float(), cell_bit_logits(cells), raw[:, 2 + n:].float()], dim=1)
        return dense, levels, cells

    def deep_code_logits(self, levels: list[torch.Tensor], obj_index: torch.Tensor) -> list[torch.Tensor]:
        """``model.deep_heads``: [(B, d, S/s, S/s) float32 code-bit logits of each sample's object] at
        the decoder levels of stride s >= 8 (deep to shallow)."""
        b = obj_index.shape[0]
        out = []
        for j, head in zip(self.deep_levels, self.deep_heads):
            y = head(levels[j]).float()
            y = y.view(b, self.n_objects, self.bits, *y.shape[-2:])
            out.append(y[torch.arange(b, device=y.device), obj_index])
        return out

    def _head(self, features: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        y = self.head[0](features)
        if self.cfg.obj_conditioning == "embedding":
            gamma, beta = self.film(obj_index).chunk(2, dim=1)
            y = y * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        conv = self.head[1]
        if self.cfg.obj_conditioning == "channels" and self.n_objects > 1:
            # the 1x1 conv of each sample's object only: same result as the full conv followed by
            # a gather, without computing (and storing) n_objects * (2 + d) maps
            w = conv.weight.view(self.n_objects, self.out_per_obj, -1)[obj_index]  # (B, 2+d, C)
            bias = conv.bias.view(self.n_objects, self.out_per_obj)[obj_index]
            return torch.einsum("bchw,boc->bohw", y, w.to(y.dtype)) + bias[:, :, None, None].to(y.dtype)
        return conv(y)

    def set_code_centres(self, centres: torch.Tensor) -> None:
        """``model.cpr_xyz``: centres (n_objects, 2^d, 3) of each object's codes of the first d bits,
        in ``obj_ids`` order (:func:`symnet.data.code_prefix_centres`)."""
        if not self.cfg.cpr_xyz:
            raise ValueError("set_code_centres needs model.cpr_xyz=true")
        if tuple(centres.shape) != tuple(self.code_centres.shape):
            raise ValueError(f"code centres of shape {tuple(centres.shape)}, expected {tuple(self.code_centres.shape)}")
        with torch.no_grad():
            self.code_centres.copy_(centres)

    def _cpr_maps(self, maps: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        """CPR input: the maps (B, 2 + d, So, So), their code bits times the amodal mask with
        ``model.cpr_gate_codes``, the expected code-cell centres times the amodal mask with
        ``model.cpr_xyz`` (+ crop pixel coordinates in [-1, 1] with ``model.cpr_coords``)."""
        masks, codes, amodal = maps[:, :2], maps[:, 2:], maps[:, 1:2]
        parts = [masks, codes * amodal if self.cfg.cpr_gate_codes else codes]
        if self.cfg.cpr_xyz:  # times the amodal mask: 0 outside the object, as the GT maps' bits are
            parts.append(expected_code_centres(codes, self.code_centres[obj_index].to(maps.dtype)) * amodal)
        if self.cfg.cpr_coords:
            parts.append(pixel_coords(maps))
        return torch.cat(parts, dim=1)

    def pose_from_maps(self, maps: torch.Tensor, obj_index: torch.Tensor, box_center: torch.Tensor,
                       box_size: torch.Tensor, K: torch.Tensor) -> dict[str, torch.Tensor]:
        """CPR and the pose decoding on maps (B, 2 + d, So, So) in [0, 1]: visible mask, amodal
        mask, code bits (probabilities, or a GT's 0/1: ``benchmarks/cpr_oracle.py``). SITE's depth is
        ``raw * z_scale``, or with ``model.cpr_amodal_depth`` ``z_scale * exp(raw - 1) *``
        :func:`amodal_depth_factor` of the amodal mask.

        obj_index, box_center, box_size, K as in :meth:`forward`. Returns float32 ``r6d`` (B,6)
        allocentric, ``site`` (B,3), ``R_allo`` and ``R`` (B,3,3) (egocentric), ``t_mm`` (B,3).
        """
        moments = mask_moments(maps[:, :2]) if self.cfg.cpr_mask_moments else None
        r6d, site_raw = self.cpr(self._cpr_maps(maps, obj_index), obj_index, moments)
        r6d = r6d.float()
        site_raw = site_raw.float()
        z = site_raw[:, 2:] * self.z_scale
        if self.cfg.cpr_amodal_depth:  # raw 1 at init, as the linear form's bias
            z = self.z_scale * amodal_depth_factor(maps[:, 1:2]) * torch.exp(site_raw[:, 2:] - 1.0)
        site = torch.cat([site_raw[:, :2], z], dim=1)
        with torch.autocast(device_type=maps.device.type, enabled=False):
            K32, c32, s32 = K.float(), box_center.float(), box_size.float()
            t_mm = site_decode(site, K32, c32, s32)
            R_allo = rot6d_to_matrix(r6d)
            R = allo_to_ego(R_allo, t_mm)
        return {"r6d": r6d, "site": site, "R_allo": R_allo, "R": R, "t_mm": t_mm}

    def forward(self, image: torch.Tensor, obj_index: torch.Tensor, box_center: torch.Tensor,
                box_size: torch.Tensor, K: torch.Tensor,
                teacher_maps: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Predict masks, codes and the pose of each crop.

        image (B,3,S,S) float RGB in [0,1]; obj_index (B,) int64; box_center (B,2) px and
        box_size (B,) px: the square DZI box in the full image; K (B,3,3) full-image intrinsics.
        Returns ``mask_visib_logits``, ``mask_amodal_logits`` (B,1,So,So), ``code_logits``
        (B,d,So,So), with ``model.code_cells`` ``code_cell_logits`` (B,2^d,So,So) (``code_logits`` are
        their marginals), with ``model.xyz_head`` ``xyz`` (B,3,So,So) (code-cell centres in object
        extents, an auxiliary output), ``r6d`` (B,6) allocentric, ``site`` (B,3) (dx, dy in box sides; z =
        t_z * box_size / f in mm, ``geometry.site_encode``), ``R`` (B,3,3) egocentric, ``t_mm`` (B,3), all float32.

        ``teacher_maps`` (training with ``loss.cpr_gt_maps``): ``(maps (B, 2 + d, So, So), use (B,)
        or (B, 2 + d, So, So) bool)``; CPR reads ``maps`` (:func:`gt_cpr_maps`) instead of the
        predicted maps where ``use``: whole samples, or single map pixels (``loss.cpr_gt_maps_region``).
        """
        if self.cfg.channels_last and image.device.type in ("cpu", "cuda"):
            image = image.contiguous(memory_format=torch.channels_last)
        dense, levels, cells = self._dense_levels(image, obj_index)
        n_maps = 2 + self.bits  # the xyz maps (model.xyz_head) are an auxiliary target, not CPR input
        maps = torch.sigmoid(dense[:, :n_maps])
        if self.cfg.cpr_detach_maps:  # the pose losses then train CPR only, not the maps it reads
            maps = maps.detach()
        if teacher_maps is not None:
            gt, use = teacher_maps
            maps = torch.where(use if use.dim() == 4 else use[:, None, None, None], gt.to(maps.dtype), maps)
        pose = self.pose_from_maps(maps, obj_index, box_center, box_size, K)
        dense = dense.float()
        out = {"mask_visib_logits": dense[:, 0:1], "mask_amodal_logits": dense[:, 1:2],
               "code_logits": dense[:, 2:n_maps], **pose}
        if self.cfg.xyz_head:
            out["xyz"] = dense[:, n_maps:]
        if cells is not None:
            out["code_cell_logits"] = cells
        if self.cfg.deep_heads:
            out["deep_code_logits"] = self.deep_code_logits(levels, obj_index)
        return out


def gt_cpr_maps(batch: dict) -> torch.Tensor:
    """(B, 2 + d, So, So) float32: a collated batch's GT in the layout of the maps CPR reads
    (visible mask, amodal mask, code bits 0/1; bits are 0 where there is no code). The masks are the
    sub-pixel shares ``mask_*_soft`` where the batch has them (``data.mask_supersample``)."""
    vis = batch.get("mask_visib_soft", batch["mask_visib"])
    amo = batch.get("mask_amodal_soft", batch["mask_amodal"])
    return torch.cat([vis[:, None].float(), amo[:, None].float(), batch["code_bits"].float()], dim=1)


def blur_maps(maps: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """(B, C, H, W) float maps blurred channel by channel with a Gaussian of ``sigma_px`` pixels
    (separable, radius ceil(3 sigma), edges replicated so that a mask touching the border keeps
    its value there); ``maps`` itself when sigma is 0. ``loss.cpr_gt_maps_blur``: teacher maps
    with soft edges like the predicted probabilities' rather than binary ones.

    out[y, x] = sum_{i,j} g(i) g(j) maps[y + i, x + j],  g(i) = exp(-i^2 / (2 sigma^2)) / Z"""
    if sigma_px < 0:
        raise ValueError(f"blur sigma must be >= 0, got {sigma_px}")
    if sigma_px == 0:
        return maps
    r = max(1, math.ceil(3.0 * sigma_px))
    x = torch.arange(-r, r + 1, dtype=torch.float32, device=maps.device)
    g = torch.exp(-0.5 * (x / sigma_px) ** 2)
    g = (g / g.sum()).to(maps.dtype)
    c = maps.shape[1]
    out = F.pad(maps, (r, r, r, r), mode="replicate")
    out = F.conv2d(out, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(out, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def build_model(cfg: ModelConfig, obj_ids: list[int]) -> SymNet:
    """:class:`SymNet` (in channels_last memory format when ``cfg.channels_last``)."""
    model = SymNet(cfg, obj_ids)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model
