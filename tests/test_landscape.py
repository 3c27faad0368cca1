import csv

import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import io, landscape
from jaxvesicle.cli import main
from jaxvesicle.config import LandscapeConfig

SMALL = LandscapeConfig(level=2, targets="0.1,0.2", max_steps=120, block_steps=20, remesh_every=2)


def test_parse_targets():
    assert landscape.parse_targets("0.1:0.9:0.1") == pytest.approx([0.1 * i for i in range(1, 10)])
    assert landscape.parse_targets("0.2,0.4") == [0.2, 0.4]
    with pytest.raises(ValueError, match=r"must lie in \(0, 1\)"):
        landscape.parse_targets("0.5,1.0")
    with pytest.raises(ValueError, match="start:stop:step"):
        landscape.parse_targets("0.1:0.5")
    with pytest.raises(ValueError, match="numbers separated by commas"):
        landscape.parse_targets("a,b")


@pytest.mark.parametrize("kw,msg", [
    (dict(radius=0.0), r"radius must be positive and finite, got 0\.0\. Fix: e\.g\. radius=0\.3"),
    (dict(side="above"), r"side must be one of 'outside', 'inside', got 'above'"),
    (dict(level=2.5), r"icosphere level must be an integer in \[0, 8\], got 2\.5"),
    (dict(particles=3), r"particles must be 1 or 2, got 3"),
    (dict(dtype="float16"), r"dtype must be one of 'float64', 'float32', got 'float16'"),
    (dict(route="precond"), r"route must be one of 'euler', 'fire', got 'precond'"),
    (dict(remesh_every=-1), r"remesh_every must be an integer >= 0 \(0: never\), got -1"),
    (dict(ramp=-0.1), r"ramp must be positive and finite, got -0\.1"),
    (dict(start="sideways"), r"start must be one of 'touching', 'wrapped', got 'sideways'"),
])
def test_landscape_config_names_the_bad_value_and_the_fix(kw, msg):
    with pytest.raises(ValueError, match=msg):
        LandscapeConfig(**kw)


def test_landscape_config_is_frozen_typed_and_survives_the_run_file():
    import dataclasses
    import json

    c = LandscapeConfig(targets=[0.2, 0.4], level=np.int64(3), radius=np.float64(0.25))
    assert c.targets == (0.2, 0.4) and type(c.level) is int and type(c.radius) is float
    stored = json.loads(json.dumps(dataclasses.asdict(c)))  # as run.h5 keeps it
    assert LandscapeConfig(**stored) == c
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.level = 4
    assert landscape.DEFAULTS == dataclasses.asdict(LandscapeConfig())


def test_relax_config_resolves_its_defaults():
    from jaxvesicle.config import RELAX_DEFAULT_DT, RelaxConfig

    # the default preset holds the target (stiff penalties); --preset paper is Table 1's; a sphere
    # (v = 1) needs no volume term; a modulus given beats the preset's
    assert (RelaxConfig(0.65).kappa_a, RelaxConfig(0.65).kappa_v) == (100.0, 100.0)
    assert (RelaxConfig(0.65, preset="paper").kappa_a, RelaxConfig(0.65, preset="paper").kappa_v) == (1.0, 2.0)
    assert RelaxConfig(1.0).kappa_v == 0.0 and RelaxConfig(0.65, preset="paper", kappa_v=5).kappa_v == 5.0
    with pytest.raises(ValueError, match=r"preset must be one of 'stiff', 'paper', got 'soft'"):
        RelaxConfig(0.65, preset="soft")
    assert RelaxConfig(0.65).route == "precond" and RelaxConfig(0.65).dt == RELAX_DEFAULT_DT["precond"] == 0.05
    assert RelaxConfig(0.65, route="fire").dt == 0.01
    with pytest.raises(ValueError, match=r"--from 'nowhere\.vtu': not 'sphere', 'prolate', 'oblate'"):
        RelaxConfig(0.65, start="nowhere.vtu")


def test_cli_landscape_writes_every_output(tmp_path):
    rc = main(["landscape", "--level", "2", "--targets", "0.1,0.2", "--max-steps", "120",
               "--block-steps", "20", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "landscape.csv")))
    assert len(rows) == 2
    for col in ["chi_target", "chi", "E_total", "E_bending", "E_area", "E_volume", "E_adhesion", "E_bias",
                "E_total_norm", "E_bending_norm", "steps", "converged"]:
        assert col in rows[0]
    r = rows[0]
    np.testing.assert_allclose(float(r["E_total_norm"]), float(r["E_total"]) / (8 * np.pi * 0.01))
    # E_total excludes the bias
    parts = sum(float(r[k]) for k in ("E_bending", "E_area", "E_volume", "E_adhesion"))
    np.testing.assert_allclose(float(r["E_total"]), parts, rtol=1e-12)
    assert (tmp_path / "landscape.png").stat().st_size > 1000
    m = jv.load(tmp_path / "window_01.vtu")
    assert m.n_faces == 320
    # ParaView: point data on every window, its particle beside it, the windows as one series
    # (time = window index); tests/test_paraview.py checks the values
    import meshio

    from jaxvesicle import paraview, sidecar

    pd = meshio.read(tmp_path / "window_01.vtu").point_data
    assert set(paraview.POINT_DATA) | {"d_0", "contact_0"} == set(pd)
    assert paraview.read_pvd(tmp_path / "windows.pvd") == [(0.0, "window_00.vtu"), (1.0, "window_01.vtu")]
    assert paraview.read_pvd(tmp_path / "windows_particles.pvd")[1] == (1.0, "window_01_particles.vtu")
    # the sidecar: every column in the CSV's order with its unit, the run's options and the version
    side = sidecar.read_sidecar(tmp_path / "landscape.csv")
    assert [c["name"] for c in side["columns"]] == list(rows[0])
    assert {c["name"]: c["unit"] for c in side["columns"]}["E_total"] == "energy"
    assert side["parameters"]["options"]["level"] == 2 and side["parameters"]["targets"] == [0.1, 0.2]
    assert side["jaxvesicle_version"] == jv.__version__ and side["job"] == "landscape"
    # where the wall time went: every part, none negative, the loop's wall time their bound
    from jaxvesicle.landscape import LANDSCAPE_TIMINGS

    t = side["timings"]
    assert list(t) == list(LANDSCAPE_TIMINGS) and min(t.values()) >= 0.0
    assert t["blocks_s"] + t["compile_s"] > 0.0 and t["setup_s"] > 0.0
    assert max(hist_row["wall_s"] for hist_row in io.read_run(tmp_path / "run.h5")[2]) <= sum(t.values())
    meta, arrays, hist, attrs = io.read_run(tmp_path / "run.h5")
    assert meta["options"]["level"] == 2 and meta["targets"] == [0.1, 0.2]
    for k in ("jaxvesicle_version", "jax_version", "device"):
        assert k in attrs
    assert len(hist) == int(arrays["n_blocks"]) and np.asarray(hist[0]["chi"]).shape == (2,)
    # named state with units, the schema, and the final table equal to the CSV
    assert attrs["schema"] == io.RUN_SCHEMA and arrays["stats_energies"].shape == (2, 7)
    units = io.read_units(tmp_path / "run.h5")
    assert units["state/x"] == "length" and units["state/stats_energies"] == "energy"
    assert meta["options"] == {**landscape.DEFAULTS, "level": 2, "targets": "0.1,0.2", "max_steps": 120,
                               "block_steps": 20}
    table = io.read_table(tmp_path / "run.h5")
    assert [str(t[k]) for t in table for k in t] == [v for r in rows for v in r.values()]
    np.testing.assert_allclose(hist[-1]["E_total"], [float(r["E_total"]) for r in rows])


class Stop(Exception):
    """Raised by a progress callback to cut a run short (as an interrupt would)."""


def _cut_at_block(out, block):
    """Run SMALL into ``out`` and stop it when block ``block`` reports: blocks before it are on disk."""
    def stop(info):
        if info["block"] == block:
            raise Stop

    with pytest.raises(Stop):
        landscape.run_landscape(str(out), SMALL, progress=stop)


def test_interrupted_landscape_resumes_to_the_same_result(tmp_path):
    full = landscape.run_landscape(str(tmp_path / "full"), SMALL)
    _cut_at_block(tmp_path / "cut", 4)
    assert not (tmp_path / "cut" / "landscape.csv").exists()
    _, arrays, hist, _ = io.read_run(tmp_path / "cut" / "run.h5")
    assert int(arrays["n_blocks"]) == 3 and len(hist) == 3  # every completed block is on disk
    resumed = landscape.run_landscape(str(tmp_path / "cut"), resume=True)
    assert resumed == full


def test_a_run_file_from_before_the_grading_option_resumes_on_the_even_mesh(tmp_path, monkeypatch):
    """A run.h5 whose options have no 'grading' (written before the option, when every mesh was
    even) resumes even, not on the graded default; one that stored its grading keeps it. The same
    for 'fire_mass': a file from before it resumes with FIRE's one mass ("uniform"), not "area"."""
    from jaxvesicle import remesh, umbrella

    _cut_at_block(tmp_path / "cut", 2)
    h5 = tmp_path / "cut" / "run.h5"
    meta, arrays, hist, _ = io.read_run(h5)
    assert meta["options"]["grading"] == 2.0          # the default, stored resolved
    assert meta["options"]["fire_mass"] == "area"
    seen = []

    def fake(batch, **kw):
        seen.append((kw["grading"], kw["fire_mass"]))
        raise Stop

    monkeypatch.setattr(umbrella, "run_windows", fake)
    with pytest.raises(Stop):
        landscape.run_landscape(str(tmp_path / "cut"), resume=True)
    old = {k: v for k, v in meta["options"].items() if k not in ("grading", "fire_mass")}
    io.write_run(h5, {**meta, "options": old}, arrays, hist)
    with pytest.raises(Stop):
        landscape.run_landscape(str(tmp_path / "cut"), resume=True)
    assert seen == [(remesh.Grading(2.0, 0.15), "area"), (None, "uniform")]


def test_resume_without_run_file_is_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist; start the run without --resume"):
        landscape.run_landscape(str(tmp_path), resume=True)


@pytest.mark.slow  # level-4 physics of the paper's discretisation, about a minute (--runslow)
def test_level4_outside_windows_physics():
    """E_b/(8 pi kb) -> 1 at small chi and grows with chi (paper Fig. 3b), touching start.

    Windows that start touching (measured in the job with ``--start touching``, 10,000
    steps): chi* = 0.1 -> chi 0.113, E_b norm 1.001; chi* = 0.5 -> chi 0.483, E_b norm
    1.488 (converged).
    """
    from jaxvesicle import umbrella as U

    rows = U.run_windows(U.single_particle_windows([0.1, 0.5], radius=0.3, side="outside", level=4,
                                                    start="touching"),
                         max_steps=6000)
    low, mid = rows
    # measured: neither has converged at 6,000 steps (last block's energy rate 3.6e-4 and 1.5e-3, e_tol 1e-4)
    assert (low["status"], mid["status"]) == ("step budget", "step budget")
    assert abs(low["E_bending_norm"] - 1.0) < 0.02
    assert abs(low["chi"] - 0.1) < 0.03
    assert abs(mid["chi"] - 0.5) < 0.05
    assert mid["E_bending_norm"] > low["E_bending_norm"] + 0.3
    # the adhesion energy is -U chi 4 pi R^2 = -u kb chi 4 pi with u = 2
    np.testing.assert_allclose(mid["E_adhesion"], -2.0 * 0.01 * mid["chi"] * 4 * np.pi, rtol=1e-10)


def test_two_particle_landscape_adds_distance_and_keeps_particles_apart(tmp_path):
    # FIRE on the paper's discretisation: its windows leave the shared ramp within 600 steps (the
    # equilibrium preset's normal-only motion wraps slower: both windows still share the ramped
    # target 0.18 at step 600, chi 0.1648 each, measured)
    rc = main(["landscape", "--particles", "2", "--level", "2", "--targets", "0.3,0.6", "--max-steps", "600",
               "--preset", "paper", "--route", "fire", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "landscape.csv")))
    assert [c for c in ("chi_0", "chi_1", "distance") if c not in rows[0]] == []
    for r in rows:
        d = float(r["distance"])
        assert 2 * 0.3 <= d < 2 * 1.3 + 0.01  # never overlapping, both touching the vesicle
        # the same target and a symmetric start: both particles wrap alike
        np.testing.assert_allclose(float(r["chi_0"]), float(r["chi_1"]), atol=1e-6)
        np.testing.assert_allclose(float(r["chi"]), 0.5 * (float(r["chi_0"]) + float(r["chi_1"])))
    assert float(rows[1]["chi"]) > float(rows[0]["chi"])  # the higher target wraps more


def test_two_particle_landscape_refuses_the_wrapped_start(tmp_path):
    with pytest.raises(ValueError, match="wrapped is for one particle"):
        LandscapeConfig(particles=2, start="wrapped", level=2, targets="0.3")
    assert LandscapeConfig(particles=2).start == "touching" and LandscapeConfig().start == "wrapped"


def test_two_particle_windows_can_hold_the_particles(tmp_path):
    """--particle-frame body: both centres held at their start; space (the paper's) is the default;
    one particle is always held."""
    assert LandscapeConfig(particles=2).particle_frame == "space"
    assert LandscapeConfig(particles=2, preset="paper").particle_frame == "space"
    with pytest.raises(ValueError, match="is for two particles"):
        LandscapeConfig(particle_frame="space")
    rc = main(["landscape", "--particles", "2", "--particle-frame", "body", "--level", "2", "--targets", "0.3",
               "--max-steps", "100", "--block-steps", "50", "--out", str(tmp_path), "--quiet", "--devices", "one"])
    assert rc == 0
    row = next(csv.DictReader(open(tmp_path / "landscape.csv")))
    from jaxvesicle import umbrella

    c0 = np.asarray(umbrella.two_particle_windows([0.3], level=2, frame="body").state.centers)[0]
    assert float(row["distance"]) == pytest.approx(float(np.linalg.norm(c0[0] - c0[1])), abs=1e-12)
    assert float(row["chi"]) > 0.0


def test_two_particle_windows_start_touching_the_membrane():
    from jaxvesicle import umbrella

    b = umbrella.two_particle_windows([0.5], radius=0.3, side="inside", level=3)
    c = np.asarray(b.state.centers)[0]
    x = np.asarray(b.state.x)[0]
    for k in range(2):
        assert abs(np.min(np.linalg.norm(x - c[k], axis=1)) - 0.3) < 1e-15   # measured 5.6e-17 (round-off)
    # the sites snap to the level-3 mesh: measured 0.055 degrees off, margin 3.6x
    np.testing.assert_allclose(np.degrees(np.arccos(c[0] @ c[1] / np.linalg.norm(c[0]) / np.linalg.norm(c[1]))),
                               90.0, atol=0.2)
    assert b.terms.frame == "space" and b.terms.excluded_volume and b.terms.n_particles == 2
    with pytest.raises(ValueError, match="into each other"):
        umbrella.two_particle_windows([0.5], radius=0.3, separation_deg=10.0, level=2)


def test_ramp_and_kappa_a_options_reach_the_windows_and_the_run_file(tmp_path):
    rc = main(["landscape", "--level", "2", "--targets", "0.3", "--max-steps", "40", "--block-steps", "20",
               "--ramp", "0.05", "--kappa-a", "3", "--repair-inverted", "--dt", "0.004", "--start", "touching",
               "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    meta, _, hist, _ = io.read_run(str(tmp_path / "run.h5"))
    assert meta["options"]["ramp"] == 0.05 and meta["params"]["kappa_a"] == 3.0
    assert meta["params"]["dt"] == 0.004 and meta["options"]["start"] == "touching"
    row0 = next(csv.DictReader(open(tmp_path / "landscape.csv")))
    assert [float(row0[k]) for k in ("center_x", "center_y", "center_z")] == [0.0, 0.0, 1.3]
    assert meta["options"]["repair_inverted"] is True
    row = next(csv.DictReader(open(tmp_path / "landscape.csv")))
    assert int(row["repairs"]) == 0
    # area_strain is A / A0 - 1 of the returned mesh
    m = jv.load(str(tmp_path / "window_00.vtu"))
    area = float(jv.geometry.total_area(m.vertices, m.faces))
    assert float(row["area_strain"]) == pytest.approx(area / (4 * np.pi) - 1, abs=1e-12)


def test_the_distance_bias_options_are_for_two_free_particles():
    """--k-distance / --distance (LandscapeConfig.k_distance, .distance): two particles in the
    space frame only; the distance needs its stiffness and at least 2 R_p."""
    cfg = LandscapeConfig(particles=2, k_distance=10, distance=1.5)
    assert (cfg.k_distance, cfg.distance) == (10.0, 1.5)
    with pytest.raises(ValueError, match="needs --particles 2 in the space frame"):
        LandscapeConfig(k_distance=10.0)
    with pytest.raises(ValueError, match="needs --particles 2 in the space frame"):
        LandscapeConfig(particles=2, particle_frame="body", k_distance=10.0)
    with pytest.raises(ValueError, match="needs its stiffness"):
        LandscapeConfig(particles=2, distance=1.5)
    with pytest.raises(ValueError, match="at least 2 R_p"):
        LandscapeConfig(particles=2, k_distance=10.0, distance=0.5)
    with pytest.raises(ValueError, match="k_distance must be positive"):
        LandscapeConfig(particles=2, k_distance=-1.0)


def test_the_averaging_fraction_is_checked():
    assert LandscapeConfig().averaging_relax == 1.0 and LandscapeConfig(averaging_relax=0.5).averaging_relax == 0.5
    for bad in (0, -1.0, 1.5, True):
        with pytest.raises(ValueError, match="averaging_relax"):
            LandscapeConfig(averaging_relax=bad)


def test_the_redistribution_threshold_comes_from_the_preset_and_is_checked():
    """--redistribute-above: the preset's when not given (equilibrium 4, paper 0: never), stored
    as given, refused at 1 or below (but 0), and passed from the command line to the config."""
    from jaxvesicle import cli

    assert LandscapeConfig().redistribute_above == 4.0
    assert LandscapeConfig(preset="paper").redistribute_above == 0.0
    assert LandscapeConfig(redistribute_above=0).redistribute_above == 0.0
    assert LandscapeConfig(preset="paper", redistribute_above=6).redistribute_above == 6.0
    for bad in (1.0, 0.5, -3.0, float("nan"), True, "4"):
        with pytest.raises(ValueError, match="redistribute_above must be 0"):
            LandscapeConfig(redistribute_above=bad)
    args = cli.build_parser().parse_args(["landscape", "--redistribute-above", "2.5"])
    assert args.redistribute_above == 2.5


def test_windows_that_did_not_converge_restart_from_their_nearest_converged_neighbour(tmp_path, monkeypatch):
    """neighbour_restarts: the second run gets exactly the windows that did not converge, each
    started from the end state (mesh, faces, centre) of the nearest converged window in chi*, the
    lower on a tie; its rows replace theirs with the steps etc. of both runs added and
    ``restarted_from`` set. umbrella.run_windows is stubbed: each call's end states are its start
    states scaled by a per-call factor, so that where a start came from can be read off."""
    from jaxvesicle import landscape, umbrella

    calls, good = [], [0.2, 0.5]

    def fake(batch, **kw):
        n = len(calls)
        x = np.asarray(batch.state.x) * (1.0 + 0.01 * (n + 1))
        calls.append({"targets": np.asarray(batch.targets)[:, 0].copy(), "x": np.asarray(batch.state.x).copy(),
                      "faces": np.asarray(batch.faces).copy(), "padding": kw.get("padding")})
        rows = []
        for w, t in enumerate(np.asarray(batch.targets)[:, 0]):
            ok = n > 0 or round(t, 3) in good             # the first run converges chi* in good
            rows.append({"chi_target": float(t), "chi": float(t), "E_total": 1.0, "E_bending": 1.0, "E_area": 0.0,
                         "E_volume": 0.0, "E_adhesion": 0.0, "E_bias": 0.0, "E_total_norm": 1.0,
                         "E_bending_norm": 1.0, "steps": 100 * (n + 1), "converged": ok,
                         "status": "converged" if ok else "step budget", "repairs": n, "area_strain": 0.0,
                         "chi_vertex": float(t), "E_adhesion_vertex": 0.0, "max_normal_force_density": 0.0,
                         "remeshes": 2 + n, "redistributions": n, "x": x[w],
                         "faces": np.asarray(batch.faces)[w], "centers": np.asarray(batch.state.centers)[w]})
        return rows

    monkeypatch.setattr(umbrella, "run_windows", fake)
    cfg = LandscapeConfig(level=2, targets="0.1,0.2,0.3,0.4,0.5,0.6", max_steps=200)
    assert cfg.neighbour_restarts == 1                              # the equilibrium preset's
    table = landscape.run_landscape(str(tmp_path / "run"), cfg)
    assert len(calls) == 2
    first, second = calls
    np.testing.assert_allclose(second["targets"], [0.1, 0.3, 0.4, 0.6])
    # nearest converged: 0.1 -> 0.2, 0.3 -> 0.2, 0.4 -> 0.5, 0.6 -> 0.5
    src = {0.1: 0.2, 0.3: 0.2, 0.4: 0.5, 0.6: 0.5}
    idx = {round(t, 3): w for w, t in enumerate(first["targets"])}
    for w, t in enumerate(second["targets"]):
        k = idx[src[round(t, 3)]]
        np.testing.assert_allclose(second["x"][w], first["x"][k] * 1.01, rtol=1e-12)
        np.testing.assert_array_equal(second["faces"][w], first["faces"][k])
    by_t = {round(r["chi_target"], 3): r for r in table}
    for t, s in src.items():
        r = by_t[t]
        assert r["restarted_from"] == pytest.approx(s) and r["steps"] == 300 and r["remeshes"] == 5
        assert r["redistributions"] == 1 and r["repairs"] == 1 and r["converged"]
    assert np.isnan(by_t[0.2]["restarted_from"]) and by_t[0.2]["steps"] == 100
    # a tie (0.375 between 0.25 and 0.5, exact in binary) goes to the lower neighbour
    calls.clear()
    good[:] = [0.25, 0.5]
    landscape.run_landscape(str(tmp_path / "tie"), LandscapeConfig(level=2, targets="0.25,0.375,0.5",
                                                                   max_steps=200))
    np.testing.assert_allclose(calls[1]["targets"], [0.375])
    k = list(np.round(calls[0]["targets"], 3)).index(0.25)
    np.testing.assert_allclose(calls[1]["x"][0], calls[0]["x"][k] * 1.01, rtol=1e-12)
    # no restarts asked for, or no converged window: one run
    calls.clear()
    good[:] = []
    landscape.run_landscape(str(tmp_path / "none"), LandscapeConfig(level=2, targets="0.1,0.2", max_steps=200))
    assert len(calls) == 1
    calls.clear()
    good[:] = [0.2]
    landscape.run_landscape(str(tmp_path / "off"), LandscapeConfig(level=2, targets="0.1,0.2,0.3", max_steps=200,
                                                                   neighbour_restarts=0))
    assert len(calls) == 1
    for bad in (-1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="neighbour_restarts must be an integer >= 0"):
            LandscapeConfig(neighbour_restarts=bad)
    assert LandscapeConfig(preset="paper").neighbour_restarts == 0


def test_later_restart_rounds_try_a_converged_neighbour_not_tried_before(tmp_path, monkeypatch):
    """neighbour_restarts > 1: each round restarts a window from the nearest converged window it
    has not started from yet (windows converged in an earlier round included), and the rounds
    end when no window has one left. umbrella.run_windows is stubbed as above: call n converges
    the targets of good[n] and scales its start states by 1 + 0.01 (n + 1)."""
    from jaxvesicle import landscape, umbrella

    calls = []
    good = [{0.2, 0.5}, {0.3}, set(), set(), set(), set()]

    def fake(batch, **kw):
        n = len(calls)
        x = np.asarray(batch.state.x) * (1.0 + 0.01 * (n + 1))
        calls.append({"targets": np.round(np.asarray(batch.targets)[:, 0], 3), "x": np.asarray(batch.state.x).copy()})
        rows = []
        for w, t in enumerate(np.asarray(batch.targets)[:, 0]):
            ok = round(float(t), 3) in good[n]
            rows.append({"chi_target": float(t), "chi": float(t), "E_total": 1.0, "E_bending": 1.0, "E_area": 0.0,
                         "E_volume": 0.0, "E_adhesion": 0.0, "E_bias": 0.0, "E_total_norm": 1.0,
                         "E_bending_norm": 1.0, "steps": 100, "converged": ok,
                         "status": "converged" if ok else "step budget", "repairs": 0, "area_strain": 0.0,
                         "chi_vertex": float(t), "E_adhesion_vertex": 0.0, "max_normal_force_density": 0.0,
                         "remeshes": 1, "redistributions": 0, "x": x[w],
                         "faces": np.asarray(batch.faces)[w], "centers": np.asarray(batch.state.centers)[w]})
        return rows

    monkeypatch.setattr(umbrella, "run_windows", fake)
    table = landscape.run_landscape(str(tmp_path / "run"), LandscapeConfig(level=2, targets="0.1,0.2,0.3,0.4,0.5",
                                                                           max_steps=200, neighbour_restarts=5))

    def start_of(call, t):
        return calls[call]["x"][list(calls[call]["targets"]).index(t)]

    def end_of(call, t):
        return start_of(call, t) * (1.0 + 0.01 * (call + 1))

    # round 1: 0.1 <- 0.2, 0.3 <- 0.2 (converges), 0.4 <- 0.5
    # round 2: 0.1 <- 0.3 (0.2 tried), 0.4 <- 0.3 (0.5 tried; 0.3 nearer than 0.2)
    # round 3: 0.1 <- 0.5, 0.4 <- 0.2; round 4: nothing left to try, so no call
    expect = [{0.1: (0, 0.2), 0.3: (0, 0.2), 0.4: (0, 0.5)}, {0.1: (1, 0.3), 0.4: (1, 0.3)},
              {0.1: (0, 0.5), 0.4: (0, 0.2)}]
    assert len(calls) == 1 + len(expect)
    for k, want in enumerate(expect, start=1):
        assert sorted(calls[k]["targets"]) == sorted(want)
        for t, (call, s) in want.items():
            np.testing.assert_allclose(start_of(k, t), end_of(call, s), rtol=1e-12)
    by_t = {round(r["chi_target"], 3): r for r in table}
    assert by_t[0.3]["converged"] and by_t[0.3]["restarted_from"] == pytest.approx(0.2)
    assert by_t[0.3]["steps"] == 200
    for t, s in ((0.1, 0.5), (0.4, 0.2)):                 # the last neighbour tried, all four runs counted
        assert not by_t[t]["converged"] and by_t[t]["restarted_from"] == pytest.approx(s)
        assert by_t[t]["steps"] == 400 and by_t[t]["remeshes"] == 4


def test_grading_grades_the_start_and_is_handed_to_the_loop(tmp_path, monkeypatch):
    """LandscapeConfig(grading=g): the windows start from umbrella.grade_windows' meshes and
    run_windows gets the same remesh.Grading (stubbed); grading=0 passes None. The equilibrium
    preset grades one particle at zero temperature (gain umbrella.GRADING_GAIN up to level 4,
    umbrella.FINE_GRADING_GAIN from level 5), nothing else."""
    from jaxvesicle import landscape, remesh, umbrella

    seen = []

    def fake(batch, **kw):
        seen.append((batch, kw["grading"]))
        assert kw["fire_mass"] == "area"            # the equilibrium preset's
        return [{"chi_target": float(t), "chi": float(t), "E_total": 1.0, "E_bending": 1.0, "E_area": 0.0,
                 "E_volume": 0.0, "E_adhesion": 0.0, "E_bias": 0.0, "E_total_norm": 1.0, "E_bending_norm": 1.0,
                 "steps": 100, "converged": True, "status": "converged", "repairs": 0, "area_strain": 0.0,
                 "chi_vertex": float(t), "E_adhesion_vertex": 0.0, "max_normal_force_density": 0.0, "remeshes": 1,
                 "redistributions": 0, "x": np.asarray(batch.state.x)[w], "faces": np.asarray(batch.faces)[w],
                 "centers": np.asarray(batch.state.centers)[w]} for w, t in enumerate(np.asarray(batch.targets)[:, 0])]

    monkeypatch.setattr(umbrella, "run_windows", fake)
    for gain in (0.0, 3.0):
        landscape.run_landscape(str(tmp_path / f"run{gain}"), LandscapeConfig(level=3, targets="0.3,0.5", max_steps=200,
                                                                             grading=gain, grading_length=0.2))
    (even, none), (graded, gr) = seen
    assert none is None and LandscapeConfig().grading == umbrella.GRADING_GAIN == 2.0
    assert LandscapeConfig().grading_spec() == remesh.Grading(2.0, 0.15)
    assert [LandscapeConfig(level=lv).grading for lv in (2, 3, 4, 5, 6)] == [2.0, 2.0, 2.0, 1.0, 1.0]
    assert umbrella.FINE_GRADING_GAIN == 1.0 and umbrella.FINE_GRADING_LEVEL == 5
    assert LandscapeConfig(level=5, grading=2.0).grading == 2.0                  # an explicit gain is kept
    assert LandscapeConfig(level=5, grading=0).grading_spec() is None
    for even_by_default in (LandscapeConfig(preset="paper"), LandscapeConfig(particles=2),
                            LandscapeConfig(temperature=5e-4), LandscapeConfig(level=5, particles=2),
                            LandscapeConfig(level=5, preset="paper")):
        assert even_by_default.grading == 0.0 and even_by_default.grading_spec() is None
    assert gr == remesh.Grading(3.0, 0.2)
    for w in range(2):
        dens = lambda p, w=w: gr.density(p, np.asarray(even.state.centers)[w], np.asarray(even.params.radius)[w])  # noqa: E731
        before = remesh.vertex_area_spread(np.asarray(even.state.x)[w], np.asarray(even.faces)[w], density=dens)
        after = remesh.vertex_area_spread(np.asarray(graded.state.x)[w], np.asarray(graded.faces)[w], density=dens)
        assert after < 0.6 * before
    with pytest.raises(ValueError, match="grading must be a number >= 0"):
        LandscapeConfig(grading=-1.0)
    assert (LandscapeConfig().fire_mass, LandscapeConfig(preset="paper").fire_mass) == ("area", "uniform")
    with pytest.raises(ValueError, match="fire_mass must be one of 'area', 'uniform', got 'heavy'"):
        LandscapeConfig(fire_mass="heavy")
    for bad in (float("inf"), "2"):   # checked before the step budget, which scales with it
        with pytest.raises(ValueError, match=r"grading must be a number >= 0 \(0: an even density\), got .*Fix"):
            LandscapeConfig(grading=bad)
    with pytest.raises(ValueError, match="grading_length must be a positive length"):
        LandscapeConfig(grading=2.0, grading_length=0.0)
    with pytest.raises(ValueError, match="grading is not offered with temperature > 0"):
        LandscapeConfig(grading=2.0, temperature=5e-4)
