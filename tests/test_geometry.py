import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import energies, geometry
from helpers import ellipsoid, perturbed_sphere, sphere


def test_single_triangle_primitives():
    # right isosceles triangle in the xy-plane, CCW seen from +z
    x = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = jnp.array([[0, 1, 2]], dtype=jnp.int32)
    np.testing.assert_allclose(geometry.face_areas(x, f), [0.5])
    np.testing.assert_allclose(geometry.face_normals(x, f), [[0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(geometry.corner_angles(x, f), [[np.pi / 2, np.pi / 4, np.pi / 4]])
    np.testing.assert_allclose(geometry.cotangents(x, f), [[0.0, 1.0, 1.0]], atol=1e-15)
    # right angle is not obtuse: Voronoi shares (1/8)(l^2 cot) = 1/4, 1/8, 1/8
    np.testing.assert_allclose(geometry.vertex_areas(x, f), [0.25, 0.125, 0.125])


def test_obtuse_triangle_mixed_area():
    x = jnp.array([[0.0, 0, 0], [2, 0, 0], [1, 0.2, 0]])  # obtuse at corner 2
    f = jnp.array([[0, 1, 2]], dtype=jnp.int32)
    A = 0.5 * 2 * 0.2
    np.testing.assert_allclose(geometry.vertex_areas(x, f), [A / 4, A / 4, A / 2])


@pytest.mark.parametrize("make", [lambda: sphere(3), lambda: ellipsoid(3), lambda: perturbed_sphere(3)])
def test_vertex_areas_tile_the_surface(make):
    x, f = make()
    np.testing.assert_allclose(jnp.sum(geometry.vertex_areas(x, f)), geometry.total_area(x, f),
                               rtol=1e-13)


@pytest.mark.parametrize("make", [lambda: sphere(3), lambda: ellipsoid(3), lambda: perturbed_sphere(3)])
def test_gauss_bonnet(make):
    x, f = make()
    g = geometry.compute_geometry(x, f)
    np.testing.assert_allclose(jnp.sum(g.G * g.vertex_area), 4 * np.pi, rtol=1e-12)


@pytest.mark.parametrize("radius", [0.5, 1.0, 3.0])
def test_sphere_curvatures(radius):
    x, f = sphere(4, radius)
    g = geometry.compute_geometry(x, f)
    np.testing.assert_allclose(g.H, 1.0 / radius, rtol=2e-5)
    np.testing.assert_allclose(g.G, 1.0 / radius ** 2, rtol=3e-3)
    # angle-weighted normals are radial up to the mesh's irregularity
    np.testing.assert_allclose(jnp.sum(g.vertex_normal * x, 1) / radius, 1.0, rtol=1e-5)
    # volume and area converge to the sphere's
    np.testing.assert_allclose(g.volume, 4 / 3 * np.pi * radius ** 3, rtol=3e-3)
    np.testing.assert_allclose(g.area, 4 * np.pi * radius ** 2, rtol=2e-3)


def test_laplace_beltrami_of_constant_is_zero():
    x, f = perturbed_sphere(3)
    c = jnp.full((x.shape[0],), 3.7)
    assert float(jnp.max(jnp.abs(geometry.laplace_beltrami(c, x, f)))) < 1e-12
    vec = jnp.ones((x.shape[0], 3))
    assert float(jnp.max(jnp.abs(geometry.laplace_beltrami(vec, x, f)))) < 1e-12


def test_laplace_beltrami_of_position_is_minus_K():
    x, f = ellipsoid(3)
    g = geometry.compute_geometry(x, f)
    np.testing.assert_allclose(geometry.laplace_beltrami(x, x, f), -g.K, atol=1e-11)


def test_laplace_beltrami_of_linear_function_on_sphere():
    # z is an l=1 spherical harmonic: Lap z = -2 z / R^2 on the unit sphere
    errs = []
    for level in (3, 4, 5):
        x, f = sphere(level)
        lz = geometry.laplace_beltrami(x[:, 2], x, f)
        errs.append(float(jnp.max(jnp.abs(lz + 2.0 * x[:, 2]))))
    # measured max errors 0.0150, 0.0076, 0.0038: first order in the edge length
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 5e-3 and errs[1] / errs[2] > 1.8


def test_reversing_faces_flips_volume_and_H():
    x, f = ellipsoid(3)
    g = geometry.compute_geometry(x, f)
    gr = geometry.compute_geometry(x, f[:, ::-1])
    np.testing.assert_allclose(gr.volume, -g.volume, rtol=1e-14)
    np.testing.assert_allclose(gr.H, -g.H, rtol=1e-12)
    np.testing.assert_allclose(gr.vertex_normal, -g.vertex_normal, atol=1e-14)


def test_gradients_of_area_and_volume_are_exact():
    x, f = perturbed_sphere(2)
    np.testing.assert_allclose(geometry.area_gradient(x, f), jax.grad(geometry.total_area)(x, f),
                               atol=1e-14)
    np.testing.assert_allclose(geometry.volume_gradient(x, f),
                               jax.grad(geometry.enclosed_volume)(x, f), atol=1e-14)


def test_weighted_area_gradient_is_exact():
    x, f = perturbed_sphere(2, amplitude=0.1)
    g = geometry.compute_geometry(x, f)
    assert bool(jnp.any(g.cot < 0)), "test mesh should contain obtuse faces"
    w = jnp.asarray(np.random.default_rng(3).standard_normal(x.shape[0]))
    ref = jax.grad(lambda y: jnp.sum(w * geometry.vertex_areas(y, f)))(x)
    got = geometry.weighted_area_gradient(w, x, f)
    np.testing.assert_allclose(got, ref, atol=1e-13 * float(jnp.max(jnp.abs(ref))) * 100)


def test_corner_coordinates_are_the_gathered_rows_and_differentiate_as_the_gather():
    """The row gather with a column-wise tangent: the same values and, to first and second order,
    the same derivatives as indexing each coordinate apart (the plain gather, differentiated by JAX)."""
    x, f = perturbed_sphere(2, amplitude=0.1)
    P = geometry.corner_coordinates(x, f)
    rows = np.asarray(x)[np.asarray(f)]
    for k in range(3):
        for c in range(3):
            np.testing.assert_array_equal(P[k][c], rows[:, k, c])
    wts = jnp.asarray(np.random.default_rng(5).standard_normal((3, 3, f.shape[0])))

    def plain(y):
        return tuple(tuple(y[f[:, k], c] for c in range(3)) for k in range(3))

    def score(gather):
        def s(y):
            Q = gather(y, f) if gather is geometry.corner_coordinates else gather(y)
            return sum(jnp.sum(wts[k, c] * jnp.sin(Q[k][c]) * Q[(k + 1) % 3][c]) for k in range(3) for c in range(3))
        return s

    got, ref = score(geometry.corner_coordinates), score(plain)
    np.testing.assert_allclose(jax.grad(got)(x), jax.grad(ref)(x), rtol=1e-13, atol=1e-13)
    t = jnp.asarray(np.random.default_rng(6).standard_normal(x.shape))
    hv = lambda s: jax.jvp(jax.grad(s), (x,), (t,))[1]   # noqa: E731  (forward over reverse: Newton's products)
    np.testing.assert_allclose(hv(got), hv(ref), rtol=1e-12, atol=1e-12)
    batched = jax.vmap(lambda y: geometry.corner_coordinates(y, f)[2][1])(jnp.stack([x, 2.0 * x]))
    np.testing.assert_array_equal(batched[1], 2.0 * rows[:, 2, 1])


def test_geometry_is_jittable_and_float32():
    x, f = sphere(3, dtype=np.float32)
    g = jax.jit(geometry.compute_geometry)(x, f)
    assert g.H.dtype == jnp.float32
    np.testing.assert_allclose(g.H, 1.0, rtol=1e-4)


def test_reduced_volume_of_sphere():
    x, f = sphere(5)
    g = geometry.compute_geometry(x, f)
    np.testing.assert_allclose(energies.reduced_volume(g.area, g.volume), 1.0, rtol=5e-4)   # measured 9.2e-5, margin 5x
