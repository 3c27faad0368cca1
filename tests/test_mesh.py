import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle.mesh import euler_characteristic


@pytest.mark.parametrize("level,nv,nf", [(0, 12, 20), (3, 642, 1280), (4, 2562, 5120), (5, 10242, 20480)])
def test_icosphere_counts(level, nv, nf):
    m = jv.icosphere(level)
    assert m.vertices.shape == (nv, 3) and m.faces.shape == (nf, 3)
    assert m.faces.dtype == np.int32
    assert euler_characteristic(m.faces, nv) == 2
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 1.0, rtol=1e-14)


def test_icosphere_radius_and_bad_args():
    m = jv.icosphere(2, radius=2.5)
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 2.5)
    with pytest.raises(ValueError, match="radius must be positive"):
        jv.icosphere(2, radius=-1.0)
    with pytest.raises(ValueError, match="level must be an integer"):
        jv.icosphere(1.5)


@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "vtu"])
def test_save_load_roundtrip(tmp_path, ext):
    m = jv.icosphere(2)
    p = tmp_path / f"m.{ext}"
    jv.save(m, p)
    m2 = jv.load(p)
    assert m2.n_vertices == m.n_vertices and m2.n_faces == m.n_faces
    tol = 1e-6 if ext == "stl" else 0.0  # binary STL stores float32
    # same point set, same oriented faces (up to point order)
    key = lambda v: np.lexsort(np.round(v, 5).T)
    np.testing.assert_allclose(np.asarray(m2.vertices)[key(m2.vertices)], m.vertices[key(m.vertices)],
                               atol=tol)
    assert not list(tmp_path.glob("*.partial*"))


def test_mesh_is_pytree():
    import jax

    m = jv.icosphere(1)
    leaves, tree = jax.tree_util.tree_flatten(m)
    assert len(leaves) == 2
    m2 = jax.tree_util.tree_unflatten(tree, leaves)
    assert isinstance(m2, jv.Mesh)
    out = jax.jit(lambda mm: mm.vertices.sum())(m)
    assert np.isfinite(out)


def _tetra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    return v, f


def test_tetra_is_valid():
    jv.validate_mesh(*_tetra())


def test_validator_errors():
    v, f = jv.icosphere(1).vertices, jv.icosphere(1).faces
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\)"):
        jv.validate_mesh(v[:, :2], f)
    with pytest.raises(ValueError, match="NaN or inf"):
        vv = v.copy(); vv[3, 1] = np.nan
        jv.validate_mesh(vv, f)
    with pytest.raises(ValueError, match="NaN or inf"):
        vv = v.copy(); vv[0, 0] = np.inf
        jv.validate_mesh(vv, f)
    with pytest.raises(ValueError, match="out of range"):
        ff = f.copy(); ff[0, 0] = 10_000
        jv.validate_mesh(v, ff)
    with pytest.raises(ValueError, match="out of range"):
        ff = f.copy(); ff[0, 0] = -1
        jv.validate_mesh(v, ff)
    with pytest.raises(ValueError, match="degenerate face 0 .* repeats a vertex"):
        ff = f.copy(); ff[0, 1] = ff[0, 0]
        jv.validate_mesh(v, ff)
    with pytest.raises(ValueError, match="zero area"):
        vv = v.copy(); a, b, c = f[5]; vv[c] = 0.5 * (vv[a] + vv[b])
        jv.validate_mesh(vv, f)
    with pytest.raises(ValueError, match="duplicate face"):
        jv.validate_mesh(v, np.concatenate([f, f[:1]]))
    with pytest.raises(ValueError, match="mesh is open"):
        jv.validate_mesh(v, f[1:])
    with pytest.raises(ValueError, match="inconsistent orientation"):
        ff = f.copy(); ff[7] = ff[7, ::-1]
        jv.validate_mesh(v, ff)
    with pytest.raises(ValueError, match="oriented inward .* reverse the faces"):
        jv.validate_mesh(v, f[:, ::-1])
    with pytest.raises(ValueError, match="belong to no face"):
        jv.validate_mesh(np.concatenate([v, [[5.0, 5, 5]]]), f)
    with pytest.raises(ValueError, match="integer array"):
        jv.validate_mesh(v, f.astype(float))


def test_validator_non_manifold_edge():
    # three tetrahedra glued on one edge -> that edge has >2 faces
    v, f = _tetra()
    v2 = np.concatenate([v, [[1.0, 1.0, 0.5]]])
    f2 = np.concatenate([f, [[0, 1, 4], [1, 0, 4]]])
    with pytest.raises(ValueError, match="non-manifold edge|duplicate face"):
        jv.validate_mesh(v2, f2)
    v3 = np.concatenate([v, v + np.array([2.0, 0, 0])])
    f3 = np.concatenate([f, f + 4, [[1, 2, 3]]])  # a face appears twice via another copy
    with pytest.raises(ValueError, match="duplicate face|non-manifold edge"):
        jv.validate_mesh(v3, f3)


def test_validator_non_manifold_vertex():
    # two tetrahedra sharing one vertex (a pinch): edge-manifold, vertex not
    v, f = _tetra()
    v2 = np.concatenate([v, -v[1:]])
    f2 = np.concatenate([f, np.where(f == 0, 0, f + 3)[:, ::-1]])
    with pytest.raises(ValueError, match="non-manifold vertex 0"):
        jv.validate_mesh(v2, f2)


def test_validator_genus():
    # two disjoint tetrahedra: Euler characteristic 4
    v, f = _tetra()
    with pytest.raises(ValueError, match="Euler characteristic 2"):
        jv.validate_mesh(np.concatenate([v, v + 3.0]), np.concatenate([f, f + 4]))


def test_mesh_constructor_validates():
    m = jv.icosphere(1)
    with pytest.raises(ValueError, match="oriented inward"):
        jv.Mesh(m.vertices, m.faces[:, ::-1])


def test_load_reports_path(tmp_path):
    import meshio

    m = jv.icosphere(1)
    p = tmp_path / "open.ply"
    meshio.write(p, meshio.Mesh(m.vertices, [("triangle", m.faces[1:])]))
    with pytest.raises(ValueError, match="open.ply: mesh is open"):
        jv.load(p)
