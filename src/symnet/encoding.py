"""SymCode and ZebraPose surface codes: iterative balanced 2-means on main vertices.

``symcode``: the hierarchy runs on the main vertices of the correspondence sets
(:mod:`symnet.symmetry`), one point per set, so every vertex of one orbit (or of one flattened
ring of a continuous part) gets the same code. ``zebrapose``: the same hierarchy on the raw
(densified) vertices, symmetry ignored -- the one-to-one code of ZebraPose.

Code generation (paper Section III-C, "Iterative code generation"): ``d`` rounds; at round
``k`` every group with code ``c`` splits into ``c << 1`` and ``(c << 1) + 1``. A split is a
2-means (Lloyd, initialised along the group's principal axis); *balanced* (default) then cuts
the group at the median of the projection onto the direction between the two centroids
(equal halves, the first ``ceil(n/2)`` points along the direction get bit 0), *plain* keeps the
2-means assignment. All groups of a round are processed at once with numpy (bincount / stacked
3x3 eigh), never one call per group. Ties in the projection are broken by a seeded random key,
so the result is deterministic for a seed.

Bit order: bit ``k`` (``k = 0`` is the first, coarsest split) of code ``c`` is
``(c >> (bits - 1 - k)) & 1``.

Code table file ``DIR/obj_XXXXXX.npz`` (docs/interfaces.md, ``symnet.encoding``)::

    vertices           (N, 3) float32  densified mesh, mm, model frame
    faces              (M, 3) int64
    codes              (N,)   uint32   code of each vertex
    bits               ()     int      d
    sym_class          (N,)   int8     0 none, 1 continuous, 2 discrete, 3 n-fold
    main_vertices      (N, 3) float32  main vertex of each vertex's correspondence set, mm
    code_values        (C,)   uint32   codes present, sorted
    code_point_offsets (C+1,) int64
    code_point_values  (P, 3) float32  points of the correspondence set of code_values[i]:
                                       code_point_values[offsets[i]:offsets[i+1]] (all
                                       vertices carrying that code), mm
    code_main_points   (C, 3) float32  mean of the main vertices of each code, mm
    obj_id             ()     int
    scheme             ()     str      'symcode' or 'zebrapose'

Symmetry groups (what :func:`codes_of_points` needs to canonicalise a surface point; tables
written before they existed load, and :func:`codes_of_points` then asks to re-run
``symnet encode``)::

    group_id                (N,)     int16    group of each vertex: 0 = no symmetry, g >= 1 =
                                              the (g-1)-th candidate symmetry of the summary
    group_kind              (G,)     int8     sym_class of each group (0 for group 0)
    group_transform_offsets (G+1,)   int64
    group_transforms        (T,4,4)  float64  the discrete group of group g, identity first:
                                              group_transforms[offsets[g]:offsets[g+1]], mm
                                              (continuous: its discrete part, identity alone
                                              when none; group 0: identity)
    group_axis              (G,3)    float64  unit axis (continuous / n-fold; 0 otherwise)
    group_offset            (G,3)    float64  a point of the axis, mm (0 otherwise)
    original_faces          (M0,3)   int64    faces of the model before densification; they index
                                              the first vertices (densification keeps the original
                                              vertices first), same surface as ``faces``

plus ``DIR/obj_XXXXXX.json``: vertex counts per class, codes used, thresholds, timings, the
candidate symmetries, and the mean nearest-neighbour Hamming distance (locality).
"""

from __future__ import annotations

import io
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from symnet.bop import (
    ObjectModel,
    _load_json,
    atomic_write,
    find_models_dir,
    load_models_info,
    load_object_models,
    save_json,
)
from symnet.config import CHOICES
from symnet.symmetry import (
    DEFAULT_CONTINUOUS_STEPS,
    DEFAULT_THRESHOLD,
    MERGE_TOL,
    SYM_NONE,
    TYPE_CODES,
    analyse_model,
    canonical_points,
    load_parts,
)

SCHEMES = CHOICES["data.scheme"]  # one list: the Literal of config.DataConfig.scheme
MAX_BITS = 20
_FIELDS = ("vertices", "faces", "codes", "bits", "sym_class", "main_vertices", "code_values",
           "code_point_offsets", "code_point_values", "code_main_points", "obj_id", "scheme")
# additive fields (symmetry groups, original mesh); optional when loading
_GROUP_FIELDS = ("group_id", "group_kind", "group_transform_offsets", "group_transforms", "group_axis",
                 "group_offset", "original_faces")
# signed-sum quantisation of the main-vertex rule, relative to the model size (symmetry.main_vertices)
_TIE_TOL_REL = 1e-6


def check_bits(bits: Any) -> int:
    """``bits`` as int; ValueError unless an integer in 1..20."""
    if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)) or not 1 <= bits <= MAX_BITS:
        raise ValueError(f"bits (code length d) must be an integer from 1 to {MAX_BITS}, got {bits!r}")
    return int(bits)


# --------------------------------------------------------------------------------------
# Hierarchical 2-means


def _group_sums(values: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group sums of (n, k) ``values`` -> (G, k)."""
    return np.stack([np.bincount(groups, weights=values[:, j], minlength=n_groups)
                     for j in range(values.shape[1])], axis=1)


def _principal_axes(x: np.ndarray, groups: np.ndarray, n_groups: int, counts: np.ndarray,
                    mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest principal axis (G, 3) and its standard deviation (G,) of every group."""
    c = x - mean[groups]
    prods = np.column_stack([c[:, 0] * c[:, 0], c[:, 0] * c[:, 1], c[:, 0] * c[:, 2],
                             c[:, 1] * c[:, 1], c[:, 1] * c[:, 2], c[:, 2] * c[:, 2]])
    s = _group_sums(prods, groups, n_groups) / np.maximum(counts, 1)[:, None]
    cov = np.stack([s[:, [0, 1, 2]], s[:, [1, 3, 4]], s[:, [2, 4, 5]]], axis=1)
    w, v = np.linalg.eigh(cov)
    axis = v[:, :, -1]
    # fixed sign: largest-magnitude component positive (deterministic direction)
    big = np.abs(axis).argmax(axis=1)
    axis *= np.sign(axis[np.arange(len(axis)), big])[:, None] + (axis[np.arange(len(axis)), big] == 0)[:, None]
    return axis, np.sqrt(np.maximum(w[:, -1], 0))


def _side(x: np.ndarray, groups: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """(n,) bool: point nearer to its group's centroid c1 than to c0."""
    return np.einsum("ij,ij->i", x - 0.5 * (c0 + c1)[groups], (c1 - c0)[groups]) > 0


def hierarchical_codes(points: np.ndarray, bits: int, balanced: bool = True, seed: int = 0,
                       lloyd_iters: int = 6) -> np.ndarray:
    """Codes (n,) uint32 of ``points`` (n, 3) by ``bits`` rounds of 2-means (module doc)."""
    bits = check_bits(bits)
    x = np.asarray(points, dtype=np.float64)
    n = len(x)
    codes = np.zeros(n, dtype=np.int64)
    if n == 0:
        return codes.astype(np.uint32)
    tie = np.random.default_rng(seed).random(n)
    idx = np.arange(n)
    for level in range(bits):
        G = 1 << level
        counts = np.bincount(codes, minlength=G).astype(np.float64)
        safe = np.maximum(counts, 1)[:, None]
        mean = _group_sums(x, codes, G) / safe
        axis, sd = _principal_axes(x, codes, G, counts, mean)
        c0 = mean - sd[:, None] * axis
        c1 = mean + sd[:, None] * axis
        total = mean * safe
        for _ in range(lloyd_iters):
            # nearer to c1 than to c0  <=>  (x - (c0 + c1) / 2) . (c1 - c0) > 0
            side = _side(x, codes, c0, c1)
            w = side.astype(np.float64)
            n1 = np.bincount(codes, weights=w, minlength=G)
            n0 = counts - n1
            s1 = _group_sums(x * w[:, None], codes, G)
            s0 = total - s1
            # an emptied cluster keeps its previous centroid
            c0 = np.where(n0[:, None] > 0, s0 / np.maximum(n0, 1)[:, None], c0)
            c1 = np.where(n1[:, None] > 0, s1 / np.maximum(n1, 1)[:, None], c1)
        if balanced:
            direction = c1 - c0
            degenerate = np.linalg.norm(direction, axis=1) < 1e-12
            direction[degenerate] = axis[degenerate]
            proj = np.einsum("ij,ij->i", x - mean[codes], direction[codes])
            order = np.lexsort((tie, proj, codes))
            start = np.concatenate([[0], np.cumsum(counts).astype(np.int64)[:-1]])
            rank = np.empty(n, dtype=np.int64)
            rank[order] = idx - start[codes[order]]
            n_g = counts.astype(np.int64)[codes]
            bit = rank >= (n_g + 1) // 2
        else:
            bit = _side(x, codes, c0, c1)
        codes = (codes << 1) + bit
    return codes.astype(np.uint32)


def code_bits(codes: np.ndarray, bits: int) -> np.ndarray:
    """(..., ) codes -> (..., bits) uint8, column k = bit k (k = 0 coarsest)."""
    shifts = np.arange(bits - 1, -1, -1, dtype=np.uint32)
    return ((np.asarray(codes, dtype=np.uint32)[..., None] >> shifts) & 1).astype(np.uint8)


def hamming(a: np.ndarray, b: np.ndarray, bits: int, first: int | None = None) -> np.ndarray:
    """Hamming distance between codes ``a`` and ``b`` over their first ``first`` bits (default all)."""
    k = bits if first is None else first
    x = (np.asarray(a, dtype=np.uint32) ^ np.asarray(b, dtype=np.uint32)) >> np.uint32(bits - k)
    return np.unpackbits(x.astype(">u4").view(np.uint8).reshape(*x.shape, 4), axis=-1).sum(axis=-1)


# --------------------------------------------------------------------------------------
# Code tables


@dataclass
class CodeTable:
    """A code table (fields as in the module doc / docs/interfaces.md)."""

    vertices: np.ndarray
    faces: np.ndarray
    codes: np.ndarray
    bits: int
    sym_class: np.ndarray
    main_vertices: np.ndarray
    code_values: np.ndarray
    code_point_offsets: np.ndarray
    code_point_values: np.ndarray
    code_main_points: np.ndarray
    obj_id: int
    scheme: str
    group_id: np.ndarray | None = None
    group_kind: np.ndarray | None = None
    group_transform_offsets: np.ndarray | None = None
    group_transforms: np.ndarray | None = None
    group_axis: np.ndarray | None = None
    group_offset: np.ndarray | None = None
    original_faces: np.ndarray | None = None
    summary: dict = field(default_factory=dict, repr=False, compare=False)
    _tree: Any = field(default=None, repr=False, compare=False)
    _group_lookup: dict = field(default_factory=dict, repr=False, compare=False)  # caches

    def code_points(self, code: int) -> np.ndarray:
        """(P, 3) float32 mm: the correspondence set of ``code`` (empty if the code is unused)."""
        i = int(np.searchsorted(self.code_values, code))
        if i >= len(self.code_values) or self.code_values[i] != code:
            return np.zeros((0, 3), dtype=np.float32)
        return self.code_point_values[self.code_point_offsets[i]:self.code_point_offsets[i + 1]]

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.vertices)
        return self._tree

    def has_groups(self) -> bool:
        """Whether the table holds the symmetry-group fields (tables written since they exist)."""
        return all(getattr(self, k) is not None for k in _GROUP_FIELDS)

    def require_groups(self) -> None:
        """ValueError telling the user to re-run ``symnet encode`` when group fields are missing."""
        missing = [k for k in _GROUP_FIELDS if getattr(self, k) is None]
        if missing:
            raise ValueError(f"code table of object {self.obj_id} lacks {', '.join(missing)} (written by an "
                             f"older symnet); re-run `symnet encode` to rewrite it")

    def original_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (N0,3) float32 mm, faces (M0,3) int64)``: the mesh before densification
        (the same surface with far fewer faces: cheaper to render)."""
        self.require_groups()
        n0 = int(self.original_faces.max()) + 1 if len(self.original_faces) else 0
        return self.vertices[:n0], self.original_faces

    def group_transforms_Rt(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R (K,3,3), t (K,3) mm)`` of group ``g`` (identity first)."""
        m = self.group_transforms[self.group_transform_offsets[g]:self.group_transform_offsets[g + 1]]
        return m[:, :3, :3], m[:, :3, 3]

    def tie_tol(self) -> float:
        """Signed-sum quantisation (mm) of the main-vertex rule: 1e-6 of the mesh's bounding-box
        diagonal (about its diameter; cached)."""
        if "tie_tol" not in self._group_lookup:
            extent = self.vertices.max(0).astype(np.float64) - self.vertices.min(0)
            self._group_lookup["tie_tol"] = _TIE_TOL_REL * float(np.linalg.norm(extent))
        return self._group_lookup["tie_tol"]

    def groups_present(self) -> np.ndarray:
        """Sorted ids (k,) of the groups that have vertices (cached)."""
        if "present" not in self._group_lookup:
            self._group_lookup["present"] = np.unique(self.group_id)
        return self._group_lookup["present"]

    def group_lookup(self, g: int) -> tuple[cKDTree, np.ndarray]:
        """KD-tree over the distinct main vertices of group ``g``'s vertices and their codes
        (K,) int64 (cached)."""
        hit = self._group_lookup.get(g)
        if hit is None:
            sel = np.flatnonzero(self.group_id == g)
            pts, first = np.unique(self.main_vertices[sel], axis=0, return_index=True)
            hit = (cKDTree(pts.astype(np.float64)), self.codes[sel[first]].astype(np.int64))
            self._group_lookup[g] = hit
        return hit


def build_table(vertices: np.ndarray, faces: np.ndarray, codes: np.ndarray, bits: int,
                sym_class: np.ndarray, main: np.ndarray, obj_id: int, scheme: str,
                groups: dict | None = None) -> CodeTable:
    """Assemble a :class:`CodeTable` (code point sets grouped by code); ``groups``: the group
    fields (:func:`group_fields`), left unset when None."""
    codes = np.asarray(codes, dtype=np.uint32)
    order = np.argsort(codes, kind="stable")
    code_values, first, counts = np.unique(codes[order], return_index=True, return_counts=True)
    offsets = np.concatenate([first, [len(codes)]]).astype(np.int64)
    inv = np.searchsorted(code_values, codes)
    sums = np.stack([np.bincount(inv, weights=main[:, j], minlength=len(code_values))
                     for j in range(3)], axis=1)
    return CodeTable(
        vertices=np.asarray(vertices, dtype=np.float32), faces=np.asarray(faces, dtype=np.int64),
        codes=codes, bits=int(bits), sym_class=np.asarray(sym_class, dtype=np.int8),
        main_vertices=np.asarray(main, dtype=np.float32), code_values=code_values.astype(np.uint32),
        code_point_offsets=offsets, code_point_values=np.asarray(vertices, np.float32)[order],
        code_main_points=(sums / counts[:, None]).astype(np.float32), obj_id=int(obj_id),
        scheme=scheme, **(groups or {}))


def group_fields(candidate_of_vertex: np.ndarray, candidates: list, original_faces: np.ndarray) -> dict:
    """The group fields of a code table (module doc) from the per-vertex candidate index (N,)
    (-1 = none) and the candidates of :func:`symnet.symmetry.analyse_model`."""
    mats = [np.eye(4)[None]]
    kinds, axes, offsets = [SYM_NONE], [np.zeros(3)], [np.zeros(3)]
    for c in candidates:
        m = np.tile(np.eye(4), (len(c.group_R), 1, 1))
        m[:, :3, :3] = c.group_R
        m[:, :3, 3] = c.group_t
        mats.append(m)
        kinds.append(int(c.kind))
        axes.append(np.zeros(3) if c.axis is None else np.asarray(c.axis, np.float64))
        offsets.append(np.zeros(3) if c.offset is None else np.asarray(c.offset, np.float64))
    if len(candidates) >= np.iinfo(np.int16).max:
        raise ValueError(f"{len(candidates)} candidate symmetries: more than group_id (int16) holds")
    return {"group_id": (np.asarray(candidate_of_vertex, np.int64) + 1).astype(np.int16),
            "group_kind": np.asarray(kinds, np.int8),
            "group_transform_offsets": np.concatenate([[0], np.cumsum([len(m) for m in mats])]).astype(np.int64),
            "group_transforms": np.concatenate(mats).astype(np.float64),
            "group_axis": np.stack(axes), "group_offset": np.stack(offsets),
            "original_faces": np.asarray(original_faces, np.int64).reshape(-1, 3)}


def nn_hamming(table: CodeTable) -> float:
    """Mean Hamming distance (bits) between each vertex's code and its nearest other vertex's."""
    _, j = table.tree().query(table.vertices, k=2, workers=-1)
    return float(hamming(table.codes, table.codes[j[:, 1]], table.bits).mean())


def encode_object(model: ObjectModel, bits: int = 16, scheme: str = "symcode",
                  parts: dict | None = None, seed: int = 0, balanced: bool = True,
                  min_vertices: int | None = None, threshold: float = DEFAULT_THRESHOLD,
                  continuous_steps: int = DEFAULT_CONTINUOUS_STEPS) -> CodeTable:
    """Code table of one object.

    ``parts``: this object's parts-file entry (``symmetry.validate_parts(...)[obj_id]``).
    ``scheme='zebrapose'``: codes on the raw vertices (symmetry ignored); ``sym_class`` is still
    the classification (for pictures and per-class evaluation) and ``main_vertices`` are the
    vertices themselves. The returned table's ``summary`` holds the JSON summary.
    """
    bits = check_bits(bits)
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    t0 = time.perf_counter()
    res = analyse_model(model.vertices, model.faces, model.info, parts, min_vertices, threshold,
                        continuous_steps, where=f"object {model.obj_id}")
    t1 = time.perf_counter()
    if scheme == "symcode":
        main, orbit_id = res.main_vertices, res.orbit_id
    else:
        main = res.vertices
        q = np.round(main.astype(np.float64) / (MERGE_TOL * res.diameter)).astype(np.int64)
        _, orbit_id = np.unique(q, axis=0, return_inverse=True)
        orbit_id = orbit_id.reshape(-1)
    # one point per correspondence set (the first main vertex of each id)
    uniq_first = np.zeros(int(orbit_id.max()) + 1, dtype=np.int64)
    uniq_first[orbit_id[::-1]] = np.arange(len(orbit_id))[::-1]
    set_codes = hierarchical_codes(main[uniq_first], bits, balanced, seed)
    codes = set_codes[orbit_id]
    t2 = time.perf_counter()
    table = build_table(res.vertices, res.faces, codes, bits, res.sym_class, main, model.obj_id, scheme,
                        group_fields(res.candidate, res.candidates, model.faces))
    t3 = time.perf_counter()
    table.summary = {
        "obj_id": int(model.obj_id), "scheme": scheme, "bits": bits, "seed": int(seed),
        "balanced": bool(balanced), "annotated_symmetry": model.symmetry_type,
        "num_vertices_original": int(len(model.vertices)), "num_vertices": int(len(res.vertices)),
        "num_faces": int(len(res.faces)), "vertex_counts": res.counts(),
        "num_correspondence_sets": int(len(uniq_first)), "codes_used": int(len(table.code_values)),
        "codes_possible": int(min(2**bits, len(uniq_first))),
        "threshold_rel_diameter": float(threshold), "threshold_mm": float(threshold * res.diameter),
        "diameter_mm": res.diameter, "min_vertices": res.min_vertices,
        "continuous_steps": int(continuous_steps),
        "candidates": [c.describe() for c in res.candidates],
        "time_s": {**{k: round(v, 4) for k, v in res.timings.items()},
                   "codes_s": round(t2 - t1, 4), "table_s": round(t3 - t2, 4),
                   "total_s": round(t3 - t0, 4)},
    }
    return table


def save_code_table(path: str | os.PathLike, table: CodeTable) -> None:
    """Write ``table`` as npz (atomically)."""
    buf = io.BytesIO()
    np.savez(buf, **{k: getattr(table, k) for k in _FIELDS if k not in ("bits", "obj_id", "scheme")},
             **{k: getattr(table, k) for k in _GROUP_FIELDS if getattr(table, k) is not None},
             bits=np.array(table.bits, dtype=np.int64), obj_id=np.array(table.obj_id, dtype=np.int64),
             scheme=np.array(table.scheme))
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())


_TABLE_NAME = re.compile(r"obj_(\d{6})\.npz")


def code_table_paths(code_dir: str | os.PathLike) -> dict[int, Path]:
    """``{obj_id: code_dir/obj_XXXXXX.npz}`` of the tables in ``code_dir`` (none when it is not a
    folder). Any other ``obj_*.npz`` raises ValueError naming it: ``obj_000004_backup.npz`` read
    as object 4 would shadow (or be shadowed by) the real table, ``obj_old.npz`` has no id."""
    code_dir = Path(code_dir)
    out = {}
    for p in sorted(code_dir.glob("obj_*.npz")) if code_dir.is_dir() else []:
        m = _TABLE_NAME.fullmatch(p.name)
        if m is None:
            raise ValueError(f"{p}: not a code table name (expected obj_XXXXXX.npz, the object id in six "
                             f"digits); move the file out of {code_dir}")
        out[int(m.group(1))] = p
    return out


def load_code_table(path: str | os.PathLike) -> CodeTable:
    """Read a code table npz; ValueError naming the file and the missing or bad field, or an
    object id other than the file name's (a table copied under another object's name)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: code table not found (run `symnet encode`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"{path}: not a readable npz code table ({e})") from None
    missing = [k for k in _FIELDS if k not in data]
    if missing:
        raise ValueError(f"{path}: code table lacks field(s) {', '.join(missing)}")
    n = len(data["vertices"])
    for k in ("codes", "sym_class", "main_vertices"):
        if len(data[k]) != n:
            raise ValueError(f"{path}: field {k!r} has {len(data[k])} rows, vertices has {n}")
    groups = {k: data.get(k) for k in _GROUP_FIELDS}
    if groups["group_id"] is not None and len(groups["group_id"]) != n:
        raise ValueError(f"{path}: field 'group_id' has {len(groups['group_id'])} rows, vertices has {n}")
    if groups["group_kind"] is not None and groups["group_transform_offsets"] is not None and \
            len(groups["group_transform_offsets"]) != len(groups["group_kind"]) + 1:
        raise ValueError(f"{path}: field 'group_transform_offsets' needs {len(groups['group_kind']) + 1} entries")
    name = _TABLE_NAME.fullmatch(path.name)
    if name is not None and int(name.group(1)) != int(data["obj_id"]):
        raise ValueError(f"{path}: holds the code table of object {int(data['obj_id'])}, the file name says "
                         f"object {int(name.group(1))} (run `symnet encode` for it)")
    json_path = path.with_suffix(".json")
    summary = _load_json(json_path) if json_path.is_file() else {}
    return CodeTable(
        vertices=data["vertices"].astype(np.float32), faces=data["faces"].astype(np.int64),
        codes=data["codes"].astype(np.uint32), bits=int(data["bits"]),
        sym_class=data["sym_class"].astype(np.int8), main_vertices=data["main_vertices"].astype(np.float32),
        code_values=data["code_values"].astype(np.uint32),
        code_point_offsets=data["code_point_offsets"].astype(np.int64),
        code_point_values=data["code_point_values"].astype(np.float32),
        code_main_points=data["code_main_points"].astype(np.float32), obj_id=int(data["obj_id"]),
        scheme=str(data["scheme"]), summary=summary, **groups)


def code_of_points(table: CodeTable, points: np.ndarray) -> np.ndarray:
    """Codes (n,) uint32 of points (n, 3) mm, model frame: the code of the nearest vertex."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    _, j = table.tree().query(p, workers=-1)
    return table.codes[j]


def codes_of_points(table: CodeTable, points: np.ndarray) -> np.ndarray:
    """Canonical-point codes (P,) int64 of surface points (P, 3) mm, model frame.

    ``zebrapose``: the nearest vertex's code (one-to-one). ``symcode``: the point takes the
    symmetry group of its nearest (densified) vertex, is canonicalised analytically under that
    group (:func:`symnet.symmetry.canonical_points`: the image the main-vertex rule picks, or
    the flattening about the axis) and takes the code of the nearest main vertex among the
    vertices of that group. So ``codes_of_points(m x) == codes_of_points(x)`` for every
    element ``m`` of the group wherever the mesh has the symmetry (the nearest vertices of
    ``x`` and ``m x`` are in the same group), independent of the triangulation. Every code
    returned is a code of the table. Needs the group fields (ValueError asking to re-run
    ``symnet encode`` otherwise).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if table.scheme == "zebrapose" or len(p) == 0:
        return table.codes[table.tree().query(p, workers=-1)[1]].astype(np.int64)
    table.require_groups()
    groups = table.groups_present()
    if len(groups) == 1 and table.group_kind[groups[0]] != SYM_NONE:
        # one symmetric group for the whole mesh: no need to look the group up per point
        out = np.zeros(len(p), np.int64)
        g = np.full(len(p), groups[0], np.int64)
    else:
        _, j = table.tree().query(p, workers=-1)
        out = table.codes[j].astype(np.int64)
        g = table.group_id[j].astype(np.int64)
    tol = table.tie_tol()
    for gid in np.unique(g):
        if table.group_kind[gid] == SYM_NONE:
            continue  # no symmetry: the vertex is its own main vertex
        sel = np.flatnonzero(g == gid)
        R, t = table.group_transforms_Rt(int(gid))
        c = canonical_points(p[sel], int(table.group_kind[gid]), R, t, table.group_axis[gid],
                             table.group_offset[gid], tol)
        tree, codes = table.group_lookup(int(gid))
        out[sel] = codes[tree.query(c, workers=-1)[1]]
    return out


def dataset_parts_path(dataset_dir: str | os.PathLike) -> Path | None:
    """``DATASET_DIR/parts.json`` when that file exists (``symnet synth`` writes it for the
    built-in mixture object), else None: the parts file ``symnet encode`` uses by default, so that
    a synthetic dataset's tables are the demo's."""
    path = Path(dataset_dir) / "parts.json"
    return path if path.is_file() else None


def encode_dataset(dataset_dir: str | os.PathLike, models_dir_name: str | None = None,
                   obj_ids: list[int] | None = None, bits: int = 16, scheme: str = "symcode",
                   parts_path: str | os.PathLike | None = None, out_dir: str | os.PathLike | None = None,
                   seed: int = 0, balanced: bool = True, min_vertices: int | None = None,
                   threshold: float = DEFAULT_THRESHOLD, verbose: bool = True) -> Path:
    """``symnet encode``: write ``obj_XXXXXX.npz`` + ``.json`` per object and ``summary.json``.

    dataset_dir: a BOP dataset folder (it may hold nothing but a models folder) or a models
    folder itself. Models folder: ``models_dir_name`` or the first of models, models_cad,
    models_eval with a models_info.json. Objects: ``obj_ids`` or all of models_info.json.
    Default output folder: ``dataset_dir/symcode`` or ``dataset_dir/zebrapose``. ``parts_path``:
    a parts file, or None for none (``symnet encode`` defaults to :func:`dataset_parts_path`).
    """
    bits = check_bits(bits)
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if obj_ids is not None and len(obj_ids) == 0:  # it wrote an empty summary.json and no table
        raise ValueError("obj_ids: give at least one object id (None: every object of models_info.json)")
    dataset_dir = Path(dataset_dir)
    models_dir = find_models_dir(dataset_dir, models_dir_name)
    parts = load_parts(parts_path) if parts_path is not None else {}
    models = load_object_models(models_dir, obj_ids)
    unknown = sorted(set(parts) - set(load_models_info(models_dir / "models_info.json")))
    if unknown:
        raise ValueError(f"{parts_path}: object {unknown[0]} is not in {models_dir / 'models_info.json'}")
    out = Path(out_dir) if out_dir is not None else dataset_dir / scheme
    others = _tables_kept(out, set(models), bits, scheme)
    out.mkdir(parents=True, exist_ok=True)
    old_summary = _load_json(out / "summary.json") if (out / "summary.json").is_file() else {}
    summaries = {o: old_summary[str(o)] for o in sorted(others) if str(o) in old_summary}
    for obj_id, model in models.items():
        try:
            table = encode_object(model, bits, scheme, parts.get(obj_id), seed, balanced, min_vertices,
                                  threshold)
        except ValueError as e:
            if obj_id not in parts:
                raise
            raise ValueError(f"{e} (object {obj_id}'s entry of the parts file {parts_path})") from None
        table.summary["nn_hamming_bits"] = round(nn_hamming(table), 4)
        table.summary["models_dir"] = str(models_dir)
        save_code_table(out / f"obj_{obj_id:06d}.npz", table)
        save_json(out / f"obj_{obj_id:06d}.json", table.summary)
        summaries[obj_id] = table.summary
        if verbose:
            s = table.summary
            print(f"obj {obj_id:6d}: {s['num_vertices']} vertices {s['vertex_counts']}, "
                  f"{s['codes_used']} codes, NN Hamming {s['nn_hamming_bits']:.2f} bits, "
                  f"{s['time_s']['total_s']:.2f} s", flush=True)
    save_json(out / "summary.json", {str(k): v for k, v in sorted(summaries.items())})
    return out


def _tables_kept(out: Path, encoding: set[int], bits: int, scheme: str) -> set[int]:
    """Ids of the tables in ``out`` that an encode of the objects ``encoding`` keeps; ValueError
    when one has another number of bits or scheme (the folder would mix code lengths)."""
    kept = set()
    for obj_id, p in code_table_paths(out).items():
        if obj_id in encoding:
            continue
        old = load_code_table(p)  # a broken table is named, not a numpy / zipfile traceback
        old_bits, old_scheme = int(old.bits), str(old.scheme)
        if (old_bits, old_scheme) != (bits, scheme):
            raise ValueError(f"{out}: holds {p.name} ({old_bits} bits, {old_scheme}), which this encode "
                             f"({bits} bits, {scheme}) of objects {sorted(encoding)} would leave beside "
                             f"tables of another code length: encode every object, or choose another --out")
        kept.add(obj_id)
    return kept


__all__ = ["CodeTable", "encode_object", "encode_dataset", "dataset_parts_path", "load_code_table", "save_code_table", "code_table_paths",
           "code_of_points", "codes_of_points", "group_fields", "hierarchical_codes", "code_bits", "hamming", "nn_hamming",
           "check_bits", "TYPE_CODES"]
