"""SymCode / ZebraPose code tables on the real T-LESS models: invariance under the symmetries
(discrete and continuous), the one-to-one baseline failing it, distinct codes on asymmetric
objects, locality, the code table file format, bad input, and rendered code maps.

All 30 objects are encoded once per session at the default density (2**16 + margin vertices,
twice that for continuous objects; d = 16; 2-9 s each on the loaded 2-core machine); the
ZebraPose tables only for a symmetric subset. Whole file: 225 s wall (about 2 min CPU) at load
average 7; set SYMNET_TEST_OBJECTS for a subset."""

from __future__ import annotations

import functools
import os
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from symnet.bop import load_object_models
from symnet.encoding import (
    TYPE_CODES,
    code_bits,
    code_of_points,
    codes_of_points,
    dataset_parts_path,
    encode_dataset,
    encode_object,
    hamming,
    hierarchical_codes,
    load_code_table,
    nn_hamming,
    save_code_table,
)
from symnet.geometry import rotation_about_axis
from symnet.symmetry import (
    SYM_CONTINUOUS,
    SYM_DISCRETE,
    SYM_NFOLD,
    flatten_continuous,
)

# SYMNET_TEST_OBJECTS="1,5,14,18,19,24,27,30" restricts the per-object tests to a
# representative subset (about a third of the runtime); the default is all 30 objects.
_ENV_IDS = os.environ.get("SYMNET_TEST_OBJECTS")
ALL_IDS = [int(x) for x in _ENV_IDS.split(",")] if _ENV_IDS else list(range(1, 31))
DISCRETE_IDS = [i for i in (5, 6, 7, 8, 9, 10, 11, 12, 19, 20, 23, 25, 26, 27, 28, 29) if i in ALL_IDS]
CONTINUOUS_IDS = [i for i in (1, 2, 3, 4, 13, 14, 15, 16, 17, 24, 30) if i in ALL_IDS]
ZEBRA_IDS = [1, 5, 19, 27]
BITS = 16


@functools.cache
def _models(models_dir) -> dict:
    return load_object_models(models_dir)


@functools.cache
def _table(models_dir, obj_id: int, scheme: str = "symcode"):
    return encode_object(_models(models_dir)[obj_id], BITS, scheme)


def _sample_surface(vertices, faces, n, rng, face_mask=None):
    """Area-weighted random points (n, 3) on the faces (optionally only ``face_mask``) and
    their unit face normals."""
    f = faces if face_mask is None else faces[face_mask]
    v = vertices.astype(np.float64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    idx = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    normal = cr[idx] / np.maximum(np.linalg.norm(cr[idx], axis=1, keepdims=True), 1e-12)
    return p, normal


def _spacing(table) -> float:
    """Median edge length (mm) of the densified mesh: one vertex spacing."""
    v, f = table.vertices.astype(np.float64), table.faces
    return float(np.median(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)))


def _tangent_step(p, normal, step, rng):
    u = rng.normal(size=p.shape)
    u -= (u * normal).sum(1, keepdims=True) * normal
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    return p + step * u


def _discrete_invariance(table, model, rng, n=4000):
    """Per symmetry transform: (points kept, first-8-bit mismatches at m.p, at a point one
    spacing away, summed d-bit Hamming at m.p, one spacing away)."""
    cls = table.sym_class
    # generic points where the mesh has the symmetry (the symcode classification decides the
    # region; the zebrapose table carries the same classification)
    face_mask = np.all(np.isin(cls[table.faces], [SYM_DISCRETE, SYM_NFOLD]), axis=1)
    p, normal = _sample_surface(table.vertices, table.faces, n, rng, face_mask)
    step = _spacing(table)
    near = _tangent_step(p, normal, step, rng)
    tree = table.tree()
    c_p = code_of_points(table, p)
    c_near = code_of_points(table, near)
    SR, St = model.sym_transforms()
    out = []
    for R, t in zip(SR[1:], St[1:]):
        q = p @ R.T + t
        on_surface = tree.query(q)[0] <= step
        c_q = code_of_points(table, q)
        k = on_surface
        out.append((int(k.sum()),
                    int((hamming(c_p[k], c_q[k], BITS, 8) > 0).sum()),
                    int((hamming(c_p[k], c_near[k], BITS, 8) > 0).sum()),
                    int(hamming(c_p[k], c_q[k], BITS).sum()),
                    int(hamming(c_p[k], c_near[k], BITS).sum())))
    return out


@pytest.mark.parametrize("obj_id", DISCRETE_IDS)
def test_discrete_invariance_symcode(tless_models_dir, obj_id):
    table = _table(tless_models_dir, obj_id)
    rng = np.random.default_rng(obj_id)
    for kept, mis_sym, mis_near, ham_sym, ham_near in _discrete_invariance(table, _models(tless_models_dir)[obj_id], rng):
        print(f"obj {obj_id}: {kept} points; 8-bit mismatch at m.p {mis_sym / kept:.4f} vs one "
              f"spacing away {mis_near / kept:.4f}; mean Hamming {ham_sym / kept:.3f} vs {ham_near / kept:.3f}")
        assert kept >= 1000
        assert mis_sym <= 1.5 * mis_near + 2
        assert ham_sym <= 1.5 * ham_near + 2 * BITS


@pytest.mark.parametrize("obj_id", [5, 19, 27])
def test_discrete_invariance_fails_for_zebrapose(tless_models_dir, obj_id):
    table = _table(tless_models_dir, obj_id, "zebrapose")
    rng = np.random.default_rng(obj_id)
    for kept, mis_sym, mis_near, ham_sym, ham_near in _discrete_invariance(table, _models(tless_models_dir)[obj_id], rng):
        print(f"obj {obj_id} ZebraPose: 8-bit mismatch at m.p {mis_sym / kept:.4f} vs one "
              f"spacing away {mis_near / kept:.4f}; mean Hamming {ham_sym / kept:.3f} vs {ham_near / kept:.3f}")
        assert mis_sym > 1.5 * mis_near + 2
        assert ham_sym > 1.5 * ham_near + 2 * BITS


def _continuous_invariance(table, model, rng, n=4000):
    """(fraction of coinciding-flattened vertex pairs agreeing on 8 bits, number of pairs,
    fraction of rotated surface points agreeing on 4 bits, number of points)."""
    axis = model.info["symmetries_continuous"][0]["axis"]
    offset = model.info["symmetries_continuous"][0]["offset"]
    sel = np.flatnonzero(table.sym_class == SYM_CONTINUOUS)
    flat = flatten_continuous(table.vertices[sel], axis, offset)
    d, j = cKDTree(flat).query(flat, k=2, distance_upper_bound=1e-5 * model.diameter)
    # vertex i and another vertex whose flattened coordinate coincides with it
    partner = np.where(j[:, 0] != np.arange(len(sel)), j[:, 0], j[:, 1])
    has = np.isfinite(np.where(j[:, 0] != np.arange(len(sel)), d[:, 0], d[:, 1]))
    a, b = sel[has], sel[partner[has]]
    pair_agree = float(np.mean(hamming(table.codes[a], table.codes[b], BITS, 8) == 0)) if len(a) else np.nan
    face_mask = np.all(table.sym_class[table.faces] == SYM_CONTINUOUS, axis=1)
    p, _ = _sample_surface(table.vertices, table.faces, n, rng, face_mask)
    o = np.asarray(offset, dtype=np.float64)
    Rs = rotation_about_axis(rng.uniform(0, 2 * np.pi, size=n), axis)
    q = np.einsum("nij,nj->ni", Rs, p - o) + o
    # where the mesh has the symmetry: q on the surface, and the nearest vertices of p and q
    # both in the continuous class (not a detail that breaks the symmetry)
    d_q, j_q = table.tree().query(q)
    j_p = table.tree().query(p)[1]
    keep = (d_q <= _spacing(table)) & (table.sym_class[j_q] == SYM_CONTINUOUS) & (
        table.sym_class[j_p] == SYM_CONTINUOUS)
    c_p, c_q = code_of_points(table, p[keep]), code_of_points(table, q[keep])
    rot_agree = float(np.mean(hamming(c_p, c_q, BITS, 4) == 0))
    return pair_agree, int(len(a)), rot_agree, int(keep.sum())


@pytest.mark.parametrize("obj_id", CONTINUOUS_IDS)
def test_continuous_invariance_symcode(tless_models_dir, obj_id):
    model = _models(tless_models_dir)[obj_id]
    pair_agree, n_pairs, rot_agree, n_rot = _continuous_invariance(
        _table(tless_models_dir, obj_id), model, np.random.default_rng(obj_id))
    print(f"obj {obj_id}: coinciding-flattened pairs agreeing on 8 bits {pair_agree:.4f} "
          f"({n_pairs} pairs); rotated points agreeing on 4 bits {rot_agree:.4f} ({n_rot} points)")
    if n_pairs:
        assert pair_agree >= 0.98
    assert n_rot >= 1000
    assert rot_agree >= 0.94


@pytest.mark.parametrize("obj_id", [1])
def test_continuous_invariance_fails_for_zebrapose(tless_models_dir, obj_id):
    model = _models(tless_models_dir)[obj_id]
    pair_agree, n_pairs, rot_agree, n_rot = _continuous_invariance(
        _table(tless_models_dir, obj_id, "zebrapose"), model, np.random.default_rng(obj_id))
    print(f"obj {obj_id} ZebraPose: pairs agreeing on 8 bits {pair_agree:.4f} ({n_pairs} pairs); "
          f"rotated points agreeing on 4 bits {rot_agree:.4f}")
    assert n_pairs > 100
    assert pair_agree < 0.98
    assert rot_agree < 0.94


# --------------------------------------------------------------------------------------
# Canonical-point codes


def _group_images(table, gid: int, p: np.ndarray, rng) -> list[np.ndarray]:
    """Images of points p (n, 3) under every transform of group ``gid`` except the identity;
    a continuous group also gets a random rotation about its axis composed with each of its
    discrete transforms (identity included)."""
    R, t = table.group_transforms_Rt(gid)
    if table.group_kind[gid] != SYM_CONTINUOUS:
        return [p @ Rk.T + tk for Rk, tk in zip(R[1:], t[1:])]
    a, o = table.group_axis[gid], table.group_offset[gid]
    out = []
    for Rk, tk in zip(R, t):
        Rc = rotation_about_axis([rng.uniform(0.3, 2 * np.pi - 0.3)], a)[0]
        out.append((p @ Rk.T + tk - o) @ Rc.T + o)
    return out


@pytest.mark.parametrize("obj_id", [1, 2, 5, 14, 19, 27])
def test_codes_of_points_invariant_under_every_group_transform(tless_models_dir, obj_id):
    """codes_of_points(m x) == codes_of_points(x) for random surface points x of each symmetric
    group and every transform m of the group, wherever the mesh has the symmetry (m x on the
    surface, the nearest vertices of x and m x both in the group): the canonical point does not
    depend on the triangulation. The nearest-vertex code does not have this property."""
    table = _table(tless_models_dir, obj_id)
    rng = np.random.default_rng(obj_id)
    tree, step = table.tree(), _spacing(table)
    groups = [g for g in range(len(table.group_kind)) if table.group_kind[g] != 0 and np.any(table.group_id == g)]
    assert groups
    for gid in groups:
        face_mask = np.all(table.group_id[table.faces] == gid, axis=1)
        p, _ = _sample_surface(table.vertices, table.faces, 3000, rng, face_mask)
        c_p = codes_of_points(table, p)
        assert np.isin(c_p, table.codes).all()
        for q in _group_images(table, gid, p, rng):
            d, j = tree.query(q)
            keep = (d <= step) & (table.group_id[j] == gid) & (table.group_id[tree.query(p)[1]] == gid)
            assert keep.sum() >= 500
            c_q = codes_of_points(table, q[keep])
            equal = float(np.mean(c_q == c_p[keep]))
            nearest = float(np.mean(code_of_points(table, q[keep]) == code_of_points(table, p[keep])))
            print(f"obj {obj_id} group {gid} (kind {table.group_kind[gid]}): {keep.sum()} points, "
                  f"canonical codes equal {equal:.5f}, nearest-vertex codes equal {nearest:.4f}")
            # exact up to rounding ties of the canonical point on the fundamental region's border
            assert equal >= 0.999
            assert nearest < equal


def test_codes_of_points_zebrapose_and_old_tables(tless_models_dir, tmp_path):
    """ZebraPose: the nearest vertex's code. A table without the group fields (written before
    them) loads; codes_of_points then asks to re-run `symnet encode`."""
    from symnet.encoding import _GROUP_FIELDS

    z = _table(tless_models_dir, 5, "zebrapose")
    p = z.vertices[::97].astype(np.float64) + 0.05
    np.testing.assert_array_equal(codes_of_points(z, p), code_of_points(z, p))
    t = _table(tless_models_dir, 5)
    save_code_table(tmp_path / "t.npz", t)
    with np.load(tmp_path / "t.npz") as f:
        d = {k: f[k] for k in f.files if k not in _GROUP_FIELDS}
    np.savez(tmp_path / "old.npz", **d)
    old = load_code_table(tmp_path / "old.npz")
    assert not old.has_groups()
    with pytest.raises(ValueError, match="re-run `symnet encode`"):
        codes_of_points(old, p)


@pytest.mark.parametrize("obj_id", [18, 21, 22])
def test_asymmetric_codes_are_one_to_one(tless_models_dir, obj_id):
    table = _table(tless_models_dir, obj_id)
    n = len(np.unique(np.round(table.vertices / 1e-4), axis=0))
    used = len(table.code_values)
    print(f"obj {obj_id}: {used} distinct codes of min(2^{BITS}, {n})")
    assert used >= 0.9 * min(2**BITS, n)


@pytest.mark.parametrize("obj_id", ALL_IDS)
def test_locality_and_orbits_share_codes(tless_models_dir, obj_id):
    table = _table(tless_models_dir, obj_id)
    h = nn_hamming(table)
    print(f"obj {obj_id}: mean NN Hamming {h:.3f} bits (d={BITS}), {len(table.code_values)} codes, "
          f"{table.summary['time_s']['total_s']:.2f} s")
    assert h <= 3.0
    # every vertex of one correspondence set (same main vertex) has the same code
    _, inv = np.unique(table.main_vertices, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    first = np.zeros(inv.max() + 1, dtype=np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    np.testing.assert_array_equal(table.codes, table.codes[first[inv]])


def test_random_codes_are_not_local(tless_models_dir):
    # the locality figure means something: shuffled codes give about d/2
    table = _table(tless_models_dir, 18)
    shuffled = encode_object.__globals__["build_table"](
        table.vertices, table.faces, np.random.default_rng(0).permutation(table.codes), BITS,
        table.sym_class, table.main_vertices, 18, "symcode")
    assert nn_hamming(shuffled) > 6


# --------------------------------------------------------------------------------------
# Hierarchical 2-means


def test_balanced_splits_are_equal_halves(rng):
    x = rng.normal(size=(5000, 3)) * [30, 10, 3] + [0, 0, 100]
    codes = hierarchical_codes(x, 10, balanced=True, seed=1)
    for level in range(1, 11):
        prefix = codes.astype(np.int64) >> (10 - level)
        counts = np.bincount(prefix, minlength=2**level)
        parents = counts.reshape(-1, 2)
        assert np.all(np.abs(parents[:, 0] - parents[:, 1]) <= 1)


def test_plain_two_means_matches_sklearn(rng):
    from sklearn.cluster import KMeans

    x = np.concatenate([rng.normal(size=(3000, 3)) + [0, 0, 0], rng.normal(size=(1000, 3)) * 2 + [9, 4, 1]])
    ours = hierarchical_codes(x, 1, balanced=False).astype(int)
    ref = KMeans(2, n_init=4, random_state=0).fit_predict(x)
    agree = max(np.mean(ours == ref), np.mean(ours != ref))
    assert agree >= 0.995
    # plain keeps the 3000/1000 imbalance, balanced cuts 2000/2000
    assert abs(int(ours.sum()) - 1000) < 50 or abs(int(ours.sum()) - 3000) < 50
    assert int(hierarchical_codes(x, 1).sum()) == 2000


def test_codes_deterministic_for_a_seed(rng):
    x = rng.normal(size=(3000, 3))
    np.testing.assert_array_equal(hierarchical_codes(x, 12, seed=3), hierarchical_codes(x, 12, seed=3))
    assert hierarchical_codes(x, 20).max() < 2**20


def test_locality_of_codes_on_a_line():
    # a coarse-to-fine hierarchy: neighbours along a line share long prefixes
    x = np.column_stack([np.linspace(0, 1, 4096), np.zeros(4096), np.zeros(4096)])
    codes = hierarchical_codes(x, 12)
    np.testing.assert_array_equal(np.sort(codes), np.arange(4096))
    bits = code_bits(codes, 12)
    assert np.all(np.diff(bits[:, 0].astype(int)) >= 0) or np.all(np.diff(bits[:, 0].astype(int)) <= 0)


@pytest.mark.parametrize("bits", [0, 21, -1, 2.5, True])
def test_bits_out_of_range(rng, bits):
    with pytest.raises(ValueError, match="from 1 to 20"):
        hierarchical_codes(rng.normal(size=(10, 3)), bits)


def test_encode_object_bad_input(tless_models_dir):
    m = _models(tless_models_dir)[19]
    with pytest.raises(ValueError, match="from 1 to 20"):
        encode_object(m, 21)
    with pytest.raises(ValueError, match="scheme"):
        encode_object(m, 8, "random")
    broken = type(m)(obj_id=99, vertices=m.vertices, faces=np.zeros((0, 3), dtype=np.int64), info=m.info)
    with pytest.raises(ValueError, match="no triangle faces"):
        encode_object(broken, 8)


# --------------------------------------------------------------------------------------
# Files and the command


def _models_only_dataset(tmp_path, src, ids):
    """A dataset folder holding nothing but models/ (links to the shared files)."""
    import json

    d = tmp_path / "mydata" / "models"
    d.mkdir(parents=True)
    info = json.loads((src / "models_info.json").read_text())
    (d / "models_info.json").write_text(json.dumps({str(i): info[str(i)] for i in ids}))
    for i in ids:
        os.symlink(src / f"obj_{i:06d}.ply", d / f"obj_{i:06d}.ply")
    return tmp_path / "mydata"


def test_encode_command_writes_tables(tless_models_dir, tmp_path):
    from symnet.cli import main

    ds = _models_only_dataset(tmp_path, tless_models_dir, [19, 21])
    assert main(["encode", str(ds), "--objects", "19", "--bits", "8"]) in (0, None)
    path = ds / "symcode" / "obj_000019.npz"
    assert path.is_file() and (ds / "symcode" / "obj_000019.json").is_file()
    assert not (ds / "symcode" / "obj_000021.npz").exists()
    with np.load(path) as z:
        assert z["vertices"].dtype == np.float32 and z["faces"].dtype == np.int64
        assert z["codes"].dtype == np.uint32 and z["sym_class"].dtype == np.int8
        assert int(z["bits"]) == 8 and str(z["scheme"]) == "symcode" and int(z["obj_id"]) == 19
    t = load_code_table(path)
    assert t.summary["vertex_counts"]["discrete"] > 0.9 * len(t.vertices)
    assert t.codes.max() < 2**8
    np.testing.assert_array_equal(t.code_values, np.unique(t.codes))
    assert t.code_point_offsets[0] == 0 and t.code_point_offsets[-1] == len(t.vertices)
    # the correspondence set of a code: exactly the vertices carrying it, both halves of the
    # object for a 2-fold symmetric one
    c = int(t.code_values[len(t.code_values) // 2])
    pts = t.code_points(c)
    np.testing.assert_array_equal(np.sort(pts, axis=0), np.sort(t.vertices[t.codes == c], axis=0))
    np.testing.assert_allclose(t.code_main_points[len(t.code_values) // 2],
                               t.main_vertices[t.codes == c].mean(0), atol=1e-3)
    # obj 19 is symmetric under (x, y, z) -> (-x, y, -z): nearly every code holds points on
    # both sides of x = 0
    both_sides = [(p[:, 0] > 0).any() and (p[:, 0] < 0).any() for p in
                  (t.code_points(int(v)) for v in t.code_values)]
    assert np.mean(both_sides) >= 0.9
    assert t.code_points(2**8 + 5).shape == (0, 3)
    # zebrapose next to it, models folder chosen explicitly, another output folder
    out = encode_dataset(ds, models_dir_name="models", obj_ids=[21], bits=6, scheme="zebrapose",
                         out_dir=tmp_path / "z", verbose=False)
    z = load_code_table(out / "obj_000021.npz")
    assert z.scheme == "zebrapose" and z.bits == 6 and len(z.code_values) == 64


def test_code_table_round_trip_and_missing_field(tless_models_dir, tmp_path):
    t = _table(tless_models_dir, 27)
    save_code_table(tmp_path / "t.npz", t)
    u = load_code_table(tmp_path / "t.npz")
    for k in ("vertices", "faces", "codes", "sym_class", "main_vertices", "code_values",
              "code_point_offsets", "code_point_values", "code_main_points", "group_id", "group_kind",
              "group_transform_offsets", "group_transforms", "group_axis", "group_offset", "original_faces"):
        np.testing.assert_array_equal(getattr(u, k), getattr(t, k))
    model = _models(tless_models_dir)[27]
    v0, f0 = u.original_mesh()
    np.testing.assert_array_equal(v0, model.vertices)  # densification keeps the originals first
    np.testing.assert_array_equal(f0, model.faces)
    assert u.group_id.dtype == np.int16 and u.group_transforms.shape[1:] == (4, 4)
    assert (u.bits, u.obj_id, u.scheme) == (t.bits, t.obj_id, t.scheme)
    with np.load(tmp_path / "t.npz") as z:
        d = {k: z[k] for k in z.files if k != "code_values"}
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(ValueError, match="code_values"):
        load_code_table(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="not found"):
        load_code_table(tmp_path / "none.npz")


@pytest.fixture
def two_tables(tmp_path):
    """A code folder of the built-in objects 1 and 5 (4 bits), as `symnet encode` writes it."""
    from symnet.synth import write_builtin_models

    write_builtin_models(tmp_path / "ds" / "models", [1, 5])
    return encode_dataset(tmp_path / "ds", bits=4, out_dir=tmp_path / "codes", min_vertices=4000, verbose=False)


def test_code_table_under_another_objects_name_is_refused(two_tables):
    from symnet.labels import load_code_tables

    # was read as object 1's table: its labels and lookups used object 5's mesh and codes
    shutil.copy(two_tables / "obj_000005.npz", two_tables / "obj_000001.npz")
    message = r"obj_000001.npz: holds the code table of object 5, the file name says object 1"
    with pytest.raises(ValueError, match=message):
        load_code_table(two_tables / "obj_000001.npz")
    with pytest.raises(ValueError, match=message):
        load_code_tables(two_tables)


@pytest.mark.parametrize("name", ["obj_000001_backup.npz", "obj_old.npz", "obj_1.npz"])
def test_code_folder_with_a_stray_table_name_is_refused(two_tables, tmp_path, name):
    from symnet.labels import load_code_tables

    # obj_000001_backup.npz was read as object 1 (the last of the two names won); obj_old.npz was
    # "invalid literal for int() with base 10: 'old'" without a file name
    shutil.copy(two_tables / "obj_000005.npz", two_tables / name)
    message = rf"{name}: not a code table name \(expected obj_XXXXXX.npz"
    with pytest.raises(ValueError, match=message):
        load_code_tables(two_tables)
    with pytest.raises(ValueError, match=message):
        encode_dataset(tmp_path / "ds", bits=4, obj_ids=[5], out_dir=two_tables, min_vertices=4000, verbose=False)


def test_broken_code_folder_files_are_named(two_tables, tmp_path):
    from symnet.bop import BopFormatError

    # each was a bare JSONDecodeError / numpy message naming no file
    (two_tables / "obj_000001.json").write_text("{ broken")
    with pytest.raises(BopFormatError, match=r"obj_000001.json: not valid JSON \(line 1, column 3"):
        load_code_table(two_tables / "obj_000001.npz")
    (two_tables / "obj_000001.json").write_text("{}")
    (two_tables / "summary.json").write_text("{ broken")
    with pytest.raises(BopFormatError, match=r"summary.json: not valid JSON \(line 1"):
        encode_dataset(tmp_path / "ds", bits=4, obj_ids=[5], out_dir=two_tables, min_vertices=4000, verbose=False)
    (two_tables / "summary.json").unlink()
    (two_tables / "obj_000001.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"obj_000001.npz: not a readable npz code table"):
        encode_dataset(tmp_path / "ds", bits=4, obj_ids=[5], out_dir=two_tables, min_vertices=4000, verbose=False)


def test_encode_dataset_errors(tmp_path):
    with pytest.raises(ValueError, match="models_info.json"):
        encode_dataset(tmp_path)
    with pytest.raises(ValueError, match="from 1 to 20"):
        encode_dataset(tmp_path, bits=0)
    with pytest.raises(ValueError, match=r"obj_ids: give at least one object id"):
        encode_dataset(tmp_path, obj_ids=[], out_dir=tmp_path / "codes")
    assert not (tmp_path / "codes").exists()


# --------------------------------------------------------------------------------------
# Labels: rendered code maps at T and at a symmetric equivalent T.m


def _code_map(renderer, key, table, R, t, K, w, h):
    """Canonical-point code map (H, W) int64 (-1 = none) of the rendered surface points, the
    symmetry class (H, W) of each pixel's nearest vertex and the surface points (H, W, 3) mm."""
    out = renderer.render([(key, R, t)], K, width=w, height=h, modes=("xyz", "depth"))
    valid = out.depth_mm > 0
    code = np.full(valid.shape, -1, np.int64)
    cls = np.full(valid.shape, -1, np.int64)
    code[valid] = codes_of_points(table, out.xyz[valid])
    cls[valid] = table.sym_class[table.tree().query(out.xyz[valid])[1]]
    return code, cls, out.xyz


@pytest.mark.parametrize("obj_id, first_bits", [(5, 8), (27, 8), (1, 4), (14, 4)])
def test_rendered_code_maps_agree_at_symmetric_pose(tless_models_dir, obj_id, first_bits):
    pytest.importorskip("moderngl")
    from symnet.render import Renderer

    model = _models(tless_models_dir)[obj_id]
    sym = _table(tless_models_dir, obj_id)
    zeb = _table(tless_models_dir, obj_id, "zebrapose")
    w, h = 320, 240
    K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    renderer = Renderer(w, h)
    renderer.add_model(0, *sym.original_mesh())  # same surface as the densified mesh
    rng = np.random.default_rng(obj_id)
    t = np.array([0, 0, 3.5 * model.diameter])
    results = []
    for _ in range(2):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = rotation_about_axis([2 * np.arccos(abs(q[0]))], q[1:] if np.linalg.norm(q[1:]) > 0 else [0, 0, 1])[0]
        if model.symmetry_type == "continuous":
            S_R = rotation_about_axis([rng.uniform(0.5, 2 * np.pi - 0.5)], [0, 0, 1])[0]
            S_t = np.zeros(3)
        else:
            SR, St = model.sym_transforms()
            k = int(rng.integers(1, len(SR)))
            S_R, S_t = SR[k], St[k]
        R2, t2 = R @ S_R, R @ S_t + t
        agree = {}
        for name, table in (("symcode", sym), ("zebrapose", zeb)):
            a, sa, xa = _code_map(renderer, 0, table, R, t, K, w, h)
            b, sb, xb = _code_map(renderer, 0, table, R2, t2, K, w, h)
            both = (a >= 0) & (b >= 0)
            assert both.sum() > 2000
            same = hamming(a[both], b[both], BITS, first_bits) == 0
            agree[name] = float(np.mean(same))
            # where the mesh has the symmetry: the pixel's nearest vertex is in the symmetric
            # class at both poses, and the two renders see symmetric images of one surface
            # point (|S x_b - x_a| < 0.5% of the diameter; faceted CAD surfaces are not exactly
            # symmetric, and at grazing angles a facet shifts the seen point by millimetres)
            symm = (sa[both] != 0) & (sb[both] != 0)
            one_point = np.linalg.norm(xb[both] @ S_R.T + S_t - xa[both], axis=1) < 0.005 * model.diameter
            agree[name + "_sym"] = float(np.mean(same[symm & one_point]))
            agree[name + "_frac"] = float(np.mean(symm & one_point))
        results.append(agree)
        print(f"obj {obj_id}: pixels agreeing on the first {first_bits} bits at T.m vs T: "
              f"SymCode {agree['symcode']:.4f} (symmetric surface {agree['symcode_sym']:.4f}, "
              f"{agree['symcode_frac']:.2f} of the pixels), "
              f"ZebraPose {agree['zebrapose']:.4f} ({agree['zebrapose_sym']:.4f})")
    # Canonical-point codes (labels' default), measured: >= 0.997 on the symmetric surface for
    # objects 5, 27, 1, 14; over all pixels covered in both 0.93-1.00 (obj 1: 0.95-0.97, its
    # faceted surface sends 21-23% of the pixels to points > 0.3 mm from the symmetric image).
    # With the old per-vertex rule (largest barycentric weight) it was 0.94-0.99 on
    # symmetric-class pixels, 0.88-0.99 overall (triangulations not exactly symmetric).
    # ZebraPose (one-to-one) fails.
    for r in results:
        assert r["symcode_sym"] >= 0.98 and r["symcode"] >= 0.9 and r["symcode_frac"] > 0.5
        assert r["zebrapose"] <= 0.7
        assert r["symcode"] >= r["zebrapose"] + 0.25


@pytest.mark.parametrize("balanced", [True, False])
def test_a_shorter_code_is_the_prefix_of_a_longer_one(balanced):
    # cpu_small trains 4 bits: its tables must be the first 4 bits of any longer table
    x = np.random.default_rng(11).normal(size=(3000, 3)) * [3.0, 1.5, 0.5]
    for seed in (0, 5):
        long = hierarchical_codes(x, 9, balanced=balanced, seed=seed)
        for bits in (1, 4, 7):
            short = hierarchical_codes(x, bits, balanced=balanced, seed=seed)
            np.testing.assert_array_equal(short, long >> (9 - bits))


@pytest.mark.parametrize("obj_id", [1, 27])
def test_a_shorter_table_is_the_prefix_of_a_longer_one(tless_models_dir, obj_id):
    # the whole encode_object, not just the 2-means: a 4-bit table (cpu_small's) is the 16-bit one >> 12
    long = _table(tless_models_dir, obj_id)
    short = encode_object(_models(tless_models_dir)[obj_id], 4)
    np.testing.assert_array_equal(short.vertices, long.vertices)
    np.testing.assert_array_equal(short.codes, long.codes >> (BITS - 4))


def test_encode_command_uses_the_datasets_parts_file(tmp_path, capsys):
    """A synthetic dataset's parts.json (the built-in mixture object 4) is the default of
    ``symnet encode``, so its tables are the demo's; ``--no-parts`` encodes without it."""
    from symnet import bop
    from symnet.cli import main
    from symnet.synth import builtin_parts, write_builtin_models

    ds = tmp_path / "ds"
    write_builtin_models(ds / "models", [4])
    bop.save_json(ds / "parts.json", builtin_parts())
    assert main(["encode", str(ds), "--bits", "4", "--out", str(tmp_path / "auto")]) in (0, None)
    assert "parts.json" in capsys.readouterr().out
    assert main(["encode", str(ds), "--bits", "4", "--no-parts", "--out", str(tmp_path / "none")]) in (0, None)
    with_parts = load_code_table(tmp_path / "auto" / "obj_000004.npz")
    without = load_code_table(tmp_path / "none" / "obj_000004.npz")
    # the body is continuous with the parts file; models_info alone annotates no symmetry
    assert (with_parts.sym_class == TYPE_CODES["continuous"]).mean() > 0.5
    assert (without.sym_class == TYPE_CODES["continuous"]).sum() == 0
    # the parts file's half turn about x joins the turns about z: a body point and its flipped image
    # (x, -y, -z) share their code, so no bit asks for the top or bottom of the plain cylinder
    v = np.asarray(with_parts.vertices)
    body = (with_parts.sym_class == TYPE_CODES["continuous"]) & (v[:, 0] < 15.0)
    flipped = v[body] * np.array([1.0, -1.0, -1.0])
    same = code_of_points(with_parts, flipped) == np.asarray(with_parts.codes)[body]
    assert body.sum() > 1000 and same.mean() > 0.95
    top_bit = np.asarray(with_parts.codes)[body] >> 3
    assert 0.1 < top_bit.mean() < 0.9  # the bit still splits the body (by height from the middle)
    # the two options together are an error
    assert main(["encode", str(ds), "--bits", "4", "--parts", str(ds / "parts.json"), "--no-parts"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert dataset_parts_path(tmp_path) is None and dataset_parts_path(ds) == ds / "parts.json"


def test_an_encode_never_leaves_a_folder_of_mixed_code_lengths(tmp_path):
    """Encoding some objects again keeps the others' summaries; another --bits or --scheme beside
    tables that stay is refused, and a folder mixed anyway (a killed run) is refused on load."""
    import json
    import shutil

    from symnet.encoding import encode_dataset
    from symnet.labels import load_code_tables
    from symnet.synth import write_builtin_models

    write_builtin_models(tmp_path / "ds" / "models", [1, 5])
    out = tmp_path / "codes"
    encode_dataset(tmp_path / "ds", bits=4, out_dir=out, min_vertices=4000, verbose=False)
    encode_dataset(tmp_path / "ds", bits=4, obj_ids=[5], out_dir=out, min_vertices=4000, verbose=False)
    assert set(json.loads((out / "summary.json").read_text())) == {"1", "5"}
    with pytest.raises(ValueError, match=r"obj_000001.npz \(4 bits, symcode\).*\(8 bits, symcode\)"):
        encode_dataset(tmp_path / "ds", bits=8, obj_ids=[5], out_dir=out, min_vertices=4000, verbose=False)
    assert len(load_code_tables(out)) == 2  # nothing was written by the refused run
    encode_dataset(tmp_path / "ds", bits=8, obj_ids=[5], out_dir=tmp_path / "codes8", min_vertices=4000,
                   verbose=False)
    shutil.copy(tmp_path / "codes8" / "obj_000005.npz", out / "obj_000005.npz")
    with pytest.raises(ValueError, match="code tables disagree on the number of bits or the scheme"):
        load_code_tables(out)
