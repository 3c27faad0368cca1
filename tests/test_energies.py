import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import energies, geometry
from helpers import ellipsoid, sphere

KB = 0.01


@pytest.mark.parametrize("radius", [0.5, 1.0, 2.0])
def test_sphere_bending_is_8pi_kappa(radius):
    x, f = sphere(5, radius)
    e = energies.bending(x, f, KB) / energies.energy_norm(KB)
    assert abs(float(e) - 1.0) < 1e-3  # measured 0.99970 at every radius


def test_sphere_bending_converges_with_level():
    errs = [abs(float(energies.bending(*sphere(L), KB) / energies.energy_norm(KB)) - 1) for L in (3, 4, 5)]
    assert errs[0] > errs[1] > errs[2]


def test_gaussian_term_is_topological():
    x, f = ellipsoid(3)
    e0 = energies.bending(x, f, KB)
    e1 = energies.bending(x, f, KB, kappa_G=0.3)
    np.testing.assert_allclose(e1 - e0, 0.3 * 4 * np.pi, rtol=1e-12)


def test_spontaneous_curvature():
    x, f = sphere(4)
    # H = 1 everywhere: E_b = 2 kb (1 - H0)^2 A
    A = geometry.total_area(x, f)
    np.testing.assert_allclose(energies.bending(x, f, KB, H0=1.0), 0.0, atol=2e-11)   # measured 3.2e-12, margin 6x
    # measured rel. 1.75e-6 (H on the level-4 icosphere), margin 6x
    np.testing.assert_allclose(energies.bending(x, f, KB, H0=-1.0), 2 * KB * 4 * A, rtol=1e-5)


def test_area_and_volume_penalties():
    x, f = sphere(3)
    A = geometry.total_area(x, f)
    V = geometry.enclosed_volume(x, f)
    np.testing.assert_allclose(energies.area(x, f, 1.0, A), 0.0, atol=1e-20)
    np.testing.assert_allclose(energies.area(x, f, 2.0, 10.0), 2.0 * (A - 10) ** 2 / 10)
    np.testing.assert_allclose(energies.volume(x, f, 2.0, 3.0), 2.0 * (V - 3) ** 2 / 3)


def test_morse_kernel():
    U, rho = 0.5, 0.01
    assert float(energies.morse(0.0, U, rho)) == pytest.approx(-U)
    assert float(energies.morse_derivative(0.0, U, rho)) == 0.0
    # minimum at d = 0: the derivative changes sign there
    assert float(energies.morse_derivative(-1e-3, U, rho)) < 0 < float(energies.morse_derivative(1e-3, U, rho))
    # derivative agrees with jax.grad, including on the linear continuation
    for d in [-0.3, -0.05, -0.01, 0.0, 0.004, 0.03, 0.5]:
        np.testing.assert_allclose(jax.grad(energies.morse)(d, U, rho),
                                   energies.morse_derivative(d, U, rho), rtol=1e-12, atol=1e-12)
    # continuity at the join
    d0 = energies.MORSE_LINEAR_BELOW * rho
    # measured rel. 4.0e-10 (the slope across the 2e-12 step), margin 5x
    np.testing.assert_allclose(energies.morse(d0 - 1e-12, U, rho), energies.morse(d0 + 1e-12, U, rho),
                               rtol=2e-9)
    assert abs(float(energies.morse(1.0, U, rho))) < 1e-40


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_morse_no_overflow_deep_inside(dtype):
    d = jnp.asarray([-0.5, -0.3, -0.2, 0.0, 0.2], dtype)
    U = jnp.asarray(0.22, dtype)
    rho = jnp.asarray(0.01, dtype)
    for fn in (energies.morse, energies.morse_derivative):
        val = fn(d, U, rho)
        assert val.dtype == dtype
        assert bool(jnp.all(jnp.isfinite(val)))
    g = jax.grad(lambda dd: jnp.sum(energies.morse(dd, U, rho)))(d)
    assert bool(jnp.all(jnp.isfinite(g)))
    # deep inside is strongly repulsive: energy far above the well
    assert float(energies.morse(d[0], U, rho)) > 1e6 * float(U)


def test_wrapping_fraction_full_and_free():
    # the membrane lying on the particle surface: chi -> 1 (the sphere is the particle)
    R = 0.3
    x, f = sphere(5, R)
    c = jnp.zeros(3)
    chi = energies.wrapping_fraction(x, f, c, R, 0.01)
    A = geometry.total_area(x, f)
    np.testing.assert_allclose(chi, A / (4 * np.pi * R ** 2), rtol=1e-10)  # d_i = 0 at every vertex
    assert abs(float(chi) - 1.0) < 1e-3
    # far away: chi = 0
    chi_far = energies.wrapping_fraction(x, f, jnp.array([0.0, 0.0, 5.0]), 0.3, 0.01)
    assert abs(float(chi_far)) < 1e-12
    # adhesion energy is -U * chi * 4 pi R^2
    U = energies.adhesion_strength(2.0, KB, R)
    np.testing.assert_allclose(energies.adhesion(x, f, c, R, U, 0.01), -U * chi * 4 * np.pi * R ** 2,
                               rtol=1e-12)


def test_umbrella_bias_and_excluded_volume():
    assert float(energies.umbrella_bias(0.5, 0.5, 10.0)) == 0.0
    np.testing.assert_allclose(energies.umbrella_bias(0.7, 0.5, 10.0), 0.5 * 10 * 0.04)
    c = jnp.array([[0.0, 0, 0], [0.5, 0, 0], [3.0, 0, 0]])
    r = jnp.array([0.3, 0.3, 0.3])
    # only the first pair overlaps, by 0.1
    np.testing.assert_allclose(energies.excluded_volume(c, r, 100.0), 0.5 * 100 * 0.01, rtol=1e-12)
    g = jax.grad(energies.excluded_volume)(c, r, 100.0)
    np.testing.assert_allclose(-g[0], [-10.0, 0, 0], atol=1e-12)  # force -g pushes 0 away from 1
    assert bool(jnp.all(jnp.isfinite(g)))


def test_parameters_are_traced_not_static():
    x, f = sphere(3)
    traces = []

    @jax.jit
    def total(y, kb, ka, A0, c, U):
        traces.append(1)
        g = geometry.compute_geometry(y, f)
        return (energies.bending_from_geometry(g, kb) + energies.area_from_geometry(g, ka, A0)
                + energies.adhesion_from_geometry(g, y, c, 0.3, U, 0.01))

    for kb in (0.01, 0.02, 0.05):
        for c in ([0, 0, 1.3], [0.0, 0.2, 1.31]):
            total(x, kb, 1.0 + kb, 4 * np.pi, jnp.asarray(c), 0.2 + kb).block_until_ready()
    assert len(traces) == 1


@pytest.mark.parametrize("H0, kappa_G", [(0.0, 0.0), (0.7, 0.0), (-0.4, 0.02)])
def test_the_gradient_form_of_the_bending_energy_is_the_same_function(H0, kappa_G):
    """`bending_for_gradient` (what the autodiff forces differentiate) against `bending`: the same
    value and the same gradient on a rough ellipsoid, with and without H0 and kappa_G (the
    ``lax.cond`` branch); measured: equal to 1e-17 (value) and 6e-17 (gradient, H0 = 0)."""
    x, f = ellipsoid(3, (1.0, 0.8, 0.6))
    x = x + 0.01 * jnp.asarray(np.random.default_rng(0).standard_normal(x.shape))
    ref = lambda y: energies.bending(y, f, 0.01, H0, kappa_G)  # noqa: E731
    new = lambda y: energies.bending_for_gradient(geometry.gradient_geometry(y, f), y, f, 0.01, H0, kappa_G)  # noqa: E731
    assert abs(float(new(x)) - float(ref(x))) <= 1e-14 * abs(float(ref(x)))
    g_ref, g_new = jax.grad(ref)(x), jax.grad(new)(x)
    assert float(jnp.max(jnp.abs(g_new - g_ref))) <= 1e-12 * float(jnp.max(jnp.abs(g_ref)))


def _tether_mesh():
    x, f = sphere(2)
    x = np.asarray(x) + 0.02 * np.random.default_rng(0).normal(size=np.shape(x))
    return jnp.asarray(x), jnp.asarray(f), float(geometry.mean_edge_length(jnp.asarray(x), jnp.asarray(f)))


def test_tether_potential_is_flat_bottomed_and_c1():
    """k_t [(l - l_max)^2 above, (l_min - l)^2 below] / l_ref^2, zero between the bounds, with a
    continuous first derivative (0 at both bounds)."""
    l = jnp.array([0.3, 0.5, 0.8, 1.2, 1.5, 1.9])
    v = energies.tether_potential(l, 2.0, 0.5, 1.5, 0.4)
    np.testing.assert_allclose(np.asarray(v), 2.0 / 0.16 * np.array([0.04, 0, 0, 0, 0, 0.16]), rtol=1e-14, atol=0)
    dv = jax.vmap(jax.grad(energies.tether_potential), in_axes=(0, None, None, None, None))
    np.testing.assert_array_equal(np.asarray(dv(jnp.array([0.5, 1.0, 1.5]), 2.0, 0.5, 1.5, 0.4)), 0.0)
    np.testing.assert_allclose(np.asarray(dv(jnp.array([1.5 + 1e-9, 0.5 - 1e-9]), 2.0, 0.5, 1.5, 0.4)),
                               [2 * 2.0 * 1e-9 / 0.16, -2 * 2.0 * 1e-9 / 0.16], rtol=1e-6)


def test_tether_sums_each_edge_once_and_is_zero_inside_its_bounds():
    from jaxvesicle import remesh

    x, f, lr = _tether_mesh()
    topo = remesh.edge_topology(np.asarray(f), x.shape[0])
    lengths = np.linalg.norm(np.asarray(x)[topo.edges[:, 0]] - np.asarray(x)[topo.edges[:, 1]], axis=1)
    assert lengths.min() < 0.9 * lr and lengths.max() > 1.1 * lr
    args = (0.3, 0.9 * lr, 1.1 * lr, lr)
    want = float(np.sum(energies.tether_potential(jnp.asarray(lengths), *args)))
    assert want > 0
    assert float(energies.tether(x, f, *args)) == pytest.approx(want, rel=1e-13)
    wide = (0.3, 0.99 * lengths.min(), 1.01 * lengths.max(), lr)
    assert float(energies.tether(x, f, *wide)) == 0.0
    assert np.all(np.asarray(jax.grad(energies.tether)(x, f, *wide)) == 0.0)


def test_tether_gradient_matches_finite_differences():
    x, f, lr = _tether_mesh()
    args = (0.3, 0.9 * lr, 1.1 * lr, lr)
    g = np.asarray(jax.grad(energies.tether)(x, f, *args))
    assert np.abs(g).max() > 0.1
    h = 1e-6
    for i, k in [(0, 0), (5, 2), (17, 1), (40, 0)]:
        e = [float(energies.tether(x.at[i, k].add(s * h), f, *args)) for s in (1, -1)]
        assert (e[0] - e[1]) / (2 * h) == pytest.approx(float(g[i, k]), rel=1e-6, abs=1e-9)
