"""Finite-temperature umbrella sampling (issue #23): the Brownian route, the sampling loop, MBAR.

Each expected value has an independent source: the Euler step (kT = 0), the free-diffusion
variance 2 kT t mu, the exact free energy of the double-well toy (integrated over each bin), the
statistical inefficiency (1 + phi) / (1 - phi) of an AR(1) series, and equipartition
(kappa_a / A0) Var(A) = kT / 2 of the area penalty.
"""
import dataclasses
import math
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import dynamics as D
from jaxvesicle import engine
from jaxvesicle import integrators as I
from jaxvesicle import mesh as M
from jaxvesicle import thermal as T
from helpers import sphere_windows
from jaxvesicle.config import LandscapeConfig

pytest.importorskip("pymbar")


# --------------------------------------------------------------------------
# bad input, before anything compiles


def test_negative_or_nonfinite_temperature_is_refused():
    with pytest.raises(ValueError, match="kT must be non-negative and finite, got -0.001"):
        D.make_params(kT=-1e-3)
    with pytest.raises(ValueError, match="kT must be non-negative"):
        D.make_params(kT=float("nan"))
    with pytest.raises(ValueError, match="temperature must be non-negative and finite, got -1"):
        LandscapeConfig(temperature=-1.0)
    with pytest.raises(ValueError, match="record-every 7 must divide --block-steps 100.*--record-every 5"):
        LandscapeConfig(temperature=5e-4, record_every=7)
    # without sampling the sampling options are not tied to the blocks (a zero-temperature run with
    # --block-steps 11 must not be refused for them)
    assert LandscapeConfig(block_steps=11, max_steps=110).record_every == 10
    with pytest.raises(ValueError, match="sample-steps 150 is not a whole number of blocks"):
        LandscapeConfig(temperature=5e-4, sample_steps=150)
    with pytest.raises(ValueError, match="kT must be >= 0"):
        T.double_well_windows([0.0], kT=-1.0, n_steps=10, record_every=10)
    with pytest.raises(ValueError, match="record_every and records_per_block"):
        I.Brownian(record_every=10)


def test_sample_remesh_interval_is_checked_and_reaches_the_sampler(tmp_path, monkeypatch):
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="sample_remesh_every must be an integer >= 1"):
            LandscapeConfig(temperature=5e-4, sample_remesh_every=bad)
    assert LandscapeConfig().sample_remesh_every is None          # the mesh's default (remesh_blocks)
    from jaxvesicle import landscape

    seen = {}

    class Stop(Exception):
        pass

    def sampler(batch, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(T, "sample_windows", sampler)
    cfg = LandscapeConfig(level=2, targets="0.5", max_steps=200, temperature=5e-4, equilibrate_steps=0,
                          sample_steps=100, sample_remesh_every=3)
    with pytest.raises(Stop):
        landscape.run_landscape(str(tmp_path / "run"), cfg)
    assert seen["remesh_every"] == 3
    assert seen["flips"] is True                                  # sample_flips "delaunay", the default
    assert seen["tether"] is None                                 # sample_tether off, the default


def test_sample_flips_and_tether_options_are_checked_and_reach_the_sampler(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="sample_flips must be 'delaunay' or 'metropolis', got 'monte carlo'"):
        LandscapeConfig(temperature=5e-4, sample_flips="monte carlo")
    assert LandscapeConfig().sample_flips == "delaunay"
    from jaxvesicle import landscape
    from jaxvesicle.cli import build_parser

    args = build_parser().parse_args(["landscape", "--temperature", "5e-4", "--sample-flips", "metropolis"])
    assert args.sample_flips == "metropolis"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["landscape", "--sample-flips", "kawasaki"])

    seen = []

    class Stop(Exception):
        pass

    def sampler(batch, **kw):
        seen.append((kw["flips"], kw["tether"]))
        raise Stop

    with pytest.raises(ValueError, match="sample_tether must be True or False, got 'yes'"):
        LandscapeConfig(temperature=5e-4, sample_tether="yes")
    args = build_parser().parse_args(["landscape", "--temperature", "5e-4", "--sample-tether"])
    assert args.sample_tether is True
    assert build_parser().parse_args(["landscape"]).sample_tether is None     # LandscapeConfig's False
    monkeypatch.setattr(T, "sample_windows", sampler)
    cfg = LandscapeConfig(level=2, targets="0.5", max_steps=200, temperature=5e-4, equilibrate_steps=0,
                          sample_steps=100, sample_flips="metropolis", sample_tether=True)
    with pytest.raises(Stop):
        landscape.run_landscape(str(tmp_path / "run"), cfg)
    # "delaunay" (True) and no tether: test_sample_remesh_interval_is_checked_...
    assert seen == [("metropolis", T.Tether())]


def test_an_mbar_failure_is_a_clear_error(monkeypatch):
    """pymbar's ParameterError (seen with a few samples in two barely overlapping windows of a
    level-2 landscape) becomes a ValueError that names the windows and the fixes."""
    pymbar = T.require_pymbar()

    def fail(self, *a, **k):
        raise pymbar.utils.ParameterError("Warning: Should have \\sum_n W_nk = 1. Actual column sum for state 0 "
                                          "was 9.250000.\nThis generally indicates the free energies are not converged.")

    monkeypatch.setattr(pymbar.FES, "get_fes", fail)
    r = np.random.default_rng(0)
    xs = [r.normal(0.40, 0.02, 200), r.normal(0.42, 0.02, 200)]
    with pytest.raises(ValueError, match=r"MBAR could not combine the 2 windows .*pymbar: Warning: Should have .*"
                                         r"place the windows closer, lower k_chi, or sample longer"):
        T.free_energy_profile(xs, np.array([0.40, 0.42]), k_chi=5.0, kT=5e-4, bins=8, kappa_b=0.01)


def test_cli_negative_temperature_exits_2(tmp_path):
    out = subprocess.run([sys.executable, "-m", "jaxvesicle.cli", "landscape", "--temperature", "-0.1",
                          "--out", str(tmp_path / "r"), "--quiet"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "temperature must be non-negative and finite, got -0.1" in out.stderr
    assert not (tmp_path / "r").exists()


def test_brownian_refuses_projected_forces():
    with pytest.raises(ValueError, match="needs the full 3-D forces"):
        I.Brownian().check_terms(D.Terms(normal_forces=True))
    assert T.thermal_terms(D.Terms(normal_forces=True, force_mode="analytic")) == D.Terms(force_mode="autodiff")


# --------------------------------------------------------------------------
# the Brownian step


def _touching(frame="space"):
    """A level-1 sphere touching a particle, area and adhesion terms (bending compiles slowly and
    is not what these tests are about)."""
    m = M.icosphere(1)
    c = jnp.asarray([[0.0, 0.0, 1.2]])
    t = D.Terms(bending=False, n_particles=1, frame=frame)
    return D.init_state(m.vertices, c), jnp.asarray(m.faces, jnp.int32), t


def test_zero_temperature_brownian_is_euler_bit_for_bit():
    s, f, t = _touching()
    p = D.make_params(radius=[0.2], mobility=0.5)
    ce, _ = I.run_block(I.EULER.init(s, p), f, p, integrator=I.EULER, n_steps=10, terms=t)
    b = I.Brownian(seed=3)
    cb, _ = I.run_block(b.init(s, p), f, p, integrator=b, n_steps=10, terms=t)
    assert np.array_equal(np.asarray(ce.x), np.asarray(cb.state.x))
    assert np.array_equal(np.asarray(ce.centers), np.asarray(cb.state.centers))
    assert not np.array_equal(np.asarray(ce.centers), np.asarray(s.centers))   # the particle did move


def test_free_diffusion_has_the_documented_mobilities():
    """No forces (no membrane terms; the particle 4 lengths away, Morse ~ exp(-400)): a vertex spreads
    as 2 kT t / gamma per axis, the particle as 2 kT t mu_p, both in the space frame."""
    m = M.icosphere(0)
    W, n, kT, gamma, mu, dt = 256, 40, 0.3, 2.0, 0.05, 0.01
    t = D.Terms(bending=False, area=False, n_particles=1, frame="space")
    p1 = D.make_params(radius=[0.2], mobility=mu, gamma=gamma, dt=dt, kT=kT)
    params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), p1)
    x0 = np.stack([np.asarray(m.vertices)] * W)
    c0 = np.tile([[0.0, 0.0, 5.0]], (W, 1, 1))
    st = D.State(x=jnp.asarray(x0), centers=jnp.asarray(c0), step=jnp.zeros(W, jnp.int64), time=jnp.zeros(W))
    b = I.Brownian(seed=1)
    block = engine.batched_block(b, n, t, batching="vmap")
    carry, _ = block(b.init_batch(st, params), jnp.asarray(np.stack([m.faces] * W), jnp.int32), params)
    dx = np.asarray(carry.state.x) - x0
    dc = np.asarray(carry.state.centers) - c0
    want_x, want_c = 2 * kT * n * dt / gamma, 2 * kT * n * dt * mu
    assert abs(dx.var() / want_x - 1) < 5 * math.sqrt(2 / dx.size)
    assert abs(dc.var() / want_c - 1) < 5 * math.sqrt(2 / dc.size)
    assert abs(dx.mean()) < 5 * math.sqrt(want_x / dx.size)
    # the windows' keys differ: no two windows drew the same numbers
    assert len({float(v) for v in dc[:, 0, 0]}) == W


def test_noise_depends_on_the_step_count_not_the_blocks():
    s, f, t = _touching()
    p = D.make_params(radius=[0.2], mobility=0.5, kT=5e-4)
    b = I.Brownian(seed=7)
    one, _ = I.run_block(b.init(s, p), f, p, integrator=b, n_steps=20, terms=t)
    part, _ = I.run_block(b.init(s, p), f, p, integrator=b, n_steps=10, terms=t)
    part, _ = I.run_block(part, f, p, integrator=b, n_steps=10, terms=t)
    assert np.array_equal(np.asarray(one.state.x), np.asarray(part.state.x))
    assert np.array_equal(np.asarray(one.state.centers), np.asarray(part.state.centers))
    other, _ = I.run_block(I.Brownian(seed=8).init(s, p), f, p, integrator=I.Brownian(seed=8), n_steps=20, terms=t)
    assert not np.allclose(np.asarray(other.state.x), np.asarray(one.state.x))
    assert I.Brownian(seed=7) == I.Brownian(seed=8)   # the seed is not part of the compiled program


# --------------------------------------------------------------------------
# the analysis: autocorrelation, overlap, MBAR


def test_statistical_inefficiency_of_an_ar1_series():
    rng = np.random.default_rng(0)
    phi, n = 0.8, 40_000
    x = np.zeros(n)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + rng.normal()
    s = T.window_statistics(x, interval=0.5)
    g = (1 + phi) / (1 - phi)     # 9: the AR(1) series' integrated autocorrelation
    assert abs(s["g"] / g - 1) < 0.15
    assert s["ess"] == pytest.approx(n / s["g"])
    assert s["tau"] == pytest.approx((s["g"] - 1) / 2 * 0.5)


def test_overlap_warning_names_the_pair_and_the_fix():
    rng = np.random.default_rng(1)
    chis = [rng.normal(0.30, 0.01, 500), rng.normal(0.32, 0.01, 500), rng.normal(0.50, 0.01, 500)]
    ov, warn = T.check_overlap(chis, [0.3, 0.32, 0.5], k_chi=10.0, kT=5e-4)
    assert ov[0] > 0.2 and ov[1] < T.OVERLAP_MIN
    assert len(warn) == 1
    assert "chi* = 0.32 and 0.5 do not overlap" in warn[0]
    assert "k_chi from 10 to at most 0.0617" in warn[0]   # 4 kT / 0.18^2
    assert "at most 0.0" in warn[0]
    _, warn = T.check_overlap([chis[0], np.zeros(0)], [0.3, 0.32], k_chi=10.0, kT=5e-4)
    assert warn == ["windows chi* = 0.3 and 0.32 cannot be compared: chi* = 0.32 has fewer than 2 samples "
                    "(did it diverge? see its status)"]


def _bin_free_energy(edges, barrier, kT):
    """-kT ln of the Boltzmann weight of each bin (by fine quadrature of the exact potential)."""
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        x = np.linspace(a, b, 401)
        out.append(-kT * math.log(np.trapezoid(np.exp(-T.double_well_free_energy(x, barrier=barrier) / kT), x)))
    return np.array(out)


def test_double_well_free_energy_is_recovered_within_its_error_bars():
    """The toy of known F: windows over [-1.5, 1.5] across a barrier of 4 kT, Euler-Maruyama at
    dt = 1e-3 (its O(dt) bias is well below the errors here), MBAR on 24 bins."""
    barrier, kT, k_chi = 2.0, 0.5, 30.0
    targets = np.linspace(-1.5, 1.5, 13)
    xs = T.double_well_windows(targets, barrier=barrier, k_chi=k_chi, kT=kT, n_steps=60_000, record_every=10, seed=0)
    ov, warn = T.check_overlap(list(xs), targets, k_chi=k_chi, kT=kT)
    assert not warn
    edges = np.linspace(-1.3, 1.3, 25)
    fe = T.free_energy_profile(list(xs), targets, k_chi=k_chi, kT=kT, bins=edges, kappa_b=0.01)
    assert fe.chi.size == 24
    exact = _bin_free_energy(edges, barrier, kT)
    ref = int(np.argmin(fe.F))
    diff = fe.F - (exact - exact[ref])
    z = np.delete(diff / fe.dF.clip(1e-12), ref)
    assert np.max(np.abs(z)) < 4.0, z
    assert np.mean(z ** 2) < 3.0, z
    assert fe.F_norm == pytest.approx(fe.F / (8 * np.pi * 0.01))
    # the barrier, F(0) - F(well), against the exact 4 kT-ish value within 3 sigma
    i0 = int(np.argmin(np.abs(fe.chi)))
    assert abs(diff[i0]) < 3 * fe.dF[i0]


def test_mbar_errors_without_subsampling_are_smaller():
    """The subsampling matters: with every (correlated) sample the reported error shrinks by about
    sqrt(g), which would overstate the precision."""
    targets = np.linspace(-1.0, 1.0, 4)
    xs = T.double_well_windows(targets, barrier=1.0, k_chi=20.0, kT=0.5, n_steps=4_000, record_every=1, seed=2)
    a = T.free_energy_profile(list(xs), targets, k_chi=20.0, kT=0.5, bins=np.linspace(-1, 1, 7))
    b = T.free_energy_profile(list(xs), targets, k_chi=20.0, kT=0.5, bins=np.linspace(-1, 1, 7), subsample=False)
    assert np.nanmax(b.dF) < 0.5 * np.nanmax(a.dF)


# --------------------------------------------------------------------------
# the membrane: equipartition and a bit-identical resume (one compiled block, level 2)




SPHERE = dict(kT=5e-4, dt=0.01, record_every=20, block_steps=100, remesh_every=5)


def test_area_penalty_equipartition():
    """(kappa_a / A0) Var(A) = kT / 2 (the area is one collective coordinate; kappa_a = 10 makes it
    fast and stiff). Two windows of a level-2 sphere, 8,000 sampled steps each, remeshed every 5
    blocks."""
    batch, A0 = sphere_windows()
    r = T.sample_windows(batch, equilibrate_steps=500, sample_steps=8_000, seed=0, **SPHERE)
    assert all(str(s) == "step budget" for s in r.status)
    area = [r.column("area", w) for w in range(2)]
    eq = [T.equipartition(a, stiffness=10.0, reference=A0, kT=5e-4) for a in area]
    ratio = np.mean([e["ratio"] for e in eq])
    err = math.sqrt(sum(e["error"] ** 2 for e in eq)) / 2
    assert abs(ratio - 1) < 4 * err and abs(ratio - 1) < 0.3, (ratio, err)
    # the samples start after the equilibration and come every record_every steps
    steps = r.column("step", 0)
    assert steps[0] == 520 and np.all(np.diff(steps) == 20) and steps[-1] == 8_500


def test_sampling_resumes_bit_identically():
    batch, _ = sphere_windows()
    saved = []
    whole = T.sample_windows(batch, equilibrate_steps=200, sample_steps=500, seed=4,
                             checkpoint=lambda a: saved.append(a), **SPHERE)
    mid = saved[3]   # after block 4 of 7: equilibration done, two blocks sampled
    assert int(np.asarray(mid["thermal_counts"])[0]) == 10
    # as the landscape job does, the resumed batch's state is the checkpoint's (its step count is not 0)
    at_mid = dataclasses.replace(batch, state=D.state_from_arrays(mid, batch.state))
    again = T.sample_windows(at_mid, equilibrate_steps=200, sample_steps=500, seed=4, resume=mid, **SPHERE)
    for w in range(2):
        assert np.array_equal(whole.samples[w], again.samples[w])
    assert np.array_equal(np.asarray(whole.loop.state.x), np.asarray(again.loop.state.x))
    other = T.sample_windows(batch, equilibrate_steps=200, sample_steps=500, seed=5, **SPHERE)
    assert not np.array_equal(whole.samples[0][:, -2], other.samples[0][:, -2])


# --------------------------------------------------------------------------
# slow: the membrane's F(chi) (run with --runslow)


@pytest.mark.slow
def test_landscape_cli_with_temperature_writes_free_energy(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "jaxvesicle.cli", "landscape", "--level", "3", "--targets", "0.44,0.47,0.5",
           "--k-chi", "2", "--temperature", "5e-4", "--max-steps", "200", "--equilibrate-steps", "200",
           "--sample-steps", "1000", "--out", str(out), "--quiet", "--devices", "one"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    import csv

    from jaxvesicle import io

    rows = list(csv.DictReader(open(out / "free_energy.csv")))
    assert list(rows[0]) == ["chi", "F", "dF", "F_norm"]
    assert min(float(r["F"]) for r in rows) == 0.0
    w = list(csv.DictReader(open(out / "thermal_windows.csv")))
    assert [r["status"] for r in w] == ["sampled"] * 3
    assert (out / "free_energy.png").exists()
    _, state, _, _ = io.read_run(str(out / "run.h5"))
    assert state["thermal_samples"].shape[:2] == (3, 100)
    assert state["free_energy"].shape == (len(rows), 4)


@pytest.mark.slow
def test_thermal_stage_resumes_after_a_crash_to_the_same_free_energy(tmp_path, monkeypatch):
    """A crash inside the third sampling block; --resume then gives the uninterrupted run's
    free_energy.csv and thermal_windows.csv, byte for byte (level 2, the paper preset's windows)."""
    from jaxvesicle import landscape

    opts = LandscapeConfig(level=2, targets="0.3,0.35", max_steps=200, block_steps=20, remesh_every=5,
                           preset="paper", route="fire", k_chi=2.0, temperature=5e-4, equilibrate_steps=40,
                           sample_steps=200, record_every=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", T.OverlapWarning)
        landscape.run_landscape(str(tmp_path / "full"), opts)
        real = engine.batched_block
        calls = {"n": 0}

        def crashing(integrator, n_steps, terms, **kw):
            fn = real(integrator, n_steps, terms, **kw)

            def wrapped(*a):
                if integrator.name == "brownian":
                    calls["n"] += 1
                    if calls["n"] == 3:
                        raise RuntimeError("simulated crash in sampling block 3")
                return fn(*a)
            return wrapped

        monkeypatch.setattr(engine, "batched_block", crashing)
        with pytest.raises(RuntimeError, match="simulated crash"):
            landscape.run_landscape(str(tmp_path / "cut"), opts)
        monkeypatch.setattr(engine, "batched_block", real)
        landscape.run_landscape(str(tmp_path / "cut"), resume=True)
    for name in ("free_energy.csv", "thermal_windows.csv", "landscape.csv"):
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "cut" / name).read_bytes(), name


def test_two_particle_windows_are_reweighted_with_both_biases():
    """Two independent toy coordinates per window, each biased to the window's target: MBAR on
    their mean with the summed bias gives the free energy of the mean of two independent double-well
    coordinates (checked against the exact convolution), not the single coordinate's. The barrier is
    half a kT: a window biases both coordinates to the same target, so the direction x - y must be
    sampled by the fluctuations alone (with a barrier of several kT, the states of one coordinate in
    each well are never visited: a hidden barrier that no reweighting repairs)."""
    barrier, kT, k_chi = 0.25, 0.5, 10.0
    targets = np.linspace(-1.2, 1.2, 9)
    a = T.double_well_windows(targets, barrier=barrier, k_chi=k_chi, kT=kT, n_steps=40_000, seed=3)
    b = T.double_well_windows(targets, barrier=barrier, k_chi=k_chi, kT=kT, n_steps=40_000, seed=4)
    pairs = [np.stack([a[w], b[w]], axis=1) for w in range(targets.size)]
    edges = np.linspace(-1.0, 1.0, 11)
    fe = T.free_energy_profile(pairs, targets, k_chi=k_chi, kT=kT, bins=edges)
    # exact: P(m) of m = (x + y)/2 with x, y independent, each ~ exp(-U/kT)
    x = np.linspace(-2.5, 2.5, 2001)
    p = np.exp(-T.double_well_free_energy(x, barrier=barrier) / kT)
    m = 0.5 * (x[:, None] + x[None, :])
    w = p[:, None] * p[None, :]
    hist, _ = np.histogram(m.ravel(), edges, weights=w.ravel())
    exact = -kT * np.log(hist)
    ref = int(np.argmin(fe.F))
    z = np.delete((fe.F - (exact - exact[ref])) / fe.dF.clip(1e-12), ref)
    assert np.max(np.abs(z)) < 4.0, z
    # the test can tell: reweighting the mean with one bias k/2 (mean - chi*)^2 misses by > 4 sigma
    one = T.free_energy_profile([q.mean(axis=1) for q in pairs], targets, k_chi=k_chi, kT=kT, bins=edges)
    r1 = int(np.argmin(one.F))
    z1 = np.delete((one.F - (exact - exact[r1])) / one.dF.clip(1e-12), r1)
    assert np.max(np.abs(z1)) > 4.0, z1


def test_free_energy_plot_marks_unconverged_zero_temperature_windows(tmp_path):
    from jaxvesicle.plots import plot_free_energy

    fe = [{"chi": c, "F": f, "dF": 1e-4, "F_norm": f / 0.25} for c, f in ((0.40, 0.004), (0.45, 0.0), (0.5, 0.002))]
    ls = [{"chi": 0.42, "E_total_norm": 1.05, "converged": True}, {"chi": 0.48, "E_total_norm": 1.04, "converged": False}]
    plot_free_energy(fe, ls, tmp_path / "f.png", norm=0.25, title="t")
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_sampling_remeshes_more_often_on_finer_meshes():
    # the tangential diffusion between remeshes must stay a fraction of the edge: the interval
    # shrinks with the edge length squared (faces 20 * 4**level), 5 blocks at level 3 and coarser
    assert [T.remesh_blocks(20 * 4 ** lv) for lv in (1, 2, 3, 4, 5, 6)] == [5, 5, 5, 2, 1, 1]
    for bad in (0, -3):
        with pytest.raises(ValueError, match="n_faces"):
            T.remesh_blocks(bad)
