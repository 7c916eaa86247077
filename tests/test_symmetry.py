"""Per-vertex symmetry classification, parts files, main vertices and the ZebraPoseSAT mapping,
on the real T-LESS models (all 30 at the default densification)."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from symnet.bop import load_object_models
from symnet.geometry import rotation_about_axis
from symnet.symmetry import (
    SYM_CONTINUOUS,
    SYM_DISCRETE,
    SYM_NFOLD,
    SYM_NONE,
    TYPE_CODES,
    analyse_model,
    candidates_from_info,
    close_group,
    closest_symmetric_pose,
    closest_symmetric_pose_for_info,
    densify,
    load_parts,
    validate_parts,
)

ALL_IDS = list(range(1, 31))
SMALL = 2**13  # min vertex count for the tests that exercise parts files / bad input


@functools.cache
def _models(models_dir) -> dict:
    return load_object_models(models_dir)


@functools.cache
def _analysis(models_dir, obj_id: int, min_vertices: int | None = None):
    m = _models(models_dir)[obj_id]
    kw = {} if min_vertices is None else {"min_vertices": min_vertices}
    return analyse_model(m.vertices, m.faces, m.info, **kw)


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


# --------------------------------------------------------------------------------------
# Densification


def test_densify_reaches_count_keeps_original_vertices(tless_models_dir):
    m = _models(tless_models_dir)[19]
    v, f = densify(m.vertices, m.faces, 20000)
    assert 20000 <= len(v) <= 1.5 * 20000
    np.testing.assert_array_equal(v[: len(m.vertices)], m.vertices)
    # midpoints lie on the original surface: every new vertex is on an original edge/face,
    # so the surface area is unchanged
    def area(vv, ff):
        vv = vv.astype(np.float64)
        return 0.5 * np.linalg.norm(np.cross(vv[ff[:, 1]] - vv[ff[:, 0]], vv[ff[:, 2]] - vv[ff[:, 0]]), axis=1).sum()
    assert area(v, f) == pytest.approx(area(m.vertices, m.faces), rel=1e-4)
    assert f.min() >= 0 and f.max() < len(v)


def test_densify_no_faces_is_an_error():
    with pytest.raises(ValueError, match="no triangle faces"):
        densify(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64))


# --------------------------------------------------------------------------------------
# Classification of the 30 T-LESS objects


@pytest.mark.parametrize("obj_id", ALL_IDS)
def test_tless_classified_as_annotated(tless_models_dir, obj_id):
    r = _analysis(tless_models_dir, obj_id)
    m = _models(tless_models_dir)[obj_id]
    want = TYPE_CODES[m.symmetry_type]
    frac = np.bincount(r.sym_class, minlength=4) / len(r.sym_class)
    print(f"obj {obj_id}: annotated {m.symmetry_type}, {len(r.vertices)} vertices, fractions "
          f"none {frac[0]:.3f} cont {frac[1]:.3f} disc {frac[2]:.3f} nfold {frac[3]:.3f}")
    assert len(r.vertices) >= 2**16
    if want == SYM_NONE:
        assert frac[SYM_NONE] == 1.0
    else:
        # the annotated type holds the clear majority; the rest are the details that break
        # the symmetry (and only the annotated type or none occur)
        assert frac[want] >= 0.66
        assert frac[want] + frac[SYM_NONE] == pytest.approx(1.0)


def test_threshold_is_relative_to_diameter(tless_models_dir):
    # a tighter threshold keeps fewer vertices symmetric, a looser one more
    m = _models(tless_models_dir)[5]
    counts = [int((analyse_model(m.vertices, m.faces, m.info, min_vertices=SMALL, threshold=th)
                   .sym_class == SYM_DISCRETE).sum()) for th in (0.002, 0.01, 0.05)]
    assert counts[0] < counts[1] < counts[2]


# --------------------------------------------------------------------------------------
# Main vertices: one connected fundamental region


def _mesh_edges(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


@pytest.mark.parametrize("obj_id", [5, 8, 19, 23, 27, 28])
def test_main_vertices_form_one_connected_region(tless_models_dir, obj_id):
    """Main vertices of neighbouring orbits are neighbours: along a mesh edge (u, v) between
    discrete-class vertices the main vertices stay about as close as u and v, except on the
    thin boundary of the fundamental region. Picking an arbitrary orbit member instead (what
    the paper's |x|+|y|+|z| does for a rotation about a coordinate axis) scatters them."""
    r = _analysis(tless_models_dir, obj_id)
    edges = _mesh_edges(r.faces)
    both = (r.sym_class[edges[:, 0]] == SYM_DISCRETE) & (r.sym_class[edges[:, 1]] == SYM_DISCRETE)
    e = edges[both]
    v = r.vertices.astype(np.float64)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    gap = np.linalg.norm(r.main_vertices[e[:, 0]].astype(np.float64) - r.main_vertices[e[:, 1]], axis=1)
    far = gap > 3 * length + 1e-3 * r.diameter
    # contrast: main = a random member of the orbit (vertices sharing orbit_id)
    sel = np.flatnonzero(r.sym_class == SYM_DISCRETE)
    orbit = r.orbit_id[sel]
    rng = np.random.default_rng(0)
    order = np.lexsort((rng.random(len(sel)), orbit))
    first = np.ones(len(order), bool)
    first[1:] = orbit[order][1:] != orbit[order][:-1]
    pick = np.zeros(int(orbit.max()) + 1, dtype=np.int64)
    pick[orbit[order][first]] = sel[order][first]
    main_rand = v.copy()
    main_rand[sel] = v[pick[orbit]]
    gap_rand = np.linalg.norm(main_rand[e[:, 0]] - main_rand[e[:, 1]], axis=1)
    far_rand = gap_rand > 3 * length + 1e-3 * r.diameter
    print(f"obj {obj_id}: {len(e)} edges, far main-vertex jumps: signed-sum rule "
          f"{far.mean():.4f}, random member {far_rand.mean():.4f}")
    assert far.mean() <= 0.02
    assert far_rand.mean() >= 10 * max(far.mean(), 1e-3)


def test_main_vertex_is_orbit_member_in_half_space(tless_models_dir):
    # T-LESS obj 5: 180 deg about z. The main vertex of a symmetric vertex is itself or its
    # image, and lies on the side x + y >= 0 (the signed-sum fundamental region).
    r = _analysis(tless_models_dir, 5)
    sel = r.sym_class == SYM_DISCRETE
    mv = r.main_vertices[sel].astype(np.float64)
    assert np.mean(mv[:, 0] + mv[:, 1] >= -1e-3 * r.diameter) >= 0.999
    v = r.vertices[sel].astype(np.float64)
    image = v * [-1, -1, 1]
    d_self = np.linalg.norm(mv - v, axis=1)
    d_img = np.linalg.norm(mv - image, axis=1)
    assert np.mean(np.minimum(d_self, d_img) <= r.threshold * r.diameter) >= 0.999


def test_continuous_main_is_flattening(tless_models_dir):
    r = _analysis(tless_models_dir, 1)
    sel = r.sym_class == SYM_CONTINUOUS
    v = r.vertices[sel].astype(np.float64)
    mv = r.main_vertices[sel].astype(np.float64)
    np.testing.assert_allclose(mv[:, 0], np.hypot(v[:, 0], v[:, 1]), atol=1e-3)
    np.testing.assert_allclose(mv[:, 1], 0, atol=1e-3)
    np.testing.assert_allclose(mv[:, 2], v[:, 2], atol=1e-3)


def test_continuous_any_axis_and_offset(tless_models_dir):
    """Rotate and shift T-LESS obj 1 so its axis is (1, 2, 2)/3 through (10, -5, 3) mm; the
    classification and the flattened radius/height are those of the original."""
    m = _models(tless_models_dir)[1]
    a = np.array([1.0, 2.0, 2.0]) / 3
    z = np.array([0, 0, 1.0])
    k = np.cross(z, a)
    R = rotation_about_axis(np.arccos(z @ a), k)[0]
    o = np.array([10.0, -5.0, 3.0])
    v2 = m.vertices.astype(np.float64) @ R.T + o
    info = dict(m.info, symmetries_continuous=[{"axis": list(a), "offset": list(o)}])
    r2 = analyse_model(v2, m.faces, info, min_vertices=SMALL)
    r1 = analyse_model(m.vertices, m.faces, m.info, min_vertices=SMALL)
    assert np.mean(r1.sym_class == r2.sym_class) >= 0.98
    sel = r2.sym_class == SYM_CONTINUOUS
    p = r2.main_vertices[sel].astype(np.float64) - o
    h = p @ a
    rad = np.linalg.norm(p - h[:, None] * a, axis=1)
    q = r2.vertices[sel].astype(np.float64) - o
    hq = q @ a
    np.testing.assert_allclose(h, hq, atol=1e-3)
    np.testing.assert_allclose(rad, np.linalg.norm(q - hq[:, None] * a, axis=1), atol=1e-3)
    # all main vertices in one half-plane through the axis
    normal = np.cross(a, p[np.argmax(rad)])
    assert np.abs(p @ normal / np.linalg.norm(normal)).max() <= 1e-3


# --------------------------------------------------------------------------------------
# Parts files


def _write(tmp_path, obj):
    p = tmp_path / "parts.json"
    p.write_text(json.dumps(obj))
    return p


def test_parts_slab_assign_and_nfold(tless_models_dir, tmp_path):
    m = _models(tless_models_dir)[1]
    zmax = float(m.vertices[:, 2].max())
    parts = load_parts(_write(tmp_path, {"1": {
        "symmetries": {"nfold": [{"axis": [0, 0, 1], "offset": [0, 0, 0], "n": 4}]},
        "regions": [
            {"name": "top", "slab": {"axis": [0, 0, 2], "min": zmax - 5.0, "max": zmax + 1}, "assign": "none"},
            {"name": "band", "slab": {"axis": [0, 0, 1], "min": 0.0, "max": 5.0}, "allow": ["continuous"]},
        ]}}))
    r = analyse_model(m.vertices, m.faces, m.info, parts[1], min_vertices=SMALL)
    z = r.vertices[:, 2]
    assert np.all(r.sym_class[z >= zmax - 5.0] == SYM_NONE)
    band = (z >= 0) & (z < 5)
    assert np.all(np.isin(r.sym_class[band], [SYM_NONE, SYM_CONTINUOUS]))
    assert (r.sym_class[band] == SYM_CONTINUOUS).mean() > 0.5
    # elsewhere n-fold (priority over continuous) takes the rotationally symmetric vertices
    rest = ~band & (z < zmax - 5.0)
    frac_nfold = (r.sym_class[rest] == SYM_NFOLD).mean()
    frac_cont = (r.sym_class[rest] == SYM_CONTINUOUS).mean()
    print(f"outside the regions: n-fold {frac_nfold:.3f}, continuous {frac_cont:.3f}")
    assert frac_nfold > 0.5
    # continuous only where the 4-fold test narrowly failed (mean over 3 vs 11 rotations on a
    # coarse test mesh)
    assert frac_cont < frac_nfold / 4


def test_parts_box_and_vertex_regions(tless_models_dir, tmp_path):
    m = _models(tless_models_dir)[5]
    idx = list(range(0, 200))
    parts = validate_parts({"5": {"regions": [
        {"box": {"min": [-200, -200, -200], "max": [0, 200, 200]}, "assign": "none"},
        {"vertices": [i for i in idx if m.vertices[i, 0] > 1.0], "assign": "discrete"},
    ]}})
    r = analyse_model(m.vertices, m.faces, m.info, parts[5], min_vertices=SMALL)
    assert np.all(r.sym_class[r.vertices[:, 0] <= 0] == SYM_NONE)
    forced = [i for i in idx if m.vertices[i, 0] > 1.0]
    assert np.all(r.sym_class[forced] == SYM_DISCRETE)


@pytest.mark.parametrize("entry, message", [
    ({"regions": [], "colour": 1}, "unknown key 'colour'"),
    ({"regions": [{"slab": {"axis": [0, 0, 1], "min": 0, "max": 1}, "assign": "none", "size": 2}]},
     "unknown key 'size'"),
    ({"regions": [{"slab": {"axis": [0, 0, 0], "min": 0, "max": 1}, "assign": "none"}]}, "zero length"),
    ({"symmetries": {"nfold": [{"axis": [0, 0, 0], "n": 3}]}}, "zero length"),
    ({"regions": [{"slab": {"axis": [0, 0, 1], "min": 2, "max": 1}, "assign": "none"}]}, "empty region"),
    ({"regions": [{"vertices": [], "assign": "none"}]}, "empty region"),
    ({"regions": [{"box": {"min": [0, 0, 0], "max": [1, 1, 1]}}]}, "exactly one of 'assign' or 'allow'"),
    ({"regions": [{"box": {"min": [0, 0, 0], "max": [1, 1, 1]}, "assign": "spiral"}]}, "'assign' must be"),
    ({"symmetries": {"nfold": [{"axis": [0, 0, 1], "n": 1}]}}, "integer >= 2"),
])
def test_parts_bad_structure(entry, message):
    with pytest.raises(ValueError, match=message):
        validate_parts({"5": entry}, "parts.json")


def test_parts_overlap_and_empty_geometry(tless_models_dir):
    m = _models(tless_models_dir)[5]
    overlap = validate_parts({"5": {"regions": [
        {"name": "a", "slab": {"axis": [0, 0, 1], "min": -100, "max": 10}, "assign": "none"},
        {"name": "b", "slab": {"axis": [0, 0, 1], "min": 0, "max": 100}, "assign": "none"}]}})
    with pytest.raises(ValueError, match=r"region 1 \('b'\): overlaps region 0"):
        analyse_model(m.vertices, m.faces, m.info, overlap[5], min_vertices=SMALL)
    empty = validate_parts({"5": {"regions": [
        {"name": "far", "box": {"min": [500, 500, 500], "max": [600, 600, 600]}, "assign": "none"}]}})
    with pytest.raises(ValueError, match=r"region 0 \('far'\): empty region"):
        analyse_model(m.vertices, m.faces, m.info, empty[5], min_vertices=SMALL)
    nfold_missing = validate_parts({"5": {"regions": [
        {"box": {"min": [-500, -500, -500], "max": [600, 600, 600]}, "assign": "nfold"}]}})
    with pytest.raises(ValueError, match="no nfold symmetry"):
        analyse_model(m.vertices, m.faces, m.info, nfold_missing[5], min_vertices=SMALL)


def test_parts_file_not_json(tmp_path):
    p = tmp_path / "p.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_parts(p)


_KNOB = '{"regions": [{"name": "knob", "box": {"min": [19.5, -6.5, 7.5], "max": [40.5, 6.5, 24.5]}, "assign": "none"}]}'


@pytest.mark.parametrize("text, message", [
    # each was read: the first entry of object 4 was lost, the region's first name too, and the
    # string "40.5" and true were taken for numbers
    ('{"4": {"regions": []}, "4": ' + _KNOB + '}', r"p.json: key '4' given twice in one JSON object"),
    (_KNOB.replace('"name": "knob"', '"name": "knob", "name": "other"').join(['{"4": ', '}']),
     r"p.json: key 'name' given twice"),
    (_KNOB.replace("40.5", '"40.5"').join(['{"4": ', '}']),
     r"p.json: object 4: region 0 \('knob'\): box: max must be 3 numbers, got \['40.5', 6.5, 24.5\]"),
    ('{"4": {"symmetries": {"continuous": [{"axis": [0, 0, true], "offset": [0, 0, 0]}]}}}',
     r"p.json: object 4: symmetries.continuous\[0\]: axis must be 3 numbers"),
    ('{"4": {"symmetries": {"discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, "1"]]}}}',
     r"p.json: object 4: symmetries.discrete\[0\]: expected 16 finite numbers"),
])
def test_parts_file_repeated_keys_and_non_numbers_refused(tmp_path, text, message):
    p = tmp_path / "p.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_parts(p)


# --------------------------------------------------------------------------------------
# ZebraPoseSAT: closest symmetric pose


@pytest.mark.parametrize("obj_id", [5, 27, 1])
def test_closest_symmetric_pose_is_invariant(tless_models_dir, obj_id):
    """Mapping T and T.S (S any symmetry of the object, continuous angles included) gives the
    same pose, and that pose is an equivalent of T."""
    m = _models(tless_models_dir)[obj_id]
    rng = np.random.default_rng(obj_id)
    Rs = _random_rotations(rng, 20)
    Rc = _random_rotations(rng, 1)[0]
    SR, St = m.sym_transforms(0.3)
    for R in Rs:
        t = rng.normal(size=3) * 100 + [0, 0, 800]
        R0, t0 = closest_symmetric_pose_for_info(R, t, m.info, Rc)
        for k in rng.choice(len(SR), size=4):
            if m.symmetry_type == "continuous":
                # an arbitrary angle, not one of the discretised ones
                S_R = rotation_about_axis(rng.uniform(0, 2 * np.pi), [0, 0, 1])[0]
                S_t = np.zeros(3)
            else:
                S_R, S_t = SR[k], St[k]
            R1, t1 = closest_symmetric_pose_for_info(R @ S_R, R @ S_t + t, m.info, Rc)
            np.testing.assert_allclose(R1, R0, atol=1e-6)
            np.testing.assert_allclose(t1, t0, atol=1e-4)
        # an equivalent of T: R^T R0 is a symmetry rotation
        D = R.T @ R0
        if m.symmetry_type == "continuous":
            np.testing.assert_allclose(D @ [0, 0, 1], [0, 0, 1], atol=1e-6)
        else:
            assert np.min(np.linalg.norm(SR - D, axis=(1, 2))) < 1e-6


def test_closest_symmetric_pose_continuous_beats_discretised_set(tless_models_dir):
    m = _models(tless_models_dir)[1]
    rng = np.random.default_rng(3)
    SR, St = m.sym_transforms(0.05)
    for R in _random_rotations(rng, 20):
        Ra, _ = closest_symmetric_pose_for_info(R, np.zeros(3), m.info)
        Rd, _ = closest_symmetric_pose(R, np.zeros(3), SR, St)
        assert np.linalg.norm(Ra - np.eye(3)) <= np.linalg.norm(Rd - np.eye(3)) + 1e-9


def test_closest_symmetric_pose_continuous_and_discrete():
    """A cylinder that may also be flipped (continuous about z plus 180 deg about x)."""
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 5.0]}],
            "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10.0, 0, 0, 0, 1]]}
    rng = np.random.default_rng(0)
    flip_R = np.diag([1.0, -1, -1])
    flip_t = np.array([0, 0, 10.0])
    for R in _random_rotations(rng, 20):
        t = np.array([0, 0, 500.0])
        R0, t0 = closest_symmetric_pose_for_info(R, t, info)
        rot = rotation_about_axis(rng.uniform(0, 2 * np.pi), [0, 0, 1])[0]
        off = np.array([0, 0, 5.0])
        S_R = rot @ flip_R
        S_t = rot @ flip_t + off - rot @ off
        R1, t1 = closest_symmetric_pose_for_info(R @ S_R, R @ S_t + t, info)
        np.testing.assert_allclose(R1, R0, atol=1e-6)
        np.testing.assert_allclose(t1, t0, atol=1e-4)


def test_parts_continuous_and_discrete_extras_are_one_product_candidate():
    """A parts file's continuous axis with a discrete flip is what a BOP annotation with both is:
    one continuous candidate whose group holds the identity and the flip (every turn composed with
    each), tested first; either alone stays its own candidate."""
    flip_x = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]
    axis = {"axis": [0, 0, 1], "offset": [0, 0, 0]}
    both = candidates_from_info({}, {"continuous": [axis], "discrete": [flip_x]}, continuous_steps=36)
    assert len(both) == 1 and both[0].kind == SYM_CONTINUOUS and len(both[0].group_R) == 2
    assert len(both[0].R) == 2 * 36 - 1  # every turn after each group element, identity excluded
    np.testing.assert_allclose(both[0].group_R[1], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    same_as_bop = candidates_from_info({"symmetries_continuous": [axis], "symmetries_discrete": [flip_x]},
                                       continuous_steps=36)
    np.testing.assert_allclose(both[0].R, same_as_bop[0].R, atol=1e-12)
    apart = candidates_from_info({}, {"continuous": [axis]}, continuous_steps=36) + \
        candidates_from_info({}, {"discrete": [flip_x]})
    assert [c.kind for c in apart] == [SYM_CONTINUOUS, SYM_DISCRETE] and len(apart[0].group_R) == 1


def test_close_group_generates_the_finite_group_and_refuses_an_infinite_one():
    rz = np.eye(4)
    rz[:3, :3] = rotation_about_axis(np.pi, [0, 0, 1])[0]
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[2, 3] = -8.0  # a half turn about the x axis through z = -4
    group = close_group([rz, flip])
    assert len(group) == 3  # D2 without the identity
    members = {tuple(np.round(m, 6).reshape(-1)) for m in group + [np.eye(4)]}
    for a in group:
        for b in group:  # closed under products
            assert tuple(np.round(a @ b, 6).reshape(-1)) in members
    six = np.eye(4)
    six[:3, :3] = rotation_about_axis(np.pi / 3, [0, 0, 1])[0]
    assert len(close_group([six])) == 5
    odd = np.eye(4)
    odd[:3, :3] = rotation_about_axis(1.0, [0, 0, 1])[0]  # one radian: no finite group
    with pytest.raises(ValueError, match="not a finite group"):
        close_group([odd])


def test_parts_discrete_extras_extend_the_annotated_group_where_the_part_allows():
    """The built-in box with a boss (obj 2, annotated with the half turn about z) and a parts
    entry giving its body the half turn about x through the body's centre: body vertices take
    the four-element group the two generate, so a body point and its flipped image share their
    main vertex; the boss, which the flip maps off the surface, keeps the annotated half turn."""
    from symnet.synth import builtin_objects

    v, f, sym = builtin_objects()[2]
    info = {"diameter": float(np.linalg.norm(v.max(0) - v.min(0))), **sym}
    flip = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, -8.0, 0, 0, 0, 1]
    cands = candidates_from_info(info, {"discrete": [flip]})
    assert [c.source for c in cands] == ["annotation+parts", "parts", "annotation"]
    assert len(cands[0].group_R) == 4
    r = analyse_model(v, f, info, {"symmetries": {"discrete": [flip]}}, min_vertices=SMALL)
    p = r.vertices.astype(np.float64)
    # the bottom under the boss's footprint has no flipped partner (the flip maps it under the boss)
    under_boss = (p[:, 2] < -21.0) & (np.abs(p[:, 0]) < 17.0) & (np.abs(p[:, 1]) < 9.0)
    body = (p[:, 2] < 13.0) & ~under_boss
    boss = p[:, 2] > 17.0
    assert (r.candidate[body] == 0).all()
    assert (r.candidate[boss] == 2).all()
    # a body point and its flip (x, -y, -8 - z) share their main vertex
    flipped = np.stack([p[:, 0], -p[:, 1], -8.0 - p[:, 2]], 1)
    d, j = cKDTree(p).query(flipped[body])
    near = d < 1e-3
    assert near.mean() > 0.5
    np.testing.assert_allclose(r.main_vertices[np.flatnonzero(body)[near]], r.main_vertices[j[near]], atol=1e-3)
    # without the parts entry the same pairs are told apart (the annotation alone has no flip)
    r0 = analyse_model(v, f, info, min_vertices=SMALL)
    assert (np.abs(r0.main_vertices[np.flatnonzero(body)[near]] - r0.main_vertices[j[near]]).max(1) > 1e-3).mean() > 0.4


@pytest.mark.parametrize("symmetries, message", [
    ({"discrete": [["a"] + [0] * 15]}, r"discrete\[0\]: expected 16 finite numbers"),
    ({"discrete": [[[1, 0, 0, 0], [0, 1, 0]]]}, r"discrete\[0\]: expected 16 finite numbers"),
    ({"discrete": [[1, 0, 0, float("nan"), 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}, r"discrete\[0\]: expected 16 finite"),
    ({"discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]]}, r"discrete\[0\]: the last row must be 0 0 0 1"),
    ({"continuous": {"axis": [0, 0, 1]}}, "symmetries.continuous must be a list, got dict"),
])
def test_parts_file_symmetries_that_are_not_transforms_are_refused(symmetries, message):
    from symnet.symmetry import validate_parts

    with pytest.raises(ValueError, match=r"P.json: object 2: (symmetries\.)?" + message):
        validate_parts({"2": {"symmetries": symmetries}}, "P.json")
