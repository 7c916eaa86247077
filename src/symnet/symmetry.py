"""Per-vertex symmetry classification, one-to-many correspondences and main vertices.

Pipeline (paper Section III-C): densify the mesh, build the candidate symmetries of the object
(from its BOP annotation and an optional parts file), classify every vertex by the error
``e_j,sym`` of each candidate in priority order, and give every vertex the *main vertex* of its
correspondence set (orbit). Vertices whose main vertices coincide share one code
(:mod:`symnet.encoding`).

Classes (``sym_class``, int8): 0 none, 1 continuous, 2 discrete, 3 n-fold.

Error of a candidate with transforms ``m_1..m_K`` (identity excluded) at vertex ``P``: the summed
distance ``e = sum_k |m_k P - P_near|`` where ``P_near`` is the nearest vertex of the densified
mesh (the surface is densely sampled, so this is the point-to-surface distance up to half a
vertex spacing). A vertex takes the candidate when ``e / K <= threshold * diameter`` (the
threshold is relative to the model diameter and applies to the mean over transforms, so one
value serves candidates with any number of transforms). Priority: discrete > n-fold >
continuous > none; a vertex taken by a higher-priority candidate is not tested again. One
exception: an annotation with *both* a continuous and discrete symmetries (a cylinder that may
also be flipped) is one candidate, class continuous, whose group is every rotation about the
axis composed with the discrete transforms; it is tested before the plain discrete candidate
because its group contains the discrete one. A parts file's ``symmetries`` with both
``continuous`` and ``discrete`` entries are combined the same way. A parts file's ``discrete``
entries on an object whose annotation has discrete symmetries give one more candidate, the group
that the annotation's and the part's transforms generate (:func:`close_group`; a box body with its
flips under a boss that keeps only the half turn about z), tested before the annotation's own
and each part transform alone, which stay for the vertices it misses.

Main vertices (all in the model frame, mm):

- none: the vertex itself.
- discrete / n-fold: the fundamental region is ``{P : key(P) >= key(m P) for all m}`` with
  key = signed sum ``x + y + z`` (compared on a grid of 1e-6 diameter), ties broken by the
  largest ``x``, then ``y``, then ``z``. For a rigid group and ``w = (1, 1, 1)`` the region
  ``{P : w.P >= w.(m P)}`` is an intersection of half-spaces, hence one connected region (the
  paper's ``|x|+|y|+|z|`` is the same for every member of an orbit under a rotation about a
  coordinate axis and decides nothing). A vertex in the region is its own main vertex; any
  other vertex takes the region vertex nearest to its best image ``m* P`` (nearest-neighbour
  matching; a partner farther than the threshold is missing and the vertex stays its own main
  vertex). An orbit is the set of vertices sharing a main vertex.
- continuous: the flattening ``P~ = o + r e1 + h a`` with ``h = (P - o).a``,
  ``r = |P - o - h a|`` in the frame of the axis ``a`` through the offset ``o`` (``e1`` is the
  model x axis made perpendicular to ``a``, or y when ``a`` is along x); for the z axis through
  the origin this is the paper's ``(sqrt(x^2 + y^2), 0, z)``. With discrete transforms as well,
  the flattening of the member ``m_d P`` with the largest signed sum.

Parts file (JSON), the annotation step for mixture and almost-symmetric objects::

    {
      "<obj_id>": {
        "symmetries": {                                   # optional extra candidates
          "continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
          "discrete":   [[16 numbers, row-major 4x4, mm]],
          "nfold":      [{"axis": [0, 0, 1], "offset": [0, 0, 0], "n": 6}]
        },
        "regions": [                                       # optional
          {"name": "cap",                                  # optional, used in messages
           "slab": {"axis": [0, 0, 1], "offset": [0, 0, 0], "min": 20.0, "max": 35.0},
           "assign": "none"},
          {"box": {"min": [-10, -10, -5], "max": [10, 10, 5]},
           "allow": ["continuous"]},
          {"vertices": [0, 1, 2, 17], "assign": "nfold"}
        ]
      }
    }

Keys of an object entry: ``symmetries``, ``regions``. A region has exactly one shape --
``slab`` (points with ``min <= (P - offset).a/|a| < max``, mm; ``offset`` defaults to the
origin), ``box`` (axis-aligned, ``min <= P <= max`` per coordinate, mm) or ``vertices``
(indices into the original, not densified, mesh; a densified vertex belongs to the region of
its nearest original vertex) -- and either ``assign`` (one type: every vertex of the region gets
it without an error test, using the first candidate of that type) or ``allow`` (the list of
types tested there, in priority order; ``[]`` means none). Types: ``none``, ``continuous``,
``discrete``, ``nfold``. Vertices outside every region are tested against every candidate.
Regions must not overlap and must each hold at least one vertex; an axis must have non-zero
length; unknown keys are errors. Every error is a ``ValueError`` naming the file, the object
and the region.

ZebraPoseSAT (:func:`closest_symmetric_pose`): maps a GT pose to its symmetric equivalent
closest to a canonical rotation in Frobenius norm (Pitteri et al. 2019).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from symnet.bop import _is_number, _load_json
from symnet.geometry import rotation_about_axis, transform_points

SYM_NONE, SYM_CONTINUOUS, SYM_DISCRETE, SYM_NFOLD = 0, 1, 2, 3
TYPE_CODES = {"none": SYM_NONE, "continuous": SYM_CONTINUOUS, "discrete": SYM_DISCRETE,
              "nfold": SYM_NFOLD}
TYPE_NAMES = {v: k for k, v in TYPE_CODES.items()}

# 2**16 codes need more than 2**16 main vertices; the margin covers vertices merged by
# symmetry being fewer than the raw count for one-to-one objects.
DEFAULT_MIN_VERTICES = 2**16 + 2**13
# Continuous parts flatten onto a 1-D profile, so a code boundary on it is crossed far more
# often by the nearest-vertex jitter of a rotated point than a boundary on a surface; objects
# with a continuous candidate get this many times the vertices (measured on T-LESS 2 and 3:
# first-4-bit agreement of rotated points 0.934 / 0.943 at 1x, 0.960 / 0.951 at 2x).
CONTINUOUS_DENSITY_FACTOR = 2
# Mean error per transform, relative to the diameter. Measured on the 30 T-LESS models
# densified to DEFAULT_MIN_VERTICES: symmetric vertices stay well under it (see tests).
DEFAULT_THRESHOLD = 0.01
# Rotations tested for continuous symmetry (2 pi i / K, i = 1..K-1).
DEFAULT_CONTINUOUS_STEPS = 6
# Main vertices closer than this (relative to the diameter) are one correspondence set.
MERGE_TOL = 1e-5


# --------------------------------------------------------------------------------------
# Densification


def densify(vertices: np.ndarray, faces: np.ndarray, min_vertices: int = DEFAULT_MIN_VERTICES,
            max_rounds: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint-subdivide long edges until the mesh has at least ``min_vertices`` vertices.

    vertices (N, 3) float mm, faces (M, 3) int. Each round bisects every edge longer than a
    maximum length at one shared midpoint (trimesh ``subdivide_to_size``, no T-junctions); the
    length shrinks until the count is reached. The original vertices come first, unchanged.
    Returns ``(vertices (N', 3) float32, faces (M', 3) int64)``.
    """
    import trimesh.remesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or len(f) == 0 or f.shape[1] != 3:
        raise ValueError(f"mesh has no triangle faces (faces shape {f.shape})")
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"mesh has no vertices (vertices shape {v.shape})")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
    if len(v) >= min_vertices:
        return v.astype(np.float32), f
    e = np.linalg.norm(v[f] - v[np.roll(f, -1, axis=1)], axis=2)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    # The count after subdivision is not a simple function of the area (CAD slivers get many
    # midpoints), so search the maximum edge length: fit count ~ c L^-p through the last two
    # trials (secant in log-log) and aim inside [min, 1.5 min]. CAD meshes (slivers) end up
    # with several times the count of a uniform triangulation of the same edge length, hence
    # the start at 3.5 times the uniform estimate (measured on T-LESS).
    target = 1.2 * min_vertices
    L = min(float(e.max()), 3.5 * math.sqrt(area / (0.866 * target)))
    best = None
    prev: tuple[float, int] | None = None
    for _ in range(max_rounds):
        dv, df = trimesh.remesh.subdivide_to_size(v, f, max_edge=L, max_iter=60)
        n = len(dv)
        if n >= min_vertices and (best is None or n < len(best[0])):
            best = (dv, df)
        if min_vertices <= n <= 1.5 * min_vertices:
            break
        p = 2.0
        if prev is not None and prev[1] != n and prev[0] != L:
            p = float(np.clip(-math.log(n / prev[1]) / math.log(L / prev[0]), 0.5, 4.0))
        prev = (L, n)
        L = L * (n / target) ** (1.0 / p)
    if best is not None:
        return best[0].astype(np.float32), np.asarray(best[1], dtype=np.int64)
    raise ValueError(f"could not densify the mesh to {min_vertices} vertices in {max_rounds} rounds")


# --------------------------------------------------------------------------------------
# Candidates


@dataclass
class Candidate:
    """One candidate symmetry of an object.

    kind: SYM_DISCRETE, SYM_NFOLD or SYM_CONTINUOUS. ``R (K,3,3)``, ``t (K,3)`` mm: the
    non-identity transforms used for the error test. ``group_R``, ``group_t``: the discrete
    group (identity first) used for orbits / main vertices; for continuous, the discrete part
    combined with the rotation (identity alone when there is none). ``axis`` (unit), ``offset``
    (mm) for continuous and n-fold; ``n`` for n-fold.
    """

    kind: int
    R: np.ndarray
    t: np.ndarray
    group_R: np.ndarray
    group_t: np.ndarray
    axis: np.ndarray | None = None
    offset: np.ndarray | None = None
    n: int = 0
    source: str = "annotation"

    def describe(self) -> dict:
        d: dict[str, Any] = {"type": TYPE_NAMES[self.kind], "source": self.source,
                             "num_transforms": int(len(self.R))}
        if self.axis is not None:
            d["axis"] = [float(x) for x in self.axis]
            d["offset"] = [float(x) for x in self.offset]
        if self.kind == SYM_NFOLD:
            d["n"] = self.n
        return d


def _all_numbers(value: Any) -> bool:
    """Whether every element of ``value`` is a number: strings and booleans are refused, not
    converted (numpy reads "40.5" and true as numbers), as in the BOP readers."""
    try:
        return all(_is_number(x) for x in np.asarray(value, dtype=object).reshape(-1))
    except (TypeError, ValueError):
        return False


def _vec3(value: Any, where: str, name: str) -> np.ndarray:
    try:
        if not _all_numbers(value):
            raise TypeError
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {name} must be 3 numbers, got {value!r}") from None
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: {name} must be 3 finite numbers, got {value!r}")
    return a


def _axis(value: Any, where: str) -> np.ndarray:
    a = _vec3(value, where, "axis")
    if np.linalg.norm(a) < 1e-9:
        raise ValueError(f"{where}: axis has zero length")
    return a / np.linalg.norm(a)


def _discrete_group(mats: list) -> tuple[np.ndarray, np.ndarray]:
    Rs, ts = [np.eye(3)], [np.zeros(3)]
    for m in mats:
        m = np.asarray(m, dtype=np.float64).reshape(4, 4)
        Rs.append(m[:3, :3])
        ts.append(m[:3, 3])
    return np.stack(Rs), np.stack(ts)


def continuous_candidate(axis: np.ndarray, offset: np.ndarray, discrete: list | None = None,
                         steps: int = DEFAULT_CONTINUOUS_STEPS, source: str = "annotation") -> Candidate:
    """Rotation about ``axis`` through ``offset`` (mm), optionally composed with discrete 4x4s."""
    a = _axis(axis, "continuous symmetry")
    o = _vec3(offset, "continuous symmetry", "offset")
    gR, gt = _discrete_group(discrete or [])
    Rc = rotation_about_axis(2 * np.pi * np.arange(steps) / steps, a)
    tc = o - Rc @ o
    # every rotation step after every discrete element: R = Rc Rd, t = Rc td + tc
    R = np.einsum("cij,djk->cdik", Rc, gR).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->cdi", Rc, gt) + tc[:, None]).reshape(-1, 3)
    return Candidate(SYM_CONTINUOUS, R[1:], t[1:], gR, gt, axis=a, offset=o, source=source)


def nfold_candidate(axis: np.ndarray, offset: np.ndarray, n: int, source: str = "parts") -> Candidate:
    """Rotations by 2 pi i / n about ``axis`` through ``offset`` (mm)."""
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n-fold symmetry: n must be an integer >= 2, got {n!r}")
    a = _axis(axis, "n-fold symmetry")
    o = _vec3(offset, "n-fold symmetry", "offset")
    R = rotation_about_axis(2 * np.pi * np.arange(n) / n, a)
    t = o - R @ o
    return Candidate(SYM_NFOLD, R[1:], t[1:], R, t, axis=a, offset=o, n=int(n), source=source)


def close_group(mats: list, max_elements: int = 256) -> list[np.ndarray]:
    """The non-identity elements (4x4 float64, mm) of the group that the 4x4 transforms ``mats``
    generate: products of generators until no new element appears (equal up to 1e-6 in the
    rotation, 1e-4 mm in the translation). ValueError when more than ``max_elements``: the
    transforms are then no finite group (e.g. a turn by an irrational angle)."""
    gens = [np.asarray(m, dtype=np.float64).reshape(4, 4) for m in mats]

    def key(m: np.ndarray) -> tuple:
        return tuple(np.round(m[:3, :3].reshape(-1) * 1e6).astype(np.int64)) + \
            tuple(np.round(m[:3, 3] * 1e4).astype(np.int64))

    identity = key(np.eye(4))
    seen = {identity: np.eye(4)}
    frontier = [np.eye(4)]
    while frontier:
        new = []
        for a in frontier:
            for g in gens:
                m = g @ a
                k = key(m)
                if k not in seen:
                    seen[k] = m
                    new.append(m)
        if len(seen) > max_elements:
            raise ValueError(f"discrete symmetries: {len(gens)} transforms generate more than "
                             f"{max_elements} elements (not a finite group)")
        frontier = new
    return [m for k, m in seen.items() if k != identity]


def discrete_candidate(mats: list, source: str = "annotation") -> Candidate:
    gR, gt = _discrete_group(mats)
    return Candidate(SYM_DISCRETE, gR[1:], gt[1:], gR, gt, source=source)


def candidates_from_info(info: dict, extra: dict | None = None,
                         continuous_steps: int = DEFAULT_CONTINUOUS_STEPS) -> list[Candidate]:
    """Candidates in test order from a models_info entry and a parts file's ``symmetries``."""
    cands: list[Candidate] = []
    disc = list(info.get("symmetries_discrete", []))
    cont = list(info.get("symmetries_continuous", []))
    for c in cont:
        # with discrete transforms as well, the group is their product (see module doc)
        cands.append(continuous_candidate(c["axis"], c["offset"], disc, continuous_steps))
    extra = extra or {}
    # a parts file with continuous and discrete extras means what the BOP annotation with both means
    # (a cylinder that may also be flipped): one candidate, the product group
    combine = bool(extra.get("continuous")) and bool(extra.get("discrete"))
    for m in ([] if combine else extra.get("discrete", [])):
        cands.append(discrete_candidate([m], source="parts"))
    if disc and extra.get("discrete") and not combine:
        # the whole object's symmetries hold on every part, so a part with extra discrete
        # symmetries has the group both generate (a box body with its flips under a boss that
        # keeps only the turn about z); tested before either, which stay for the vertices it misses
        cands.append(discrete_candidate(close_group(disc + list(extra["discrete"])),
                                        source="annotation+parts"))
    if disc:
        cands.append(discrete_candidate(disc))
    for c in extra.get("nfold", []):
        cands.append(nfold_candidate(c["axis"], c.get("offset", [0, 0, 0]), c["n"]))
    for c in extra.get("continuous", []):
        cands.append(continuous_candidate(c["axis"], c.get("offset", [0, 0, 0]),
                                          list(extra["discrete"]) if combine else None,
                                          continuous_steps, source="parts"))
    # priority: product groups first (continuous+discrete, annotation+parts discrete), then
    # discrete > n-fold > continuous
    def rank(c: Candidate) -> int:
        if c.kind == SYM_CONTINUOUS and len(c.group_R) > 1:
            return 0
        if c.source == "annotation+parts":
            return 1
        return {SYM_DISCRETE: 2, SYM_NFOLD: 3, SYM_CONTINUOUS: 4}[c.kind]
    return sorted(cands, key=rank)


# --------------------------------------------------------------------------------------
# Parts file


_OBJ_KEYS = {"symmetries", "regions"}
_SYM_KEYS = {"continuous", "discrete", "nfold"}
_REGION_KEYS = {"name", "slab", "box", "vertices", "assign", "allow"}
_SHAPES = ("slab", "box", "vertices")


def _check_keys(d: Any, allowed: set, where: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")


def load_parts(path: str | os.PathLike) -> dict[int, dict]:
    """Read and validate the structure of a parts file (module doc); ``{obj_id: entry}``.

    Geometry-dependent checks (empty or overlapping regions) happen in :func:`region_labels`.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: parts file not found")
    # the BOP reader: a key given twice is refused (json keeps the last: an object's first entry was lost)
    return validate_parts(_load_json(path), str(path))


def validate_parts(raw: Any, source: str = "parts") -> dict[int, dict]:
    """Validate a parsed parts file; returns ``{obj_id: entry}``; ValueError naming the problem."""
    if not isinstance(raw, dict):
        raise ValueError(f"{source}: expected a JSON object {{obj_id: entry}}")
    out = {}
    for key, entry in raw.items():
        try:
            obj_id = int(key)
        except ValueError:
            raise ValueError(f"{source}: key {key!r} is not an integer object id") from None
        w = f"{source}: object {key}"
        _check_keys(entry, _OBJ_KEYS, w)
        _validate_symmetries(entry.get("symmetries", {}), w)
        regions = entry.get("regions", [])
        if not isinstance(regions, list):
            raise ValueError(f"{w}: 'regions' must be a list")
        for i, r in enumerate(regions):
            name = f" ({r['name']!r})" if isinstance(r, dict) and "name" in r else ""
            _validate_region(r, f"{w}: region {i}{name}")
        out[obj_id] = entry
    return out


def _validate_symmetries(syms: Any, w: str) -> None:
    """Check an object's ``symmetries`` entry (continuous, nfold, discrete); ``w`` names it."""
    _check_keys(syms, _SYM_KEYS, f"{w}: symmetries")
    for kind in _SYM_KEYS:
        if not isinstance(syms.get(kind, []), list):
            raise ValueError(f"{w}: symmetries.{kind} must be a list, got {type(syms[kind]).__name__}")
    for i, c in enumerate(syms.get("continuous", [])):
        _check_keys(c, {"axis", "offset"}, f"{w}: symmetries.continuous[{i}]")
        _axis(c.get("axis"), f"{w}: symmetries.continuous[{i}]")
        _vec3(c.get("offset", [0, 0, 0]), f"{w}: symmetries.continuous[{i}]", "offset")
    for i, c in enumerate(syms.get("nfold", [])):
        _check_keys(c, {"axis", "offset", "n"}, f"{w}: symmetries.nfold[{i}]")
        _axis(c.get("axis"), f"{w}: symmetries.nfold[{i}]")
        _vec3(c.get("offset", [0, 0, 0]), f"{w}: symmetries.nfold[{i}]", "offset")
        n = c.get("n")
        if not isinstance(n, int) or isinstance(n, bool) or n < 2:
            raise ValueError(f"{w}: symmetries.nfold[{i}]: 'n' must be an integer >= 2, got {n!r}")
    for i, m in enumerate(syms.get("discrete", [])):
        try:
            a = np.asarray(m, dtype=np.float64).reshape(-1) if isinstance(m, list) and _all_numbers(m) else np.zeros(0)
        except (TypeError, ValueError):
            a = np.zeros(0)
        if a.size != 16 or not np.isfinite(a).all():
            raise ValueError(f"{w}: symmetries.discrete[{i}]: expected 16 finite numbers (row-major 4x4), got {m!r}")
        if not np.allclose(a[12:], [0.0, 0.0, 0.0, 1.0], atol=1e-6):  # as models_info's check
            raise ValueError(f"{w}: symmetries.discrete[{i}]: the last row must be 0 0 0 1, got {a[12:].tolist()}")
        R = a.reshape(4, 4)[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1) > 1e-4:
            raise ValueError(f"{w}: symmetries.discrete[{i}]: rotation part is not a rotation")


def _validate_region(r: Any, rw: str) -> None:
    """Check one ``regions`` entry: exactly one shape (slab, box, vertices) and exactly one of
    assign / allow; ``rw`` names the entry in the error."""
    _check_keys(r, _REGION_KEYS, rw)
    shapes = [s for s in _SHAPES if s in r]
    if len(shapes) != 1:
        raise ValueError(f"{rw}: needs exactly one of 'slab', 'box', 'vertices', got {shapes}")
    if ("assign" in r) == ("allow" in r):
        raise ValueError(f"{rw}: needs exactly one of 'assign' or 'allow'")
    if "assign" in r and r["assign"] not in TYPE_CODES:
        raise ValueError(f"{rw}: 'assign' must be one of {sorted(TYPE_CODES)}, got {r['assign']!r}")
    if "allow" in r:
        if not isinstance(r["allow"], list) or any(a not in TYPE_CODES for a in r["allow"]):
            raise ValueError(f"{rw}: 'allow' must be a list of {sorted(TYPE_CODES)}, got {r['allow']!r}")
    if "slab" in r:
        s = r["slab"]
        _check_keys(s, {"axis", "offset", "min", "max"}, f"{rw}: slab")
        _axis(s.get("axis"), f"{rw}: slab")
        _vec3(s.get("offset", [0, 0, 0]), f"{rw}: slab", "offset")
        lo, hi = s.get("min"), s.get("max")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (lo, hi)):
            raise ValueError(f"{rw}: slab: 'min' and 'max' must be numbers (mm)")
        if not lo < hi:
            raise ValueError(f"{rw}: slab: 'min' ({lo}) must be below 'max' ({hi}): empty region")
    if "box" in r:
        b = r["box"]
        _check_keys(b, {"min", "max"}, f"{rw}: box")
        lo, hi = _vec3(b.get("min"), f"{rw}: box", "min"), _vec3(b.get("max"), f"{rw}: box", "max")
        if not np.all(lo < hi):
            raise ValueError(f"{rw}: box: 'min' must be below 'max' in every coordinate: empty region")
    if "vertices" in r:
        idx = r["vertices"]
        if not isinstance(idx, list) or not all(isinstance(x, int) and x >= 0 for x in idx):
            raise ValueError(f"{rw}: 'vertices' must be a list of non-negative vertex indices")
        if not idx:
            raise ValueError(f"{rw}: 'vertices' is empty: empty region")


def region_labels(entry: dict, vertices: np.ndarray, original_vertices: np.ndarray,
                  where: str = "parts") -> np.ndarray:
    """Region index (N,) int64 of each densified vertex (-1 outside every region).

    vertices (N, 3) densified, original_vertices (N0, 3) the mesh the vertex indices refer to.
    Raises ValueError for an empty region or two regions that share a vertex.
    """
    v = np.asarray(vertices, dtype=np.float64)
    labels = np.full(len(v), -1, dtype=np.int64)
    nearest_orig = None
    for i, r in enumerate(entry.get("regions", [])):
        rw = f"{where}: region {i}" + (f" ({r['name']!r})" if "name" in r else "")
        if "slab" in r:
            s = r["slab"]
            a = _axis(s["axis"], rw)
            h = (v - np.asarray(s.get("offset", [0, 0, 0]), dtype=np.float64)) @ a
            inside = (h >= s["min"]) & (h < s["max"])
        elif "box" in r:
            lo, hi = np.asarray(r["box"]["min"], float), np.asarray(r["box"]["max"], float)
            inside = np.all((v >= lo) & (v <= hi), axis=1)
        else:
            idx = np.asarray(r["vertices"], dtype=np.int64)
            if idx.max() >= len(original_vertices):
                raise ValueError(f"{rw}: vertex index {int(idx.max())} out of range "
                                 f"(the model has {len(original_vertices)} vertices)")
            if nearest_orig is None:
                nearest_orig = cKDTree(original_vertices).query(v)[1]
            member = np.zeros(len(original_vertices), dtype=bool)
            member[idx] = True
            inside = member[nearest_orig]
        if not inside.any():
            raise ValueError(f"{rw}: empty region (no vertex of the model lies in it)")
        clash = inside & (labels >= 0)
        if clash.any():
            j = int(labels[np.argmax(clash)])
            raise ValueError(f"{rw}: overlaps region {j} ({int(clash.sum())} shared vertices)")
        labels[inside] = i
    return labels


# --------------------------------------------------------------------------------------
# Classification and main vertices


def candidate_error(points: np.ndarray, tree: cKDTree, cand: Candidate,
                    cap: float = np.inf) -> np.ndarray:
    """e_j,sym (N,) mm: summed distance from each transformed point to its nearest vertex,
    each distance capped at ``cap`` mm."""
    if len(points) == 0:
        return np.zeros(0)
    moved = transform_points(points.astype(np.float64), cand.R, cand.t).reshape(-1, 3)
    d, _ = tree.query(moved, workers=-1, distance_upper_bound=cap)
    # Far queries are slow and their exact value does not matter: with cap = K * threshold,
    # any capped distance alone puts the mean over K transforms at or above the threshold.
    d = np.minimum(d, cap)
    return d.reshape(len(cand.R), len(points)).sum(axis=0)


def _score_order(points: np.ndarray, tol: float) -> np.ndarray:
    """Keys (N, 4) float, larger first: quantised signed sum, then x, y, z."""
    s = np.round(points.sum(axis=1) / tol)
    return np.column_stack([s, points])


def flatten_continuous(points: np.ndarray, axis: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(N,3) -> (N,3): rotate each point about ``axis`` through ``offset`` into the half-plane
    spanned by ``e1`` and the axis: ``o + r e1 + h a`` (module doc)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    o = np.asarray(offset, dtype=np.float64)
    ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = ref - (ref @ a) * a
    e1 /= np.linalg.norm(e1)
    p = np.asarray(points, dtype=np.float64) - o
    h = p @ a
    r = np.linalg.norm(p - h[:, None] * a, axis=1)
    return o + r[:, None] * e1 + h[:, None] * a


def continuous_main(points: np.ndarray, cand: Candidate, tol: float) -> np.ndarray:
    """Main vertices (N,3) of continuous-class points: flattening (of the best discrete member)."""
    return canonical_points(points, SYM_CONTINUOUS, cand.group_R, cand.group_t, cand.axis,
                            cand.offset, tol)


def canonical_points(points: np.ndarray, kind: int, group_R: np.ndarray, group_t: np.ndarray,
                     axis: np.ndarray | None, offset: np.ndarray | None, tol: float) -> np.ndarray:
    """Canonical image (P,3) float64 mm of points (P,3) mm (model frame) under one symmetry group.

    The same rule that picks main vertices, applied to arbitrary (surface) points, so that
    ``canonical_points(m x) == canonical_points(x)`` for every group element ``m`` (up to
    rounding):

    - ``SYM_NONE``: the points themselves;
    - ``SYM_DISCRETE`` / ``SYM_NFOLD``: the image ``m x`` over ``group_R (G,3,3)``, ``group_t
      (G,3)`` (identity included) with the largest signed sum ``x + y + z`` (quantised by
      ``tol`` mm), ties broken by the largest x, then y, then z -- a point of the fundamental
      region;
    - ``SYM_CONTINUOUS``: the flattening (:func:`flatten_continuous`, ``axis``, ``offset`` mm)
      of each discrete image ``m_d x``, the one with the largest key as above.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if kind == SYM_NONE or len(p) == 0:
        return p.copy()
    # matmul, not einsum: this runs per rendered pixel
    R = np.asarray(group_R, np.float64)
    moved = np.matmul(p[None], R.transpose(0, 2, 1)) + np.asarray(group_t, np.float64)[:, None, :]
    if kind == SYM_CONTINUOUS:
        moved = np.stack([flatten_continuous(m, axis, offset) for m in moved])
    elif kind not in (SYM_DISCRETE, SYM_NFOLD):
        raise ValueError(f"unknown symmetry kind {kind!r} (expected 0..3)")
    best = _argmax_by_score(moved, tol)
    return moved[best, np.arange(len(p))]


def _argmax_by_score(cands: np.ndarray, tol: float) -> np.ndarray:
    """cands (G, N, 3): per point the index g of the member with the largest signed sum
    (quantised by ``tol``), ties broken by the largest x, then y, then z; the first wins ties."""
    G, N, _ = cands.shape
    best = np.zeros(N, dtype=np.int64)
    best_key = _score_order(cands[0], tol)
    for g in range(1, G):
        key = _score_order(cands[g], tol)
        better = np.zeros(N, dtype=bool)
        undecided = np.ones(N, dtype=bool)
        for c in range(4):
            gt = key[:, c] > best_key[:, c]
            lt = key[:, c] < best_key[:, c]
            better |= undecided & gt
            undecided &= ~(gt | lt)
        best[better] = g
        best_key[better] = key[better]
    return best


def discrete_main(points: np.ndarray, cand: Candidate, tie_tol: float, match_tol: float) -> np.ndarray:
    """Index (N,) into ``points`` of the main vertex of each point of one discrete / n-fold set.

    A point whose own signed-sum key is the largest of its images ``m P`` lies in the
    fundamental region and is its own main vertex. Any other point maps to the region by its
    best image ``m* P`` and takes the nearest region point as main vertex (its partner); a
    partner farther than ``match_tol`` mm is missing and the point stays its own main vertex.
    Orbits are the points sharing a main vertex: no chains, every member within ``match_tol``
    of an image of its main vertex.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    main_idx = np.arange(n)
    if n == 0:
        return main_idx
    moved = transform_points(p, cand.group_R, cand.group_t)
    best = _argmax_by_score(moved, tie_tol)
    region = np.flatnonzero(best == 0)
    out = np.flatnonzero(best != 0)
    if len(region) == 0 or len(out) == 0:
        return main_idx
    d, j = cKDTree(p[region]).query(moved[best[out], out], workers=-1)
    ok = d <= match_tol
    main_idx[out[ok]] = region[j[ok]]
    return main_idx


@dataclass
class SymmetryResult:
    """Per-vertex symmetry of one densified model.

    vertices (N,3) float32 mm, faces (M,3) int64, sym_class (N,) int8, candidate (N,) int64
    (index into ``candidates``, -1 for none), main_vertices (N,3) float32 mm (model frame),
    orbit_id (N,) int64 (vertices with equal id share their correspondence set: equal main
    vertices up to MERGE_TOL * diameter), errors: mean error per transform (N,) mm of each
    candidate (NaN where not tested), diameter mm, threshold (relative).
    """

    vertices: np.ndarray
    faces: np.ndarray
    sym_class: np.ndarray
    candidate: np.ndarray
    main_vertices: np.ndarray
    orbit_id: np.ndarray
    candidates: list[Candidate]
    errors: list[np.ndarray]
    diameter: float
    threshold: float
    timings: dict = field(default_factory=dict)
    min_vertices: int = DEFAULT_MIN_VERTICES

    def counts(self) -> dict[str, int]:
        return {name: int((self.sym_class == code).sum()) for name, code in TYPE_CODES.items()}


def classify_vertices(vertices: np.ndarray, candidates: list[Candidate], diameter: float,
                      threshold: float = DEFAULT_THRESHOLD, regions: np.ndarray | None = None,
                      region_specs: list[dict] | None = None,
                      ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Classify vertices (N,3) mm against ``candidates`` (in test order).

    regions (N,) int64 region index or -1, region_specs the parts-file regions. Returns
    ``(sym_class (N,) int8, candidate (N,) int64, errors: per candidate mean error (N,) mm)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = len(v)
    tree = cKDTree(v)
    sym_class = np.zeros(n, dtype=np.int8)
    cand_of = np.full(n, -1, dtype=np.int64)
    decided = np.zeros(n, dtype=bool)
    errors = []
    if regions is None:
        regions = np.full(n, -1, dtype=np.int64)
    specs = region_specs or []
    # forced assignments first
    for i, spec in enumerate(specs):
        if "assign" not in spec:
            continue
        inside = regions == i
        code = TYPE_CODES[spec["assign"]]
        if code != SYM_NONE:
            idx = [k for k, c in enumerate(candidates) if c.kind == code]
            if not idx:
                raise ValueError(f"region {i}: assign {spec['assign']!r} but the object has no "
                                 f"{spec['assign']} symmetry (annotate it under 'symmetries')")
            cand_of[inside] = idx[0]
        sym_class[inside] = code
        decided |= inside
    for k, cand in enumerate(candidates):
        test = ~decided
        for i, spec in enumerate(specs):
            if "allow" in spec and TYPE_NAMES[cand.kind] not in spec["allow"]:
                test &= regions != i
        err = np.full(n, np.nan)
        cap = 1.01 * len(cand.R) * threshold * diameter
        err[test] = candidate_error(v[test], tree, cand, cap) / len(cand.R)
        errors.append(err)
        take = test & (err <= threshold * diameter)
        sym_class[take] = cand.kind
        cand_of[take] = k
        decided |= take
    return sym_class, cand_of, errors


def main_vertices(vertices: np.ndarray, sym_class: np.ndarray, cand_of: np.ndarray,
                  candidates: list[Candidate], diameter: float,
                  threshold: float = DEFAULT_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """Main vertex (N,3) float32 and orbit id (N,) int64 of every vertex (module doc)."""
    v = np.asarray(vertices, dtype=np.float64)
    main = v.copy()
    tie_tol = 1e-6 * diameter
    for k, cand in enumerate(candidates):
        sel = np.flatnonzero(cand_of == k)
        if len(sel) == 0:
            continue
        if cand.kind == SYM_CONTINUOUS:
            main[sel] = continuous_main(v[sel], cand, tie_tol)
        else:
            main[sel] = v[sel][discrete_main(v[sel], cand, tie_tol, threshold * diameter)]
    # quantise the stored (float32) values, so equal stored main vertices share an id
    main32 = main.astype(np.float32)
    q = np.round(main32.astype(np.float64) / (MERGE_TOL * diameter)).astype(np.int64)
    _, orbit_id = np.unique(q, axis=0, return_inverse=True)
    return main32, orbit_id.reshape(-1).astype(np.int64)


def analyse_model(vertices: np.ndarray, faces: np.ndarray, info: dict, parts: dict | None = None,
                  min_vertices: int | None = None, threshold: float = DEFAULT_THRESHOLD,
                  continuous_steps: int = DEFAULT_CONTINUOUS_STEPS, use_symmetry: bool = True,
                  where: str = "model") -> SymmetryResult:
    """Densify, classify and compute main vertices of one model.

    vertices (N0,3) mm, faces (M0,3), info: its models_info entry, parts: this object's
    parts-file entry (validated by :func:`validate_parts`). ``use_symmetry=False`` skips the
    classification (every vertex none: the one-to-one ZebraPose setting). ``min_vertices``
    defaults to DEFAULT_MIN_VERTICES, times CONTINUOUS_DENSITY_FACTOR when the object has a
    continuous candidate.
    """
    import time

    t0 = time.perf_counter()
    if threshold <= 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    parts = parts or {}
    cands = candidates_from_info(info, parts.get("symmetries"), continuous_steps) if use_symmetry else []
    if min_vertices is None:
        has_cont = any(c.kind == SYM_CONTINUOUS for c in cands)
        min_vertices = DEFAULT_MIN_VERTICES * (CONTINUOUS_DENSITY_FACTOR if has_cont else 1)
    dv, df = densify(vertices, faces, min_vertices)
    t1 = time.perf_counter()
    diameter = float(info["diameter"])
    regions = None
    specs = parts.get("regions", []) if use_symmetry else []
    if specs:
        regions = region_labels(parts, dv, np.asarray(vertices), where)
    sym_class, cand_of, errors = classify_vertices(dv, cands, diameter, threshold, regions, specs)
    t2 = time.perf_counter()
    main, orbit_id = main_vertices(dv, sym_class, cand_of, cands, diameter, threshold)
    t3 = time.perf_counter()
    return SymmetryResult(dv, df, sym_class, cand_of, main, orbit_id, cands, errors, diameter,
                          threshold, {"densify_s": t1 - t0, "classify_s": t2 - t1, "main_s": t3 - t2},
                          int(min_vertices))


# --------------------------------------------------------------------------------------
# ZebraPoseSAT: closest symmetric pose


def closest_symmetric_pose(R: np.ndarray, t: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray,
                           R_canonical: np.ndarray | None = None, axis: np.ndarray | None = None,
                           offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric equivalent of a pose closest to a canonical rotation (Frobenius norm).

    R (3,3), t (3,) mm: a model-to-camera pose. ``sym_R (K,3,3)``, ``sym_t (K,3)`` mm:
    symmetry transforms of the model (identity included), e.g. ``ObjectModel.sym_transforms``;
    an equivalent pose is ``(R @ S_R, R @ S_t + t)``. ``R_canonical`` defaults to identity.
    Returns the equivalent minimising ``|R @ S_R - R_canonical|_F``.

    With ``axis`` (and ``offset``, mm) the object also has a continuous symmetry about that
    axis: ``sym_R``/``sym_t`` are then its discrete part only (identity alone when none) and
    the rotation angle about the axis is optimised in closed form for each discrete element,
    ``S = Rot(theta) @ S_d`` (BOP's composition), instead of over a discretised set:
    ``tr(Rc^T R Rot(theta) S_d) = alpha + beta cos(theta) + gamma sin(theta)`` is largest at
    ``theta = atan2(gamma, beta)``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    Rc = np.eye(3) if R_canonical is None else np.asarray(R_canonical, dtype=np.float64)
    SR = np.asarray(sym_R, dtype=np.float64).reshape(-1, 3, 3)
    St = np.asarray(sym_t, dtype=np.float64).reshape(-1, 3)
    if axis is not None:
        a = _axis(axis, "closest_symmetric_pose")
        o = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        M = Rc.T @ R
        Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        aa = np.outer(a, a)
        # tr(M Rot S_d) = tr(B Rot) with B = S_d M; Rot = aa + cos (I - aa) + sin Kx
        B = np.einsum("kij,jl->kil", SR, M)
        tr_B = np.trace(B, axis1=1, axis2=2)
        tr_aa = np.einsum("kij,ji->k", B, aa)
        beta = tr_B - tr_aa
        gamma = np.einsum("kij,ji->k", B, Kx)
        theta = np.arctan2(gamma, beta)
        Rot = rotation_about_axis(theta, a)
        SR_full = np.einsum("kij,kjl->kil", Rot, SR)
        St_full = np.einsum("kij,kj->ki", Rot, St) + (o - np.einsum("kij,j->ki", Rot, o))
        SR, St = SR_full, St_full
    cand_R = np.einsum("ij,kjl->kil", R, SR)
    cost = np.linalg.norm(cand_R - Rc, axis=(1, 2))
    k = int(np.argmin(cost))
    return cand_R[k], R @ St[k] + t


def closest_symmetric_pose_for_info(R: np.ndarray, t: np.ndarray, info: dict,
                                    R_canonical: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`closest_symmetric_pose` for a models_info entry (continuous handled analytically;
    several continuous axes -- not a rigid object -- use the first)."""
    gR, gt = _discrete_group(info.get("symmetries_discrete", []))
    cont = info.get("symmetries_continuous", [])
    if cont:
        return closest_symmetric_pose(R, t, gR, gt, R_canonical, cont[0]["axis"], cont[0]["offset"])
    return closest_symmetric_pose(R, t, gR, gt, R_canonical)
