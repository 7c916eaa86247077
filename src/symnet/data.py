"""Training data: per-instance zoomed-in crops of a BOP training split with their targets.

:func:`build_train_data` indexes a split (``cfg.data.split``: ``train_pbr`` from BOP or
``symnet synth``, or real ``train_*``), keeps instances of the run's objects whose visible
fraction (``scene_gt_info.json``) is at least ``cfg.data.visib_fract_min``, and returns a
:class:`TrainData` whose ``.dataset`` yields the sample dicts of docs/interfaces.md.

Per sample (all randomness from ``np.random.default_rng((seed, epoch, index))``, so a sample
is a function of the seed, the epoch and its index -- any worker count, any resume), the recipe
of ``TrainDataset.__getitem__``: box -> image crop -> labels (both from the dataset's
:class:`LabelSource`) -> augmentations (:func:`build_augmentations`) -> :func:`make_sample`:

1. Dynamic zoom-in (GDR-Net): a square box around ``bbox_visib`` jittered by
   ``cfg.data.dzi_scale/dzi_shift`` and padded by ``dzi_pad`` (:func:`symnet.geometry.dzi_box`),
   drawn anew for every sample; the image is resampled bilinearly to ``model.input_size``, the
   labels by nearest neighbour to ``model.output_size`` (codes are never interpolated).
2. Labels (``cfg.data.label_source``, one source chosen per dataset): ``cache``
   (:class:`CacheSource`) reads ``symnet labels`` PNGs (:mod:`symnet.labels`); ``render``
   (:class:`RenderSource`) renders the code map of the instance alone directly at the crop's
   intrinsics and output size, in the worker process (lazy GL context), with the visible mask
   from the dataset's ``mask_visib`` or, when absent, from a depth pass of the whole scene;
   ``auto`` uses the cache for images it holds (same code tables) and renders the others.
3. ZebraPoseSAT (``cfg.data.sym_aware_labels``): the GT pose is replaced by the symmetric
   equivalent whose *allocentric* rotation is closest to identity (Frobenius norm;
   :func:`symnet.symmetry.closest_symmetric_pose_for_info`) -- allocentric because a crop's
   appearance depends on it -- and the code map is rendered at that pose (the cache holds GT-pose
   labels, so it serves only samples the mapping leaves unchanged).
4. Background replacement (``background_aug``, for real images; :class:`ReplaceBackground`):
   pixels outside the visible mask (soft alpha) are replaced by a procedural background (smooth
   colour field plus noise) or by a random crop of another image of the split (procedural only
   in pre-render mode). Plain background (``plain_background_p`` = probability;
   :class:`PlainBackground`): everything outside the visible mask becomes one flat colour.
5. Occlusion (``occlusion_aug`` = probability; :class:`Occlude`): another instance's visible
   pixels, cut out with its visible mask, are pasted over the crop at a random place and scale;
   the visible mask target loses the covered pixels (amodal mask and codes stay: they are amodal
   targets).
6. Colour (``color_aug``; :class:`ColorJitter` of :class:`RandomApply` steps): brightness,
   contrast, saturation, per-channel gain (white balance / hue-ish), Gaussian blur, Gaussian
   noise, each with its own probability and range (``data.aug_*``), vectorised numpy.

Pre-render (``cfg.data.pre_render = N > 0``, for fast CPU training): N instances (a seeded
draw, repeating the index when it is shorter) are cropped once, with their labels, into memory
as *base crops* around the visible box large enough to hold every DZI box the jitter can draw
(side ``2 (shift + pad (1 + scale) / 2) max(w, h)``), at about 2.1x the input / output size (never
above the image's own resolution). Every epoch still draws a fresh DZI box and augmentation,
resampled from the base crop, so pre-rendering changes where pixels come from, not what varies.
The dataset's length is then N and its label source a :class:`PreRenderedSource`. Whenever a
pre-rendered row needs a render (no cache, ZebraPoseSAT, rows a partial cache lacks), the
pre-render runs in other processes (forkserver, else spawn), so the calling process never holds
a GL context (fork DataLoader workers stay safe).

DataLoader workers: on-the-fly rendering makes a GL context per worker; use
``multiprocessing_context='spawn'`` (or forkserver) whenever the parent process has made one.
Call ``dataset.set_epoch(e)`` every epoch (as with DistributedSampler), or index with
``k >= len(dataset)``: index ``k`` is sample ``k % len`` of epoch ``k // len``.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import torch

from symnet import bop, geometry
from symnet import labels as lbl
from symnet.config import Config, DataConfig, replace
from symnet.geometry import nearest_crop

# --------------------------------------------------------------------------------------
# Crops


def _linear_crop(image: np.ndarray, center: np.ndarray, side: float, out_size: int) -> np.ndarray:
    return geometry.crop_image(image, center, side, out_size, "linear")


def _box_in_base(center: np.ndarray, side: float, base_center: np.ndarray, base_side: float,
                 base_size: int) -> tuple[np.ndarray, float]:
    """A box (image px) expressed in the pixels of a base crop (centre, side, size)."""
    A = geometry.crop_affine(base_center, base_side, base_size)
    c = A[:, :2] @ np.asarray(center, np.float64) + A[:, 2]
    return c, float(side) * base_size / base_side


# --------------------------------------------------------------------------------------
# Colour augmentation: small image steps (numpy, float32 HWC in [0, 1]) composed from DataConfig


def brightness(img: np.ndarray, rng: np.random.Generator, r: float) -> np.ndarray:
    """``img * U(1 - r, 1 + r)``."""
    return img * np.float32(rng.uniform(1.0 - r, 1.0 + r))


def contrast(img: np.ndarray, rng: np.random.Generator, r: float) -> np.ndarray:
    """``(img - mean) * U(1 - r, 1 + r) + mean`` (mean over all pixels and channels)."""
    m = img.mean()
    return (img - m) * np.float32(rng.uniform(1.0 - r, 1.0 + r)) + m


def saturation(img: np.ndarray, rng: np.random.Generator, r: float) -> np.ndarray:
    """``grey + (img - grey) * U(1 - r, 1 + r)`` (grey: the per-pixel channel mean)."""
    grey = img.mean(axis=2, keepdims=True)
    return grey + (img - grey) * np.float32(rng.uniform(1.0 - r, 1.0 + r))


def channel_gain(img: np.ndarray, rng: np.random.Generator, r: float) -> np.ndarray:
    """Per-channel gains ``U(1 - r, 1 + r)`` (white balance)."""
    return img * rng.uniform(1.0 - r, 1.0 + r, size=3).astype(np.float32)


def blur(img: np.ndarray, rng: np.random.Generator, sigma_min: float, sigma_max: float) -> np.ndarray:
    """Gaussian blur, sigma ``U(sigma_min, sigma_max)`` px."""
    import cv2

    sigma = float(rng.uniform(sigma_min, sigma_max))
    return cv2.GaussianBlur(np.ascontiguousarray(img, dtype=np.float32), (0, 0), sigma)


def noise(img: np.ndarray, rng: np.random.Generator, std_max: float) -> np.ndarray:
    """Gaussian noise, std ``U(0, std_max)``."""
    return img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rng.uniform(0.0, std_max))


@dataclass(frozen=True)
class RandomApply:
    """``step(img, rng, *args)`` with probability ``p`` (one ``rng.random()`` draw either way,
    then the step's own draws). Picklable (module-level steps) for spawned workers."""

    p: float
    step: Callable[..., np.ndarray]
    args: tuple = ()

    def __call__(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.step(img, rng, *self.args) if rng.random() < self.p else img


@dataclass(frozen=True)
class ColorJitter:
    """The colour augmentation (``data.color_aug``): its steps in order, then a clip to [0, 1]."""

    steps: tuple[RandomApply, ...]

    @classmethod
    def from_config(cls, d: DataConfig) -> ColorJitter:
        """Brightness, contrast, saturation, channel gains, blur, noise: each ``d.aug_*_p`` and range."""
        return cls((RandomApply(d.aug_brightness_p, brightness, (d.aug_brightness,)),
                    RandomApply(d.aug_contrast_p, contrast, (d.aug_contrast,)),
                    RandomApply(d.aug_saturation_p, saturation, (d.aug_saturation,)),
                    RandomApply(d.aug_gain_p, channel_gain, (d.aug_gain,)),
                    RandomApply(d.aug_blur_p, blur, (d.aug_blur_sigma_min, d.aug_blur_sigma_max)),
                    RandomApply(d.aug_noise_p, noise, (d.aug_noise_std,))))

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) float32 [0, 1] -> the same, augmented."""
        for step in self.steps:
            img = step(img, rng)
        return np.clip(img, 0.0, 1.0).astype(np.float32, copy=False)

    def __call__(self, crop: Crop, rng: np.random.Generator, data: TrainDataset) -> Crop:
        crop.image = self.apply(crop.image, rng)
        return crop


def color_augment(img: np.ndarray, rng: np.random.Generator, d: DataConfig | None = None) -> np.ndarray:
    """Brightness, contrast, saturation, channel gains, blur, noise; (H, W, 3) float32 [0, 1].

    ``d``: a ``DataConfig`` (its ``aug_*`` probabilities and ranges; None: the defaults)."""
    return ColorJitter.from_config(DataConfig() if d is None else d).apply(img, rng)


def procedural_background(size: int, rng: np.random.Generator) -> np.ndarray:
    """(size, size, 3) float32 [0, 1]: a smooth random colour field plus fine noise."""
    import cv2

    g = int(rng.integers(2, 9))
    low = rng.random((g, g, 3)).astype(np.float32)
    bg = cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC)
    bg = bg + rng.standard_normal((size, size, 3), dtype=np.float32) * np.float32(rng.uniform(0.0, 0.08))
    return np.clip(bg, 0.0, 1.0)


# --------------------------------------------------------------------------------------
# Sample


def code_bit_planes(code: np.ndarray, table_bits: int, bits: int) -> np.ndarray:
    """(bits, H, W) int32 {0, 1}: the first ``bits`` (coarsest first) of each pixel's code; code (H, W)
    int with ``table_bits`` bits, -1 = no code (all bits 0 there)."""
    # codes have at most 20 bits: int32 arithmetic is exact and half the memory traffic
    prefix = (np.where(code >= 0, code, 0) >> (table_bits - bits)).astype(np.int32)
    shifts = np.arange(bits - 1, -1, -1, dtype=np.int32)
    return (prefix[None] >> shifts[:, None, None]) & 1


def sub_pixel_sums(fine: np.ndarray, s: int, what: str) -> np.ndarray:
    """(..., S, S) int: the sums of ``fine`` (..., k S, k S) over each output pixel's k x k sub-pixels
    (output pixel u holds fine pixels k u .. k u + k - 1, :func:`symnet.geometry.nearest_crop`)."""
    k = fine.shape[-1] // s
    if k < 1 or fine.shape[-2:] != (k * s, k * s):
        raise ValueError(f"{what}: expected a multiple of {s} px square, got shape {fine.shape}")
    return fine.reshape(*fine.shape[:-2], s, k, s, k).sum(axis=(-3, -1))


def soft_code_bits(code_fine: np.ndarray, code_bits: np.ndarray, table_bits: int) -> np.ndarray:
    """(d, S, S) float32: per output pixel, the fraction of its k x k sub-pixels with a code whose bit
    is 1 (k = fine size / S); ``code_bits`` (d, S, S) where no sub-pixel has a code.

    code_fine (kS, kS) int (-1 = no code), the same box sampled k times finer than ``code_bits``
    (:func:`sub_pixel_sums`)."""
    d, s = code_bits.shape[0], code_bits.shape[-1]
    has = sub_pixel_sums(code_fine >= 0, s, "code_fine")
    ones = sub_pixel_sums(code_bit_planes(code_fine, table_bits, d), s, "code_fine")
    soft = ones / np.maximum(has, 1)[None]
    return np.where(has[None] > 0, soft, code_bits).astype(np.float32)


def soft_masks(fine: Labels, cover: np.ndarray | None, s_out: int) -> dict[str, torch.Tensor]:
    """``mask_visib_soft``, ``mask_amodal_soft`` (S, S) float32 [0, 1]: per output pixel the share of its
    k x k sub-pixels inside each mask, from labels ``fine`` of the same box at k S px (k = fine size / S);
    ``cover`` (S_in, S_in) bool, pixels an occluder was pasted over (:class:`Occlude`), leaves the visible
    mask."""
    import cv2

    n = fine.amodal.shape[-1]

    def share(m: np.ndarray) -> torch.Tensor:
        return torch.from_numpy((sub_pixel_sums(m, s_out, "fine labels") / (n // s_out) ** 2).astype(np.float32))

    amodal = share(fine.amodal)  # first: its shape check names the labels before the cover is resized to them
    visib = fine.visib
    if cover is not None:
        visib = visib & ~(cv2.resize(cover.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA) > 0.5)
    return {"mask_visib_soft": share(visib), "mask_amodal_soft": amodal}


def make_sample(img: np.ndarray, code: np.ndarray, amodal: np.ndarray, visib: np.ndarray, R: np.ndarray,
                t_mm: np.ndarray, K: np.ndarray, center: np.ndarray, side: float, obj_index: int, obj_id: int,
                table_bits: int, bits: int, xyz_lut: tuple[np.ndarray, np.ndarray] | None = None,
                code_fine: np.ndarray | None = None) -> dict:
    """The training sample dict (docs/interfaces.md "A training sample") of one crop.

    img (S_in, S_in, 3) float32 [0, 1]; code (S_out, S_out) int (-1 = no code) with
    ``table_bits`` bits, of which the first ``bits`` (coarsest) become ``code_bits``; amodal,
    visib (S_out, S_out) bool; R (3, 3), t_mm (3,) the GT pose; K (3, 3) full-image
    intrinsics; (center (2,) px, side px) the square box in the full image. ``xyz_lut``
    (:func:`code_centre_lut` of the object's table) adds ``code_xyz`` (3, S_out, S_out): the
    centre of each pixel's code cell, 0 where there is no code. ``code_fine`` (k S_out, k S_out), the
    same box's codes k times finer (``data.code_supersample``), adds ``code_soft`` (bits, S_out, S_out)
    float: :func:`soft_code_bits`, the code loss's target."""
    has = code >= 0
    code_bits = code_bit_planes(code, table_bits, bits)
    K_t = torch.as_tensor(K, dtype=torch.float32)
    t_t = torch.as_tensor(t_mm, dtype=torch.float32)
    c_t = torch.as_tensor(center, dtype=torch.float32)
    s_t = torch.tensor(float(side), dtype=torch.float32)
    site = geometry.site_encode(t_t.double(), K_t.double(), c_t.double(), s_t.double()).float()
    sample = {
        "image": torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)),
        "obj_index": torch.tensor(int(obj_index), dtype=torch.int64),
        "obj_id": torch.tensor(int(obj_id), dtype=torch.int64),
        "mask_visib": torch.from_numpy(np.asarray(visib).astype(np.float32)),
        "mask_amodal": torch.from_numpy(np.asarray(amodal).astype(np.float32)),
        "code_bits": torch.from_numpy(code_bits.astype(np.float32)),
        "R": torch.as_tensor(R, dtype=torch.float32),
        "R_allo": torch.as_tensor(geometry.ego_to_allo_np(R, t_mm), dtype=torch.float32),
        "t_mm": t_t, "site": site, "box_center": c_t, "box_size": s_t, "K": K_t,
    }
    if code_fine is not None:
        sample["code_soft"] = torch.from_numpy(soft_code_bits(code_fine, code_bits, table_bits))
    if xyz_lut is not None:
        values, centres = xyz_lut
        idx = np.clip(np.searchsorted(values, np.where(has, code, 0)), 0, len(values) - 1)
        valid = has & (values[idx] == code)
        xyz = np.where(valid[..., None], centres[idx], 0.0).astype(np.float32)
        sample["code_xyz"] = torch.from_numpy(np.ascontiguousarray(xyz.transpose(2, 0, 1)))
    return sample


def _box_units(table, points_mm: np.ndarray) -> np.ndarray:
    """points (N, 3) mm of a ``CodeTable``'s model, centred on its bounding box and divided by its
    largest side (so within [-0.5, 0.5]): the unit of the code-cell centres."""
    v = np.asarray(table.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    return (np.asarray(points_mm, np.float64) - (lo + hi) / 2) / max(float((hi - lo).max()), 1e-9)


def code_centre_lut(table) -> tuple[np.ndarray, np.ndarray]:
    """(code values (C,) int64 sorted, centres (C, 3) float32): the mean main vertex of each code
    of a ``CodeTable``, in :func:`_box_units`; the target of ``model.xyz_head``."""
    centres = _box_units(table, table.code_main_points)
    return np.asarray(table.code_values, np.int64), centres.astype(np.float32)


def code_prefix_centres(table, bits: int) -> np.ndarray:
    """(2^bits, 3) float32: the mean main vertex of the vertices whose code starts with each
    ``bits``-bit prefix (index = the prefix's value), in :func:`_box_units`; 0 for a prefix no
    vertex has. With ``bits`` = the table's bits these are :func:`code_centre_lut`'s centres;
    ``model.cpr_xyz`` reads them (:meth:`symnet.model.SymNet.set_code_centres`)."""
    if not 1 <= bits <= int(table.bits):
        raise ValueError(f"obj {table.obj_id}: {bits} code bits asked of a table with {table.bits}")
    prefix = np.asarray(table.codes, np.int64) >> (int(table.bits) - bits)
    main = _box_units(table, table.main_vertices)
    count = np.bincount(prefix, minlength=2 ** bits)
    total = np.stack([np.bincount(prefix, weights=main[:, j], minlength=2 ** bits) for j in range(3)], axis=1)
    return (total / np.maximum(count, 1)[:, None]).astype(np.float32)


# --------------------------------------------------------------------------------------
# Index


@dataclass
class _Index:
    """One row per usable instance. Arrays: scene_id, im_id, gt_id, obj_id, obj_index (n,) int64;
    R (n,3,3), t_mm (n,3), K (n,3,3) float64; bbox_visib (n,4) float64 [x, y, w, h];
    visib_fract (n,) float64; image (n,) int64 row of ``images``."""

    scene_id: np.ndarray
    im_id: np.ndarray
    gt_id: np.ndarray
    obj_id: np.ndarray
    obj_index: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    K: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: np.ndarray
    image: np.ndarray
    images: list = field(default_factory=list)  # [(scene_id, im_id, [(obj_id, R, t), ...], has_masks)]

    def __len__(self) -> int:
        return len(self.obj_id)


def build_index(dataset_dir: Path, split: str, obj_ids: list[int], visib_fract_min: float) -> _Index:
    ds = bop.BopDataset(dataset_dir)
    obj_pos = {o: i for i, o in enumerate(obj_ids)}
    rows: dict[str, list] = {k: [] for k in ("scene_id", "im_id", "gt_id", "obj_id", "obj_index", "R",
                                             "t_mm", "K", "bbox_visib", "visib_fract", "image")}
    images = []
    for gi in bop.iter_gt_images(ds, split):
        scene_id, im_id = gi.scene_id, gi.im_id
        has_masks = (ds.scene_dir(split, scene_id) / "mask_visib").is_dir()
        img_row = len(images)
        images.append((scene_id, im_id, [(g.obj_id, g.R, g.t_mm) for g in gi.instances], has_masks))
        for g in gi.instances:
            if g.obj_id not in obj_pos or g.visib_fract < visib_fract_min or not g.has_visible_box:
                continue
            for k, v in (("scene_id", scene_id), ("im_id", im_id), ("gt_id", g.gt_id), ("obj_id", g.obj_id),
                         ("obj_index", obj_pos[g.obj_id]), ("R", g.R), ("t_mm", g.t_mm), ("K", g.K),
                         ("bbox_visib", g.bbox_visib), ("visib_fract", g.visib_fract), ("image", img_row)):
                rows[k].append(v)
    if not rows["obj_id"]:
        raise ValueError(f"{dataset_dir / split}: no training instance of objects {obj_ids} with visib_fract >= "
                         f"{visib_fract_min}")
    arr = {k: np.asarray(v, dtype=np.int64 if k in ("scene_id", "im_id", "gt_id", "obj_id", "obj_index", "image")
                         else np.float64) for k, v in rows.items()}
    return _Index(**arr, images=images)


# --------------------------------------------------------------------------------------
# Label sources: where a crop's image and labels come from (chosen once per dataset)


@dataclass
class Labels:
    """Labels of one crop: code (S, S) int64 (-1 = no code), amodal and visib (S, S) bool."""

    code: np.ndarray
    amodal: np.ndarray
    visib: np.ndarray


def _labels_from_bits(code: np.ndarray, mask: np.ndarray) -> Labels:
    """Labels from a code crop and a crop of the cache's mask bits (uint8)."""
    return Labels(code, (mask & lbl.MASK_BIT_AMODAL) > 0, (mask & lbl.MASK_BIT_VISIB) > 0)


def _unit_image(crop_u8: np.ndarray) -> np.ndarray:
    return crop_u8.astype(np.float32) * np.float32(1.0 / 255.0)


class LabelSource(Protocol):
    """Image crops and labels of index rows, for a square box (``center`` (2,) px, ``side`` px)
    of the full image resampled to ``size`` px. Implementations: :class:`RenderSource`,
    :class:`CacheSource`, :class:`PreRenderedSource`."""

    reads_images: bool  # the split's full images are read (False: pre-rendered crops only)

    def image_crop(self, row: int, center: np.ndarray, side: float, size: int) -> np.ndarray:
        """(size, size, 3) float32 [0, 1], bilinear."""

    def labels(self, row: int, center: np.ndarray, side: float, size: int, R: np.ndarray, t: np.ndarray,
               mapped: bool) -> Labels:
        """Labels at ``size`` px for pose (R (3, 3), t (3,) mm); ``mapped``: the pose is a
        ZebraPoseSAT equivalent, not the GT one (a cache of GT-pose labels cannot serve it)."""

    def visib_alpha(self, row: int, center: np.ndarray, side: float, size: int,
                    labels: Labels | None) -> np.ndarray:
        """(size, size) float32 soft visible mask at the GT pose, for compositing; ``labels``:
        this box's labels when at hand (saves a render)."""


class _ProcessLocal:
    """An object whose caches (GL context, decoded images, markers: names in ``_LOCAL``) stay in
    their process: pickling (to spawned workers) drops them and ``_init_local`` starts them afresh."""

    _LOCAL: tuple[str, ...] = ()

    def _init_local(self) -> None:
        raise NotImplementedError

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._LOCAL}

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._init_local()


class _Images(_ProcessLocal):
    """Decoded RGB images of a split's index rows; a byte-budgeted LRU (``max_bytes``) per process."""

    _LOCAL = ("_lru", "_bytes")

    def __init__(self, ds: bop.BopDataset, split: str, index: _Index, max_bytes: int):
        self.ds, self.split, self.index, self.max_bytes = ds, split, index, int(max_bytes)
        self._init_local()

    def _init_local(self) -> None:
        self._lru: OrderedDict = OrderedDict()
        self._bytes = 0

    def free(self) -> None:
        """Drop the decoded images and keep none from now on (pre-rendered crops replace them)."""
        self.max_bytes = 0
        self._init_local()

    def get(self, row: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the image of index row ``row``."""
        import cv2

        key = (int(self.index.scene_id[row]), int(self.index.im_id[row]))
        img = self._lru.get(key)
        if img is not None:
            self._lru.move_to_end(key)
            return img
        path = self.ds.rgb_path(self.split, *key)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise bop.BopFormatError(f"{path}: image does not load")
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if img.nbytes <= self.max_bytes:
            self._lru[key] = img
            self._bytes += img.nbytes
            while self._bytes > self.max_bytes:
                self._bytes -= self._lru.popitem(last=False)[1].nbytes
        return img


class RenderSource(_ProcessLocal):
    """Labels rendered on the fly (``data.label_source=render``, and what a cache does not hold):
    the code map of the instance alone at the crop's intrinsics and size, in this process (lazy GL
    context of ``size`` px), the visible mask from the dataset's ``mask_visib`` or, when absent,
    from a depth pass of the whole scene."""

    reads_images = True
    _LOCAL = ("_renderer", "_occluders")

    def __init__(self, images: _Images, tables: dict, label_mode: str, size: int):
        self.images, self.index, self.ds, self.split = images, images.index, images.ds, images.split
        self.tables, self.label_mode, self.size = tables, label_mode, int(size)
        self._init_local()

    def _init_local(self) -> None:
        self._renderer = None
        self._occluders = None

    def _renderer_get(self):
        if self._renderer is None:
            from symnet.render import Renderer

            self._renderer = Renderer(self.size, self.size, max_fbos=8)
            lbl.add_meshes(self._renderer, self.tables, label_mode=self.label_mode)
        return self._renderer

    def _dataset_mask(self, row: int) -> Path | None:
        """The dataset's ``mask_visib`` file of a row, None when the split has none."""
        scene_id, im_id, _, has_masks = self.index.images[int(self.index.image[row])]
        p = self.ds.mask_visib_path(self.split, scene_id, im_id, int(self.index.gt_id[row]))
        return p if has_masks and p.is_file() else None

    def image_crop(self, row: int, center, side, size: int) -> np.ndarray:
        return _unit_image(_linear_crop(self.images.get(row), center, side, size))

    def labels(self, row: int, center, side, size: int, R, t, mapped: bool) -> Labels:
        _, _, insts, _ = self.index.images[int(self.index.image[row])]
        gt_id = int(self.index.gt_id[row])
        K_crop = geometry.crop_camera(self.index.K[row], center, side, size)
        instances = list(insts)
        instances[gt_id] = (instances[gt_id][0], R, t)
        vis_path = self._dataset_mask(row)
        occ = {}
        if vis_path is None and any(o not in self.tables for o, _, _ in instances):
            if self._occluders is None:
                self._occluders = lbl.load_occluder_meshes(self.ds, self.tables)
            occ = self._occluders
            lbl.add_meshes(self._renderer_get(), {}, occ)
        w = lbl.render_windows(self._renderer_get(), self.tables, instances, K_crop, size, size,
                               targets=[gt_id], visib=vis_path is None, occluder_meshes=occ, full=True,
                               label_mode=self.label_mode)[0]
        vis = w["visib"] if vis_path is None else nearest_crop(bop.load_mask(vis_path), center, side, size, False)
        return Labels(w["code"], w["amodal"], vis)

    def visib_alpha(self, row: int, center, side, size: int, labels: Labels | None) -> np.ndarray:
        import cv2

        p = self._dataset_mask(row)
        if p is not None:
            return _linear_crop(bop.load_mask(p).astype(np.float32), center, side, size)
        if labels is None:
            labels = self.labels(row, center, side, self.size, self.index.R[row], self.index.t_mm[row], False)
        return cv2.resize(labels.visib.astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)


class CacheSource(_ProcessLocal):
    """Labels from the ``symnet labels`` cache ``cache_dir`` (made from the same code tables and
    label mode: ``fingerprint``). What it cannot serve comes from ``render``: ZebraPoseSAT-moved
    poses (the cache holds GT-pose labels) and, unless ``strict`` (``data.label_source=cache``,
    which raises instead), images or instances the cache lacks (``auto``)."""

    reads_images = True
    _LOCAL = ("_markers",)

    def __init__(self, render: RenderSource, cache_dir: Path, fingerprint: str, table_bits: int, strict: bool):
        self.render, self.cache_dir, self.fingerprint = render, Path(cache_dir), fingerprint
        self.table_bits, self.strict, self.index = int(table_bits), bool(strict), render.index
        self._init_local()

    def _init_local(self) -> None:
        self._markers: OrderedDict = OrderedDict()

    def _marker(self, scene_id: int, im_id: int) -> dict | None:
        key = (scene_id, im_id)
        if key in self._markers:
            return self._markers[key]
        m = lbl.read_marker(self.cache_dir, scene_id, im_id)
        if m is not None and m.get("fingerprint") != self.fingerprint:
            m = None
        self._markers[key] = m
        if len(self._markers) > 4096:
            self._markers.popitem(last=False)
        return m

    def _record(self, row: int) -> dict | None:
        """The cache marker's record of a row's instance, or None (strict: raises for a missing image)."""
        sid, iid, gid = (int(self.index.scene_id[row]), int(self.index.im_id[row]), int(self.index.gt_id[row]))
        m = self._marker(sid, iid)
        if m is None:
            if self.strict:
                raise FileNotFoundError(f"{self.cache_dir}: no cached labels for scene {sid} image {iid}; "
                                        f"run `symnet labels {self.render.ds.root} --split {self.render.split}`")
            return None
        return next((r for r in m["instances"] if r["gt_id"] == gid), None)

    def holds(self, row: int) -> bool:
        """Whether the cache serves this row's labels (else they are rendered)."""
        return self._record(row) is not None

    def _window(self, row: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]] | None:
        """(code (h, w) int64, mask bits (h, w) uint8, (x0, y0)) of a row from the cache, or None."""
        rec = self._record(row)
        if rec is None:
            return None
        sid, iid, gid = (int(self.index.scene_id[row]), int(self.index.im_id[row]), int(self.index.gt_id[row]))
        code, mask = lbl.read_cached_instance(self.cache_dir, sid, iid, gid, self.table_bits)
        return code, mask, (rec["window"][0], rec["window"][1])

    def image_crop(self, row: int, center, side, size: int) -> np.ndarray:
        return self.render.image_crop(row, center, side, size)

    def labels(self, row: int, center, side, size: int, R, t, mapped: bool) -> Labels:
        cached = None if mapped else self._window(row)
        if cached is None:
            if self.strict and not mapped:
                raise FileNotFoundError(f"{self.render.ds.root}: no cached labels for row {row}; run `symnet labels`")
            return self.render.labels(row, center, side, size, R, t, mapped)
        code_w, mask_w, (x0, y0) = cached
        c = np.asarray(center, np.float64) - (x0, y0)
        return _labels_from_bits(nearest_crop(code_w, c, side, size, -1), nearest_crop(mask_w, c, side, size, 0))

    def visib_alpha(self, row: int, center, side, size: int, labels: Labels | None) -> np.ndarray:
        cached = self._window(row)
        if cached is None:
            return self.render.visib_alpha(row, center, side, size, labels)
        _, mask_w, (x0, y0) = cached
        vis = ((mask_w & lbl.MASK_BIT_VISIB) > 0).astype(np.float32)
        return _linear_crop(vis, np.asarray(center, np.float64) - (x0, y0), side, size)


class BaseCrop(NamedTuple):
    """A pre-rendered row: image (Si, Si, 3) uint8, code (Sl, Sl) int32 (-1 = none), mask bits
    (Sl, Sl) uint8, over the box (center (2,) px, side px); img_size Si, lab_size Sl px."""

    image: np.ndarray
    code: np.ndarray
    mask: np.ndarray
    center: np.ndarray
    side: float
    img_size: int
    lab_size: int


class PreRenderedSource:
    """Crops and labels resampled from in-memory base crops (``data.pre_render``; see the module
    docstring): ``crops`` {index row: BaseCrop}."""

    reads_images = False

    def __init__(self, crops: dict[int, BaseCrop]):
        self.crops = crops

    def _in_base(self, row: int, center, side, image: bool) -> tuple[BaseCrop, np.ndarray, float]:
        b = self.crops[row]
        c, s = _box_in_base(center, side, b.center, b.side, b.img_size if image else b.lab_size)
        return b, c, s

    def image_crop(self, row: int, center, side, size: int) -> np.ndarray:
        b, c, s = self._in_base(row, center, side, True)
        return _unit_image(_linear_crop(b.image, c, s, size))

    def labels(self, row: int, center, side, size: int, R, t, mapped: bool) -> Labels:
        b, c, s = self._in_base(row, center, side, False)
        code = nearest_crop(b.code, c, s, size, -1).astype(np.int64)
        return _labels_from_bits(code, nearest_crop(b.mask, c, s, size, 0))

    def visib_alpha(self, row: int, center, side, size: int, labels: Labels | None) -> np.ndarray:
        b, c, s = self._in_base(row, center, side, False)
        return _linear_crop(((b.mask & lbl.MASK_BIT_VISIB) > 0).astype(np.float32), c, s, size)


def disk_label_source(images: _Images, tables: dict, cfg: Config, cache_dir: Path | None,
                      table_bits: int) -> RenderSource | CacheSource:
    """The label source of a dataset before any pre-render: the cache when ``cache_dir`` holds one
    (build_train_data's rule: ``data.label_source`` cache, or auto with a cache of the same
    tables), else rendering."""
    d = cfg.data
    render = RenderSource(images, tables, d.label_mode, int(cfg.model.output_size))
    if cache_dir is None:
        return render
    return CacheSource(render, cache_dir, lbl.tables_fingerprint(tables, d.label_mode), table_bits,
                       strict=d.label_source == "cache")


# --------------------------------------------------------------------------------------
# Sample augmentations: small transforms of a crop in the making, composed from DataConfig


@dataclass
class Crop:
    """A sample in the making: index ``row``, the square box (``center`` (2,) px, ``side`` px) in
    the full image, ``image`` (S_in, S_in, 3) float32 [0, 1] and its ``labels`` at S_out."""

    row: int
    center: np.ndarray
    side: float
    image: np.ndarray
    labels: Labels
    cover: np.ndarray | None = None  # (S_in, S_in) bool: pixels an occluder was pasted over (Occlude)


class Augmentation(Protocol):
    def __call__(self, crop: Crop, rng: np.random.Generator, data: TrainDataset) -> Crop:
        """The crop augmented (``data``: the dataset, for its label source and other rows)."""


@dataclass(frozen=True)
class ReplaceBackground:
    """``data.background_aug``: pixels outside the visible mask (soft alpha) take a procedural
    background (probability ``procedural_p``, and always where the source reads no full images)
    or a crop (side ``side_frac`` x the image's short side) of a random image of the split."""

    procedural_p: float = 0.5
    side_frac: tuple[float, float] = (0.2, 0.6)

    def __call__(self, crop: Crop, rng: np.random.Generator, data: TrainDataset) -> Crop:
        alpha = data.source.visib_alpha(crop.row, crop.center, crop.side, data.s_in, crop.labels)[..., None]
        crop.image = alpha * crop.image + (1.0 - alpha) * self.background(data, data.s_in, rng)
        return crop

    def background(self, data: TrainDataset, size: int, rng: np.random.Generator) -> np.ndarray:
        """(size, size, 3) float32 [0, 1]."""
        if rng.random() < self.procedural_p or not data.source.reads_images:
            return procedural_background(size, rng)
        img = data.images.get(int(rng.choice(data.sample_rows)))
        h, w = img.shape[:2]
        side = float(rng.uniform(*self.side_frac)) * min(h, w)
        c = np.array([rng.uniform(side / 2, w - side / 2), rng.uniform(side / 2, h - side / 2)])
        return _linear_crop(img, c, side, size).astype(np.float32) / 255.0


@dataclass(frozen=True)
class PlainBackground:
    """``data.plain_background_p`` = ``p``: with probability ``p`` every pixel outside the
    target's visible mask (soft alpha; other instances too) takes one flat random colour, so that
    part of the batches shows the target on its own."""

    p: float

    def __call__(self, crop: Crop, rng: np.random.Generator, data: TrainDataset) -> Crop:
        if rng.random() < self.p:
            alpha = data.source.visib_alpha(crop.row, crop.center, crop.side, data.s_in, crop.labels)[..., None]
            colour = rng.uniform(0.2, 0.8, size=3).astype(np.float32)
            crop.image = (alpha * crop.image + (1.0 - alpha) * colour).astype(np.float32)
        return crop


@dataclass(frozen=True)
class Occlude:
    """``data.occlusion_aug`` = ``p``: another instance's visible pixels, cut out with its visible
    mask (box ``pad`` x its visible box), are pasted over the crop at ``scale`` x the crop's zoom
    (patch side within ``size_frac`` of S_in) with their centre inside the ``centre`` fraction of
    the crop; the visible mask target loses the covered pixels (amodal targets stay)."""

    p: float
    pad: float = 1.05
    scale: tuple[float, float] = (0.7, 1.2)
    size_frac: tuple[float, float] = (0.2, 0.8)
    centre: tuple[float, float] = (0.1, 0.9)

    def __call__(self, crop: Crop, rng: np.random.Generator, data: TrainDataset) -> Crop:
        import cv2

        if rng.random() < self.p:
            cover = self.paste(crop.image, crop.side, rng, data)
            cover_out = cv2.resize(cover.astype(np.float32), (data.s_out, data.s_out),
                                   interpolation=cv2.INTER_AREA) > 0.5
            crop.labels = Labels(crop.labels.code, crop.labels.amodal, crop.labels.visib & ~cover_out)
            crop.cover = cover if crop.cover is None else crop.cover | cover
        return crop

    def paste(self, img: np.ndarray, side: float, rng: np.random.Generator, data: TrainDataset) -> np.ndarray:
        """Paste another instance over ``img`` (S_in, S_in, 3) in place; returns its (S_in, S_in) bool coverage."""
        s_in = data.s_in
        other = int(rng.choice(data.sample_rows))
        x, y, w, h = data.index.bbox_visib[other]
        o_side = max(w, h) * self.pad
        o_center = np.array([x + w / 2, y + h / 2])
        size = int(np.clip(o_side * s_in / side * rng.uniform(*self.scale),
                           self.size_frac[0] * s_in, self.size_frac[1] * s_in))
        patch = data.source.image_crop(other, o_center, o_side, size)
        alpha = data.source.visib_alpha(other, o_center, o_side, size, None)
        cx, cy = (rng.uniform(*self.centre, size=2) * s_in - size / 2).astype(int)
        x0, y0 = max(cx, 0), max(cy, 0)
        x1, y1 = min(cx + size, s_in), min(cy + size, s_in)
        cover = np.zeros((s_in, s_in), np.float32)
        if x1 <= x0 or y1 <= y0:
            return cover > 0.5
        a = alpha[y0 - cy:y1 - cy, x0 - cx:x1 - cx, None]
        img[y0:y1, x0:x1] = a * patch[y0 - cy:y1 - cy, x0 - cx:x1 - cx] + (1 - a) * img[y0:y1, x0:x1]
        cover[y0:y1, x0:x1] = a[..., 0]
        return cover > 0.5


def build_augmentations(d: DataConfig) -> list[Augmentation]:
    """The sample augmentations of a config, in the order they apply: background, plain
    background, occlusion, colour."""
    augs: list[Augmentation] = []
    if d.background_aug:
        augs.append(ReplaceBackground())
    if d.plain_background_p > 0:
        augs.append(PlainBackground(float(d.plain_background_p)))
    if d.occlusion_aug > 0:
        augs.append(Occlude(float(d.occlusion_aug)))
    if d.color_aug:
        augs.append(ColorJitter.from_config(d))
    return augs


# --------------------------------------------------------------------------------------
# Dataset


class TrainDataset(torch.utils.data.Dataset):
    """Samples of docs/interfaces.md "A training sample"; see the module docstring.

    ``source`` (a :class:`LabelSource`) gives every crop's image and labels: the cache or the
    renderer (:func:`disk_label_source`), replaced by the in-memory crops after :meth:`pre_render`;
    ``augmentations`` (:func:`build_augmentations`) then apply in order; ``sample_rows`` (n,) int64
    is the index row of each sample."""

    def __init__(self, root: Path, split: str, index: _Index, tables: dict, objects: dict,
                 obj_ids: list[int], cfg: Config, cache_dir: Path | None, table_bits: int):
        self.root, self.split, self.index = Path(root), split, index
        self.tables, self.objects, self.obj_ids = tables, objects, obj_ids
        self.cfg = cfg
        self.cache_dir = cache_dir  # None: no usable cache
        self.table_bits = int(table_bits)
        self.bits = int(cfg.model.bits)
        if self.bits > self.table_bits:
            raise ValueError(f"model.bits = {self.bits} but the code tables have {self.table_bits} bits; "
                             f"re-run `symnet encode --bits {self.bits}` or lower model.bits")
        self.s_in, self.s_out = int(cfg.model.input_size), int(cfg.model.output_size)
        self.seed = int(cfg.train.seed)
        self.epoch = 0
        self.ds = bop.BopDataset(root)
        self._xyz_luts = {int(o): code_centre_lut(t) for o, t in tables.items()} if cfg.model.xyz_head else {}
        self.images = _Images(self.ds, split, index, int(cfg.data.image_cache_mb) << 20)
        self.source: LabelSource = disk_label_source(self.images, tables, cfg, cache_dir, self.table_bits)
        self.augmentations = build_augmentations(cfg.data)
        self.sample_rows = np.arange(len(index))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.sample_rows)

    def _pose(self, row: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """GT pose of a row, ZebraPoseSAT-mapped when configured: (R, t_mm, changed)."""
        R, t = self.index.R[row], self.index.t_mm[row]
        if not self.cfg.data.sym_aware_labels:
            return R, t, False
        obj = self.objects[int(self.index.obj_id[row])]
        if obj.symmetry_type == "none":
            return R, t, False
        from symnet.symmetry import closest_symmetric_pose_for_info

        R_allo = geometry.ego_to_allo_np(R, t)
        R_allo_m, t0 = closest_symmetric_pose_for_info(R_allo, np.zeros(3), obj.info)
        S_R = R_allo.T @ R_allo_m  # the chosen symmetry, model frame
        S_t = R_allo.T @ t0
        R_m, t_m = R @ S_R, R @ S_t + t
        changed = not (np.allclose(S_R, np.eye(3), atol=1e-9) and np.allclose(S_t, 0, atol=1e-9))
        return R_m, t_m, changed

    def __getitem__(self, k: int) -> dict:
        n = len(self)
        i, epoch = int(k) % n, self.epoch + int(k) // n
        row = int(self.sample_rows[i])
        rng = np.random.default_rng((self.seed, epoch, i))
        d = self.cfg.data
        R, t, mapped = self._pose(row)
        center, side = geometry.dzi_box(self.index.bbox_visib[row], rng, d.dzi_scale, d.dzi_shift, d.dzi_pad)
        crop = Crop(row, center, side, self.source.image_crop(row, center, side, self.s_in),
                    self.source.labels(row, center, side, self.s_out, R, t, mapped))
        for augment in self.augmentations:
            crop = augment(crop, rng, self)
        oid = int(self.index.obj_id[row])
        fine = {k: self.source.labels(row, center, side, k * self.s_out, R, t, mapped)
                for k in {int(d.code_supersample), int(d.mask_supersample)} if k > 1}
        sample = make_sample(crop.image, crop.labels.code, crop.labels.amodal, crop.labels.visib, R, t,
                             self.index.K[row], center, side, int(self.index.obj_index[row]), oid, self.table_bits,
                             self.bits, self._xyz_luts.get(oid),
                             code_fine=fine[d.code_supersample].code if d.code_supersample > 1 else None)
        if d.mask_supersample > 1:
            sample.update(soft_masks(fine[d.mask_supersample], crop.cover, self.s_out))
        return sample

    # ---- pre-render ------------------------------------------------------------------------

    def base_box(self, row: int) -> tuple[np.ndarray, float, int, int]:
        """Base crop of a row: (centre (2,) px, side px, image size px, label size px) holding
        every DZI box the configured jitter can draw."""
        d = self.cfg.data
        x, y, w, h = self.index.bbox_visib[row]
        m = max(w, h)
        side = 2.0 * (d.dzi_shift * m + 0.5 * m * d.dzi_pad * (1 + d.dzi_scale)) * 1.02 + 2.0
        min_side = max(m * d.dzi_pad * (1 - d.dzi_scale), 1.0)
        img_size = int(math.ceil(min(self.s_in * side / min_side, side + 1)))
        lab_size = int(math.ceil(min(self.s_out * side / min_side, side + 1)))
        return np.array([x + w / 2, y + h / 2]), float(side), max(img_size, 8), max(lab_size, 8)

    def base_crop(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image (Si, Si, 3) uint8, code (Sl, Sl) int32, mask bits (Sl, Sl) uint8) of a row."""
        c, s, si, sl = self.base_box(row)
        img = _linear_crop(self.images.get(row), c, s, si)
        R, t, mapped = self._pose(row)
        lab = self.source.labels(row, c, s, sl, R, t, mapped)
        mask = (lab.amodal * lbl.MASK_BIT_AMODAL + lab.visib * lbl.MASK_BIT_VISIB).astype(np.uint8)
        return img, lab.code.astype(np.int32), mask

    def pre_render(self, n: int, workers: int = 1, progress: bool = True) -> None:
        """Crop ``n`` instances (seeded draw) with their labels into memory and sample from them
        (a :class:`PreRenderedSource`); see the module docstring."""
        from tqdm import tqdm

        rng = np.random.default_rng((self.seed, 7919))
        reps = int(math.ceil(n / len(self.index)))
        rows = np.concatenate([rng.permutation(len(self.index)) for _ in range(reps)])[:n]
        uniq = np.unique(rows)
        # anything not served by the cache (no cache, ZebraPoseSAT-moved poses, rows an `auto`
        # cache lacks) renders, and rendering must happen outside this process
        needs_gl = (not isinstance(self.source, CacheSource) or self.cfg.data.sym_aware_labels
                    or not all(self.source.holds(int(r)) for r in uniq))
        bar = tqdm(total=len(uniq), desc="pre-render", unit="crop", disable=not progress)
        results = {}
        if needs_gl:
            # in other processes: this one must stay free of GL contexts
            from symnet.render import map_in_fresh_processes

            chunks = np.array_split(uniq, max(1, min(len(uniq), 4 * max(1, workers))))
            for part in map_in_fresh_processes(_base_crops_worker, [(self, c.tolist()) for c in chunks], workers):
                results.update(part)
                bar.update(len(part))
        else:
            for r in uniq:
                results[int(r)] = self.base_crop(int(r))
                bar.update(1)
        bar.close()
        self.source = PreRenderedSource({int(r): BaseCrop(*results[int(r)], *self.base_box(int(r))) for r in uniq})
        self.sample_rows = rows
        self.images.free()


def _base_crops_worker(args) -> dict:
    dataset, rows = args
    return {int(r): dataset.base_crop(int(r)) for r in rows}


# --------------------------------------------------------------------------------------
# Entry point


@dataclass
class TrainData:
    """What training needs: ``dataset`` (torch Dataset of sample dicts), ``obj_ids`` (the run's
    objects, the order of ``obj_index``), ``objects`` ({obj_id: bop.ObjectModel} of the dataset's
    models), ``code_dir``, ``tables`` ({obj_id: CodeTable}), ``scheme``, ``bits`` (of the tables)."""

    dataset: TrainDataset
    obj_ids: list[int]
    objects: dict
    code_dir: Path
    tables: dict
    scheme: str = "symcode"
    bits: int = 16
    label_cache: Path | None = None


def _pre_render_workers(d: DataConfig) -> int:
    return int(d.num_workers) if d.num_workers > 0 else min(2, os.cpu_count() or 1)


def build_train_data(dataset_dir: str | os.PathLike, cfg: Config, *, progress: bool = True) -> TrainData:
    """Index ``cfg.data.split`` of a BOP dataset and build the training dataset (module docstring).

    Raises FileNotFoundError when the code tables are missing (telling the user to run
    ``symnet encode``) and ValueError for unusable settings.
    """
    root = Path(dataset_dir)
    d = cfg.data  # its enumerated fields (label_source, label_mode, scheme) were checked by symnet.config
    code_dir = Path(d.code_dir) if d.code_dir else lbl.default_code_dir(root, d.scheme)
    tables = lbl.load_code_tables(code_dir, d.obj_ids, dataset_dir=root, scheme=d.scheme)
    obj_ids = sorted(tables)
    table_bits = int(next(iter(tables.values())).bits)  # load_code_tables: all tables have the same bits
    objects = bop.load_object_models(bop.find_models_dir(root), obj_ids)
    index = build_index(root, d.split, obj_ids, float(d.visib_fract_min))
    cache_dir = None
    fingerprint = lbl.tables_fingerprint(tables, d.label_mode)
    if d.label_source in ("auto", "cache"):
        cand = lbl.labels_dir(root, d.split, d.scheme)
        info = lbl.read_labels_info(cand)
        if info is not None and info.get("fingerprint") == fingerprint:
            cache_dir = cand
        elif d.label_source == "cache":
            why = "is missing" if info is None else "was made from other code tables"
            raise FileNotFoundError(f"{cand}: the label cache {why}; run `symnet labels {root} --split {d.split} "
                                    f"--scheme {d.scheme}` (or set data.label_source=auto)")
    dataset = TrainDataset(root, d.split, index, tables, objects, obj_ids, cfg, cache_dir, table_bits)
    if d.pre_render > 0:
        dataset.pre_render(int(d.pre_render), workers=_pre_render_workers(d), progress=progress)
    return TrainData(dataset=dataset, obj_ids=obj_ids, objects=objects, code_dir=code_dir, tables=tables,
                     scheme=d.scheme, bits=table_bits, label_cache=cache_dir)


# the visible fraction of BOP 2019's test targets (bop_toolkit's visib_gt_min): the validation crops
# keep to it whatever data.visib_fract_min the training draws with, so that runs with another training
# filter are scored on the same crops
VAL_VISIB_FRACT_MIN = 0.1


def build_val_crops(dataset_dir: str | os.PathLike, cfg: Config, *, progress: bool = True,
                    box_jitter: tuple[float, float] = (0.0, 0.0),
                    code_dir: str | os.PathLike | None = None) -> list[dict]:
    """Fixed validation samples: ``cfg.train.val_crops`` instances of ``cfg.train.val_split`` (a
    seeded draw without repeats; all of them when the split has fewer) with a visible fraction of at
    least :data:`VAL_VISIB_FRACT_MIN` (not ``data.visib_fract_min``), each cropped at its GT
    visible box padded by ``data.dzi_pad`` with no augmentation, labels rendered at the GT pose.
    ``box_jitter`` (scale, shift): the boxes are jittered as ``geometry.dzi_box`` does in training,
    seeded by ``train.seed`` (a detector's imprecise boxes); default (0, 0), the GT boxes. Returns
    the sample dicts of docs/interfaces.md "A training sample"; the same dataset, config and
    jitter give the same crops. ``code_dir``: the code tables of the labels (default: as for
    training, ``data.code_dir`` or the dataset's own). Validating on another dataset than the
    training one, pass the training tables (``TrainData.code_dir``): ``symnet encode`` with
    another ``--seed`` may split an object's surface differently (obj 4 of the built-in objects:
    19% of its vertices get other codes), and the bits would be scored against another code book."""
    d = cfg.data
    scale, shift = (float(v) for v in box_jitter)
    if not (0.0 <= scale < 1.0 and 0.0 <= shift):
        raise ValueError(f"box_jitter: expected (scale in [0, 1), shift >= 0), got {box_jitter}")
    vcfg = replace(cfg, data={"split": cfg.train.val_split, "dzi_scale": scale, "dzi_shift": shift,
                              "visib_fract_min": VAL_VISIB_FRACT_MIN,
                              "color_aug": False, "occlusion_aug": 0.0, "background_aug": False,
                              "plain_background_p": 0.0, "code_supersample": 1, "mask_supersample": 1,
                              "label_source": "auto" if d.label_source == "cache" else d.label_source,
                              "pre_render": 0, **({"code_dir": str(code_dir)} if code_dir is not None else {})})
    data = build_train_data(dataset_dir, vcfg, progress=progress)
    n = min(int(cfg.train.val_crops), len(data.dataset.index))
    if n < 1:
        raise ValueError(f"train.val_crops must be >= 1, got {cfg.train.val_crops}")
    data.dataset.pre_render(n, workers=_pre_render_workers(d), progress=progress)
    return [data.dataset[i] for i in range(n)]


__all__ = ["TrainData", "TrainDataset", "build_train_data", "build_val_crops", "VAL_VISIB_FRACT_MIN", "make_sample",
           "code_centre_lut", "code_prefix_centres", "build_index", "nearest_crop", "Labels", "LabelSource", "RenderSource",
           "CacheSource", "PreRenderedSource", "BaseCrop", "disk_label_source", "Crop", "Augmentation",
           "ReplaceBackground", "PlainBackground", "Occlude", "ColorJitter", "RandomApply", "build_augmentations",
           "color_augment", "procedural_background"]
