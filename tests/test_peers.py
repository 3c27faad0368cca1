"""benchmarks/peers.py without Mem3DG: it says how to get it, times jaxvesicle alone, marks the
Mem3DG cells skipped, writes its CSV and exits 0. Nothing is timed here (the numbers are not
checked); the run is level 2, one call per batch, no relaxation."""

import csv

from helpers import load_script


def _peers():
    return load_script("benchmarks/peers.py")


def test_without_mem3dg_it_points_to_the_recipe_skips_and_writes_its_csv(tmp_path, capsys, monkeypatch):
    peers = _peers()
    monkeypatch.delenv("M3DG_PYTHON", raising=False)
    out_csv = tmp_path / "peers.csv"
    missing = tmp_path / "no-venv" / "bin" / "python"
    rc = peers.main(["--levels", "2", "--repeats", "1", "--batches", "1", "--skip-relax",
                     "--mem3dg-python", str(missing), "--csv", str(out_csv)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Mem3DG is not available" in text and str(missing) in text
    assert "../shared/peers/mem3dg.md" in text and "--mem3dg-python" in text
    lines = out_csv.read_text().splitlines()
    assert lines[0].startswith("# command: python benchmarks/peers.py --levels 2")
    assert lines[1].startswith("# note: ") and "load average" in lines[1] and "mem3dg.md" in lines[1]
    rows = list(csv.DictReader(ln for ln in lines if not ln.startswith("#")))
    assert [r["measurement"] for r in rows] == ["one force evaluation, ms", "one forward-Euler step, ms"]
    for r in rows:
        assert r["level"] == "2" and r["V"] == "162"
        assert float(r["jaxvesicle"]) > 0
        assert r["Mem3DG"] == "skipped" and r["speed-up (Mem3DG / jaxvesicle)"] == "skipped"


def test_a_worker_that_cannot_import_pymem3dg_is_reported_not_raised(tmp_path):
    """A python that exists but has no pymem3dg: the worker answers with the import error."""
    import sys

    peers = _peers()
    worker, reason = peers.start_mem3dg(sys.executable)  # the project's python: no pymem3dg here
    if worker is not None:  # pymem3dg importable in the project's env: nothing to check
        worker.close()
        return
    assert "pymem3dg" in reason
