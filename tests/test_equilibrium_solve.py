"""Differentiable equilibria (`jaxvesicle.equilibrium`): the fixed point and its derivatives.

Independent numbers: the envelope theorem (the derivative of the equilibrium energy equals the
partial derivative at fixed positions, computed without the solve's reverse rule) and central
finite differences of re-solved equilibria.
"""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import dynamics as D
from jaxvesicle import energies as E
from jaxvesicle import equilibrium as Q
from jaxvesicle.geometry import enclosed_volume, total_area
from jaxvesicle.mesh import icosphere


@pytest.fixture(scope="module")
def free_vesicle():
    """A level-2 ellipsoid relaxing at fixed connectivity with area and volume penalties."""
    m = icosphere(2)
    x0 = jnp.asarray(m.vertices * np.array([1.15, 1.0, 0.85]))
    faces = jnp.asarray(m.faces)
    p = D.make_params(kappa_a=1.0, kappa_v=1.0, V0=0.9 * 4.0 / 3.0 * np.pi)
    t = D.Terms(bending=True, area=True, volume=True)
    return x0, faces, p, t


def _energy_at(xs, faces, p, t, centers=None):
    c = jnp.zeros((0, 3)) if centers is None else centers
    return D.total_energy(xs, c, faces, p, t)


def test_free_vesicle_equilibrium_envelope_theorem_and_finite_differences(free_vesicle):
    """One jitted Jacobian of (E_eq, E_b, v) over every parameter: the E_eq row equals the partial
    derivatives at fixed positions (envelope theorem); the E_b and v rows are checked against
    central differences by the --runslow test below."""
    x0, faces, p, t = free_vesicle
    names = ("kappa_b", "kappa_a", "A0", "kappa_v", "V0")

    def obs(pp):
        xs, info = Q.solve(x0, faces, pp, t, return_info=True)
        a, v = total_area(xs, faces), enclosed_volume(xs, faces)
        return jnp.stack([_energy_at(xs, faces, pp, t), E.bending(xs, faces, pp.kappa_b), E.reduced_volume(a, v)]), \
            (xs, info)

    with warnings.catch_warnings():
        warnings.simplefilter("error", Q.EquilibriumWarning)       # a good solve is not flagged
        jac, (xs, info) = jax.block_until_ready(jax.jit(jax.jacrev(obs, has_aux=True))(p))
    assert bool(info["converged"]) and float(info["max_normal_force_density"]) < 1e-7
    # stationary in the normal coordinates: the gradient along the start's normals vanishes
    n0 = D.compute_geometry(x0, faces).vertex_normal
    g = Q.stationarity(jnp.sum((xs - x0) * n0, -1), x0, jnp.zeros((0, 3)), faces, p, t)
    assert float(jnp.max(jnp.abs(g))) < 1e-8

    fixed = jax.grad(lambda pp: _energy_at(jax.lax.stop_gradient(xs), faces, pp, t))(p)
    for name in names:
        a, b = float(getattr(jac, name)[0]), float(getattr(fixed, name))
        assert a == pytest.approx(b, rel=1e-6, abs=1e-12), name
    eb = float(E.bending(xs, faces, p.kappa_b))
    assert float(jac.kappa_b[0]) == pytest.approx(eb / float(p.kappa_b), rel=1e-6)



@pytest.mark.slow  # two more compiles (~50 s): forward mode and the re-solved equilibria
def test_free_vesicle_forward_mode_and_finite_differences(free_vesicle):
    """jax.jvp gives the jacrev column; E_b and v against central differences of re-solved equilibria."""
    x0, faces, p, t = free_vesicle

    def obs(pp):
        xs = Q.solve(x0, faces, pp, t)
        a, v = total_area(xs, faces), enclosed_volume(xs, faces)
        return jnp.stack([_energy_at(xs, faces, pp, t), E.bending(xs, faces, pp.kappa_b), E.reduced_volume(a, v)])

    jac = jax.jit(jax.jacrev(obs))(p)
    # forward mode (jax.jvp) gives the same column as reverse mode
    zero = jax.tree_util.tree_map(jnp.zeros_like, p)
    _, tan = jax.jit(lambda pp, dp: jax.jvp(obs, (pp,), (dp,)))(
        p, dataclasses.replace(zero, kappa_a=jnp.ones_like(p.kappa_a)))
    np.testing.assert_allclose(np.asarray(tan), np.asarray(jac.kappa_a), rtol=1e-6, atol=1e-12)

    f = jax.jit(obs)
    for name in ("kappa_a", "V0"):
        h = 1e-3 * float(getattr(p, name))
        up = f(dataclasses.replace(p, **{name: getattr(p, name) + h}))
        dn = f(dataclasses.replace(p, **{name: getattr(p, name) - h}))
        fd = np.asarray(up - dn)[1:] / (2 * h)
        np.testing.assert_allclose(np.asarray(getattr(jac, name))[1:], fd, rtol=1e-2, atol=1e-9 * np.max(np.abs(fd)))
    assert abs(float(jac.V0[2])) > 0.1      # the reduced volume follows V0: a derivative that can be wrong


def test_symmetry_modes_are_the_rigid_motions_that_keep_the_particles():
    m = icosphere(1)
    x = jnp.asarray(m.vertices)
    n = D.compute_geometry(x, jnp.asarray(m.faces)).vertex_normal
    for centers, k in ((jnp.zeros((0, 3)), 6), (jnp.array([[0.0, 0.0, 1.3]]), 3),
                       (jnp.array([[0.0, 0.0, 1.3], [1.3, 0.0, 0.0]]), 1), (jnp.eye(3) * 1.3, 0)):
        q = Q.symmetry_modes(x, n, centers)
        assert q.shape == (x.shape[0], k)
        np.testing.assert_allclose(np.asarray(q.T @ q), np.eye(k), atol=1e-12)
    # on the sphere the translations are the normal field's components, rotations are tangential
    q = np.asarray(Q.symmetry_modes(x, n, jnp.zeros((0, 3))))
    np.testing.assert_allclose(np.abs(q[:, :3].T @ np.asarray(n)) @ np.ones(3), np.full(3, np.linalg.norm(
        np.asarray(n)[:, 0])), rtol=0.2)


def test_a_failed_solve_gives_nan_derivatives_with_a_warning(free_vesicle):
    x0, faces, p, t = free_vesicle
    # no FIRE and no Newton steps: the ellipsoid start is not an equilibrium
    loss = lambda pp: _energy_at(Q.solve(x0, faces, pp, t, max_steps=0, newton_steps=0), faces, pp, t)  # noqa: E731
    with pytest.warns(Q.EquilibriumWarning, match="did not reach tol"):
        g = jax.block_until_ready(jax.jit(jax.grad(loss))(p))
    with pytest.warns(Q.EquilibriumWarning, match="last iterate, not an equilibrium"):   # the value says so too
        jax.block_until_ready(jax.jit(lambda pp: Q.solve(x0, faces, pp, t, max_steps=0, newton_steps=0))(p))
    assert np.isnan(float(g.kappa_b)) and np.isnan(float(g.V0))
    # the reverse rule as a function reports its residual: one CG iteration is not enough
    xbar = jnp.asarray(np.random.default_rng(0).normal(size=x0.shape))
    adj = jax.jit(lambda xb, n: Q.adjoint(x0, x0, faces, p, t, xb, linear_maxiter=n)[1], static_argnums=1)
    assert float(adj(xbar, 1)) > 1e-3
    assert float(adj(xbar, 3000)) < Q.RESIDUAL_SLACK * Q.SolveOptions().linear_tol
    # a cotangent that is a rigid translation (n . (1, 1, 1) on every vertex) has no adjoint to solve
    assert float(adj(jnp.ones_like(x0), 3000)) == 0.0


def test_solve_checks_what_it_is_given(free_vesicle):
    x0, faces, p, t = free_vesicle
    with pytest.raises(ValueError, match="x0 must be a \\(V, 3\\)"):
        Q.solve(x0[:, :2], faces, p, t)
    with pytest.raises(ValueError, match="faces must be an \\(F, 3\\) integer"):
        Q.solve(x0, faces.astype(jnp.float64), p, t)
    with pytest.raises(ValueError, match="centers must be \\(1, 3\\)"):
        Q.solve(x0, faces, p, D.Terms(n_particles=1))
    with pytest.raises(ValueError, match="body frame"):
        Q.solve(x0, faces, p, D.Terms(n_particles=1, frame="space"), centers=jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="symmetry must be one of"):
        Q.solve(x0, faces, p, t, symmetry="rotations")


@pytest.fixture(scope="module")
def wrapped_window():
    """R_p = 0.3 outside, chi* = 0.5, level 3: the wrapped start of the umbrella windows."""
    from jaxvesicle import engine, umbrella

    b = umbrella.single_particle_windows([0.5], radius=0.3, side="outside", level=3, force_mode="autodiff",
                                         adhesion_rule="quad4", normal_forces=True)
    return b.state.x[0], jnp.asarray(b.faces[0]), b.state.centers[0], engine.window(b.params, 0), b.terms


@pytest.mark.slow  # ~45 s of compiling; the free-vesicle test checks the envelope theorem for every modulus
def test_a_window_equilibrium_obeys_the_envelope_theorem_in_u_and_kappa_b(wrapped_window):
    """dE_eq/dU = E_ad/U and dE_eq/dkappa_b = E_b/kappa_b (E_eq = E_total + E_bias at equilibrium)."""
    x0, faces, c, p, t = wrapped_window

    def e_eq(pp):
        xs, info = Q.solve(x0, faces, pp, t, centers=c, return_info=True)
        return D.total_energy(xs, c, faces, pp, t), (xs, info)

    g, (xs, info) = jax.jit(jax.grad(e_eq, has_aux=True))(p)
    assert bool(info["converged"])
    e, chi = D.energy_terms(xs, c, faces, p, t)
    assert 0.45 < float(chi[0]) < 0.55          # the bias holds the window near its target
    assert float(g.U[0]) == pytest.approx(float(e[3] / p.U[0]), rel=1e-6)
    assert float(g.kappa_b) == pytest.approx(float(e[0] / p.kappa_b), rel=1e-6)


@pytest.mark.slow
def test_window_derivatives_match_finite_differences_at_level_3(wrapped_window):
    """chi, E_b and the particle's distance from the vesicle's centroid, against central differences of
    re-solved equilibria, for U, kappa_b, R_p and chi*: within 1% (measured 1e-7 .. 1.2e-4)."""
    x0, faces, c, p, t = wrapped_window

    def obs(th):
        pp = dataclasses.replace(p, U=th[0:1], kappa_b=th[1], radius=th[2:3], chi_target=th[3:4])
        xs = Q.solve(x0, faces, pp, t, centers=c)
        e, chi = D.energy_terms(xs, c, faces, pp, t)
        return jnp.stack([chi[0], e[0], jnp.linalg.norm(c[0] - jnp.mean(xs, axis=0))])

    th = jnp.array([float(p.U[0]), float(p.kappa_b), float(p.radius[0]), float(p.chi_target[0])])
    jac = np.asarray(jax.jit(jax.jacrev(obs))(th))
    f = jax.jit(obs)
    for j in range(4):
        h = 1e-3 * float(th[j])
        fd = (np.asarray(f(th.at[j].add(h))) - np.asarray(f(th.at[j].add(-h)))) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, rtol=1e-2)

