"""The fast paths of the force kernel agree with the reference forms to round-off."""
import jax
import jax.numpy as jnp
import numpy as np

from jaxvesicle import energies, forces, geometry
from helpers import perturbed_sphere


def test_corner_angle_matches_atan2_to_round_off():
    rng = np.random.default_rng(5)
    n = 20000
    y = np.abs(rng.standard_normal(n)) * 10.0 ** rng.uniform(-8, 3, n)
    x = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 3, n)
    # switch points of the reductions and the extremes
    y[:8] = [1.0, 1.0, 1.0, 1.0, 1.0, 1e-300, 1.0, 3.0]
    x[:8] = [1.0, -1.0, 0.0, 0.41421356237309503, -0.41421356237309503, 1.0, -1e-20, -3.0 + 1e-15]
    ref = np.arctan2(y, x)
    got = np.asarray(jax.jit(geometry.atan2_nonnegative)(jnp.asarray(y), jnp.asarray(x)))
    assert np.all(np.abs(got - ref) <= 4 * np.spacing(ref)), np.max(np.abs(got - ref) / np.spacing(ref))


def test_corner_angle_keeps_float32():
    y = jnp.asarray([1.0, 2.0], jnp.float32)
    x = jnp.asarray([-1.0, 0.5], jnp.float32)
    got = geometry.atan2_nonnegative(y, x)
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, np.arctan2(np.asarray(y), np.asarray(x)), rtol=1e-6)


def test_fused_membrane_forces_equal_the_sum_of_the_terms():
    x, f = perturbed_sphere(3, amplitude=0.1)
    g = geometry.compute_geometry(x, f)
    assert bool(jnp.any(g.cot < 0)), "test mesh should contain obtuse faces"
    c, R, U, rho = jnp.asarray([0.0, 0.0, 1.2]), 0.3, 0.2, 0.05
    rhat, dist = forces.unit_vectors(x, c)
    w = energies.morse(dist - R, U, rho)
    got = forces.membrane_from_geometry(g, x, f, kappa_b=0.01, H0=0.3, kappa_a=1.0, A0=12.0,
                                        kappa_v=2.0, V0=4.0, area_weights=w)
    ref = (forces.bending_from_geometry(g, f, 0.01, 0.3) + forces.area_from_geometry(g, 1.0, 12.0)
           + forces.volume_from_geometry(g, f, 2.0, 4.0) - geometry.weighted_area_gradient(w, x, f))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(ref))))
    # each term alone
    for kw, one in ((dict(kappa_b=0.01, H0=0.3), forces.bending_from_geometry(g, f, 0.01, 0.3)),
                    (dict(kappa_a=1.0, A0=12.0), forces.area_from_geometry(g, 1.0, 12.0)),
                    (dict(kappa_v=2.0, V0=4.0), forces.volume_from_geometry(g, f, 2.0, 4.0)),
                    (dict(area_weights=w), -geometry.weighted_area_gradient(w, x, f))):
        np.testing.assert_allclose(forces.membrane_from_geometry(g, x, f, **kw), one, rtol=0,
                                   atol=1e-13 * float(jnp.max(jnp.abs(one))))


def test_corner_angle_of_a_collapsed_corner_is_atan2s_zero():
    y = jnp.asarray([0.0, 0.0, 0.0])
    x = jnp.asarray([0.0, 2.0, -2.0])
    np.testing.assert_array_equal(np.asarray(geometry.atan2_nonnegative(y, x)), np.arctan2([0.0] * 3, [0.0, 2.0, -2.0]))


def test_fast_corner_angle_equals_atan2():
    # restored from tests/test_speed_accuracy.py (7a8f32c): values, gradients and float32
    r = np.random.default_rng(0)
    y = np.abs(r.standard_normal(20000)) * 10.0 ** r.uniform(-8, 2, 20000)
    x = r.standard_normal(20000) * 10.0 ** r.uniform(-8, 2, 20000)
    y = np.concatenate([y, [0.0, 0.0, 1.0, 0.0, 1e-300, 1.0, 1.0]])
    x = np.concatenate([x, [0.0, 1.0, 0.0, -1.0, -1.0, 1.0, -1.0]])
    got = np.asarray(geometry.atan2_nonnegative(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got, np.arctan2(y, x), rtol=1e-15, atol=5e-16)
    g = jax.grad(geometry.atan2_nonnegative, argnums=(0, 1))
    for yy, xx in ((0.3, 0.7), (0.3, -0.7), (2.0, 0.1), (0.01, -3.0)):
        np.testing.assert_allclose(g(yy, xx), jax.grad(jnp.arctan2, argnums=(0, 1))(yy, xx), rtol=1e-13)
    f32 = geometry.atan2_nonnegative(jnp.asarray(y[:-7], jnp.float32), jnp.asarray(x[:-7], jnp.float32))
    assert f32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(f32, np.float64), np.arctan2(y[:-7], x[:-7]), atol=1e-6)


def test_standalone_geometry_functions_equal_the_kernel_exactly():
    # one formula per quantity: the standalone functions use the kernel's per-face code
    x, f = perturbed_sphere(3)
    x, f = jnp.asarray(x), jnp.asarray(f)
    g = geometry.compute_geometry(x, f)
    np.testing.assert_array_equal(np.asarray(geometry.vertex_areas(x, f)), np.asarray(g.vertex_area))
    np.testing.assert_array_equal(np.asarray(geometry.enclosed_volume(x, f)), np.asarray(g.volume))
    lap_x = geometry.cot_laplacian_apply(x, f, g.cot)           # sum (cot a + cot b)(x_j - x_i)
    np.testing.assert_allclose(np.asarray(-lap_x / (2 * g.vertex_area[:, None])), np.asarray(g.K), rtol=1e-12, atol=1e-12)
