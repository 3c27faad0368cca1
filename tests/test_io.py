"""The job recorder (issue 18, items 3-4): atomic writes, named run files with units, resume checks."""

import dataclasses
import json

import h5py
import numpy as np
import pytest

from jaxvesicle import io
from jaxvesicle.config import LandscapeConfig

# the names of the loop state the host loop checkpoints (landscape: a leading window axis W = 2)
W, V, P, F = 2, 12, 1, 20
STATE = {
    "x": np.random.default_rng(0).normal(size=(W, V, 3)), "centers": np.zeros((W, P, 3)),
    "step": np.array([40, 60]), "time": np.array([0.4, 0.6]),
    "fire_v": np.ones((W, V, 3)), "fire_vc": np.zeros((W, P, 3)), "fire_dt": np.full(W, 0.01),
    "fire_alpha": np.full(W, 0.1), "fire_n_pos": np.array([3, 0]), "faces": np.zeros((W, F, 3), np.int32),
    "stats_energies": np.arange(W * 7, dtype=float).reshape(W, 7), "stats_chi": np.full((W, P), 0.3),
    "stats_max_force": np.ones(W), "stats_max_force_density": np.ones(W),
    "stats_max_normal_force_density": np.ones(W), "stats_first_bad_step": np.array([-1, -1]),
    "stats_n_inverted": np.array([0, 0]), "stats_area": np.full(W, 12.6), "stats_volume": np.full(W, 4.2),
    "status": np.array(["running", "converged"]), "streak": np.array([0, 2]), "e_prev": np.ones(W),
    "t_prev": np.ones(W), "chi": np.full((W, P), 0.3), "rates": np.ones(W), "eff": np.full((W, P), 0.3),
    "n_blocks": np.asarray(2), "repairs": np.array([0, 1]), "e0": np.ones(W), "scale": np.ones(W),
    "n_flipped": np.array([4, 5]), "integrator": np.asarray("fire"),
}
HISTORY = [{"block": b, "chi": np.array([0.1, 0.2]) * b, "E_total": np.array([1.0, 2.0]), "note": f"b{b}"}
           for b in (1, 2)]
TABLE = [{"chi_target": 0.1, "chi": 0.11, "E_total": 0.3, "steps": 60, "converged": True, "status": "converged"},
         {"chi_target": 0.2, "chi": 0.19, "E_total": 0.4, "steps": 90, "converged": False, "status": "step budget"}]


def _landscape_file(path, config=None, **extra_state):
    meta = {"job": "landscape", "options": dataclasses.asdict(config or LandscapeConfig(level=4)),
            "padded_windows": 0}
    io.write_run(path, meta, {**STATE, **extra_state}, HISTORY, table=TABLE,
                 columns={"stats_energies": ("E_bending", "E_area", "E_volume", "E_adhesion", "E_bias", "E_ev",
                                             "E_total")})
    return path


def test_run_file_round_trip_keeps_names_values_history_and_table(tmp_path):
    path = _landscape_file(tmp_path / "run.h5")
    meta, arrays, hist, attrs = io.read_run(path)
    assert meta["job"] == "landscape" and attrs["schema"] == io.RUN_SCHEMA == 3
    assert set(arrays) == set(STATE)
    for k, a in STATE.items():
        np.testing.assert_array_equal(arrays[k], a, err_msg=k)
    assert str(arrays["integrator"]) == "fire" and arrays["status"].tolist() == ["running", "converged"]
    assert [r["block"] for r in hist] == [1, 2] and hist[1]["chi"] == [0.2, 0.4] and hist[0]["note"] == "b1"
    assert list(hist[0]) == list(HISTORY[0])  # the columns in the order the job gave them
    assert io.read_table(path) == TABLE
    with h5py.File(path) as h:
        assert list(h["state/stats_energies"].attrs["columns"])[6] == "E_total"
    assert not list(tmp_path.glob("*.partial*"))


def test_every_array_and_column_carries_its_units(tmp_path):
    path = _landscape_file(tmp_path / "run.h5", mine=np.ones(2))
    units = io.read_units(path)
    assert set(STATE) <= set(io.UNITS)  # every name of the loop state has a unit in the table
    for k in STATE:
        assert units[f"state/{k}"] == io.UNITS[k] != io.UNKNOWN_UNIT, k
    assert units["state/x"] == "length" and units["state/stats_energies"] == "energy"
    assert units["state/rates"] == "1/time" and units["state/stats_max_normal_force_density"] == "energy/length^3"
    assert units["state/mine"] == io.UNKNOWN_UNIT  # a key the job added itself, without units=
    assert units["history/E_total"] == "energy" and units["history/chi"] == "dimensionless"
    assert units["table/steps"] == "steps" and units["table/E_total"] == "energy"
    assert io.unit_of("chi_1") == "dimensionless" and io.unit_of("E_bending_norm") == "dimensionless"
    assert io.unit_of("mine", {"mine": "length"}) == "length"


def _old_file(path, schema):
    """A run file as written before schema 3: no seal, no checksums (schema 1: no attribute)."""
    with h5py.File(path, "w") as h:
        h.attrs["meta"] = json.dumps({"job": "landscape", "options": {"level": 4}})
        if schema > 1:
            h.attrs["schema"] = schema
        h.create_group("state").create_dataset("x", data=np.zeros((2, 12, 3)))
        h.create_group("history")
    return path


def test_resume_refuses_a_file_of_another_schema(tmp_path):
    path = _old_file(tmp_path / "run.h5", 1)
    assert io.read_run(path, verify=False)[3]["schema"] == 1
    with pytest.raises(io.RunFileError, match=r"no seal \(schema 1, written before schema 3\).*verify=False"):
        io.read_run(path)
    with pytest.raises(ValueError, match=r"schema 2 \(schema 2 has no checksums\); this jaxvesicle reads schema 3"):
        io.check_resume(_old_file(tmp_path / "two.h5", 2), "landscape")
    with pytest.raises(ValueError, match=r"schema 1 .*carry_<i>.*this jaxvesicle reads schema 3. Fix: start"):
        io.check_resume(path, "landscape")
    from jaxvesicle import landscape

    with pytest.raises(ValueError, match="is a run file of schema 1"):
        landscape.run_landscape(str(tmp_path), resume=True)


def test_resume_refuses_another_job_or_other_options(tmp_path):
    path = _landscape_file(tmp_path / "run.h5")
    assert io.check_resume(path, "landscape", {"level": 4, "radius": 0.3})["job"] == "landscape"
    with pytest.raises(ValueError, match=r"holds a 'landscape' run, this call is a 'scene' run"):
        io.check_resume(path, "scene")
    with pytest.raises(ValueError, match=r"run\.h5 was written with level=4, this call asks level=5\. Fix: drop"):
        io.check_resume(path, "landscape", {"level": 5})
    with pytest.raises(ValueError, match=r"written with level=4, side='outside', this call asks level=5, "
                                         r"side='inside'"):
        io.check_resume(path, "landscape", {"level": 5, "side": "inside"})
    # the targets as a tuple (a config) and as the list JSON stores are the same option
    io.check_resume(_landscape_file(tmp_path / "t.h5", LandscapeConfig(targets=(0.1, 0.2))), "landscape",
                    dataclasses.asdict(LandscapeConfig(targets=[0.1, 0.2])))


def test_an_option_a_run_file_predates_is_taken_as_the_value_it_stood_for(tmp_path):
    """`landscape.OPTIONS_PREDATED`: a file written before tangential_drift existed resumes (and a sweep
    resumes its folder) with tangential_drift=0, and only with that."""
    from jaxvesicle import landscape, sweep

    path = tmp_path / "run.h5"
    even = dataclasses.asdict(LandscapeConfig(level=4, grading=0, fire_mass="uniform"))   # the run as it was
    old = {k: v for k, v in even.items() if k not in landscape.OPTIONS_PREDATED}
    io.write_run(path, {"job": "landscape", "options": old, "padded_windows": 0}, STATE, HISTORY, table=TABLE)
    with pytest.raises(ValueError, match="written with no grading, no fire_mass, no tangential_drift"):
        io.check_resume(path, "landscape", even)               # without predates: refused, as before
    assert io.check_resume(path, "landscape", even, predates=landscape.OPTIONS_PREDATED)["job"] == "landscape"
    with pytest.raises(ValueError, match=r"tangential_drift=0\.0, this call asks tangential_drift=0\.3"):
        io.check_resume(path, "landscape", {**even, "tangential_drift": 0.3}, predates=landscape.OPTIONS_PREDATED)
    now = dataclasses.asdict(LandscapeConfig(level=4))         # graded since: not the old run
    with pytest.raises(ValueError, match=r"this call asks .*grading=2\.0"):
        io.check_resume(path, "landscape", now, predates=landscape.OPTIONS_PREDATED)
    # a sweep's task folder gets past the options to the next check (this file has no loop state)
    with pytest.raises(io.RunFileError, match="lacks the state dataset"):
        sweep.task_state(tmp_path, LandscapeConfig(level=4, grading=0, fire_mass="uniform"))


def test_cli_resume_with_another_option_is_refused_before_running(tmp_path, capsys):
    from jaxvesicle.cli import main

    _landscape_file(tmp_path / "run.h5")
    assert main(["landscape", "--resume", "--out", str(tmp_path), "--level", "5", "--quiet"]) == 2
    assert "run.h5 was written with level=4, this call asks level=5" in capsys.readouterr().err
    from jaxvesicle import landscape

    with pytest.raises(ValueError, match="written with level=4, this call asks level=3"):
        landscape.run_landscape(str(tmp_path), LandscapeConfig(level=3), resume=True)


def test_atomic_writes_leave_the_old_file_whole_and_no_partial_file(tmp_path, monkeypatch):
    js = tmp_path / "summary.json"
    io.write_json(js, {"a": 1})
    with pytest.raises(TypeError):
        io.write_json(js, {"a": object()})  # not serialisable: fails half-way through the write
    assert json.loads(js.read_text()) == {"a": 1}

    path = _landscape_file(tmp_path / "run.h5")
    before = path.read_bytes()
    real = h5py.Group.create_dataset

    def failing(self, name, *a, **kw):
        if name == "chi" and "table" in self.name:
            raise OSError("simulated disk error")
        return real(self, name, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(OSError, match="simulated disk error"):
        _landscape_file(path)
    monkeypatch.setattr(h5py.Group, "create_dataset", real)
    assert path.read_bytes() == before
    with pytest.raises(KeyboardInterrupt), io.atomic_path(tmp_path / "x.csv") as tmp:
        open(tmp, "w").write("half")
        raise KeyboardInterrupt
    assert not (tmp_path / "x.csv").exists()
    assert not list(tmp_path.glob("*.partial*"))
