"""Inference: detections (or GT boxes) in, a BOP 2019 results CSV out (``symnet predict``).

:class:`Predictor` is the part that does the work: :meth:`Predictor.from_checkpoint` loads a
checkpoint once and :meth:`Predictor.predict` turns one image (an RGB array), its K and its
detections into :class:`~symnet.bop.PoseEstimate` s, with no file I/O. :func:`predict` walks a
BOP split with it; :func:`predict_images` a folder of a user's own images with one camera
(``symnet predict --images DIR --camera K.json --boxes BOXES.json``).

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
  the camera) gets no estimate, which the BOP evaluation scores as a miss, and is counted in
  the summary printed at the end. (It used to keep the CPR pose at a thousandth of its score;
  with GT boxes a target has no other estimate, so the EPnP-RANSAC figures then carried CPR's
  poses for 2-8% of the crops: BENCHMARKS.md "EPnP-RANSAC's figures carried CPR's poses".)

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
from symnet.bop import BopFormatError
from symnet.geometry import crop_image, crop_to_image_px, dzi_box, project_points, transform_points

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
    The inliers are counted again, over all points, at the pose OpenCV returns: its last step
    refits EPnP to the whole consensus set, which on near-degenerate sets (the coarse codes' few
    cell centres) can land 1e7-1e59 mm away with its inliers 30-4,000 px off; such a pose has no
    consensus and fails (BENCHMARKS.md "EPnP-RANSAC's figures carried CPR's poses").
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
    inl = np.flatnonzero(_reprojection_error_px(obj, img, Kd, rvec, tvec) <= reproj_error_px)
    if len(inl) < min_points:
        return False, eye, zero, len(inl)
    if refine:
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], Kd, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or t[2] <= 0:
        return False, eye, zero, len(inl)
    return True, R, t, len(inl)


def _reprojection_error_px(obj: np.ndarray, img: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                           tvec: np.ndarray) -> np.ndarray:
    """(N,) image distance in px between ``img`` (N, 1, 2) and ``obj`` (N, 1, 3) mm projected at
    the pose ``rvec``, ``tvec`` (OpenCV's, mm) through ``K``; inf where a point is not in front
    of the camera or the projection is not finite."""
    import cv2

    cam = transform_points(obj.reshape(-1, 3), cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).reshape(3))
    with np.errstate(all="ignore"):
        err = np.linalg.norm(project_points(cam, K) - img.reshape(-1, 2), axis=1)
    return np.where((cam[:, 2] > 0) & np.isfinite(err), err, np.inf)


# --------------------------------------------------------------------------------------
# predict


def _resolve_code_dir(meta: dict, dataset_dir: Path | None, code_dir: Path | None = None) -> Path | None:
    """The code-table folder of a checkpoint: ``code_dir`` if given, else the checkpoint's
    ``code_dir`` (as is, or inside ``dataset_dir``), else ``dataset_dir/<scheme>``."""
    cands = [Path(code_dir)] if code_dir is not None else []
    if meta.get("code_dir"):
        p = Path(meta["code_dir"])
        cands += [p, dataset_dir / p] if not p.is_absolute() and dataset_dir is not None else [p]
    if dataset_dir is not None:
        cands.append(dataset_dir / str(meta.get("scheme") or "symcode"))
    for c in cands:
        if c.is_dir():
            return c
    return None


def _device(device: str | torch.device) -> torch.device:
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    try:
        return torch.device(device)
    except RuntimeError:
        raise ValueError(f"device {device!r}: expected cpu, cuda or cuda:N (a torch device)") from None


def _check_solver(solver: str, batch: int) -> None:
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")


@dataclass
class ImagePrediction:
    """What :meth:`Predictor.predict_image` returns for one image: one estimate per detection
    (same order) but those where EPnP-RANSAC failed, their number, and the pose time (s)."""

    estimates: list[bop.PoseEstimate]
    epnp_failures: int
    pose_s: float


class Predictor:
    """A checkpoint loaded once, turning (image, K, detections) into poses.

    :meth:`from_checkpoint` loads the network (eval mode on ``device``); :meth:`predict` is pure
    (arrays in, poses out: no file is read but the code tables ``epnp-ransac`` needs, loaded once
    per object, and nothing is written or printed).
    """

    def __init__(self, model: torch.nn.Module, meta: dict, device: torch.device, *, solver: str = "cpr",
                 batch: int = 32, members: bool = False, code_dir: Path | None = None,
                 source: str = "checkpoint"):
        _check_solver(solver, batch)
        self.model, self.meta, self.device = model, meta, device
        self.cfg = meta["cfg"]
        self.solver, self.batch, self.members = solver, int(batch), members
        self.code_dir, self.source = code_dir, source
        self.obj_ids = [int(o) for o in meta["obj_ids"]]
        self._obj_index = {o: i for i, o in enumerate(self.obj_ids)}
        self._lookups: dict[int, CodeLookup] = {}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", *, solver: str = "cpr",
                        batch: int = 32, members: bool = False, code_dir: str | Path | None = None,
                        dataset_dir: str | Path | None = None) -> Predictor:
        """Load ``path`` (a ``symnet train`` checkpoint) once. ``solver``: ``cpr`` | ``epnp-ransac``
        (``members``: every member of each code's correspondence set instead of its main vertex);
        ``epnp-ransac`` needs the code tables: ``code_dir``, else the checkpoint's, else
        ``dataset_dir/<scheme>``."""
        from symnet.train import load_checkpoint

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: checkpoint not found")
        dev = _device(device)
        model, meta = load_checkpoint(path, dev)
        found = None
        if solver == "epnp-ransac":
            ds_dir = Path(dataset_dir) if dataset_dir is not None else None
            found = _resolve_code_dir(meta, ds_dir, Path(code_dir) if code_dir is not None else None)
            if found is None:
                nor = f", nor {ds_dir / str(meta.get('scheme') or 'symcode')}" if ds_dir is not None else ""
                raise FileNotFoundError(f"{path}: code tables not found (code_dir {meta.get('code_dir')!r}"
                                        f"{nor}); --solver epnp-ransac needs them")
        return cls(model, meta, dev, solver=solver, batch=batch, members=members, code_dir=found,
                   source=str(path))

    def known_detections(self, dets: list[bop.Detection], source: str) -> list[bop.Detection]:
        """``dets`` of the objects the checkpoint knows; the others are dropped with one warning
        (none left raises ValueError)."""
        unknown = sorted({d.obj_id for d in dets} - set(self.obj_ids))
        if not unknown:
            return dets
        kept = [d for d in dets if d.obj_id in self._obj_index]
        if not kept:
            raise ValueError(f"{self.source}: the checkpoint knows objects {self.obj_ids}, but the detections "
                             f"({source}) are only for objects {unknown}")
        warnings.warn(f"{source}: {len(dets) - len(kept)} detections of objects {unknown} skipped "
                      f"(the checkpoint knows only {self.obj_ids})", stacklevel=3)
        return kept

    def load_lookups(self, obj_ids: list[int]) -> None:
        """Load the code tables ``epnp-ransac`` needs for ``obj_ids`` (once per object)."""
        if self.solver != "epnp-ransac":
            return
        from symnet.encoding import load_code_table

        bits = int(self.meta.get("bits") or self.cfg.model.bits)
        for o in sorted(set(obj_ids) - set(self._lookups)):
            self._lookups[o] = code_lookup(load_code_table(self.code_dir / f"obj_{o:06d}.npz"), bits)

    def _network(self, image: np.ndarray, K: np.ndarray, chunk: list[bop.Detection]):
        """One batch of crops through the network: (boxes, prediction dict)."""
        boxes = [dzi_box(d.bbox_xywh, None, pad=self.cfg.data.dzi_pad) for d in chunk]
        S_in, dev = self.cfg.model.input_size, self.device
        crops = np.stack([crop_image(image, c, s, S_in) for c, s in boxes])
        x = torch.from_numpy(crops).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
        centers = torch.tensor(np.stack([c for c, _ in boxes]), dtype=torch.float32, device=dev)
        sizes = torch.tensor([s for _, s in boxes], dtype=torch.float32, device=dev)
        Ks = torch.tensor(K, dtype=torch.float32, device=dev).expand(len(chunk), 3, 3).contiguous()
        oi = torch.tensor([self._obj_index[d.obj_id] for d in chunk], dtype=torch.int64, device=dev)
        return boxes, self.model(x, oi, centers, sizes, Ks)

    def _epnp_poses(self, pred: dict, boxes: list, K: np.ndarray,
                    chunk: list[bop.Detection]) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """EPnP-RANSAC poses ``(R, t_mm)`` of one batch, None where it fails."""
        mask = (pred["mask_visib_logits"][:, 0] > 0).cpu().numpy()
        codes = decode_code_bits(torch.sigmoid(pred["code_logits"]))
        poses = []
        for i, d in enumerate(chunk):
            p2, p3 = correspondences_from_maps(mask[i], codes[i], self._lookups[d.obj_id],
                                               boxes[i][0], boxes[i][1], members=self.members)
            # inlier threshold: 2 output-map pixels in the image (a map pixel covers
            # box_size / S_out image pixels), at least EPNP_MIN_REPROJ_PX
            reproj = max(EPNP_MIN_REPROJ_PX, EPNP_REPROJ_MAP_PX * boxes[i][1] / mask.shape[-1])
            ok, R, t, _ = solve_epnp_ransac(p2, p3, K, reproj_error_px=reproj)
            poses.append((R, t) if ok else None)
        return poses

    def predict_image(self, image: np.ndarray, K: np.ndarray, detections: list[bop.Detection],
                      source: str | None = None) -> ImagePrediction:
        """:meth:`predict` with the number of EPnP failures and the pose time; ``source`` (the
        detections' file) names a bad box's origin."""
        _check_image_input(image, K, detections, source)
        unknown = sorted({d.obj_id for d in detections if d.obj_id not in self._obj_index})
        if unknown:
            raise ValueError(f"{self.source}: the checkpoint does not know objects {unknown} "
                             f"(it knows {self.obj_ids})")
        self.load_lookups([d.obj_id for d in detections])
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0 = time.perf_counter()
        poses: list[tuple[np.ndarray, np.ndarray] | None] = []
        with torch.inference_mode():
            for b0 in range(0, len(detections), self.batch):
                chunk = detections[b0:b0 + self.batch]
                boxes, pred = self._network(image, K, chunk)
                if self.solver == "cpr":
                    R_cpr = pred["R"].double().cpu().numpy()
                    t_cpr = pred["t_mm"].double().cpu().numpy()
                    poses += list(zip(R_cpr, t_cpr))
                else:
                    poses += self._epnp_poses(pred, boxes, K, chunk)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        pose_s = time.perf_counter() - t0
        im_time = (max(d.time_s for d in detections) + pose_s) if detections else pose_s
        ests = [bop.PoseEstimate(d.scene_id, d.im_id, d.obj_id, float(d.score), pose[0], pose[1], im_time)
                for d, pose in zip(detections, poses) if pose is not None]
        return ImagePrediction(ests, sum(pose is None for pose in poses), pose_s)

    def predict(self, image: np.ndarray, K: np.ndarray, detections: list[bop.Detection]) -> list[bop.PoseEstimate]:
        """Poses of the ``detections`` of one image, one :class:`~symnet.bop.PoseEstimate` each (same
        order, ids and score from the detection; time = the image's detector time + pose time),
        but none for a detection where ``epnp-ransac`` fails (the BOP evaluation counts a miss).

        image (H, W, 3) uint8 RGB; K (3, 3) its intrinsics; every detection (box [x, y, w, h] px) is
        cropped to the training's zoomed-in box and all crops go through the network in batches of
        ``batch``. Objects the checkpoint does not know raise ValueError.
        """
        return self.predict_image(image, K, detections).estimates


def _run(predictor: Predictor, items, n_images: int, out: str | Path, progress: bool,
         stats: dict | None, source: str) -> Path:
    """Predict every ``(detections, image loader, K)`` of ``items`` and write the CSV ``out``."""
    from tqdm import tqdm

    estimates: list[bop.PoseEstimate] = []
    n_failed = n_crops = 0
    pose_s_total = 0.0
    bar = tqdm(items, total=n_images, unit="img", desc=f"predict ({predictor.solver})",
               disable=not progress, mininterval=1.0, file=sys.stderr)
    for im_dets, load_image, K in bar:
        res = predictor.predict_image(load_image(), K, im_dets, source)
        estimates += res.estimates
        n_failed += res.epnp_failures
        pose_s_total += res.pose_s
        n_crops += len(im_dets)
    bar.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    bop.save_results_csv(out, estimates)
    if stats is not None:
        stats.update(images=n_images, crops=n_crops, epnp_failures=n_failed, pose_s=pose_s_total)
    if predictor.solver == "epnp-ransac":
        print(f"epnp-ransac: no pose for {n_failed} of {n_crops} crops (too few correspondences "
              f"or inliers, or behind the camera); BOP scores them as misses", file=sys.stderr)
    return out


def _check_args(solver: str, batch: int, n_sources: int, what: str, code_dir: str | Path | None,
                members: bool) -> None:
    _check_solver(solver, batch)
    if n_sources != 1:
        raise ValueError(f"give exactly one of {what}")
    if solver != "epnp-ransac" and (code_dir is not None or members):
        # cpr reads no code table: a --code-dir given with it was ignored without a word
        raise ValueError(f"code_dir (--code-dir) and members are for solver 'epnp-ransac'; solver {solver!r} "
                         f"uses no code tables")


def predict(checkpoint: str | Path, dataset_dir: str | Path, split: str | None = None,
            detections: str | Path | None = None, gt_boxes: bool = False, box_noise: float = 0.0,
            out: str | Path = "results.csv", solver: str = "cpr", batch: int = 32,
            device: str = "cpu", members: bool = False, box_seed: int = 0,
            progress: bool = True, stats: dict | None = None, code_dir: str | Path | None = None) -> Path:
    """Pose estimates for detections (or GT boxes) of a BOP split -> BOP results CSV ``out``.

    ``detections``: BOP default-detections JSON; or ``gt_boxes=True`` (see
    :func:`gt_box_detections`, jitter ``box_noise``, seed ``box_seed``). ``split`` defaults to
    the dataset's test split. Detections of objects the checkpoint does not know are dropped
    with one warning; none left raises. ``solver``: ``cpr`` | ``epnp-ransac`` (``members``:
    use every member of each code's correspondence set instead of its main vertex; ``code_dir``:
    its code tables when not the checkpoint's nor ``DATASET/<scheme>``). The checkpoint is
    loaded once (:class:`Predictor`) and called image by image.
    Returns the path of the CSV written; ``stats`` (a dict, if given) receives ``images``,
    ``crops``, ``epnp_failures`` (crops given no pose), ``pose_s`` (summed pose time).
    """
    _check_args(solver, batch, int(detections is not None) + int(bool(gt_boxes)),
                "detections=FILE or gt_boxes=True", code_dir, members)
    if not (np.isfinite(box_noise) and box_noise >= 0):
        raise ValueError(f"box_noise must be a finite fraction >= 0, got {box_noise}")
    if box_noise > 0 and not gt_boxes:
        raise ValueError("box_noise jitters the GT boxes: it needs gt_boxes=True (--gt-boxes)")
    bop.check_output_file(out)
    dataset_dir = Path(dataset_dir)
    ds = bop.BopDataset(dataset_dir)
    split = split or ds.find_split("test")
    ds.split_dir(split)
    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"{checkpoint}: checkpoint not found")
    _device(device)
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
    predictor = Predictor.from_checkpoint(checkpoint, device, solver=solver, batch=batch, members=members,
                                          code_dir=code_dir, dataset_dir=dataset_dir)
    dets = predictor.known_detections(dets, source)
    groups = _group_detections(dets)
    cams = ds.image_cameras(split, list(groups), source, "detections")
    predictor.load_lookups([d.obj_id for d in dets])
    items = ((im_dets, lambda k=key: bop.load_image(ds.rgb_path(split, *k)), cams[key])
             for key, im_dets in groups.items())
    return _run(predictor, items, len(groups), out, progress, stats, source)


# --------------------------------------------------------------------------------------
# A user's own images


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _check_image_input(image: np.ndarray, K: np.ndarray, detections: list[bop.Detection],
                       source: str | None = None) -> None:
    """ValueError unless image is (H, W, 3) uint8, K a pinhole (3, 3) (:func:`symnet.bop.check_camera_K`)
    whose principal point lies inside the image, and every detection's box [x, y, w, h] (px) finite, of
    positive size, overlapping the image, its score finite (a bad one named with ``source``, its file)."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"image: expected an (H, W, 3) uint8 RGB array (symnet.bop.load_image), got {got}")
    if np.shape(K) != (3, 3):
        raise ValueError(f"K: expected a (3, 3) camera matrix, got shape {np.shape(K)}")
    bop.check_camera_K("K", "argument", K)
    h, w = image.shape[:2]
    cx, cy = float(K[0][2]), float(K[1][2])
    if not (0.0 < cx < w and 0.0 < cy < h):
        # a K made for another resolution (a 1920x1080 calibration on 640x480 frames): every pose would
        # be off by the scale, with no error anywhere else
        ids = f" (scene {detections[0].scene_id}, image {detections[0].im_id})" if detections else ""
        raise ValueError(f"K{ids}: principal point ({cx:g}, {cy:g}) px lies outside the {w}x{h} image; "
                         "expected the intrinsics of this image's resolution")
    for i, d in enumerate(detections):
        x, y, bw, bh = (float(v) for v in d.bbox_xywh)
        # i counts this image's detections, not the file's: say so, and name the file
        where = (f"{source + ': ' if source else ''}detection {i} of scene {d.scene_id} image {d.im_id} "
                 f"(obj {d.obj_id})")
        if not (np.isfinite([x, y, bw, bh]).all() and bw > 0 and bh > 0):
            raise ValueError(f"{where}: bbox [x, y, w, h] must be finite with w, h > 0, got {[x, y, bw, bh]}")
        if x >= w or y >= h or x + bw <= 0 or y + bh <= 0:
            raise ValueError(f"{where}: bbox {[x, y, bw, bh]} lies outside the {w}x{h} image")
        if not np.isfinite(d.score):
            raise ValueError(f"{where}: score must be finite, got {d.score}")


def load_camera(path: str | Path) -> np.ndarray:
    """K (3, 3) float64 from a camera JSON: ``{"cam_K": [9 numbers, row-major]}`` or BOP's
    ``camera.json`` ``{"fx", "fy", "cx", "cy", ...}`` (px)."""
    path = Path(path)
    raw = bop._load_json(path)
    if isinstance(raw, dict) and "cam_K" in raw:
        return bop.check_camera_K(path, "camera", bop._array(path, "camera", raw["cam_K"], 9, "cam_K"))
    if isinstance(raw, dict) and all(k in raw for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = bop._array(path, "camera", [raw[k] for k in ("fx", "fy", "cx", "cy")], 4, "fx, fy, cx, cy")
        return bop.check_camera_K(path, "camera (fx, fy, cx, cy)", np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
    raise BopFormatError(f"{path}: expected {{\"cam_K\": [9 numbers]}} or {{\"fx\", \"fy\", \"cx\", \"cy\"}}")


def list_images(images_dir: str | Path) -> dict[int, Path]:
    """``{im_id: path}`` of the images of a folder (sorted by name): ``im_id`` is the file stem
    when every stem is an integer (BOP style ``000123.png``), else the position (0, 1, ...)."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise BopFormatError(f"{images_dir}: image folder not found")
    paths = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise BopFormatError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    if all(p.stem.isdigit() for p in paths) and len({int(p.stem) for p in paths}) == len(paths):
        return {int(p.stem): p for p in paths}
    return dict(enumerate(paths))


def load_boxes(path: str | Path, images: dict[int, Path], scene_id: int = 0) -> list[bop.Detection]:
    """Detections from a boxes JSON keyed by image file name:
    ``{"NAME.png": [{"obj_id": int, "bbox": [x, y, w, h] px, "score": float (default 1)}, ...]}``."""
    path = Path(path)
    raw = bop._load_json(path)
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected a JSON object {{image file name: [boxes]}}")
    ids = {p.name: i for i, p in images.items()}
    out = []
    for name, boxes in raw.items():
        if name not in ids:
            raise BopFormatError(f"{path}: image {name!r} is not in the image folder")
        if not isinstance(boxes, list):
            raise BopFormatError(f"{path}: image {name!r}: expected a list of boxes")
        for i, b in enumerate(boxes):
            where = f"image {name!r}, box {i}"
            if not isinstance(b, dict) or set(b) - {"obj_id", "bbox", "score"}:
                extra = sorted(set(b) - {"obj_id", "bbox", "score"}) if isinstance(b, dict) else None
                raise BopFormatError(f"{path}: {where}: expected {{\"obj_id\", \"bbox\", [\"score\"]}}"
                                     + (f", got unknown keys {extra}" if extra else f", got {type(b).__name__}"))
            bbox = bop._array(path, where, bop._get(path, where, b, "bbox"), 4, "bbox")
            if bbox[2] <= 0 or bbox[3] <= 0:
                raise BopFormatError(f"{path}: {where}: bbox [x, y, w, h] must have positive w and h")
            out.append(bop.Detection(scene_id, ids[name], bop.int_field(path, where, b, "obj_id"), bbox,
                                     bop.number_field(path, where, b, "score", 1.0), 0.0))
    return out


def predict_images(checkpoint: str | Path, images_dir: str | Path, camera: str | Path,
                   detections: str | Path | None = None, boxes: str | Path | None = None,
                   out: str | Path = "results.csv", solver: str = "cpr", batch: int = 32,
                   device: str = "cpu", members: bool = False, code_dir: str | Path | None = None,
                   scene_id: int = 0, progress: bool = True, stats: dict | None = None) -> Path:
    """Poses in a user's own images (not a BOP dataset) -> BOP results CSV ``out``.

    ``images_dir``: RGB images (ids: :func:`list_images`); ``camera``: one K for all of them
    (:func:`load_camera`); the objects' boxes from ``detections`` (BOP detections JSON with
    ``scene_id`` = ``scene_id`` and ``image_id`` = the image's id) or ``boxes`` (:func:`load_boxes`,
    keyed by file name). The CSV rows have ``scene_id`` and the image ids. ``code_dir``: the code
    tables for ``epnp-ransac`` when the checkpoint's are elsewhere. Other arguments as in :func:`predict`.
    """
    _check_args(solver, batch, int(detections is not None) + int(boxes is not None),
                "detections=FILE or boxes=FILE", code_dir, members)
    bop.check_output_file(out)
    images = list_images(images_dir)
    K = load_camera(camera)
    if boxes is not None:
        dets, source = load_boxes(boxes, images, scene_id), str(boxes)
    else:
        dets, source = bop.load_detections(detections), str(detections)
    if not dets:
        raise ValueError(f"{source}: no detections to estimate poses for")
    missing = sorted({(d.scene_id, d.im_id) for d in dets if d.scene_id != scene_id or d.im_id not in images})
    if missing:
        raise BopFormatError(f"{source}: detections for (scene, image) {missing[:5]}, which {images_dir} "
                             f"does not have (scene {scene_id}, images {sorted(images)[:5]} ...)")
    predictor = Predictor.from_checkpoint(checkpoint, device, solver=solver, batch=batch, members=members,
                                          code_dir=code_dir)
    groups = _group_detections(predictor.known_detections(dets, source))
    items = ((im_dets, lambda k=key: bop.load_image(images[k[1]]), K) for key, im_dets in groups.items())
    return _run(predictor, items, len(groups), out, progress, stats, source)


__all__ = ["predict", "predict_images", "Predictor", "ImagePrediction", "gt_box_detections", "load_camera",
           "list_images", "load_boxes", "decode_code_bits", "code_lookup", "CodeLookup",
           "correspondences_from_maps", "solve_epnp_ransac"]
