"""The equilibrium mode's parts: triangle-quadrature adhesion, normal-projected forces (issue 19)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import energies as E

R_P, RHO = 0.3, 0.01


def sphere_morse_integral(center_distance, radius=R_P, rho=RHO, rv=1.0, nodes=200, pieces=60):
    """``int morse(|x - c| - R_p, 1, rho) dA`` over the sphere of radius rv (1-D, independent).

    With s = |x - c| the area between s and s + ds is ``2 pi rv s ds / D`` (D = |c|), so the
    integral is ``int_{|rv-D|}^{rv+D} 2 pi (rv / D) s morse(s - R_p) ds``: composite
    Gauss-Legendre, the pieces packed where the Morse well is (s near R_p).
    """
    a, b = abs(rv - center_distance), rv + center_distance
    cuts = sorted({a, b, *[min(max(radius + k * rho, a), b) for k in (-10, -3, 0, 3, 10, 30, 100)]})
    xg, wg = np.polynomial.legendre.leggauss(nodes)
    total = 0.0
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        edges = np.linspace(lo, hi, pieces + 1)
        for l, h in zip(edges[:-1], edges[1:]):
            s = 0.5 * (h - l) * xg + 0.5 * (h + l)
            m = np.asarray(E.morse(jnp.asarray(s - radius), 1.0, rho))
            total += 0.5 * (h - l) * np.sum(wg * 2.0 * np.pi * rv * s / center_distance * m)
    return total


_energy_terms = jax.jit(D.energy_terms, static_argnames=("t",))


def chi_of_mesh(level, gap, rule):
    m = jv.icosphere(level)
    t = D.Terms(n_particles=1, adhesion_rule=rule)
    p = D.make_params(radius=[R_P], rho=RHO)
    _, chi = _energy_terms(jnp.asarray(m.vertices), jnp.asarray([[0.0, 0.0, 1.0 + R_P + gap]]),
                           jnp.asarray(m.faces), p, t=t)
    return float(chi[0])


def test_the_one_dimensional_reference_is_converged():
    for gap in (0.0, -0.005):
        coarse = sphere_morse_integral(1.0 + R_P + gap, nodes=100, pieces=30)
        fine = sphere_morse_integral(1.0 + R_P + gap)
        assert abs(coarse / fine - 1.0) < 1e-12     # measured: agree to round-off


@pytest.mark.parametrize("gap", [0.0, -0.005], ids=["touching", "overlapping"])
def test_vertex_and_quadrature_chi_converge_to_the_continuum_integral(gap):
    exact = E.chi_from_unit_adhesion(sphere_morse_integral(1.0 + R_P + gap), R_P)
    err = {rule: [abs(chi_of_mesh(lv, gap, rule) / exact - 1.0) for lv in (3, 4, 5)] for rule in ("vertex", "quad4")}
    # measured (touching / overlapping), levels 3, 4, 5: vertex 1.8e-2 / 0.47, 1.1e-2 / 2.5e-2,
    # 2.8e-4 / 2.2e-4 (level 6: 6.7e-5 / 4.4e-5); quad4 0.62 / 0.55, 0.20 / 0.13, 0.052 / 0.026
    # (level 6: 0.013 / 0.0058): the linear interpolation of d across a triangle is second order,
    # the error falls about 4x per level from level 4 on
    for rule, e in err.items():
        assert e[0] > e[1] > e[2], (rule, e)
    assert err["vertex"][2] < 1e-3
    assert err["quad4"][2] < 0.08
    assert 3.3 < err["quad4"][1] / err["quad4"][2] < 5.2


@pytest.mark.parametrize("rule", ["vertex", "quad1", "quad4", "quad16"])
def test_a_mesh_lying_on_the_particle_gives_its_own_area(rule):
    m = jv.icosphere(3, R_P)
    c = np.array([[0.2, -0.1, 0.4]])
    t = D.Terms(n_particles=1, adhesion_rule=rule)
    _, chi = D.energy_terms(jnp.asarray(m.vertices + c), jnp.asarray(c), jnp.asarray(m.faces),
                            D.make_params(radius=[R_P], rho=RHO), t)
    area = float(jv.geometry.total_area(m.vertices, m.faces))
    assert float(chi[0]) == pytest.approx(area / (4 * np.pi * R_P ** 2), rel=1e-12)


def test_triangle_rules():
    for n in (1, 4, 9, 16, 64):
        bary, w = E.triangle_rule(n)
        assert bary.shape == (n, 3) and np.all(bary > 0) and abs(w.sum() - 1.0) < 1e-15
        np.testing.assert_allclose(bary.sum(axis=1), 1.0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(w @ bary, [1 / 3, 1 / 3, 1 / 3], rtol=0, atol=1e-15)   # exact for linear
    # a quadratic, lambda_1^2 (mean over the triangle 1/6): the error falls as 1/n^2 (4x per halving)
    errs = [abs(E.triangle_rule(n * n)[1] @ E.triangle_rule(n * n)[0][:, 1] ** 2 - 1 / 6) for n in (1, 2, 4)]
    assert errs[0] > 3.5 * errs[1] > 3.5 * 3.5 * errs[2] > 0
    for bad in (2, 5, 0):
        with pytest.raises(ValueError, match="n\\^2 points"):
            E.triangle_rule(bad)
    with pytest.raises(ValueError, match="adhesion_rule must be one of"):
        D.Terms(n_particles=1, adhesion_rule="quad3")


# The quadrature adhesion's forces against -grad and the normal projection against autodiff are
# tested with the production path in tests/test_production_forces.py (every mode, P and bias).


def test_the_default_job_converges_to_a_fixed_point_of_relax_then_remesh(tmp_path):
    """The landscape job on its defaults (the equilibrium preset) at a setting the suite can
    afford: level 3, one window. It ends converged, below the force tolerance, with the energy
    before its last three remeshes flat to 1e-4 (measured: 3,500 steps, 11 remeshes, energies
    0.261471, 0.261479, 0.261466: 3e-5 and 5e-5)."""
    from jaxvesicle import io, landscape

    cfg = landscape.LandscapeConfig(level=3, targets="0.3")
    assert (cfg.preset, cfg.adhesion, cfg.forces, cfg.test, cfg.route) == (
        "equilibrium", "quad4", "normal", "equilibrium", "fire")
    rows = landscape.run_landscape(str(tmp_path), cfg)
    assert [r["status"] for r in rows] == ["converged"]
    assert rows[0]["max_normal_force_density"] < cfg.f_tol == 1e-3
    _, arrays, _, _ = io.read_run(tmp_path / "run.h5")
    e_pre = np.asarray(arrays["e_pre"])[0]
    assert e_pre.shape == (3,) and np.all(np.isfinite(e_pre))
    assert np.all(np.abs(np.diff(e_pre)) <= 1e-4 * np.abs(e_pre[1:]))
    assert int(np.asarray(arrays["n_cycles"])[0]) >= 3          # it went through remesh cycles
    assert abs(rows[0]["chi"] - 0.3) < 0.05                    # measured 0.2606 (k_chi = 10 holds it there)
    # eq. (14) on the same mesh reads 0.3195: at level 3 (edge 0.1) the two rules differ by 0.06
    assert 0.3 < rows[0]["chi_vertex"] < 0.34


def test_the_unrelaxed_cycle_grows_with_the_mesh():
    """Equilibrium preset: 40 blocks up to the level-5 icosphere (20,480 triangles), then in
    proportion to the triangles (FIRE's relaxation of the mesh-scale modes ~ 1 / l^2); the paper
    preset's rate-test schedule does not depend on the mesh; an explicit value is kept."""
    from jaxvesicle.config import LandscapeConfig
    from jaxvesicle.umbrella import PRESETS

    eq, paper = PRESETS["equilibrium"], PRESETS["paper"]
    assert [eq.remesh_blocks(20 * 4 ** lv) for lv in (2, 3, 4, 5, 6)] == [40, 40, 40, 40, 160]
    assert eq.remesh_blocks(20481) == 80                      # rounded up
    assert [paper.remesh_blocks(20 * 4 ** lv) for lv in (3, 5)] == [5, 5]
    assert [LandscapeConfig(level=lv).remesh_every for lv in (4, 5, 6)] == [40, 40, 160]
    assert LandscapeConfig(level=5, remesh_every=7).remesh_every == 7
    assert LandscapeConfig(level=5, preset="paper").remesh_every == 5


def test_the_step_budget_follows_the_unrelaxed_cycle_in_the_equilibrium_preset():
    """40,000 steps a window up to level 5, then four times per level, as the longest unrelaxed
    cycle (`Preset.remesh_blocks`: the budget is ten of them), and 1 + gain / 2 times that on a
    graded mesh (the default for one particle: twice up to level 4, gain 2, and 1.5 times from
    level 5, gain 1); the paper preset keeps 10,000; an explicit budget is kept."""
    from jaxvesicle.config import LandscapeConfig
    from jaxvesicle.umbrella import PRESETS

    eq, paper = PRESETS["equilibrium"], PRESETS["paper"]
    assert [eq.step_budget(20 * 4 ** lv) for lv in (2, 3, 4, 5, 6)] == [40_000, 40_000, 40_000, 40_000, 160_000]
    assert eq.step_budget(20481) == 80_000                    # rounded up to whole reference meshes
    for lv in (4, 5, 6):                                      # ten of the longest unrelaxed cycles
        n = 20 * 4 ** lv
        assert eq.step_budget(n) == 10 * eq.remesh_blocks(n) * 100
    assert [paper.step_budget(20 * 4 ** lv) for lv in (3, 6)] == [10_000, 10_000]
    assert [eq.step_budget(20 * 4 ** 5, g) for g in (0, 1, 2.0)] == [40_000, 60_000, 80_000]
    with pytest.raises(ValueError, match="grading must be a number >= 0"):
        eq.step_budget(20 * 4 ** 5, -1.0)
    assert [LandscapeConfig(level=lv).max_steps for lv in (3, 4, 5, 6)] == [80_000, 80_000, 60_000, 240_000]
    assert [LandscapeConfig(level=lv, grading=0).max_steps for lv in (3, 4, 5, 6)] == [40_000, 40_000, 40_000,
                                                                                        160_000]
    assert LandscapeConfig(level=5, grading=1).max_steps == 60_000
    assert LandscapeConfig(level=4, particles=2).max_steps == 40_000           # two particles: even mesh
    assert LandscapeConfig(level=5, max_steps=300).max_steps == 300
    assert LandscapeConfig(level=5, preset="paper").max_steps == 10_000
