"""`dynamics.Terms.tangential_drift`: the vertices move, within the jitted steps, along their tangent
planes to the remesher's averaging target, and nothing else changes (issue 19, the two-particle
windows)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import dynamics as D
from jaxvesicle import geometry as G
from jaxvesicle import remesh as R
from jaxvesicle import umbrella as U
from jaxvesicle.config import LandscapeConfig
from jaxvesicle.mesh import icosphere


def _rough_sphere(level=3, seed=0):
    m = icosphere(level)
    rng = np.random.default_rng(seed)
    x = np.asarray(m.vertices) * (1.0 + 0.05 * rng.standard_normal((len(m.vertices), 1)))
    return x + 0.02 * rng.standard_normal(x.shape), np.asarray(m.faces)


def _area_weighted_normals(x, f):
    cr = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    n = np.zeros_like(x)
    np.add.at(n, f.reshape(-1), np.repeat(cr, 3, axis=0))
    return n / np.linalg.norm(n, axis=1)[:, None]


def test_averaging_drift_is_the_remeshers_tangential_averaging_move():
    """With the remesher's own (area-weighted) normals the jitted drift is the host averaging's move
    (`remesh.vertex_averaging`, mode "tangential", relax 1) to round-off, and it is tangential."""
    x, f = _rough_sphere()
    want = R.vertex_averaging(x, f, mode="tangential") - x
    n = _area_weighted_normals(x, f)
    got = np.asarray(D.averaging_drift(jnp.asarray(x), jnp.asarray(f), jnp.asarray(n)))
    assert np.max(np.abs(want)) > 1e-2                     # the rough mesh is far from the averaging's fixed point
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    assert np.max(np.abs(np.sum(got * n, axis=1))) < 1e-14


def _window_state():
    b = U.single_particle_windows([0.5], radius=0.3, level=3, adhesion_rule="quad4", normal_forces=True,
                                  force_mode="autodiff")
    x = jnp.asarray(np.asarray(b.state.x)[0] + 0.003 * np.random.default_rng(1).standard_normal(
        np.asarray(b.state.x)[0].shape))
    return b, x, jnp.asarray(np.asarray(b.faces)[0]), jnp.asarray(np.asarray(b.state.centers)[0])


def test_the_drift_adds_a_tangential_force_and_leaves_the_normal_forces_alone():
    """f(drift k) - f(no drift) = gamma k P_t (c_i - x_i) with the vertex normal the equilibrium test
    uses, so f . n (and the test) is the same to round-off; the particle forces are the same."""
    b, x, f, c = _window_state()
    p = D.make_params(radius=[0.3], rho=0.01, chi_target=[0.5], gamma=2.0)
    t0 = b.terms
    k = 0.7
    forces = jax.jit(D.compute_forces, static_argnames=("t",))   # one compile each, not op by op
    fx0, fc0 = forces(x, c, f, p, t=t0)
    fx1, fc1 = forces(x, c, f, p, t=dataclasses.replace(t0, tangential_drift=k))
    n = G.compute_geometry(x, f).vertex_normal
    extra = np.asarray(fx1 - fx0)
    want = 2.0 * k * np.asarray(D.averaging_drift(x, f, n))
    assert np.max(np.abs(want)) > 1e-4
    np.testing.assert_allclose(extra, want, rtol=0, atol=1e-14)
    normal0, normal1 = (np.sum(np.asarray(a) * np.asarray(n), axis=1) for a in (fx0, fx1))
    np.testing.assert_allclose(normal1, normal0, rtol=0, atol=1e-13 * np.max(np.abs(normal0)))
    np.testing.assert_array_equal(np.asarray(fc1), np.asarray(fc0))


def test_the_drift_takes_the_mesh_to_the_averaging_fixed_point_between_remeshes():
    """Without remeshing (remesh_every=0) the normal forces alone leave a rough mesh's tangential
    placement where it is; with the drift the remesher's averaging has almost nothing left to do.
    A single-vertex tangential error decays like exp(-2/3 k t) (the vertex itself carries a third of
    the weight of its faces' centroids); 400 FIRE steps at dt >= 0.01 give k t >= 4 at k = 1."""
    b, x, f, c = _window_state()
    b = dataclasses.replace(b, state=dataclasses.replace(b.state, x=x[None]))

    def left(terms):
        bb = dataclasses.replace(b, terms=terms)
        r = U.run_windows(bb, route="fire", max_steps=400, block_steps=100, remesh_every=0, e_tol=0.0)[0]
        xr, fr = np.asarray(r["x"]), np.asarray(r["faces"])
        assert r["remeshes"] == 0 and not str(r["status"]).startswith("diverged")
        return np.max(np.linalg.norm(R.vertex_averaging(xr, fr, mode="tangential") - xr, axis=1))

    start = np.max(np.linalg.norm(R.vertex_averaging(np.asarray(x), np.asarray(f), mode="tangential")
                                  - np.asarray(x), axis=1))
    without = left(b.terms)
    with_drift = left(dataclasses.replace(b.terms, tangential_drift=1.0))
    assert without > 0.5 * start                           # normal motion does not place the vertices
    assert with_drift < 0.1 * without


def test_bad_drift_settings_are_refused():
    with pytest.raises(ValueError, match="tangential_drift must be a finite rate"):
        D.Terms(normal_forces=True, tangential_drift=-1.0)
    with pytest.raises(ValueError, match="needs normal_forces"):
        D.Terms(normal_forces=False, tangential_drift=0.5)
    with pytest.raises(ValueError, match="tangential_drift must be a rate"):
        LandscapeConfig(particles=2, tangential_drift=float("nan"))
    with pytest.raises(ValueError, match="even mesh only"):
        LandscapeConfig(tangential_drift=0.3)             # one particle: graded by default
    with pytest.raises(ValueError, match="needs the normal forces"):
        LandscapeConfig(preset="paper", tangential_drift=0.3)
    assert LandscapeConfig(particles=2, tangential_drift=0.3).tangential_drift == 0.3
    assert LandscapeConfig(grading=0, tangential_drift=1).tangential_drift == 1.0
    b = U.single_particle_windows([0.5], level=2, adhesion_rule="quad4", normal_forces=True, tangential_drift=0.3)
    with pytest.raises(ValueError, match="not offered with a graded mesh"):
        U.run_windows(b, max_steps=100, grading=R.Grading(2.0, 0.15))
