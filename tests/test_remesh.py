"""Host-side remeshing: edge topology, equiangulation flips, vertex averaging.

Every mesh mutation is followed by `validate_mesh` (closed, manifold, oriented
outward, genus 0). Meshes are icosphere levels 0-3, so the file runs in a few
seconds.
"""

import ast
import pathlib

import numpy as np
import pytest

from jaxvesicle import remesh
from jaxvesicle.mesh import edges_of, icosphere, validate_mesh


# --------------------------------------------------------------------------
# Fixtures: perturbed meshes with fixed seeds


def jittered_sphere(level, amp=0.35, seed=0):
    """Unit icosphere whose vertices slide tangentially by up to ``amp`` mean edges.

    The displacement is capped (uniform magnitude in [0, amp h]) so that no
    triangle inverts: two vertices close in by at most 2 amp h = 0.7 h, less
    than a triangle height (0.87 h). Vertices are put back on the sphere.
    """
    m = icosphere(level)
    v = m.vertices.copy()
    rng = np.random.default_rng(seed)
    h = remesh.mesh_quality(v, m.faces)["mean_edge"]
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    d = rng.normal(size=v.shape)
    d -= np.sum(d * n, axis=1, keepdims=True) * n
    d *= (amp * h * rng.uniform(size=v.shape[0]) / np.linalg.norm(d, axis=1))[:, None]
    v += d
    return v / np.linalg.norm(v, axis=1, keepdims=True), m.faces


def scramble(v, faces, *, rounds=3, frac=0.3, seed=1):
    """Flip random edges (ignoring Delaunay) to make a bad but valid triangulation.

    Only flips whose new normals stay within ~78 degrees of the old ones are
    taken, so the result is a badly shaped mesh without folds.
    """
    rng = np.random.default_rng(seed)
    f = faces
    for _ in range(rounds):
        topo = remesh.edge_topology(f, v.shape[0])
        ids = rng.permutation(topo.n_edges)[: int(frac * topo.n_edges)]
        a, b = v[topo.edges[ids, 0]], v[topo.edges[ids, 1]]
        c, d = v[topo.opposite[ids, 0]], v[topo.opposite[ids, 1]]
        old = (np.cross(b - a, c - a), np.cross(a - b, d - b))
        new = (np.cross(d - a, c - a), np.cross(b - d, c - d))
        ok = np.ones(ids.size, dtype=bool)
        for x in new:
            for y in old:
                cos = np.sum(x * y, 1) / (np.linalg.norm(x, axis=1) * np.linalg.norm(y, axis=1))
                ok &= cos > 0.2
        f, _ = remesh.flip_edges(f, ids[ok], topology=topo, strict=False)
    return f


def octahedron():
    v = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    T, B = 0, 1
    ring = [2, 3, 4, 5]
    f = [[T, ring[i], ring[(i + 1) % 4]] for i in range(4)]
    f += [[B, ring[(i + 1) % 4], ring[i]] for i in range(4)]
    return v, np.array(f, dtype=np.int32)


def edge_id(topo, i, j):
    i, j = min(i, j), max(i, j)
    return int(np.flatnonzero((topo.edges[:, 0] == i) & (topo.edges[:, 1] == j))[0])


def volume(v, f):
    return remesh.mesh_quality(v, f)["volume"]


def assert_healthy(v, f, n_faces):
    """The invariants every remeshing step must keep."""
    assert f.dtype == np.int32 and f.shape == (n_faces, 3)
    validate_mesh(v, f)                        # closed, manifold, outward, genus 0
    e = edges_of(f)
    assert e.shape[0] == 3 * n_faces // 2      # no duplicate edge
    assert np.bincount(e.reshape(-1), minlength=v.shape[0]).min() >= 3


# --------------------------------------------------------------------------
# Host-side only


def test_remesh_module_does_not_import_jax():
    src = pathlib.Path(remesh.__file__).read_text()
    names = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    assert "jax" not in names and "jaxlib" not in names


# --------------------------------------------------------------------------
# Edge topology


@pytest.mark.parametrize("shuffled", [False, True])
def test_edge_topology_is_consistent_with_orientation(shuffled):
    f = np.asarray(icosphere(2).faces)
    if shuffled:   # faces in any order, each starting at any corner: the same edges, found by one sort
        rng = np.random.default_rng(3)
        f = f[rng.permutation(len(f))]
        f = np.stack([np.roll(row, k) for row, k in zip(f, rng.integers(0, 3, len(f)))])
    topo = remesh.edge_topology(f)
    assert topo.n_edges == 3 * f.shape[0] // 2
    np.testing.assert_array_equal(topo.edges, edges_of(f))
    a, b = topo.edges[:, 0], topo.edges[:, 1]
    c, d = topo.opposite[:, 0], topo.opposite[:, 1]
    assert (a < b).all()
    # faces[e, 0] is (a, b, c) up to rotation, faces[e, 1] is (b, a, d).
    for k, (x, y, z) in enumerate([(a, b, c), (b, a, d)]):
        rows = f[topo.faces[:, k]]
        want = np.stack([x, y, z], axis=1)
        rot = [np.roll(rows, s, axis=1) for s in range(3)]
        assert np.all(np.any([np.all(r == want, axis=1) for r in rot], axis=0))
    # face_edges: side (f[i], f[i+1]) of each face is the stored edge.
    lo = np.minimum(f, np.roll(f, -1, axis=1))
    hi = np.maximum(f, np.roll(f, -1, axis=1))
    np.testing.assert_array_equal(topo.edges[topo.face_edges, 0], lo)
    np.testing.assert_array_equal(topo.edges[topo.face_edges, 1], hi)
    np.testing.assert_array_equal(topo.degrees(), np.bincount(f.reshape(-1)))


def test_edge_topology_rejects_open_and_misoriented_meshes():
    f = icosphere(1).faces
    with pytest.raises(ValueError, match="open"):
        remesh.edge_topology(f[1:])
    g = f.copy()
    g[0] = g[0, ::-1]
    with pytest.raises(ValueError, match="oriented|open"):
        remesh.edge_topology(g)
    with pytest.raises(ValueError, match="appears in two faces"):   # a face twice
        remesh.edge_topology(np.vstack([f, f[:1]]))
    g = f.copy()
    g[0, 1] = g[0, 0]
    with pytest.raises(ValueError, match="open|repeats|two faces"):  # a face with a vertex twice
        remesh.edge_topology(g)


# --------------------------------------------------------------------------
# Combinatorial flips


def test_flip_edges_volume_change_is_the_flipped_tetrahedra():
    v, f = jittered_sphere(3)
    topo = remesh.edge_topology(f)
    ids = np.flatnonzero(remesh.non_delaunay_edges(v, f, topology=topo))
    assert ids.size > 10
    g, sel = remesh.flip_edges(f, ids, topology=topo, strict=False)
    assert sel.size > 10
    assert_healthy(v, g, f.shape[0])
    # Only the two faces of each flipped quad change, so the volume changes by
    # the signed tetrahedra (a, b, c, d) of the flipped quads.
    a, b = v[topo.edges[sel, 0]], v[topo.edges[sel, 1]]
    c, d = v[topo.opposite[sel, 0]], v[topo.opposite[sel, 1]]
    tet = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0
    np.testing.assert_allclose(volume(v, g) - volume(v, f), tet.sum(), rtol=1e-10, atol=1e-15)
    # Flipping toward Delaunay on an inscribed (convex) mesh only adds volume.
    assert (tet > 0).all()


def test_flip_edges_guards_degree_duplicates_and_shared_faces():
    v, f = octahedron()
    validate_mesh(v, f)
    topo = remesh.edge_topology(f)
    # Two edges of the same face cannot flip together.
    with pytest.raises(ValueError, match="cannot be flipped together"):
        remesh.flip_edges(f, [edge_id(topo, 0, 2), edge_id(topo, 0, 3)], topology=topo)
    # T-2 and T-4 share no face; flipping both would leave the apex T (degree
    # 4) with degree 2. Both would create the edge 3-5, so the duplicate rule
    # takes only the first (at a degree-4 vertex this is always the case).
    e1, e2 = edge_id(topo, 0, 2), edge_id(topo, 0, 4)
    g, sel = remesh.flip_edges(f, [e1, e2], topology=topo, strict=False)
    assert sel.tolist() == [e1]
    assert_healthy(v, g, 8)
    # T-2 and B-4 share neither a face nor a vertex, and both create 3-5.
    e3 = edge_id(topo, 1, 4)
    g, sel = remesh.flip_edges(f, [e3, e1], topology=topo, strict=False)
    assert sel.tolist() == [e3]
    # After that flip, 3-5 exists, so flipping T-2 is refused.
    g_topo = remesh.edge_topology(g)
    with pytest.raises(ValueError, match="cannot be flipped"):
        remesh.flip_edges(g, [edge_id(g_topo, 0, 2)], topology=g_topo)
    # A degree-3 vertex (B after the flip) cannot lose an edge.
    deg = g_topo.degrees()
    assert deg[1] == 3
    _, sel = remesh.flip_edges(g, [edge_id(g_topo, 1, 3)], topology=g_topo, strict=False)
    assert sel.size == 0


# --------------------------------------------------------------------------
# Equiangulation


@pytest.mark.parametrize("level", [2, 3])
def test_equiangulate_leaves_fresh_icosphere_alone(level):
    m = icosphere(level)
    g, n = remesh.equiangulate(m.vertices, m.faces)
    assert n == 0
    np.testing.assert_array_equal(g, m.faces)
    assert_healthy(m.vertices, g, m.n_faces)


def test_equiangulate_repairs_scrambled_ellipsoid():
    m = icosphere(3)
    v = m.vertices * np.array([1.0, 1.0, 3.0])
    f = scramble(v, m.faces)
    validate_mesh(v, f)
    q0 = remesh.mesh_quality(v, f)
    assert q0["n_non_delaunay"] > 200 and q0["min_angle_deg"] < 5.0   # really scrambled

    g, n, info = remesh.equiangulate(v, f, return_info=True)
    assert_healthy(v, g, m.n_faces)
    assert n > 200 and info["converged"] and info["n_passes"] > 1
    # Delaunay everywhere: no edge had its flip refused here.
    assert info["n_refused"] == 0
    assert remesh.non_delaunay_edges(v, g).sum() == 0
    q1 = remesh.mesh_quality(v, g)
    assert q1["min_angle_deg"] > q0["min_angle_deg"] + 10.0   # measured 1.5 -> 19.6 deg
    assert q1["max_angle_deg"] < q0["max_angle_deg"]
    # A fixed point: a second call flips nothing.
    assert remesh.equiangulate(v, g)[1] == 0
    # The Delaunay triangulation of these points is unique (no cocircular
    # quads survive the tolerance here), so the scrambled and the unscrambled
    # ellipsoid end on the same faces.
    h, _ = remesh.equiangulate(v, m.faces)
    assert {tuple(sorted(t)) for t in g.tolist()} == {tuple(sorted(t)) for t in h.tolist()}


def test_equiangulate_jittered_sphere_keeps_orientation_and_volume():
    v, f = jittered_sphere(3)
    assert remesh.non_delaunay_edges(v, f).sum() > 10
    q0 = remesh.mesh_quality(v, f)
    g, n, info = remesh.equiangulate(v, f, return_info=True)
    assert n > 10 and info["n_refused"] == 0
    assert_healthy(v, g, f.shape[0])
    assert remesh.non_delaunay_edges(v, g).sum() == 0
    q1 = remesh.mesh_quality(v, g)
    assert q1["volume"] > 0
    # Each flip adds a thin tetrahedron (measured relative change 3.6e-5).
    rel = (q1["volume"] - q0["volume"]) / q0["volume"]
    assert 0 < rel < 2e-4   # margin 5.5x
    assert q1["min_angle_deg"] >= q0["min_angle_deg"]


def test_equiangulate_leaves_cocircular_quads_alone():
    # A cube with each square split by a diagonal: the two angles opposite a
    # diagonal sum to exactly pi (up to round-off), and so do those opposite
    # the other diagonal. Without the tolerance these would flip back and forth.
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) - 0.5
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    f = np.array([t for q in quads for t in ([q[0], q[1], q[2]], [q[0], q[2], q[3]])], np.int32)
    validate_mesh(v, f)
    sums = remesh.opposite_angle_sums(v, f)
    assert np.sum(np.abs(sums - np.pi) < 1e-12) == 6      # the six diagonals
    g, n = remesh.equiangulate(v, f)
    assert n == 0
    np.testing.assert_array_equal(g, f)


def test_equiangulate_refuses_a_fold():
    # A square pyramid (apex e) whose base is folded sharply along a-b: the
    # angles opposite a-b sum to 303 degrees, the endpoints have degree 4 and
    # c-d is not an edge, so only the fold test can (and must) refuse the flip.
    v = np.array([[-1, 0, 0], [1, 0, 0], [0, 0.3, 0], [0, 0.2, 0.05], [0, 0.25, -1]], float)
    a, b, c, d, e = range(5)
    f = np.array([[a, b, c], [b, a, d], [c, b, e], [a, c, e], [d, a, e], [b, d, e]], np.int32)
    validate_mesh(v, f)
    topo = remesh.edge_topology(f)
    ab = edge_id(topo, a, b)
    assert np.degrees(remesh.opposite_angle_sums(v, f, topology=topo)[ab]) > 300
    remesh.flip_edges(f, [ab], topology=topo)          # combinatorially allowed
    g, n, info = remesh.equiangulate(v, f, return_info=True)
    assert n == 0 and info["n_refused"] == 1
    np.testing.assert_array_equal(g, f)


def test_equiangulate_max_passes_and_bad_input():
    m = icosphere(2)
    v = m.vertices * np.array([1.0, 1.0, 3.0])
    f = scramble(v, m.faces)
    g, n, info = remesh.equiangulate(v, f, max_passes=1, return_info=True)
    assert info["n_passes"] == 1 and not info["converged"] and n > 0
    validate_mesh(v, g)
    # One pass flips an independent set chosen by violation: every removed
    # edge violates at least as much as any violating edge sharing a face.
    topo = remesh.edge_topology(f)
    viol = remesh.opposite_angle_sums(v, f, topology=topo) - np.pi
    new = {tuple(e) for e in edges_of(g).tolist()}
    removed = np.array([tuple(e) not in new for e in topo.edges.tolist()])
    assert removed.sum() == n and removed[np.argmax(viol)]
    for e in np.flatnonzero(removed):
        nbrs = np.unique(topo.face_edges[topo.faces[e]])
        assert viol[e] >= viol[nbrs].max()
    g0, n0 = remesh.equiangulate(v, f, max_passes=0)
    assert n0 == 0
    np.testing.assert_array_equal(g0, f)
    with pytest.raises(ValueError, match="max_passes"):
        remesh.equiangulate(v, f, max_passes=-1)
    with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
        remesh.equiangulate(v, f[:, :2])


# --------------------------------------------------------------------------
# Vertex averaging


def test_vertex_averaging_on_icosahedron_tangential_is_fixed_paper_shrinks():
    m = icosphere(0)
    v = m.vertices
    t = remesh.vertex_averaging(v, m.faces, mode="tangential")
    np.testing.assert_allclose(t, v, atol=1e-14)       # symmetric: no tangential drift
    p = remesh.vertex_averaging(v, m.faces, mode="paper")
    r = np.linalg.norm(p, axis=1)
    np.testing.assert_allclose(r, r[0], rtol=1e-13)    # pure radial shrink
    assert r[0] < 0.99
    np.testing.assert_allclose(p / r[:, None], v, atol=1e-13)


def test_vertex_averaging_matches_the_formula_vertex_by_vertex():
    # Reference: a plain loop over vertices and their faces (level 1, 42 vertices).
    v, f = jittered_sphere(1, seed=2)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    paper = remesh.vertex_averaging(v, f, mode="paper")
    tang = remesh.vertex_averaging(v, f, mode="tangential")
    for i in range(v.shape[0]):
        ts = np.flatnonzero((f == i).any(axis=1))
        target = sum(area[t] * v[f[t]].mean(axis=0) for t in ts) / area[ts].sum()
        n = sum(np.cross(v[f[t, 1]] - v[f[t, 0]], v[f[t, 2]] - v[f[t, 0]]) for t in ts)
        n /= np.linalg.norm(n)
        delta = target - v[i]
        np.testing.assert_allclose(paper[i], target, atol=1e-14)
        np.testing.assert_allclose(tang[i], v[i] + delta - (delta @ n) * n, atol=1e-14)


def test_vertex_averaging_shapes_dtype_relax_and_errors():
    v, f = jittered_sphere(2)
    for mode in ("paper", "tangential"):
        w = remesh.vertex_averaging(v, f, mode=mode)
        assert w.shape == v.shape and w.dtype == np.float64
        half = remesh.vertex_averaging(v, f, mode=mode, relax=0.5)
        np.testing.assert_allclose(half - v, 0.5 * (w - v), atol=1e-15)
        w32 = remesh.vertex_averaging(v.astype(np.float32), f, mode=mode)
        assert w32.dtype == np.float32
        np.testing.assert_allclose(w32, w, atol=3e-7)   # measured 5.7e-8, margin 5x
    with pytest.raises(ValueError, match="mode must be 'tangential' or 'paper'"):
        remesh.vertex_averaging(v, f, mode="laplacian")
    with pytest.raises(ValueError, match=r"relax must lie in \(0, 1\]"):
        remesh.vertex_averaging(v, f, relax=0.0)


def test_vertex_averaging_tangential_keeps_area_paper_shrinks():
    v, f = jittered_sphere(3)
    q0 = remesh.mesh_quality(v, f)
    rel = {}
    for mode in ("paper", "tangential"):
        w = remesh.vertex_averaging(v, f, mode=mode)
        assert_healthy(w, f, f.shape[0])
        q = remesh.mesh_quality(w, f)
        rel[mode] = (q["area"] - q0["area"]) / q0["area"]
        # Both regularise: measured min angle 16.0 -> 39.4 deg, edge ratio 5.4 -> 2.2.
        assert q["min_angle_deg"] > q0["min_angle_deg"] + 15.0
        assert q["max_edge_ratio"] < 0.6 * q0["max_edge_ratio"]
    # Measured on this mesh (level 3, h ~ 0.15): paper -1.57e-2 (the centroid
    # mean sits inside the sphere, an O(h^2) shrink), tangential -7.2e-4 (only
    # second order in the tangential step). Bounds leave ~2.5x margin.
    assert rel["paper"] < -6e-3
    assert abs(rel["tangential"]) < 2e-3
    assert abs(rel["tangential"]) < 0.1 * abs(rel["paper"])


# --------------------------------------------------------------------------
# Quality report


def test_mesh_quality_on_octahedron_and_icosphere():
    v, f = octahedron()
    q = remesh.mesh_quality(v, f)
    assert q["min_angle_deg"] == pytest.approx(60.0) and q["max_angle_deg"] == pytest.approx(60.0)
    assert q["max_edge_ratio"] == pytest.approx(1.0)
    assert q["min_degree"] == q["max_degree"] == 4
    assert q["n_obtuse"] == 0 and q["n_non_delaunay"] == 0
    assert q["area"] == pytest.approx(4 * np.sqrt(3)) and q["volume"] == pytest.approx(4 / 3)

    m = icosphere(3)
    q = remesh.mesh_quality(m.vertices, m.faces)
    assert 50.0 < q["min_angle_deg"] <= 60.0 <= q["max_angle_deg"] < 75.0
    assert (q["min_degree"], q["max_degree"]) == (5, 6)
    assert q["max_edge_ratio"] < 1.25 and q["n_obtuse"] == 0
    assert q["area"] == pytest.approx(4 * np.pi, rel=1e-2)
    assert q["volume"] == pytest.approx(4 * np.pi / 3, rel=2e-2)

    # A stretched ellipsoid has obtuse faces.
    assert remesh.mesh_quality(m.vertices * [1, 1, 3], m.faces)["n_obtuse"] > 100


# --------------------------------------------------------------------------
# The host step


@pytest.mark.parametrize("averaging", ["tangential", "paper", None])
def test_regularize_improves_a_jittered_sphere(averaging):
    v, f = jittered_sphere(3)
    w, g, info = remesh.regularize(v, f, averaging=averaging, averaging_passes=2)
    assert w.shape == v.shape
    assert_healthy(w, g, f.shape[0])
    assert info["n_flipped"] > 0 and info["n_refused"] == 0 and info["flips_converged"]
    assert remesh.non_delaunay_edges(w, g).sum() == 0
    q0, q1 = info["quality_before"], info["quality_after"]
    assert q1["min_angle_deg"] >= q0["min_angle_deg"]
    if averaging is None:
        np.testing.assert_array_equal(w, v)
    else:
        assert q1["min_angle_deg"] > q0["min_angle_deg"] + 15.0
    if averaging == "tangential":
        assert abs(info["rel_area_change"]) < 3e-3
    with pytest.raises(ValueError, match="averaging must be"):
        remesh.regularize(v, f, averaging="smooth")


def test_regularize_batch_matches_per_window():
    v0, f0 = jittered_sphere(2, seed=0)
    v1, _ = jittered_sphere(2, seed=5)
    f1 = scramble(v1, f0, seed=3)
    V = np.stack([v0, v1])
    F = np.stack([f0, f1])
    W, G, infos = remesh.regularize_batch(V, F)
    assert W.shape == V.shape and G.shape == F.shape and G.dtype == np.int32
    assert len(infos) == 2
    for k in range(2):
        w, g, info = remesh.regularize(V[k], F[k])
        np.testing.assert_array_equal(W[k], w)
        np.testing.assert_array_equal(G[k], g)
        assert infos[k]["n_flipped"] == info["n_flipped"]
        assert_healthy(W[k], G[k], f0.shape[0])
    # A single face array is shared by all windows.
    _, G2, _ = remesh.regularize_batch(V, f0)
    assert G2.shape == (2,) + f0.shape
    with pytest.raises(ValueError, match=r"\(W, V, 3\)"):
        remesh.regularize_batch(v0, f0)
    with pytest.raises(ValueError, match=r"\(W, F, 3\)"):
        remesh.regularize_batch(V, np.stack([f0, f0, f0]))


def test_fold_region_and_averaging_only_some_vertices():
    R = remesh
    m = icosphere(2)
    f = m.faces
    bad = np.zeros(len(f), bool)
    bad[0] = True
    r0 = R.fold_region(f, bad, rings=0)
    assert set(np.flatnonzero(r0)) == set(f[0])
    r1 = R.fold_region(f, bad, rings=1)
    ring = set(f[np.isin(f, f[0]).any(axis=1)].reshape(-1))
    assert set(np.flatnonzero(r1)) == ring and len(ring) > 3
    rng = np.random.default_rng(3)
    x = m.vertices + 0.02 * rng.standard_normal(m.vertices.shape)
    y = R.vertex_averaging(x, f, mode="paper", only=r1)
    np.testing.assert_array_equal(y[~r1], x[~r1])
    np.testing.assert_allclose(y[r1], R.vertex_averaging(x, f, mode="paper")[r1], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="only must be"):
        R.vertex_averaging(x, f, only=r1[:-1])
    with pytest.raises(ValueError, match="bad_faces"):
        R.fold_region(f, bad[:-1])
    with pytest.raises(ValueError, match="rings"):
        R.fold_region(f, bad, rings=-1)


def test_vertex_averaging_face_weights_are_a_density_on_the_areas():
    m = icosphere(2)
    f = m.faces
    rng = np.random.default_rng(5)
    x = m.vertices + 0.02 * rng.standard_normal(m.vertices.shape)
    ones = np.ones(len(f))
    np.testing.assert_array_equal(remesh.vertex_averaging(x, f, face_weights=ones), remesh.vertex_averaging(x, f))
    w = ones.copy()
    w[0] = 10.0                                    # a dense face pulls its corners towards its centroid
    y = remesh.vertex_averaging(x, f, mode="paper", face_weights=w)
    i = int(f[0, 0])
    t = np.flatnonzero((f == i).any(axis=1))
    cen = x[f[t]].mean(axis=1)
    p0, p1, p2 = x[f[t, 0]], x[f[t, 1]], x[f[t, 2]]
    a = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1) * w[t]
    np.testing.assert_allclose(y[i], (a[:, None] * cen).sum(0) / a.sum(), rtol=0, atol=1e-14)
    for bad in (ones[:-1], -ones, np.full(len(f), np.nan)):
        with pytest.raises(ValueError, match="face_weights"):
            remesh.vertex_averaging(x, f, face_weights=bad)


# --------------------------------------------------------------------------
# Redistribution: an even vertex density over the same surface


def polar_squeezed_sphere(level):
    """A unit icosphere whose vertices slide to polar angle pi (theta / pi)^2: crowded at the
    north pole (cells shrink to nothing), sparse at the south (four times the area). A smooth
    one-to-one map of the sphere onto itself, so no triangle inverts."""
    m = icosphere(level)
    v = m.vertices
    theta, phi = np.arccos(np.clip(v[:, 2], -1, 1)), np.arctan2(v[:, 1], v[:, 0])
    t = np.pi * (theta / np.pi) ** 2
    return np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], axis=1), m.faces


def test_vertex_area_spread_is_the_largest_third_of_face_areas_over_the_median():
    v, f = polar_squeezed_sphere(2)
    a = np.zeros(len(v))
    for tri in f:     # vertex by vertex: a third of each face's area to each of its corners
        area = 0.5 * np.linalg.norm(np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]]))
        a[tri] += area / 3
    assert remesh.vertex_area_spread(v, f) == pytest.approx(a.max() / np.median(a), rel=1e-12)
    m = icosphere(0)   # the icosahedron: every vertex alike
    assert remesh.vertex_area_spread(m.vertices, m.faces) == pytest.approx(1.0, rel=1e-12)


def test_cotan_laplacian_is_symmetric_kills_constants_and_gives_the_area():
    v, f = jittered_sphere(2)
    L = remesh.cotan_laplacian(v, f)
    assert L.shape == (len(v), len(v))
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(L @ np.ones(len(v)), 0.0, atol=1e-12)
    # the Dirichlet energy of the coordinates: |grad x|^2 + |grad y|^2 + |grad z|^2 = 2 on every
    # face, so trace(X^T L X) is twice the area, exactly for the piecewise-linear surface
    assert np.trace(v.T @ (L @ v)) == pytest.approx(2 * remesh.mesh_quality(v, f)["area"], rel=1e-12)


def test_redistribute_evens_out_the_density_on_the_same_surface():
    v, f = polar_squeezed_sphere(3)
    before = remesh.vertex_area_spread(v, f)
    assert before > 5
    w, g, info = remesh.redistribute(v, f)
    assert info["spread_before"] == pytest.approx(before)
    assert info["spread_after"] == pytest.approx(remesh.vertex_area_spread(w, g))
    assert info["spread_after"] < 1.6           # a fresh icosphere of the level: 1.20
    assert_healthy(w, g, f.shape[0])
    r = np.linalg.norm(w, axis=1)
    # on the input triangles, all inscribed in the unit sphere: no point of them lies outside it,
    # nor nearer the centre than the nearest of their planes
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    plane = np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True), v[f[:, 0]])
    assert r.max() <= 1.0 + 1e-12 and r.min() >= plane.min() - 1e-12
    assert r.min() < 0.999                      # (the projection is not onto the sphere)
    assert w.dtype == v.dtype and g.dtype == np.int32


def test_redistribute_refuses_bad_iterations():
    m = icosphere(1)
    for bad in (0, 1.5, -2):
        with pytest.raises(ValueError, match="iterations must be a positive integer"):
            remesh.redistribute(m.vertices, m.faces, iterations=bad)


def test_redistribute_stops_on_a_degenerate_triangle_and_says_so():
    m = icosphere(2)
    v = m.vertices.copy()
    a, b, c = m.faces[0]
    v[c] = 0.5 * (v[a] + v[b])          # a flat triangle: its cotangents are infinite
    w, g, info = remesh.redistribute(v, m.faces)
    assert info["stopped"].startswith("iteration 1: a degenerate (zero-area) triangle")
    np.testing.assert_array_equal(w, v)
    np.testing.assert_array_equal(g, m.faces)
    v, f = polar_squeezed_sphere(2)
    assert remesh.redistribute(v, f)[2]["stopped"] is None


def cap_density(gain=3.0, length=0.3):
    """A `remesh.Grading` round a particle of radius 0.3 touching the unit sphere's north pole from
    outside, and its density function."""
    g = remesh.Grading(gain, length)
    c, r = np.array([[0.0, 0.0, 1.3]]), np.array([0.3])
    return g, (lambda p: g.density(p, c, r)), c, r


def test_grading_is_one_plus_gain_at_the_particle_and_falls_off_over_its_length():
    g, dens, c, r = cap_density(3.0, 0.3)
    p = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.7], [0.0, 0.0, 1.3 - 0.3 / 2], [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(dens(p), 1 + 3 * np.exp(-np.array([0.0, 0.3, 0.15, 2.0]) / 0.3), rtol=1e-12)
    two = g.density(p, np.array([[0, 0, 1.3], [0, 0, -1.3]]), np.array([0.3, 0.3]))   # the nearer one counts
    assert two[3] == pytest.approx(4.0) and two[0] == pytest.approx(4.0)
    for bad in (0, -1.0, np.nan, np.inf, True, "2"):
        with pytest.raises(ValueError, match="Grading.gain must be a positive number"):
            remesh.Grading(bad, 0.1)
        with pytest.raises(ValueError, match="Grading.length must be a positive number"):
            remesh.Grading(1.0, bad)


def test_spread_against_a_density_is_the_spread_of_area_times_density():
    v, f = polar_squeezed_sphere(2)
    a = remesh._barycentric_vertex_areas(v, f)[0]
    _, dens, _, _ = cap_density()
    q = a * dens(v)
    assert remesh.vertex_area_spread(v, f, density=dens) == pytest.approx(q.max() / np.median(q), rel=1e-12)
    with pytest.raises(ValueError, match="density must return"):
        remesh.vertex_area_spread(v, f, density=lambda p: -np.ones(len(p)))
    with pytest.raises(ValueError, match="give face_weights or density, not both"):
        remesh.vertex_averaging(v, f, face_weights=np.ones(len(f)), density=dens)
    centroid = v[f].mean(axis=1)
    np.testing.assert_allclose(remesh.vertex_averaging(v, f, density=dens),
                               remesh.vertex_averaging(v, f, face_weights=dens(centroid)), rtol=0, atol=1e-14)


def test_grade_puts_vertex_areas_in_proportion_to_one_over_the_density_on_the_same_surface():
    m = icosphere(3)
    _, dens, _, _ = cap_density(3.0, 0.3)
    w, g, info = remesh.grade(m.vertices, m.faces, dens)
    assert info["stopped"] is None
    assert_healthy(w, g, m.faces.shape[0])
    a = remesh._barycentric_vertex_areas(w, g)[0]
    # the target: areas proportional to 1 / density; the icosphere's own areas vary by 1.2x
    q = np.log(a * dens(w))
    q0 = np.log(remesh._barycentric_vertex_areas(m.vertices, m.faces)[0] * dens(m.vertices))
    assert np.std(q) < 0.3 * np.std(q0)
    near, far = w[:, 2] > 0.95, w[:, 2] < -0.95   # d < 0.05 (density > 3.5) and d > 1.95 (density 1.00)
    assert 3.0 < a[far].mean() / a[near].mean() < 4.5
    assert info["spread_after"] == pytest.approx(remesh.vertex_area_spread(w, g, density=dens))
    assert info["spread_after"] < info["spread_before"]
    r = np.linalg.norm(w, axis=1)       # on the input's triangles, inscribed in the unit sphere
    n = np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]], m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]])
    plane = np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True), m.vertices[m.faces[:, 0]])
    assert r.max() <= 1.0 + 1e-12 and r.min() >= plane.min() - 1e-12
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="stages must be a positive integer"):
            remesh.grade(m.vertices, m.faces, dens, stages=bad)


def test_the_density_weighted_averaging_keeps_a_graded_mesh_graded():
    """Ten remeshes by regularize(density=...) keep the far/near ratio of vertex areas of a mesh
    graded to that density (within 10%), where ten even ones take a fifth or more of it away (the
    averaging's fixed point with face weights rho has cells of area ~ 1 / rho only to first order,
    so the weighted one drifts a little too)."""
    m = icosphere(3)
    _, dens, _, _ = cap_density(3.0, 0.3)
    w, g, _ = remesh.grade(m.vertices, m.faces, dens)
    kept, even = (w, g), (w, g)
    for _ in range(10):
        kept = remesh.regularize(*kept, density=dens, quality=False)[:2]
        even = remesh.regularize(*even, quality=False)[:2]
    ratio = lambda x, f: (lambda a: a[x[:, 2] < -0.95].mean() / a[x[:, 2] > 0.95].mean())(  # noqa: E731
        remesh._barycentric_vertex_areas(x, f)[0])
    assert ratio(w, g) > 3.0
    assert ratio(*kept) > 0.9 * ratio(w, g) and ratio(*even) < 0.85 * ratio(w, g)
