"""The production force path: `dynamics.compute_forces`, the function every step calls.

It must be exactly minus the gradient of `dynamics.total_energy` (the energy the runs report,
bias included) for the membrane (w.r.t. x) and for the particles (w.r.t. the centres: the
Morse reaction times the bias factor, plus the excluded volume), in both force modes; in the
analytic mode without bending, whose eq. (8) is a discretised continuum variation
(tests/test_forces.py measures its distance from -grad E_b).

"relative" is max|f - g| / max|g|; every compared force is checked to be non-trivial.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import energies as E

R_P, RHO = 0.3, 0.01
TOL = 1e-10


def _site(x, theta, phi, depth):
    """A particle centre along the direction (theta, phi), ``R_P - depth`` outside the membrane there."""
    n = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    near = x @ n > np.cos(0.1) * np.linalg.norm(x, axis=1)   # the vertices within 0.1 rad of n
    return (np.mean(np.linalg.norm(x[near], axis=1)) + R_P - depth) * n


def _state(n_particles):
    """A generic level-3 membrane with P particles pressed into it.

    A smoothly deformed icosphere; the particles sit 0.08 into the membrane and the vertices under
    them are moved onto their surfaces at smoothly varying d in [-0.5, 1.5] rho, so that several
    vertices are inside the Morse range of each particle (6 within 2 rho; chi 0.065 and 0.097 by
    the vertex rule, 0.041 and 0.077 by quad4).
    Two particles overlap by 0.050.
    """
    m = jv.icosphere(3)
    v = m.vertices
    th = np.arctan2(np.hypot(v[:, 0], v[:, 1]), v[:, 2])
    ph = np.arctan2(v[:, 1], v[:, 0])
    r = 1 + 0.04 * np.cos(2 * th) + 0.02 * np.sin(th) ** 2 * np.cos(3 * ph) + 0.01 * np.sin(2 * th) * np.sin(ph)
    x = v * r[:, None] * np.array([1.0, 0.95, 1.1])
    sites = [(0.205, 0.5), (0.205, 0.5 + np.pi)][:n_particles]
    c = np.array([_site(x, t, p, 0.08) for t, p in sites])
    for _ in range(3):   # the pushes out of one particle may enter the other: repeat
        for cp in c:
            rel = x - cp
            dist = np.linalg.norm(rel, axis=1)
            inside = dist < R_P + 0.5 * RHO
            d = RHO * (0.5 + np.sin(7.0 * x[inside, 0] + 5.0 * x[inside, 1]))   # in [-0.5, 1.5] rho
            x[inside] = cp + rel[inside] / dist[inside, None] * (R_P + d[:, None])
    return jnp.asarray(x), jnp.asarray(m.faces, jnp.int32), jnp.asarray(c)


def _rel(f, g):
    return float(jnp.max(jnp.abs(f - g)) / jnp.max(jnp.abs(g)))


# every mode x P x bias x frame with the paper's vertex Morse sum (eq. 14); the equilibrium mode's
# triangle quadrature ("quad4") in the space frame (the frame changes nothing in compute_forces)
CASES = [(mode, P, bias, frame, "vertex") for mode in ("autodiff", "analytic") for P in (1, 2)
         for bias in (False, True) for frame in ("body", "space") if frame == "space" or bias]
CASES += [(mode, P, bias, "space", "quad4") for mode in ("autodiff", "analytic") for P in (1, 2)
          for bias in (False, True)]


@pytest.mark.parametrize("mode,n_particles,bias,frame,rule", CASES)
def test_compute_forces_is_minus_grad_of_total_energy(mode, n_particles, bias, frame, rule):
    x, faces, c = _state(n_particles)
    t = D.Terms(bending=mode == "autodiff", area=True, volume=True, n_particles=n_particles, bias=bias,
                excluded_volume=n_particles == 2, frame=frame, force_mode=mode, adhesion_rule=rule)
    p = D.make_params(A0=4 * np.pi * 1.02, kappa_v=2.0, V0=4.1, radius=[R_P] * n_particles, rho=RHO,
                      chi_target=[0.4] * n_particles, k_chi=10.0)
    e, chi = D.energy_terms(x, c, faces, p, t)
    d = np.linalg.norm(np.asarray(x)[None] - np.asarray(c)[:, None], axis=2) - R_P
    # each particle holds several vertices in its Morse range and is partly wrapped
    assert np.all(np.sum(np.abs(d) < 2 * RHO, axis=1) >= 5)
    assert np.all((np.asarray(chi) > 0.03) & (np.asarray(chi) < 0.2)), chi   # vertex 0.065/0.097, quad4 0.041/0.077
    if bias:   # the bias factor is far from 1
        assert float(e[4]) > 0.01
    if n_particles == 2:   # they overlap: the excluded-volume force is not small beside the Morse one
        gap = float(jnp.linalg.norm(c[0] - c[1])) - 2 * R_P
        assert -0.07 < gap < -0.03, gap
        f_ev = -jax.grad(E.excluded_volume)(c, p.radius, p.k_ev)
        assert float(jnp.min(jnp.linalg.norm(f_ev, axis=1))) > 0.3   # measured 0.495 (Morse part ~1-2)

    fx, fc = D.compute_forces(x, c, faces, p, t)
    gx, gc = jax.grad(D.total_energy, argnums=(0, 1))(x, c, faces, p, t)
    gx, gc = -gx, -gc
    assert fx.shape == x.shape and fc.shape == c.shape
    assert float(jnp.max(jnp.abs(gx))) > 0.05 and float(jnp.min(jnp.linalg.norm(gc, axis=1))) > 0.05
    print(mode, n_particles, bias, frame, rule, "rel membrane", _rel(fx, gx), "rel particles", _rel(fc, gc))
    assert _rel(fx, gx) < TOL
    assert _rel(fc, gc) < TOL


@pytest.mark.parametrize("mode", ["autodiff", "analytic"])
def test_normal_forces_are_the_projection_of_minus_grad(mode):
    """The equilibrium mode's ``Terms(normal_forces=True)``: the membrane force is
    ``(g_i . n_i) n_i`` of g = -grad E with the angle-weighted vertex normals; particles unprojected."""
    x, faces, c = _state(2)
    kw = dict(bending=mode == "autodiff", area=True, volume=True, n_particles=2, bias=True, excluded_volume=True,
              frame="space", force_mode=mode, adhesion_rule="quad4")
    p = D.make_params(A0=4 * np.pi * 1.02, kappa_v=2.0, V0=4.1, radius=[R_P] * 2, rho=RHO, chi_target=[0.4] * 2)
    fx, fc = D.compute_forces(x, c, faces, p, D.Terms(normal_forces=True, **kw))
    gx, gc = jax.grad(D.total_energy, argnums=(0, 1))(x, c, faces, p, D.Terms(**kw))
    n = jv.compute_geometry(x, faces).vertex_normal
    want = -jnp.sum(gx * n, axis=1, keepdims=True) * n
    tangential = -gx - want
    assert float(jnp.max(jnp.abs(tangential))) > 0.1 * float(jnp.max(jnp.abs(gx)))   # the projection matters
    assert _rel(fx, want) < TOL
    assert _rel(fc, -gc) < TOL


@pytest.mark.slow   # 17-20 s CPU, nearly all of it compiling the autodiff blocks (the 500 steps take < 1 s)
def test_autodiff_forces_drive_relax():
    """The autodiff mode through the whole host loop (`driver.relax`): a level-2 prolate with a free
    particle touching its pole (space frame), forward Euler. Euler on the exact gradient is a descent
    on the total energy, so the energy falls every block."""
    from jaxvesicle import driver

    m = jv.icosphere(2)
    s = D.init_state(m.vertices * np.array([1.0, 1.0, 1.2]), np.array([[0.0, 0.0, 1.5]]))
    t = D.Terms(bending=True, area=True, n_particles=1, frame="space", force_mode="autodiff")
    p = D.make_params(radius=[R_P], dt=0.002)
    r = driver.relax(s, m.faces, p, t, route="euler", block_steps=50, max_steps=500, remesh_every=0)
    assert r.reason == "step budget" and not r.converged and r.last["step"] == 500
    e = np.array([h["E_total"] for h in r.history])
    assert np.all(np.diff(e) < 0), np.diff(e)      # measured: every block -0.018 ... -0.006
    assert e[0] - e[-1] > 0.08                      # measured 0.377 -> 0.278
    assert r.last["chi_0"] > r.history[0]["chi_0"]  # measured 0.0684 -> 0.0733
    assert 1.5 - r.last["center_0"][2] > 2e-4       # the particle moved towards the membrane: measured 5.0e-4


@pytest.mark.slow   # 17-20 s CPU, nearly all compiling (measured: a second identical run takes 0.4 s)
def test_autodiff_forces_drive_umbrella_windows():
    """The autodiff mode through `umbrella.run_windows` (FIRE, remesh every 2 blocks): a level-3 window
    started wrapped at its chi* = 0.3 is held there by the bias while its energy falls."""
    from jaxvesicle import umbrella

    b = umbrella.single_particle_windows([0.3], radius=R_P, level=3, force_mode="autodiff")
    assert b.terms.force_mode == "autodiff"
    rows = []
    o = umbrella.run_windows(b, route="fire", block_steps=50, max_steps=300, remesh_every=2,
                             callback=rows.append)[0]
    assert o["status"] == "step budget" and not o["converged"] and o["steps"] == 300
    assert abs(o["chi"] - 0.3) < 0.03, o["chi"]   # measured 0.318-0.326 over the 6 blocks
    e = [float(r["energies"][0, 6] + r["energies"][0, 4]) for r in rows]   # biased energy by block
    assert len(rows) == 6 and e[-1] < e[0] - 0.01, e   # measured 0.2390 -> 0.2154
    assert np.all(np.isfinite(o["x"]))
