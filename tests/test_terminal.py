"""What the command line tells its user: --version, every option's default and unit in --help,
progress bars with a total and a "compiling" first block, relax's reached v beside its target
(and the target reached by default), and exit status 3 when a scene's stage diverges."""
import argparse
import importlib.metadata
import json

import meshio
import numpy as np
import pytest

from jaxvesicle import cli
from jaxvesicle.cli import main


def test_version_is_the_installed_packages(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxvesicle {importlib.metadata.version('jaxvesicle')}"


def _subparsers():
    p = cli.build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


# options counted in whole units of their own name (a level, a number of particles): no unit to state
UNITLESS_INTS = {"--level", "--particles"}


def test_every_option_states_its_default_and_numbers_their_unit():
    fmt = cli.HelpFormatter("jaxvesicle")
    for name, sp in _subparsers().items():
        for a in sp._actions:
            if not a.option_strings or a.option_strings == ["-h", "--help"]:
                continue
            text = fmt._get_help_string(a)
            assert "default" in text, (name, a.option_strings, text)
            if a.type in (int, float) and a.option_strings[0] not in UNITLESS_INTS:
                assert "[" in text and "]" in text, (name, a.option_strings, text)   # e.g. [length], [steps]
    # the formatter refuses an option left at None that does not say what its default is
    bad = argparse.ArgumentParser(formatter_class=cli.HelpFormatter)
    bad.add_argument("--x", type=float, help="an option")
    with pytest.raises(ValueError, match="--x: its help must say what the default is"):
        bad.format_help()


def test_relax_and_landscape_default_to_the_same_level():
    from jaxvesicle.config import LandscapeConfig, RelaxConfig

    assert RelaxConfig(0.65).level == LandscapeConfig().level == 4


def test_relax_reaches_the_target_by_default_and_the_paper_preset_is_table1(tmp_path, capsys):
    # level 3 (the default level 4 takes 1,300 steps, 10 s); both presets share one compilation
    rc = main(["relax", "--reduced-volume", "0.65", "--level", "3", "--out", str(tmp_path / "stiff")])
    assert rc == 0
    out, err = capsys.readouterr()
    s = json.loads((tmp_path / "stiff" / "summary.json").read_text())
    assert s["preset"] == "stiff" and (s["kappa_a"], s["kappa_v"]) == (100.0, 100.0) and s["route"] == "precond"
    assert s["converged"] and abs(s["reduced_volume"] / 0.65 - 1) < 0.005      # the 0.5%; measured +0.11%
    assert f"reached v = {s['reduced_volume']:.5f}, target 0.65 (+0.11%" in out
    # the bar: the step budget as its total, "compiling" until the first block, v beside its target
    assert "/20000" in err and cli.COMPILING in err and "(target 0.65)" in err
    rc = main(["relax", "--reduced-volume", "0.65", "--level", "3", "--preset", "paper", "--quiet",
               "--out", str(tmp_path / "paper")])
    assert rc == 0
    p = json.loads((tmp_path / "paper" / "summary.json").read_text())
    # Table 1's soft penalties trade area and volume for bending energy: about 0.703 (the README's)
    assert (p["kappa_a"], p["kappa_v"]) == (1.0, 2.0) and p["converged"]
    assert abs(p["reduced_volume"] - 0.703) < 0.001
    # final.vtu carries the point data (tests/test_paraview.py checks their values)
    m = meshio.read(tmp_path / "stiff" / "final.vtu")
    assert {"H", "G", "vertex_area", "normal", "normal_force_density"} <= set(m.point_data)
    assert m.point_data["vertex_area"].sum() == pytest.approx(s["area"], rel=1e-9)


def test_landscape_bar_shows_the_windows_converged_and_their_energies():
    info = {"block": 7, "status": ["converged", "running", "step budget", "diverged: NaN at step 8 (block 1)"],
            "chi": np.array([0.1, 0.2, 0.3, 0.4]), "max_normal_force_density": np.array([1e-4, 2e-2, 3e-3, 0.5]),
            "energies": np.zeros((4, 7)), "step": np.array([700, 700, 700, 100])}
    norm = 8 * np.pi * 0.01
    info["energies"][:, 6] = np.array([1.0, 1.1, 1.2, 1.3]) * norm
    post = cli._landscape_postfix(info)
    assert post["converged"] == "1/4" and post["running"] == 1 and post["max|f.n|/A"] == "0.5"
    assert post["E_tot/8pi kb"] == "1.000 1.100 1.200 1.300" and post["chi"] == "0.10 0.20 0.30 0.40"


TINY_DIVERGING = """
name = "tiny-diverging"
[vesicle]
level = 2
[dynamics]
route = "euler"
dt = 20.0
block_steps = 20
[[particles]]
radius = 0.4
site = "top"
[[stages]]
name = "one"
max_steps = 40
[output]
png = false
"""


def test_run_exits_3_and_says_so_when_a_stage_diverges(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(TINY_DIVERGING)
    rc = main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet", "--movie", "gif"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "jaxvesicle: stage 1 (one) diverged" in err, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["stages"][0]["status"].startswith("diverged")
    # the outputs of the last good state are there
    assert (tmp_path / "o" / "final.vtu").exists() and (tmp_path / "o" / "snapshots.pvd").exists()
    assert (tmp_path / "o" / "snapshots.gif").stat().st_size > 1000    # --movie: the frames up to there


def test_run_exit_status_of_stopped_stages_and_failed_equilibrium_checks(capsys):
    ok = {"stages": [{"name": "a", "status": "converged"}, {"name": "b", "status": "step budget"}],
          "equilibrium": {"status": "converged"}}
    assert cli._run_exit_status(ok, "o") == 0 and capsys.readouterr().err == ""
    stopped = {"stages": [{"name": "a", "status": "stopped: particles 1 and 2 in contact"},
                          {"name": "b", "status": "not run"}], "equilibrium": None}
    assert cli._run_exit_status(stopped, "o") == 3
    assert "stage 1 (a) stopped: particles 1 and 2 in contact" in capsys.readouterr().err
    eq = {**ok, "equilibrium": {"status": "diverged: 4 triangles inverted"}}
    assert cli._run_exit_status(eq, "o") == 0   # the stages ran: their result stands
    assert "the equilibrium check of the end state diverged" in capsys.readouterr().err
