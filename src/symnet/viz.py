"""Pictures (``symnet viz code``, ``symnet viz overlay``), written as PNGs with matplotlib (Agg).

* :func:`viz_code` (the paper's Figs. 1, 7, 9): each object's densified mesh from several
  views coloured by its code and by its per-vertex symmetry class, and per-bit code maps of
  training crops beside the crop image.
* :func:`viz_overlay` (the paper's Fig. 8): estimated poses drawn over test images as a shaded
  render blended in plus its contour, the GT poses drawn the same way beside them.

Code colours are exact: every pixel takes the code of the face vertex with the largest
barycentric weight (from the renderer's triangle id and barycentrics), never an
interpolation between codes.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from symnet import bop
from symnet.geometry import crop_camera, crop_image, dzi_box, project_points

SYM_CLASS_NAMES = ("none", "continuous", "discrete", "n-fold")
SYM_CLASS_COLORS = np.array([[0.75, 0.75, 0.75], [0.12, 0.47, 0.71], [0.89, 0.10, 0.11],
                             [1.00, 0.50, 0.05]])
# distinct per-object colours for overlays (RGB in [0, 1])
OBJ_COLORS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                       [0.58, 0.40, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.74, 0.74, 0.13],
                       [0.09, 0.75, 0.81]])


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_fig(fig, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    _plt().close(fig)
    bop.atomic_write_bytes(path, buf.getvalue())
    return path


def look_at_rotation(view_dir: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Rotation (3, 3) model -> camera for a camera looking along ``view_dir`` (model frame,
    from the camera towards the object centre); image up is ``up`` projected (OpenCV: y down)."""
    z = np.asarray(view_dir, dtype=np.float64)
    z = z / np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(float(z @ up)) > 0.99:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in the model frame


def view_poses(diameter_mm: float, n_views: int = 4, size_px: int = 256,
               elevation_deg: float = 30.0) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``n_views`` poses around the model (azimuths evenly spaced, fixed elevation; the last
    one from below) framing the model in a ``size_px`` square image; returns (poses, K)."""
    dist = 2.2 * diameter_mm
    f = size_px * dist / (1.15 * diameter_mm)
    K = np.array([[f, 0, (size_px - 1) / 2], [0, f, (size_px - 1) / 2], [0, 0, 1.0]])
    poses = []
    for i in range(n_views):
        # 0.85 x even spacing: no two views differ by a typical symmetry angle (90, 120, 180 deg)
        az = 0.85 * 2 * np.pi * i / n_views + 0.4
        el = np.radians(-elevation_deg if i == n_views - 1 and n_views > 2 else elevation_deg)
        cam_pos = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        R = look_at_rotation(-cam_pos)
        poses.append((R, np.array([0.0, 0.0, dist])))
    return poses, K


def vertex_of_pixels(faces: np.ndarray, tri_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(H, W) vertex index of each pixel: the face vertex with the largest barycentric weight
    (-1 where ``tri_id`` is -1). faces (M, 3) int, tri_id (H, W) int, bary (H, W, 3)."""
    out = np.full(tri_id.shape, -1, dtype=np.int64)
    hit = tri_id >= 0
    corner = np.argmax(bary[hit], axis=1)
    out[hit] = np.asarray(faces)[tri_id[hit], corner]
    return out


def code_colors(codes: np.ndarray, bits: int) -> np.ndarray:
    """Codes (...) int -> RGB (..., 3) float in [0, 1] (turbo colour map over the code value;
    hierarchical codes of neighbouring regions are close, so colours vary smoothly)."""
    plt = _plt()
    return plt.get_cmap("turbo")(np.asarray(codes, dtype=np.float64) / float(max(2 ** bits - 1, 1)))[..., :3]


def _shade(renderer, key: int, R: np.ndarray, t: np.ndarray, K: np.ndarray, size: int):
    """Render one model; returns (vertex index (H, W), grey shading (H, W) in [0, 1])."""
    out = renderer.render([(key, R, t)], K, width=size, height=size, modes=("tri", "rgb"),
                          obj_colors=[(1.0, 1.0, 1.0)], ambient=0.45)
    return out, out.rgb[..., 0].astype(np.float32) / 255.0


def _table_path(code_dir: Path, obj_id: int) -> Path:
    return code_dir / f"obj_{obj_id:06d}.npz"


def _code_tables(dataset_dir: Path, scheme: str, code_dir: str | Path | None,
                 obj_ids: list[int] | None) -> tuple[Path, dict]:
    from symnet.encoding import code_table_paths, load_code_table

    if obj_ids is not None and len(obj_ids) == 0:  # viz_code drew nothing and said the pictures were written
        raise ValueError("obj_ids: give at least one object id (None: every table of the code folder)")
    code_dir = Path(code_dir) if code_dir is not None else dataset_dir / scheme
    if not code_dir.is_dir():
        raise FileNotFoundError(f"{code_dir}: no code tables (run `symnet encode {dataset_dir} --scheme {scheme}` first)")
    if obj_ids is None:
        obj_ids = sorted(code_table_paths(code_dir))
        if not obj_ids:
            raise FileNotFoundError(f"{code_dir}: no obj_XXXXXX.npz code tables")
    tables = {}
    for o in obj_ids:
        p = _table_path(code_dir, o)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: code table of object {o} not found")
        tables[o] = load_code_table(p)
    return code_dir, tables


def viz_code(dataset_dir: str | Path, out_dir: str | Path, obj_ids: list[int] | None = None,
             scheme: str = "symcode", code_dir: str | Path | None = None, split: str | None = None,
             n_crops: int = 2, n_views: int = 4, view_size: int = 200, crop_size: int = 128) -> Path:
    """Pictures of code tables; returns ``out_dir``.

    Writes ``models_obj_XXXXXX.png`` (per object: ``n_views`` views coloured by code, the same
    views coloured by symmetry class) and ``crops_obj_XXXXXX.png`` (``n_crops`` training crops of
    that object from ``split`` — default the dataset's train split, skipped when the dataset has
    none — each as image, code map and one panel per bit). Code tables come from ``code_dir``
    (default ``DATASET_DIR/<scheme>``).
    """
    from symnet.render import Renderer

    if n_crops < 0 or n_views < 1:
        raise ValueError(f"n_crops must be >= 0 and n_views >= 1, got {n_crops} and {n_views}")
    if split is not None and n_crops == 0:  # the split was ignored (not even checked) without a word
        raise ValueError(f"split {split!r} is where the training crops come from, and n_crops (--crops) is 0: "
                         f"give n_crops > 0 with it, or no split")
    dataset_dir = Path(dataset_dir)
    out_dir = Path(out_dir)
    code_dir, tables = _code_tables(dataset_dir, scheme, code_dir, obj_ids)
    out_dir.mkdir(parents=True, exist_ok=True)  # after the tables: a bad code folder leaves no empty one
    renderer = Renderer(view_size, view_size)
    for o, tab in tables.items():
        renderer.add_model(o, tab.vertices, tab.faces)
        _plot_model_views(renderer, o, tab, out_dir / f"models_obj_{o:06d}.png", n_views, view_size, scheme)
    if n_crops > 0:
        split = _train_split(dataset_dir, split)
        if split is not None:
            for o in tables:
                _plot_crops(renderer, dataset_dir, split, o, tables, out_dir / f"crops_obj_{o:06d}.png",
                            n_crops, crop_size, scheme)
    return out_dir


def _train_split(dataset_dir: Path, split: str | None) -> str | None:
    try:
        ds = bop.BopDataset(dataset_dir)
    except bop.BopFormatError:
        return None
    if split is not None:
        ds.split_dir(split)
        return split
    for prefix in ("train", "test"):
        try:
            return ds.find_split(prefix)
        except bop.BopFormatError:
            continue
    return None


def _plot_model_views(renderer, obj_id: int, tab, path: Path, n_views: int, size: int, scheme: str) -> Path:
    plt = _plt()
    verts = np.asarray(tab.vertices, dtype=np.float64)
    diameter = 2.0 * float(np.linalg.norm(verts - verts.mean(0), axis=1).max())
    centre = verts.mean(0)
    poses, K = view_poses(diameter, n_views, size)
    codes = np.asarray(tab.codes, dtype=np.int64)
    sym = np.asarray(tab.sym_class, dtype=np.int64)
    bits = int(tab.bits)
    fig, axes = plt.subplots(2, n_views, figsize=(2.4 * n_views, 5.0), squeeze=False)
    for j, (R, t) in enumerate(poses):
        t_c = t - R @ centre  # look at the model's centre
        out, shade = _shade(renderer, obj_id, R, t_c, K, size)
        vidx = vertex_of_pixels(tab.faces, out.tri_id, out.bary)
        hit = vidx >= 0
        for row, colours in ((0, code_colors(codes, bits)), (1, SYM_CLASS_COLORS[np.clip(sym, 0, 3)])):
            img = np.ones((size, size, 3))
            img[hit] = colours[vidx[hit]] * (0.35 + 0.65 * shade[hit, None])
            axes[row, j].imshow(img)
            axes[row, j].set_axis_off()
    axes[0, 0].set_title(f"obj {obj_id}: {scheme} code ({bits} bits)", fontsize=9, loc="left")
    counts = np.bincount(np.clip(sym, 0, 3), minlength=4)
    legend = ", ".join(f"{n} {c}" for n, c in zip(SYM_CLASS_NAMES, counts) if c)
    axes[1, 0].set_title(f"symmetry class: {legend}", fontsize=8, loc="left")
    return _save_fig(fig, path)


def _pick_instances(ds: bop.BopDataset, split: str, obj_id: int, n: int) -> list[bop.GtInstance]:
    """Up to ``n`` GT instances of ``obj_id``, the most visible first (visible fraction 1 without
    a ``scene_gt_info.json``)."""
    cands = []
    for scene_id in ds.scene_ids(split):
        for g in bop.iter_gt_instances(ds, split, scene_ids=[scene_id], require_info=False):
            if g.obj_id == obj_id:
                vf = g.visib_fract if g.visib_fract is not None else 1.0
                cands.append((-vf, scene_id, g.im_id, g.gt_id, g))
        if len(cands) >= 20 * n:
            break
    cands.sort(key=lambda c: c[:4])
    return [c[4] for c in cands[:n]]


def _plot_crops(renderer, dataset_dir: Path, split: str, obj_id: int, tables: dict, path: Path,
                n_crops: int, size: int, scheme: str) -> Path | None:
    plt = _plt()
    ds = bop.BopDataset(dataset_dir)
    picks = _pick_instances(ds, split, obj_id, n_crops)
    if not picks:
        return None
    tab = tables[obj_id]
    bits = int(tab.bits)
    n_cols = 2 + min(bits, 8)
    n_bit_rows = (bits + 7) // 8
    fig, axes = plt.subplots(len(picks) * n_bit_rows, n_cols, figsize=(1.6 * n_cols, 1.7 * len(picks) * n_bit_rows),
                             squeeze=False)
    for a in axes.ravel():
        a.set_axis_off()
    for p, pick in enumerate(picks):
        scene_id, im_id, g, K = pick.scene_id, pick.im_id, pick.gt_id, pick.K
        image = bop.load_image(ds.rgb_path(split, scene_id, im_id))
        gts = ds.scene_gt(split, scene_id)[im_id]
        box = pick.bbox_visib if pick.visib_fract is not None else _projected_box(tab.vertices, pick.R, pick.t_mm, K)
        centre, side = dzi_box(box, None)
        crop = crop_image(image, centre, side, size)
        K_crop = crop_camera(K, centre, side, size)
        # every instance of the image with a code table, so occluders hide the crop's object
        inst, keep = [], []
        for j, gt in enumerate(gts):
            if gt["obj_id"] in tables:
                if not renderer.has_model(gt["obj_id"]):
                    renderer.add_model(gt["obj_id"], tables[gt["obj_id"]].vertices, tables[gt["obj_id"]].faces)
                inst.append((gt["obj_id"], gt["cam_R_m2c"], gt["cam_t_m2c"]))
                keep.append(j)
        out = renderer.render(inst, K_crop, width=size, height=size, modes=("tri", "mask"))
        visib = out.inst_index == keep.index(g)
        vidx = vertex_of_pixels(tab.faces, np.where(visib, out.tri_id, -1), out.bary)
        code_map = np.where(vidx >= 0, np.asarray(tab.codes, dtype=np.int64)[np.maximum(vidx, 0)], -1)
        r0 = p * n_bit_rows
        axes[r0, 0].imshow(crop)
        axes[r0, 0].set_title(f"scene {scene_id} im {im_id}", fontsize=7)
        cm = np.ones((size, size, 3))
        cm[code_map >= 0] = code_colors(code_map[code_map >= 0], bits)
        axes[r0, 1].imshow(cm)
        axes[r0, 1].set_title("code", fontsize=7)
        for k in range(bits):
            bit = np.where(code_map >= 0, (code_map >> (bits - 1 - k)) & 1, -1)
            img = np.full((size, size), 0.5)
            img[bit == 1] = 1.0
            img[bit == 0] = 0.0
            ax = axes[r0 + k // 8, 2 + k % 8]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            ax.set_title(f"bit {k + 1}", fontsize=7)
    axes[0, 0].set_title(f"obj {obj_id} ({scheme})\nscene {picks[0].scene_id} im {picks[0].im_id}", fontsize=7)
    return _save_fig(fig, path)


def _projected_box(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    uv = project_points(vertices, K, R, t)
    lo, hi = uv.min(0), uv.max(0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])


# --------------------------------------------------------------------------------------
# Overlays


def draw_poses(renderer, image: np.ndarray, poses: list[tuple[int, np.ndarray, np.ndarray]],
               K: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """Image (H, W, 3) uint8 with each pose ``(obj_id, R, t_mm)`` drawn as a shaded render
    blended in (one colour per object) and its silhouette contour. Returns a new uint8 image."""
    import cv2

    canvas = image.copy()
    if not poses:
        return canvas
    h, w = image.shape[:2]
    colours = [tuple(OBJ_COLORS[o % len(OBJ_COLORS)]) for o, _, _ in poses]
    out = renderer.render(poses, K, width=w, height=h, modes=("mask", "rgb"), obj_colors=colours, ambient=0.35)
    fg = out.inst_index >= 0
    blend = canvas.astype(np.float32)
    blend[fg] = (1 - alpha) * blend[fg] + alpha * out.rgb[fg].astype(np.float32)
    canvas = np.clip(blend, 0, 255).astype(np.uint8)
    for i, c in enumerate(colours):
        contours, _ = cv2.findContours(out.amodal_masks[i].astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        col = tuple(int(255 * v) for v in c)
        cv2.drawContours(canvas, contours, -1, col, thickness=max(1, w // 400))
    return canvas


def viz_overlay(results_csv: str | Path, dataset_dir: str | Path, split: str | None = None,
                out_dir: str | Path = "overlays", max_images: int = 8,
                models_dir_name: str | None = None) -> Path:
    """Estimated poses of a results CSV over test images, GT beside; returns ``out_dir``. (Long:
    one image's panel is drawn inline, estimates and GT with the same renderer state.)

    Per image (the first ``max_images`` of the CSV in (scene, image) order) writes
    ``overlay_SSSSSS_IIIIII.png``: left the estimates (per object, the ``n`` best-scored, ``n``
    = its number of GT instances in the image; all if it has none), right the GT poses.
    """
    from symnet.render import Renderer

    if max_images < 1:
        raise ValueError(f"max_images must be >= 1, got {max_images}")
    dataset_dir = Path(dataset_dir)
    out_dir = Path(out_dir)
    ds = bop.BopDataset(dataset_dir)
    split = split or ds.find_split("test")
    ests = bop.load_results_csv(results_csv)
    if not ests:
        raise ValueError(f"{results_csv}: no pose estimates to draw")
    models = bop.load_object_models(ds.models_dir(models_dir_name))
    by_image: dict[tuple[int, int], list[bop.PoseEstimate]] = defaultdict(list)
    for e in ests:
        by_image[(e.scene_id, e.im_id)].append(e)
    unknown = sorted({e.obj_id for e in ests} - set(models))
    if unknown:
        raise ValueError(f"{results_csv}: estimates for objects {unknown} that {ds.models_dir(models_dir_name)} does not have")
    picked = sorted(by_image)[:max_images]
    # every picked image checked before the first picture: a bad row left some pictures and an error
    cams = ds.image_cameras(split, picked, str(results_csv), "estimates")
    out_dir.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(64, 64)
    for o in sorted({e.obj_id for e in ests}):
        renderer.add_model(o, models[o].vertices, models[o].faces)
    plt = _plt()
    for scene_id, im_id in picked:
        K = cams[(scene_id, im_id)]
        image = bop.load_image(ds.rgb_path(split, scene_id, im_id))
        gt_path = ds.scene_gt_path(split, scene_id)
        gts = bop.load_scene_gt(gt_path).get(im_id, []) if gt_path.is_file() else []
        gts = [g for g in gts if g["obj_id"] in models]
        for g in gts:
            if not renderer.has_model(g["obj_id"]):
                renderer.add_model(g["obj_id"], models[g["obj_id"]].vertices, models[g["obj_id"]].faces)
        n_gt = defaultdict(int)
        for g in gts:
            n_gt[g["obj_id"]] += 1
        shown = []
        per_obj: dict[int, list[bop.PoseEstimate]] = defaultdict(list)
        for e in by_image[(scene_id, im_id)]:
            per_obj[e.obj_id].append(e)
        for o, lst in per_obj.items():
            lst = sorted(lst, key=lambda e: -e.score)
            shown += lst[:n_gt[o]] if n_gt[o] else lst
        est_img = draw_poses(renderer, image, [(e.obj_id, e.R, e.t_mm) for e in shown], K)
        gt_img = draw_poses(renderer, image, [(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gts], K)
        fig, axes = plt.subplots(1, 2, figsize=(12, 12 * image.shape[0] / (2 * image.shape[1]) + 0.6))
        for ax, img, title in ((axes[0], est_img, f"estimates ({len(shown)})"), (axes[1], gt_img, f"GT ({len(gts)})")):
            ax.imshow(img)
            ax.set_title(f"scene {scene_id} image {im_id}: {title}", fontsize=10)
            ax.set_axis_off()
        _save_fig(fig, out_dir / f"overlay_{scene_id:06d}_{im_id:06d}.png")
    return out_dir


__all__ = ["viz_code", "viz_overlay", "draw_poses", "vertex_of_pixels", "code_colors", "view_poses",
           "look_at_rotation"]
