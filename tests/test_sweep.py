"""``jaxvesicle sweep``: a grid of landscapes as tasks on a Dask LocalCluster of worker processes,
one resumable folder per task, reruns that skip finished tasks and resume interrupted ones, a
merged sweep.csv / sweep.json / sweep.png, and its refusals (exit 2) before anything runs."""
import csv
import json
import os
import shutil
import sys

import pytest

from jaxvesicle import io, runfolder, sweep
from jaxvesicle.cli import EXIT_CODES, main
from jaxvesicle.landscape import LANDSCAPE_COLUMNS, landscape_complete, run_landscape

pytest.importorskip("distributed")   # the `cluster` extra (in `test`, so CI has it)

# level 2, two windows of 100 steps, the analytic forces and the vertex adhesion: each task
# compiles in ~10 s where the equilibrium preset's exact gradient takes ~20 s
TINY = ["--level", "2", "--targets", "0.3,0.6", "--max-steps", "100", "--block-steps", "50",
        "--force-mode", "analytic", "--adhesion", "vertex", "--quiet"]


def _record(out) -> dict:
    return json.loads((out / "sweep.json").read_text())["parameters"]


def _unfinish(folder) -> int:
    """Make a finished landscape look killed after its last checkpoint, before its final write:
    run.h5 without the table (as every checkpoint writes it). Returns its history's length."""
    h5 = os.path.join(folder, "run.h5")
    meta, arrays, history, _ = io.read_run(h5)
    io.write_run(h5, meta, arrays, history)
    assert not landscape_complete(folder)
    return len(history)


def test_sweep_runs_each_task_in_its_folder_and_a_rerun_skips_finished_and_resumes_unfinished(
        tmp_path, monkeypatch, capsys):
    # the workers share one compilation cache (they inherit this process's environment), so the
    # second cluster's worker loads the programs the first ones compiled
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax-cache"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    out = tmp_path / "sw"
    grid = ["--radius", "0.3", "--side", "outside", "inside", "--u", "2"]
    rc = main(["sweep", *grid, *TINY, "--workers", "2", "--out", str(out)])
    assert rc == 0
    rec = _record(out)
    names = ["R0.3_outside_u2_L2", "R0.3_inside_u2_L2"]
    assert [t["task"] for t in rec["tasks"]] == names
    assert [t["action"] for t in rec["tasks"]] == ["ran", "ran"] and rec["cluster"] == "LocalCluster(2 workers)"
    # each LocalCluster worker pinned to its half of the cores, its landscape sharded over them
    half = len(os.sched_getaffinity(0)) // 2
    assert [t["cores"] for t in rec["tasks"]] == [half, half]
    assert [t["devices"] for t in rec["tasks"]] == [half, half]
    for name, side in zip(names, ("outside", "inside")):
        folder = out / name
        assert landscape_complete(folder)
        meta, _, _, _ = io.read_run(folder / "run.h5")
        opts = meta["options"]   # the grid values and the options passed through
        assert (opts["side"], opts["level"], opts["max_steps"], opts["force_mode"], opts["adhesion"]) == \
            (side, 2, 100, "analytic", "vertex")
    with open(out / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == sweep.SWEEP_COLUMNS + LANDSCAPE_COLUMNS + ["center_x", "center_y", "center_z"]
    assert [(r["task"], r["side"], r["chi_target"]) for r in rows] == \
        [(n, s, c) for n, s in zip(names, ("outside", "inside")) for c in ("0.3", "0.6")]
    with open(out / names[1] / "landscape.csv") as fh:   # the merged rows are the task's own
        assert [r["chi"] for r in csv.DictReader(fh)] == [r["chi"] for r in rows[2:]]
    assert (out / "sweep.png").stat().st_size > 0
    assert json.loads((out / "sweep.json").read_text())["columns"][0]["name"] == "task"

    # a checkpoint holds its windows in the layout of its devices: a resume over another number of
    # devices (a rerun with other --workers) is refused before anything is built
    moved = tmp_path / "moved"
    shutil.copytree(out / names[0], moved)
    meta, arrays, history, _ = io.read_run(moved / "run.h5")
    assert meta["devices"] == half   # the worker sharded its windows over its cores (one: unsharded)
    io.write_run(moved / "run.h5", {**meta, "devices": 3}, arrays, history)
    with pytest.raises(ValueError, match="sharded over 3 device.*this call shards them over 1"):
        run_landscape(str(moved), resume=True, devices=None)

    # the inside task killed after its last checkpoint; two new tasks (u = 3) whose folders another
    # process holds locked, so they fail in their worker: the rerun skips, resumes, reports the failures
    blocks = _unfinish(out / names[1])
    new = ["R0.3_outside_u3_L2", "R0.3_inside_u3_L2"]
    capsys.readouterr()
    with runfolder.folder_lock(out / new[0]), runfolder.folder_lock(out / new[1]):
        rc = main(["sweep", *grid, "3", *TINY, "--out", str(out)])
    assert rc == 5 and EXIT_CODES[5].startswith("jaxvesicle sweep: a task failed")
    err = capsys.readouterr().err
    assert all(f"sweep task {n} failed: LockError" in err for n in new)
    rec = _record(out)
    assert [(t["task"], t["action"]) for t in rec["tasks"]] == \
        [(names[0], "skipped"), (new[0], "failed"), (names[1], "resumed"), (new[1], "failed")]
    assert rec["failed"] == new and rec["rows"] == 4
    assert landscape_complete(out / names[1])
    _, _, history, _ = io.read_run(out / names[1] / "run.h5")
    assert len(history) == blocks   # resumed from its checkpoint: its finished windows ran no block again
    # the one worker has every core, but resumed on the checkpoint's devices (its windows' layout)
    resumed = rec["tasks"][2]
    assert resumed["cores"] == len(os.sched_getaffinity(0)) and resumed["devices"] == half

    # a third run of the first grid does no work: every task skipped, no cluster started
    rc = main(["sweep", *grid, *TINY, "--out", str(out)])
    assert rc == 0
    rec = _record(out)
    assert [t["action"] for t in rec["tasks"]] == ["skipped", "skipped"] and rec["cluster"] is None
    assert [t["wall_s"] for t in rec["tasks"]] == [None, None] and rec["rows"] == 4

    # a rerun with other options than a task folder's is refused before anything runs
    rc = main(["sweep", *grid, *[a if a != "100" else "200" for a in TINY], "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "R0.3_outside_u2_L2" in err and "max_steps=100" in err and "max_steps=200" in err


def test_sweep_task_names_are_safe_and_follow_the_grid():
    tasks = sweep.sweep_tasks({"radius": [0.2, 0.35], "side": ["inside"], "level": [3]}, {"targets": "0.5"})
    assert [t.name for t in tasks] == ["R0.2_inside_u2_L3", "R0.35_inside_u2_L3"]
    assert [t.config.radius for t in tasks] == [0.2, 0.35] and all(t.config.targets == "0.5" for t in tasks)
    assert [t.name for t in sweep.sweep_tasks()] == ["R0.3_outside_u2_L4"]   # the default landscape
    assert sweep.task_name({"radius": 0.3, "side": "outside", "u": 2.5, "level": 5}) == "R0.3_outside_u2.5_L5"


@pytest.mark.parametrize("grid, options, match", [
    ({"side": ["outside", "up"]}, {}, "--side 'up' is no side"),
    ({"radius": []}, {}, "--radius has no values, so the grid is empty"),
    ({"level": [3, 3]}, {}, "--level lists 3 more than once"),
    ({"kappa": [1.0]}, {}, "unknown grid axis 'kappa'"),
    ({}, {"radius": 0.2}, "radius is a grid axis"),
    ({"level": [3, 9]}, {}, "task radius=0.3, side=outside, u=2, level=9: icosphere level must be"),
])
def test_sweep_refuses_a_bad_grid(grid, options, match):
    with pytest.raises(sweep.SweepError, match=match):
        sweep.sweep_tasks(grid, options)


def test_sweep_bad_input_exits_2_before_anything_is_made(tmp_path, capsys):
    out = tmp_path / "sw"
    for argv, says in ((["--side", "sideways"], "invalid choice: 'sideways'"),
                       (["--radius"], "--radius: expected at least one argument")):
        with pytest.raises(SystemExit) as exc:
            main(["sweep", *argv, "--out", str(out)])
        assert exc.value.code == 2 and says in capsys.readouterr().err
    for argv, says in ((["--level", "2", "2"], "--level lists 2 more than once"),
                       (["--workers", str(len(os.sched_getaffinity(0)) + 1)], "the workers would share cores"),
                       (["--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "--workers sizes the LocalCluster")):
        assert main(["sweep", *argv, "--out", str(out)]) == 2
        assert says in capsys.readouterr().err
    assert not out.exists()
    with runfolder.folder_lock(out):   # another sweep writes this folder
        assert main(["sweep", *TINY, "--out", str(out)]) == 2
    assert "another run is writing" in capsys.readouterr().err


def test_sweep_names_an_unreachable_scheduler_within_its_timeout(tmp_path, capsys):
    rc = main(["sweep", *TINY, "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "1",
               "--out", str(tmp_path / "sw")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--scheduler tcp://127.0.0.1:9: no Dask scheduler answered within 1 s" in err
    assert "drop --scheduler to run on a LocalCluster" in err


def test_sweep_without_dask_exits_2_with_the_pip_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed -> ImportError
    assert main(["sweep", *TINY, "--out", str(tmp_path / "sw")]) == 2
    err = capsys.readouterr().err
    assert "not installed" in err and 'pip install "jaxvesicle[cluster]"' in err
    assert not (tmp_path / "sw").exists()


def test_plot_sweep_draws_a_line_per_task_and_an_empty_sweep(tmp_path):
    from jaxvesicle.plots import plot_sweep

    rows = [{"task": t, "chi": c, "E_total_norm": 1 + c, "E_bending_norm": 1 + 2 * c, "converged": c < 0.5}
            for t in ("A", "B") for c in (0.3, 0.6)]
    plot_sweep(rows, tmp_path / "s.png", title="two")
    plot_sweep([], tmp_path / "empty.png", title="none")   # every task failed: the axes alone
    assert (tmp_path / "s.png").stat().st_size > 0 and (tmp_path / "empty.png").stat().st_size > 0
