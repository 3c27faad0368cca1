import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import host_geometry, mesh, remesh, shapes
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


def test_surface_of_revolution_of_a_circle_is_a_good_sphere():
    t = np.linspace(np.pi, 0.0, 2001)
    h = shapes.level_edge_length(3)
    m = shapes.surface_of_revolution(np.sin(t), np.cos(t), h)   # south to north pole
    x = np.asarray(m.vertices)
    # rings lie on the 2000-segment polyline: off the circle by at most its sagitta (pi/2000)^2/8
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=(np.pi / 2000) ** 2 / 8 + 1e-12)
    q = remesh.mesh_quality(x, m.faces)
    # the faces of icosphere level 3 (1,280), close to equilateral: measured 1,272 (8 off), margin 5x
    assert abs(m.n_faces - 1280) < 40, m.n_faces
    assert q["min_angle_deg"] > 25.0 and abs(q["mean_edge"] - h) < 0.1 * h
    assert abs(q["area"] - 4 * np.pi) < 0.02 * 4 * np.pi
    assert q["volume"] > 0                                         # turned outward
    m2 = shapes.surface_of_revolution(np.sin(t)[::-1], np.cos(t)[::-1], h)   # either direction
    assert remesh.mesh_quality(np.asarray(m2.vertices), m2.faces)["volume"] > 0


def test_surface_of_revolution_rejects_bad_curves():
    t = np.linspace(np.pi, 0.0, 101)
    with pytest.raises(ValueError, match="axis"):
        shapes.surface_of_revolution(np.sin(t) + 0.1, np.cos(t), 0.1)
    with pytest.raises(ValueError, match="same length|one length"):
        shapes.surface_of_revolution(np.sin(t), np.cos(t)[:-1], 0.1)
    with pytest.raises(ValueError, match="edge"):
        shapes.surface_of_revolution(np.sin(t), np.cos(t), 0.0)


@pytest.mark.parametrize("level,v", [(3, 0.55), (4, 0.6)])
def test_stomatocyte_start(level, v):
    m = shapes.stomatocyte(level, v)
    x = np.asarray(m.vertices)
    q = remesh.mesh_quality(x, m.faces)
    assert abs(host_geometry.reduced_volume(x, m.faces) - v) < 0.005
    assert abs(q["area"] - 4 * np.pi) < 2e-14   # rescaled to 4 pi: measured 3.6e-15, margin 5x
    # measured 8 of 1,280 faces off (level 3), 12 of 5,120 (level 4): margin 3x and 8x
    assert abs(m.n_faces - 20 * 4 ** level) < 0.02 * 20 * 4 ** level
    assert q["min_angle_deg"] > 25.0
    # an inner sphere hangs inside the outer one: points on the axis at three heights cross the
    # surface four times (outer, inner, inner, outer) — here: vertices near the axis at 4 z-levels
    near = np.hypot(x[:, 0], x[:, 1]) < 0.3 * q["mean_edge"]
    assert near.sum() == 2                 # the two poles: the outer south pole, the inner bottom pole
    zs = np.sort(x[near, 2])
    assert zs[0] < -0.8 and -0.5 < zs[1] < 0.0


def test_stomatocyte_rejects_bad_arguments():
    with pytest.raises(ValueError, match="reduced volume"):
        shapes.stomatocyte(3, 1.2)
    with pytest.raises(ValueError, match="neck"):
        shapes.stomatocyte(3, 0.55, neck=0.3, tube=0.3)
    with pytest.raises(ValueError, match="no stomatocyte"):
        shapes.stomatocyte(3, 0.95)


def _profile_chi_by_quad(arcs, zc, radius, rho):
    """chi of the surface of revolution swept by ``arcs`` (each ``(centre (r, z), radius, a0, a1)``,
    points ``centre + radius (cos a, sin a)``), by scipy quadrature of the Morse well of eq. (15),
    written out here: independent of the package's kernel and of the polyline the bisection uses."""
    from scipy.integrate import quad

    total = 0.0
    for cen, rad, a0, a1 in arcs:
        def point(a):
            return cen[0] + rad * np.cos(a), cen[1] + rad * np.sin(a)

        def integrand(a):   # -morse(d, U=1, rho) dA/da, dA = 2 pi r ds, ds = rad da
            r, z = point(a)
            d = np.hypot(r, z - zc) - radius
            return -(np.exp(-2.0 * d / rho) - 2.0 * np.exp(-d / rho)) * 2.0 * np.pi * r * rad

        lo, hi = min(a0, a1), max(a0, a1)
        a = np.linspace(lo, hi, 2001)[1:-1]
        r, z = point(a)
        well = a[np.hypot(r, z - zc) - radius < 5 * rho][::20]   # break points where the well acts
        total += quad(integrand, lo, hi, points=well if len(well) else None, limit=500,
                      epsabs=1e-13, epsrel=1e-12)[0]
    return total / (4.0 * np.pi * radius ** 2)


@pytest.mark.parametrize("side", ["outside", "inside"])
@pytest.mark.parametrize("chi", [0.2, 0.8])
def test_wrapped_profile_reaches_its_chi_and_area_with_a_smooth_curve(side, chi):
    arcs, zc, angle, rv = shapes.wrapped_profile(0.3, side, chi)
    # chi by quadrature on the arcs themselves (the bisection sums a 3,000-point polyline):
    # measured |chi - target| 1.6e-6 - 3.8e-6 over the four cases, margin 5x
    assert abs(_profile_chi_by_quad(arcs, zc, 0.3, 0.01) - chi) < 2e-5
    # the area of each arc's zone in closed form, 2 pi rad |cr (a1 - a0) + rad (sin a1 - sin a0)|:
    # measured |A - 4 pi| 1.9e-6 - 4.3e-6, margin 5x
    area = sum(2 * np.pi * r * abs(c[0] * (a1 - a0) + r * (np.sin(a1) - np.sin(a0))) for c, r, a0, a1 in arcs)
    assert abs(area - 4 * np.pi) < 2e-5
    ends = [(c + r * np.array([np.cos(a0), np.sin(a0)]), c + r * np.array([np.cos(a1), np.sin(a1)]))
            for c, r, a0, a1 in arcs]
    np.testing.assert_allclose(ends[0][0], [0.0, -rv], atol=1e-12)           # the vesicle's south pole
    for k in range(2):                                                        # the arcs join ...
        np.testing.assert_allclose(ends[k][1], ends[k + 1][0], atol=1e-12)
        (_, _, b0, b1), (_, _, c0, c1) = arcs[k], arcs[k + 1]                 # ... without a kink:
        t_end = np.sign(b1 - b0) * np.array([-np.sin(b1), np.cos(b1)])       # the unit tangents meet
        t_start = np.sign(c1 - c0) * np.array([-np.sin(c0), np.cos(c0)])
        np.testing.assert_allclose(t_end, t_start, atol=1e-9)
    np.testing.assert_allclose(ends[2][1], [0.0, zc + (0.3 if side == "inside" else -0.3)], atol=1e-12)
    assert arcs[1][1] == pytest.approx(0.3)    # the default rim: the contact curvature radius R_p


def test_wrapped_profile_shrinks_its_default_rim_only_where_it_must():
    assert shapes.wrapped_profile(0.4, "outside", 0.3)[0][1][1] < 0.4    # the rim R_p leaves a gap
    assert shapes.wrapped_profile(0.4, "inside", 0.9)[0][1][1] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="use a smaller fillet"):
        shapes.wrapped_profile(0.4, "outside", 0.5, fillet=0.4)
    with pytest.raises(ValueError, match="side"):
        shapes.wrapped_profile(0.3, "above", 0.5)
    with pytest.raises(ValueError, match=r"chi must lie in \(0, 1\)"):
        shapes.wrapped_profile(0.3, "outside", 1.0)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_wrapped_vesicle_has_the_icosphere_vertex_count_and_its_chi(side):
    import jax.numpy as jnp

    from jaxvesicle import energies
    from jaxvesicle.checks import check_particles

    m, c = shapes.wrapped_vesicle(3, 0.3, side, 0.6)
    mesh.validate_mesh(m.vertices, m.faces)
    assert m.n_vertices == mesh.icosphere(3).n_vertices
    q = remesh.mesh_quality(m.vertices, m.faces)
    assert q["min_angle_deg"] > 25.0 and abs(q["area"] / (4 * np.pi) - 1) < 2e-5   # measured 2.8e-6, margin 7x
    d = np.linalg.norm(m.vertices - c, axis=1) - 0.3
    _, _, angle, _ = shapes.wrapped_profile(0.3, side, 0.6)
    cap = 2 * np.pi * 0.3 ** 2 * (1 - np.cos(angle)) / (4 * np.pi)    # the cap's share of the area
    # vertices on the particle (d = 0) or in the well's bottom (the contact ring on the rim, d < rho/3)
    # hold the cap's share of the vertices: measured 0.95 of it at level 3, 1.05 at level 4
    in_well = (d < 0.01 / 3).sum() / m.n_vertices
    assert d.min() > -1e-12 and (np.abs(d) < 1e-12).sum() > 10       # a cap of vertices at d = 0 (19)
    assert abs(in_well / cap - 1) < 0.15, (in_well, cap)
    assert check_particles(m.vertices, m.faces, c[None], [0.3], 0.01)[0]["side"] == side
    chi = float(energies.wrapping_fraction(jnp.asarray(m.vertices), jnp.asarray(m.faces), jnp.asarray(c), 0.3,
                                           0.01))
    # the discrete chi of the mesh (the continuum one is bisected): measured 0.6017 outside, 0.6002 inside;
    # margin 5x
    assert abs(chi - 0.6) < 0.008


def test_refine_keeps_the_old_vertices_and_puts_the_new_ones_on_the_sphere():
    # the icosphere's own subdivision: the same faces, the old vertices unchanged; the edge
    # midpoints of a unit sphere sit l^2/8 inside it, the curved points within ~l^4 (they
    # shrink 16x per level where the midpoints shrink 4x)
    errs = []
    for level in (2, 3, 4):
        m = jv.icosphere(level)
        r = mesh.refine(m.vertices, m.faces)
        flat = mesh.refine(m.vertices, m.faces, curved=False)
        assert np.array_equal(r.faces, jv.icosphere(level + 1).faces)
        np.testing.assert_array_equal(r.vertices[:m.n_vertices], m.vertices)
        mesh.validate_mesh(r.vertices, r.faces)
        l2 = np.mean(np.sum((m.vertices[m.faces[:, 0]] - m.vertices[m.faces[:, 1]]) ** 2, axis=1))
        err_flat = np.abs(np.linalg.norm(flat.vertices, axis=1) - 1).max()
        err = np.abs(np.linalg.norm(r.vertices, axis=1) - 1).max()
        assert 0.5 * l2 / 8 < err_flat < 2 * l2 / 8
        errs.append(err)
    assert errs[-1] < 1e-6
    assert errs[0] / errs[1] > 12 and errs[1] / errs[2] > 12, errs


def test_refine_of_an_ellipsoid_is_closer_than_midpoints():
    m = jv.icosphere(3)
    v = m.vertices * np.array([1.3, 1.0, 0.7])
    def off(p):  # the ellipsoid's implicit function at the points, 0 on it
        return np.abs(np.sum((p / np.array([1.3, 1.0, 0.7])) ** 2, axis=1) - 1).max()
    assert off(mesh.refine(v, m.faces).vertices) < 0.2 * off(mesh.refine(v, m.faces, curved=False).vertices)
