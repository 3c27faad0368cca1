"""The axisymmetric continuum reference, benchmarks/continuum.py (issue 19, item 4).

Fast checks (small grids, no sweeps); the tolerances come from the measurements in
docs/continuum.md (`python benchmarks/continuum.py --verify`):

- free sphere: E_b/(8 pi kb) - 1 = 1.65e-4, 4.11e-5, 1.03e-5 at N = 50, 100, 200 (ratio 4.00);
- R_p = 0.3 outside, chi* = 0.5: E_total/(8 pi kb) = 1.10972, 1.10864, 1.10841 at N = 50, 100,
  200 (order 2.2; Richardson from N = 200, 400, 800: 1.108336);
- multiplier slope 0.24277 against the central difference 0.24265 (N = 100, +-0.01);
- extrema: outside maximum 1.1246 at chi 0.62, inside minimum 0.7480 at chi 0.58 (N = 100).
"""
import ast
import csv
import importlib.util
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).parent.parent
SCRIPT = ROOT / "benchmarks" / "continuum.py"
_spec = importlib.util.spec_from_file_location("continuum", SCRIPT)
C = importlib.util.module_from_spec(_spec)
sys.modules["continuum"] = C          # dataclasses look their module up there
_spec.loader.exec_module(C)


def test_the_reference_is_independent_of_the_package():
    tree = ast.parse(SCRIPT.read_text())
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mods.add((node.module or "").split(".")[0])
    assert "jaxvesicle" not in mods and "jax" not in mods
    assert mods <= {"__future__", "os", "argparse", "csv", "dataclasses", "math", "sys", "time",
                    "numpy", "scipy", "ctypes"}


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_gradient_and_hessian_against_finite_differences(side):
    P = C.Params(rp=0.3, side=side)
    x, G = C.start_state(P, 0.5, 40)
    x = x + 1e-3 * np.random.default_rng(0).standard_normal(len(x))
    ev = C.evaluate(x, P, G, grads=True)

    def energy(xx, w):
        c = C.forward(xx[None, :], P, G)
        return w[0] * (c["Eb"][0] + c["Ea"][0]) + w[1] * c["Ead"][0] + w[2] * c["g"][0]

    eye = np.eye(len(x))
    for key, w in (("gE", (1, 1, 0)), ("gad", (0, 1, 0)), ("gg", (0, 0, 1))):
        fd = np.array([(energy(x + 1e-6 * e, w) - energy(x - 1e-6 * e, w)) / 2e-6 for e in eye])
        assert np.max(np.abs(fd - ev[key])) < 1e-6 * np.max(np.abs(fd)), key
    args = dict(chi_target=0.5, lam_g=0.3, lam_chi=0.05)
    H = C.al_hessian(x, P, G, **args)
    fd = np.array([(C.al_gradient(x + 1e-6 * e, P, G, **args) - C.al_gradient(x - 1e-6 * e, P, G, **args))
                   / 2e-6 for e in eye])
    assert np.max(np.abs(H - 0.5 * (fd + fd.T))) < 1e-6 * np.max(np.abs(H))


def test_free_sphere_energy_is_8_pi_kb_at_second_order():
    eb50, ea50, a50, _ = C.free_sphere(50)
    eb100, ea100, a100, _ = C.free_sphere(100)
    assert 0 < eb100 - 1.0 < 5e-5
    assert abs((eb50 - 1.0) / (eb100 - 1.0) - 4.0) < 0.05
    assert ea50 < 1e-15 and ea100 < 1e-15
    assert abs(a100 - C.A0) < 1e-9


def test_grid_doubling_outside_half_wrapped():
    gd = C.grid_doubling(C.Params(rp=0.3, side="outside"), 0.5, ns=(50, 100, 200))
    E = gd["E_total"]
    assert abs(E[2] - E[1]) < 3e-4 and abs(E[1] - E[0]) < 1.5e-3
    assert 1.8 < gd["order"] < 2.6
    # the converged value (Richardson from N = 200, 400, 800 in docs/continuum.md)
    assert abs(gd["richardson"] - 1.108336) < 5e-5


def test_constraint_is_exact_and_the_multiplier_is_the_slope():
    P = C.Params(rp=0.3, side="outside")
    r = C.solve_window(P, 0.5, 100)
    assert abs(r["chi"] - 0.5) < 1e-9
    assert abs(r["E_ad_norm"] + 0.5) < 1e-9          # u = 2: E_ad/(8 pi kb) = -chi
    lam_slope, fd_slope = C.slope_check(P, 0.5, n=100)
    assert abs(lam_slope - fd_slope) < 1e-3


def test_bending_energy_limits():
    for side in ("outside", "inside"):
        P = C.Params(rp=0.3, side=side)
        assert abs(C.solve_window(P, 0.02, 100)["E_b"] - 1.0) < 1e-3
    # towards 16 pi kb: 1.967 outside, 1.898 inside at chi* = 0.98
    assert C.solve_window(C.Params(rp=0.3, side="outside"), 0.98, 100)["E_b"] > 1.95
    assert C.solve_window(C.Params(rp=0.3, side="inside"), 0.98, 100)["E_b"] > 1.88


def test_outside_maximum_and_inside_minimum_above_half():
    out = C.landscape(C.Params(rp=0.3, side="outside"), [0.5, 0.6, 0.7], n=100, sweeps=False)
    chi, e = C.extremum(out, "max")
    assert 0.6 < chi < 0.65 and abs(e - 1.1246) < 1e-3
    ins = C.landscape(C.Params(rp=0.3, side="inside"), [0.5, 0.6, 0.7], n=100, sweeps=False)
    chi, e = C.extremum(ins, "min")
    assert 0.55 < chi < 0.62 and abs(e - 0.7480) < 1e-3
    assert C.extremum(out, "min") is None and C.extremum(ins, "max") is None


def test_sharp_contact_limit_raises_the_energy_as_sqrt_rho():
    rhos = (0.01, 0.005, 0.0025)
    vals = [C.solve_window(C.Params(rp=0.3, side="outside", rho=r), 0.5, 100)["E_total"] for r in rhos]
    assert vals[0] < vals[1] < vals[2]
    a, p = C.extrapolate(rhos, vals)
    assert 0.4 < p < 0.8 and a > vals[2] + 0.02


def test_large_outside_particle_has_a_pressed_branch():
    P = C.Params(rp=0.4, side="outside")
    low, high = C.solve_window(P, 0.6, 100), C.solve_window(P, 0.8, 100)
    assert not C.pressed(low) and abs(low["chi_geom"] - 0.59) < 0.02
    # at chi* = 0.8 the membrane wraps geometrically to 0.85 and presses into the soft wall
    assert C.pressed(high) and high["chi_geom"] > 0.83


def test_cli_writes_the_table(tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(SCRIPT), "--targets", "0.4,0.5", "--n", "60",
                          "--no-sweeps", "--out", str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "| 0.50 | 0.5000 |" in out.stdout
    path = tmp_path / "continuum_rp0.3_outside_rho0.01.csv"
    rows = list(csv.DictReader(path.open()))
    assert [float(r["chi_target"]) for r in rows] == [0.4, 0.5]
    assert all(math.isfinite(float(r["E_total"])) for r in rows)
