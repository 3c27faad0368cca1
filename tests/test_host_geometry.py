import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import geometry, host_geometry as HG


def test_area_and_volume_match_the_jitted_geometry_and_flip_with_the_orientation():
    m = jv.icosphere(3)
    x, f = m.vertices * np.array([1.0, 1.0, 0.7]), m.faces
    assert HG.total_area(x, f) == pytest.approx(float(geometry.total_area(x, f)), rel=1e-13)
    assert HG.enclosed_volume(x, f) == pytest.approx(float(geometry.enclosed_volume(x, f)), rel=1e-13)
    assert HG.enclosed_volume(x, f[:, ::-1]) == pytest.approx(-HG.enclosed_volume(x, f), rel=1e-15)
    assert 0.99 < HG.reduced_volume(m.vertices, f) <= 1.0 and HG.reduced_volume(x, f) < 0.99


def test_array_checks_name_the_bad_value():
    v = jv.icosphere(1).vertices
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\), got \(42, 2\)"):
        HG.check_vertices(v[:, :2])
    with pytest.raises(ValueError, match="vertices must be a float array"):
        HG.check_vertices(v.astype(int))
    with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
        HG.check_faces(np.zeros((4, 2), int))
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 41\], got min 0, max 42"):
        HG.check_faces([[0, 1, 42]], 42)
    with pytest.raises(ValueError, match="indices must be >= 0"):
        HG.check_faces([[0, 1, -1]])
    assert HG.check_faces(np.array([[0, 1, 2]], np.int32)).dtype == np.int64


def test_a_ray_from_the_centre_crosses_a_sphere_once_at_its_radius():
    m = jv.icosphere(3)
    t, ids, bary = HG.ray_crossings(m.vertices, m.faces, np.zeros(3), np.array([0.3, 0.2, 1.0]))
    assert t.shape == ids.shape == (1,) and bary.shape == (1, 3)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    p = t[0] * np.array([0.3, 0.2, 1.0])
    np.testing.assert_allclose(p, bary[0] @ m.vertices[m.faces[ids[0]]], atol=1e-12)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_a_site_centre_puts_the_nearest_vertex_at_the_gap(side):
    m = jv.icosphere(3)
    n = np.asarray(geometry.vertex_normals(m.vertices, m.faces))
    c = HG.site_center(m.vertices, m.faces, "top", 0.3, normals=n, side=side, gap=0.01)
    assert HG.nearest_vertex_gap(m.vertices, c, 0.3) == pytest.approx(0.01, abs=1e-12)
    assert (c[2] > 1.0) == (side == "outside")
    assert HG.winding_number(m.vertices, m.faces, c) == pytest.approx(0.0 if side == "outside" else 1.0, abs=1e-9)


def test_site_center_refuses_what_it_cannot_place():
    m = jv.icosphere(2)
    n = np.asarray(geometry.vertex_normals(m.vertices, m.faces))
    with pytest.raises(ValueError, match="site must be one of"):
        HG.site_center(m.vertices, m.faces, "pole", 0.3, normals=n)
    with pytest.raises(ValueError, match="needs a direction"):
        HG.site_center(m.vertices, m.faces, "outside", 0.3, normals=n)


def test_closest_points_on_triangles_against_a_dense_sampling():
    rng = np.random.default_rng(3)
    n = 200
    a, b, c = (rng.normal(size=(n, 3)) for _ in range(3))
    p = 2 * rng.normal(size=(n, 3))    # points off the triangles, in every Voronoi region
    q = HG.closest_points_on_triangles(p, a, b, c)
    # every point of the triangle on a fine barycentric grid is at least as far
    s = np.linspace(0, 1, 81)
    u, w = np.meshgrid(s, s)
    keep = u + w <= 1
    u, w = u[keep], w[keep]
    grid = a[:, None] + u[None, :, None] * (b - a)[:, None] + w[None, :, None] * (c - a)[:, None]
    d_grid = np.linalg.norm(grid - p[:, None], axis=2).min(axis=1)
    d = np.linalg.norm(q - p, axis=1)
    assert (d <= d_grid + 1e-12).all()
    assert (d_grid - d).max() < 0.05          # the grid's spacing bounds how much closer q can be
    # q lies in the triangle: non-negative barycentric coordinates summing to one
    m = np.stack([b - a, c - a], axis=2)
    for k in range(n):
        coef, *_ = np.linalg.lstsq(m[k], (q - a)[k], rcond=None)
        assert coef.min() >= -1e-9 and coef.sum() <= 1 + 1e-9
        np.testing.assert_allclose(a[k] + m[k] @ coef, q[k], atol=1e-9)


def test_closest_points_on_mesh_matches_the_exhaustive_distance():
    m = jv.icosphere(2)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    p *= (1 + 0.05 * rng.normal(size=(50, 1))) / np.linalg.norm(p, axis=1, keepdims=True)
    q = HG.closest_points_on_mesh(p, m.vertices, m.faces)
    for pk, qk in zip(p, q):
        assert np.linalg.norm(qk - pk) == pytest.approx(HG.point_surface_distance(m.vertices, m.faces, pk),
                                                        abs=1e-12)
    np.testing.assert_allclose(HG.closest_points_on_mesh(m.vertices, m.vertices, m.faces), m.vertices, atol=1e-12)
    with pytest.raises(ValueError, match="candidates"):
        HG.closest_points_on_mesh(p, m.vertices, m.faces, candidates=0)
