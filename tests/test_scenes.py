"""Scene files: parsing and its error messages, sites, compiled terms, runs and resume."""
import csv
import json
import math
import pathlib
import textwrap

import numpy as np
import pytest

from jaxvesicle import scenes as S
from jaxvesicle.cli import main
from jaxvesicle.mesh import icosphere

SHIPPED = ["two-outside", "two-inside", "two-adjacent", "biconcave-sequential", "biconcave-waist",
           "biconcave-dimples", "biconcave-waist-biased"]

TINY = """
name = "tiny"
description = "a level-2 sphere; one particle on top, a second one added below in stage 2"
[vesicle]
level = 2
[dynamics]
frame = "space"
route = "euler"
dt = 0.01
block_steps = 50
[[particles]]
radius = 0.4
site = "top"
[[particles]]
radius = 0.4
site = "bottom"
stage = 2
[[stages]]
name = "one"
max_steps = 300
[[stages]]
name = "two"
max_steps = 300
[output]
snapshot_every = 2.0
png = false
equilibrium = false
"""

ONE_BIASED = """
name = "one-biased"
description = "a level-3 sphere, one particle outside held at chi* = 0.3 (the paper's Euler dynamics)"
[vesicle]
level = 3
[dynamics]
frame = "body"
route = "euler"
block_steps = 100
[[particles]]
radius = 0.3
site = "top"
target = 0.3
[[stages]]
name = "wrap"
max_steps = 200
[output]
png = false
equilibrium_max_steps = 8000
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_every_paper_scene_is_shipped_and_parses():
    assert set(S.shipped_scenes()) == set(SHIPPED)
    for name in SHIPPED:
        sc = S.load_scene(name)
        assert sc.name == name and sc.description
        assert all(p.radius == 0.3 for p in sc.particles)


def test_scenes_command_lists_one_line_each(capsys):
    assert main(["scenes", "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert sorted(line.split()[0] for line in lines) == sorted(SHIPPED)


def test_compiles_only_the_terms_a_scene_uses():
    seq = S.load_scene("biconcave-sequential")
    assert S.stage_terms(seq, 1).names() == ("bending", "area", "volume", "adhesion")
    assert S.stage_terms(seq, 2).names() == ("bending", "area", "volume", "adhesion", "excluded_volume")
    two = S.load_scene("two-outside")
    assert S.stage_terms(two, 1).names() == ("bending", "area", "adhesion", "bias", "excluded_volume")
    bare = S.parse_scene({"vesicle": {"level": 2}, "stages": [{"max_steps": 10}]}, "bare.toml")
    assert S.stage_terms(bare, 1).names() == ("bending", "area")  # no volume, adhesion, bias or EV
    biased = S.load_scene("biconcave-waist-biased")
    assert S.stage_terms(biased, 1).bias and S.stage_terms(biased, 1).volume


@pytest.mark.parametrize("text, needles", [
    ("[vesicle]\nlevl = 3\n", ["scene.toml", "levl", "did you mean 'level'"]),
    ("colour = 1\n", ["scene.toml", "unknown key 'colour'"]),
    ("[[particles]]\nsite = 'top'\n", ["scene.toml", "[[particles]] #1", "no radius", "radius = 0.3"]),
    ("[[particles]]\nradius = 0.3\nsite = 'dimple'\n", ["site = 'dimple'", "'top'", "pick one"]),
    ("[[particles]]\nradius = 0.3\n", ["exactly one of site", "position"]),
    ("[[particles]]\nradius = -0.3\nsite = 'top'\n", ["radius = -0.3", "must be positive"]),
    ("[[particles]]\nradius = 0.3\nsite = 'top'\ntarget = 1.5\n", ["target = 1.5", "(0.0, 1.0)"]),
    ("[[particles]]\nradius = 0.3\nsite = 'outside'\n", ["needs direction"]),
    ("[[particles]]\nradius = 0.3\nsite = 'top'\nstage = 3\n", ["stage = 3", "1 stages"]),
    ("[membrane]\nkappa_b = 0\n", ["kappa_b = 0", "positive"]),
    ("[vesicle]\nreduced_volume = 0.65\n", ["kappa_v = 0", "set kappa_v"]),
    ("[dynamics]\ndt = 0\n", ["dt = 0", "positive"]),
    ("[dynamics]\nframe = 'lab'\n", ["frame = 'lab'", "'space'"]),
    ("[[stages]]\nname = 'x'\n", ["[[stages]] #1", "max_time"]),
    ("[[particles]]\nradius = 0.3\nsite = 'top'\ntarget = 0.5\n[[particles]]\nradius = 0.3\nsite = 'bottom'\n",
     ["some particles have a bias target"]),
    ("[vesicle]\nmesh = 'nothere.vtu'\n", ["nothere.vtu", "no such file"]),
    ("name = [1\n", ["not valid TOML"]),
])
def test_scene_mistakes_name_the_file_the_key_and_the_fix(tmp_path, text, needles):
    p = write(tmp_path, text)
    with pytest.raises(S.SceneError) as err:
        S.load_scene(p)
    for n in needles:
        assert n in str(err.value), (n, str(err.value))


def test_unknown_scene_name_suggests_a_shipped_one():
    with pytest.raises(S.SceneError, match="Did you mean 'two-outside'"):
        S.load_scene("two-outsid")


def test_particle_inside_the_membrane_is_refused_before_compiling(tmp_path):
    text = TINY.replace('site = "top"', "position = [0.0, 0.0, 1.1]", 1)
    with pytest.raises(S.SceneError, match=r"overlaps the membrane.*Fix"):
        S.run_scene(S.load_scene(write(tmp_path, text)), str(tmp_path / "out"))
    text = TINY.replace('radius = 0.4\nsite = "top"', "radius = 3.0\nposition = [0.0, 0.0, 0.0]", 1)
    # a particle larger than the vesicle is refused when the scene is read (the enclosure check of
    # checks.check_particles behind it: tests/test_extremes.py)
    with pytest.raises(S.SceneError, match=r"radius = 3 is not smaller than the vesicle \(\[vesicle\] radius 1\)"):
        S.load_scene(write(tmp_path, text))


def test_a_distant_particle_warns_that_it_will_never_wrap(tmp_path):
    text = TINY.replace('site = "top"', "position = [0.0, 0.0, 2.0]", 1).replace(
        "max_steps = 300", "max_steps = 50")
    sc = S.load_scene(write(tmp_path, text))
    sc = S.Scene(**{**sc.__dict__, "stages": sc.stages[:1], "particles": sc.particles[:1]})
    with pytest.warns(UserWarning, match="never wrap"):
        S.run_scene(sc, str(tmp_path / "out"))


@pytest.mark.parametrize("site, kw, expect", [
    ("top", {}, [0, 0, 1.3]), ("bottom", {}, [0, 0, -1.3]),
    ("waist", {"azimuth": 90.0}, [0, 1.3, 0]), ("top", {"side": "inside"}, [0, 0, 0.7]),
    ("outside", {"direction": (1.0, 0.0, 1.0)}, [1.3 / math.sqrt(2), 0, 1.3 / math.sqrt(2)]),
    ("inside", {"direction": (1.0, 0.0, 0.0)}, [0.7, 0, 0]),
])
def test_sites_touch_the_membrane_at_the_morse_minimum(site, kw, expect):
    m = icosphere(4)
    spec = S.ParticleSpec(radius=0.3, site=site, **kw)
    c = S.site_center(m.vertices, m.faces, spec)
    gap = np.min(np.linalg.norm(m.vertices - c, axis=1)) - 0.3
    assert abs(gap) < 1e-15  # the nearest vertex sits at d = 0: measured 5.6e-17 (round-off)
    np.testing.assert_allclose(c, expect, atol=1e-3)  # the icosphere's facets: measured 1.8e-4, margin 5.7x


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_a_two_stage_scene_writes_every_output(tmp_path):
    out = tmp_path / "run"
    summary = S.run_scene(S.load_scene(write(tmp_path, TINY)), str(out))
    rows = read_csv(out / "timeseries.csv")
    assert list(rows[0])[:6] == ["time", "step", "stage", "block", "chi_0", "chi_1"]
    for col in ("distance", "E_bending", "E_area", "E_adhesion", "E_ev", "E_total", "E_bending_norm",
                "reduced_volume"):
        assert col in rows[0]
    stage1 = [r for r in rows if r["stage"] == "1"]
    stage2 = [r for r in rows if r["stage"] == "2"]
    assert stage1 and stage2
    assert all(r["chi_1"] == "" for r in stage1) and all(r["chi_1"] != "" for r in stage2)
    chi0 = [float(r["chi_0"]) for r in stage1]
    assert all(0.02 < c < 1 for c in chi0)  # touching from the start
    assert chi0[4] > chi0[0]  # and wrapping (until the remesh after block 5 smooths the contact line)
    assert int(rows[-1]["step"]) == 600
    js = json.loads((out / "summary.json").read_text())
    for k in ("chi", "distance", "E_bending_norm", "E_total_norm", "reduced_volume", "converged"):
        assert k in js
    assert len(js["chi"]) == 2 and js["distance"] > 0.8 and js == json.loads(json.dumps(summary))
    assert [s["status"] for s in js["stages"]] == ["step budget", "step budget"]
    assert (out / "final.vtu").exists() and (out / "vesicle.vtu").exists()
    assert len(list((out / "snapshots").glob("snap_[0-9][0-9][0-9][0-9].vtu"))) == js["snapshots"] >= 4
    assert len(list((out / "snapshots").glob("snap_*_particles.vtu"))) == js["snapshots"]   # a particle each
    import h5py

    with h5py.File(out / "run.h5") as h:
        assert h["state/traj_x"].shape[0] == js["snapshots"]
        c = h["state/traj_centers"][:]
        assert np.isnan(c[0, 1]).all() and np.isfinite(c[-1]).all()  # particle 2 appears in stage 2
        assert not np.allclose(c[0, 0], c[-1, 0])  # frames hold their own time's centres (it moved)
        assert h["history/time"].shape[0] == len(rows)
        assert "jax_version" in h.attrs


def test_an_end_state_is_relaxed_in_the_equilibrium_mode():
    """`equilibrium_check` on the state a biased level-3 scene heads to (the membrane wrapped to
    chi = 0.3 round the particle): the equilibrium test passes (measured: 3,500 steps, chi 0.2606,
    E_b/8 pi kb 1.270, as the level-3 landscape window of test_equilibrium)."""
    from jaxvesicle.shapes import wrapped_vesicle

    sc = S.parse_scene(__import__("tomllib").loads(textwrap.dedent(ONE_BIASED)))
    m, c = wrapped_vesicle(3, 0.3, "outside", 0.3)
    eq, x, faces = S.equilibrium_check(sc, m.vertices, m.faces, c[None], 4 * np.pi, 4 * np.pi / 3,
                                       max_steps=8000)
    assert set(eq) == set(S.EQUILIBRIUM_KEYS)
    assert eq["status"] == "converged", eq                    # the test can fail: 8,000 FIRE steps at most
    assert eq["max_normal_force_density"] < 1e-3 and eq["steps"] < 8000
    assert abs(eq["chi"][0] - 0.3) < 0.05                     # the bias holds it (k_chi = 10)
    assert eq["distance"] is None and eq["E_bending_norm"] > 1.1  # more bending than the free sphere
    assert x.shape == m.vertices.shape and faces.shape == m.faces.shape


def test_a_scene_reports_its_equilibrium_beside_its_time_series(tmp_path):
    """run_scene runs the check after the stages (when none failed) and writes it; off on request."""
    text = ONE_BIASED.replace("equilibrium_max_steps = 8000", "equilibrium_max_steps = 300")
    out = tmp_path / "run"
    summary = S.run_scene(S.load_scene(write(tmp_path, text)), str(out))
    eq = summary["equilibrium"]
    assert summary["stages"][0]["status"] == "step budget"
    assert eq["status"] == "step budget" and eq["steps"] == 300   # 300 steps from a touching start: not relaxed
    assert json.loads((out / "summary.json").read_text())["equilibrium"] == eq
    assert (out / "equilibrium.vtu").exists()
    assert S.run_scene(S.load_scene(write(tmp_path, text)), str(tmp_path / "no"),
                       equilibrium=False)["equilibrium"] is None
    assert not (tmp_path / "no" / "equilibrium.vtu").exists()


def test_a_crashed_scene_resumes_to_the_same_result(tmp_path):
    sc = S.load_scene(write(tmp_path, TINY))
    ref = tmp_path / "ref"
    S.run_scene(sc, str(ref))
    cut = tmp_path / "cut"

    class Crash(Exception):
        pass

    def crash(row):
        if row["stage"] == 1 and row["block"] == 3:
            raise Crash()

    with pytest.raises(Crash):
        S.run_scene(sc, str(cut), progress=crash)
    S.run_scene(None, str(cut), resume=True)
    a, b = read_csv(ref / "timeseries.csv"), read_csv(cut / "timeseries.csv")
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra == rb  # the same digits: bit-identical
    ja, jb = (json.loads((d / "summary.json").read_text()) for d in (ref, cut))
    assert ja["chi"] == jb["chi"] and ja["centers"] == jb["centers"]


def test_run_command_on_a_file_and_resume_errors(tmp_path, capsys):
    p = write(tmp_path, TINY.replace("max_steps = 300", "max_steps = 100"))
    out = tmp_path / "o"
    assert main(["run", str(p), "--out", str(out), "--quiet"]) == 0
    assert (out / "summary.json").exists()
    # ParaView: the snapshots as a series at their times (the trajectory's in run.h5), each with its
    # particles (the second enters in stage 2); the time series' sidecar
    import meshio

    from jaxvesicle import io, paraview, sidecar

    _, ck, _, _ = io.read_run(out / "run.h5")
    times = [float(t) for t in ck["traj_time"]]
    listed = paraview.read_pvd(out / "snapshots.pvd")
    assert [t for t, _ in listed] == sorted(set(times))             # one dataset per time
    for t, f in listed:
        j = max(k for k, tk in enumerate(times) if tk == t)            # of equal times, the later
        assert f == f"snapshots/snap_{j:04d}.vtu"
        pd = meshio.read(out / f).point_data
        assert np.isnan(pd["d_1"]).all() == (int(ck["traj_stage"][j]) == 1)   # particle 2 from stage 2 on
    pm = meshio.read(out / "final_particles.vtu").point_data
    assert sorted(set(pm["particle"].tolist())) == [0, 1] and set(pm["radius"].tolist()) == {0.4}
    side = sidecar.read_sidecar(out / "timeseries.csv")
    assert [c["name"] for c in side["columns"]] == list(read_csv(out / "timeseries.csv")[0])
    assert side["parameters"]["scene"]["name"] == "tiny"
    assert main(["run", "x", "--resume", "--out", str(tmp_path / "none"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["run", str(p), "--level", "9", "--quiet"]) == 2
    assert "icosphere level" in capsys.readouterr().err


def test_particles_touching_through_the_membrane_are_named():
    specs = [S.ParticleSpec(radius=0.3, site="top"), S.ParticleSpec(radius=0.3, site="bottom")]
    far = np.array([[0, 0, 0.0], [0, 0, 0.8]])
    near = np.array([[0, 0, 0.0], [0, 0, 0.62]])
    assert S.touching_pair(far, specs) is None
    (pair, dist, lim) = S.touching_pair(near, specs)
    assert pair == (0, 1) and dist == pytest.approx(0.62) and lim == pytest.approx(0.64)


def test_the_equilibrium_check_applies_to_a_scene_stopped_at_contact_not_to_a_diverged_one():
    """A scene whose last stage stopped with two particles in contact (the paper's aggregate) has
    its end state checked; one with a diverged stage, or with stages left unrun for another
    reason, does not."""
    from jaxvesicle.engine import Status, WindowStatus

    done, budget = str(WindowStatus(Status.CONVERGED)), str(WindowStatus(Status.STEP_BUDGET))
    contact = str(WindowStatus(Status.STOPPED, "particles 1 and 2 in contact through the membrane"))
    nan = str(WindowStatus(Status.DIVERGED, "NaN positions"))
    assert S.equilibrium_check_applies([done, budget], 2)
    assert S.equilibrium_check_applies([budget, contact], 2)
    assert S.equilibrium_check_applies([contact], 2)          # stopped in stage 1 of 2
    assert not S.equilibrium_check_applies([done, nan], 2)
    assert not S.equilibrium_check_applies([nan], 2)
    assert not S.equilibrium_check_applies([done], 2)          # stage 2 never ran
    assert not S.equilibrium_check_applies([], 1)
