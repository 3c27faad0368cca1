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
