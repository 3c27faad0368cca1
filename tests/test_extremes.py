"""Numerical stability at the extremes, and what bad input gets (issue 7).

CI part: levels 2-3 and short runs. The level 4-5 runs are marked ``slow``
(``python -m pytest tests/test_extremes.py --runslow``); the long
measurements (stability limits per level, float32 vs float64 at level 4)
are in ``benchmarks/extremes.py``.
"""

import dataclasses
import math
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import checks, driver, dynamics as D, energies as E, remesh as R, umbrella as U
from jaxvesicle.cli import main

def _jittered_sphere(level, frac=0.05, seed=0):
    """Icosphere with radial jitter of ``frac`` mean edges (the benchmark's stability scene)."""
    m = jv.icosphere(level)
    e = np.linalg.norm(m.vertices[m.faces[:, 0]] - m.vertices[m.faces[:, 1]], axis=1).mean()
    r = np.random.default_rng(seed)
    return m.vertices * (1.0 + frac * e * r.standard_normal((m.n_vertices, 1))), m.faces


@jax.jit
def _geometry_and_forces(x, faces):
    """Geometry fields and the Table 1 membrane force of a particle-free mesh (one compile per shape)."""
    g = jv.compute_geometry(x, faces)
    fx, _ = D.compute_forces(x, jnp.zeros((0, 3), x.dtype), faces, D.make_params(dtype=x.dtype), D.Terms(), g)
    return (g.H, g.vertex_area, g.vertex_normal, g.K, g.G), fx


@jax.jit
def _eb_chi(x, faces, center, radius):
    """E_b (kappa_b = 0.01) and chi (rho = 0.01) of a mesh around one particle."""
    g = jv.compute_geometry(x, faces)
    return (E.bending_from_geometry(g, 0.01),
            E.wrapping_fraction_from_geometry(g, x, center, radius, jnp.asarray(0.01, x.dtype)))


@pytest.fixture
def no_compile(monkeypatch):
    """Fail if a block is traced: proves that a check ran before any compilation."""
    def boom(*a, **k):
        raise AssertionError("a block was compiled before the input was checked")

    def boom_stats(state, faces, p, t, first_bad=None):
        boom()

    from jaxvesicle import engine, integrators

    monkeypatch.setattr(integrators, "run_block", boom)
    monkeypatch.setattr(engine, "batched_block", boom)        # the loop's block (cached per arguments)
    monkeypatch.setattr(engine, "energy_terms_jit", boom)     # the loop's start energies
    monkeypatch.setattr(D, "block_stats", boom_stats)


# --------------------------------------------------------------------------
# 2. input validation, messages naming the value and the fix


@pytest.mark.parametrize("kw,msg", [
    (dict(kappa_b=0.0), r"kappa_b must be positive and finite, got 0\.0"),
    (dict(kappa_a=-1.0), r"kappa_a must be positive and finite, got -1\.0"),
    (dict(dt=0.0), r"dt must be positive and finite, got 0\.0"),
    (dict(dt=math.nan), r"dt must be positive and finite, got nan"),
    (dict(gamma=-2.0), r"gamma must be positive and finite, got -2\.0"),
    (dict(radius=[0.3, -0.1]), r"particle radius must be positive, got \[0\.3, -0\.1\]"),
    (dict(radius=[0.3], rho=0.0), r"Morse range rho must be positive, got \[0\.0\]"),
    (dict(radius=[0.3], chi_target=0.0), r"chi\* must lie in \(0, 1\), got \[0\.0\]"),
    (dict(radius=[0.3], chi_target=1.0), r"chi\* must lie in \(0, 1\), got \[1\.0\]"),
])
def test_make_params_names_the_bad_value(kw, msg):
    with pytest.raises(ValueError, match=msg):
        D.make_params(**kw)


def _pole_particle(level, radius, side, shift=0.0):
    m = jv.icosphere(level)
    z = 1.0 + radius if side == "outside" else 1.0 - radius
    return m, np.array([[0.0, 0.0, z + shift]])


@pytest.mark.parametrize("level", [2, 3, 4])
@pytest.mark.parametrize("radius", [0.2, 0.3])
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_touching_particles_pass_silently(level, radius, side):
    m, c = _pole_particle(level, radius, side)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = checks.check_particles(m.vertices, m.faces, c, [radius], 0.01)
    assert rep[0]["side"] == side
    assert abs(rep[0]["gap"]) < 1e-15   # measured 5.6e-17 (round-off)


def test_overlapping_particle_is_refused_with_index_depth_and_fix():
    m, c = _pole_particle(3, 0.3, "outside", shift=-0.05)  # the pole vertex 0.05 inside
    c = np.concatenate([np.array([[0.0, 0.0, -1.3]]), c])   # particle 0 fine, particle 1 overlaps
    with pytest.raises(ValueError, match=r"particle 1 \(radius 0\.3\) overlaps the membrane: vertex \d+ "
                                         r"lies 0\.05 inside the particle, deeper than the tolerance 0\.02 "
                                         r"\(2 rho\); move the centre 0\.05 farther"):
        checks.check_particles(m.vertices, m.faces, c, [0.3, 0.3], 0.01)
    # within the documented tolerance (2 rho) it passes
    m, c = _pole_particle(3, 0.3, "outside", shift=-0.015)
    checks.check_particles(m.vertices, m.faces, c, [0.3], 0.01)


def test_inside_particle_overlap_and_enclosure_are_refused():
    m, c = _pole_particle(3, 0.3, "inside", shift=0.1)
    with pytest.raises(ValueError, match=r"particle 0 \(radius 0\.3\) overlaps the membrane: vertex \d+ lies 0\.1 "):
        checks.check_particles(m.vertices, m.faces, c, [0.3], 0.01)
    with pytest.raises(ValueError, match=r"particle 0 \(radius 1\.5, centre \[0\.0, 0\.0, 0\.0\]\) encloses the "
                                         r"whole membrane: its farthest vertex is 1 from the centre.*radius below 1"):
        checks.check_particles(m.vertices, m.faces, [[0.0, 0.0, 0.0]], [1.5], 0.01)


def test_particle_straddling_a_coarse_mesh_is_refused():
    m = jv.icosphere(1)
    a, b, c = m.vertices[m.faces[0]]
    centroid = (a + b + c) / 3.0  # on a face, far from its vertices
    with pytest.raises(ValueError, match=r"particle 0 in test\.toml \(radius 0\.1\) straddles the membrane: its "
                                         r"centre is only 0 from the membrane surface.*refine the mesh"):
        checks.check_particles(m.vertices, m.faces, centroid[None], [0.1], 0.01, where=" in test.toml")


def test_far_particle_warns_that_it_will_never_wrap():
    m, c = _pole_particle(3, 0.3, "outside", shift=0.2)
    with pytest.warns(checks.ParticleWarning, match=r"particle 0 \(radius 0\.3, outside\) is 0\.2 from the nearest "
                                                    r"membrane vertex \(20 rho > 10 rho\).*will never wrap; move it"):
        rep = checks.check_particles(m.vertices, m.faces, c, [0.3], 0.01)
    assert rep[0]["gap"] == pytest.approx(0.2)
    assert issubclass(checks.ParticleWarning, UserWarning)


@pytest.mark.parametrize("centers,radii,rho,msg", [
    ([[0, 0, 1.3], [0, 0, -1.3]], [0.3], 0.01, r"2 particle centres need 2 radii, got radii of shape \(1,\)"),
    ([[0, 0, np.nan]], [0.3], 0.01, r"particle 0: centre \[0\.0, 0\.0, nan\] is not finite"),
    ([[0, 0, 1.3]], [-0.3], 0.01, r"particle 0: radius must be positive and finite, got -0\.3"),
    ([[0, 0, 1.3]], [0.3], 0.0, r"particle 0: Morse range rho must be positive and finite, got 0\.0"),
    ([[0, 0]], [0.3], 0.01, r"particle centres must have shape \(P, 3\), got \(1, 2\)"),
])
def test_bad_particle_arrays(centers, radii, rho, msg):
    m = jv.icosphere(2)
    with pytest.raises(ValueError, match=msg):
        checks.check_particles(m.vertices, m.faces, centers, radii, rho)


def test_relax_checks_particles_before_compiling(no_compile):
    m, c = _pole_particle(2, 0.3, "outside", shift=-0.1)
    p = D.make_params(radius=[0.3])
    with pytest.raises(ValueError, match=r"particle 0 \(relax start\) \(radius 0\.3\) overlaps the membrane"):
        driver.relax(D.init_state(m.vertices, c), m.faces, p, D.Terms(n_particles=1), max_steps=10)
    m, c = _pole_particle(2, 0.3, "outside", shift=0.5)
    with pytest.warns(checks.ParticleWarning, match="will never wrap"), \
            pytest.raises(AssertionError, match="compiled"):  # it warns, then goes on to compile
        driver.relax(D.init_state(m.vertices, c), m.faces, p, D.Terms(n_particles=1), max_steps=10)


def test_windows_check_particles_before_compiling(no_compile):
    with pytest.raises(ValueError, match=r"radius must lie in \(0, 1\)"):
        U.single_particle_windows([0.5], radius=1.2, level=2)
    with pytest.raises(ValueError, match=r"chi\* must lie in \(0, 1\)"):
        U.single_particle_windows([0.5, 1.0], radius=0.3, level=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        U.single_particle_windows([0.05, 0.95], radius=0.2, side="inside", level=2, start="touching")


@pytest.mark.parametrize("argv,msg", [
    (["landscape", "--radius", "1.5"], r"radius must lie in \(0, 1\) \(the vesicle radius is 1\), got 1\.5"),
    (["landscape", "--targets", "0,0.5"], r"chi\* must lie in \(0, 1\), got \[0\.0\]"),
    (["landscape", "--targets", "0.5", "--k-chi", "-1"], r"k_chi must be non-negative and finite, got -1\.0"),
    (["landscape", "--level", "2", "--block-steps", "0"],
     r"block_steps must be a positive integer, got 0; e\.g\. block_steps=100"),
    (["landscape", "--level", "2", "--max-steps", "0"], r"max_steps must be a positive integer, got 0"),
    (["landscape", "--level", "2", "--e-tol", "-1"], r"e_tol must be >= 0 \(a tolerance\), got -1\.0"),
    (["landscape", "--level", "-1"], r"icosphere level must be an integer in \[0, 8\], got -1"),
    (["landscape", "--level", "2", "--dt", "0"], r"dt must be positive and finite, got 0\.0"),
    (["relax", "--reduced-volume", "0.9", "--dt", "-0.01"], r"dt must be positive and finite, got -0\.01"),
    (["relax", "--reduced-volume", "0.9", "--kappa-b", "0"], r"kappa_b must be positive and finite, got 0\.0"),
    (["relax", "--reduced-volume", "1.2"], r"--reduced-volume must lie in \(0, 1\], got 1\.2"),
])
def test_cli_rejects_bad_input_before_compiling(argv, msg, tmp_path, capsys, no_compile):
    assert main(argv + ["--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxvesicle: error: ")
    assert any(__import__("re").search(msg, line) for line in err.splitlines()), err


@pytest.mark.parametrize("kw,msg", [
    (dict(block_steps=0), r"block_steps must be a positive integer, got 0"),
    (dict(max_steps=2.5), r"max_steps must be a positive integer, got 2\.5"),
    (dict(patience=True), r"patience must be a positive integer, got True"),
    (dict(remesh_every=-1), r"remesh_every must be an integer >= 0 \(0: never\), got -1"),
    (dict(chi_tol=float("nan")), r"chi_tol must be >= 0 \(a tolerance\), got nan"),
    (dict(f_tol="x"), r"f_tol must be a number >= 0, got 'x'"),
])
def test_run_options_are_checked_before_compiling(kw, msg, no_compile):
    b = U.single_particle_windows([0.3], level=2)
    with pytest.raises(ValueError, match=msg):
        U.run_windows(b, **kw)
    checks.check_run_options(block_steps=1, max_steps=1, remesh_every=0, f_tol=math.inf, e_tol=0.0)


# --------------------------------------------------------------------------
# Morse exponentials in float32


@jax.jit
def _morse_all(d, U_, rho):
    e = E.morse(d, U_, rho)
    f = E.morse_derivative(d, U_, rho)
    g = jax.vmap(jax.grad(E.morse), in_axes=(0, None, None))(d, U_, rho)
    return e, f, g


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_morse_is_safe_for_penetration_up_to_R_p(dtype):
    """exp(-2d/rho) at d = -R_p would be exp(6000) for rho = 1e-4: the kernel
    continues linearly below d = -10 rho, so nothing overflows, in float32
    too; autodiff agrees with the analytic derivative everywhere, the switch
    point included."""
    for radius in (0.2, 0.3):
        for rho in (0.01, 1e-3, 1e-4):
            U_ = 2.0 * 0.01 / radius ** 2
            d64 = np.concatenate([np.linspace(-radius, -10 * rho, 200), np.linspace(-10 * rho, 30 * rho, 401)])
            e, f, g = _morse_all(jnp.asarray(d64, dtype), jnp.asarray(U_, dtype), jnp.asarray(rho, dtype))
            tag = f"R_p={radius} rho={rho} {dtype.__name__}"
            assert e.dtype == dtype, tag
            for a in (e, f, g):
                assert bool(jnp.all(jnp.isfinite(a))), tag
            # float32: measured rel. 2.8e-7 (autodiff vs analytic) and 1.9e-7 of the largest value (vs
            # float64) over the six settings, margin 3.5x and 5x; float64: round-off
            tol = 1e-6 if dtype == jnp.float32 else 1e-12
            np.testing.assert_allclose(g, f, rtol=tol, atol=tol * float(jnp.max(jnp.abs(f))), err_msg=tag)
            e64, f64, _ = _morse_all(jnp.asarray(d64), jnp.asarray(U_), jnp.asarray(rho))
            # float32 follows float64 to its own precision, relative to the largest value
            np.testing.assert_allclose(np.asarray(e, np.float64), e64, rtol=0,
                                       atol=tol * float(jnp.max(jnp.abs(e64))), err_msg=tag)
            # the continuation is C1 at -10 rho and keeps the wall repulsive down to d = -R_p
            assert np.all(np.diff(np.asarray(e64[:200])) < 0), tag
            at = jnp.asarray([-10 * rho * (1 + 1e-9), -10 * rho * (1 - 1e-9)] + [0.0] * 599)
            _, f_sw, _ = _morse_all(at, jnp.asarray(U_), jnp.asarray(rho))
            np.testing.assert_allclose(f_sw[0], f_sw[1], rtol=1e-7, err_msg=tag)   # measured 2.0e-8, margin 5x


@partial(jax.jit, static_argnames=("t",))
def _stats_and_forces(state, faces, p, t):
    return D.block_stats(state, faces, p, t), D.compute_forces(state.x, state.centers, faces, p, t)


_block_stats = jax.jit(D.block_stats, static_argnames=("t",))


def test_float32_forces_stay_finite_with_a_vertex_deep_in_the_particle():
    """A membrane vertex up to 0.999 R_p inside the particle, umbrella bias on,
    float32: energies, chi and every force stay finite. Measured limit: the
    bias multiplies the Morse force by 1 + k_chi |chi - chi*| / (4 pi U R_p^2),
    which a deep vertex makes ~1e9, so per-vertex forces reach ~1e19-1e21; the
    diagnostic max |f_i| (a sum of squares) then overflows float32 from ~0.27
    deep at rho = 0.01 (the forces themselves do not), so the diagnostics are
    checked up to 0.1 deep."""
    m = jv.icosphere(2)
    c = np.array([[0.0, 0.0, 1.3]])
    i = int(np.argmax(m.vertices[:, 2]))
    t = D.Terms(n_particles=1, bias=True)
    for rho in (0.01, 1e-3):
        p = D.make_params(radius=[0.3], rho=rho, dtype=jnp.float32)
        for depth in (0.03, 0.1, 0.27, 0.2997):
            x = m.vertices.copy()
            x[i] = c[0] - [0.0, 0.0, 0.3 - depth]
            st, (fx, fc) = _stats_and_forces(D.init_state(x, c, dtype=jnp.float32), jnp.asarray(m.faces), p, t)
            checked = [st.energies, st.chi, fx, fc]
            if rho == 0.01 and depth <= 0.1:
                checked += [st.max_force, st.max_force_density, st.max_normal_force_density]
            for a in checked:
                assert a.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(a))), (rho, depth, a)


# --------------------------------------------------------------------------
# dt at and beyond the stability limit (level 3 here; levels 3-6 in the benchmark)

# measured with `python benchmarks/extremes.py dt` on the jittered sphere:
# level 3 stable at dt = 0.124, unstable at 0.130 (Table 1 moduli, gamma = 1)
DT_LIMIT_L3 = 0.127


def test_a_stable_dt_converges_and_an_unstable_one_is_caught_with_advice():
    x, f = _jittered_sphere(3)
    t = D.Terms(bending=True, area=True)
    res = driver.relax(D.init_state(x), f, D.make_params(dt=0.5 * DT_LIMIT_L3), t, block_steps=100,
                       max_steps=20000, remesh_every=0, e_tol=1e-4)
    assert res.converged, res.last
    e = np.array([r["E_total"] for r in res.history])
    assert np.all(np.diff(e) <= 1e-12 * abs(e[0]))
    dt_bad = 2.0 * DT_LIMIT_L3
    with pytest.raises(driver.DivergenceError,
                       match=rf"diverged in block \d+ .*Try a smaller dt \(now {dt_bad:g}\) or a coarser mesh") as exc:
        driver.relax(D.init_state(x), f, D.make_params(dt=dt_bad), t, block_steps=100, max_steps=20000,
                     remesh_every=0)
    assert bool(jnp.all(jnp.isfinite(exc.value.state.x)))


@pytest.mark.parametrize("kappa_b,kappa_a", [(1e-4, 1.0), (1.0, 1.0), (0.01, 1e-2), (0.01, 1e3)])
def test_very_stiff_and_very_soft_moduli_run_or_say_why_not(kappa_b, kappa_a):
    """The bending limit scales as 1/kappa_b (0.127 at kappa_b = 0.01, level 3):
    kappa_b = 1 is unstable at dt = 0.01 and is caught with the advice; a dt
    under the scaled limit (0.00127) runs. kappa_a = 1e3 stays under its
    rank-one area limit (~A0 / (4 kappa_a sum A_i^2) = 0.013) at dt = 0.01."""
    x, f = _jittered_sphere(3)
    t = D.Terms(bending=True, area=True)
    p = D.make_params(kappa_b=kappa_b, kappa_a=kappa_a, dt=0.01)
    kw = dict(block_steps=100, max_steps=600, remesh_every=0)
    if kappa_b == 1.0:
        with pytest.raises(driver.DivergenceError, match=r"Try a smaller dt \(now 0\.01\)"):
            driver.relax(D.init_state(x), f, p, t, **kw)
        p = dataclasses.replace(p, dt=jnp.asarray(0.5 * DT_LIMIT_L3 * 0.01 / kappa_b))
    res = driver.relax(D.init_state(x), f, p, t, **kw)
    e = np.array([r["E_total"] for r in res.history])
    assert np.all(np.isfinite(e)) and np.all(np.diff(e) <= 1e-12 * abs(e[0]))
    # measured |A / 4 pi - 1|: 1.7e-3, 5.0e-3, 5.0e-3 (kappa_a = 0.01), 4.1e-8 (kappa_a = 1e3); margin 2-5x
    rel = {(1e-4, 1.0): 5e-3, (1.0, 1.0): 1e-2, (0.01, 1e-2): 1.5e-2, (0.01, 1e3): 2e-7}[(kappa_b, kappa_a)]
    assert res.last["area"] == pytest.approx(4 * np.pi, rel=rel)


# --------------------------------------------------------------------------
# chi* = 0.05 and 0.95, R_p = 0.2 and 0.3, outside and inside


def _extreme_batch(level, dtype=jnp.float64):
    bs, labels = [], []
    for R_ in (0.2, 0.3):
        for side in ("outside", "inside"):
            bs.append(U.single_particle_windows([0.05, 0.95], radius=R_, side=side, level=level, dtype=dtype,
                                                start="touching"))
            labels += [(R_, side, 0.05), (R_, side, 0.95)]
    cat = lambda *xs: jnp.concatenate(xs) if isinstance(xs[0], jax.Array) else np.concatenate(xs)  # noqa: E731
    return U.WindowBatch(state=jax.tree_util.tree_map(cat, *[b.state for b in bs]),
                         faces=np.concatenate([b.faces for b in bs]),
                         params=jax.tree_util.tree_map(cat, *[b.params for b in bs]),
                         terms=bs[0].terms, targets=np.concatenate([b.targets for b in bs])), labels


def _assert_sensible(rows, labels, statuses):
    """Each window ends with its measured status (``statuses``, one per window); a converged one
    near its target; never NaN; the reported chi and E_b are those of the reported mesh."""
    assert len(rows) == len(labels) == len(statuses)
    for (R_, side, target), r, want in zip(labels, rows, statuses):
        tag = f"R_p={R_} {side} chi*={target}: {r['status']}"
        assert r["status"] == want, tag
        assert np.all(np.isfinite(r["x"])), tag
        for k in ("chi", "E_total", "E_bending", "E_adhesion", "E_bias"):
            assert math.isfinite(r[k]), tag
        assert r["converged"] == (r["status"] == "converged")
        c = jnp.asarray([0.0, 0.0, 1.0 + R_ if side == "outside" else 1.0 - R_])
        eb, chi = _eb_chi(jnp.asarray(r["x"], jnp.float64), jnp.asarray(r["faces"]), c, jnp.asarray(R_))
        # float64: measured equal to the bit; float32 (rows against their float64 re-evaluation):
        # measured rel. 3.0e-6 (chi) and 2.3e-7 (E_b) at most, margin about 7x and 9x
        f64 = r["x"].dtype == np.float64
        np.testing.assert_allclose(r["chi"], float(chi), rtol=1e-12 if f64 else 2e-5, err_msg=tag)
        np.testing.assert_allclose(r["E_bending"], float(eb), rtol=1e-12 if f64 else 2e-6, err_msg=tag)
        if r["converged"]:
            # the bias k/2 (chi - chi*)^2 holds chi within ~0.05 of chi* (dynamics.DEFAULT_K_CHI)
            assert abs(r["chi"] - target) < 0.05, tag
        elif not r["status"].startswith("diverged"):   # (one that diverges in its first block stays at step 0)
            assert r["steps"] >= 1, tag


def test_extreme_targets_level3_and_float32_against_float64():
    b64, labels = _extreme_batch(3)
    # measured (FIRE), float64 and float32 alike: every chi* = 0.05 window converges by step 300 or
    # 400 (600 leaves two blocks' margin); every chi* = 0.95 window (touching start) is still far off
    # at 600 steps (chi 0.04-0.18): step budget
    statuses = ["converged" if target == 0.05 else "step budget" for _, _, target in labels]
    rows64 = U.run_windows(b64, route="fire", block_steps=100, max_steps=600)
    _assert_sensible(rows64, labels, statuses)
    # the converged chi = 0.075: the bias balances the adhesion force 4 pi u kappa_b, 0.251 / k_chi
    # = 0.025 above the target
    for (R_, side, target), r in zip(labels, rows64):
        if target == 0.05:
            # measured within 2.2e-5 of it, margin 4.5x
            assert r["chi"] == pytest.approx(0.05 + 4 * np.pi * 2.0 * 0.01 / D.DEFAULT_K_CHI, abs=1e-4)

    b32, _ = _extreme_batch(3, jnp.float32)
    rows32 = U.run_windows(b32, route="fire", block_steps=100, max_steps=600)
    _assert_sensible(rows32, labels, statuses)
    for (R_, side, target), r64, r32 in zip(labels, rows64, rows32):
        assert r32["x"].dtype == np.float32
        if target == 0.05:  # both converged: the same equilibrium
            assert abs(r32["chi"] - r64["chi"]) < 1e-4   # measured 1.4e-5 at most, margin 7x
            assert abs(r32["E_bending"] - r64["E_bending"]) < 1e-5 * r64["E_bending"]   # measured 1.5e-6, 7x


def test_float32_evaluation_of_one_mesh_matches_float64():
    x, f = _jittered_sphere(3)
    c = np.array([0.0, 0.0, 1.3])
    out = {}
    for dt in (jnp.float32, jnp.float64):
        eb, chi = _eb_chi(jnp.asarray(x, dt), jnp.asarray(f), jnp.asarray(c, dt), jnp.asarray(0.3, dt))
        out[dt] = (float(eb), float(chi))
    eb64, chi64 = out[jnp.float64]
    eb32, chi32 = out[jnp.float32]
    assert abs(eb32 - eb64) < 1e-6 * eb64   # measured 1.1e-7, margin 9x
    assert abs(chi32 - chi64) < 5e-7       # measured 7.7e-8, margin 6.5x


def test_a_diverged_window_reports_the_numbers_of_its_returned_mesh():
    """A window that diverges in its first block used to report chi = NaN, and one
    that diverges right after a remesh reported the numbers of the mesh before
    the remesh (level 4, R_p = 0.2 outside, chi* = 0.95: 0.945 reported, 0.727
    on the returned mesh). Every reported number now belongs to the returned mesh."""
    b = U.single_particle_windows([0.3, 0.3], radius=0.3, level=2, start="touching")
    b = dataclasses.replace(b, params=dataclasses.replace(b.params, dt=jnp.asarray([0.003, 0.03])))
    rows = U.run_windows(b, route="euler", block_steps=20, max_steps=100, remesh_every=1)
    # measured: window 0 ends its 100 steps with an energy rate of 4.2e-4 (e_tol 1e-4, two passing
    # blocks needed); window 1 diverges in its first block and stays at step 0
    _assert_sensible(rows, [(0.3, "outside", 0.3)] * 2, ["step budget", "diverged: NaN/inf at step 8 (block 1)"])
    assert rows[1]["steps"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("level", [4, 5])
def test_extreme_targets_level4_5(level):
    """Measured (FIRE, touching start): at level 4 every chi* = 0.05 window converges (by step 300-400,
    R_p = 0.3 outside by 2,500); at level 5 only the inside ones do (300-400), the outside ones are
    still short of it (chi 0.044-0.063) at 4,000 steps and at 10,000. Every chi* = 0.95 window is far
    from its target at 4,000 steps (chi 0.08-0.70). Run to 10,000 steps, the two level-4 chi* = 0.95
    outside windows diverge (inverted triangles at step ~6,000, NaN at step 6,344): the budget of 4,000
    keeps them to the outcome measured with 1.5x margin."""
    b, labels = _extreme_batch(level)
    rows = U.run_windows(b, route="fire", block_steps=100, max_steps=4000)
    statuses = ["converged" if target == 0.05 and (level == 4 or side == "inside") else "step budget"
                for _, side, target in labels]
    _assert_sensible(rows, labels, statuses)


# --------------------------------------------------------------------------
# degenerate and nearly degenerate triangles


def test_sliver_stays_finite_and_flips_repair_it():
    m = jv.icosphere(2)
    x = m.vertices.copy()
    a, b, c = m.faces[0]
    mid = 0.5 * (x[a] + x[b])
    x[c] = mid + 1e-6 * (x[c] - mid)  # c almost on the edge a-b: a 180-degree sliver
    jv.validate_mesh(x, m.faces)      # topologically fine
    fields, fx = _geometry_and_forces(jnp.asarray(x), jnp.asarray(m.faces))
    for a_ in (*fields, fx):
        assert bool(jnp.all(jnp.isfinite(a_)))
    with pytest.warns(checks.MeshWarning, match=r"sliver triangles \(smallest angle 0\.000\d+ deg < 1 deg.*"
                                                r"run remesh\.regularize"):
        rep = checks.check_mesh_defects(x, m.faces)
    assert rep["slivers"].size >= 1 and rep["folded"].size == 0
    y, f2, info = R.regularize(x, m.faces, averaging=None)  # flips only
    assert info["n_flipped"] >= 1
    jv.validate_mesh(y, f2)
    assert R.mesh_quality(y, f2)["min_angle_deg"] > 10.0
    assert checks.mesh_defects(y, f2)["slivers"].size == 0


def test_vertex_pushed_across_its_neighbours_is_reported_and_averaging_repairs_it(no_compile):
    m = jv.icosphere(2)
    x = m.vertices.copy()
    i = 0
    ring = np.unique(m.faces[(m.faces == i).any(axis=1)])
    ring = ring[ring != i]
    n = x[i] / np.linalg.norm(x[i])
    d = x[ring[0]] - x[i]
    d -= np.dot(d, n) * n
    x[i] = x[i] + 1.5 * d  # across the neighbour: part of its fan folds over
    jv.validate_mesh(x, m.faces)  # validate_mesh checks topology, not shape
    fields, fx = _geometry_and_forces(jnp.asarray(x), jnp.asarray(m.faces))
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in (*fields, fx))
    rep = checks.mesh_defects(x, m.faces)
    assert rep["folded"].size == 2
    with pytest.raises(ValueError, match=r"mesh \(relax start\): 2 triangles are folded over \(first: face \d+, "
                                         r"vertices \[.*\]\).*remesh\.regularize.*edge flips alone cannot"):
        driver.relax(D.init_state(x), m.faces, D.make_params(), D.Terms(), max_steps=10)
    y, f2, _ = R.regularize(x, m.faces, averaging=None)
    assert checks.mesh_defects(y, f2)["folded"].size > 0  # flips cannot repair a fold
    y, f2, _ = R.regularize(x, m.faces)  # vertex averaging can
    assert checks.mesh_defects(y, f2)["folded"].size == 0
    jv.validate_mesh(y, f2)


def test_folded_count_matches_the_dynamics_inversion_check():
    m = jv.icosphere(2)
    x = m.vertices.copy()
    i = 0
    ring = np.unique(m.faces[(m.faces == i).any(axis=1)])
    ring = ring[ring != i]
    n = x[i] / np.linalg.norm(x[i])
    for s in (0.5, 1.5, 2.5):
        d = x[ring[0]] - m.vertices[i]
        d -= np.dot(d, n) * n
        y = m.vertices.copy()
        y[i] = m.vertices[i] + s * d
        st = _block_stats(D.init_state(y), jnp.asarray(m.faces), D.make_params(), D.Terms())
        assert checks.mesh_defects(y, m.faces)["folded"].size == int(st.n_inverted)


def test_vertex_pushed_through_its_neighbours_plane_stays_finite_and_relaxes_back():
    m = jv.icosphere(2)
    x = m.vertices.copy()
    i = 0
    ring = np.unique(m.faces[(m.faces == i).any(axis=1)])
    ring = ring[ring != i]
    n = x[i] / np.linalg.norm(x[i])
    x[i] = x[ring].mean(axis=0) - 0.1 * n  # a pit 0.1 below the plane of its neighbours
    fields, fx = _geometry_and_forces(jnp.asarray(x), jnp.asarray(m.faces))
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in (*fields, fx))
    rep = checks.mesh_defects(x, m.faces)
    assert rep["folded"].size == 0  # a pit is a valid (concave) surface, not a fold
    res = driver.relax(D.init_state(x), m.faces, D.make_params(dt=0.005), D.Terms(), block_steps=100,
                       max_steps=3000, remesh_every=0)
    y = np.asarray(res.state.x)
    assert np.dot(y[i] - y[ring].mean(axis=0), n) > 0  # the bending force pushed it back out
