"""The landscape job on several devices, and its CLI's stall report (split from test_landscape.py so
that pytest-xdist can run the two modules on different workers)."""

import csv

import pytest

from jaxvesicle import io


PAD_SCRIPT = r"""
import csv, sys, jax
from jaxvesicle import landscape
assert len(jax.devices()) == 2
# the paper's discretisation with FIRE: padding and sharding do not depend on the preset, and its
# analytic forces compile in a fraction of the autodiff ones (test time)
kw = landscape.LandscapeConfig(level=2, targets="0.1,0.2,0.3", max_steps=60, block_steps=20, remesh_every=2,
                               preset="paper", route="fire")
sharded = landscape.run_landscape(sys.argv[1], kw, devices=jax.devices())
one = landscape.run_landscape(sys.argv[2], kw)
assert len(sharded) == 3 and len(list(csv.DictReader(open(sys.argv[1] + "/landscape.csv")))) == 3
for a, b in zip(sharded, one):
    assert abs(a["chi"] - b["chi"]) < 1e-12 and abs(a["E_total"] - b["E_total"]) < 1e-12, (a, b)
print("ok")
"""


def test_sharded_landscape_pads_an_odd_number_of_windows(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PAD_SCRIPT, str(tmp_path / "a"), str(tmp_path / "b")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    assert not (tmp_path / "a" / "window_03.vtu").exists()  # the padding window is not written


@pytest.mark.slow  # ~40 s; test_sharded_landscape_pads_an_odd_number_of_windows runs the sharded path
def test_cli_devices_cores_splits_the_cpu_and_matches_one_device(tmp_path):
    # --devices cores sets --xla_force_host_platform_device_count before JAX starts (a fresh process)
    import os
    import subprocess
    import sys

    # the paper's discretisation with FIRE: the device split does not depend on the preset, and the
    # analytic forces compile faster than the autodiff ones (test time)
    args = ["landscape", "--level", "2", "--targets", "0.1,0.2", "--max-steps", "120", "--block-steps", "20",
            "--preset", "paper", "--route", "fire", "--quiet"]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    code = "import sys; from jaxvesicle.cli import main; sys.exit(main(sys.argv[1:]))"
    for name, extra in (("cores", ["--devices", "cores"]), ("one", ["--devices", "one"])):
        out = subprocess.run([sys.executable, "-c", code, *args, "--out", str(tmp_path / name), *extra],
                             env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
    from jaxvesicle import umbrella

    cores = umbrella.cpu_core_count()
    assert int(io.read_run(tmp_path / "cores" / "run.h5")[3]["n_devices"]) == cores
    a = list(csv.DictReader(open(tmp_path / "cores" / "landscape.csv")))
    b = list(csv.DictReader(open(tmp_path / "one" / "landscape.csv")))
    for ra, rb in zip(a, b):
        assert abs(float(ra["E_total"]) - float(rb["E_total"])) < 1e-10 and ra["steps"] == rb["steps"]


@pytest.mark.slow  # level-4 physics of the paper's discretisation, about a minute (--runslow)
def test_level4_wrapped_windows_have_the_papers_barrier_outside_and_minimum_inside():
    """Fig. 3, R_p = 0.3, the default (wrapped) start, 3,000 FIRE steps a window.

    E_b/(8 pi kb) -> 1 as chi -> 0 and grows towards 2 outside; outside E_total has a
    maximum above chi = 0.5, inside a minimum near 0.6. The full landscapes are in
    docs/landscapes_paper_discretisation.md (benchmarks/landscapes.py); the measured values of this test are in its
    assertion messages when it fails.
    """
    from jaxvesicle import umbrella as U

    out = U.run_windows(U.single_particle_windows([0.1, 0.3, 0.65, 0.9], radius=0.3, side="outside",
                                                  level=4), max_steps=3000)
    inn = U.run_windows(U.single_particle_windows([0.3, 0.65, 0.9], radius=0.3, side="inside", level=4),
                        max_steps=3000)
    # measured: FIRE stalls at the contact line (docs/numerics.md) in the outside chi* = 0.3 and 0.65 windows (steps
    # 1,500 and 2,400) and the inside 0.9 one (step 900); the others end their 3,000 steps with energy rates
    # of 3.0e-4 - 1.3e-3 (e_tol 1e-4)
    assert [r["status"] for r in out] == ["step budget", "stalled", "stalled", "step budget"]
    assert [r["status"] for r in inn] == ["step budget", "step budget", "stalled"]
    for r in out + inn:
        assert abs(r["chi"] - r["chi_target"]) < 0.05       # the bias holds each window near its chi*
    e_out = [round(r["E_total_norm"], 3) for r in out]
    e_in = [round(r["E_total_norm"], 3) for r in inn]
    eb_out = [round(r["E_bending_norm"], 3) for r in out]
    assert abs(eb_out[0] - 1.0) < 0.05, eb_out               # E_b -> 8 pi kb as chi -> 0
    assert eb_out == sorted(eb_out) and eb_out[-1] > 1.85, eb_out   # ... and towards 2 as chi -> 1
    assert e_out[2] > max(e_out[1], e_out[3]) + 0.02, e_out  # the barrier, above chi = 0.5
    assert e_in[1] < min(e_in[0], e_in[2]) - 0.02, e_in      # the minimum near chi = 0.6


def test_cli_landscape_says_which_windows_stalled(tmp_path, capsys, monkeypatch):
    from jaxvesicle import integrators as I
    from jaxvesicle.cli import main

    # the CLI maps --route names through the one table: a collapsing FIRE registered under "fire"
    monkeypatch.setitem(I.ROUTES, "fire", I.Fire(dt_max_factor=1e-9, f_dec=1e-9))
    assert main(["landscape", "--level", "2", "--targets", "0.1", "--start", "touching", "--block-steps", "11",
                 "--max-steps", "110", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "stalled" in out.splitlines()[1]                       # the window's row
    assert "1 of 1 windows stalled: FIRE's step collapsed" in out
    rows = list(csv.DictReader(open(tmp_path / "landscape.csv")))
    assert rows[0]["status"] == "stalled" and rows[0]["converged"] == "False"
