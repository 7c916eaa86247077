"""BOP data layer: read and write every file of a BOP dataset folder.

Formats follow the BOP toolkit documentation (docs/bop_datasets_format.md):

- ``models_info.json``: ``{obj_id: {diameter, min_x, ..., symmetries_discrete,
  symmetries_continuous}}``; discrete symmetries are row-major 4x4 matrices (mm),
  continuous ones ``{axis, offset}`` (offset in mm).
- ``scene_camera.json``: ``{im_id: {cam_K (9, row-major), depth_scale, [cam_R_w2c, cam_t_w2c]}}``.
- ``scene_gt.json``: ``{im_id: [{obj_id, cam_R_m2c (9, row-major), cam_t_m2c (3, mm)}]}``.
- ``scene_gt_info.json``: ``{im_id: [{bbox_obj, bbox_visib, px_count_all, px_count_valid,
  px_count_visib, visib_fract}]}``; boxes are ``[x, y, w, h]`` in pixels.
- ``test_targets_bop19.json``: ``[{scene_id, im_id, obj_id, inst_count}]``.
- results CSV: ``scene_id,im_id,obj_id,score,R,t,time`` with R 9 values row-major and t 3 values
  in mm, space-separated; time in seconds per image.
- detections JSON: ``[{scene_id, image_id, category_id, bbox [x, y, w, h], score, time}]``.

Poses are model-to-camera, ``x_cam = R @ x_model + t`` with t in mm.
Every reader raises :class:`BopFormatError` naming the file, the key or line, and what was
expected. Every writer writes to a temporary file and renames it.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MODEL_DIR_NAMES = ("models", "models_cad", "models_eval")
EVAL_MODEL_DIR_NAMES = ("models_eval", "models_cad", "models")


class BopFormatError(ValueError):
    """A BOP file is missing or does not have the expected content.

    The message always names the file and the key or line that is wrong.
    """


# --------------------------------------------------------------------------------------
# Atomic writing


def _new_file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_NEW_FILE_MODE = _new_file_mode()  # read once: os.umask can only be read by setting it


def check_output_file(path: str | os.PathLike) -> Path:
    """``path`` as a Path; BopFormatError when it is an existing folder (call it before the work
    whose result goes there, not after)."""
    path = Path(path)
    if path.is_dir():
        raise BopFormatError(f"{path}: is a folder; expected the path of a file to write")
    return path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[Any]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success."""
    path = check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the mode open() would (or the replaced file's) so that
        # others on a shared cluster can read what symnet writes
        os.chmod(tmp, (path.stat().st_mode & 0o7777) if path.exists() else _NEW_FILE_MODE)
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


class _DuplicateKeyError(Exception):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """json's object_pairs_hook: the object as a dict, refusing a repeated key (json keeps the last)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKeyError(key)
        out[key] = value
    return out


def _load_json(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        with open(path) as f:
            return json.load(f, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise BopFormatError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except _DuplicateKeyError as e:
        raise BopFormatError(f"{path}: key {e.args[0]!r} given twice in one JSON object "
                             "(expected each key once; a JSON reader keeps only the last)") from None


def _float_str(x: float) -> str:
    return repr(float(x))


def _dump_json(obj: Any) -> str:
    """JSON in the BOP style: one top-level key per line."""
    if isinstance(obj, dict):
        lines = [f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True, allow_nan=False)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(lines) + "\n}\n"
    if isinstance(obj, list):
        lines = [f"  {json.dumps(v, sort_keys=True, allow_nan=False)}" for v in obj]
        return "[\n" + ",\n".join(lines) + "\n]\n"
    return json.dumps(obj, allow_nan=False) + "\n"


def save_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON (BOP style); NaN and infinities, which JSON has no numbers for, raise."""
    try:
        text = _dump_json(obj)
    except ValueError as e:
        raise ValueError(f"{path}: cannot be written as JSON ({e}): a value is NaN or infinite") from None
    with atomic_write(path) as f:
        f.write(text)


def _int_key(path: Path, key: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise BopFormatError(f"{path}: key {key!r} is not an integer id") from None


def _get(path: Path, where: str, d: dict, key: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise BopFormatError(f"{path}: {where}: missing key {key!r}")
    return d[key]


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_))


def _flat_numbers(value: Any, size: int) -> bool:
    """Whether ``value`` is a flat JSON list of ``size`` finite numbers (no booleans): the common case,
    checked in pure Python because the readers do it for every instance of a scene."""
    return (type(value) is list and len(value) == size and all(type(x) in (int, float) for x in value)
            and all(math.isfinite(x) for x in value))


def _array(path: Path, where: str, value: Any, size: int, name: str) -> np.ndarray:
    """``value`` (a JSON list, possibly nested) as a flat float64 array of ``size`` finite numbers;
    else BopFormatError. Strings and booleans are refused, not converted ("1" and true are not numbers)."""
    if _flat_numbers(value, size):
        return np.array(value, dtype=np.float64)
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
        if not all(_is_number(x) for x in np.asarray(value, dtype=object).reshape(-1)):
            raise TypeError
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: {where}: {name} must be a list of {size} numbers") from None
    if a.size != size or not np.all(np.isfinite(a)):
        raise BopFormatError(
            f"{path}: {where}: {name} must be {size} finite numbers, got {a.size}"
        )
    return a


# --------------------------------------------------------------------------------------
# Models


def _check_rigid(path: Path, where: str, R: np.ndarray, tol: float = 1e-4,
                 what: str = "symmetry matrix is not a rigid motion: its rotation part") -> None:
    """BopFormatError naming the file and entry unless ``R`` (3, 3) is a rotation within ``tol``."""
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise BopFormatError(f"{path}: {where}: {what} must be orthonormal with determinant +1 "
                             f"(det={np.linalg.det(R):.6g}, max |R R^T - I| = {err:.2g})")


def load_models_info(path: str | os.PathLike) -> dict[int, dict]:
    """Read ``models_info.json``; validate diameters and symmetry annotations.

    Returns ``{obj_id: info}`` where ``info`` keeps the JSON fields; ``symmetries_discrete``
    stays a list of 16-number lists, ``symmetries_continuous`` a list of ``{axis, offset}``.
    """
    path = Path(path)
    raw = _load_json(path)
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected a JSON object {{obj_id: info}}")
    out: dict[int, dict] = {}
    for key, info in raw.items():
        obj_id = _int_key(path, key)
        where = f"object {key}"
        if not isinstance(info, dict):
            raise BopFormatError(f"{path}: {where}: expected an object")
        diam = _get(path, where, info, "diameter")
        if isinstance(diam, bool) or not isinstance(diam, (int, float)) or not (np.isfinite(diam) and diam > 0):
            raise BopFormatError(f"{path}: {where}: 'diameter' must be a finite positive number, got {diam!r}")
        typo = [k for k in info if k.startswith("symmetr") and k not in ("symmetries_discrete", "symmetries_continuous")]
        if typo:  # an annotation under a misspelt key would make the object asymmetric without a word
            raise BopFormatError(f"{path}: {where}: unknown key {typo[0]!r} (symmetry annotations are "
                                 f"'symmetries_discrete' and 'symmetries_continuous')")
        for key in ("symmetries_discrete", "symmetries_continuous"):
            if not isinstance(info.get(key, []), list):  # null, a number or one symmetry without its list
                raise BopFormatError(f"{path}: {where}: {key!r} must be a list of symmetries, "
                                     f"got {type(info[key]).__name__} {info[key]!r}")
        for i, sym in enumerate(info.get("symmetries_discrete", [])):
            m = _array(path, f"{where}: symmetries_discrete[{i}]", sym, 16, "matrix").reshape(4, 4)
            _check_rigid(path, f"{where}: symmetries_discrete[{i}]", m[:3, :3])
            if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
                raise BopFormatError(
                    f"{path}: {where}: symmetries_discrete[{i}]: last row must be [0, 0, 0, 1]"
                )
        for i, sym in enumerate(info.get("symmetries_continuous", [])):
            w = f"{where}: symmetries_continuous[{i}]"
            if isinstance(sym, dict) and set(sym) - {"axis", "offset"}:
                raise BopFormatError(f"{path}: {w}: unknown keys {sorted(set(sym) - {'axis', 'offset'})} "
                                     "(expected 'axis' and 'offset')")
            axis = _array(path, w, _get(path, w, sym, "axis"), 3, "axis")
            _array(path, w, _get(path, w, sym, "offset"), 3, "offset")
            if np.linalg.norm(axis) < 1e-9:
                raise BopFormatError(f"{path}: {w}: axis has zero length")
        out[obj_id] = dict(info)
    return out


def save_models_info(path: str | os.PathLike, models_info: dict[int, dict]) -> None:
    save_json(path, {str(k): v for k, v in sorted(models_info.items())})


def symmetry_transformations(info: dict, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Symmetry transformations of an object, as the BOP toolkit discretises them.

    Discrete transforms: identity first, then ``symmetries_discrete`` in file order.
    Continuous symmetry ``{axis, offset}``: ``n = ceil(pi / max_sym_disc_step)`` rotations by
    ``i * 2 pi / n`` for ``i = 0 .. n-1`` (identity included) about ``axis`` through ``offset``
    (``t = offset - R @ offset``). Combined: every continuous step composed after every
    discrete transform, ``R = R_c @ R_d``, ``t = R_c @ t_d + t_c``.

    Returns ``(R, t)``: ``R`` (K, 3, 3) float64 and ``t`` (K, 3) float64 in mm, in the model
    frame (a pose ``(R_p, t_p)`` has the equivalent ``(R_p @ R_k, R_p @ t_k + t_p)``).
    """
    if max_sym_disc_step <= 0:
        raise ValueError(f"max_sym_disc_step must be positive, got {max_sym_disc_step}")
    disc_R = [np.eye(3)]
    disc_t = [np.zeros(3)]
    for sym in info.get("symmetries_discrete", []):
        m = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        disc_R.append(m[:3, :3])
        disc_t.append(m[:3, 3])
    from symnet.geometry import rotation_about_axis

    cont_R, cont_t = [], []
    for sym in info.get("symmetries_continuous", []):
        axis = np.asarray(sym["axis"], dtype=np.float64)
        offset = np.asarray(sym["offset"], dtype=np.float64)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n
        for R in rotation_about_axis(np.arange(n) * step, axis):
            cont_R.append(R)
            cont_t.append(offset - R @ offset)
    Rs, ts = [], []
    for Rd, td in zip(disc_R, disc_t):
        if cont_R:
            for Rc, tc in zip(cont_R, cont_t):
                Rs.append(Rc @ Rd)
                ts.append(Rc @ td + tc)
        else:
            Rs.append(Rd)
            ts.append(td)
    return np.stack(Rs), np.stack(ts)


def symmetry_type(info: dict) -> str:
    """'continuous', 'discrete' or 'none' from a models_info entry (continuous wins)."""
    if info.get("symmetries_continuous"):
        return "continuous"
    if info.get("symmetries_discrete"):
        return "discrete"
    return "none"


PlyElement = tuple[str, int, list[str], list[str]]  # name, count, scalar property names, list property names


def _ply_header(data: bytes) -> tuple[str, list[PlyElement], int] | None:
    """(format, elements, offset of the newline ending ``end_header``) of a PLY file's bytes;
    None when the header has a line this reader does not know (trimesh then reads the file, or
    says what is wrong)."""
    end = data.find(b"end_header")
    body = data.find(b"\n", end)
    if not data.startswith(b"ply") or end < 0 or body < 0:
        return None
    fmt = ""
    elements: list[PlyElement] = []
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), [], []))
        elif words[0] == "property" and elements and len(words) >= 3:
            (elements[-1][3] if words[1] == "list" else elements[-1][2]).append(words[-1])
        else:
            return None
    return fmt, elements, body


def _check_ply_counts(path: Path, data: bytes) -> None:
    """BopFormatError unless the header declares vertices and faces and, in an ASCII file, the
    body has a row for each: trimesh reads an ASCII file cut short without a word (4 faces
    declared, 1 read), and turns a vertex-only file into an empty mesh."""
    header = _ply_header(data)
    if header is None:
        return
    fmt, elements, body = header
    counts = {name: n for name, n, _, _ in elements}
    if not counts.get("vertex"):
        raise BopFormatError(f"{path}: PLY has no vertices (expected a triangle mesh)")
    if not counts.get("face"):
        raise BopFormatError(f"{path}: PLY has {counts['vertex']} vertices and no faces (expected a triangle mesh)")
    if fmt == "ascii":
        lines = data[body + 1:].split(b"\n")
        rows = len(lines) - lines.count(b"")  # every element is one line in ASCII PLY
        declared = sum(n for _, n, _, _ in elements)
        if rows < declared:
            per = " and ".join(f"{n} {name}" for name, n, _, _ in elements)
            raise BopFormatError(f"{path}: PLY header declares {per} rows ({declared}), the file has {rows}: "
                                 f"cut short?")


def _ascii_triangle_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """The common BOP case, read with numpy: an ASCII PLY of one vertex element of scalar
    properties (x, y, z, optionally red, green, blue, others ignored) and one face element whose
    only property is a list, every face a triangle. None for anything else (trimesh reads it).

    trimesh parses ASCII rows one at a time (~0.8 s for a 42k-vertex T-LESS model; this ~0.1 s),
    and every stage loads the models again. Values are parsed as float64 and cast to float32, as
    trimesh does, so both give the same arrays (tests/test_bop.py compares them).
    """
    data = path.read_bytes()
    header = _ply_header(data)
    if header is None or header[0] != "ascii" or [e[0] for e in header[1]] != ["vertex", "face"]:
        return None
    _, ((_, n_v, v_props, v_lists), (_, n_f, f_props, f_lists)), body = header
    if v_lists or f_props or len(f_lists) != 1 or not {"x", "y", "z"} <= set(v_props) or n_v == 0:
        return None
    rows = data[body + 1:].split(b"\n", n_v)
    if len(rows) <= n_v:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a malformed body leaves the counts wrong: trimesh then reports it
        try:
            v_vals = np.fromstring(b"\n".join(rows[:n_v]).decode("ascii"), sep=" ")
            f_vals = np.fromstring(rows[n_v].decode("ascii"), dtype=np.int64, sep=" ")
        except (ValueError, UnicodeDecodeError):
            return None
    if v_vals.size != n_v * len(v_props) or f_vals.size != 4 * n_f:
        return None
    table = v_vals.reshape(n_v, len(v_props))
    faces = f_vals.reshape(n_f, 4)
    if n_f == 0 or not (faces[:, 0] == 3).all():
        return None
    col = {name: i for i, name in enumerate(v_props)}
    vertices = table[:, [col["x"], col["y"], col["z"]]].astype(np.float32)
    colors = None
    if {"red", "green", "blue"} <= set(col):
        colors = table[:, [col["red"], col["green"], col["blue"]]].astype(np.uint8)
    return vertices, faces[:, 1:].copy(), colors


def load_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a triangle mesh PLY without merging or reordering vertices (ASCII triangle meshes
    with numpy, anything else via trimesh).

    Returns ``vertices`` (N, 3) float32 mm, ``faces`` (M, 3) int64, ``colors`` (N, 3) uint8
    or None.
    """
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: PLY file not found")
    mesh = _ascii_triangle_ply(path)
    if mesh is None:  # the fast reader's files are complete by construction; check the others first
        _check_ply_counts(path, path.read_bytes())
        mesh = _trimesh_ply(path)
    vertices, faces, _ = mesh
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise BopFormatError(f"{path}: face vertex indices outside 0..{len(vertices) - 1}")
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if len(bad):  # a NaN vertex made encode fail much later ("could not densify the mesh")
        raise BopFormatError(f"{path}: {len(bad)} vertices have non-finite coordinates (first: vertex {bad[0]}, "
                             f"{vertices[bad[0]].tolist()}); expected finite x, y, z in mm")
    return mesh


def _trimesh_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`load_ply` of the files :func:`_ascii_triangle_ply` leaves to trimesh."""
    import trimesh

    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as e:  # trimesh raises many types
        raise BopFormatError(f"{path}: PLY does not load as a triangle mesh ({e})") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float32)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[0] == 0:
        raise BopFormatError(f"{path}: PLY has no vertices")
    if faces.ndim != 2 or faces.shape[0] == 0 or faces.shape[1] != 3:
        raise BopFormatError(f"{path}: PLY has no triangle faces")
    colors = None
    vc = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if getattr(mesh.visual, "kind", None) == "vertex" and vc is not None and len(vc) == len(vertices):
        colors = np.asarray(vc)[:, :3].astype(np.uint8)
    return vertices, faces, colors


def save_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> None:
    """Write an ASCII PLY (BOP style: x y z [nx ny nz] [red green blue], triangles)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    header = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}"]
    header += [f"property float {a}" for a in "xyz"]
    cols = [vertices]
    fmt = ["%.6f"] * 3
    if normals is not None:
        header += [f"property float {a}" for a in ("nx", "ny", "nz")]
        cols.append(np.asarray(normals, dtype=np.float64))
        fmt += ["%.6f"] * 3
    if colors is not None:
        header += [f"property uchar {a}" for a in ("red", "green", "blue")]
        cols.append(np.asarray(colors, dtype=np.float64)[:, :3])
        fmt += ["%d"] * 3
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    buf = io.StringIO()
    buf.write("\n".join(header) + "\n")
    np.savetxt(buf, np.hstack(cols), fmt=" ".join(fmt))
    np.savetxt(buf, np.hstack([np.full((len(faces), 1), 3), faces]), fmt="%d")
    with atomic_write(path) as f:
        f.write(buf.getvalue())


@dataclass
class ObjectModel:
    """One object: its mesh (mm, model frame) and its models_info entry.

    vertices: (N, 3) float32 mm; faces: (M, 3) int64; colors: (N, 3) uint8 or None;
    info: the raw ``models_info.json`` entry (diameter, bounding box, symmetries).
    """

    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    info: dict
    colors: np.ndarray | None = None
    path: Path | None = None
    _sym_cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def diameter(self) -> float:
        return float(self.info["diameter"])

    @property
    def symmetry_type(self) -> str:
        return symmetry_type(self.info)

    def sym_transforms(self, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """``(R (K,3,3), t (K,3) mm)``, identity first; see :func:`symmetry_transformations`."""
        if max_sym_disc_step not in self._sym_cache:
            self._sym_cache[max_sym_disc_step] = symmetry_transformations(self.info, max_sym_disc_step)
        return self._sym_cache[max_sym_disc_step]

    def sym_transforms_4x4(self, max_sym_disc_step: float = 0.01) -> np.ndarray:
        """(K, 4, 4) float64 symmetry transforms, identity first."""
        R, t = self.sym_transforms(max_sym_disc_step)
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = t
        return T


def find_models_dir(dataset_dir: str | os.PathLike, name: str | None = None,
                    preference: Sequence[str] = MODEL_DIR_NAMES) -> Path:
    """The models folder of a dataset: ``name`` if given, else the first of ``preference`` that
    holds a ``models_info.json``. A folder that is itself a models folder is returned as is."""
    root = Path(dataset_dir)
    if name is not None:
        d = root / name
        if not (d / "models_info.json").is_file():
            raise BopFormatError(f"{d}: no models_info.json in the requested models folder")
        return d
    if (root / "models_info.json").is_file():
        return root
    for n in preference:
        if (root / n / "models_info.json").is_file():
            return root / n
    raise BopFormatError(
        f"{root}: no models folder with a models_info.json (looked for {', '.join(preference)})"
    )


def load_object_models(models_dir: str | os.PathLike, obj_ids: Sequence[int] | None = None) -> dict[int, ObjectModel]:
    """Load ``models_info.json`` and ``obj_XXXXXX.ply`` of the requested objects (default all)."""
    models_dir = Path(models_dir)
    info = load_models_info(models_dir / "models_info.json")
    ids = sorted(info) if obj_ids is None else list(obj_ids)
    out = {}
    for obj_id in ids:
        if obj_id not in info:
            raise BopFormatError(
                f"{models_dir / 'models_info.json'}: unknown obj_id {obj_id} (known: {sorted(info)})"
            )
        ply = models_dir / f"obj_{obj_id:06d}.ply"
        v, f, c = load_ply(ply)
        out[obj_id] = ObjectModel(obj_id=obj_id, vertices=v, faces=f, info=info[obj_id], colors=c, path=ply)
    return out


# --------------------------------------------------------------------------------------
# Scenes


def load_scene_camera(path: str | os.PathLike) -> dict[int, dict]:
    """``{im_id: {'cam_K': (3,3) float64, 'depth_scale': float (mm per depth PNG unit; None when the entry
    has none), ['cam_R_w2c' (3,3), 'cam_t_w2c' (3,)]}}``."""
    path = Path(path)
    raw = _load_json(path)
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected a JSON object {{im_id: camera}}")
    out = {}
    for key, cam in raw.items():
        im_id = _int_key(path, key)
        where = f"image {key}"
        entry = {"cam_K": check_camera_K(path, where, _array(path, where, _get(path, where, cam, "cam_K"), 9, "cam_K"))}
        # absent: None, not 1.0 (T-LESS's is 0.1: a guessed scale would put VSD's depths 10x off); the
        # evaluation, which reads the depth, names the file when it needs one
        entry["depth_scale"] = number_field(path, where, cam, "depth_scale", 1.0) if "depth_scale" in cam else None
        if entry["depth_scale"] is not None and entry["depth_scale"] <= 0:
            raise BopFormatError(f"{path}: {where}: 'depth_scale' must be > 0 (mm per depth PNG unit), "
                                 f"got {entry['depth_scale']!r}")
        if "cam_R_w2c" in cam:
            entry["cam_R_w2c"] = _array(path, where, cam["cam_R_w2c"], 9, "cam_R_w2c").reshape(3, 3)
        if "cam_t_w2c" in cam:
            entry["cam_t_w2c"] = _array(path, where, cam["cam_t_w2c"], 3, "cam_t_w2c")
        out[im_id] = entry
    return out


def save_scene_camera(path: str | os.PathLike, scene_camera: dict[int, dict]) -> None:
    out = {}
    for im_id, cam in sorted(scene_camera.items()):
        e = {"cam_K": [float(x) for x in np.asarray(cam["cam_K"]).reshape(-1)]}
        if cam.get("depth_scale") is not None:  # an image without one is written without one
            e["depth_scale"] = float(cam["depth_scale"])
        for k, n in (("cam_R_w2c", 9), ("cam_t_w2c", 3)):
            if k in cam:
                e[k] = [float(x) for x in np.asarray(cam[k]).reshape(n)]
        out[str(im_id)] = e
    save_json(path, out)


def _load_per_image_lists(path: Path, what: str) -> dict[int, list]:
    """``{im_id: [entry, ...]}`` of a per-image BOP file, with the ids and list types checked."""
    raw = _load_json(path)
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path}: expected a JSON object {{im_id: [{what}, ...]}}")
    out = {}
    for key, entries in raw.items():
        im_id = _int_key(path, key)
        if not isinstance(entries, list):
            raise BopFormatError(f"{path}: image {key}: expected a list of {what}")
        out[im_id] = entries
    return out


def load_scene_gt(path: str | os.PathLike) -> dict[int, list[dict]]:
    """``{im_id: [{'obj_id': int, 'cam_R_m2c': (3,3) float64, 'cam_t_m2c': (3,) float64 mm}]}``."""
    path = Path(path)
    out = {}
    for im_id, gts in _load_per_image_lists(path, "GT instances").items():
        lst = []
        for i, gt in enumerate(gts):
            where = f"image {im_id}, instance {i}"
            lst.append({
                "obj_id": int_field(path, where, gt, "obj_id"),
                "cam_R_m2c": _array(path, where, _get(path, where, gt, "cam_R_m2c"), 9, "cam_R_m2c").reshape(3, 3),
                "cam_t_m2c": _array(path, where, _get(path, where, gt, "cam_t_m2c"), 3, "cam_t_m2c"),
            })
        out[im_id] = lst
    return out


def save_scene_gt(path: str | os.PathLike, scene_gt: dict[int, list[dict]]) -> None:
    out = {}
    for im_id, gts in sorted(scene_gt.items()):
        out[str(im_id)] = [
            {"cam_R_m2c": [float(x) for x in np.asarray(g["cam_R_m2c"]).reshape(9)],
             "cam_t_m2c": [float(x) for x in np.asarray(g["cam_t_m2c"]).reshape(3)],
             "obj_id": int(g["obj_id"])}
            for g in gts
        ]
    save_json(path, out)


GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract")


def _check_gt_info(path: Path, where: str, inf: Any) -> None:
    """One scene_gt_info.json entry: visib_fract a number in [0, 1], the boxes (when there) 4 numbers,
    the px_count_* (when there) integers; else BopFormatError naming the file, entry and key."""
    _get(path, where, inf, "visib_fract")
    vf = number_field(path, where, inf, "visib_fract", 0.0)
    if not 0.0 <= vf <= 1.0:
        raise BopFormatError(f"{path}: {where}: 'visib_fract' must be in [0, 1], got {vf!r}")
    for key in ("bbox_obj", "bbox_visib"):
        if key in inf and not _flat_numbers(inf[key], 4):
            _array(path, where, inf[key], 4, f"{key} [x, y, w, h]")
    for key in ("px_count_all", "px_count_valid", "px_count_visib"):
        if key in inf:
            int_field(path, where, inf, key)


def load_scene_gt_info(path: str | os.PathLike) -> dict[int, list[dict]]:
    """``{im_id: [{bbox_obj [x,y,w,h], bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract}]}``."""
    path = Path(path)
    out = {}
    for im_id, infos in _load_per_image_lists(path, "GT info entries").items():
        for i, inf in enumerate(infos):
            _check_gt_info(path, f"image {im_id}, instance {i}", inf)
        out[im_id] = [dict(inf) for inf in infos]
    return out


def save_scene_gt_info(path: str | os.PathLike, scene_gt_info: dict[int, list[dict]]) -> None:
    save_json(path, {str(k): v for k, v in sorted(scene_gt_info.items())})


def load_test_targets(path: str | os.PathLike) -> list[dict]:
    """``[{'scene_id', 'im_id', 'obj_id', 'inst_count'}]`` (ints)."""
    path = Path(path)
    raw = _load_json(path)
    if not isinstance(raw, list):
        raise BopFormatError(f"{path}: expected a JSON list of targets")
    out = []
    seen: dict[tuple[int, int, int], int] = {}
    for i, t in enumerate(raw):
        where = f"target {i}"
        vals = {k: _get(path, where, t, k) for k in ("scene_id", "im_id", "obj_id", "inst_count")}
        bad = [k for k, v in vals.items() if isinstance(v, bool) or not isinstance(v, int)]
        if bad or vals["inst_count"] < 1:
            raise BopFormatError(f"{path}: {where}: scene_id, im_id, obj_id must be integers and inst_count an "
                                 f"integer >= 1, got {vals}")
        key = (vals["scene_id"], vals["im_id"], vals["obj_id"])
        if key in seen:  # counted twice, its instances would weigh double in every recall
            raise BopFormatError(f"{path}: {where}: scene {key[0]}, image {key[1]}, object {key[2]} is already "
                                 f"target {seen[key]}; expected one entry per (scene_id, im_id, obj_id)")
        seen[key] = i
        out.append(vals)
    return out


def save_test_targets(path: str | os.PathLike, targets: list[dict]) -> None:
    save_json(path, [{k: int(t[k]) for k in ("im_id", "inst_count", "obj_id", "scene_id")} for t in targets])


# --------------------------------------------------------------------------------------
# Images


def load_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB (grey images are repeated to three channels)."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: image not found")
    try:
        pil = Image.open(path)
        if pil.mode.startswith("I"):
            # 16-bit grey (PIL modes I;16*, I): convert("RGB") would clip every value above 255 to white
            grey = np.asarray(pil).astype(np.float64)
        elif pil.mode == "F":
            raise BopFormatError(f"{path}: a floating-point image (PIL mode F); expected 8- or 16-bit RGB or grey")
        else:
            return np.asarray(pil.convert("RGB"))
    except BopFormatError:
        raise
    except Exception as e:
        raise BopFormatError(f"{path}: image does not load ({e})") from None
    if grey.size and (grey.min() < 0 or grey.max() > 65535):
        raise BopFormatError(f"{path}: grey values {grey.min():.0f}..{grey.max():.0f}, expected a 16-bit image (0..65535)")
    grey8 = np.round(grey * (255.0 / 65535.0)).astype(np.uint8)
    return np.repeat(grey8[..., None], 3, axis=-1)


def check_camera_K(path: str | os.PathLike, where: str, K: np.ndarray) -> np.ndarray:
    """A camera matrix K (3, 3) read from ``path`` (``where``: its place in the file), checked: finite,
    fx > 0 and fy > 0, a last row of 0 0 1 (a pinhole camera). Returns K."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and abs(K[1, 0]) < 1e-9
            and np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-9)):
        raise BopFormatError(f"{path}: {where}: cam_K must be finite with fx > 0, fy > 0, a second row "
                             f"starting with 0 and a last row of 0 0 1, got {K.reshape(-1).tolist()}")
    return K


def save_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3) or (H, W) uint8/uint16 image; format from the suffix (png/jpg)."""
    from PIL import Image

    path = Path(path)
    image = np.asarray(image)
    buf = io.BytesIO()
    fmt = "JPEG" if path.suffix.lower() in (".jpg", ".jpeg") else "PNG"
    if image.dtype == np.uint16:
        Image.fromarray(image).save(buf, format="PNG")
    else:
        kw = {"quality": 95} if fmt == "JPEG" else {"compress_level": 3}
        Image.fromarray(image.astype(np.uint8)).save(buf, format=fmt, **kw)
    atomic_write_bytes(path, buf.getvalue())


def load_depth(path: str | os.PathLike, depth_scale: float = 1.0) -> np.ndarray:
    """(H, W) float32 depth in mm: the uint16 PNG value times ``depth_scale``; 0 = no depth."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: depth image not found")
    try:
        d = np.asarray(Image.open(path))
    except Exception as e:
        raise BopFormatError(f"{path}: depth image does not load ({e})") from None
    if d.ndim != 2:
        raise BopFormatError(f"{path}: depth image must have one channel, got shape {d.shape}")
    return d.astype(np.float32) * np.float32(depth_scale)


def save_depth(path: str | os.PathLike, depth_mm: np.ndarray, depth_scale: float = 1.0) -> None:
    """Write (H, W) depth in mm as a uint16 PNG of ``round(depth_mm / depth_scale)``."""
    d = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    if d.size and d.max() > 65535:
        raise ValueError(f"{path}: depth {d.max() * depth_scale:.1f} mm does not fit uint16 at depth_scale {depth_scale}")
    save_image(path, np.clip(d, 0, 65535).astype(np.uint16))


def load_mask(path: str | os.PathLike) -> np.ndarray:
    """(H, W) bool mask (PNG value > 0)."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: mask not found")
    return np.asarray(Image.open(path).convert("L")) > 0


def save_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    save_image(path, (np.asarray(mask) > 0).astype(np.uint8) * 255)


# --------------------------------------------------------------------------------------
# Results and detections


@dataclass
class PoseEstimate:
    """One row of a BOP results CSV. R (3,3) float64, t_mm (3,) float64, time_s per image."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_mm: np.ndarray
    time_s: float = -1.0


RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_RESULTS_COLUMNS = RESULTS_HEADER.split(",")
# |R R^T - I| and |det R - 1| a results row may have: files printed with a few digits pass, a
# matrix that is no rotation (a scaled, reflected or transposed-wrong one) does not
RESULTS_ROTATION_TOL = 1e-3


def _results_field(path: Path, lineno: int, parts: list[str], i: int, kind: type) -> Any:
    """Column ``i`` of a results row as ``kind`` (int or float); else BopFormatError naming the
    file, line, column and value."""
    try:
        return kind(parts[i])
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise BopFormatError(f"{path}: line {lineno}: {_RESULTS_COLUMNS[i]} must be {what}, "
                             f"got {parts[i].strip()!r}") from None


def _results_row(path: Path, lineno: int, line: str) -> PoseEstimate:
    """One results CSV row; a malformed one raises naming the file and line."""
    parts = line.split(",")
    if len(parts) != 7:
        raise BopFormatError(
            f"{path}: line {lineno}: expected 7 comma-separated fields "
            f"({RESULTS_HEADER}), got {len(parts)}"
        )
    scene_id, im_id, obj_id = (_results_field(path, lineno, parts, i, int) for i in range(3))
    score, time_s = (_results_field(path, lineno, parts, i, float) for i in (3, 6))
    try:
        R = np.array([float(x) for x in parts[4].split()], dtype=np.float64)
        t = np.array([float(x) for x in parts[5].split()], dtype=np.float64)
    except ValueError:
        raise BopFormatError(f"{path}: line {lineno}: R and t must be space-separated numbers") from None
    if R.size != 9:
        raise BopFormatError(f"{path}: line {lineno}: R must have 9 values (row-major 3x3), got {R.size}")
    if t.size != 3:
        raise BopFormatError(f"{path}: line {lineno}: t must have 3 values (mm), got {t.size}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise BopFormatError(f"{path}: line {lineno}: R and t must be finite")
    if not (np.isfinite(score) and np.isfinite(time_s)):
        raise BopFormatError(f"{path}: line {lineno}: score and time must be finite (time -1 when unknown)")
    return PoseEstimate(scene_id, im_id, obj_id, score, R.reshape(3, 3), t, time_s)


def load_results_csv(path: str | os.PathLike,
                     skipped: list[tuple[int, str]] | None = None) -> list[PoseEstimate]:
    """Read a BOP 2019 results CSV; every malformed row raises naming the file and line.

    ``skipped``: when a list is given, malformed rows are skipped instead, each appended to it
    as ``(line number, message)`` (third-party files with a few broken rows).
    """
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: results file not found")
    out, linenos, first_skipped = [], [], len(skipped or [])
    with open(path, newline="") as f:
        for lineno, line in enumerate(f, start=1):
            line = line.strip()
            if not line:
                continue
            header = line.lstrip("\ufeff").replace(" ", "") if lineno == 1 else ""
            if header.startswith("scene_id"):
                if header != RESULTS_HEADER:
                    raise BopFormatError(f"{path}: line 1: header {line!r}, expected {RESULTS_HEADER!r} "
                                         "(BOP 2019 results: the columns in this order)")
                continue
            try:
                out.append(_results_row(path, lineno, line))
                linenos.append(lineno)
            except BopFormatError as e:
                if skipped is None:
                    raise
                skipped.append((lineno, str(e)))
    out = _rotation_rows(path, out, linenos, skipped)
    if skipped is not None:
        skipped[first_skipped:] = sorted(skipped[first_skipped:])
    return out


def _rotation_rows(path: Path, rows: list[PoseEstimate], linenos: list[int],
                   skipped: list[tuple[int, str]] | None) -> list[PoseEstimate]:
    """The rows whose R is a rotation within RESULTS_ROTATION_TOL; another raises naming its line
    (or, with ``skipped``, is appended to it). A matrix that is no rotation was scored as one,
    its errors against the GT meaningless. Checked at once: row by row it doubled the reading
    time of a 50k-row file."""
    if not rows:
        return rows
    R = np.stack([r.R for r in rows])
    bad = ((np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) > RESULTS_ROTATION_TOL)
           | (np.abs(np.linalg.det(R) - 1.0) > RESULTS_ROTATION_TOL))
    if not bad.any():
        return rows
    keep = ~bad
    for i in np.flatnonzero(bad):
        try:
            _check_rigid(path, f"line {linenos[i]}", R[i], RESULTS_ROTATION_TOL,
                         "R is not a rotation: its 9 values (row-major 3x3)")
            keep[i] = True  # at the tolerance's edge the one-matrix product rounds the other way
        except BopFormatError as e:
            if skipped is None:
                raise
            skipped.append((linenos[i], str(e)))
    return [r for r, k in zip(rows, keep) if k]


def save_results_csv(path: str | os.PathLike, estimates: Sequence[PoseEstimate]) -> None:
    """Write a BOP 2019 results CSV (R row-major, t in mm, full float precision). A non-finite
    number raises ValueError before anything is written (the evaluation would refuse the row)."""
    for i, e in enumerate(estimates):
        if not all(np.isfinite(np.asarray(x, np.float64)).all() for x in (e.R, e.t_mm, e.score, e.time_s)):
            raise ValueError(f"{path}: estimate {i} (scene {e.scene_id}, image {e.im_id}, obj {e.obj_id}) "
                             "has a non-finite R, t, score or time")
    with atomic_write(path) as f:
        f.write(RESULTS_HEADER + "\n")
        for e in estimates:
            R = " ".join(_float_str(x) for x in np.asarray(e.R).reshape(9))
            t = " ".join(_float_str(x) for x in np.asarray(e.t_mm).reshape(3))
            f.write(f"{e.scene_id},{e.im_id},{e.obj_id},{_float_str(e.score)},{R},{t},{_float_str(e.time_s)}\n")


@dataclass
class Detection:
    """One 2D detection. bbox_xywh in pixels (x, y, w, h); time_s of the detector per image."""

    scene_id: int
    im_id: int
    obj_id: int
    bbox_xywh: np.ndarray
    score: float = 1.0
    time_s: float = 0.0


def int_field(path: Path, where: str, d: dict, key: str) -> int:
    """``d[key]`` as an int: an integer (or an integral float, 3.0); else BopFormatError naming
    the file, the entry and the key."""
    v = _get(path, where, d, key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
        raise BopFormatError(f"{path}: {where}: {key!r} must be an integer, got {v!r}")
    return int(v)


def number_field(path: Path, where: str, d: dict, key: str, default: float) -> float:
    """``d.get(key, default)`` as a finite float; else BopFormatError naming the file, entry and key."""
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BopFormatError(f"{path}: {where}: {key!r} must be a finite number, got {v!r}")
    return float(v)


def load_detections(path: str | os.PathLike) -> list[Detection]:
    """Read BOP default detections ``[{scene_id, image_id, category_id, bbox, score, time}]``."""
    path = Path(path)
    raw = _load_json(path)
    if not isinstance(raw, list):
        raise BopFormatError(f"{path}: expected a JSON list of detections")
    out = []
    for i, d in enumerate(raw):
        where = f"detection {i}"
        bbox = _array(path, where, _get(path, where, d, "bbox"), 4, "bbox")
        if bbox[2] <= 0 or bbox[3] <= 0:
            raise BopFormatError(f"{path}: {where}: bbox [x, y, w, h] must have positive w and h, got {bbox.tolist()}")
        if bbox[0] < 0 or bbox[1] < 0:
            raise BopFormatError(f"{path}: {where}: bbox [x, y, w, h] must not be negative, got {bbox.tolist()}")
        out.append(Detection(
            scene_id=int_field(path, where, d, "scene_id"),
            im_id=int_field(path, where, d, "image_id"),
            obj_id=int_field(path, where, d, "category_id"),
            bbox_xywh=bbox,
            score=number_field(path, where, d, "score", 1.0),
            time_s=number_field(path, where, d, "time", 0.0),
        ))
    return out


def save_detections(path: str | os.PathLike, detections: Sequence[Detection]) -> None:
    save_json(path, [
        {"scene_id": d.scene_id, "image_id": d.im_id, "category_id": d.obj_id,
         "bbox": [float(x) for x in d.bbox_xywh], "score": float(d.score), "time": float(d.time_s)}
        for d in detections
    ])


# --------------------------------------------------------------------------------------
# Dataset folder


class BopDataset:
    """Paths and readers of one BOP dataset folder (e.g. ``tless/``).

    ``root/{models,models_cad,models_eval}/``, ``root/SPLIT/SCENE/{rgb,depth,mask,mask_visib}``,
    ``root/test_targets_bop19.json``. Split names are folder names (``train_pbr``, ``test``,
    ``test_primesense``...).
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: dataset folder not found")

    def splits(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and any(
            (s / "scene_gt.json").is_file() or (s / "scene_camera.json").is_file()
            for s in p.iterdir() if s.is_dir()))

    def find_split(self, prefix: str = "test") -> str:
        """The split folder named ``prefix`` or starting with ``prefix_`` (first in sort order)."""
        cands = [s for s in self.splits() if s == prefix or s.startswith(prefix + "_")]
        if not cands:
            raise BopFormatError(f"{self.root}: no split folder named {prefix!r} or {prefix}_* (found {self.splits()})")
        return prefix if prefix in cands else cands[0]

    def split_dir(self, split: str) -> Path:
        d = self.root / split
        if not d.is_dir():
            raise BopFormatError(f"{d}: split folder not found (splits here: {self.splits()})")
        return d

    def scene_ids(self, split: str) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir(split).iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, split: str, scene_id: int) -> Path:
        return self.root / split / f"{scene_id:06d}"

    def models_dir(self, name: str | None = None, preference: Sequence[str] = MODEL_DIR_NAMES) -> Path:
        return find_models_dir(self.root, name, preference)

    # One home for the three scene files' paths: callers name them in their error messages.
    def scene_camera_path(self, split: str, scene_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "scene_camera.json"

    def scene_gt_path(self, split: str, scene_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "scene_gt.json"

    def scene_gt_info_path(self, split: str, scene_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "scene_gt_info.json"

    def scene_camera(self, split: str, scene_id: int) -> dict[int, dict]:
        return load_scene_camera(self.scene_camera_path(split, scene_id))

    def scene_gt(self, split: str, scene_id: int) -> dict[int, list[dict]]:
        return load_scene_gt(self.scene_gt_path(split, scene_id))

    def scene_gt_info(self, split: str, scene_id: int) -> dict[int, list[dict]]:
        return load_scene_gt_info(self.scene_gt_info_path(split, scene_id))

    def rgb_path(self, split: str, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(split, scene_id)
        for sub in ("rgb", "gray"):
            for ext in (".png", ".jpg", ".tif"):
                p = d / sub / f"{im_id:06d}{ext}"
                if p.is_file():
                    return p
        raise BopFormatError(f"{d / 'rgb'}: no image {im_id:06d}.png/.jpg")

    def depth_path(self, split: str, scene_id: int, im_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "depth" / f"{im_id:06d}.png"

    def mask_path(self, split: str, scene_id: int, im_id: int, gt_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "mask" / f"{im_id:06d}_{gt_id:06d}.png"

    def mask_visib_path(self, split: str, scene_id: int, im_id: int, gt_id: int) -> Path:
        return self.scene_dir(split, scene_id) / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"

    def test_targets_path(self) -> Path:
        return self.root / "test_targets_bop19.json"

    def image_size(self, split: str, scene_id: int, im_id: int) -> tuple[int, int]:
        """:func:`image_size` of one image of this dataset."""
        return image_size(self, split, scene_id, im_id)

    def image_cameras(self, split: str, keys: Sequence[tuple[int, int]], source: str,
                      what: str) -> dict[tuple[int, int], np.ndarray]:
        """K (3, 3) of every (scene, image) of ``keys``; a scene, image or image file the split
        lacks raises naming ``source`` (the file whose ``what``, e.g. detections, asked for it).
        Called before any work, so that a bad row stops a run before it writes anything."""
        cams: dict[int, dict] = {}
        out = {}
        for scene_id, im_id in keys:
            if scene_id not in cams:
                path = self.scene_camera_path(split, scene_id)
                if not path.is_file():
                    raise BopFormatError(f"{source}: {what} for scene {scene_id}, which split {split!r} of "
                                         f"{self.root} does not have (no {path})")
                cams[scene_id] = load_scene_camera(path)
            if im_id not in cams[scene_id]:
                raise BopFormatError(f"{source}: {what} for scene {scene_id} image {im_id}, which split "
                                     f"{split!r} of {self.root} does not have (not in scene_camera.json)")
            self.rgb_path(split, scene_id, im_id)  # raises naming the missing image file
            out[(scene_id, im_id)] = cams[scene_id][im_id]["cam_K"]
        return out


def image_size(ds: BopDataset, split: str, scene_id: int, im_id: int) -> tuple[int, int]:
    """(width, height) px of an image of a split, read from the file header only: its depth
    image when it has one, else its RGB / gray image."""
    from PIL import Image

    p = ds.depth_path(split, scene_id, im_id)
    if not p.is_file():
        p = ds.rgb_path(split, scene_id, im_id)
    try:
        with Image.open(p) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:
        raise BopFormatError(f"{p}: image does not load ({e})") from None


# --------------------------------------------------------------------------------------
# GT instances

NO_BOX = (-1.0, -1.0, -1.0, -1.0)  # bbox_visib / bbox_obj of an instance without that entry


@dataclass(eq=False)
class GtInstance:
    """One GT instance of a split: ``scene_gt.json`` + ``scene_gt_info.json`` + its camera.

    R (3, 3) float64 and t_mm (3,) float64: model-to-camera pose; K (3, 3) float64 and
    depth_scale of the image (mm per depth PNG unit, None when scene_camera.json has none); bbox_obj, bbox_visib (4,) float64 [x, y, w, h] px
    (:data:`NO_BOX` when the entry lacks them); visib_fract and the px_count_* are None when the
    scene has no ``scene_gt_info.json`` (only with ``require_info=False``). mask_path,
    mask_visib_path: where the dataset's masks of the instance are (they may not exist).
    """

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    R: np.ndarray
    t_mm: np.ndarray
    K: np.ndarray
    depth_scale: float | None
    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: float | None
    px_count_all: int | None
    px_count_valid: int | None
    px_count_visib: int | None
    mask_path: Path
    mask_visib_path: Path

    @property
    def has_visible_box(self) -> bool:
        """Whether ``bbox_visib`` is a non-empty box (w > 0 and h > 0)."""
        return bool(self.bbox_visib[2] > 0 and self.bbox_visib[3] > 0)


@dataclass(eq=False)
class GtImage:
    """One image of a split with GT: its camera (K (3, 3) float64, depth_scale or None) and its GT
    instances in ``scene_gt.json`` order (``instances[i].gt_id == i``)."""

    scene_id: int
    im_id: int
    K: np.ndarray
    depth_scale: float | None
    instances: list[GtInstance]


def _box(info: dict, key: str) -> np.ndarray:
    return np.asarray(info.get(key, NO_BOX), dtype=np.float64)


def _count(info: dict, key: str) -> int | None:
    return int(info[key]) if key in info else None


def _scene_images(ds: BopDataset, split: str, scene_id: int, require_info: bool) -> Iterator[GtImage]:
    gts = ds.scene_gt(split, scene_id)
    info_path = ds.scene_gt_info_path(split, scene_id)
    infos = ds.scene_gt_info(split, scene_id) if require_info or info_path.is_file() else None
    cams = ds.scene_camera(split, scene_id)
    for im_id in sorted(gts):
        gt = gts[im_id]
        info = None if infos is None else infos.get(im_id)
        if infos is not None and (info is None or len(info) != len(gt)):
            raise BopFormatError(f"{info_path}: image {im_id}: expected {len(gt)} entries like "
                                 f"scene_gt.json, got {0 if info is None else len(info)}")
        if im_id not in cams:
            raise BopFormatError(f"{ds.scene_camera_path(split, scene_id)}: no camera for image {im_id}")
        cam = cams[im_id]
        out = []
        for gt_id, g in enumerate(gt):
            inf = info[gt_id] if info is not None else {}
            vf = inf.get("visib_fract")
            out.append(GtInstance(
                scene_id, im_id, gt_id, g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"], cam["cam_K"],
                cam["depth_scale"], _box(inf, "bbox_obj"), _box(inf, "bbox_visib"),
                None if vf is None else float(vf), _count(inf, "px_count_all"),
                _count(inf, "px_count_valid"), _count(inf, "px_count_visib"),
                ds.mask_path(split, scene_id, im_id, gt_id),
                ds.mask_visib_path(split, scene_id, im_id, gt_id)))
        yield GtImage(scene_id, im_id, cam["cam_K"], cam["depth_scale"], out)


def iter_gt_images(dataset: BopDataset | str | os.PathLike, split: str, *,
                   scene_ids: Sequence[int] | None = None,
                   require_info: bool = True) -> Iterator[GtImage]:
    """A :class:`GtImage` for every image of ``scene_gt.json`` of the split's scenes (or of
    ``scene_ids``), in (scene, image) order. Scenes without a ``scene_gt.json`` are skipped. A
    ``scene_gt_info.json`` whose image lists differ in length from ``scene_gt.json``, or an
    image without a camera, raises :class:`BopFormatError`; so does a missing
    ``scene_gt_info.json`` unless ``require_info=False`` (the info fields are then None /
    :data:`NO_BOX`)."""
    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(dataset)
    for scene_id in ds.scene_ids(split) if scene_ids is None else scene_ids:
        if ds.scene_gt_path(split, scene_id).is_file():
            yield from _scene_images(ds, split, scene_id, require_info)


def iter_gt_instances(dataset: BopDataset | str | os.PathLike, split: str, *,
                      scene_ids: Sequence[int] | None = None,
                      require_info: bool = True) -> Iterator[GtInstance]:
    """Every GT instance of a split as a :class:`GtInstance`, in (scene, image, gt_id) order;
    see :func:`iter_gt_images` for the checks."""
    for image in iter_gt_images(dataset, split, scene_ids=scene_ids, require_info=require_info):
        yield from image.instances
