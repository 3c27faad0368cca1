"""No silent wrong numbers (issue 21, item 5): inputs that used to run to a wrong or undefined
result are refused before anything compiles (exit 2, the value and the fix), or their behaviour
is stated and tested here.

Fast: every refusal is checked with compilation forbidden (`no_compile`); the one run is a
level-1 relax of ten steps.
"""
import json
import math

import numpy as np
import pytest

from jaxvesicle import checks, config, scenes as S
from jaxvesicle.cli import main
from jaxvesicle.config import MAX_WINDOWS, LandscapeConfig, RelaxConfig, parse_targets
from jaxvesicle.mesh import icosphere, save


@pytest.fixture
def no_compile(monkeypatch):
    """Fail if a block is traced: proves that a check ran before any compilation."""
    def boom(*a, **k):
        raise AssertionError("a block was compiled before the input was checked")

    from jaxvesicle import dynamics, engine, integrators

    monkeypatch.setattr(integrators, "run_block", boom)
    monkeypatch.setattr(engine, "batched_block", boom)
    monkeypatch.setattr(engine, "energy_terms_jit", boom)
    monkeypatch.setattr(dynamics, "block_stats", boom)


def _refused(argv, capsys, *needles):
    """``main(argv)`` exits 2 with one ``jaxvesicle: error:`` line holding every needle."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxvesicle: error: ") and err.count("\n") == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


# --------------------------------------------------------------------------
# relax --from MESH, summary.json's level and --max-steps


def test_relax_from_a_tiny_mesh_scales_it_to_the_unit_vesicle_and_says_so(tmp_path, capsys):
    """A radius-1e-6 mesh ran to area 14.4 and v = 0.064 with exit 0 (A0 was 4 pi whatever the
    mesh): it is now scaled to area 4 pi (the model's units), the scale is printed and stored,
    summary.json names the mesh's level (1 here, not the default 4) and 10 steps run 10."""
    mesh = tmp_path / "tiny.vtu"
    m = icosphere(1, 1e-6)
    save(m, mesh)
    out = tmp_path / "out"
    assert main(["relax", "--reduced-volume", "0.95", "--from", str(mesh), "--max-steps", "10",
                 "--route", "fire", "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "is scaled to the model's unit vesicle (area 4 pi" in err and "mesh_scale" in err, err
    s = json.loads((out / "summary.json").read_text())
    assert s["level"] == 1 and s["vertices"] == 42 and s["faces"] == 80
    assert s["steps"] == 10
    assert s["mesh_scale"] == pytest.approx(math.sqrt(4 * math.pi / s["mesh_area"]))
    assert 1e5 < s["mesh_scale"] < 1e7
    assert s["area"] == pytest.approx(4 * math.pi, rel=0.1)       # not 14.4, not 1e-11
    assert s["reduced_volume"] == pytest.approx(0.95, abs=0.06)    # not 0.064


def test_relax_summary_level_of_a_mesh_that_is_no_icosphere_is_null():
    from jaxvesicle.cli import _mesh_level

    assert [_mesh_level(10 * 4 ** k + 2, 20 * 4 ** k) for k in range(5)] == [0, 1, 2, 3, 4]
    assert _mesh_level(100, 196) is None and _mesh_level(4, 4) is None


@pytest.mark.parametrize("steps, fix", [(150, "Fix: --max-steps 200 or 100"), (20001, "--max-steps 20100 or 20000")])
def test_relax_max_steps_that_are_not_whole_blocks_are_refused(steps, fix, tmp_path, capsys, no_compile):
    """The loop stops only between blocks of 100 steps: --max-steps 30 ran 100 steps. Now a budget
    below 100 is one block of that many steps (above), and one above must be whole blocks."""
    _refused(["relax", "--reduced-volume", "0.9", "--max-steps", str(steps), "--out", str(tmp_path)], capsys,
             f"--max-steps {steps} is not a whole number of blocks of 100 steps", fix)
    assert RelaxConfig(0.9, max_steps=30).block_steps == 30 and RelaxConfig(0.9).block_steps == 100


def test_landscape_max_steps_must_be_whole_blocks(no_compile):
    with pytest.raises(ValueError, match=r"--max-steps 150 is not a whole number of blocks of 100 steps .* "
                                         r"Fix: --max-steps 200 or 100, or --block-steps that divides it"):
        LandscapeConfig(max_steps=150)
    with pytest.raises(ValueError, match=r"--max-steps 50 .*Fix: --max-steps 100, or --block-steps"):
        LandscapeConfig(max_steps=50)
    assert LandscapeConfig(max_steps=150, block_steps=50).max_steps == 150


def test_relax_level_does_not_apply_to_a_mesh_file(tmp_path, capsys, no_compile):
    mesh = tmp_path / "m.vtu"
    save(icosphere(1), mesh)
    _refused(["relax", "--reduced-volume", "0.9", "--from", str(mesh), "--level", "3", "--out",
              str(tmp_path / "o")], capsys, "--level 3 sets the icosphere of the named starts", "Fix: drop --level")


# --------------------------------------------------------------------------
# --targets


@pytest.mark.parametrize("text, needles", [
    ("0.3,0.1,0.5", ["must be increasing", "Fix: --targets 0.1,0.3,0.5"]),
    ("0.3,0.3", ["chi* = 0.3 more than once", "Fix: --targets 0.3"]),
    ((0.5, 0.2), ["must be increasing", "Fix: --targets 0.2,0.5"]),
    ("0.000001:0.999999:0.000001", ["makes 999,999 windows", f"more than the {MAX_WINDOWS}", "Fix: a coarser step"]),
    ("0:1:1e-15", ["makes 1,000,000,000,000,001 windows"]),     # counted, never built
    ("0.1:inf:0.1", ["must be finite numbers"]),
    ("0.1:x:0.1", ["three numbers start:stop:step"]),
    ("0.9:0.1:0.1", ["--targets is empty"]),
    ([[0.1]], ["--targets must be numbers"]),
])
def test_targets_duplicate_unsorted_or_millions_are_refused(text, needles):
    with pytest.raises(ValueError) as err:
        parse_targets(text)
    for n in needles:
        assert n in str(err.value), (n, str(err.value))


def test_targets_refused_at_the_command_line(tmp_path, capsys, no_compile):
    _refused(["landscape", "--targets", "0.5,0.1", "--out", str(tmp_path)], capsys, "Fix: --targets 0.1,0.5")
    assert parse_targets("0.1:0.9:0.1")[-1] == pytest.approx(0.9) and len(parse_targets("0.001:0.999:0.001")) == 999


# --------------------------------------------------------------------------
# u = 0 with a target, a particle larger than the vesicle


def test_landscape_u_zero_is_refused_naming_the_division():
    with pytest.raises(ValueError, match=r"u = 0 with a target.*4 pi U R_p\^2.*Fix: u > 0 \(Table 1: 2\)"):
        LandscapeConfig(u=0.0)
    with pytest.raises(ValueError, match=r"radius must lie in \(0, 1\) \(the vesicle radius is 1\), got 1\.0"):
        LandscapeConfig(radius=1.0)


SCENE = """
name = "s"
[vesicle]
level = 2
[[particles]]
radius = 0.3
site = "top"
[[stages]]
max_steps = 50
"""


def _scene(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


@pytest.mark.parametrize("edit, needles", [
    (("radius = 0.3", "radius = 1.5"), ["[[particles]] #1 radius = 1.5 is not smaller than the vesicle",
                                        "Fix: radius < 1"]),
    (("level = 2", "level = 2\nradius = 2.0\n"), None),                           # a larger vesicle: fine
    (("site = \"top\"", "site = \"top\"\nu = 0.0\ntarget = 0.5"), ["u = 0 with a target", "or drop target"]),
    (("site = \"top\"", "site = \"top\"\nu = 0.0"), None),                         # u = 0, no bias: no adhesion
    (("[[stages]]", "[dynamics]\nroute = \"euler\"\ndt = 60.0\n[[stages]]"),
     ["[dynamics] dt = 60 is 121x the euler route's stable step", "Fix: [dynamics] dt <= 0.49"]),
    (("[[stages]]", "[dynamics]\nroute = \"fire\"\ndt = 70.0\n[[stages]]"), ["fire route's stable step"]),
    (("max_steps = 50", "max_time = 1e300"), ["is 1e+302 steps, more than 1e+09", "scenes.MAX_STAGE_STEPS"]),
    (("max_steps = 50", "max_steps = 10000000000"), ["more than 1e+09 steps"]),
])
def test_scene_values_that_would_give_wrong_numbers_are_refused_when_read(tmp_path, edit, needles, no_compile):
    text = SCENE.replace(*edit)
    if needles is None:
        S.load_scene(_scene(tmp_path, text))
        return
    with pytest.raises(S.SceneError) as err:
        S.load_scene(_scene(tmp_path, text))
    assert str(err.value).startswith(str(tmp_path / "s.toml"))
    for n in needles:
        assert n in str(err.value), (n, str(err.value))


def test_scene_of_a_mesh_vesicle_checks_particle_size_and_dt_once_the_mesh_is_read(tmp_path, no_compile):
    save(icosphere(2, 0.25), tmp_path / "small.vtu")
    text = SCENE.replace("level = 2", 'mesh = "small.vtu"')
    scene = S.load_scene(_scene(tmp_path, text))          # the mesh's size is not known yet
    with pytest.raises(S.SceneError, match=r"radius = 0\.3 is not smaller than the vesicle \(\[vesicle\] mesh, "
                                           r"of area 0\.77.*: R_v 0\.2476\)"):
        S.run_scene(scene, str(tmp_path / "out"))


@pytest.mark.parametrize("content, needles", [
    (b"", ["the scene is empty", "`jaxvesicle scenes` lists them"]),
    (b"# only a comment\n", ["the scene is empty"]),
    (b'name = "\xff"\n', ["not UTF-8 text (byte 0xff at offset 8)"]),
    (("a = " + "[" * 3000 + "]" * 3000).encode(), ["nested too deeply"]),
], ids=["empty", "comment", "not-utf8", "nested"])
def test_empty_or_unreadable_scene_files_are_refused(tmp_path, content, needles, capsys, no_compile):
    p = _scene(tmp_path, content)
    err = _refused(["run", str(p), "--out", str(tmp_path / "o")], capsys, *needles)
    assert str(p) in err


def test_scene_that_is_a_folder_or_too_large_is_refused_before_reading(tmp_path, monkeypatch):
    with pytest.raises(S.SceneError, match="a folder, not a scene file"):
        S.load_scene(tmp_path)
    monkeypatch.setattr(S, "MAX_SCENE_BYTES", 10)
    with pytest.raises(S.SceneError, match=r"larger than a scene file can be"):
        S.load_scene(_scene(tmp_path, SCENE))
    with pytest.raises(S.SceneError, match="neither a scene file nor a shipped scene"):
        S.load_scene("a\0b")    # a NUL byte: no such file (os.stat's ValueError never escapes)


# --------------------------------------------------------------------------
# dt far beyond the stability limit


def test_dt_limits_follow_the_measured_table():
    """The estimates lie at or below the measured largest stable Euler dt (docs/numerics.md:
    0.124, 0.0339, 0.0120, 0.00297 at levels 3-6), and the refusal starts at 100 times them."""
    measured = {3: 0.124, 4: 0.0339, 5: 0.0120, 6: 0.00297}
    for level, dt in measured.items():
        est = checks.dt_limit("euler", checks.icosphere_mean_edge(level), 0.01)
        assert 0.6 * dt < est <= 1.01 * dt, (level, est, dt)
    assert checks.dt_limit("precond", 0.1, 0.01) is None
    checks.check_dt(1e6, route="precond", mean_edge=0.3, kappa_b=0.01)     # capped moves: never refused
    checks.check_dt(0.01, route="fire", mean_edge=checks.icosphere_mean_edge(8), kappa_b=0.01)


@pytest.mark.parametrize("argv, needles", [
    (["relax", "--reduced-volume", "0.9", "--level", "2", "--route", "euler", "--dt", "50"],
     ["dt (level 2) = 50 is 101x the euler route's stable step, about 0.49", "Fix: dt <= 0.49"]),
    (["relax", "--reduced-volume", "0.9", "--level", "3", "--route", "fire", "--dt", "40"], ["fire route's"]),
    (["landscape", "--level", "4", "--dt", "20"], ["dt (level 4, Table 1's kappa_b) = 20", "fire route's"]),
    (["landscape", "--level", "4", "--route", "euler", "--dt", "5"], ["euler route's stable step, about 0.031"]),
])
def test_dt_far_beyond_the_stability_limit_is_refused_before_compiling(argv, needles, tmp_path, capsys, no_compile):
    _refused(argv + ["--out", str(tmp_path), "--quiet"], capsys, *needles)


def test_precond_and_moderate_dt_are_accepted():
    assert RelaxConfig(0.9, level=2, dt=1000.0).dt == 1000.0         # precond caps every move
    assert RelaxConfig(0.9, level=2, route="euler", dt=20.0).dt == 20.0  # diverges at run time: exit 3
    assert LandscapeConfig(level=5, dt=0.05).dt == 0.05


def test_relax_from_mesh_checks_dt_against_the_scaled_mesh(tmp_path, capsys, no_compile):
    mesh = tmp_path / "m.vtu"
    save(icosphere(2, 1e-3), mesh)
    _refused(["relax", "--reduced-volume", "0.9", "--from", str(mesh), "--route", "euler", "--dt", "60", "--out",
              str(tmp_path / "o"), "--quiet"], capsys, f"(--from {mesh}, scaled to area 4 pi)", "euler route's")


def test_config_constants_are_documented():
    assert config.MAX_WINDOWS == 1000 and config.RELAX_BLOCK_STEPS == 100 and S.MAX_STAGE_STEPS == 10 ** 9
    assert np.isclose(checks.DT_FAR_FACTOR, 100.0)
