"""Metropolis edge flips (issue #23): the exact energy change of a flip, the Metropolis tests, the
candidate selection, the measure they leave invariant and the sampler's option.

Independent sources: ``dynamics.gradient_energy`` of the flipped mesh evaluated from scratch, the
Boltzmann weights of an enumerated state space (every triangulation of a perturbed octahedron's
six points that sound flips reach), and equipartition of the area penalty.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import sphere_windows
from jaxvesicle import dynamics as D
from jaxvesicle import engine
from jaxvesicle import flips as FL
from jaxvesicle import mesh as M
from jaxvesicle import remesh as R
from jaxvesicle import thermal as T
from jaxvesicle import umbrella as U
from jaxvesicle.geometry import enclosed_volume, mean_edge_length

EPS = np.finfo(np.float64).eps
_energy = jax.jit(D.gradient_energy, static_argnames=("t",))
_test = jax.jit(FL.flip_energy_changes, static_argnames=("t",))


def _window(level, rule, *, kT=1e-3, kappa_G=0.0, seed=1, tether=False):
    """A perturbed window of one particle in contact (chi* = 0.4, biased), with the volume term;
    ``tether``: with the edge tether, its bounds 0.97 and 1.03 mean edge lengths (most edges
    outside them)."""
    b = U.single_particle_windows([0.4], level=level, adhesion_rule=rule, force_mode="autodiff", kappa_v=1.0)
    terms = dataclasses.replace(T.thermal_terms(b.terms), volume=True)
    x = np.asarray(b.state.x[0])
    rng = np.random.default_rng(seed)
    x = x + 0.004 * rng.normal(size=x.shape)
    f = np.asarray(b.faces[0])
    V0 = 1.01 * float(enclosed_volume(jnp.asarray(x), jnp.asarray(f)))    # a small volume penalty
    p = dataclasses.replace(engine.window(b.params, 0), kT=jnp.asarray(kT), kappa_G=jnp.asarray(kappa_G),
                            V0=jnp.asarray(V0))
    if tether:
        lr = float(mean_edge_length(jnp.asarray(x), jnp.asarray(f)))
        p = dataclasses.replace(p, k_tether=jnp.asarray(0.01), tether_min=jnp.asarray(0.97 * lr),
                                tether_max=jnp.asarray(1.03 * lr), tether_ref=jnp.asarray(lr))
        terms = dataclasses.replace(terms, tether=True)
    return x, np.asarray(b.state.centers[0]), f, p, terms, rng


def _candidates(f, nv, rng, n):
    topo = R.edge_topology(f, nv)
    kept, _ = R.disjoint_flip_candidates(topo, rng.integers(0, topo.n_edges, n))
    quads = np.concatenate([topo.edges[kept], topo.opposite[kept], topo.faces[kept]], axis=1).astype(np.int32)
    return topo, kept, quads


def _e(x, c, f, p, t):
    return float(_energy(jnp.asarray(x), jnp.asarray(c), jnp.asarray(f, jnp.int32), p, t=t))


@pytest.mark.parametrize("level, rule, kappa_G, tether", [(2, "quad4", 0.0, False), (3, "vertex", 0.3, False),
                                                         (2, "quad4", 0.0, True), (3, "vertex", 0.0, True)])
def test_flip_energy_change_is_the_energy_difference(level, rule, kappa_G, tether):
    """Each candidate's dE, alone and in the sequential scan after the flips accepted before it,
    equals gradient_energy(flipped) - gradient_energy(before) evaluated from scratch (to the
    round-off of that difference of two totals); with the edge tether too (its change
    V(|cd|) - V(|ab|), checked to matter: the tether alone moves dE)."""
    x, c, f, p, t, rng = _window(level, rule, kappa_G=kappa_G, tether=tether)
    topo, kept, quads = _candidates(f, x.shape[0], rng, 400)
    K = kept.size
    assert K >= 12
    e0 = _e(x, c, f, p, t)

    def close(direct, got):
        assert abs(direct - got) <= 1e-12 * abs(direct) + 8 * EPS * abs(e0), (direct, got)

    one = [_test(jnp.asarray(x), jnp.asarray(c), jnp.asarray(f), jnp.asarray(quads[i:i + 1]), jnp.ones(1),
                 jnp.ones(1, bool), p, t=t) for i in range(6)]
    if tether:   # the tether's part is not negligible: without it dE is off by far more than the tolerance
        off = dataclasses.replace(t, tether=False)
        loose = [_test(jnp.asarray(x), jnp.asarray(c), jnp.asarray(f), jnp.asarray(quads[i:i + 1]), jnp.ones(1),
                       jnp.ones(1, bool), p, t=off) for i in range(6)]
        gap = max(abs(float(a.dE[0]) - float(b.dE[0])) for a, b in zip(one, loose))
        assert gap > 1e-3 * max(abs(float(a.dE[0])) for a in one), gap
    for i, r in enumerate(one):
        f1, _ = R.flip_edges(f, kept[i:i + 1], topology=topo)
        assert bool(r.sound[0]) and bool(r.accepted[0]) == (float(r.dE[0]) <= 0)   # u = 1: only downhill
        close(_e(x, c, f1, p, t) - e0, float(r.dE[0]))
    # the scan: every other candidate certain to be accepted (u = 0), the others only downhill
    u = np.where(np.arange(K) % 2 == 0, 0.0, 1.0)
    r = _test(jnp.asarray(x), jnp.asarray(c), jnp.asarray(f), jnp.asarray(quads), jnp.asarray(u), jnp.ones(K, bool),
              p, t=t)
    acc, dE = np.asarray(r.accepted), np.asarray(r.dE)
    assert acc.sum() >= K // 2 and not acc.all()
    for i in range(min(K, 10)):
        before = kept[:i][acc[:i]]
        fa, _ = R.flip_edges(f, before, topology=topo)
        fb, _ = R.flip_edges(f, np.append(before, kept[i]), topology=topo)
        close(_e(x, c, fb, p, t) - _e(x, c, fa, p, t), dE[i])
        assert acc[i] == (u[i] == 0 or dE[i] <= 0)


def test_zero_temperature_accepts_only_downhill_and_a_hot_one_everything_sound():
    x, c, f, p, t, rng = _window(3, "vertex")
    _, kept, quads = _candidates(f, x.shape[0], rng, 400)
    K = kept.size
    u = jnp.asarray(rng.random(K) * 0.99)
    args = (jnp.asarray(x), jnp.asarray(c), jnp.asarray(f), jnp.asarray(quads), u, jnp.ones(K, bool))
    cold = _test(*args, dataclasses.replace(p, kT=jnp.asarray(0.0)), t=t)
    acc, dE = np.asarray(cold.accepted), np.asarray(cold.dE)
    assert np.array_equal(acc, np.asarray(cold.sound) & (dE <= 0))
    assert acc.any() and not acc.all()
    hot = _test(*args, dataclasses.replace(p, kT=jnp.asarray(1e4)), t=t)
    assert np.array_equal(np.asarray(hot.accepted), np.asarray(hot.sound)) and np.asarray(hot.sound).all()
    # the padding rows are never accepted and carry dE = 0
    pad = _test(*args[:5], jnp.arange(K) < 3, dataclasses.replace(p, kT=jnp.asarray(1e4)), t=t)
    assert np.asarray(pad.accepted)[3:].sum() == 0 and np.all(np.asarray(pad.dE)[3:] == 0)


def test_selection_is_the_same_after_any_of_its_flips():
    """The candidates of a sub-sweep are the same before and after flipping any subset of them
    (the edges mapped by the flip: a-b -> c-d, the others by their endpoints): what makes the
    sub-sweep a composition of Metropolis kernels on a fixed candidate list."""
    m = M.icosphere(2)
    f = np.asarray(m.faces)
    nv = len(m.vertices)
    rng = np.random.default_rng(0)
    for trial in range(20):
        topo = R.edge_topology(f, nv)
        props = rng.integers(0, topo.n_edges, 120)
        kept, n_sel = R.disjoint_flip_candidates(topo, props)
        assert kept.size > 3
        sub = kept[rng.random(kept.size) < 0.5]
        g, _ = R.flip_edges(f, sub, topology=topo)
        new = R.edge_topology(g, nv)
        key = {tuple(e): i for i, e in enumerate(new.edges.tolist())}

        def image(e):
            a, b = (topo.opposite[e] if e in set(sub.tolist()) else topo.edges[e]).tolist()
            return key[(min(a, b), max(a, b))]

        kept2, n_sel2 = R.disjoint_flip_candidates(new, [image(e) for e in props])
        assert n_sel2 == n_sel
        assert kept2.tolist() == [image(e) for e in kept]
        f = g if trial % 2 else f   # walk on from a flipped mesh now and then
    M.validate_mesh(m.vertices, f)


def test_sweep_is_determined_by_seed_window_and_block():
    x, c, f, p, t, _ = _window(2, "quad4")
    one = engine.metropolis_flip_sweep(x, c, f, p, t, rng=engine.flip_rng(3, 1, 7))
    two = engine.metropolis_flip_sweep(x, c, f, p, t, rng=engine.flip_rng(3, 1, 7))
    other = engine.metropolis_flip_sweep(x, c, f, p, t, rng=engine.flip_rng(3, 1, 8))
    assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1])
    assert not np.array_equal(one[0], other[0])
    proposed, kept, accepted = one[1]
    assert proposed == 3 * f.shape[0] // 2 and 0 < accepted < kept < proposed
    M.validate_mesh(x, one[0])
    # the energy the sweep saw: each accepted flip was weighed against the others; the result is a
    # triangulation of the same points whose energy is that of the last accepted state
    assert np.isfinite(_e(x, c, one[0], p, t))


def _octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int32)
    rng = np.random.default_rng(3)
    return V * (1 + 0.25 * rng.random((6, 1))) + 0.1 * rng.normal(size=(6, 3)), F


def _key(f):
    return tuple(sorted(tuple(np.roll(r, -int(np.argmin(r)))) for r in np.asarray(f).tolist()))


def test_sweeps_visit_triangulations_with_boltzmann_frequencies():
    """Fixed positions (a perturbed octahedron), bending and area terms: the states are the
    triangulations that sound, admissible flips reach from the octahedron (enumerated here, 81),
    and a chain of sweeps must visit them with frequencies exp(-E/kT) / Z. Checked on the mean
    energy (batch means, 4 sigma) and the total variation distance (0.60 for a chain that accepts
    every sound flip)."""
    x, F = _octahedron()
    t = D.Terms(bending=True, area=True)
    kT = 0.004
    p = D.make_params(kappa_a=0.05, A0=4 * np.pi, kT=kT)
    xs, cs = jnp.asarray(x), jnp.zeros((0, 3))
    states, todo = {_key(F): F}, [F]
    while todo:
        f = todo.pop()
        topo = R.edge_topology(f, 6)
        for e in range(topo.n_edges):
            kept, _ = R.disjoint_flip_candidates(topo, [e])
            if kept.size == 0:
                continue
            q = np.concatenate([topo.edges[kept], topo.opposite[kept], topo.faces[kept]], 1).astype(np.int32)
            if not bool(_test(xs, cs, jnp.asarray(f), jnp.asarray(q), jnp.ones(1), jnp.ones(1, bool), p, t=t).sound[0]):
                continue
            g, _ = R.flip_edges(f, kept, topology=topo)
            if _key(g) not in states:
                states[_key(g)] = g
                todo.append(g)
    keys = list(states)
    assert len(keys) == 81
    en = np.array([_e(x, cs, states[k], p, t) for k in keys])
    en -= en.min()
    pi = np.exp(-en / kT)
    pi /= pi.sum()
    index = {k: i for i, k in enumerate(keys)}
    f, visits = F, []
    for s in range(4000):
        f, _ = engine.metropolis_flip_sweep(x, np.zeros((0, 3)), f, p, t, rng=engine.flip_rng(0, 0, s))
        visits.append(index[_key(f)])
    visits = np.array(visits)
    freq = np.bincount(visits, minlength=len(keys)) / visits.size
    batches = en[visits].reshape(20, -1).mean(axis=1)
    err = batches.std(ddof=1) / math.sqrt(batches.size)
    assert abs(batches.mean() - np.sum(pi * en)) < 4 * err, (batches.mean(), np.sum(pi * en), err)
    assert 0.5 * np.abs(freq - pi).sum() < 0.15
    assert 0.5 * np.abs(1 / len(keys) - pi).sum() > 0.5     # the test can tell a chain that ignores E


# --------------------------------------------------------------------------
# the sampler's option




SPHERE = dict(kT=5e-4, dt=0.01, record_every=20, block_steps=100, remesh_every=5, flips="metropolis")


def test_bad_flip_options_are_refused():
    with pytest.raises(ValueError, match="flips must be True .*'metropolis', got 'maybe'"):
        engine.LoopOptions(flips="maybe")
    with pytest.raises(ValueError, match="flip_sweeps must be a positive number"):
        engine.LoopOptions(flips="metropolis", flip_sweeps=0)
    batch, _ = sphere_windows()
    hot = dataclasses.replace(batch, params=dataclasses.replace(batch.params, H0=batch.params.H0 + 0.5))
    with pytest.raises(ValueError, match=r"Metropolis flips need H0 = 0 \(got H0 = \[0.5\]\)"):
        T.sample_windows(hot, equilibrate_steps=0, sample_steps=100, **SPHERE)


def test_area_penalty_equipartition_with_metropolis_flips():
    """The level-2 sphere of tests/test_thermal.py (kappa_a = 10, two windows, 8,000 sampled steps,
    a remesh every 5 blocks), with Metropolis flips and no averaging in place of the Delaunay flips
    and tangential averaging: (kappa_a / A0) Var(A) = kT / 2."""
    batch, A0 = sphere_windows()
    r = T.sample_windows(batch, equilibrate_steps=500, sample_steps=8_000, seed=0, **SPHERE)
    assert all(str(s) == "step budget" for s in r.status)
    eq = [T.equipartition(r.column("area", w), stiffness=10.0, reference=A0, kT=5e-4) for w in range(2)]
    ratio = np.mean([e["ratio"] for e in eq])
    err = math.sqrt(sum(e["error"] ** 2 for e in eq)) / 2
    assert abs(ratio - 1) < 4 * err and abs(ratio - 1) < 0.3, (ratio, err)
    proposed, kept, accepted = r.loop.flip_counts.sum(axis=0)
    assert np.all(r.loop.flip_counts[:, 0] >= 16 * 480) and np.all(r.loop.flip_counts[:, 0] % 480 == 0)
    assert 0 < accepted < kept < proposed     # one sweep of the 480 edges per remesh, every 5 blocks
    assert r.loop.n_flipped.sum() == accepted


def test_sampling_with_metropolis_flips_resumes_bit_identically():
    batch, _ = sphere_windows()
    saved = []
    whole = T.sample_windows(batch, equilibrate_steps=200, sample_steps=1000, seed=4,
                             checkpoint=lambda a: saved.append(a), **SPHERE)
    assert whole.loop.flip_counts[:, 2].min() > 0
    mid = saved[5]   # after block 6 of 12: one remesh done
    assert int(np.asarray(mid["flip_counts"])[0, 0]) == 480
    at_mid = dataclasses.replace(batch, state=D.state_from_arrays(mid, batch.state))
    again = T.sample_windows(at_mid, equilibrate_steps=200, sample_steps=1000, seed=4, resume=mid, **SPHERE)
    for w in range(2):
        assert np.array_equal(whole.samples[w], again.samples[w])
    assert np.array_equal(np.asarray(whole.loop.state.x), np.asarray(again.loop.state.x))
    assert np.array_equal(whole.loop.faces, again.loop.faces)
    assert np.array_equal(whole.loop.flip_counts, again.loop.flip_counts)
    # the flips are not the Delaunay ones
    delaunay = T.sample_windows(batch, equilibrate_steps=200, sample_steps=1000, seed=4,
                                **dict(SPHERE, flips=True, averaging=None))
    assert not np.array_equal(whole.loop.faces, delaunay.loop.faces)


def test_sampling_with_metropolis_flips_and_a_tether_resumes_bit_identically():
    """sample_windows(tether=...): the tether is in the sampled energy (E_bias, no chi bias here,
    is the tether's and becomes nonzero), l_ref is the start's mean edge (kept in the checkpoint),
    and a run resumed from a checkpoint returns the samples, positions and faces of an
    uninterrupted one, bit for bit."""
    batch, _ = sphere_windows()
    saved = []
    tether = T.Tether(l_min=0.8, l_max=1.2)
    whole = T.sample_windows(batch, equilibrate_steps=200, sample_steps=1000, seed=4, tether=tether,
                             checkpoint=lambda a: saved.append(a), **SPHERE)
    assert all(str(s) == "step budget" for s in whole.status)
    lr = float(mean_edge_length(batch.state.x[0], jnp.asarray(batch.faces[0])))
    mid = saved[5]
    np.testing.assert_array_equal(mid["thermal_tether_ref"], [lr, lr])
    e_bias = np.concatenate([whole.column("E_bias", w) for w in range(2)])
    assert e_bias.max() > 0 and e_bias.min() >= 0
    at_mid = dataclasses.replace(batch, state=D.state_from_arrays(mid, batch.state))
    again = T.sample_windows(at_mid, equilibrate_steps=200, sample_steps=1000, seed=4, tether=tether, resume=mid,
                             **SPHERE)
    for w in range(2):
        assert np.array_equal(whole.samples[w], again.samples[w])
    assert np.array_equal(np.asarray(whole.loop.state.x), np.asarray(again.loop.state.x))
    assert np.array_equal(whole.loop.faces, again.loop.faces)
    # the tether changes the run
    plain = T.sample_windows(batch, equilibrate_steps=200, sample_steps=1000, seed=4, **SPHERE)
    assert not np.array_equal(np.asarray(whole.loop.state.x), np.asarray(plain.loop.state.x))


def test_bad_tethers_are_refused():
    with pytest.raises(ValueError, match=r"0 <= l_min < 1 < l_max"):
        T.Tether(l_min=0.8, l_max=0.9)
    with pytest.raises(ValueError, match="Tether.k_t must be positive"):
        T.Tether(k_t=0.0)
    with pytest.raises(ValueError, match=r"unknown keys \['lmax'\]"):
        T.Tether.of({"lmax": 1.2})
    assert T.Tether.of({"l_max": 1.2}) == T.Tether(l_max=1.2) and T.Tether.of(True) == T.Tether()
    assert T.Tether.of(None) is None
    batch, _ = sphere_windows()
    with pytest.raises(ValueError, match="default stiffness is 100 kT, and kT = 0"):
        T.sample_windows(batch, equilibrate_steps=0, sample_steps=100, tether=True, **dict(SPHERE, kT=0.0))
