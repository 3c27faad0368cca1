"""The integrators as values and the one host loop (engine.run_loop) under relax and the windows."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import driver, dynamics as D, engine, integrators as I, umbrella as U
from jaxvesicle.engine import Status, WindowStatus


def test_window_status_text_round_trips_and_refuses_junk():
    for s in [WindowStatus(Status.CONVERGED), WindowStatus(Status.STALLED), WindowStatus(Status.STEP_BUDGET),
              WindowStatus(Status.DIVERGED, "NaN/inf at step 113", 2),
              WindowStatus(Status.STOPPED, "particles 1 and 2 in contact (distance 0.61 < 0.64)")]:
        assert WindowStatus.parse(str(s)) == s
    assert str(WindowStatus(Status.DIVERGED, "3 triangles inverted", 7)) == "diverged: 3 triangles inverted (block 7)"
    assert str(WindowStatus(Status.STEP_BUDGET)) == "step budget"
    assert WindowStatus.parse("diverged: x (block 4)").failed and not WindowStatus.parse("stalled").converged
    with pytest.raises(ValueError, match="not a window status"):
        WindowStatus.parse("done")


def test_routes_are_objects_looked_up_in_one_table():
    assert I.route("fire") is I.ROUTES["fire"] is I.FIRE and I.route("euler") is I.EULER
    custom = I.Fire(f_dec=0.4)
    assert I.route(custom) is custom and custom != I.FIRE and hash(custom) != hash(I.FIRE)
    assert I.PARTICLE_ROUTES == ("euler", "fire")
    with pytest.raises(ValueError, match=r"route must be one of \('euler', 'fire', 'precond'\), got 'rk4'"):
        I.route("rk4")
    with pytest.raises(ValueError, match="for umbrella windows, got 'precond'"):
        I.route("precond", particles=True, where="for umbrella windows")
    with pytest.raises(ValueError, match="or an integrator object; .* has no 'init'"):
        I.route(object())
    with pytest.raises(ValueError, match="beta"):
        I.SmoothedHeavyBall(beta=1.0)


def _window_batch(W=3):
    return U.single_particle_windows([0.2, 0.4, 0.6][:W], radius=0.3, level=2, start="touching")


def test_restart_puts_only_the_masked_windows_at_rest():
    b = _window_batch()
    fs = jax.vmap(I.FIRE.init)(b.state, b.params)
    fs = dataclasses.replace(fs, v=jnp.ones_like(fs.v), vc=jnp.ones_like(fs.vc), alpha=jnp.full((3,), 0.05))
    r = I.FIRE.restart(fs, jnp.asarray([True, False, True]))
    np.testing.assert_array_equal(np.asarray(r.v)[[0, 2]], 0.0)
    np.testing.assert_array_equal(np.asarray(r.v)[1], 1.0)
    np.testing.assert_array_equal(np.asarray(r.alpha), [I.FIRE.alpha0, 0.05, I.FIRE.alpha0])
    np.testing.assert_array_equal(np.asarray(r.vc), 1.0)            # the particle velocity is kept
    pc = I.PRECOND.init(jax.tree_util.tree_map(lambda a: a[0], b.state), None)
    pc = dataclasses.replace(pc, v=jnp.ones_like(pc.v))
    assert float(jnp.max(jnp.abs(I.PRECOND.restart(pc, True).v))) == 0.0
    assert I.EULER.restart(b.state, jnp.asarray([True] * 3)) is b.state


@pytest.mark.parametrize("integ", [I.EULER, I.FIRE, I.PRECOND], ids=lambda i: i.name)
def test_carry_to_named_arrays_and_back(integ):
    m = jv.icosphere(1)
    s = D.init_state(m.vertices)
    c = integ.init(s, D.make_params())
    arrays = integ.to_arrays(c)
    assert {"x", "centers", "step", "time"} <= set(arrays)
    back = integ.from_arrays(arrays, c)
    for a, b in zip(jax.tree_util.tree_leaves(c), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.dtype == b.dtype
    if integ is not I.EULER:
        with pytest.raises(ValueError, match=f"not run with route '{integ.name}'"):
            integ.from_arrays(I.EULER.to_arrays(s), c)


def test_a_parameter_sweep_does_not_retrace_the_block():
    m = jv.icosphere(1)
    s, t = D.init_state(m.vertices), D.Terms(bending=True, area=True)
    I.run_block(I.FIRE.init(s, D.make_params()), m.faces, D.make_params(), integrator=I.FIRE, n_steps=3, terms=t)
    before = I.run_block._cache_size()
    for kb in (0.02, 0.03):
        p = D.make_params(kappa_b=kb, dt=0.005)
        I.run_block(I.FIRE.init(s, p), m.faces, p, integrator=I.FIRE, n_steps=3, terms=t)
    assert I.run_block._cache_size() == before


def test_relax_and_a_lone_window_are_the_same_loop():
    """driver.relax (W = 1, unbatched block) and run_windows (W = 1, lax.map) step, ramp and remesh
    a window alike: the same positions after 6 blocks with two remeshes (measured: identical to
    round-off, max |dx| ~ 1e-16)."""
    b = _window_batch(1)
    kw = dict(block_steps=20, max_steps=120, remesh_every=3, e_tol=0.0)
    win = U.run_windows(b, route="fire", ramp=0.1, batching="map", **kw)[0]
    s = jax.tree_util.tree_map(lambda a: a[0], b.state)
    p = jax.tree_util.tree_map(lambda a: a[0], b.params)
    rel = driver.relax(s, b.faces[0], p, b.terms, route="fire", bias_ramp=0.1, f_tol=np.inf, **kw)
    assert win["status"] == rel.reason == "step budget" and win["steps"] == rel.last["step"] == 120
    np.testing.assert_array_equal(win["faces"], rel.faces)
    np.testing.assert_allclose(win["x"], np.asarray(rel.state.x), rtol=0, atol=1e-13)
    assert abs(win["chi"] - rel.last["chi_0"]) < 1e-12


def test_the_averaging_fraction_reaches_the_host_remesh_and_nothing_else():
    """averaging_relax (LoopOptions, run_windows): the blocks before the first remesh are the same
    to the bit, the states after it differ."""
    b = _window_batch(1)
    kw = dict(route="fire", ramp=0.1, batching="map", block_steps=20, max_steps=120, remesh_every=3, e_tol=0.0)
    runs = {}
    for relax in (1.0, 0.5):
        seen = []
        U.run_windows(b, averaging_relax=relax, checkpoint=lambda a, seen=seen: seen.append(np.array(a["x"])), **kw)
        runs[relax] = seen
    np.testing.assert_array_equal(runs[1.0][1], runs[0.5][1])      # block 2: no remesh yet
    assert np.abs(runs[1.0][2] - runs[0.5][2]).max() > 1e-6          # block 3: remeshed differently


def test_window_checkpoints_are_named_arrays():
    seen = []
    U.run_windows(_window_batch(2), route="fire", block_steps=10, max_steps=20, checkpoint=seen.append)
    a = seen[-1]
    assert {"x", "faces", "fire_dt", "fire_v", "stats_energies", "stats_chi", "status", "eff", "n_blocks",
            "integrator"} <= set(a)
    assert not any(k.startswith(("carry_", "stats_0")) for k in a)
    assert a["x"].shape[0] == a["stats_energies"].shape[0] == 2 and a["stats_energies"].shape[1] == 7
    assert str(a["integrator"]) == "fire" and list(a["status"]) == ["step budget"] * 2


def test_loop_options_are_checked_before_anything_compiles():
    for bad, match in [(dict(block_steps=0), "block_steps"), (dict(e_tol=-1.0), "e_tol"),
                       (dict(ramp=0.0), "ramp must be positive"), (dict(min_steps=-2), "min_steps"),
                       (dict(blowup=0.0), "blowup"), (dict(averaging_relax=0.0), "averaging_relax"),
                       (dict(averaging_relax=1.5), "averaging_relax")]:
        with pytest.raises(ValueError, match=match):
            engine.LoopOptions(**bad)


@pytest.mark.parametrize("level, expect", [(3, 0.1), (4, 0.1), (5, 0.14 * 0.0377664 * 10.0), (6, 0.14 * 0.0188853 * 10.0)])
def test_fires_largest_step_follows_the_mesh(level, expect):
    """`Fire.prepare`: ``min(dt_max_factor dt, cfl l sqrt(gamma / kappa_b))`` with l the mean edge
    length (unit icosphere: 0.1507, 0.0755, 0.0378, 0.0189 at levels 3-6), so levels 3-4 keep
    0.1 and the cap binds from level 5 on (kappa_b = 0.01, gamma = 1, dt = 0.01)."""
    m = jv.icosphere(level)
    p = D.make_params()
    carry = I.FIRE.init(D.init_state(m.vertices), p)
    got = float(I.FIRE.prepare(carry, jnp.asarray(m.faces), p)[0])
    assert abs(got - expect) < 1e-6 * expect, got
    assert float(I.Fire(cfl=None).prepare(carry, jnp.asarray(m.faces), p)[0]) == pytest.approx(0.1)


def test_padding_windows_never_run_and_windows_are_spread_over_the_devices():
    from jaxvesicle.landscape import device_slots

    assert device_slots(10, 2).tolist() == [0, 5, 1, 6, 2, 7, 3, 8, 4, 9]   # window i -> device i % 2
    assert device_slots(9, 1).tolist() == list(range(9))
    with pytest.raises(ValueError, match="do not split"):
        device_slots(9, 2)
    b = U.single_particle_windows([0.3, 0.3], radius=0.3, level=2, start="touching")
    rows = U.run_windows(b, route="fire", max_steps=200, block_steps=50, padding=[False, True])
    assert rows[1]["steps"] == 0 and rows[1]["status"].startswith("stopped: padding")
    assert rows[0]["steps"] == 200


def test_balanced_slots_deals_the_running_windows_evenly():
    from jaxvesicle.engine import balanced_slots

    active = np.array([True, False, True, True, False, True, True, False, False, False])
    perm = balanced_slots(active, 2)
    assert sorted(perm.tolist()) == list(range(10))       # a permutation
    shares = perm.reshape(2, 5)
    assert [int(active[s].sum()) for s in shares] == [3, 2]  # 5 running: 3 and 2, not 5 and 0
    assert balanced_slots(np.ones(4, bool), 1).tolist() == [0, 1, 2, 3]
    assert balanced_slots(np.array([True, True, False, False]), 2).tolist() == [0, 2, 1, 3]
    with pytest.raises(ValueError, match="do not split"):
        balanced_slots(np.ones(5, bool), 2)


def test_a_window_is_redistributed_when_its_vertex_area_spread_exceeds_the_threshold():
    """LoopOptions.redistribute_above: a window is remeshed by remesh.redistribute after exactly
    the blocks that leave it running with a vertex area spread above the threshold (replayed here
    from the block reports); a threshold no state reaches changes nothing, to the bit."""
    from jaxvesicle import remesh as R

    b = _window_batch(2)
    runs = {}
    for thr in (0.0, 1e6, 1.1):
        expect, seen = np.zeros(2, int), []

        def on_block(rep, expect=expect, thr=thr):
            for w in range(2):
                if thr and rep.status[w].running and R.vertex_area_spread(np.asarray(rep.state.x)[w],
                                                                          rep.faces[w]) > thr:
                    expect[w] += 1
        opts = engine.LoopOptions(block_steps=20, max_steps=160, remesh_every=4, e_tol=0.0, ramp=0.1,
                                  rate_from_start=False, redistribute_above=thr)
        res = engine.run_loop(I.FIRE, b.state, np.asarray(b.faces), b.params, b.terms, b.targets, opts,
                              batching="map", on_block=on_block, checkpoint=seen.append)
        runs[thr] = (res, expect, seen)
    r0, r_big, r_low = runs[0.0][0], runs[1e6][0], runs[1.1][0]
    np.testing.assert_array_equal(r0.redistributions, [0, 0])
    np.testing.assert_array_equal(r_big.redistributions, [0, 0])
    np.testing.assert_array_equal(np.asarray(r0.state.x), np.asarray(r_big.state.x))
    assert "redistributions" not in runs[0.0][2][-1] and "redistributions" in runs[1e6][2][-1]
    expect = runs[1.1][1]
    assert expect.sum() > 0
    np.testing.assert_array_equal(r_low.redistributions, expect)
    np.testing.assert_array_equal(runs[1.1][2][-1]["redistributions"], expect)
    assert np.abs(np.asarray(r_low.state.x) - np.asarray(r0.state.x)).max() > 1e-3


def test_redistribution_options_are_checked():
    for bad in (1.0, 0.5, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="redistribute_above must be 0"):
            engine.LoopOptions(redistribute_above=bad)
    with pytest.raises(ValueError, match="not offered with flips='metropolis'"):
        engine.LoopOptions(redistribute_above=4.0, flips="metropolis")
    assert U.PRESETS["equilibrium"].redistribute_above == U.REDISTRIBUTE_ABOVE == 4.0
    assert U.PRESETS["paper"].redistribute_above == 0.0


def test_grading_options_are_checked():
    from jaxvesicle import remesh as R

    with pytest.raises(ValueError, match="grading must be None or a remesh.Grading"):
        engine.LoopOptions(grading=(2.0, 0.15))
    with pytest.raises(ValueError, match="grading needs the Delaunay remesh"):
        engine.LoopOptions(grading=R.Grading(2.0, 0.15), flips="metropolis")
    for bad in (0.0, 1.0, -0.1, True, "0.1"):
        with pytest.raises(ValueError, match="Fire.edge_quantile must be None"):
            I.Fire(edge_quantile=bad)
    with pytest.raises(ValueError, match="grading must be a remesh.Grading"):
        U.grade_windows(_window_batch(1), 2.0)
    assert U.PRESETS["paper"].grading == 0.0


def test_fire_local_mass_scales_each_vertex_force_by_its_area():
    """Fire(local_mass=True).prepare: the force scale A_i / mean(A) of the mesh's vertex areas
    (`geometry.vertex_areas`, the A_i of the convergence test's f.n / A_i; they sum to the mesh's
    area, counted here by numpy), with the cap of the mean edge length whatever edge_quantile
    says; one step moves a vertex from rest by dt^2 * scale_i * f_i / gamma, the plain FIRE step
    by dt^2 * f_i / gamma."""
    b = _window_batch(1)
    one = jax.tree_util.tree_map(lambda a: a[0], b.state)
    p = jax.tree_util.tree_map(lambda a: a[0], b.params)
    t = b.terms
    faces = np.asarray(b.faces)[0]
    x = np.asarray(one.x)
    area = 0.5 * np.linalg.norm(np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]), axis=1)
    a_i = np.asarray(jv.geometry.vertex_areas(jnp.asarray(x), jnp.asarray(faces)))
    assert a_i.min() > 0 and a_i.sum() == pytest.approx(area.sum(), rel=1e-12)
    plain, local = I.Fire(), I.Fire(local_mass=True, edge_quantile=0.1)
    dt_plain, none = plain.prepare(plain.init(one, p), jnp.asarray(faces), p)
    dt_local, scale = local.prepare(local.init(one, p), jnp.asarray(faces), p)
    assert none is None and float(dt_local) == pytest.approx(float(dt_plain), rel=1e-12)
    np.testing.assert_allclose(np.asarray(scale)[:, 0], a_i / a_i.mean(), rtol=1e-12)
    assert np.asarray(scale).std() > 0.05             # a wrapped window's areas differ
    fx, _ = D.compute_forces(one.x, one.centers, jnp.asarray(faces), p, t)
    for fire, s_i in ((plain, np.ones((len(x), 1))), (local, np.asarray(scale))):
        c0 = fire.init(one, p)
        c1 = fire.step(c0, jnp.asarray(faces), p, t)
        dt = float(c1.dt)
        want = dt * dt * s_i * np.asarray(fx) / float(np.asarray(p.gamma))
        np.testing.assert_allclose(np.asarray(c1.state.x) - x, want, rtol=1e-9, atol=1e-15)


def test_run_windows_hands_fire_its_vertex_masses(monkeypatch):
    """run_windows(fire_mass=...): "area" runs Fire(local_mass=True) (its cap on the mean edge even
    on a graded mesh), "uniform" plain FIRE (graded: the 0.1 quantile's cap), Euler ignores it, a
    bad name is refused before anything runs; the equilibrium preset's is "area", the paper's
    "uniform"."""
    from jaxvesicle import remesh

    seen = []

    class Stop(Exception):
        pass

    def fake(integrator, *a, **k):
        seen.append(integrator)
        raise Stop

    monkeypatch.setattr(engine, "run_loop", fake)
    b = _window_batch(1)
    for kw in (dict(fire_mass="area"), dict(fire_mass="uniform"), dict(fire_mass="area", route="euler"),
               dict(fire_mass="area", grading=remesh.Grading(2.0, 0.15)),
               dict(fire_mass="uniform", grading=remesh.Grading(2.0, 0.15))):
        with pytest.raises(Stop):
            U.run_windows(b, max_steps=100, **kw)
    area, uniform, euler, area_graded, uniform_graded = seen
    assert area == I.Fire(local_mass=True) and uniform == I.FIRE and euler == I.EULER
    assert area_graded == I.Fire(local_mass=True) and uniform_graded == I.Fire(edge_quantile=U.GRADED_EDGE_QUANTILE)
    with pytest.raises(ValueError, match="fire_mass must be one of"):
        U.run_windows(b, max_steps=100, fire_mass="heavy")
    assert U.PRESETS["equilibrium"].fire_mass == "area" and U.PRESETS["paper"].fire_mass == "uniform"


def test_fire_caps_its_step_by_the_chosen_quantile_of_the_edge_lengths():
    """Fire.prepare: cfl * l * sqrt(gamma / kappa_b), l the mean edge length or its quantile."""
    b = _window_batch(1)
    one = jax.tree_util.tree_map(lambda a: a[0], b.state)
    p = jax.tree_util.tree_map(lambda a: a[0], b.params)
    faces = np.asarray(b.faces)[0]
    x = np.asarray(one.x)
    length = np.concatenate([np.linalg.norm(x[faces[:, k]] - x[faces[:, (k + 1) % 3]], axis=1) for k in range(3)])
    scale = float(np.sqrt(np.asarray(p.gamma) / np.asarray(p.kappa_b)))
    for fire, l_ref in ((I.Fire(dt_max_factor=1e9), length.mean()),
                        (I.Fire(dt_max_factor=1e9, edge_quantile=0.1), np.quantile(length, 0.1))):
        got = float(fire.prepare(fire.init(one, p), jnp.asarray(faces), p)[0])
        assert got == pytest.approx(fire.cfl * l_ref * scale, rel=1e-10)
    assert np.quantile(length, 0.1) < 0.95 * length.mean()


def test_a_graded_window_stays_graded_through_its_remeshes():
    """run_windows(grading=...) from a start graded by grade_windows: after the remeshes the vertex
    areas far from the particle are still several times those on it (the even remesh would spread
    them out again: tests/test_remesh.py)."""
    from jaxvesicle import remesh as R

    gr = R.Grading(3.0, 0.2)
    b = U.single_particle_windows([0.5], radius=0.3, level=3, adhesion_rule="quad4", normal_forces=True,
                                  force_mode="autodiff")
    g = U.grade_windows(b, gr)
    c, r = np.asarray(b.state.centers)[0], np.asarray(b.params.radius)[0]

    def ratio(x, f):
        a = R._barycentric_vertex_areas(x, f)[0]
        d = np.abs(np.linalg.norm(x[:, None] - c[None], axis=-1) - r).min(axis=1)
        return a[d > 1.0].mean() / a[d < 0.05].mean()

    x0, f0 = np.asarray(g.state.x)[0], np.asarray(g.faces)[0]
    even = ratio(np.asarray(b.state.x)[0], np.asarray(b.faces)[0])
    assert ratio(x0, f0) > 2.5 * even
    out = U.run_windows(g, max_steps=600, block_steps=100, remesh_every=1, e_tol=0.0, grading=gr)[0]
    assert out["remeshes"] >= 5 and out["status"] != "diverged"
    assert ratio(np.asarray(out["x"]), np.asarray(out["faces"])) > 0.8 * ratio(x0, f0)
