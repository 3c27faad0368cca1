"""Runs that cannot be lost or misled (issue 21, items 1-4): paths, output folders and their lock,
verified checkpoints, file-system faults and mesh files, each by fault injection.

No physics runs here: the jobs stop at their refusals (before anything compiles), or run with
`umbrella.run_windows` / `scenes.run_scene` replaced by fakes that write real checkpoints.
"""

import dataclasses
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys

import h5py
import numpy as np
import pytest

from jaxvesicle import io, landscape, mesh, runfolder, scenes, umbrella
from jaxvesicle.cli import EXIT_CODES, main
from jaxvesicle.config import LandscapeConfig

W, V, F = 2, 12, 20
STATE = {"x": np.random.default_rng(0).normal(size=(W, V, 3)), "faces": np.zeros((W, F, 3), np.int32),
         "n_blocks": np.asarray(4), "status": np.array(["running", "converged"]), "integrator": np.asarray("fire"),
         "rates": np.array([1e-3, 2e-5]), "empty": np.zeros((W, 0, 3))}
HISTORY = [{"block": b, "chi": np.array([0.1, 0.2]) * b, "note": f"b{b}"} for b in (1, 2, 3)]
OPTS = LandscapeConfig(level=2, targets="0.3,0.6", preset="paper", route="fire")
CLI = ["landscape", "--level", "1", "--targets", "0.3,0.6", "--preset", "paper", "--route", "fire",
       "--devices", "one", "--quiet"]


def _run_file(path, config=OPTS):
    meta = {"job": "landscape", "options": dataclasses.asdict(config), "padded_windows": 0}
    io.write_run(path, meta, STATE, HISTORY, table=[{"chi": 0.1, "status": "converged"}])
    return path


def _reseal(path):
    """Re-write the seal in the documented format (`io` module docstring): the magic line, then
    JSON with the file's size and the SHA-256 of everything after the 512-byte user block."""
    data = open(path, "rb").read()
    head = b"jaxvesicle run file\n" + json.dumps({"schema": io.RUN_SCHEMA, "bytes": len(data),
                                                  "sha256": hashlib.sha256(data[512:]).hexdigest()}).encode()
    with open(path, "r+b") as fh:
        fh.write(head.ljust(512, b" "))


def _one_line(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def fake_windows(monkeypatch):
    """`umbrella.run_windows` replaced by three blocks that only checkpoint (then ``after()``)."""
    calls = {"after": lambda: None, "blocks": 3}

    def run_windows(batch, *, checkpoint, resume=None, **kw):
        W = batch.state.x.shape[0]
        for b in range(calls["blocks"]):
            checkpoint({"x": np.asarray(batch.state.x), "centers": np.asarray(batch.state.centers),
                        "faces": np.asarray(batch.faces), "n_blocks": np.asarray(b + 1), "chi": np.full((W, 1), 0.1),
                        "stats_energies": np.zeros((W, 7)), "rates": np.zeros(W),
                        "status": np.array(["running"] * W)})
        calls["after"]()
        raise AssertionError("the fake run should have stopped")

    monkeypatch.setattr(umbrella, "run_windows", run_windows)
    return calls


# --------------------------------------------------------------------------
# 1. paths


@pytest.mark.parametrize("name, why", [("../../x", "'/', a path separator"), ("/etc/x", "'/', a path separator"),
                                       ("..", "starts with '.'"), ("a\\b", "'\\\\', a path separator"),
                                       ("", "it is empty"), ("tab\there", "a control character")])
def test_a_scene_name_that_would_leave_the_output_root_is_refused(tmp_path, monkeypatch, capsys, name, why):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text(f"name = {json.dumps(name)}\n[vesicle]\nlevel = 1\n")
    with pytest.raises(scenes.SceneError, match=r"s\.toml: name = .* cannot name an output folder"):
        scenes.load_scene("s.toml")
    assert main(["run", "s.toml", "--quiet"]) == 2
    line = _one_line(capsys)
    assert why in line and "Fix: use a plain name such as" in line and "or give the folder with --out" in line
    assert sorted(os.listdir(tmp_path)) == ["s.toml"]  # nothing written, in runs/ or above it
    assert runfolder.safe_folder_name("../../x") == "x" and runfolder.safe_folder_name("/a/b") == "a-b"


def test_a_scene_built_in_code_with_a_bad_name_cannot_become_a_path():
    with pytest.raises(runfolder.RunFolderError, match="cannot name an output folder"):
        runfolder.default_out("../outside")
    assert runfolder.default_out("two-outside") == os.path.join("runs", "two-outside")


def test_a_file_stem_is_reduced_to_a_safe_name(tmp_path):
    p = tmp_path / ".. odd name.toml"
    p.write_text("[vesicle]\nlevel = 1\n")
    assert scenes.load_scene(str(p)).name == "odd name"


def test_an_interrupted_run_without_out_names_its_real_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)

    def interrupted(scene, out, **kw):
        os.makedirs(out)
        _run_file(os.path.join(out, "run.h5"))
        raise KeyboardInterrupt

    monkeypatch.setattr(scenes, "run_scene", interrupted)
    assert main(["run", "two-outside", "--quiet"]) == 130
    line = _one_line(capsys)
    assert "resume with --resume --out runs/two-outside" in line and "None" not in line


# --------------------------------------------------------------------------
# 2. output folders: refusal, --overwrite, the lock


def test_a_fresh_run_into_a_folder_holding_a_run_is_refused(tmp_path, capsys):
    for marker in ("run.h5", "landscape.csv", "timeseries.csv", "summary.json"):
        out = tmp_path / marker.replace(".", "_")
        out.mkdir()
        (out / marker).write_text("an earlier run")
        assert main(CLI + ["--out", str(out)]) == 2
        line = _one_line(capsys)
        assert f"{out} already holds a run ({marker})" in line and "--resume" in line and "--overwrite" in line
        assert (out / marker).read_text() == "an earlier run"  # untouched
    assert main(["run", "two-outside", "--out", str(out), "--quiet"]) == 2
    assert "already holds a run" in _one_line(capsys)
    assert main(["relax", "--reduced-volume", "0.9", "--out", str(out), "--quiet"]) == 2
    line = _one_line(capsys)
    assert "replace it with --overwrite" in line and "--resume" not in line  # relax cannot resume
    assert main(CLI + ["--out", str(out), "--resume", "--overwrite"]) == 2
    assert "give one of them" in _one_line(capsys)


def test_overwrite_removes_every_file_of_the_earlier_run_and_nothing_else(tmp_path):
    out = tmp_path / "out"
    (out / "snapshots").mkdir(parents=True)
    old = ["run.h5", "run.partial.h5", "landscape.csv", "landscape.png", "window_00.vtu", "window_08.vtu",
           "summary.json", "final.vtu", "vesicle.vtu", "snapshots/snap_0009.vtu", "snapshots/snap_0009.png"]
    for f in old + ["notes.txt", "snapshots/mine.vtu"]:
        (out / f).write_text("x")
    with pytest.raises(runfolder.RunFolderError, match="already holds a run"):
        with runfolder.run_folder(out):
            pass
    with runfolder.run_folder(out, overwrite=True) as path:
        assert path == str(out) and (out / runfolder.LOCK_NAME).exists()
        assert not [f for f in old if (out / f).exists()]
    assert sorted(p.name for p in out.rglob("*")) == ["mine.vtu", "notes.txt", "snapshots"]  # lock released


def test_a_fresh_start_clears_leftovers_of_a_run_that_never_checkpointed(tmp_path):
    out = tmp_path / "out"
    (out / "snapshots").mkdir(parents=True)
    (out / "vesicle.vtu").write_text("x")               # not a run: the start was interrupted
    (out / "snapshots" / "snap_0000.vtu").write_text("x")
    with runfolder.run_folder(out):
        assert not (out / "vesicle.vtu").exists() and not (out / "snapshots" / "snap_0000.vtu").exists()


def test_overwrite_through_the_landscape_job_leaves_no_window_of_the_earlier_run(tmp_path, fake_windows):
    out = tmp_path / "out"
    out.mkdir()
    for i in range(9):
        (out / f"window_{i:02d}.vtu").write_text("nine windows")
    (out / "landscape.csv").write_text("old")
    with pytest.raises(runfolder.RunFolderError, match="already holds a run"):
        landscape.run_landscape(str(out), OPTS)

    class Stop(Exception):
        pass

    fake_windows["after"] = lambda: (_ for _ in ()).throw(Stop())
    with pytest.raises(Stop):
        landscape.run_landscape(str(out), dataclasses.replace(OPTS, level=1), overwrite=True)
    assert sorted(os.listdir(out)) == ["run.h5"]  # the new run's checkpoint, nothing of the old one
    assert int(io.read_run(out / "run.h5")[1]["n_blocks"]) == 3


def test_two_runs_cannot_write_one_folder(tmp_path, capsys):
    out = tmp_path / "out"
    with runfolder.run_folder(out):
        info = json.loads((out / runfolder.LOCK_NAME).read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        with pytest.raises(runfolder.LockError, match=rf"another run is writing {out}: pid {os.getpid()} on "):
            with runfolder.run_folder(out):
                pass
        assert main(CLI + ["--out", str(out)]) == 2
        line = _one_line(capsys)
        assert "another run is writing" in line and "Fix: wait for it to end, or give another --out" in line
    assert not (out / runfolder.LOCK_NAME).exists()
    with runfolder.run_folder(out):  # free again
        pass


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_stale_lock_is_reported_and_taken_over(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    lock = out / runfolder.LOCK_NAME
    lock.write_text(json.dumps({"pid": pid, "host": socket.gethostname(), "started": "then", "command": "x"}))
    with pytest.warns(runfolder.StaleLockWarning, match=rf"stale lock .* of pid {pid} on .*that process is gone"):
        with runfolder.run_folder(out):
            assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()
    # through the CLI: one warning line, and the run goes on (here to its refusal of another kind)
    lock.write_text(json.dumps({"pid": pid, "host": socket.gethostname()}))
    (out / "run.h5").write_text("x")
    assert main(CLI + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("jaxvesicle: warning: stale lock") and f"pid {pid}" in err[0]
    assert "already holds a run" in err[1] and len(err) == 2


def test_a_lock_of_another_host_is_not_taken(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / runfolder.LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.invalid"}))
    with pytest.raises(runfolder.LockError, match=r"names a run on another host \(pid 1 on elsewhere\.invalid.*"
                                                  r"if that run has ended, delete"):
        with runfolder.run_folder(out):
            pass
    assert (out / runfolder.LOCK_NAME).exists()


# --------------------------------------------------------------------------
# 3. checkpoints verified


def test_a_run_file_carries_its_schema_seal_fletcher32_and_manifest(tmp_path):
    path = _run_file(tmp_path / "run.h5")
    assert open(path, "rb").read(20) == b"jaxvesicle run file\n"
    with h5py.File(path) as h:
        assert h.attrs["schema"] == io.RUN_SCHEMA == 3
        assert h["state/x"].fletcher32 and h["history/chi"].fletcher32
        man = json.loads(h.attrs["manifest"])
        assert man["datasets"]["state/x"]["shape"] == [W, V, 3] and len(man["datasets"]["state/x"]["sha256"]) == 64
        assert man["columns"]["history"] == ["block", "chi", "note"]
    meta, arrays, hist, _ = io.read_run(path)
    for k, a in STATE.items():
        np.testing.assert_array_equal(arrays[k], a, err_msg=k)
    assert hist[2]["note"] == "b3" and io.read_table(path) == [{"chi": 0.1, "status": "converged"}]


def _damage(path, how, offset=0.0):
    """Damage the file ``path``; ``offset``: where, as a fraction of its size."""
    data = bytearray(open(path, "rb").read())
    how_far = isinstance(offset, float)
    offset = int(offset * len(data)) if how_far else offset
    if how == "truncate":
        data = data[:offset]
    elif how == "zero":
        data = bytearray(len(data))
    elif how == "zero512":  # (a fraction: from there, the first 512 bytes that are not zero already)
        while isinstance(offset, int) and how_far and not any(data[offset:offset + 512]) and offset < len(data):
            offset += 512
        data[offset:offset + 512] = bytes(len(data[offset:offset + 512]))
    elif how == "garble4k":
        n = len(data[offset:offset + 4096])
        data[offset:offset + n] = np.random.default_rng(offset).bytes(n)
    elif how == "flip":
        data[offset] ^= 0x01
    elif how == "append":
        data += b"more"
    open(path, "wb").write(bytes(data))


@pytest.mark.parametrize("how, offset, what", [
    ("truncate", 0, "the file is empty"), ("truncate", 4000, "the file is truncated: 4,000 of its"),
    ("truncate", 300, "the file is truncated: 300 of its"), ("zero", 0, "first 512 bytes"),
    ("zero512", 0.5, "SHA-256 does not match"), ("garble4k", 0.3, "SHA-256 does not match"),
    ("flip", 0.8, "SHA-256 does not match"), ("append", 0, r"bytes, [\d,]+ when it was written"),
    ("garble4k", 0, "first 512 bytes")])
def test_a_damaged_checkpoint_is_refused_in_one_line(tmp_path, capsys, how, offset, what):
    out = tmp_path / "out"
    out.mkdir()
    h5 = _run_file(out / "run.h5")
    _damage(h5, how, offset)
    with pytest.raises(io.RunFileError, match=what):
        io.read_run(h5)
    assert main(CLI + ["--out", str(out), "--resume"]) == 2
    line = _one_line(capsys)
    assert line.startswith(f"jaxvesicle: error: {h5}: ") and re.search(what, line)
    assert "Fix: start the run again with --overwrite (or in another --out), or resume from a copy" in line
    assert EXIT_CODES[2].startswith("refused")


def test_garbled_bytes_anywhere_are_refused_or_change_nothing(tmp_path):
    """4 KB of random bytes, 512 zeros or one flipped bit at offsets all through the file: every
    read either refuses in one line or (the bytes were already those) returns the very arrays
    written. The seal is checked before HDF5 parses anything: with it bypassed, 512 zeros in an
    attribute heap hung h5py 3.16 / HDF5 2.0 (measured), so nothing here reads past a broken seal."""
    ref = _run_file(tmp_path / "ref.h5")
    want = io.read_run(ref)
    size = os.path.getsize(ref)
    outcomes = {"refused": 0, "same": 0}
    for i, offset in enumerate(range(0, size, 997)):
        for how in ("garble4k", "zero512", "flip"):
            p = tmp_path / f"c{i}{how}.h5"
            shutil.copy(ref, p)
            _damage(p, how, offset)
            try:
                got = io.read_run(p)
            except io.RunFileError as err:
                assert str(err).startswith(f"{p}: ") and "\n" not in str(err)
                outcomes["refused"] += 1
            else:
                assert p.read_bytes() == ref.read_bytes()  # only an unchanged file reads
                assert got[0] == want[0] and got[2] == want[2]
                assert {k: a.tolist() for k, a in got[1].items()} == {k: a.tolist() for k, a in want[1].items()}
                outcomes["same"] += 1
            p.unlink()
    assert outcomes["refused"] > 50, outcomes


def test_a_missing_added_or_reshaped_dataset_is_refused(tmp_path):
    path = _run_file(tmp_path / "run.h5")
    cases = {"missing": lambda h: h.__delitem__("state/rates"),
             "added": lambda h: h.create_dataset("state/extra", data=np.ones(3)),
             "reshaped": lambda h: (h.__delitem__("state/x"), h.create_dataset("state/x", data=np.zeros((W, V + 1, 3)))),
             "rewritten": lambda h: h["state/rates"].__setitem__(0, 5.0),
             "options": lambda h: h.attrs.__setitem__("meta", json.dumps({"job": "landscape", "options": {}}))}
    messages = {"missing": "dataset state/rates is missing though the file's manifest lists it",
                "added": "dataset state/extra is not in the file's manifest",
                "reshaped": r"dataset state/x has shape \(2, 13, 3\), its manifest says \(2, 12, 3\)",
                "rewritten": "dataset state/rates fails its SHA-256 checksum",
                "options": "'meta' attribute .* fails its SHA-256 checksum"}
    for case, change in cases.items():
        p = tmp_path / f"{case}.h5"
        shutil.copy(path, p)
        with h5py.File(p, "a") as h:
            change(h)
        with pytest.raises(io.RunFileError, match="changed after it was written|when it was written"):
            io.read_run(p)  # the seal first
        _reseal(p)
        with pytest.raises(io.RunFileError, match=messages[case]):
            io.read_run(p)


@pytest.mark.parametrize("flag, value, stored", [("--level", "3", "level=2"), ("--targets", "0.3,0.7", "targets="),
                                                 ("--dtype", "float32", "dtype='float64'"),
                                                 ("--preset", "equilibrium", "preset='paper'")])
def test_a_checkpoint_of_other_options_is_refused(tmp_path, capsys, flag, value, stored):
    _run_file(tmp_path / "run.h5")
    assert main(["landscape", "--out", str(tmp_path), "--resume", flag, value, "--quiet"]) == 2
    line = _one_line(capsys)
    assert f"run.h5 was written with {stored}" in line and "Fix: drop that option" in line


def test_a_checkpoint_of_another_job_or_lacking_its_state_is_refused(tmp_path, capsys):
    _run_file(tmp_path / "run.h5")
    with pytest.raises(io.RunFileError, match="holds a 'landscape' run, this call is a 'scene' run"):
        scenes.run_scene(None, str(tmp_path), resume=True)
    # a landscape file that lacks the loop state the job resumes from
    assert main(["landscape", "--out", str(tmp_path), "--resume", "--quiet"]) == 2
    line = _one_line(capsys)
    assert "lacks the state datasets centers, step, time" in line


def test_a_landscape_checkpoint_whose_arrays_do_not_fit_its_options_is_refused(tmp_path, fake_windows):
    out = tmp_path / "out"
    config = dataclasses.replace(OPTS, level=1, start="touching")
    fake_windows["after"] = lambda: (_ for _ in ()).throw(KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        landscape.run_landscape(str(out), config)
    meta, arrays, hist, _ = io.read_run(out / "run.h5")
    full = {**arrays, **{k: np.zeros(1) for k in landscape.RESUME_KEYS if k not in arrays}}
    meta["options"]["level"] = 2  # a file whose options say level 2 but whose arrays are level 1
    io.write_run(out / "run.h5", meta, full, hist)
    with pytest.raises(io.RunFileError, match=r"state/x has shape \(2, 42, 3\), the stored options give "
                                              r"\(2, 162, 3\)"):
        landscape.run_landscape(str(out), resume=True)


def _scene_file(path, scene, **change):
    m = mesh.icosphere(1)
    P = len(scene.particles)
    arrays = {"vesicle_x": m.vertices, "vesicle_faces": m.faces, "A0": np.asarray(4 * np.pi),
              "V0": np.asarray(4.19), "prep_info": np.asarray("{}"), "centers_all": np.zeros((P, 3)),
              "placed": np.zeros(P, bool), "stage_status": np.asarray("[]"), "next_snap": np.asarray(0.0),
              "stage": np.asarray(1), "stage_done": np.asarray(True), "stage_budget": np.asarray(0),
              "x": m.vertices, "faces": m.faces, "step": np.asarray(0), "time": np.asarray(0.0)}
    arrays.update(change)
    io.write_run(path, {"job": "scene", "scene": scene.to_dict(), "dtype": "float64"}, arrays, [])


def test_a_scene_checkpoint_is_checked_against_its_scene_and_the_call(tmp_path):
    sc = scenes.load_scene("two-outside")
    _scene_file(tmp_path / "run.h5", sc)
    with pytest.raises(io.RunFileError, match="holds the scene 'two-outside', this call names 'two-inside'"):
        scenes.run_scene("two-inside", str(tmp_path), resume=True)
    _scene_file(tmp_path / "run.h5", sc, faces=np.full((80, 3), 99, np.int32))
    with pytest.raises(io.RunFileError, match=r"state/faces \(shape \(80, 3\)\) does not index the 42 vertices"):
        scenes.run_scene(None, str(tmp_path), resume=True)
    _scene_file(tmp_path / "run.h5", sc, centers_all=np.zeros((3, 3)))
    with pytest.raises(io.RunFileError, match=r"centers_all has shape \(3, 3\), the scene has 2 particles"):
        scenes.run_scene(None, str(tmp_path), resume=True)


# --------------------------------------------------------------------------
# 4. file-system faults


def _enospc(monkeypatch, when):
    """Make `h5py.Group.create_dataset` fail with ENOSPC on the call ``when(name)`` says."""
    real = h5py.Group.create_dataset

    def full(self, name, *a, **kw):
        if when(name):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, name, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", full)


def test_a_full_disk_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    path = _run_file(tmp_path / "run.h5")
    before = path.read_bytes()
    _enospc(monkeypatch, lambda name: name == "note")
    with pytest.raises(io.WriteError) as err:
        _run_file(path)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(path)
    assert str(err.value) == (f"cannot write {path}: No space left on device [ENOSPC]; the earlier run.h5 is "
                              f"unchanged")
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["run.h5"]
    monkeypatch.undo()
    io.read_run(path)  # verifies


@pytest.mark.parametrize("writer", ["csv", "json", "vtu"])
def test_every_writer_reports_a_full_disk_as_a_write_error(tmp_path, monkeypatch, writer):
    path = tmp_path / f"t.{writer}"
    write = {"csv": lambda: io.write_csv(path, [{"a": 1}], ["a"]), "json": lambda: io.write_json(path, {"a": 1}),
             "vtu": lambda: mesh.save(mesh.icosphere(1), path)}[writer]
    write()
    before = path.read_bytes()
    real = os.replace
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError(errno.ENOSPC, "no space")))
    with pytest.raises(io.WriteError, match=rf"cannot write {path}: No space left on device \[ENOSPC\]"):
        write()
    monkeypatch.setattr(os, "replace", real)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == [path.name]


def test_a_full_disk_during_a_run_is_one_line_exit_4_and_the_checkpoint_resumes(tmp_path, monkeypatch, capsys,
                                                                                  fake_windows):
    out = tmp_path / "out"
    written = {"n": 0}
    real = io.write_run

    def counting(*a, **kw):
        written["n"] += 1
        if written["n"] == 3:  # the third checkpoint finds the disk full, half-way through its write
            _enospc(monkeypatch, lambda name: name == "rates")
        return real(*a, **kw)

    monkeypatch.setattr(io, "write_run", counting)
    assert main(CLI + ["--out", str(out)]) == 4
    line = _one_line(capsys)
    assert line == (f"jaxvesicle: cannot write {out}/run.h5: No space left on device [ENOSPC]; the earlier run.h5 "
                    f"is unchanged; the last good checkpoint {out}/run.h5 is whole: fix the fault, then resume "
                    f"with --resume --out {out}")
    assert EXIT_CODES[4].startswith("the file system failed")
    assert int(io.read_run(out / "run.h5")[1]["n_blocks"]) == 2  # blocks 1 and 2, verified
    assert sorted(os.listdir(out)) == ["run.h5"]  # no partial file, and the lock released


def test_an_interrupt_during_a_checkpoint_write_keeps_the_last_one(tmp_path, monkeypatch, capsys, fake_windows):
    out = tmp_path / "out"
    real = h5py.Group.create_dataset
    count = {"n": 0}

    def interrupted(self, name, *a, **kw):
        if name == "x":
            count["n"] += 1
            if count["n"] == 2:
                raise KeyboardInterrupt  # SIGTERM/SIGINT arrive as this (cli._Interrupted)
        return real(self, name, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", interrupted)
    assert main(CLI + ["--out", str(out)]) == 130
    assert "every completed block is in" in _one_line(capsys)
    monkeypatch.undo()
    assert int(io.read_run(out / "run.h5")[1]["n_blocks"]) == 1
    assert sorted(os.listdir(out)) == ["run.h5"]


def test_an_out_that_is_a_file_or_under_one_is_refused(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    for argv in (CLI, ["run", "two-outside", "--quiet"], ["relax", "--reduced-volume", "0.9", "--quiet"]):
        assert main(argv + ["--out", str(f)]) == 2
        assert f"--out {f} is a file, not a folder" in _one_line(capsys)
        assert main(argv + ["--out", str(f / "sub")]) == 2
        assert f"--out {f / 'sub'} lies under the file {f}, so no folder can be made there" in _one_line(capsys)
    assert main(CLI + ["--out", str(f), "--resume"]) == 2
    assert "is a file, not a folder" in _one_line(capsys)
    assert f.read_text() == "x"


def test_an_unwritable_out_is_one_line_exit_4(tmp_path, monkeypatch, capsys):
    out = tmp_path / "locked" / "out"

    def denied(path, *a, **kw):  # the tests run as root, which chmod does not stop
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fspath(path))

    monkeypatch.setattr(os, "makedirs", denied)
    assert main(CLI + ["--out", str(out)]) == 4
    assert _one_line(capsys) == f"jaxvesicle: {out}: Permission denied"


# --------------------------------------------------------------------------
# 4. mesh files


@pytest.mark.parametrize("ext", sorted(mesh.MESH_FORMATS))
def test_every_accepted_mesh_format_round_trips(tmp_path, ext):
    m = mesh.icosphere(1)
    mesh.save(m, tmp_path / f"m{ext}")
    back = mesh.load(tmp_path / f"m{ext}")
    assert back.n_vertices == m.n_vertices and back.n_faces == m.n_faces


@pytest.mark.parametrize("name, content, what", [
    ("m.foo", b"hello", r"unknown mesh format \(\.foo\); the formats read are \.vtu, \.vtk, \.ply"),
    ("noext", b"hello", r"unknown mesh format \(no extension\)"),
    ("m.vtu", b"\x00\x01garbage" * 20, r"meshio cannot read it as VTK XML \(SystemExit: Error: Couldn't read"),
    ("m.obj", b"v 0 0 0 # caf\xe9\n", r"not UTF-8 text \(byte 0xe9 at offset 13"),
    ("m.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", r"cannot read it as PLY \(ValueError"),
    ("m.off", b"OFF\n3 1 0\n0 0 0\n", r"cannot read it as OFF"),
    ("m.stl", b"", r"the file is empty"),
    ("m.obj", b"# no faces\n", r"no triangle cells found"),
])
def test_a_mesh_file_that_cannot_be_read_is_refused_with_the_formats(tmp_path, capsys, name, content, what):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(ValueError, match=what) as err:
        mesh.load(p)
    assert str(err.value).startswith(str(p))
    assert main(["relax", "--reduced-volume", "0.9", "--from", str(p), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    line = _one_line(capsys)
    formats = ", ".join(mesh.MESH_FORMATS)
    assert str(p) in line and (formats in line or "empty" in what or "cells" in what)


def test_a_mesh_above_the_size_limit_is_refused_before_it_is_read(tmp_path, monkeypatch):
    p = tmp_path / "huge.vtu"
    with open(p, "wb") as fh:  # sparse: no disk used
        fh.truncate(mesh.MAX_MESH_BYTES + 1)
    import meshio

    monkeypatch.setattr(meshio, "read", lambda *a, **k: pytest.fail("the file was read"))
    with pytest.raises(mesh.MeshFileError, match=r"huge\.vtu: 256\.0 MiB is larger than the limit of 256 MiB"):
        mesh.load(p)
    with pytest.raises(mesh.MeshFileError, match="larger than the limit of 0 MiB"):
        mesh.load(tmp_path / "huge.vtu", max_bytes=1000)


def test_a_scene_mesh_is_checked_when_the_scene_is_read(tmp_path):
    (tmp_path / "m.xyz").write_text("x")
    (tmp_path / "s.toml").write_text('[vesicle]\nmesh = "m.xyz"\n')
    with pytest.raises(scenes.SceneError, match=r"s\.toml: \[vesicle\] mesh: .*m\.xyz: unknown mesh format"):
        scenes.load_scene(tmp_path / "s.toml")


def test_an_unreadable_mesh_is_refused(tmp_path, monkeypatch):
    p = tmp_path / "m.vtu"
    mesh.save(mesh.icosphere(1), p)
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # root reads anything: simulate
    with pytest.raises(mesh.MeshFileError, match=r"m\.vtu: not readable \(permission denied\)"):
        mesh.load(p)
