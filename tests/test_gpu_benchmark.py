"""benchmarks/gpu.py (issue #24, item 4) at its small setting on the CPU: the rows it times, the
ratios to the lone window and to a CPU baseline CSV, the CSV it writes, the budget that skips what
is left, and the goal's verdict. The timings themselves are the benchmark's, not asserted here."""
import csv
import importlib.util
import pathlib

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.py"
_spec = importlib.util.spec_from_file_location("gpu_benchmark", SCRIPT)
gpu = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gpu)


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(line for line in fh if not line.startswith("#")))


def test_gpu_benchmark_small_setting_times_the_batch_and_the_landscape_against_a_cpu_baseline(tmp_path, monkeypatch):
    # the landscape's run is `landscape.run_landscape` (tested in test_landscape.py; here it would
    # double the test's time): stubbed, so that the rows and ratios around it are what is tested.
    # test_gpu_benchmark_small_setting_runs_end_to_end (--runslow) runs it for real.
    monkeypatch.setattr(gpu, "run_landscape", lambda small: (5.0, 1, 0, 50) if small else pytest.fail("not small"))
    base = tmp_path / "base.csv"
    base.write_text("# command: python benchmarks/gpu.py (a made-up baseline)\n"
                    + ",".join(gpu.COLUMNS) + "\n"
                    + "lone,cpu,2,1,single,5,1.0,1.0,0.5000,1.000,,,1.0,\n"
                    + "landscape,cpu,2,1,map,50,,,,,,,10.0,\n")
    out = tmp_path / "gpu.csv"
    rows = gpu.main(["--small", "--csv", str(out), "--baseline", str(base)])
    assert [(r["part"], r["level"], r["W"], r["batching"]) for r in rows] == \
        [("lone", 2, 1, "single"), ("batch", 2, 2, "map"), ("landscape", 2, 1, "map")]   # map: the CPU's
    assert _rows(out) == [{k: str(v) for k, v in r.items()} for r in rows]
    text = out.read_text()
    assert text.startswith("# command: python benchmarks/gpu.py --small") and "backend cpu" in text
    lone, batch, land = rows
    assert lone["vs_lone"] == "1.000" and float(lone["compile_s"]) > 0
    per = float(batch["ms_per_window_step"])
    assert float(batch["ms_per_block"]) == pytest.approx(2 * 5 * per, abs=0.006)   # as printed: 0.01 ms, 1e-4 ms
    assert float(batch["vs_lone"]) == pytest.approx(per / float(lone["ms_per_window_step"]), rel=5e-3, abs=1e-3)
    assert float(batch["vs_cpu_lone"]) == pytest.approx(per / 0.5, rel=5e-3, abs=1e-3)
    assert land["wall_s"] == "5.0" and land["vs_cpu_lone"] == "0.500"
    assert land["steps"] == 50 and land["note"].startswith("0/1 converged")
    # the CSV it writes is a baseline it reads
    assert gpu.read_baseline(str(out))["lone"] == {2: float(lone["ms_per_window_step"])}


def test_gpu_benchmark_budget_skips_the_rows_left(tmp_path):
    rows = gpu.main(["--small", "--budget-s", "0", "--csv", str(tmp_path / "gpu.csv"), "--baseline",
                     str(tmp_path / "none.csv")])
    assert [r["part"] for r in rows] == ["lone", "batch", "landscape"]
    assert all(r["note"] == "skipped: budget" and r["ms_per_window_step"] == "" for r in rows)
    assert "(not found: empty)" in (tmp_path / "gpu.csv").read_text()


def test_gpu_benchmark_goal_is_the_batch_of_64_at_level_5():
    assert gpu.goal_verdict(64, 5, 0.04) == "met (<= 0.05)"
    assert gpu.goal_verdict(64, 5, 0.06) == "missed (<= 0.05)"
    assert gpu.goal_verdict(32, 5, 0.01) == gpu.goal_verdict(64, 4, 0.01) == gpu.goal_verdict(64, 5, None) == ""


@pytest.mark.slow
def test_gpu_benchmark_small_setting_runs_end_to_end(tmp_path):
    rows = gpu.main(["--small", "--csv", str(tmp_path / "gpu.csv"), "--baseline", str(tmp_path / "none.csv")])
    land = rows[-1]
    assert land["part"] == "landscape" and land["W"] == 1 and land["steps"] == 50 and float(land["wall_s"]) > 0
    assert land["note"] == "0/1 converged"
