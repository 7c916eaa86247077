"""One typed configuration for training and inference, read from YAML.

A config file has the sections ``model``, ``data``, ``loss``, ``optim``, ``train``; every field
has a default here. ``key=value`` overrides use dotted names (``optim.lr=3e-4``). The full
resolved config is written into every run folder and every checkpoint.

Enumerated fields are typed ``Literal[...]``: those annotations are the one list of allowed
values (:data:`CHOICES`), checked by :func:`check_choice` whenever a config is built (file,
overrides, checkpoint, :func:`replace`, a section dataclass made in Python), so the modules that
read them trust the value. Types of values from YAML or overrides are coerced from the resolved
annotations (``typing.get_type_hints``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml


class _Section:
    """Base of the section dataclasses: a section built in Python (``ModelConfig(backbone=...)``)
    has its enumerated fields checked like a file's, so code reading them may trust them."""

    def __post_init__(self) -> None:
        check_section(self, type(self).__name__)


MAX_CODE_CELL_BITS = 8
"""``model.code_cells``: at most 2^8 = 256 cell logits per pixel (checked here and by the model)."""


@dataclass
class ModelConfig(_Section):
    backbone: Literal["resnet18", "resnet34", "resnet50"] = "resnet34"
    backbone_layers: int = 4  # keep layer1..layerN (3 truncates after layer3: faster on CPU)
    backbone_width: int = 64  # channels of the stem and layer1, doubling per stage (torchvision: 64)
    dilated: bool = False  # stride-8 dilated variant (ZebraPose)
    pretrained_path: str | None = None  # local torchvision state_dict file; never downloaded
    input_size: int = 256
    output_size: int = 128
    decoder_channels: int = 128
    bits: int = 16
    obj_conditioning: Literal["channels", "embedding"] = "channels"  # channels: object-specific output channels
    cpr_channels: int = 128
    cpr_fc: int = 256
    cpr_coords: bool = True  # add 2D pixel coordinates to the CPR input
    # CPR reads the code bits times the amodal mask (both probabilities), so that outside the object
    # they are 0 as in the GT maps, not the untrained ~0.5 of the code head (which is supervised
    # inside the GT amodal mask only); not in the paper. Issue-9 run GATE (cpu_small, 3,600 steps, two
    # seeds): the median depth error +0.05 / +0.09 diameters, ADD(-S) -0.02 / -0.06 (BENCHMARKS.md)
    cpr_gate_codes: bool = False
    # CPR also reads each pixel's expected code-cell centre (3 channels, model frame in units of the
    # largest side; :func:`symnet.model.net.expected_code_centres`), which means the same for every
    # object, as GDR-Net's surface coordinates do; the bits alone mean nothing to CPR's convolutions
    # until its FC layers have resolved the object. Not in the paper. Issue-9 runs XYZ (cpu_small,
    # 3,600 steps, two seeds, GT and jittered boxes): rotation median -14.6 / -4.3 / -1.7 / -3.1 deg,
    # ADD(-S) +0.041 / -0.045 / -0.039 / -0.019 (the depth decides it; BENCHMARKS.md)
    cpr_xyz: bool = False
    # SITE's depth (the metric side of the crop box) from the share a of the crop the amodal mask covers:
    # depth = z_scale * exp(raw - 1) * sqrt(0.45 / a) (:func:`symnet.model.net.amodal_depth_factor`), so CPR
    # learns the view's metric silhouette area (a log) instead of measuring the mask's size to a pixel
    # through its convolutions. Not in the paper. Issue-9 runs AMD (cpu_small, 3,600 steps, three seeds, GT and
    # jittered boxes): depth -0.023 d on average (4 of 6 columns), ADD(-S) +0.004: not a winner, off
    cpr_amodal_depth: bool = False
    # CPR's FC layers also read the visible and amodal masks' log area, centroid and second moments
    # (:func:`symnet.model.net.mask_moments`: 12 sub-pixel numbers the strided convolutions only
    # approximate). Not in the paper. Issue-9 runs MOM (cpu_small, 3,600 steps, two seeds): depth
    # -0.003 / -0.027 / +0.052 / +0.037 d, ADD(-S) +0.010 / +0.010 / -0.020 / +0.004: not a winner, off
    cpr_mask_moments: bool = False
    # CPR's SITE head gets its own two FC layers instead of sharing the rotation's (not in the paper): a
    # heavier translation loss (issue-9 runs TW3) moved the depth but cost the rotation through the shared trunk
    # (issue-9 runs SPL, SPLTW3: with loss.trans_weight 3 ADD(-S) +0.032 on all six columns; cpu_small's default)
    cpr_split_fc: bool = False
    # how many of CPR's three convolutions have stride 2 (the paper: 3, so a 32x32 map reaches the FC layers as
    # 4x4); 2 leaves the last one at stride 1 (8x8 into the FC layers: 4x their input), 1 the last two.
    # Issue-9 runs CS2 (cpu_small, 3,000 steps, two seeds, fresh sets 4242 / 777): CPR AR -0.013 on average,
    # rotation +4.1 deg (worse on three of four): not a winner, 3 stays
    cpr_strides: int = 3
    decoder_coords: bool = False  # CoordConv: crop pixel coordinates appended to every decoder fuse input
    channels_last: bool = True
    norm: Literal["batch", "group"] = "batch"  # encoder/decoder normalisation; group: GroupNorm (small per-GPU batches)
    xyz_head: bool = False  # 3 more output channels per object: the code-cell centre of each pixel (loss.xyz_weight)
    deep_heads: bool = False  # code-bit heads on the decoder's stride >= 8 maps: deep supervision (loss.deep_weight)
    cpr_detach_maps: bool = False  # CPR reads the maps without passing its gradient back into the dense heads
    # the code head predicts each pixel's code cell (2^d logits, a softmax over the cells of the first d bits)
    # instead of d independent bits; the bit logits the rest of the pipeline reads are the softmax's marginals
    # (:func:`symnet.model.net.cell_bit_logits`). EPOS / SurfEmb classify surface fragments this way: a cell is
    # one compact patch, where bit k alone is a union of 2^(k-1) patches. Train with loss.code_loss='ce'. d <= 8.
    # Issue-9 runs CC (cpu_small, 3,600 steps, two seeds): bits 1-2 +0.022 / +0.018 and -0.001 / +0.001, bit 3
    # -0.009 / -0.017, ADD(-S) -0.031 / +0.015 / +0.005 / -0.030, ~25% slower a step: not a winner, off
    code_cells: bool = False


@dataclass
class DataConfig(_Section):
    scheme: Literal["symcode", "zebrapose"] = "symcode"
    code_dir: str | None = None  # default DATASET_DIR/<scheme>
    split: str = "train_pbr"
    obj_ids: list[int] | None = None  # default: every object with a code table
    visib_fract_min: float = 0.1
    dzi_scale: float = 0.25
    dzi_shift: float = 0.25
    dzi_pad: float = 1.5
    color_aug: bool = True
    occlusion_aug: float = 0.0  # probability of pasting another instance over the crop
    background_aug: bool = False  # replace background (for non-PBR real images)
    plain_background_p: float = 0.0  # probability of a flat colour outside the target's visible mask
    sym_aware_labels: bool = False  # ZebraPoseSAT: map GT to the symmetric pose closest to canonical
    num_workers: int = 0
    label_source: Literal["auto", "cache", "render"] = "auto"  # auto: the cache if present, else render
    pre_render: int = 0  # >0: pre-render this many samples into memory before training (CPU)
    # k > 1: the code loss's target is, per output pixel, the fraction of its k x k sub-pixels whose bit
    # is 1 (soft on the bits' boundaries, where one nearest sample decides the hard label), as deep
    # supervision's coarse targets are; 1 = the hard label of the pixel centre. Validation keeps 1
    code_supersample: int = 1
    # k > 1: the mask targets (mask loss and CPR's teacher maps, loss.cpr_gt_maps) are, per output pixel,
    # the share of its k x k sub-pixels inside the mask: the object's extent to a fraction of a pixel,
    # which CPR's depth reads; 1 = the hard mask of the pixel centre. Validation keeps 1
    mask_supersample: int = 1
    label_mode: Literal["canonical", "vertex"] = "canonical"  # canonical: codes of canonicalised surface points; vertex: largest barycentric weight
    image_cache_mb: int = 256  # decoded training images kept per process (not pre-rendered)
    # colour augmentation (color_aug): each step's probability and range, applied in this order
    aug_brightness_p: float = 0.8  # image * U(1 - aug_brightness, 1 + aug_brightness)
    aug_brightness: float = 0.4
    aug_contrast_p: float = 0.8  # (image - mean) * U(1 -/+ aug_contrast) + mean
    aug_contrast: float = 0.4
    aug_saturation_p: float = 0.5  # grey + (image - grey) * U(1 -/+ aug_saturation)
    aug_saturation: float = 1.0
    aug_gain_p: float = 0.5  # per-channel gains U(1 -/+ aug_gain) (white balance)
    aug_gain: float = 0.1
    aug_blur_p: float = 0.3  # Gaussian blur, sigma U(aug_blur_sigma_min, aug_blur_sigma_max) px
    aug_blur_sigma_min: float = 0.3
    aug_blur_sigma_max: float = 1.2
    aug_noise_p: float = 0.5  # Gaussian noise, std U(0, aug_noise_std)
    aug_noise_std: float = 0.04


@dataclass
class LossConfig(_Section):
    # Defaults: the paper's Loss = L_masks + L_code + L_params + L_ADD-S, all weights 1
    mask_weight: float = 1.0
    # l1: the paper (the optimum is the median: edge pixels that are on less than half the time go
    # to 0, so the masks' total probability falls short of the area); bce: calibrated probabilities.
    # Issue-9 run MBCE (cpu_small, two seeds): bce takes the decoder from the codes, bits 1-3 +0.03 to
    # +0.07, ADD(-S) -0.05 / -0.08 (BENCHMARKS.md)
    mask_loss: Literal["l1", "bce"] = "l1"
    # the weight of the hidden pixels (GT amodal, not GT visible) in the amodal mask's term, the others 1
    # (not in the paper): CPR's depth on occluded crops follows the hidden extent the amodal mask gives it.
    # Issue-9 runs AMW3 and AMW3+TVIS (3, cpu_small, 3,000 steps, two seeds, fresh sets 4242 / 777): amodal IoU
    # +0.006 to +0.014, the most occluded crops' depth better, all crops' median depth worse, CPR AR -0.003 to
    # +0.008 on average: not a winner, 1 stays
    hidden_amodal_weight: float = 1.0
    # Issue-9 runs CW2 (2, cpu_small, 3,000 steps, four seeds, fresh sets 4242 / 777): CPR AR +0.018 on seeds 0-1,
    # -0.041 on seed 2, +0.025 on seed 3 (+0.005 over the eight cells): within the seed noise, 1 stays
    code_weight: float = 1.0
    code_loss: Literal["l1", "bce", "ce"] = "l1"  # l1: the paper; ce: cross-entropy over the cells (model.code_cells)
    code_mask: Literal["amodal", "visible", "predicted"] = "amodal"
    # ZebraPose hierarchical per-bit weighting. Issue-9 runs HW2 (cpu_small, 3,000 steps, two seeds, fresh sets
    # 4242 / 777): bit 3 -0.002 and bits 1-2 +0.001 / +0.005 on average, CPR AR +0.003: within the noise, off
    bit_weighting: bool = False
    bit_weight_sigma: float = 3.0  # sigma of the weights exp(sigma * min(H, 0.5 - H)); ZebraPose's code uses 3
    # Issue-9 runs RW2 (2, cpu_small, 3,000 steps, two seeds, fresh sets 4242 / 777): CPR AR +0.001, the rotation
    # worse (+3.1 deg on average), bit 1 worse on all four: not a winner, 1 stays
    rot_weight: float = 1.0
    trans_weight: float = 1.0
    # the depth term of the SITE loss. site: the paper, |dz| in SITE's unit (z = t_z * s / f), which weighs
    # a crop's depth error by its box side s, so occluded crops (smaller visible boxes) count less;
    # relative: |dz| / z, the relative depth error t_z / t_z,gt - 1, alike for every crop (not in the paper)
    depth_loss: Literal["site", "relative"] = "site"
    # the depth term's weight beside the two centre terms inside the translation loss (GDR-Net weighs
    # its centre and z losses apart); with depth_loss relative, ~1.6 gives the built-in scenes' depth
    # term the mean weight SITE's unit gives it (t_z s / f / 64 mm averages 1.64 over the demo's crops).
    # Issue-9 runs DW2 (2 with site, cpu_small, 3,000 steps, four seeds, fresh sets 4242 / 777): depth -0.014 d
    # and ADD(-S) +0.024 (7 of 8 cells each), but rotation +3.1 deg and CPR AR -0.002; in the timed seed-0 demo
    # CPR AR -0.020 / -0.014 / -0.022 and rotation +2.8 / +7.7 deg: a trade that the demo loses, 1 stays.
    # DW05 (0.5, two seeds): depth worse on all four (+0.037 d), ADD(-S) -0.025, CPR AR -0.003: not a winner
    depth_weight: float = 1.0
    pm_weight: float = 1.0  # symmetry-aware point matching (ADD-S style)
    pm_points: int = 512
    # auxiliary (not in the paper): L1 between model.xyz_head's maps and the centre of each pixel's
    # code cell (code_main_points, in object extents) inside the GT amodal mask; 0 = off
    xyz_weight: float = 0.0
    # deep supervision (not in the paper): BCE between model.deep_heads' coarse code maps and the
    # fraction of each cell's GT amodal pixels whose bit is 1, weighted by the cell's coverage; 0 = off
    deep_weight: float = 0.0
    # teacher forcing of CPR (not in the paper): each training sample's CPR reads the GT maps
    # (visible mask, amodal mask, code bits) instead of the predicted ones with this probability,
    # so the pose head learns the geometry before the dense heads give it informative maps; 0 = off
    cpr_gt_maps: float = 0.0
    # the teacher-forcing probability at the schedule's last step, reached linearly from cpr_gt_maps
    # at step 0 (e.g. 1.0 -> 0.5: CPR learns on GT maps first, then more on the predicted ones);
    # None = cpr_gt_maps throughout
    cpr_gt_maps_end: float | None = None
    # sigma (output pixels) of a Gaussian blur of the teacher maps, so that their edges are soft like
    # the predicted maps' instead of binary; 0 = the GT maps as they are. Issue-9 run BL07 (cpu_small,
    # sigma 0.7, two seeds): the median depth error +0.05 / +0.07 diameters, ADD(-S) -0.015 / -0.044
    cpr_gt_maps_blur: float = 0.0
    # which GT maps a teacher-forced sample's CPR reads. all: every map; visible: the visible mask and
    # the code bits inside the GT visible mask, with the predicted amodal mask and the predicted bits of
    # the pixels the image does not show, so that CPR learns to read the hidden extent as a network
    # predicts it (at test CPR's depth on occluded crops follows the amodal mask it is given)
    cpr_gt_maps_region: Literal["all", "visible"] = "all"
    sym_disc_step: float = 0.05  # discretisation of continuous symmetries for the losses (rad)
    # not in the paper; 0 = off: a mixture object's crop whose GT visible mask shows fewer than this many
    # pixels of the codes only its symmetry-breaking parts carry takes its body's symmetries (parts
    # file) in the rotation and point-matching losses (symnet.model.losses module doc)
    hidden_part_px: int = 0


@dataclass
class OptimConfig(_Section):
    optimizer: Literal["adamw", "adam", "sgd"] = "adamw"
    lr: float = 1e-4
    weight_decay: float = 0.0
    warmup_steps: int = 100
    schedule: Literal["cosine", "constant"] = "cosine"
    grad_clip: float = 10.0
    cpr_lr_scale: float = 1.0  # CPR's learning rate is lr times this (the pose head's own pace)


@dataclass
class TrainRunConfig(_Section):
    batch_size: int = 32  # per process
    max_steps: int = 1000
    max_minutes: float | None = None  # stop on wall time (the demo)
    # the LR schedule's horizon. steps: max_steps (a run that max_minutes stops first ends mid-schedule,
    # its LR never annealed); minutes: with max_minutes, the steps that fit in it (timed over the
    # first warm-up steps, at most max_steps), so the cosine reaches 0 when the time is up
    schedule_span: Literal["steps", "minutes"] = "steps"
    log_every: int = 20
    ckpt_every: int = 500
    seed: int = 0
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"  # bf16, fp16: CUDA
    compile: bool = False  # torch.compile on CUDA
    # auto: CUDA when available; "cuda:N" stands for any cuda:<device index> (check_choice)
    device: Literal["auto", "cpu", "cuda", "cuda:N"] = "auto"
    metrics: Literal["csv", "tensorboard"] = "csv"
    val_every: int = 0  # >0: validate on fixed crops of val_split every this many steps (and at the end)
    val_split: str = "test"  # split of the dataset whose GT boxes give the validation crops
    val_crops: int = 256  # number of validation crops (a seeded draw of the split's instances)
    # exponential moving average of the weights (not in the paper): after step n the average moves
    # towards the weights by 1 - min(ema_decay, (1 + n) / (10 + n)); validation, the checkpoints'
    # 'ema' entry and predict use the average. None = off
    ema_decay: float | None = None


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainRunConfig = field(default_factory=TrainRunConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


_SECTIONS: dict[str, type] = get_type_hints(Config)  # section name -> its dataclass
_hints = functools.cache(get_type_hints)  # field name -> resolved annotation, per section class
_SECTION_NAMES = {cls: name for name, cls in _SECTIONS.items()}
_NONE = type(None)


def _describe(hint: Any) -> str:
    if get_origin(hint) is Literal:
        return "one of " + ", ".join(map(str, get_args(hint)))
    return getattr(hint, "__name__", None) or str(hint)


def _coerce(where: str, value: Any, hint: Any) -> Any:
    """``value`` (YAML scalar, list or override string) as the type ``hint`` of its field (the
    resolved annotation: bool, int, float, str, list[int], a Literal of str, ``X | None``)."""
    if get_origin(hint) in (Union, types.UnionType):
        if value is None and _NONE in get_args(hint):
            return None
        (hint,) = [a for a in get_args(hint) if a is not _NONE]  # every Optional field is X | None
    if value is None:
        raise ValueError(f"{where}: null is not allowed (expected {_describe(hint)})")
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ValueError(f"{where}: expected true/false, got {value!r}")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        try:
            return int(value)
        except ValueError:
            raise ValueError(f"{where}: expected an integer, got {value!r}") from None
    if hint is float:
        if isinstance(value, bool):  # float(True) is 1.0: optim.lr=true would train at lr 1
            raise ValueError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: expected a number, got {value!r}") from None
    if get_origin(hint) is list and get_args(hint) == (int,):
        if isinstance(value, str):
            value = [v for v in value.replace("[", "").replace("]", "").split(",") if v.strip()]
        try:
            if any(isinstance(v, (bool, float)) for v in value):  # int(1.5) is 1, int(True) 1
                raise ValueError
            return [int(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(f"{where}: expected a list of integers, got {value!r}") from None
    if hint is str or get_origin(hint) is Literal:  # a Literal's values are checked by check_choice
        return str(value)
    return value


def config_from_dict(d: dict[str, Any], source: str = "config") -> Config:
    """Build a typed :class:`Config`; unknown sections or keys raise naming ``source`` and the key."""
    cfg = Config()
    if d is None:
        return cfg
    if not isinstance(d, dict):
        raise ValueError(f"{source}: expected a mapping of sections {sorted(_SECTIONS)}")
    for sec, values in d.items():
        if sec not in _SECTIONS:
            raise ValueError(f"{source}: unknown section {sec!r} (expected one of {sorted(_SECTIONS)})")
        if values is None:
            continue
        if not isinstance(values, dict):
            raise ValueError(f"{source}: section {sec!r} must be a mapping")
        obj = getattr(cfg, sec)
        hints = _hints(type(obj))
        for k, v in values.items():
            if k not in hints:
                raise ValueError(f"{source}: unknown key {sec}.{k} (known: {', '.join(sorted(hints))})")
            setattr(obj, k, _coerce(f"{source}: {sec}.{k}", v, hints[k]))
    validate_config(cfg, source)
    return cfg


# Every enumerated option and its allowed values: the Literal annotations above are their one
# home, this table is read off them, and check_choice is the one check (run whenever a config is
# built: file, overrides, checkpoint, replace(), a section dataclass made in Python), so code that
# reads one of these fields may rely on the value being one of these. A plain str field must be
# listed in FREE_FORM_FIELDS (tests/test_config.py fails until it is).
CHOICES: dict[str, tuple[str, ...]] = {
    f"{sec}.{name}": get_args(hint)
    for sec, cls in _SECTIONS.items() for name, hint in _hints(cls).items()
    if get_origin(hint) is Literal
}
# str fields that take any value (paths, split names)
FREE_FORM_FIELDS = ("model.pretrained_path", "data.code_dir", "data.split", "train.val_split")


def check_probability(key: str, value: float | None, source: str | None = None) -> None:
    """Raise ValueError naming ``key`` (``section.field``; prefixed by ``source`` when given) and
    the value unless it is None or in [0, 1]."""
    if value is not None and not 0.0 <= value <= 1.0:
        where = f"{source}: " if source else ""
        raise ValueError(f"{where}{key} must be a probability in [0, 1], got {value}")


def check_non_negative(key: str, value: float, source: str | None = None) -> None:
    """Raise ValueError naming ``key`` (prefixed by ``source`` when given) and the value unless it
    is a finite number >= 0."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        where = f"{source}: " if source else ""
        raise ValueError(f"{where}{key} must be a finite number >= 0, got {value}")


def check_positive(key: str, value: float | None, source: str | None = None, allow_none: bool = False) -> None:
    """Raise ValueError naming ``key`` (prefixed by ``source`` when given) and the value unless it
    is a finite number > 0 (or None when ``allow_none``)."""
    if value is None and allow_none:
        return
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        where = f"{source}: " if source else ""
        raise ValueError(f"{where}{key} must be a finite number > 0, got {value}")


def check_choice(key: str, value: Any, source: str = "config") -> None:
    """Raise ValueError naming ``source``, ``key`` (``section.field`` of :data:`CHOICES`), the
    value and the allowed values unless ``value`` is one of them ("cuda:N": any cuda:<digits>)."""
    allowed = CHOICES[key]
    ok = value in allowed
    if not ok and "cuda:N" in allowed and isinstance(value, str) and value.startswith("cuda:"):
        ok = value[5:].isdigit()
    if not ok:
        raise ValueError(f"{source}: {key}={value!r} is not an allowed value; allowed: {', '.join(allowed)}")


def check_section(section: Any, source: str = "config") -> None:
    """:func:`check_choice` of every enumerated field of one section dataclass."""
    sec = _SECTION_NAMES[type(section)]
    for name, hint in _hints(type(section)).items():
        if get_origin(hint) is Literal:
            check_choice(f"{sec}.{name}", getattr(section, name), source)


# the numeric fields validate_config checks by range (section.field)
_PROBABILITY_KEYS = ("data.plain_background_p", "data.visib_fract_min", "data.occlusion_aug", "data.aug_brightness_p",
                     "data.aug_contrast_p", "data.aug_saturation_p", "data.aug_gain_p", "data.aug_blur_p",
                     "data.aug_noise_p", "loss.cpr_gt_maps", "loss.cpr_gt_maps_end")
_POSITIVE_KEYS = ("train.batch_size", "train.max_steps", "optim.lr", "data.dzi_pad", "loss.pm_points",
                  "data.code_supersample", "data.mask_supersample", "optim.cpr_lr_scale", "loss.sym_disc_step",
                  "model.backbone_width", "model.decoder_channels", "model.cpr_channels", "model.cpr_fc",
                  "model.input_size")
_NON_NEGATIVE_KEYS = ("train.seed", "data.dzi_scale", "data.dzi_shift", "data.num_workers", "optim.weight_decay",
                      "optim.warmup_steps", "optim.grad_clip", "train.log_every", "train.ckpt_every", "train.val_every",
                      "train.val_crops", "data.pre_render", "data.image_cache_mb", "data.aug_brightness",
                      "data.aug_contrast", "data.aug_saturation", "data.aug_gain", "data.aug_blur_sigma_min",
                      "data.aug_noise_std", "loss.bit_weight_sigma", "loss.cpr_gt_maps_blur", "loss.hidden_part_px",
                      *(f"loss.{name}" for name in _hints(LossConfig) if name.endswith("_weight")))


def validate_config(cfg: Config, source: str = "config") -> None:
    for sec in _SECTIONS:
        check_section(getattr(cfg, sec), source)
    m = cfg.model
    if not 1 <= m.bits <= 20:
        raise ValueError(f"{source}: model.bits must be between 1 and 20, got {m.bits}")
    if m.input_size % 32 or m.output_size <= 0 or m.input_size % m.output_size:
        raise ValueError(f"{source}: model.input_size must be a multiple of 32 and of model.output_size "
                         f"(got {m.input_size}, {m.output_size})")
    if not 1 <= m.cpr_strides <= 3:
        raise ValueError(f"{source}: model.cpr_strides must be 1, 2 or 3 (CPR's stride-2 convolutions of three), "
                         f"got {m.cpr_strides}")
    for check, keys in ((check_probability, _PROBABILITY_KEYS), (check_positive, _POSITIVE_KEYS),
                        (check_non_negative, _NON_NEGATIVE_KEYS)):
        for key in keys:
            sec, name = key.split(".")
            check(key, getattr(getattr(cfg, sec), name), source)
    if cfg.train.max_minutes is not None:  # 0: stop after the first step (a smoke run)
        check_non_negative("train.max_minutes", cfg.train.max_minutes, source)
    if cfg.data.aug_blur_sigma_max < cfg.data.aug_blur_sigma_min:
        raise ValueError(f"{source}: data.aug_blur_sigma_max must be >= data.aug_blur_sigma_min (the blur's sigma "
                         f"range in px), got {cfg.data.aug_blur_sigma_max} < {cfg.data.aug_blur_sigma_min}")
    d = cfg.train.ema_decay
    if d is not None and not 0.0 <= d < 1.0:
        raise ValueError(f"{source}: train.ema_decay must be in [0, 1) or null (off), got {d}")
    if cfg.loss.xyz_weight > 0 and not m.xyz_head:
        raise ValueError(f"{source}: loss.xyz_weight = {cfg.loss.xyz_weight} needs model.xyz_head=true "
                         f"(the maps it supervises)")
    if cfg.loss.deep_weight > 0 and not m.deep_heads:
        raise ValueError(f"{source}: loss.deep_weight = {cfg.loss.deep_weight} needs model.deep_heads=true "
                         f"(the coarse code maps it supervises)")
    if cfg.loss.code_loss == "ce" and not m.code_cells:
        raise ValueError(f"{source}: loss.code_loss = 'ce' needs model.code_cells=true (the cell logits it supervises)")
    if cfg.loss.code_loss == "ce" and cfg.loss.bit_weighting:
        raise ValueError(f"{source}: loss.bit_weighting weighs bits, and loss.code_loss = 'ce' has one term over "
                         f"the cells: use code_loss 'bce' or 'l1' with it, or bit_weighting false")
    if cfg.data.code_supersample != 1 and cfg.loss.code_loss == "ce":
        raise ValueError(f"{source}: data.code_supersample = {cfg.data.code_supersample} gives soft bit targets, "
                         f"and loss.code_loss = 'ce' needs one code cell per pixel: use code_loss 'bce' or 'l1' "
                         f"with it, or code_supersample 1")
    if m.code_cells and m.bits > MAX_CODE_CELL_BITS:
        raise ValueError(f"{source}: model.code_cells needs model.bits <= {MAX_CODE_CELL_BITS} (2^bits cell logits per pixel), "
                         f"got {m.bits}")
    if m.deep_heads and not cfg.loss.deep_weight > 0:
        raise ValueError(f"{source}: model.deep_heads=true needs loss.deep_weight > 0 (got "
                         f"{cfg.loss.deep_weight}); without it the heads are never trained")


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply ``section.key=value`` strings (values parsed as YAML scalars)."""
    d = cfg.to_dict()
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"override {o!r}: expected section.key=value")
        key, val = o.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) != 2:
            raise ValueError(f"override {o!r}: key must be section.key (e.g. optim.lr=1e-3)")
        sec, k = parts
        d.setdefault(sec, {})
        if not isinstance(d.get(sec), dict):
            raise ValueError(f"override {o!r}: unknown section {sec!r}")
        d[sec][k] = yaml.safe_load(val) if val.strip() else None
    return config_from_dict(d, source="overrides")


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with a repeated key (PyYAML keeps the last one silently)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1})",
                    key_node.start_mark)
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> Config:
    """Read a YAML config (None: defaults) and apply overrides."""
    if path is None:
        cfg = Config()
    else:
        path = Path(path)
        if not path.is_file():
            # shipped configs can be named without a path: cpu_small, tless_pbr
            shipped = Path(__file__).parent / "configs" / f"{path.stem}.yaml"
            if shipped.is_file() and path.suffix in ("", ".yaml"):
                path = shipped
            else:
                raise FileNotFoundError(f"{path}: config file not found")
        try:
            raw = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: not valid YAML ({e})") from None
        cfg = config_from_dict(raw, source=str(path))
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg


def replace(cfg: Config, **sections: dict) -> Config:
    """Copy of ``cfg`` with some fields changed: ``replace(cfg, train={'max_steps': 5})``."""
    d = cfg.to_dict()
    for sec, vals in sections.items():
        d[sec].update(vals)
    return config_from_dict(d)


__all__ = ["Config", "ModelConfig", "DataConfig", "LossConfig", "OptimConfig", "TrainRunConfig",
           "load_config", "apply_overrides", "config_from_dict", "replace", "validate_config", "check_choice", "check_probability",
           "check_section", "CHOICES", "FREE_FORM_FIELDS", "dataclasses"]
