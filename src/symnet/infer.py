"""Inference: detections (or GT boxes) in, a BOP 2019 results CSV out (``symnet predict``).

For every image, each detection is cropped to the square zoomed-in box the network was trained
on (:func:`symnet.geometry.dzi_box` without jitter), all crops of the image go through the
network as one batch, and the pose comes from one of two solvers:

* ``cpr`` (default): the network's own Correspondence-based Pose Regression head
  (allocentric rotation 6D + SITE translation, turned egocentric inside the model).
* ``epnp-ransac``: the predicted visible mask and code maps are turned into 2D-3D
  correspondences (each pixel's code -> the representative main vertex of its correspondence
  set, ``code_main_points``, or every member of the set) in original image pixels, solved
  with OpenCV ``solvePnPRansac(..., SOLVEPNP_EPNP)`` (inlier threshold: two output-map pixels
  in image pixels, at least 3 px) and refined with Levenberg-Marquardt on the inliers. A crop where PnP fails (too few correspondences, no consensus, a pose behind
  the camera) keeps the CPR pose with its score multiplied by :data:`FALLBACK_SCORE_FACTOR`
  (so the evaluation ranks it last) and is counted in the summary printed at the end.

GT boxes (``gt_boxes=True``): every GT instance of the target objects (from
``test_targets_bop19.json`` when the dataset has one, else every instance) with a non-empty
``bbox_visib`` becomes a detection with score 1 and time 0; instances with a low visible
fraction are kept (the evaluation decides what counts). ``box_noise`` jitters each box with a
seeded uniform shift of the centre and scale of the sides, both up to ``box_noise`` times the
box size.

Time per image (the CSV's ``time``) = the detector's time for that image + the pose time,
measured from the first crop to the last decoded pose (``torch.cuda.synchronize()`` around it
on CUDA), identical on every row of that image.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from symnet import bop
from symnet.config import config_from_dict
from symnet.geometry import crop_image, crop_to_image_px, dzi_box

FALLBACK_SCORE_FACTOR = 1e-3  # EPnP failure: the CPR pose, ranked below every PnP pose
SOLVERS = ("cpr", "epnp-ransac")
EPNP_REPROJ_MAP_PX = 2.0  # RANSAC inlier threshold in output-map pixels (scaled to image px)
EPNP_MIN_REPROJ_PX = 3.0


# --------------------------------------------------------------------------------------
# Detections


def gt_box_detections(dataset_dir: str | Path, split: str, obj_ids: list[int] | None = None,
                      box_noise: float = 0.0, seed: int = 0) -> list[bop.Detection]:
    """GT boxes of a split as detections (score 1, time 0), optionally jittered.

    Images and objects come from ``test_targets_bop19.json`` when the dataset has one (else
    every image and instance of ``scene_gt.json``); ``obj_ids`` restricts the objects. Boxes are
    ``bbox_visib`` [x, y, w, h] px; instances with an empty visible box are skipped. With
    ``box_noise`` = f > 0 the centre moves by U(-f, f) x (w, h) and each side is scaled by
    1 + U(-f, f) (numpy generator seeded with ``seed``).
    """
    ds = bop.BopDataset(dataset_dir)
    targets_path = ds.test_targets_path()
    wanted: dict[tuple[int, int], set[int]] | None = None
    if targets_path.is_file():
        wanted = defaultdict(set)
        for t in bop.load_test_targets(targets_path):
            wanted[(t["scene_id"], t["im_id"])].add(t["obj_id"])
    rng = np.random.default_rng(seed)
    out = []
    for g in bop.iter_gt_instances(ds, split):
        if wanted is not None and g.obj_id not in wanted.get((g.scene_id, g.im_id), ()):
            continue
        if (obj_ids is not None and g.obj_id not in obj_ids) or not g.has_visible_box:
            continue
        box = g.bbox_visib
        if box_noise > 0:
            x, y, w, h = box
            shift = rng.uniform(-box_noise, box_noise, 2) * (w, h)
            scale = 1.0 + rng.uniform(-box_noise, box_noise, 2)
            cx, cy = x + 0.5 * w + shift[0], y + 0.5 * h + shift[1]
            w, h = max(w * scale[0], 1.0), max(h * scale[1], 1.0)
            box = np.array([max(cx - 0.5 * w, 0.0), max(cy - 0.5 * h, 0.0), w, h])
        out.append(bop.Detection(g.scene_id, g.im_id, g.obj_id, box, 1.0, 0.0))
    return out


def _group_detections(dets: list[bop.Detection]) -> dict[tuple[int, int], list[bop.Detection]]:
    groups: dict[tuple[int, int], list[bop.Detection]] = defaultdict(list)
    for d in dets:
        groups[(d.scene_id, d.im_id)].append(d)
    return dict(sorted(groups.items()))


def _image_cameras(ds: bop.BopDataset, split: str, keys: list[tuple[int, int]],
                   source: str) -> dict[tuple[int, int], np.ndarray]:
    """K (3, 3) of every (scene, image); a missing scene or image raises naming it."""
    cams: dict[int, dict] = {}
    out = {}
    for scene_id, im_id in keys:
        if scene_id not in cams:
            path = ds.scene_dir(split, scene_id) / "scene_camera.json"
            if not path.is_file():
                raise bop.BopFormatError(
                    f"{source}: detections for scene {scene_id}, which split {split!r} of {ds.root} "
                    f"does not have (no {path})")
            cams[scene_id] = bop.load_scene_camera(path)
        if im_id not in cams[scene_id]:
            raise bop.BopFormatError(
                f"{source}: detections for scene {scene_id} image {im_id}, which split {split!r} "
                f"of {ds.root} does not have (not in scene_camera.json)")
        ds.rgb_path(split, scene_id, im_id)  # raises naming the missing image file
        out[(scene_id, im_id)] = cams[scene_id][im_id]["cam_K"]
    return out


# --------------------------------------------------------------------------------------
# Code maps -> correspondences -> EPnP


def decode_code_bits(probs: np.ndarray | torch.Tensor, threshold: float = 0.5) -> np.ndarray:
    """Per-bit probabilities (..., d, H, W) -> integer codes (..., H, W) int64.

    Bit k (k = 0 the coarsest) is ``probs[..., k, :, :] > threshold`` and has weight
    ``2 ** (d - 1 - k)`` (the bit order of the code tables).
    """
    if isinstance(probs, torch.Tensor):
        probs = probs.detach().float().cpu().numpy()
    bits = (np.asarray(probs) > threshold).astype(np.int64)
    d = bits.shape[-3]
    weights = (np.int64(1) << np.arange(d - 1, -1, -1, dtype=np.int64)).reshape(d, 1, 1)
    return (bits * weights).sum(axis=-3)


@dataclass
class CodeLookup:
    """Codes at ``bits`` bits -> 3D points (model frame, mm).

    values (C,) int64 sorted; main_points (C, 3) float64 one representative per code;
    offsets (C+1,) int64 and points (P, 3) float64: members of code ``values[i]`` are
    ``points[offsets[i]:offsets[i+1]]``.
    """

    bits: int
    values: np.ndarray
    main_points: np.ndarray
    offsets: np.ndarray
    points: np.ndarray


def code_lookup(table, bits: int | None = None) -> CodeLookup:
    """A :class:`CodeLookup` from a code table (``symnet.encoding.CodeTable``), optionally at
    fewer bits than the table's (codes truncated to their first ``bits`` bits; representatives
    become the member-count-weighted mean of the merged codes' representatives)."""
    table_bits = int(table.bits)
    bits = table_bits if bits is None else int(bits)
    if not 1 <= bits <= table_bits:
        raise ValueError(f"code table of object {int(table.obj_id)} has {table_bits} bits; "
                         f"cannot look up {bits}-bit codes")
    values = np.asarray(table.code_values, dtype=np.int64)
    offsets = np.asarray(table.code_point_offsets, dtype=np.int64)
    points = np.asarray(table.code_point_values, dtype=np.float64)
    main = np.asarray(table.code_main_points, dtype=np.float64)
    if bits == table_bits:
        return CodeLookup(bits, values, main, offsets, points)
    short = values >> (table_bits - bits)
    new_values, group = np.unique(short, return_inverse=True)
    counts = np.diff(offsets).astype(np.float64)
    weight_sum = np.bincount(group, weights=counts, minlength=len(new_values))
    new_main = np.stack([np.bincount(group, weights=main[:, j] * counts, minlength=len(new_values))
                         for j in range(3)], axis=1) / np.maximum(weight_sum, 1.0)[:, None]
    # members: the old codes are sorted, so merged codes' member ranges are contiguous
    first = np.searchsorted(short, new_values, side="left")
    new_offsets = np.append(offsets[first], offsets[-1])
    return CodeLookup(bits, new_values, new_main, new_offsets, points)


def correspondences_from_maps(mask: np.ndarray, codes: np.ndarray, lookup: CodeLookup,
                              box_center: np.ndarray, box_size: float, members: bool = False,
                              max_members: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences from one crop's predicted maps.

    mask (S, S) bool (visible pixels), codes (S, S) int (codes at ``lookup.bits`` bits),
    the crop's square box (centre (2,) px, side px in the original image). Returns
    ``(pts_2d (N, 2) float64 image px, pts_3d (N, 3) float64 model mm)``; pixels whose code is
    not in the table are dropped. ``members=True``: one correspondence per member of the
    pixel's correspondence set (up to ``max_members`` evenly spaced members per pixel) instead
    of the main-vertex representative.
    """
    S = mask.shape[0]
    v, u = np.nonzero(mask)
    c = np.asarray(codes)[v, u].astype(np.int64)
    idx = np.searchsorted(lookup.values, c)
    idx_c = np.minimum(idx, len(lookup.values) - 1)
    known = (idx < len(lookup.values)) & (lookup.values[idx_c] == c)
    u, v, idx = u[known], v[known], idx_c[known]
    uv = crop_to_image_px(np.stack([u, v], axis=1), box_center, box_size, S)
    if not members:
        return uv, lookup.main_points[idx]
    start = lookup.offsets[idx]
    count = lookup.offsets[idx + 1] - start
    m = np.minimum(count, max_members)
    pix = np.repeat(np.arange(len(idx)), m)
    # position j of each repeated pixel within its group: 0..m-1
    j = np.arange(len(pix)) - np.repeat(np.cumsum(m) - m, m)
    member = start[pix] + (j * count[pix]) // m[pix]
    return uv[pix], lookup.points[member]


def solve_epnp_ransac(pts_2d: np.ndarray, pts_3d: np.ndarray, K: np.ndarray,
                      reproj_error_px: float = 3.0, iterations: int = 150,
                      refine: bool = True, min_points: int = 6,
                      seed: int = 0) -> tuple[bool, np.ndarray, np.ndarray, int]:
    """EPnP inside RANSAC (OpenCV), then LM refinement on the inliers.

    pts_2d (N, 2) image px, pts_3d (N, 3) model mm, K (3, 3). Returns ``(ok, R (3,3), t_mm (3,),
    n_inliers)``; ``ok`` is False with too few points, no consensus, or a pose behind the camera.
    """
    import cv2

    eye, zero = np.eye(3), np.zeros(3)
    if len(pts_2d) < min_points:
        return False, eye, zero, 0
    obj = np.ascontiguousarray(pts_3d, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pts_2d, dtype=np.float64).reshape(-1, 1, 2)
    Kd = np.asarray(K, dtype=np.float64)
    cv2.setRNGSeed(seed)  # RANSAC sampling: deterministic results
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, Kd, None, iterationsCount=iterations, reprojectionError=reproj_error_px,
            confidence=0.99, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return False, eye, zero, 0
    if not ok or inliers is None or len(inliers) < min_points:
        return False, eye, zero, 0 if inliers is None else len(inliers)
    inl = inliers.reshape(-1)
    if refine:
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], Kd, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or t[2] <= 0:
        return False, eye, zero, len(inl)
    return True, R, t, len(inl)


# --------------------------------------------------------------------------------------
# predict


def _resolve_code_dir(meta: dict, dataset_dir: Path) -> Path | None:
    cands = []
    if meta.get("code_dir"):
        p = Path(meta["code_dir"])
        cands += [p, dataset_dir / p] if not p.is_absolute() else [p]
    cands.append(dataset_dir / str(meta.get("scheme") or "symcode"))
    for c in cands:
        if c.is_dir():
            return c
    return None


def _device(device: str) -> torch.device:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return torch.device(device)


def predict(checkpoint: str | Path, dataset_dir: str | Path, split: str | None = None,
            detections: str | Path | None = None, gt_boxes: bool = False, box_noise: float = 0.0,
            out: str | Path = "results.csv", solver: str = "cpr", batch: int = 32,
            device: str = "cpu", members: bool = False, box_seed: int = 0,
            progress: bool = True, stats: dict | None = None) -> Path:
    """Pose estimates for detections (or GT boxes) of a BOP split -> BOP results CSV ``out``.

    ``detections``: BOP default-detections JSON; or ``gt_boxes=True`` (see
    :func:`gt_box_detections`, jitter ``box_noise``, seed ``box_seed``). ``split`` defaults to
    the dataset's test split. Detections of objects the checkpoint does not know are dropped
    with one warning; none left raises. ``solver``: ``cpr`` | ``epnp-ransac`` (``members``:
    use every member of each code's correspondence set instead of its main vertex).
    Returns the path of the CSV written; ``stats`` (a dict, if given) receives ``images``,
    ``crops``, ``fallbacks`` (EPnP failures given the CPR pose), ``pose_s`` (summed pose time).
    """
    from symnet.train import load_checkpoint

    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if (detections is None) == (not gt_boxes):
        raise ValueError("give exactly one of detections=FILE or gt_boxes=True")
    dataset_dir = Path(dataset_dir)
    ds = bop.BopDataset(dataset_dir)
    split = split or ds.find_split("test")
    ds.split_dir(split)
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"{checkpoint}: checkpoint not found")
    dev = _device(device)

    if gt_boxes:
        dets = gt_box_detections(dataset_dir, split, box_noise=box_noise, seed=box_seed)
        source = f"GT boxes of {dataset_dir / split}"
        if not dets:
            raise ValueError(f"{source}: no GT instance with a visible box")
    else:
        dets = bop.load_detections(detections)
        source = str(detections)
        if not dets:
            raise ValueError(f"{detections}: the detections file is empty (no detections to estimate poses for)")

    model, meta = load_checkpoint(checkpoint, dev)
    model.eval()
    cfg = config_from_dict(meta["config"], source=str(checkpoint))
    known = [int(o) for o in meta["obj_ids"]]
    obj_index = {o: i for i, o in enumerate(known)}
    unknown = sorted({d.obj_id for d in dets} - set(known))
    if unknown:
        kept = [d for d in dets if d.obj_id in obj_index]
        if not kept:
            raise ValueError(f"{checkpoint}: the checkpoint knows objects {known}, but the detections "
                             f"({source}) are only for objects {unknown}")
        warnings.warn(f"{source}: {len(dets) - len(kept)} detections of objects {unknown} skipped "
                      f"(the checkpoint knows only {known})", stacklevel=2)
        dets = kept

    groups = _group_detections(dets)
    cams = _image_cameras(ds, split, list(groups), source)

    lookups: dict[int, CodeLookup] = {}
    if solver == "epnp-ransac":
        from symnet.encoding import load_code_table

        code_dir = _resolve_code_dir(meta, dataset_dir)
        if code_dir is None:
            raise FileNotFoundError(f"{checkpoint}: code tables not found (code_dir {meta.get('code_dir')!r}, "
                                    f"nor {dataset_dir / str(meta.get('scheme') or 'symcode')}); "
                                    f"--solver epnp-ransac needs them")
        used = sorted({d.obj_id for d in dets})
        for o in used:
            lookups[o] = code_lookup(load_code_table(code_dir / f"obj_{o:06d}.npz"), int(meta.get("bits") or cfg.model.bits))

    S_in = cfg.model.input_size
    pad = cfg.data.dzi_pad
    estimates: list[bop.PoseEstimate] = []
    n_fallback = 0
    n_crops = 0
    pose_s_total = 0.0
    from tqdm import tqdm

    bar = tqdm(groups.items(), total=len(groups), unit="img", desc=f"predict ({solver})",
               disable=not progress, mininterval=1.0, file=sys.stderr)
    with torch.inference_mode():
        for (scene_id, im_id), im_dets in bar:
            image = bop.load_image(ds.rgb_path(split, scene_id, im_id))
            K = cams[(scene_id, im_id)]
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t0 = time.perf_counter()
            poses: list[tuple[np.ndarray, np.ndarray, float]] = []
            for b0 in range(0, len(im_dets), batch):
                chunk = im_dets[b0:b0 + batch]
                boxes = [dzi_box(d.bbox_xywh, None, pad=pad) for d in chunk]
                crops = np.stack([crop_image(image, c, s, S_in) for c, s in boxes])
                x = torch.from_numpy(crops).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
                centers = torch.tensor(np.stack([c for c, _ in boxes]), dtype=torch.float32, device=dev)
                sizes = torch.tensor([s for _, s in boxes], dtype=torch.float32, device=dev)
                Ks = torch.tensor(K, dtype=torch.float32, device=dev).expand(len(chunk), 3, 3).contiguous()
                oi = torch.tensor([obj_index[d.obj_id] for d in chunk], dtype=torch.int64, device=dev)
                pred = model(x, oi, centers, sizes, Ks)
                R_cpr = pred["R"].double().cpu().numpy()
                t_cpr = pred["t_mm"].double().cpu().numpy()
                if solver == "cpr":
                    poses += [(R_cpr[i], t_cpr[i], d.score) for i, d in enumerate(chunk)]
                    continue
                mask = (pred["mask_visib_logits"][:, 0] > 0).cpu().numpy()
                codes = decode_code_bits(torch.sigmoid(pred["code_logits"]))
                for i, d in enumerate(chunk):
                    p2, p3 = correspondences_from_maps(mask[i], codes[i], lookups[d.obj_id],
                                                       boxes[i][0], boxes[i][1], members=members)
                    # inlier threshold: 2 output-map pixels in the image (a map pixel covers
                    # box_size / S_out image pixels), at least EPNP_MIN_REPROJ_PX
                    reproj = max(EPNP_MIN_REPROJ_PX, EPNP_REPROJ_MAP_PX * boxes[i][1] / mask.shape[-1])
                    ok, R, t, _ = solve_epnp_ransac(p2, p3, K, reproj_error_px=reproj)
                    if ok:
                        poses.append((R, t, d.score))
                    else:
                        n_fallback += 1
                        poses.append((R_cpr[i], t_cpr[i], d.score * FALLBACK_SCORE_FACTOR))
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            pose_time = time.perf_counter() - t0
            pose_s_total += pose_time
            im_time = max(d.time_s for d in im_dets) + pose_time
            n_crops += len(im_dets)
            for d, (R, t, score) in zip(im_dets, poses):
                estimates.append(bop.PoseEstimate(scene_id, im_id, d.obj_id, float(score), R, t, im_time))
    bar.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    bop.save_results_csv(out, estimates)
    if stats is not None:
        stats.update(images=len(groups), crops=n_crops, fallbacks=n_fallback, pose_s=pose_s_total)
    if solver == "epnp-ransac":
        print(f"epnp-ransac: {n_fallback} of {n_crops} crops fell back to the CPR pose "
              f"(score x {FALLBACK_SCORE_FACTOR:g})", file=sys.stderr)
    return out


__all__ = ["predict", "gt_box_detections", "decode_code_bits", "code_lookup", "CodeLookup",
           "correspondences_from_maps", "solve_epnp_ransac", "FALLBACK_SCORE_FACTOR"]
