"""No data lost on interruption (issue 7, part 3).

A `jaxvesicle landscape` run killed mid-way (SIGINT, then SIGTERM on the
resumed run, or a crash inside a block or inside a checkpoint write) leaves
a run.h5 that opens, holds every completed block, and resumes to the same
landscape.csv as an uninterrupted run, bit for bit.
"""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from jaxvesicle import engine, io, landscape
from jaxvesicle.config import LandscapeConfig

# the paper's discretisation with FIRE (its analytic forces compile in a fraction of the autodiff
# ones); the equilibrium preset's resume is tested in test_landscape.py
OPTS = LandscapeConfig(level=2, targets="0.3,0.6", max_steps=600, block_steps=20, remesh_every=5, preset="paper",
                       route="fire")
CLI = ["landscape", "--level", "2", "--targets", "0.3,0.6", "--max-steps", "600", "--block-steps", "20",
       "--remesh-every", "5", "--preset", "paper", "--route", "fire", "--devices", "one", "--quiet"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    rows = landscape.run_landscape(str(out), OPTS)
    return out, rows


def _n_blocks(h5):
    with h5py.File(h5, "r") as h:  # it must open: every write is atomic
        n = int(np.asarray(h["state/n_blocks"]))
        assert h["history/block"].shape == (n,), "history and state disagree"
        assert list(np.asarray(h["history/block"])) == list(range(1, n + 1))
    return n


def _start(args, tmp_out):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "jaxvesicle.cli", *args, "--out", str(tmp_out)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _kill_after_checkpoint(proc, h5, sig, *, after_mtime=None, timeout=120.0):
    """Wait until run.h5 is (re)written by ``proc``, then send ``sig``; return (rc, stderr)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and proc.poll() is None:
        if os.path.exists(h5) and (after_mtime is None or os.stat(h5).st_mtime_ns != after_mtime):
            break
        time.sleep(0.002)
    assert proc.poll() is None, f"the run ended before it could be interrupted: {proc.communicate()}"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def test_sigint_then_sigterm_then_resume_gives_the_uninterrupted_result(tmp_path, uninterrupted):
    full_dir, full_rows = uninterrupted
    out = tmp_path / "cut"
    h5 = out / "run.h5"

    rc, err = _kill_after_checkpoint(_start(CLI, out), h5, signal.SIGINT)
    assert rc == 130, err
    assert "interrupted (SIGINT)" in err and "resume with --resume" in err
    assert not (out / "landscape.csv").exists()
    n1 = _n_blocks(h5)
    assert 1 <= n1 < 30

    mtime = os.stat(h5).st_mtime_ns
    rc, err = _kill_after_checkpoint(_start(CLI + ["--resume"], out), h5, signal.SIGTERM,
                                     after_mtime=mtime)
    assert rc == 143, err
    assert "interrupted (SIGTERM)" in err and "resume with --resume" in err
    n2 = _n_blocks(h5)
    assert n2 > n1, "the resumed run did not add blocks before SIGTERM"
    _, _, hist, _ = io.read_run(h5)
    assert len(hist) == n2

    resumed = landscape.run_landscape(str(out), resume=True)
    assert resumed == full_rows  # exact equality of every float
    assert (out / "landscape.csv").read_bytes() == (full_dir / "landscape.csv").read_bytes()
    _, a_cut, _, _ = io.read_run(h5)
    _, a_full, _, _ = io.read_run(full_dir / "run.h5")
    for k in a_full:
        np.testing.assert_array_equal(a_cut[k], a_full[k], err_msg=k)


def test_crash_in_a_block_and_in_a_checkpoint_write_lose_nothing(tmp_path, uninterrupted, monkeypatch):
    full_dir, full_rows = uninterrupted
    out = tmp_path / "crash"
    h5 = out / "run.h5"

    real = engine.batched_block  # the host loop's jitted block (engine.run_loop looks it up per run)
    calls = {"n": 0}

    def crashing(integrator, n_steps, terms, **kw):
        fn = real(integrator, n_steps, terms, **kw)

        def wrapped(*a):
            calls["n"] += 1
            if calls["n"] == 7:
                raise RuntimeError("simulated crash inside block 7")
            return fn(*a)
        return wrapped

    monkeypatch.setattr(engine, "batched_block", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        landscape.run_landscape(str(out), OPTS)
    monkeypatch.setattr(engine, "batched_block", real)
    assert _n_blocks(h5) == 6

    # a crash half-way through writing the next checkpoint leaves the old file whole
    real_create = h5py.Group.create_dataset
    count = {"n": 0}

    def failing_create(self, name, *a, **kw):
        if "history" in self.name and name == "chi":
            count["n"] += 1
            if count["n"] == 3:
                raise OSError("simulated disk error while writing")
        return real_create(self, name, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing_create)
    with pytest.raises(OSError, match="simulated disk error"):
        landscape.run_landscape(str(out), resume=True)
    monkeypatch.setattr(h5py.Group, "create_dataset", real_create)
    assert _n_blocks(h5) == 8  # blocks 7 and 8 were written; the write of block 9 failed

    resumed = landscape.run_landscape(str(out), resume=True)
    assert resumed == full_rows
    assert (out / "landscape.csv").read_bytes() == (full_dir / "landscape.csv").read_bytes()


def test_csv_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "t.csv"
    io.write_csv(path, [{"a": 1, "b": 2}], ["a", "b"])
    before = path.read_bytes()

    class Boom:
        def __str__(self):
            raise RuntimeError("crash while formatting a row")

    with pytest.raises(RuntimeError, match="crash while formatting"):
        io.write_csv(path, [{"a": 3, "b": 4}, {"a": Boom(), "b": 5}], ["a", "b"])
    assert path.read_bytes() == before


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_swallowed_inside_a_finalizer_is_raised_again(monkeypatch, capsys, tmp_path):
    """Python prints and ignores an exception raised in a __del__ or weakref
    callback; the CLI re-raises a pending SIGTERM so the run still stops."""
    import argparse

    from jaxvesicle import cli

    class Finalizer:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)  # its handler runs inside this __del__

    def job(args):
        Finalizer()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        return 0

    parser = argparse.ArgumentParser()
    (tmp_path / "run.h5").write_text("a checkpoint")  # the message names it when it is there
    parser.set_defaults(func=job, resume=False, out=str(tmp_path))
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    before = signal.getsignal(signal.SIGTERM)
    t0 = time.monotonic()
    assert cli.main([]) == 143
    assert time.monotonic() - t0 < 3.0
    err = capsys.readouterr().err
    assert "interrupted (SIGTERM)" in err and f"resume with --resume --out {tmp_path}" in err
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


# --------------------------------------------------------------------------
# reproducibility (issue 7, part 4)

REPRO = r"""
import hashlib, sys
import numpy as np
import jaxvesicle as jv
from jaxvesicle import driver, dynamics as D

def small_relax():
    m = jv.icosphere(2)
    x = m.vertices * np.array([1.0, 1.0, 1.1])
    c = np.array([[0.0, 0.0, 1.1 + 0.3]])
    p = D.make_params(radius=[0.3], dt=0.003)  # the level-2 Morse limit is dt ~ 0.006
    t = D.Terms(n_particles=1)
    return driver.relax(D.init_state(x, c), m.faces, p, t, block_steps=50, max_steps=300, remesh_every=2)

def digest(res):
    h = hashlib.sha256()
    for a in (np.asarray(res.state.x), np.asarray(res.faces), np.asarray(res.state.centers),
              np.asarray([[r["E_total"], r["chi_0"], r["max_force"]] for r in res.history])):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()

if __name__ == "__main__":
    print(digest(small_relax()))
"""


def test_same_scene_gives_bit_identical_results_in_one_process_and_across_processes(tmp_path):
    script = tmp_path / "repro.py"
    script.write_text(REPRO)
    ns = {}
    exec(compile(REPRO.replace('if __name__ == "__main__":', "if False:"), str(script), "exec"), ns)
    a, b = ns["small_relax"](), ns["small_relax"]()
    np.testing.assert_array_equal(np.asarray(a.state.x), np.asarray(b.state.x))
    np.testing.assert_array_equal(a.faces, b.faces)
    assert [r["E_total"] for r in a.history] == [r["E_total"] for r in b.history]
    assert a.last["n_flipped"] == b.last["n_flipped"]
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ns["digest"](a)


def test_run_file_records_versions_dtype_device_and_every_parameter(uninterrupted):
    import jax

    import jaxvesicle as jv

    full_dir, _ = uninterrupted
    meta, _, _, attrs = io.read_run(full_dir / "run.h5")
    assert attrs["jaxvesicle_version"] == jv.__version__
    assert attrs["jax_version"] == jax.__version__
    assert attrs["dtype"] == "float64" and bool(attrs["jax_enable_x64"])
    assert attrs["device"].startswith(jax.devices()[0].platform)
    assert meta["options"]["level"] == 2 and meta["options"]["max_steps"] == 600
    assert set(landscape.DEFAULTS) <= set(meta["options"])
    p = meta["params"]
    for k in ("kappa_b", "kappa_a", "A0", "kappa_v", "gamma", "dt", "radius", "U", "rho", "k_chi"):
        assert k in p, k
    assert p["kappa_b"] == 0.01 and p["dt"] == 0.01 and p["radius"] == [0.3] and p["rho"] == [0.01]
