"""FlexiCubes: generated tables, analytic shapes, watertightness, gradients vs differences."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from o2g_warp import warp_util
from o2g_warp.errors import InputError
from o2g_warp.geometry import fc_tables
from o2g_warp.geometry.flexicubes import FlexiCubes, open_edge_count
from o2g_warp.geometry.zsdf import ZSDF, corner_coords

warp_util.init()
T = fc_tables.build_tables()


def _partition(c: int) -> set[frozenset[int]]:
    groups: dict[int, set[int]] = {}
    for e in range(12):
        p = int(T.edge_patch[c, e])
        if p >= 0:
            groups.setdefault(p, set()).add(e)
    return {frozenset(g) for g in groups.values()}


def _edge_of(a: int, b: int) -> int:
    for e, (x, y) in enumerate(fc_tables.EDGE_CORNERS):
        if {int(x), int(y)} == {a, b}:
            return e
    raise AssertionError((a, b))


# ---------------------------------------------------------------- tables

def test_edge_and_corner_numbering() -> None:
    for e, (a, b) in enumerate(fc_tables.EDGE_CORNERS):
        d = fc_tables.CORNERS[b] - fc_tables.CORNERS[a]
        assert d.tolist() == [int(i == e // 4) for i in range(3)]
    assert len({tuple(sorted(x)) for x in fc_tables.EDGE_CORNERS.tolist()}) == 12


def test_tables_basic_counts() -> None:
    assert T.num_patches[0] == 0 and T.num_patches[255] == 0
    for l in range(8):
        for c in (1 << l, 255 ^ (1 << l)):
            assert T.num_patches[c] == 1
            assert np.count_nonzero(T.edge_patch[c] >= 0) == 3
    assert T.num_patches.max() == 4
    # every crossing edge has a patch, every non-crossing edge has none
    for c in range(256):
        inside = [(c >> l) & 1 for l in range(8)]
        cross = np.array([inside[a] != inside[b] for a, b in fc_tables.EDGE_CORNERS])
        assert np.array_equal(T.edge_patch[c] >= 0, cross)
        assert set(T.edge_patch[c][cross].tolist()) == set(range(T.num_patches[c]))


def test_each_patch_is_one_closed_contour() -> None:
    """Face links give every crossing edge degree 2, and a patch is one cycle of links."""
    for c in range(256):
        links = fc_tables.face_links(c)
        deg: dict[int, int] = {}
        for a, b, _ in links:
            deg[a] = deg.get(a, 0) + 1
            deg[b] = deg.get(b, 0) + 1
            assert T.edge_patch[c, a] == T.edge_patch[c, b]
        assert all(d == 2 for d in deg.values())
        for grp in _partition(c):
            n_links = sum(1 for a, _, _ in links if a in grp)
            assert n_links == len(grp)  # a cycle has as many links as nodes


def test_tables_are_rotation_invariant() -> None:
    rots = fc_tables.rotations()
    assert len(rots) == 24 and len({tuple(r) for r in rots}) == 24
    for perm in rots:
        emap = [_edge_of(int(perm[a]), int(perm[b])) for a, b in fc_tables.EDGE_CORNERS]
        for c in range(256):
            rc = sum(((c >> l) & 1) << int(perm[l]) for l in range(8))
            want = {frozenset(emap[e] for e in g) for g in _partition(c)}
            assert _partition(rc) == want, (c, perm)


def test_complement_agrees_without_ambiguous_faces() -> None:
    n_amb = 0
    for c in range(256):
        ambiguous = any(
            sum(T.edge_patch[c, e] >= 0 for e in edges) == 4 for _, edges in fc_tables.FACES)
        if ambiguous:
            n_amb += 1
            continue
        assert _partition(c) == _partition(255 ^ c)
    assert n_amb > 0


def _z_monotone(c: int) -> bool:
    """Top corner inside implies bottom corner inside, for each of the 4 columns."""
    return all(not ((c >> (4 * dx + 2 * dy + 1)) & 1) or ((c >> (4 * dx + 2 * dy)) & 1)
               for dx in (0, 1) for dy in (0, 1))


def _double_faces(c: int) -> set[int]:
    """Faces whose two contour segments (ambiguous face) lie in one patch."""
    out = set()
    for a, _, f in fc_tables.face_links(c):
        same = [x for x, _, g in fc_tables.face_links(c)
                if g == f and T.edge_patch[c, x] == T.edge_patch[c, a]]
        if len(same) > 1:
            out.add(f)
    return out


def test_z_monotone_configurations_keep_dual_edges_manifold() -> None:
    """A patch meeting an ambiguous face twice puts 4 faces on one dual edge only when the
    cube across that face does the same. For z-monotone fields it happens only on a cube's
    top face (z+, face 5), while on a bottom face (z-, face 4) the segments always stay in
    different patches: each dual edge keeps exactly two faces."""
    assert int(T.double_face.sum()) > 0  # the generic tables do have such cases
    mono = [c for c in range(256) if _z_monotone(c)]
    assert len(mono) == 81  # 3 states (both in, bottom in, none) per column
    seen_top = 0
    for c in range(256):
        df = _double_faces(c)
        assert bool(df) == bool(T.double_face[c])
        if c in mono:
            assert df <= {5}, (c, df)
            seen_top += bool(df)
    assert seen_top > 0


# ---------------------------------------------------------------- shapes

def _extract(sdf: np.ndarray, res: int, training: bool = True, **w):
    fc = FlexiCubes(res)
    return fc.extract(wp.array(sdf.astype(np.float32), dtype=float), training=training, **w)


def _trimesh(m) -> trimesh.Trimesh:
    v, f = m.to_numpy()
    return trimesh.Trimesh(v, f, process=False)


@pytest.mark.parametrize("training", [True, False])
def test_sphere_area_volume_within_one_percent(training: bool) -> None:
    res, r = 64, 0.6
    p = corner_coords(res)
    sdf = np.linalg.norm(p - np.array([0.031, -0.017, 0.011]), axis=1) - r
    m = _extract(sdf, res, training)
    tm = _trimesh(m)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0  # outward orientation
    assert abs(tm.volume / (4 / 3 * np.pi * r ** 3) - 1) < 0.01
    assert abs(tm.area / (4 * np.pi * r ** 2) - 1) < 0.01
    assert m.open_edges == 0
    assert m.num_triangles == (4 if training else 2) * len(m.quads.numpy())
    # Euler characteristic of a sphere
    assert len(tm.vertices) - len(tm.edges_unique) + len(tm.faces) == 2


BOX_LO = np.array([-0.53, -0.41, -0.37])
BOX_HI = np.array([0.47, 0.36, 0.51])


def _box_sdf(p: np.ndarray) -> np.ndarray:
    q = np.maximum(BOX_LO - p, p - BOX_HI)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def _box_feature_target(v: np.ndarray, vert_cube: np.ndarray, res: int) -> tuple:
    """Sharp target of each dual vertex: snapped onto every box plane crossing its cube
    (face cubes: onto the face, edge cubes: onto the edge line, corner cubes: the corner)."""
    h = 2.0 / res
    cidx = np.stack([vert_cube // (res * res), (vert_cube // res) % res, vert_cube % res], 1)
    cmin = -1.0 + h * cidx
    t = v.copy()
    n_planes = np.zeros(len(v), int)
    for a in range(3):
        for plane in (BOX_LO[a], BOX_HI[a]):
            s = (cmin[:, a] < plane) & (plane < cmin[:, a] + h)
            t[s, a] = plane
            n_planes += s
    return t, n_planes


def test_box_keeps_sharp_edges() -> None:
    """Neutral weights: faces exact, rounding confined to the cubes on the box's edges;
    optimising the FlexiCubes weights (alpha, beta) pulls the edge vertices onto the edges."""
    res = 16
    h = 2.0 / res
    fc = FlexiCubes(res)
    sw = wp.array(_box_sdf(corner_coords(res)).astype(np.float32), dtype=float)
    m0 = fc.extract(sw, training=False)
    tm = _trimesh(m0)
    assert tm.is_watertight and tm.volume > 0
    v0 = tm.vertices
    np.testing.assert_allclose(v0.min(axis=0), BOX_LO, atol=1e-5)
    np.testing.assert_allclose(v0.max(axis=0), BOX_HI, atol=1e-5)
    vc = np.empty(m0.num_dual, np.int64)
    vc[m0.extra["pair_vert"].numpy()] = m0.extra["pair_cube"].numpy()
    tgt, n_planes = _box_feature_target(v0, vc, res)
    d0 = np.abs(_box_sdf(v0))
    # flat faces: on the plane (except next to an edge, where the SDF outside is curved)
    assert np.mean(d0[n_planes == 1] < 1e-4 * h) > 0.6
    assert d0.max() < 0.55 * h  # the chamfer stays within about half a cube
    err0 = np.linalg.norm(v0 - tgt, axis=1)

    n = res ** 3
    params = {"beta": np.zeros((n, 12), np.float32), "alpha": np.zeros((n, 8), np.float32)}
    mom = {k: np.zeros_like(x) for k, x in params.items()}
    sq = {k: np.zeros_like(x) for k, x in params.items()}
    for it in range(60):
        arr = {k: wp.array(x, dtype=float, requires_grad=True) for k, x in params.items()}
        tape = wp.Tape()
        with tape:
            m = fc.extract(sw, beta=arr["beta"], alpha=arr["alpha"], training=False)
        v = m.vertices.numpy().astype(np.float64)
        d = v - _box_feature_target(v, vc, res)[0]
        tape.backward(grads={m.vertices: wp.array((2 * d / len(v)).astype(np.float32),
                                                  dtype=wp.vec3)})
        for k in params:
            g = arr[k].grad.numpy()
            mom[k] = 0.9 * mom[k] + 0.1 * g
            sq[k] = 0.999 * sq[k] + 0.001 * g * g
            params[k] -= 0.05 * (mom[k] / (1 - 0.9 ** (it + 1))) / (
                np.sqrt(sq[k] / (1 - 0.999 ** (it + 1))) + 1e-8)
    v1 = m.vertices.numpy().astype(np.float64)
    err1 = np.linalg.norm(v1 - _box_feature_target(v1, vc, res)[0], axis=1)
    edge = n_planes >= 2
    assert err1[edge].mean() < 0.6 * err0[edge].mean()
    assert _trimesh(m).is_watertight


def test_zsdf_mesh_watertight_only_with_closed_boundary() -> None:
    g, res = 32, 32
    hgt = np.full((g, g), -0.5, np.float32)
    hgt[5:14, 8:20] = 0.4
    hgt[18:28, 3:12] = 0.1
    z = ZSDF(grid_res=g, k=80.0)
    hw = wp.array(hgt, dtype=float)
    s_open = z.evaluate_grid(hw, res)
    assert open_edge_count(s_open.numpy(), res) > 0
    m_open = FlexiCubes(res).extract(s_open)
    assert m_open.open_edges > 0 and not _trimesh(m_open).is_watertight
    for training in (True, False):
        m = FlexiCubes(res).extract(z.evaluate_grid(hw, res, close_boundary=True),
                                    training=training)
        tm = _trimesh(m)
        assert m.open_edges == 0
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0


def test_open_edge_count_matches_brute_force() -> None:
    res = 6
    rng = np.random.default_rng(3)
    s = rng.normal(size=(res + 1) ** 3)
    inside = s.reshape((res + 1,) * 3) < 0
    n = 0
    for axis in range(3):
        d = np.diff(inside, axis=axis)
        idx = np.indices(d.shape)
        others = [a for a in range(3) if a != axis]
        on_face = np.zeros(d.shape, bool)
        for o in others:
            on_face |= (idx[o] == 0) | (idx[o] == res)
        n += int(np.count_nonzero(d & on_face))
    assert open_edge_count(s, res) == n


def test_gamma_picks_the_diagonal() -> None:
    res = 8
    sdf = np.linalg.norm(corner_coords(res), axis=1) - 0.5
    fc = FlexiCubes(res)
    sw = wp.array(sdf.astype(np.float32), dtype=float)
    base = fc.extract(sw, training=False)
    quads = base.quads.numpy()
    qcubes = base.extra["quad_cubes"].numpy()
    gamma = np.zeros(res ** 3, np.float32)
    q0 = qcubes[0]
    gamma[q0[1]] = gamma[q0[3]] = 6.0  # favour the 1-3 diagonal of quad 0
    m = fc.extract(sw, gamma=wp.array(gamma, dtype=float), training=False)
    t = m.triangles.numpy().reshape(-1, 3)
    v = quads[0]
    assert {tuple(t[0]), tuple(t[1])} == {(v[0], v[1], v[3]), (v[1], v[2], v[3])}
    tb = base.triangles.numpy().reshape(-1, 3)
    assert {tuple(tb[0]), tuple(tb[1])} == {(v[0], v[1], v[2]), (v[0], v[2], v[3])}


def test_bad_shapes_raise() -> None:
    fc = FlexiCubes(4)
    with pytest.raises(InputError, match="sdf"):
        fc.extract(wp.zeros(10, dtype=float))
    with pytest.raises(InputError, match="beta"):
        fc.extract(wp.zeros(125, dtype=float), beta=wp.zeros((64, 8), dtype=float))


def test_nan_sdf_raises() -> None:
    s = np.ones(125, np.float32)
    s[7] = np.nan
    s[90] = -np.inf
    with pytest.raises(InputError, match="sdf has 2 NaN or infinite values"):
        FlexiCubes(4).extract(wp.array(s, dtype=float))


@pytest.mark.parametrize("stray", [False, True])
def test_quad_cube_marks_match_numpy(stray: bool) -> None:
    """``mark_quad_cubes`` + ``gather_marks`` against NumPy: the distinct quad cubes, which
    active cubes they are, and the scratch left zero; with ``stray`` one quad cube is not
    active (the counts disagree and the caller falls back)."""
    from o2g_warp.kernels import flexicubes as kf

    warp_util.init()
    rng = np.random.default_rng(3)
    n = 6**3
    active = np.sort(rng.choice(n, 60, replace=False)).astype(np.int32)
    qc = rng.choice(active, (40, 4)).astype(np.int32)
    qc[rng.random((40, 4)) < 0.2] = -1
    if stray:
        qc[5, 2] = int(np.setdiff1d(np.arange(n), active)[0])
    mark = wp.zeros(n, dtype=wp.int32)
    counts = wp.zeros(2, dtype=wp.int32)
    marked = wp.empty(len(active), dtype=wp.int32)
    wp.launch(kf.mark_quad_cubes, dim=len(qc), inputs=[wp.array(qc, dtype=wp.vec4i)],
              outputs=[mark, counts])
    wp.launch(kf.gather_marks, dim=len(active), inputs=[wp.array(active)],
              outputs=[mark, marked, counts])
    ref = np.unique(qc[qc >= 0])
    n_marked, n_in = counts.numpy()
    assert n_marked == len(ref)
    np.testing.assert_array_equal(marked.numpy(), np.isin(active, ref).astype(np.int32))
    assert n_in == int(np.isin(active, ref).sum())
    assert (n_marked == n_in) is not stray
    left = mark.numpy()
    assert left.sum() == (1 if stray else 0)


def test_empty_field_gives_empty_mesh() -> None:
    m = FlexiCubes(4).extract(wp.array(np.ones(125, np.float32), dtype=float))
    assert m.num_vertices == 0 and m.num_triangles == 0
    assert m.to_numpy()[1].shape == (0, 3)


# ---------------------------------------------------------------- gradients

RES = 6


def _grad_setup(seed: int = 0):
    p = corner_coords(RES)
    sdf = (np.linalg.norm(p * np.array([1.0, 1.2, 0.9]), axis=1) - 0.62).astype(np.float32)
    rng = np.random.default_rng(seed)
    n = RES ** 3
    beta = rng.normal(0, 0.5, (n, 12)).astype(np.float32)
    alpha = rng.normal(0, 0.5, (n, 8)).astype(np.float32)
    gamma = rng.normal(0, 0.5, n).astype(np.float32)
    return sdf, beta, alpha, gamma


def _loss_parts(sdf, beta, alpha, gamma, training: bool = True):
    fc = FlexiCubes(RES)
    m = fc.extract(wp.array(sdf, dtype=float), wp.array(beta, dtype=float),
                   wp.array(alpha, dtype=float), wp.array(gamma, dtype=float), training)
    return m.vertices.numpy().astype(np.float64), float(m.reg.numpy()[0])


@pytest.mark.parametrize("target", ["vertices", "reg"])
def test_gradients_match_finite_differences(target: str) -> None:
    sdf, beta, alpha, gamma = _grad_setup()
    fc = FlexiCubes(RES)
    arrs = {
        "sdf": wp.array(sdf, dtype=float, requires_grad=True),
        "beta": wp.array(beta, dtype=float, requires_grad=True),
        "alpha": wp.array(alpha, dtype=float, requires_grad=True),
        "gamma": wp.array(gamma, dtype=float, requires_grad=True),
    }
    tape = wp.Tape()
    with tape:
        m = fc.extract(arrs["sdf"], arrs["beta"], arrs["alpha"], arrs["gamma"], True)
    nv = m.num_vertices
    c = np.random.default_rng(9).normal(size=(nv, 3))
    if target == "vertices":
        grads = {m.vertices: wp.array(c.astype(np.float32), dtype=wp.vec3)}
    else:
        grads = {m.reg: wp.array([1.0], dtype=float)}
    tape.backward(grads=grads)

    def loss(s, b, a, g) -> float:
        v, r = _loss_parts(s, b, a, g)
        assert len(v) == nv
        return float((c * v).sum()) if target == "vertices" else r

    rng = np.random.default_rng(4)
    base = {"sdf": sdf, "beta": beta, "alpha": alpha, "gamma": gamma}
    checked = 0
    for name in ("sdf", "beta", "alpha", "gamma"):
        if target == "reg" and name == "gamma":
            continue  # L_dev does not depend on gamma
        g_an = arrs[name].grad.numpy()
        gmax = float(np.abs(g_an).max())
        flat = np.flatnonzero(np.abs(g_an.reshape(-1)) > 0.05 * gmax)
        if name == "sdf":
            flat = flat[np.abs(sdf.reshape(-1)[flat]) > 0.02]
        assert len(flat) > 0, name
        for i in rng.choice(flat, size=min(6, len(flat)), replace=False):
            step = 2e-3 if name == "sdf" else 1e-2
            if target == "reg":
                step *= 2.0  # reg is a mean over ~10^3 terms: larger steps beat float32 noise
            vals = []
            for sign in (1, -1):
                arr = base[name].copy().reshape(-1)
                arr[i] += sign * step
                kw = dict(base)
                kw[name] = arr.reshape(base[name].shape)
                vals.append(loss(kw["sdf"], kw["beta"], kw["alpha"], kw["gamma"]))
            fd = (vals[0] - vals[1]) / (2 * step)
            an = float(g_an.reshape(-1)[i])
            assert abs(an - fd) <= 3e-2 * abs(fd) + 2e-3 * gmax, (name, i, an, fd)
            checked += 1
    assert checked >= 18


@pytest.mark.parametrize("training", [True, False])
def test_matches_dense_torch_twin_including_gradients(training: bool) -> None:
    import torch

    from o2g_warp.reference.flexicubes import flexicubes_torch

    sdf, beta, alpha, gamma = _grad_setup(seed=3)
    fc = FlexiCubes(RES)
    arrs = [wp.array(x, dtype=float, requires_grad=True) for x in (sdf, beta, alpha, gamma)]
    tape = wp.Tape()
    with tape:
        m = fc.extract(*arrs, training=training)
    v, f = m.to_numpy()
    ts = [torch.tensor(x, dtype=torch.float64, requires_grad=True)
          for x in (sdf, beta, alpha, gamma)]
    tv, tf, treg = flexicubes_torch(ts[0], RES, *ts[1:], training=training)
    np.testing.assert_array_equal(f, tf.numpy())
    np.testing.assert_allclose(v, tv.detach().numpy(), atol=1e-5)
    assert float(m.reg.numpy()[0]) == pytest.approx(treg.item(), rel=1e-4)
    c = np.random.default_rng(2).normal(size=v.shape)
    tape.backward(grads={m.vertices: wp.array(c.astype(np.float32), dtype=wp.vec3),
                         m.reg: wp.array([3.0], dtype=float)})
    ((tv * torch.from_numpy(c)).sum() + 3.0 * treg).backward()
    for a, t in zip(arrs, ts, strict=True):
        ref = np.zeros(t.shape) if t.grad is None else t.grad.numpy()
        np.testing.assert_allclose(a.grad.numpy(), ref, atol=2e-4 * max(np.abs(ref).max(), 1))


def test_explicit_tapes_in_two_threads_match_single_thread() -> None:
    """Warp has one active tape per process; threads pass their own ``tape=`` instead."""
    import threading

    g, res = 16, 16
    hgt = np.full((g, g), -0.5, np.float32)
    hgt[3:9, 4:12] = 0.3
    zs = ZSDF(grid_res=g, k=40.0)

    def grad_of(shift: int, out: dict, key: object, explicit: bool) -> None:
        hw = wp.array(np.roll(hgt, shift, axis=0), dtype=float, requires_grad=True)
        fc = FlexiCubes(res)
        tape = wp.Tape()
        if explicit:
            s = zs.evaluate_grid(hw, res, close_boundary=True, tape=tape)
            m = fc.extract(s, tape=tape)
        else:
            with tape:
                s = zs.evaluate_grid(hw, res, close_boundary=True)
                m = fc.extract(s)
        gv = np.tile([0.0, 0.0, 1.0], (m.num_vertices, 1)).astype(np.float32)
        tape.backward(grads={m.vertices: wp.array(gv, dtype=wp.vec3)})
        out[key] = hw.grad.numpy().copy()

    ref: dict = {}
    for shift in (0, 5):
        grad_of(shift, ref, shift, explicit=False)
    got: dict = {}
    ths = [threading.Thread(target=grad_of, args=(sh, got, sh, True)) for sh in (0, 5)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    for shift in (0, 5):
        assert np.abs(ref[shift]).max() > 0
        np.testing.assert_allclose(got[shift], ref[shift], rtol=1e-6, atol=1e-7)


def test_zsdf_buildings_roofs_and_footprints() -> None:
    """Z-SDF + FlexiCubes reproduce roof heights (to a fraction of a cube) and footprints."""
    g, res = 64, 64
    cube = 2.0 / res
    hgt = np.full((g, g), -0.55, np.float32)
    hgt[10:30, 12:40] = 0.31
    hgt[38:56, 20:34] = -0.07
    z = ZSDF(grid_res=g, k=80.0)
    m = FlexiCubes(res).extract(z.evaluate_grid(wp.array(hgt, dtype=float), res,
                                                close_boundary=True), training=False)
    tm = _trimesh(m)
    assert tm.is_watertight and tm.volume > 0
    v = tm.vertices
    cell = 2.0 / g
    for (a0, a1, b0, b1), top in (((10, 30, 12, 40), 0.31), ((38, 56, 20, 34), -0.07)):
        x0, x1 = -1 + a0 * cell, -1 + a1 * cell
        y0, y1 = -1 + b0 * cell, -1 + b1 * cell
        inner = ((v[:, 0] > x0 + 2 * cube) & (v[:, 0] < x1 - 2 * cube)
                 & (v[:, 1] > y0 + 2 * cube) & (v[:, 1] < y1 - 2 * cube) & (v[:, 2] > -0.9))
        assert inner.sum() > 20
        assert np.abs(v[inner, 2] - top).max() < 0.25 * cube
        # facade vertices (between ground and roof) lie within one cube of the footprint
        mid = (v[:, 2] > -0.45) & (v[:, 2] < top - 0.1)
        near = ((v[:, 0] > x0 - cube) & (v[:, 0] < x1 + cube)
                & (v[:, 1] > y0 - cube) & (v[:, 1] < y1 + cube))
        inside_fp = ((v[:, 0] > x0 + cube) & (v[:, 0] < x1 - cube)
                     & (v[:, 1] > y0 + cube) & (v[:, 1] < y1 - cube))
        sel = mid & near
        assert sel.sum() > 20
        assert not np.any(sel & inside_fp)
    interior = np.abs(v[:, :2]).max(axis=1) < 1 - 2 * cube  # not the closing side walls
    free = np.ones(len(v), bool)  # not the facades
    for a0, a1, b0, b1 in ((10, 30, 12, 40), (38, 56, 20, 34)):
        free &= ~((v[:, 0] > -1 + a0 * cell - 2 * cube) & (v[:, 0] < -1 + a1 * cell + 2 * cube)
                  & (v[:, 1] > -1 + b0 * cell - 2 * cube) & (v[:, 1] < -1 + b1 * cell + 2 * cube))
    ground = interior & free & (v[:, 2] > -0.7) & (v[:, 2] < -0.4)
    assert ground.sum() > 100
    assert np.abs(v[ground, 2] + 0.55).max() < 0.25 * cube


def test_close_boundary_helper_closes_a_half_space() -> None:
    from o2g_warp.geometry.flexicubes import close_boundary

    res = 12
    p = corner_coords(res)
    sw = wp.array((p[:, 2] - 0.137).astype(np.float32), dtype=float)  # solid below z = 0.137
    assert open_edge_count(sw.numpy(), res) > 0
    close_boundary(sw, res)
    assert open_edge_count(sw.numpy(), res) == 0
    tm = _trimesh(FlexiCubes(res).extract(sw, training=False))
    assert tm.is_watertight and tm.volume > 0
    # the closed solid spans the grid less (part of) the outer cube on each closed side
    h = 2.0 / res
    assert np.all((tm.bounds[0] > -1) & (tm.bounds[0] < -1 + h))
    assert np.all((tm.bounds[1][:2] < 1) & (tm.bounds[1][:2] > 1 - h))
    assert tm.bounds[1][2] == pytest.approx(0.137, abs=1e-5)


def test_per_cube_positions_match_per_pair_kernels_and_their_adjoints() -> None:
    """The fused per-cube kernel and its hand-written adjoint against the per-pair kernels
    (same formulas, one thread per (cube, edge) pair, Warp's generated adjoints)."""
    from o2g_warp.reference import flexicubes_kernels as kf

    sdf, beta, alpha, _ = _grad_setup(seed=5)
    fc = FlexiCubes(RES)
    arrs = [wp.array(x, dtype=float, requires_grad=True) for x in (sdf, beta, alpha)]
    tape = wp.Tape()
    with tape:
        m = fc.extract(*arrs, None, training=True)
    nd, x = m.num_dual, m.extra
    rng = np.random.default_rng(6)
    cv = rng.normal(size=(m.num_vertices, 3)).astype(np.float32)
    cv[nd:] = 0.0  # the split vertices are not part of this phase
    tape.backward(grads={m.vertices: wp.array(cv, dtype=wp.vec3),
                         m.reg: wp.array([2.0], dtype=float)})
    fused = [a.grad.numpy().copy() for a in arrs]

    ref = [wp.array(x_, dtype=float, requires_grad=True) for x_ in (sdf, beta, alpha)]
    p = x["pairs"]
    ue = wp.zeros(p, dtype=wp.vec3, requires_grad=True)
    num = wp.zeros(nd, dtype=wp.vec3, requires_grad=True)
    den = wp.zeros(nd, dtype=float, requires_grad=True)
    verts = wp.zeros(nd, dtype=wp.vec3, requires_grad=True)
    dist = wp.zeros(p, dtype=float, requires_grad=True)
    dmean = wp.zeros(nd, dtype=float, requires_grad=True)
    reg = wp.zeros(1, dtype=float, requires_grad=True)
    t2 = wp.Tape()
    with t2:
        wp.launch(kf.pair_crossings, dim=p,
                  inputs=[ref[0], RES, x["pair_cube"], x["pair_edge"], x["pair_vert"], ref[1], 1,
                          ref[2], 1], outputs=[ue, num, den])
        wp.launch(kf.vertex_divide, dim=nd, inputs=[num, den], outputs=[verts])
        wp.launch(kf.pair_distances, dim=p, inputs=[ue, x["pair_vert"], verts, x["vert_edges"]],
                  outputs=[dist, dmean])
        wp.launch(kf.pair_deviation, dim=p, inputs=[dist, x["pair_vert"], dmean, 1.0 / p],
                  outputs=[reg])
    np.testing.assert_allclose(m.vertices.numpy()[:nd], verts.numpy(), atol=1e-6)
    assert float(m.reg.numpy()[0]) == pytest.approx(float(reg.numpy()[0]), rel=1e-5)
    t2.backward(grads={verts: wp.array(cv[:nd], dtype=wp.vec3), reg: wp.array([2.0], dtype=float)})
    for name, a, b in zip(("sdf", "beta", "alpha"), fused, ref, strict=True):
        g = b.grad.numpy()
        assert np.abs(g).max() > 0, name
        np.testing.assert_allclose(a, g, atol=1e-4 * np.abs(g).max(), err_msg=name)
