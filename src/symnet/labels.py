"""Training labels: visible mask, amodal mask and code map per instance, rendered or cached.

Code map rule (``label_mode``):

- ``canonical`` (default): the instance's model-frame surface point ``x`` at each pixel centre
  (exact per pixel from the renderer's xyz pass) takes the canonical-point code
  :func:`symnet.encoding.codes_of_points`: ``x`` is canonicalised analytically under the
  symmetry group of its nearest densified vertex and takes the code of the nearest main vertex
  of that group. The code at a symmetric pose ``T m`` then equals the code at ``T`` wherever the
  mesh has the symmetry, whatever the triangulation. Only xyz is needed, so the *original*
  (not densified) mesh is rendered -- midpoint subdivision keeps flat faces, the surface is the
  same -- and the densified vertices serve only as the lookup set.
- ``vertex``: the pixel takes the code of the (densified) face vertex with the largest
  barycentric weight at the pixel centre.

Codes are never interpolated: every code is the code of one vertex of the table. Each instance is rendered alone, so pixels hidden by other instances still get
a code (the amodal code map). The visible mask is the amodal mask minus pixels where another
instance is nearer (scene depth pass), or the dataset's ``mask_visib`` when it has one.

Rendering "for a crop": pass the crop intrinsics (:func:`symnet.geometry.crop_camera`) and the
crop size as ``K, width, height``.

Cache layout (``symnet labels``; :func:`cache_labels`), per split:

``DATASET/labels_<scheme>/SPLIT/labels_info.json``  format version, scheme, bits, code_dir and
a fingerprint of the code tables (a cache made from other tables is redone, never mixed).

``DATASET/labels_<scheme>/SPLIT/SCENE/`` (SCENE = 6 digits), per GT instance ``IM_GT``
(``IM``, ``GT`` 6 digits, ``GT`` = index in ``scene_gt.json``):

- ``IM_GT_code.png`` uint16 PNG: the low 16 bits of the code of each pixel of the instance's
  *window* (a rectangle of the image holding its whole silhouette, see below); 65535 where the
  instance has no code. Since 65535 is also a valid code when d = 16, validity is bit 2 of the
  mask PNG, not the value.
- ``IM_GT_codehi.png`` uint16 PNG, only when d > 16: ``code >> 16`` (0 where no code).
- ``IM_GT_mask.png`` uint8 PNG over the same window: bit 0 amodal mask, bit 1 visible mask
  (from the dataset's ``mask``/``mask_visib`` when present, else rendered), bit 2 "has a code"
  (the rendered amodal mask of the code-table mesh).
- ``IM.json``: the per-image done marker, written last: ``{"fingerprint", "instances":
  [{"gt_id", "obj_id", "window": [x0, y0, w, h], "px_amodal", "px_visib", "mask_source"}]}``;
  instances whose object has no code table are left out.

Window: the pixel box of the instance's projected mesh vertices (and of the dataset mask),
grown by 2 px and rounded up to a multiple of 32 px (few framebuffer sizes), inside the image.
A pixel ``(row i, col j)`` of a window is image pixel ``(y0 + i, x0 + j)``.

Every file is written atomically (temporary file + rename) and the marker last, so a killed
run leaves only complete files; the next run skips images that have a marker with the same
fingerprint and redoes the rest, byte for byte the same.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from symnet import bop
from symnet.config import CHOICES
from symnet.geometry import project_points, transform_points

LABELS_FORMAT = 1
NO_CODE_PNG = 65535  # value of code PNG pixels without a code (validity: mask bit 2)
MASK_BIT_AMODAL, MASK_BIT_VISIB, MASK_BIT_CODE = 1, 2, 4
WINDOW_MARGIN_PX = 2
WINDOW_QUANTUM_PX = 32
LABEL_MODES = CHOICES["data.label_mode"]  # one list: the Literal of config.DataConfig.label_mode
DEFAULT_LABEL_MODE = "canonical"
_LABEL_KEY_BASE = 1 << 40  # renderer keys of code-table meshes, apart from callers' own keys


@dataclass
class InstanceLabels:
    """Labels of one instance in one image (or crop).

    visib_mask (H, W) bool: visible pixels (None when not requested); amodal_mask (H, W) bool:
    full silhouette; code_map (H, W) int64: code of each amodal pixel, -1 outside.
    """

    obj_id: int
    visib_mask: np.ndarray | None
    amodal_mask: np.ndarray
    code_map: np.ndarray


# --------------------------------------------------------------------------------------
# Code tables


def default_code_dir(dataset_dir: str | os.PathLike, scheme: str = "symcode") -> Path:
    return Path(dataset_dir) / scheme


def load_code_tables(code_dir: str | os.PathLike, obj_ids: Sequence[int] | None = None, *,
                     dataset_dir: str | os.PathLike | None = None, scheme: str = "symcode") -> dict:
    """``{obj_id: CodeTable}`` from ``code_dir/obj_XXXXXX.npz`` (all of them unless ``obj_ids``).

    A missing folder or table raises FileNotFoundError telling the user to run ``symnet encode``;
    tables that disagree on the number of bits or the scheme (a folder encoded twice with other
    options) raise ValueError: one set of labels, one network, needs one code length.
    """
    code_dir = Path(code_dir)
    ds = dataset_dir if dataset_dir is not None else code_dir.parent
    hint = f"run `symnet encode {ds} --scheme {scheme}` first (it writes {code_dir}/obj_XXXXXX.npz)"
    from symnet.encoding import code_table_paths, load_code_table

    found = code_table_paths(code_dir)
    if not found:
        raise FileNotFoundError(f"{code_dir}: no code tables (obj_XXXXXX.npz); {hint}")
    ids = sorted(found) if obj_ids is None else [int(i) for i in obj_ids]
    missing = [i for i in ids if i not in found]
    if missing:
        raise FileNotFoundError(f"{code_dir}: no code table for objects {missing}; {hint}")
    tables = {i: load_code_table(found[i]) for i in ids}
    kinds = {(int(t.bits), str(t.scheme)) for t in tables.values()}
    if len(kinds) > 1:
        per = {i: f"{int(t.bits)} bits {t.scheme}" for i, t in tables.items()}
        raise ValueError(f"{code_dir}: code tables disagree on the number of bits or the scheme ({per}); "
                         f"encode every object again with one --bits and --scheme")
    return tables


def check_label_mode(label_mode: str) -> str:
    if label_mode not in LABEL_MODES:
        raise ValueError(f"label_mode must be one of {', '.join(LABEL_MODES)}, got {label_mode!r}")
    return label_mode


def tables_fingerprint(tables: dict, label_mode: str = DEFAULT_LABEL_MODE) -> str:
    """Hex digest of the code tables (object ids, bits, meshes, codes) and the label mode:
    tells caches apart."""
    h = hashlib.blake2b(digest_size=12)
    h.update(f"label_mode={check_label_mode(label_mode)};".encode())
    for obj_id in sorted(tables):
        t = tables[obj_id]
        h.update(f"{obj_id}:{int(t.bits)}:{np.asarray(t.faces).shape}".encode())
        h.update(np.ascontiguousarray(t.codes, dtype=np.uint32).tobytes())
        h.update(np.ascontiguousarray(t.vertices, dtype=np.float32).tobytes())
    return h.hexdigest()


_MESH_KEYS: dict[tuple[int, bool], tuple[object, int]] = {}  # (id(table), original) -> (table, key)


def _table_mesh(table, original: bool) -> tuple[np.ndarray, np.ndarray]:
    return table.original_mesh() if original else (table.vertices, table.faces)


def _mesh_key(renderer, table, original: bool = False) -> int:
    """Renderer key of a code-table mesh (added on first use; keyed by the mesh's content):
    the densified mesh, or with ``original`` the mesh before densification (same surface)."""
    hit = _MESH_KEYS.get((id(table), original))
    if hit is None or hit[0] is not table:
        v, f = _table_mesh(table, original)
        v = np.ascontiguousarray(v, dtype=np.float32)
        f = np.ascontiguousarray(f, dtype=np.int64)
        digest = hashlib.blake2b(v.tobytes() + f.tobytes(), digest_size=5).digest()
        hit = (table, _LABEL_KEY_BASE + int.from_bytes(digest, "little"))
        _MESH_KEYS[(id(table), original)] = hit
    key = hit[1]
    if not renderer.has_model(key):
        renderer.add_model(key, *_table_mesh(table, original))
    return key


def add_meshes(renderer, tables: dict, occluder_meshes: dict | None = None,
               label_mode: str = DEFAULT_LABEL_MODE) -> None:
    """Add every code-table mesh that ``label_mode`` renders (and occluder mesh) to ``renderer``
    at once: the renderer rebuilds its face tables whenever a model is added, so adding them
    all up front does it once instead of once per newly seen object."""
    original = check_label_mode(label_mode) == "canonical"
    for table in tables.values():
        _mesh_key(renderer, table, original)
    for obj_id, mesh in (occluder_meshes or {}).items():
        _occluder_key(renderer, obj_id, mesh)


def load_occluder_meshes(dataset: bop.BopDataset, tables: dict) -> dict:
    """``{obj_id: (vertices, faces)}`` of every model of the dataset (its default models
    folder) that has no code table in ``tables``: the meshes that only occlude."""
    models_dir = dataset.models_dir()
    ids = [i for i in sorted(bop.load_models_info(models_dir / "models_info.json")) if i not in tables]
    return {i: (m.vertices, m.faces) for i, m in bop.load_object_models(models_dir, ids).items()}


def _occluder_key(renderer, obj_id: int, mesh) -> int:
    """Renderer key of a plain mesh ``(vertices, faces)`` used only to occlude."""
    key = _LABEL_KEY_BASE - 1 - int(obj_id)
    if not renderer.has_model(key):
        renderer.add_model(key, mesh[0], mesh[1])
    return key


# --------------------------------------------------------------------------------------
# Rendering


def codes_from_xyz(table, xyz: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """(H, W) int64 code map (-1 = none) from model-frame surface points xyz (H, W, 3) mm and
    the covered pixels (H, W) bool: canonical-point codes
    (:func:`symnet.encoding.codes_of_points`)."""
    from symnet.encoding import codes_of_points

    out = np.full(covered.shape, -1, np.int64)
    out[covered] = codes_of_points(table, xyz[covered])
    return out


def codes_from_tri(table, tri_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(H, W) int64 code map from face ids (H, W) int32 (-1 = none) and barycentrics (H, W, 3):
    each covered pixel takes the code of its face's vertex with the largest weight."""
    out = np.full(tri_id.shape, -1, np.int64)
    covered = tri_id >= 0
    tri = tri_id[covered]
    corner = np.argmax(bary[covered], axis=1)
    vertex = np.asarray(table.faces)[tri, corner]
    out[covered] = np.asarray(table.codes)[vertex].astype(np.int64)
    return out


_HULLS: dict[int, tuple[object, np.ndarray]] = {}  # id(vertex array) -> (array, hull vertices (h, 3))


def _convex_hull_vertices(vertices: np.ndarray) -> np.ndarray:
    hit = _HULLS.get(id(vertices))
    if hit is None or hit[0] is not vertices:
        from scipy.spatial import ConvexHull

        v = np.asarray(vertices, np.float64)
        try:
            pts = v[ConvexHull(v).vertices]
        except Exception:  # flat or degenerate mesh: keep every vertex
            pts = v
        hit = (vertices, pts)
        _HULLS[id(vertices)] = hit
    return hit[1]


def hull_points(table) -> np.ndarray:
    """(h, 3) float64 convex-hull vertices of a table's mesh (cached): a perspective projection
    of a convex set in front of the camera is convex, so they give the mesh's exact image box."""
    return _convex_hull_vertices(table.vertices)


def project_window(vertices: np.ndarray, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray,
                   width: int, height: int, extra_box: Sequence[int] | None = None) -> tuple[int, int, int, int]:
    """Window ``(x0, y0, w, h)`` px holding the projection of ``vertices`` (N, 3 mm, model frame)
    at pose ``R, t_mm`` (and ``extra_box`` [x0, y0, x1, y1] if given), grown by 2 px, rounded
    up to a multiple of 32 px and kept inside the ``width x height`` image."""
    p = transform_points(vertices, R, t_mm)
    if np.any(p[:, 2] <= 1e-6):  # behind the camera: the projection is unbounded
        return 0, 0, int(width), int(height)
    uv = project_points(p, K)
    lo = np.floor(uv.min(0)) - WINDOW_MARGIN_PX
    hi = np.ceil(uv.max(0)) + WINDOW_MARGIN_PX + 1
    if extra_box is not None:
        lo = np.minimum(lo, np.asarray(extra_box[:2], np.float64) - WINDOW_MARGIN_PX)
        hi = np.maximum(hi, np.asarray(extra_box[2:], np.float64) + WINDOW_MARGIN_PX)
    size_img = np.array([width, height])
    lo = np.clip(lo, 0, size_img)
    hi = np.clip(hi, 0, size_img)
    size = np.maximum(hi - lo, 1)
    size = np.minimum(np.ceil(size / WINDOW_QUANTUM_PX) * WINDOW_QUANTUM_PX, size_img)
    lo = np.clip(np.minimum(lo, size_img - size), 0, None)
    return int(lo[0]), int(lo[1]), int(size[0]), int(size[1])


def _shift_K(K: np.ndarray, x0: int, y0: int) -> np.ndarray:
    Kw = np.array(K, dtype=np.float64, copy=True)
    Kw[0, 2] -= x0
    Kw[1, 2] -= y0
    return Kw


def render_windows(renderer, tables: dict, instances: Sequence[tuple[int, np.ndarray, np.ndarray]],
                   K: np.ndarray, width: int, height: int, *, targets: Sequence[int] | None = None,
                   visib: bool = True, occluder_meshes: dict | None = None,
                   windows: Sequence[tuple[int, int, int, int]] | None = None, full: bool = False,
                   label_mode: str = DEFAULT_LABEL_MODE) -> list[dict]:
    """Labels of ``targets`` (indices into ``instances``, default those with a table), each in
    its own window. (Long: the renders of every instance and the visibility test between them
    share the windows and the scene depth; split apart they would pass both around.) Returns per target ``{'window': (x0, y0, w, h), 'code' (h, w) int64 (-1 =
    none), 'amodal' (h, w) bool, 'visib' (h, w) bool or None}``. ``label_mode``: ``canonical``
    or ``vertex`` (module doc).

    ``instances``: ``(obj_id, R (3, 3), t_mm (3,))`` of every object in the image (all occlude).
    ``occluder_meshes``: ``{obj_id: (vertices, faces)}`` for instances without a code table.
    ``windows``: given windows instead of projected ones; ``full``: the whole image each.
    """
    occluder_meshes = occluder_meshes or {}
    canonical = check_label_mode(label_mode) == "canonical"
    if canonical:
        for obj_id in {inst[0] for inst in instances if inst[0] in tables}:
            tables[obj_id].require_groups()  # a clear error for old tables, before any rendering

    def key_of(obj_id: int) -> int:
        if obj_id in tables:
            # canonical codes need only the surface point: the original mesh has far fewer faces
            return _mesh_key(renderer, tables[obj_id], canonical)
        if obj_id in occluder_meshes:
            return _occluder_key(renderer, obj_id, occluder_meshes[obj_id])
        raise ValueError(f"object {obj_id}: no code table and no mesh to render it with")

    if targets is None:
        targets = [i for i, inst in enumerate(instances) if inst[0] in tables]
    for i in targets:
        if instances[i][0] not in tables:
            raise ValueError(f"instance {i}: object {instances[i][0]} has no code table")
    given = {} if windows is None else dict(zip(targets, windows))

    def window_of(i: int) -> tuple[int, int, int, int]:
        if i in given:
            return tuple(int(x) for x in given[i])
        if full:
            return 0, 0, int(width), int(height)
        obj_id, R, t = instances[i]
        pts = hull_points(tables[obj_id]) if obj_id in tables else _convex_hull_vertices(occluder_meshes[obj_id][0])
        return project_window(pts, R, t, K, width, height)

    # every instance alone in its own window: the code map of the targets, the depth of all
    # (its silhouette lies inside its window, so the scene depth is the minimum over windows)
    others = [i for i in range(len(instances)) if i not in set(targets)] if visib and len(instances) > 1 else []
    renders = {}
    for i in list(targets) + others:
        obj_id, R, t = instances[i]
        x0, y0, w, h = window_of(i)
        modes = (("xyz" if canonical else "tri"), "depth") if i in set(targets) else ("depth",)
        renders[i] = ((x0, y0, w, h),
                      renderer.render([(key_of(obj_id), R, t)], _shift_K(K, x0, y0), width=w, height=h, modes=modes))
    scene_depth = None
    if visib and len(instances) > 1:
        scene_depth = np.full((int(height), int(width)), np.inf, np.float32)
        for (x0, y0, w, h), r in renders.values():
            d = np.where(r.depth_mm > 0, r.depth_mm, np.inf)
            np.minimum(scene_depth[y0:y0 + h, x0:x0 + w], d, out=scene_depth[y0:y0 + h, x0:x0 + w])
    out = []
    for i in targets:
        (x0, y0, w, h), r = renders[i]
        if canonical:
            code = codes_from_xyz(tables[instances[i][0]], r.xyz, r.depth_mm > 0)
        else:
            code = codes_from_tri(tables[instances[i][0]], r.tri_id, r.bary)
        amodal = code >= 0
        vis = None
        if visib:
            if scene_depth is None:
                vis = amodal.copy()
            else:
                # visible where no other instance is nearer (its own depth is in the minimum;
                # the tolerance only settles coincident surfaces of two objects)
                d_scene = scene_depth[y0:y0 + h, x0:x0 + w]
                vis = amodal & (r.depth_mm <= d_scene * (1.0 + 1e-5) + 1e-4)
        out.append({"window": (x0, y0, w, h), "code": code, "amodal": amodal, "visib": vis})
    return out


def render_labels(renderer, tables: dict, instances: Sequence[tuple[int, np.ndarray, np.ndarray]],
                  K: np.ndarray, width: int, height: int, *, targets: Sequence[int] | None = None,
                  visib: bool = True, occluder_meshes: dict | None = None,
                  label_mode: str = DEFAULT_LABEL_MODE) -> list[InstanceLabels]:
    """Full-size labels (H = height, W = width) of the instances that have a code table.

    ``renderer``: a :class:`symnet.render.Renderer` (the code-table meshes are added to it);
    ``tables``: ``{obj_id: CodeTable}``; ``instances``: ``(obj_id, R (3, 3), t_mm (3,))`` of all
    objects in the image; ``K`` (3, 3): image intrinsics, or those of a crop (then width and
    height are the crop's). ``targets``: indices of the instances to label (default: all with a
    table); ``visib=False`` skips the occlusion pass (visib_mask None). Instances without a
    table must come with ``occluder_meshes[obj_id] = (vertices, faces)``. ``label_mode``:
    ``canonical`` (default) or ``vertex`` (module doc).
    """
    wins = render_windows(renderer, tables, instances, K, width, height, targets=targets,
                          visib=visib, occluder_meshes=occluder_meshes, label_mode=label_mode)
    if targets is None:
        targets = [i for i, inst in enumerate(instances) if inst[0] in tables]
    out = []
    for i, w in zip(targets, wins):
        x0, y0, ww, hh = w["window"]
        code = np.full((height, width), -1, np.int64)
        code[y0:y0 + hh, x0:x0 + ww] = w["code"]
        vis = None
        if w["visib"] is not None:
            vis = np.zeros((height, width), bool)
            vis[y0:y0 + hh, x0:x0 + ww] = w["visib"]
        out.append(InstanceLabels(int(instances[i][0]), vis, code >= 0, code))
    return out


# --------------------------------------------------------------------------------------
# Cache: paths, reading


def labels_dir(dataset_dir: str | os.PathLike, split: str, scheme: str = "symcode") -> Path:
    return Path(dataset_dir) / f"labels_{scheme}" / split


def _stem(im_id: int, gt_id: int) -> str:
    return f"{im_id:06d}_{gt_id:06d}"


def read_labels_info(out_dir: Path) -> dict | None:
    p = Path(out_dir) / "labels_info.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise bop.BopFormatError(f"{p}: not valid JSON ({e.msg})") from None


def read_marker(out_dir: Path, scene_id: int, im_id: int) -> dict | None:
    p = Path(out_dir) / f"{scene_id:06d}" / f"{im_id:06d}.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None  # a marker is written atomically; a bad one means redo the image


def _imread(path: Path) -> np.ndarray:
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise bop.BopFormatError(f"{path}: label PNG missing or unreadable (rerun `symnet labels`)")
    return a


def read_cached_instance(out_dir: Path, scene_id: int, im_id: int, gt_id: int,
                         bits: int) -> tuple[np.ndarray, np.ndarray]:
    """``(code (h, w) int64 (-1 = none), mask (h, w) uint8 bits)`` of one cached instance window."""
    d = Path(out_dir) / f"{scene_id:06d}"
    stem = _stem(im_id, gt_id)
    mask = _imread(d / f"{stem}_mask.png")
    code = _imread(d / f"{stem}_code.png").astype(np.int64)
    if bits > 16:
        code |= _imread(d / f"{stem}_codehi.png").astype(np.int64) << 16
    code[(mask & MASK_BIT_CODE) == 0] = -1
    return code, mask


def _write_png(path: Path, array: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", array, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    bop.atomic_write_bytes(path, buf.tobytes())


# --------------------------------------------------------------------------------------
# Cache: writing


def list_images(dataset_dir: str | os.PathLike, split: str) -> list[tuple[int, int]]:
    """Every ``(scene_id, im_id)`` of a split that has GT, sorted."""
    ds = bop.BopDataset(dataset_dir)
    out = []
    for scene_id in ds.scene_ids(split):
        p = ds.scene_gt_path(split, scene_id)
        if p.is_file():
            out += [(scene_id, im_id) for im_id in sorted(bop.load_scene_gt(p))]
    return out


def shard_images(images: Sequence, shard: tuple[int, int]) -> list:
    """Shard ``I/N``: the images whose position in the sorted list is I modulo N."""
    i, n = int(shard[0]), int(shard[1])
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n}: need 0 <= I < N")
    return list(images[i::n])


class _LabelJob:
    """State of one labelling process: dataset, tables, renderer, scene files (cached)."""

    def __init__(self, dataset_dir: str, split: str, scheme: str, code_dir: str, out_dir: str,
                 label_mode: str = DEFAULT_LABEL_MODE):
        self.ds = bop.BopDataset(dataset_dir)
        self.split, self.scheme = split, scheme
        self.label_mode = check_label_mode(label_mode)
        self.out_dir = Path(out_dir)
        self.tables = load_code_tables(code_dir, dataset_dir=dataset_dir, scheme=scheme)
        if self.label_mode == "canonical":
            for t in self.tables.values():
                t.require_groups()
        self.fingerprint = tables_fingerprint(self.tables, self.label_mode)
        self.bits = int(next(iter(self.tables.values())).bits)
        self.renderer = None
        self._scene: dict = {}
        self._occluders: dict | None = None

    def scene_files(self, scene_id: int) -> tuple[dict, dict]:
        if scene_id not in self._scene:
            self._scene = {scene_id: (self.ds.scene_gt(self.split, scene_id),
                                      self.ds.scene_camera(self.split, scene_id))}
        return self._scene[scene_id]

    def occluder_meshes(self) -> dict:
        if self._occluders is None:
            self._occluders = load_occluder_meshes(self.ds, self.tables)
        return self._occluders

    def done(self, scene_id: int, im_id: int) -> bool:
        m = read_marker(self.out_dir, scene_id, im_id)
        return m is not None and m.get("fingerprint") == self.fingerprint

    def dataset_masks(self, scene_id: int, im_id: int, targets: Sequence[int]
                      ) -> dict[int, tuple[np.ndarray, np.ndarray | None]]:
        """``{gt index: (visible (H, W) bool, amodal (H, W) bool or None)}`` of the targets whose
        dataset mask files exist: they give the masks and extend the windows."""
        ds_masks = {}
        for i in targets:
            pv = self.ds.mask_visib_path(self.split, scene_id, im_id, i)
            pa = self.ds.mask_path(self.split, scene_id, im_id, i)
            if pv.is_file():
                ds_masks[i] = (bop.load_mask(pv), bop.load_mask(pa) if pa.is_file() else None)
        return ds_masks

    def write_instance(self, scene_out: Path, im_id: int, gt_id: int, obj_id: int, w: dict,
                       ds_mask: tuple[np.ndarray, np.ndarray | None] | None) -> dict:
        """Write one instance's code and mask PNGs (window ``w`` of :func:`render_windows`; masks
        from the dataset when ``ds_mask`` is given, else rendered); returns its marker record."""
        x0, y0, ww, hh = w["window"]
        code = w["code"]
        if ds_mask is not None:
            vis_full, amo_full = ds_mask
            vis = vis_full[y0:y0 + hh, x0:x0 + ww]
            amo = amo_full[y0:y0 + hh, x0:x0 + ww] if amo_full is not None else w["amodal"] | vis
            source = "dataset"
        else:
            vis, amo, source = w["visib"], w["amodal"], "render"
        mask = (amo * MASK_BIT_AMODAL + vis * MASK_BIT_VISIB + (code >= 0) * MASK_BIT_CODE).astype(np.uint8)
        stem = _stem(im_id, gt_id)
        low = np.where(code >= 0, code & 0xFFFF, NO_CODE_PNG).astype(np.uint16)
        _write_png(scene_out / f"{stem}_code.png", low)
        if self.bits > 16:
            _write_png(scene_out / f"{stem}_codehi.png", np.where(code >= 0, code >> 16, 0).astype(np.uint16))
        _write_png(scene_out / f"{stem}_mask.png", mask)
        return {"gt_id": int(gt_id), "obj_id": int(obj_id), "window": [x0, y0, ww, hh],
                "px_amodal": int(amo.sum()), "px_visib": int(vis.sum()), "mask_source": source}

    def run(self, scene_id: int, im_id: int) -> int:
        """Label one image (unless done); returns the number of instances written."""
        if self.done(scene_id, im_id):
            return 0
        from symnet.render import Renderer

        gts, cams = self.scene_files(scene_id)
        if im_id not in cams:
            raise bop.BopFormatError(f"{self.ds.scene_camera_path(self.split, scene_id)}: "
                                     f"no camera for image {im_id}")
        K = cams[im_id]["cam_K"]
        width, height = bop.image_size(self.ds, self.split, scene_id, im_id)
        if self.renderer is None:
            self.renderer = Renderer(width, height, max_fbos=16)
            add_meshes(self.renderer, self.tables, label_mode=self.label_mode)
        gt = gts[im_id]
        instances = [(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gt]
        targets = [i for i, g in enumerate(gt) if g["obj_id"] in self.tables]
        ds_masks = self.dataset_masks(scene_id, im_id, targets)
        windows = []
        for i in targets:
            obj_id, R, t = instances[i]
            box = None
            if i in ds_masks:
                m = ds_masks[i][1] if ds_masks[i][1] is not None else ds_masks[i][0]
                ys, xs = np.nonzero(m)
                if len(xs):
                    box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            windows.append(project_window(hull_points(self.tables[obj_id]), R, t, K, width, height, box))
        need_render_visib = any(i not in ds_masks for i in targets)
        occ = {}
        if need_render_visib and any(g["obj_id"] not in self.tables for g in gt):
            occ = self.occluder_meshes()
            add_meshes(self.renderer, {}, occ)
        wins = render_windows(self.renderer, self.tables, instances, K, width, height,
                              targets=targets, visib=need_render_visib, occluder_meshes=occ,
                              windows=windows, label_mode=self.label_mode)
        scene_out = self.out_dir / f"{scene_id:06d}"
        records = [self.write_instance(scene_out, im_id, i, int(instances[i][0]), w, ds_masks.get(i))
                   for i, w in zip(targets, wins)]
        marker = {"fingerprint": self.fingerprint, "width": int(width), "height": int(height),
                  "instances": records}
        bop.save_json(scene_out / f"{im_id:06d}.json", marker)
        return len(records)


_WORKER_JOB: _LabelJob | None = None
_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_init(args: tuple) -> None:
    global _WORKER_JOB
    _WORKER_JOB = _LabelJob(*args)


def _worker_run(item: tuple[int, int]) -> int:
    return _WORKER_JOB.run(*item)


def cache_labels(dataset_dir: str | os.PathLike, split: str = "train_pbr", scheme: str = "symcode",
                 code_dir: str | os.PathLike | None = None, workers: int = 1,
                 shard: tuple[int, int] = (0, 1), *, progress: bool = True,
                 start_method: str = "spawn", label_mode: str = DEFAULT_LABEL_MODE) -> Path:
    """Render and cache the labels of every (image, instance) of ``split`` (this shard's images).

    Layout and format: see the module docstring. ``workers`` > 1 runs that many processes
    (``start_method`` spawn or forkserver; each makes its own GL context). ``shard=(I, N)``
    takes the images at positions I, I + N, ... of the sorted image list. Resumable: images
    with a done marker for the same code tables and label mode are skipped. ``label_mode``:
    ``canonical`` (default) or ``vertex`` (module doc). Returns the split's label folder.
    """
    from tqdm import tqdm

    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    dataset_dir = Path(dataset_dir)
    code_dir = Path(code_dir) if code_dir is not None else default_code_dir(dataset_dir, scheme)
    out_dir = labels_dir(dataset_dir, split, scheme)
    job = _LabelJob(str(dataset_dir), split, scheme, str(code_dir), str(out_dir), label_mode)  # validates early
    images = shard_images(list_images(dataset_dir, split), shard)
    info = {"format": LABELS_FORMAT, "scheme": scheme, "bits": job.bits, "code_dir": str(code_dir),
            "label_mode": job.label_mode, "fingerprint": job.fingerprint, "no_code_png": NO_CODE_PNG,
            "mask_bits": {"amodal": MASK_BIT_AMODAL, "visib": MASK_BIT_VISIB, "code": MASK_BIT_CODE}}
    old = read_labels_info(out_dir)
    if old != info:
        bop.save_json(out_dir / "labels_info.json", info)
    todo = [im for im in images if not job.done(*im)]
    bar = tqdm(total=len(images), initial=len(images) - len(todo), desc=f"labels {split} {shard[0]}/{shard[1]}",
               unit="img", disable=not progress)
    n_inst = 0
    if workers <= 1:
        for item in todo:
            n_inst += job.run(*item)
            bar.update(1)
            bar.set_postfix(instances=n_inst)
    else:
        ctx = mp.get_context(start_method)
        args = (str(dataset_dir), split, scheme, str(code_dir), str(out_dir), job.label_mode)
        # one BLAS thread per worker process (they are the parallelism); restored afterwards
        saved = {k: os.environ.get(k) for k in _BLAS_ENV}
        os.environ.update({k: "1" for k in _BLAS_ENV})
        try:
            with ctx.Pool(int(workers), initializer=_worker_init, initargs=(args,)) as pool:
                os.environ.update({k: v for k, v in saved.items() if v is not None})
                for k in [k for k, v in saved.items() if v is None]:
                    os.environ.pop(k, None)
                for n in pool.imap_unordered(_worker_run, todo, chunksize=2):
                    n_inst += n
                    bar.update(1)
                    bar.set_postfix(instances=n_inst)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    return out_dir


__all__ = ["InstanceLabels", "render_labels", "add_meshes", "render_windows", "codes_from_tri", "codes_from_xyz",
           "cache_labels", "check_label_mode", "load_occluder_meshes", "LABEL_MODES", "DEFAULT_LABEL_MODE",
           "load_code_tables", "tables_fingerprint", "labels_dir", "read_cached_instance",
           "read_marker", "read_labels_info", "list_images", "shard_images", "project_window",
           "default_code_dir", "NO_CODE_PNG", "MASK_BIT_AMODAL", "MASK_BIT_VISIB", "MASK_BIT_CODE"]
