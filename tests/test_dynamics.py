import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import driver, dynamics as D, energies, integrators as I, remesh, umbrella as U


def _ellipsoid_state(level, aspect=1.3):
    m = jv.icosphere(level)
    return D.init_state(m.vertices * np.array([1.0, 1.0, aspect])), m.faces


def test_euler_block_is_eq18():
    s, f = _ellipsoid_state(2)
    t = D.Terms()
    p = D.make_params(dt=0.005)
    fx, _ = D.compute_forces(s.x, s.centers, jnp.asarray(f), p, t)
    s1, _ = I.run_block(s, f, p, integrator=I.EULER, n_steps=1, terms=t)
    np.testing.assert_allclose(s1.x, s.x + 0.005 * fx / 1.0, rtol=1e-14, atol=1e-16)
    assert int(s1.step) == 1 and float(s1.time) == pytest.approx(0.005)


def test_ellipsoid_relaxes_with_monotone_energy():
    s, f = _ellipsoid_state(2)
    t = D.Terms(bending=True, area=True)
    p = D.make_params()
    res = driver.relax(s, f, p, t, block_steps=200, max_steps=6000, remesh_every=0, e_tol=0.0)
    e = np.array([r["E_total"] for r in res.history])
    assert np.all(np.diff(e) <= 1e-12 * abs(e[0])), "energy increased between blocks"
    x = np.asarray(res.state.x)
    ext = np.ptp(x, axis=0)
    assert ext[2] / ext[0] < 1.3 - 0.05  # aspect shrinks towards 1
    assert res.history[-1]["E_bending"] < res.history[0]["E_bending"]


def test_fire_and_euler_reach_the_same_sphere():
    s, f = _ellipsoid_state(2, 1.15)
    t = D.Terms(bending=True, area=True)
    p = D.make_params()
    fire = driver.relax(s, f, p, t, route="fire", max_steps=5000, remesh_every=0, f_tol=1e-4, e_tol=1e-6)
    assert fire.converged
    eul = driver.relax(s, f, p, t, route="euler", block_steps=500, max_steps=40000, remesh_every=0,
                       f_tol=1e-4, e_tol=1e-6)
    assert fire.last["step"] * 5 < eul.last["step"]
    np.testing.assert_allclose(fire.last["E_total"], eul.last["E_total"], rtol=4e-5)   # measured 7.9e-6, margin 5x


COLLAPSED_FIRE = I.Fire(dt_max_factor=1e-9, f_dec=1e-9)
"""FIRE whose step falls to 1e-11 at once and stays there: a stall, as at a discontinuity of
the force field (the first step has zero power, which FIRE treats as uphill: dt * f_dec).
(In umbrella windows the step collapses by itself, measured down to 5e-9; docs/numerics.md: "FIRE stalls
at the contact line".)"""


def test_fire_that_stalls_is_not_converged():
    s, f = _ellipsoid_state(2, 1.15)
    t = D.Terms(bending=True, area=True)
    p = D.make_params()
    assert I.FIRE.stalled(0.099, 10, 0.1) and not I.FIRE.stalled(0.1, 10, 0.1)
    assert driver.FIRE_STALL_FRACTION == I.FIRE.stall_fraction == 0.1
    assert I.Fire(stall_fraction=0.5).stalled(0.4, 10, 0.1)        # the threshold is the object's
    r = driver.relax(s, f, p, t, route=COLLAPSED_FIRE, block_steps=7, max_steps=700, remesh_every=0,
                     f_tol=np.inf)
    assert r.history[-1]["time"] <= 1.01e-11 * 7 * len(r.history)   # the step stayed at 1e-9 dt
    assert r.history[-1]["energy_rate"] < driver.DEFAULT_E_TOL  # the energy test alone would pass
    assert r.reason == "stalled" and not r.converged
    # Euler has no such state: the same settings converge or run out of steps
    e = driver.relax(s, f, p, t, route="euler", block_steps=7, max_steps=70, remesh_every=0, f_tol=np.inf)
    assert e.reason in ("converged", "step budget")


def test_remesh_does_not_retrace():
    s, f = _ellipsoid_state(2, 1.5)
    t = D.Terms(bending=True, area=True)
    p = D.make_params()
    I.run_block(s, f, p, integrator=I.EULER, n_steps=3, terms=t)
    before = I.run_block._cache_size()
    x, f2, info = remesh.regularize(np.asarray(s.x), f)
    s2 = D.State(x=jnp.asarray(x), centers=s.centers, step=s.step, time=s.time)
    p2 = D.make_params(kappa_b=0.02, dt=0.005)  # new parameter values, same shapes
    I.run_block(s2, f2, p2, integrator=I.EULER, n_steps=3, terms=t)
    assert I.run_block._cache_size() == before


def test_divergence_is_reported_with_last_good_state():
    s, f = _ellipsoid_state(2)
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=50.0)
    with pytest.raises(driver.DivergenceError, match=r"diverged in block 0 .*smaller dt") as exc:
        driver.relax(s, f, p, t, block_steps=50, max_steps=500)
    err = exc.value
    assert bool(jnp.all(jnp.isfinite(err.state.x)))
    assert err.block == 0


def test_nan_step_is_named():
    s, f = _ellipsoid_state(2)
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=1e6)
    s1, st = I.run_block(s, f, p, integrator=I.EULER, n_steps=20, terms=t)
    assert int(st.first_bad_step) > 0
    assert bool(jnp.all(jnp.isfinite(s1.x)))


def test_body_frame_particle_is_fixed_space_frame_moves():
    m = jv.icosphere(2)
    c0 = np.array([[0.0, 0.0, 1.29]])
    for frame, moves in (("body", False), ("space", True)):
        t = D.Terms(n_particles=1, frame=frame)
        p = D.make_params(radius=[0.3])
        s = D.init_state(m.vertices, c0)
        s1, st = I.run_block(s, m.faces, p, integrator=I.EULER, n_steps=20, terms=t)
        moved = float(jnp.max(jnp.abs(s1.centers - c0)))
        assert (moved > 0) == moves
        assert float(st.chi[0]) > 0


def test_bias_pulls_chi_towards_target():
    m = jv.icosphere(3)
    c0 = np.array([[0.0, 0.0, 1.3]])
    t_free = D.Terms(n_particles=1)
    t_bias = D.Terms(n_particles=1, bias=True)
    p = D.make_params(radius=[0.3], chi_target=0.3, k_chi=1.0)
    s = D.init_state(m.vertices, c0)
    s_free, st_free = I.run_block(s, m.faces, p, integrator=I.EULER, n_steps=300, terms=t_free)
    s_bias, st_bias = I.run_block(s, m.faces, p, integrator=I.EULER, n_steps=300, terms=t_bias)
    assert float(st_bias.chi[0]) > float(st_free.chi[0])


def test_terms_compile_only_what_is_used():
    assert D.Terms().names() == ("bending", "area")
    assert D.Terms(volume=True, n_particles=2, bias=True, excluded_volume=True).names() == (
        "bending", "area", "volume", "adhesion", "bias", "excluded_volume")
    with pytest.raises(ValueError, match="needs at least two particles"):
        D.Terms(n_particles=1, excluded_volume=True)
    with pytest.raises(ValueError, match="frame must be"):
        D.Terms(frame="lab")


@pytest.mark.parametrize("kw,msg", [
    (dict(dt=0.0), "dt must be positive"), (dict(kappa_b=-1.0), "kappa_b must be positive"),
    (dict(gamma=0.0), "gamma must be positive"), (dict(radius=[-0.3]), "radius must be positive"),
    (dict(radius=[0.3], rho=0.0), "rho must be positive"),
    (dict(radius=[0.3], chi_target=1.0), r"chi\* must lie in \(0, 1\)"),
    (dict(radius=[0.3], chi_target=0.0), r"chi\* must lie in \(0, 1\)"),
    (dict(kappa_v=-2.0), "kappa_v must be non-negative"),
])
def test_make_params_rejects_bad_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        D.make_params(**kw)


def test_deflation_reaches_reduced_volume_and_is_biconcave():
    # stiff penalties: Table 1's kappa_a = 1, kappa_v = 2 reach v = 0.703 instead (README, docs/numerics.md)
    res = driver.reduced_volume_vesicle(0.65, level=3, kappa_a=100.0, kappa_v=100.0)
    assert res.converged
    assert abs(res.last["reduced_volume"] - 0.65) / 0.65 < 5e-3   # measured v = 0.65072 (1.1e-3), margin 4.5x
    x = np.asarray(res.state.x)
    r = np.hypot(x[:, 0], x[:, 1])
    centre = np.ptp(x[r < 0.25, 2])
    rim = np.ptp(x[:, 2])
    assert centre < 0.8 * rim, "discocyte must be thinner at the centre than at the rim"


def test_table1_penalties_miss_the_target_volume_as_documented():
    res = driver.reduced_volume_vesicle(0.65, level=3)
    assert abs(res.last["reduced_volume"] - 0.703) < 0.002  # the README's 0.703: measured 0.70293


def test_sphere_relaxes_back_to_8pi_kappa():
    res = driver.reduced_volume_vesicle(1.0, level=3, start="sphere")
    eb = res.last["E_bending"] / float(energies.energy_norm(0.01))
    assert abs(eb - 1.0) < 6e-3  # level-3 discretisation: 0.9953 on the icosphere


def test_cli_relax_writes_summary(tmp_path):
    from jaxvesicle.cli import main

    # the default budget (20,000 steps). Euler: FIRE on this 162-vertex mesh makes slivers within a
    # block (the smallest angle swings between 1 and 29 degrees, measured) and folds at step ~9,700
    rc = main(["relax", "--reduced-volume", "0.9", "--level", "2", "--from", "prolate",
               "--out", str(tmp_path), "--quiet", "--kappa-a", "100", "--kappa-v", "100",
               "--route", "euler"])
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["converged"] and s["route"] == "euler" and s["dt"] == 0.01   # measured: 3,300 steps
    assert s["min_angle_deg"] > 20
    for k in ("reduced_volume", "E_bending_norm", "E_total", "area", "volume", "steps", "time",
              "converged", "wall_time_s", "min_angle_deg"):
        assert k in s
    assert abs(s["reduced_volume"] - 0.9) < 0.003   # measured 0.90085, margin 3.5x
    m = jv.load(tmp_path / "final.vtu")
    assert m.n_faces == 320


def test_cli_relax_bad_input(tmp_path, capsys):
    from jaxvesicle.cli import main

    assert main(["relax", "--reduced-volume", "1.5", "--out", str(tmp_path)]) == 2
    assert "--reduced-volume must lie in (0, 1]" in capsys.readouterr().err


def test_relax_validates_the_mesh_first():
    m = jv.icosphere(2)
    s = D.init_state(m.vertices)
    with pytest.raises(ValueError, match="oriented inward"):
        driver.relax(s, m.faces[:, ::-1], D.make_params(), D.Terms(), max_steps=10)


def _folded_sphere_state(level=2):
    """A sphere at rest (dt ~ 0) whose lowest vertex is dragged 1.3 edge lengths across a
    neighbour: 2 inverted triangles that a remesh (vertex averaging) unfolds."""
    from jaxvesicle.mesh import icosphere

    m = icosphere(level)
    x, f = m.vertices.copy(), m.faces
    i = int(np.argmin(x[:, 2]))
    nb = [j for j in np.unique(f[np.any(f == i, axis=1)]) if j != i]
    x[i] = x[i] + 1.3 * (x[nb[0]] - x[i])
    x[i] /= np.linalg.norm(x[i])
    assert D.count_inverted(x, f) == 2
    s = D.State(x=jnp.asarray(x), centers=jnp.zeros((0, 3)), step=jnp.asarray(0), time=jnp.asarray(0.0))
    return s, f


@pytest.mark.parametrize("route", ["euler", "fire"])
def test_relax_repairs_inverted_triangles_by_a_remesh(monkeypatch, route):
    monkeypatch.setattr(driver, "check_mesh_defects", lambda *a, **k: None)  # let the fold in
    s, f = _folded_sphere_state()
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=1e-9)
    r = driver.relax(s, f, p, t, block_steps=5, max_steps=10, remesh_every=0, route=route,
                     repair_inverted=True)
    assert [h["repaired"] for h in r.history] == [1, 0]
    assert D.count_inverted(np.asarray(r.state.x), r.faces) == 0
    with pytest.raises(driver.DivergenceError, match=r"2 triangles inverted\. .*or a coarser mesh"):
        driver.relax(s, f, p, t, block_steps=5, max_steps=10, remesh_every=0, route=route)  # default: off
    monkeypatch.setattr(remesh, "regularize", lambda x, f, **kw: (x, f, {"n_flipped": 0}))
    monkeypatch.setattr(remesh, "vertex_averaging", lambda x, f, **kw: x)   # the local unfold too
    with pytest.raises(driver.DivergenceError, match=r"2 triangles inverted, 2 left after a remesh"):
        driver.relax(s, f, p, t, block_steps=5, max_steps=10, remesh_every=0, route=route,
                     repair_inverted=True)


def test_divergence_advice_with_particles_does_not_suggest_a_coarser_mesh():
    from jaxvesicle import umbrella

    b = umbrella.single_particle_windows([0.3], radius=0.3, level=2)
    s = jax.tree_util.tree_map(lambda a: a[0], b.state)
    p = jax.tree_util.tree_map(lambda a: a[0], b.params)
    p = dataclasses.replace(p, dt=jnp.asarray(1e4))
    with pytest.raises(driver.DivergenceError, match=r"Try a smaller dt \(now 10000\); with particles") as exc:
        driver.relax(s, b.faces[0], p, b.terms, block_steps=20, max_steps=100)
    assert "coarser mesh does not raise it" in str(exc.value)


def test_cli_relax_that_diverges_says_so_and_exits_3(tmp_path, capsys):
    from jaxvesicle.cli import main

    # euler: the default route (precond) caps each move at a fraction of an edge, so it does not blow up
    rc = main(["relax", "--reduced-volume", "0.9", "--level", "2", "--from", "prolate", "--dt", "20",
               "--route", "euler", "--max-steps", "200", "--out", str(tmp_path), "--quiet"])
    assert rc == 3
    err = capsys.readouterr().err
    assert err.startswith("jaxvesicle: diverged in block 0") and "Try a smaller dt (now 20)" in err


# --------------------------------------------------------------------------
# the smoothed (preconditioned) gradient flow, route "precond"


def _dense(apply, n):
    return np.asarray(apply(jnp.eye(n)))


@pytest.mark.parametrize("sweeps,omega", [(1, 0.25), (4, 0.4)])
def test_graph_smoother_is_symmetric_positive_definite(sweeps, omega):
    m = jv.icosphere(1)
    nv = m.vertices.shape[0]
    M = _dense(I.graph_smoother(jnp.asarray(m.faces), nv, sweeps=sweeps, omega=omega), nv)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    lam = np.linalg.eigvalsh(M)
    assert lam.min() > (1 - 2 * omega) ** sweeps - 1e-12 and lam.max() <= 1 + 1e-12
    # the constant field (weighted by sqrt(degree)) is the null space of S: passed unchanged
    deg = np.bincount(m.faces.ravel(), minlength=nv).astype(float)
    np.testing.assert_allclose(M @ np.sqrt(deg), np.sqrt(deg), rtol=1e-13)
    # M = (I - omega S)^sweeps with S the normalised graph Laplacian, built here in numpy
    A = np.zeros((nv, nv))
    for a, b in ((0, 1), (1, 2), (2, 0)):
        A[m.faces[:, a], m.faces[:, b]] = 1.0
    assert np.array_equal(A, A.T)
    S = np.eye(nv) - A / np.sqrt(np.outer(deg, deg))
    np.testing.assert_allclose(M, np.linalg.matrix_power(np.eye(nv) - omega * S, sweeps), atol=1e-14)


def test_graph_smoother_rejects_a_non_definite_omega():
    f = jnp.asarray(jv.icosphere(0).faces)
    for bad in (0.0, 0.5, 0.7):
        with pytest.raises(ValueError, match="omega must lie in"):
            I.graph_smoother(f, 12, omega=bad)
    with pytest.raises(ValueError, match="sweeps"):
        I.graph_smoother(f, 12, sweeps=0)


def test_precond_block_is_x_plus_dt_M_f():
    s, f = _ellipsoid_state(2)
    t = D.Terms()
    p = D.make_params(dt=0.02)
    fj = jnp.asarray(f)
    fx, _ = D.compute_forces(s.x, s.centers, fj, p, t)
    M = I.graph_smoother(fj, s.x.shape[0])
    pc, st = I.run_block(I.PRECOND.init(s, p), f, p, integrator=I.PRECOND, n_steps=1, terms=t)
    s1 = pc.state
    np.testing.assert_allclose(s1.x, s.x + 0.02 * M(fx), rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(pc.v, 0.02 * M(fx), rtol=1e-14, atol=1e-16)
    assert int(s1.step) == 1 and float(s1.time) == pytest.approx(0.02)
    assert int(st.first_bad_step) == -1
    # the second step adds the heavy-ball momentum beta v (default 0.8) to dt M f
    pc2, _ = I.run_block(pc, f, p, integrator=I.PRECOND, n_steps=1, terms=t)
    fx1, _ = D.compute_forces(s1.x, s.centers, fj, p, t)
    np.testing.assert_allclose(pc2.state.x, s1.x + 0.8 * pc.v + 0.02 * M(fx1), rtol=1e-13, atol=1e-16)
    with pytest.raises(ValueError, match="beta"):
        I.SmoothedHeavyBall(beta=1.0)


def test_precond_step_moves_no_vertex_more_than_max_move_edge_lengths():
    s, f = _ellipsoid_state(2, 1.6)
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=100.0)
    x0 = np.asarray(s.x)
    h = remesh.mesh_quality(x0, f)["mean_edge"]                     # every edge once
    s1 = I.run_block(I.PRECOND.init(s, p), f, p, integrator=I.PRECOND, n_steps=1, terms=t)[0].state
    move = np.linalg.norm(np.asarray(s1.x) - x0, axis=1)
    assert move.max() == pytest.approx(0.1 * h, rel=1e-12)          # the limit is active
    assert 0 < float(s1.time) < 100.0                                # and the step h < dt
    fx, _ = D.compute_forces(s.x, s.centers, jnp.asarray(f), p, t)
    z = np.asarray(I.graph_smoother(jnp.asarray(f), x0.shape[0])(fx))
    np.testing.assert_allclose(np.asarray(s1.x), x0 + float(s1.time) * z, rtol=1e-13, atol=1e-15)
    free = I.run_block(I.PRECOND.init(s, p), f, p, integrator=I.SmoothedHeavyBall(max_move=None), n_steps=1, terms=t)[0].state
    np.testing.assert_allclose(np.asarray(free.x), x0 + 100.0 * z, rtol=1e-13, atol=1e-13)   # the full dt


def test_precond_reaches_euler_sphere_at_a_dt_where_euler_diverges():
    s, f = _ellipsoid_state(2, 1.15)
    t = D.Terms(bending=True, area=True)
    kw = dict(remesh_every=0, f_tol=1e-4, e_tol=1e-6, max_steps=20000)
    eul = driver.relax(s, f, D.make_params(dt=0.1), t, route="euler", **kw)
    assert eul.converged
    with pytest.raises(driver.DivergenceError):   # dt = 0.8 without the smoother (measured: step 32)
        driver.relax(s, f, D.make_params(dt=0.8), t, route="euler", **kw)
    pc = driver.relax(s, f, D.make_params(dt=0.8), t, route="precond", **kw)
    # measured: 800 steps against 3700; E_total 8.6e-5 above Euler's (the smoother leaves the
    # mesh-scale tangential modes slower when the convergence test is met)
    assert pc.converged and pc.last["step"] * 4 < eul.last["step"]
    np.testing.assert_allclose(pc.last["E_total"], eul.last["E_total"], rtol=2e-4)
    np.testing.assert_allclose(np.ptp(np.asarray(pc.state.x), axis=0), np.ptp(np.asarray(eul.state.x), axis=0),
                               rtol=1e-3)


def test_relax_remeshes_on_slivers_when_asked(monkeypatch):
    m = jv.icosphere(2)
    s = D.init_state(m.vertices * np.array([1.0, 1.0, 1.4]))
    t = D.Terms(bending=True, area=True)
    kw = dict(block_steps=20, max_steps=100, remesh_every=0, e_tol=0.0)
    calls = []
    real = remesh.regularize
    monkeypatch.setattr(driver.R, "regularize", lambda *a, **k: calls.append(1) or real(*a, **k))
    plain = driver.relax(s, m.faces, D.make_params(), t, **kw)
    assert len(calls) == 0 and plain.last["min_angle_deg"] > 30
    driver.relax(s, m.faces, D.make_params(), t, remesh_min_angle=30.0, **kw)
    assert len(calls) == 0                               # no corner below 30 degrees: no remesh
    driver.relax(s, m.faces, D.make_params(), t, remesh_min_angle=90.0, **kw)
    assert len(calls) == 4                               # every block but the last
    with pytest.raises(ValueError, match="remesh_min_angle"):
        driver.relax(s, m.faces, D.make_params(), t, remesh_min_angle=-1.0, **kw)


def test_precond_refuses_particles_before_compiling():
    b = U.single_particle_windows([0.5], radius=0.3, side="outside", level=1)
    s = jax.tree_util.tree_map(lambda a: a[0], b.state)
    p = jax.tree_util.tree_map(lambda a: a[0], b.params)
    with pytest.raises(ValueError, match="particle-free membranes"):
        driver.relax(s, b.faces[0], p, b.terms, route="precond", max_steps=10)
    with pytest.raises(ValueError, match="particle-free membranes"):
        I.run_block(I.PRECOND.init(s, p), b.faces[0], p, integrator=I.PRECOND, n_steps=1, terms=b.terms)
    with pytest.raises(ValueError, match="for umbrella windows.*loses the contact"):
        U.run_windows(b, route="precond", max_steps=10)


def test_cli_relax_precond_uses_its_own_default_dt(tmp_path):
    from jaxvesicle.cli import main

    # level 3: on level 2 the stiff penalties limit the smoothed flow below dt = 0.05 (docs/numerics.md)
    rc = main(["relax", "--reduced-volume", "0.9", "--level", "3", "--from", "prolate", "--route", "precond",
               "--out", str(tmp_path), "--quiet", "--max-steps", "6000", "--kappa-a", "100", "--kappa-v", "100"])
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["route"] == "precond" and s["dt"] == 0.05
    assert s["converged"] and abs(s["reduced_volume"] - 0.9) < 0.002


@pytest.mark.parametrize("route", ["precond", "fire"])
def test_relax_resumes_from_a_checkpoint_to_the_same_result(route):
    s, f = _ellipsoid_state(2, 1.3)
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=0.02)
    kw = dict(block_steps=50, max_steps=600, remesh_every=3, e_tol=0.0, route=route)
    saved = []
    full = driver.relax(s, f, p, t, checkpoint=saved.append, **kw)
    cut = saved[4]                                   # after block 5 (and its remesh, if any)
    assert ("precond_v" in cut) == (route == "precond") and ("fire_v" in cut) == (route == "fire")
    resumed = driver.relax(s, f, p, t, resume=cut, **kw)
    np.testing.assert_array_equal(np.asarray(resumed.state.x), np.asarray(full.state.x))
    assert resumed.last["E_total"] == full.last["E_total"]


def test_the_distance_bias_is_a_harmonic_spring_between_two_centres():
    """energies.distance_bias = k/2 (|c0 - c1| - d*)^2 (a 3-4-5 triangle: |c0 - c1| = 5), and the
    particle forces of dynamics.compute_forces gain minus its gradient, -k (d - d*) (c0 - c1)/d on
    particle 0 and the opposite on particle 1; E_bias of energy_terms gains the energy."""
    c = jnp.array([[0.0, 0.0, 1.4], [3.0, 4.0, 1.4]])
    assert float(energies.distance_bias(c, 4.0, 2.0)) == pytest.approx(1.0, rel=1e-15)
    m = jv.icosphere(2)
    x = jnp.asarray(m.vertices)
    f = jnp.asarray(m.faces, jnp.int32)
    centers = jnp.array([[0.0, 0.0, 1.3], [1.3, 0.0, 0.0]])
    d = float(np.sqrt(2.0) * 1.3)
    kw = dict(bending=True, area=True, n_particles=2, bias=True, excluded_volume=True)
    p = D.make_params(radius=[0.3, 0.3], chi_target=[0.4, 0.4], k_dist=7.0, dist_target=d - 0.1)
    e_off, _ = D.energy_terms(x, centers, f, p, D.Terms(**kw))
    e_on, _ = D.energy_terms(x, centers, f, p, D.Terms(**kw, distance_bias=True))
    assert float(e_on[4] - e_off[4]) == pytest.approx(0.5 * 7.0 * 0.1 ** 2, rel=1e-12)
    assert float(e_on[6]) == float(e_off[6])       # a bias: E_total leaves it out
    _, fp_off = D.compute_forces(x, centers, f, p, D.Terms(**kw))
    _, fp_on = D.compute_forces(x, centers, f, p, D.Terms(**kw, distance_bias=True))
    u = np.asarray(centers[0] - centers[1]) / d
    np.testing.assert_allclose(np.asarray(fp_on - fp_off), np.stack([-7.0 * 0.1 * u, 7.0 * 0.1 * u]), atol=1e-14)


def test_the_distance_bias_needs_two_particles_and_sane_moduli():
    with pytest.raises(ValueError, match="needs exactly two"):
        D.Terms(n_particles=1, distance_bias=True)
    with pytest.raises(ValueError, match="k_dist must be non-negative"):
        D.make_params(radius=[0.3, 0.3], k_dist=-1.0)
    with pytest.raises(ValueError, match="dist_target must be positive"):
        D.make_params(radius=[0.3, 0.3], dist_target=0.0)
    with pytest.raises(ValueError, match="two particles' centres"):
        energies.distance_bias(jnp.zeros((3, 3)), 1.0, 1.0)


def test_the_tether_is_in_e_bias_and_in_both_force_modes():
    """Terms.tether: energies.tether joins E_bias (not E_total), the exact gradient
    (gradient_energy, the autodiff forces) and the analytic forces alike."""
    from jaxvesicle.geometry import mean_edge_length

    terms, grad_e, forces = D.energy_terms, D.gradient_energy, D.compute_forces

    m = jv.icosphere(2)
    x = jnp.asarray(m.vertices) * jnp.asarray([[1.0, 1.0, 1.15]])    # stretched: edges leave the bounds
    f = jnp.asarray(m.faces, jnp.int32)
    c = jnp.zeros((0, 3))
    lr = float(mean_edge_length(x, f))
    p = D.make_params(k_tether=0.05, tether_min=0.95 * lr, tether_max=1.05 * lr, tether_ref=lr)
    t_off, t_on = D.Terms(), D.Terms(tether=True)
    e_off, _ = terms(x, c, f, p, t=t_off)
    e_on, _ = terms(x, c, f, p, t=t_on)
    et = float(energies.tether(x, f, 0.05, 0.95 * lr, 1.05 * lr, lr))
    assert et > 1e-3 and "tether" in t_on.names()
    assert float(e_on[4] - e_off[4]) == pytest.approx(et, rel=1e-12)
    assert float(e_on[6]) == float(e_off[6])
    assert float(grad_e(x, c, f, p, t=t_on) - grad_e(x, c, f, p, t=t_off)) == pytest.approx(et, rel=1e-10)
    gt = np.asarray(jax.grad(energies.tether)(x, f, 0.05, 0.95 * lr, 1.05 * lr, lr))
    for mode in ("analytic", "autodiff"):
        fo, _ = forces(x, c, f, p, t=D.Terms(force_mode=mode))
        fn, _ = forces(x, c, f, p, t=D.Terms(force_mode=mode, tether=True))
        np.testing.assert_allclose(np.asarray(fn - fo), -gt, atol=1e-12 * np.abs(gt).max())


def test_tether_parameters_are_validated():
    with pytest.raises(ValueError, match="k_tether must be non-negative"):
        D.make_params(k_tether=-1.0)
    with pytest.raises(ValueError, match="tether_ref must be positive"):
        D.make_params(tether_ref=0.0)
    with pytest.raises(ValueError, match="tether_max must exceed tether_min"):
        D.make_params(tether_min=0.2, tether_max=0.1)
