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

plus ``DIR/obj_XXXXXX.json``: vertex counts per class, codes used, thresholds, timings, the
candidate symmetries, and the mean nearest-neighbour Hamming distance (locality).
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from symnet.bop import (
    ObjectModel,
    atomic_write,
    find_models_dir,
    load_models_info,
    load_object_models,
    save_json,
)
from symnet.symmetry import (
    DEFAULT_CONTINUOUS_STEPS,
    DEFAULT_THRESHOLD,
    MERGE_TOL,
    TYPE_CODES,
    analyse_model,
    load_parts,
)

SCHEMES = ("symcode", "zebrapose")
MAX_BITS = 20
_FIELDS = ("vertices", "faces", "codes", "bits", "sym_class", "main_vertices", "code_values",
           "code_point_offsets", "code_point_values", "code_main_points", "obj_id", "scheme")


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
    summary: dict = field(default_factory=dict, repr=False, compare=False)
    _tree: Any = field(default=None, repr=False, compare=False)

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


def build_table(vertices: np.ndarray, faces: np.ndarray, codes: np.ndarray, bits: int,
                sym_class: np.ndarray, main: np.ndarray, obj_id: int, scheme: str) -> CodeTable:
    """Assemble a :class:`CodeTable` (code point sets grouped by code)."""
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
        scheme=scheme)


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
    table = build_table(res.vertices, res.faces, codes, bits, res.sym_class, main, model.obj_id, scheme)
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
             bits=np.array(table.bits, dtype=np.int64), obj_id=np.array(table.obj_id, dtype=np.int64),
             scheme=np.array(table.scheme))
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())


def load_code_table(path: str | os.PathLike) -> CodeTable:
    """Read a code table npz; ValueError naming the file and the missing or bad field."""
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
    json_path = path.with_suffix(".json")
    summary = json.loads(json_path.read_text()) if json_path.is_file() else {}
    return CodeTable(
        vertices=data["vertices"].astype(np.float32), faces=data["faces"].astype(np.int64),
        codes=data["codes"].astype(np.uint32), bits=int(data["bits"]),
        sym_class=data["sym_class"].astype(np.int8), main_vertices=data["main_vertices"].astype(np.float32),
        code_values=data["code_values"].astype(np.uint32),
        code_point_offsets=data["code_point_offsets"].astype(np.int64),
        code_point_values=data["code_point_values"].astype(np.float32),
        code_main_points=data["code_main_points"].astype(np.float32), obj_id=int(data["obj_id"]),
        scheme=str(data["scheme"]), summary=summary)


def code_of_points(table: CodeTable, points: np.ndarray) -> np.ndarray:
    """Codes (n,) uint32 of points (n, 3) mm, model frame: the code of the nearest vertex."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    _, j = table.tree().query(p, workers=-1)
    return table.codes[j]


def encode_dataset(dataset_dir: str | os.PathLike, models_dir_name: str | None = None,
                   obj_ids: list[int] | None = None, bits: int = 16, scheme: str = "symcode",
                   parts_path: str | os.PathLike | None = None, out_dir: str | os.PathLike | None = None,
                   seed: int = 0, balanced: bool = True, min_vertices: int | None = None,
                   threshold: float = DEFAULT_THRESHOLD, verbose: bool = True) -> Path:
    """``symnet encode``: write ``obj_XXXXXX.npz`` + ``.json`` per object and ``summary.json``.

    dataset_dir: a BOP dataset folder (it may hold nothing but a models folder) or a models
    folder itself. Models folder: ``models_dir_name`` or the first of models, models_cad,
    models_eval with a models_info.json. Objects: ``obj_ids`` or all of models_info.json.
    Default output folder: ``dataset_dir/symcode`` or ``dataset_dir/zebrapose``.
    """
    bits = check_bits(bits)
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    dataset_dir = Path(dataset_dir)
    models_dir = find_models_dir(dataset_dir, models_dir_name)
    parts = load_parts(parts_path) if parts_path is not None else {}
    models = load_object_models(models_dir, obj_ids)
    unknown = sorted(set(parts) - set(load_models_info(models_dir / "models_info.json")))
    if unknown:
        raise ValueError(f"{parts_path}: object {unknown[0]} is not in {models_dir / 'models_info.json'}")
    out = Path(out_dir) if out_dir is not None else dataset_dir / scheme
    out.mkdir(parents=True, exist_ok=True)
    summaries = {}
    for obj_id, model in models.items():
        table = encode_object(model, bits, scheme, parts.get(obj_id), seed, balanced, min_vertices,
                              threshold)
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
    save_json(out / "summary.json", {str(k): v for k, v in summaries.items()})
    return out


__all__ = ["CodeTable", "encode_object", "encode_dataset", "load_code_table", "save_code_table",
           "code_of_points", "hierarchical_codes", "code_bits", "hamming", "nn_hamming",
           "check_bits", "TYPE_CODES"]
