"""Where the test suite's time goes: XLA compiling, tracing and lowering per test (issue 24).

    python benchmarks/suite_compile_stats.py            # runs the default test command, ~13 min
    python benchmarks/suite_compile_stats.py --docs     # and writes docs/data/suite_compile.csv

Runs ``python -m pytest -q`` (the README's test command, pytest-xdist workers and all) with this
file as a pytest plugin (``-p suite_compile_stats``). In every worker the plugin listens to JAX's
monitoring events (`jax.monitoring`: the backend compile, jaxpr tracing and MLIR lowering
durations, the persistent cache's hits and misses) and charges them to the test that is running,
with the test's wall time; each worker writes a JSON file, and this script merges them into a
table: the tests of longest wall time and a total row. Only what runs in the test processes is
seen: a test that starts a command line or a notebook kernel compiles in that subprocess, and shows
its wall time with no compile time.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
STATS_DIR_ENV = "SUITE_COMPILE_STATS_DIR"
EVENTS = {"backend_compile_duration": "backend compile s", "jaxpr_trace_duration": "trace s",
          "jaxpr_to_mlir_module_duration": "lowering s"}

# --------------------------------------------------------------------------
# the pytest plugin (imported by pytest in each worker)

_current: dict = {"test": None}
_stats: dict = collections.defaultdict(lambda: collections.defaultdict(float))


def _on_duration(event, duration, **_):
    if _current["test"] is not None:
        name = event.rsplit("/", 1)[-1]
        _stats[_current["test"]][name] += duration
        _stats[_current["test"]]["n_" + name] += 1


def _on_event(event, **_):
    if _current["test"] is not None:
        _stats[_current["test"]]["n_" + event.rsplit("/", 1)[-1]] += 1


def pytest_configure(config):
    if os.environ.get(STATS_DIR_ENV):
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)


def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid
    item.user_properties.append(("suite_compile_stats_t0", time.perf_counter()))


def pytest_runtest_logfinish(nodeid, location):
    if _current["test"] == nodeid:
        _current["test"] = None


def pytest_runtest_makereport(item, call):
    if call.when == "teardown":
        t0 = dict(item.user_properties).get("suite_compile_stats_t0")
        if t0 is not None:
            _stats[item.nodeid]["wall"] = time.perf_counter() - t0


def pytest_sessionfinish(session):
    folder = os.environ.get(STATS_DIR_ENV)
    if folder:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(os.path.join(folder, f"stats_{worker}.json"), "w") as fh:
            json.dump(_stats, fh)


# --------------------------------------------------------------------------
# the script


def merge(folder) -> dict:
    """test id -> its numbers, over every worker's JSON file in ``folder``."""
    out: dict = {}
    for path in sorted(pathlib.Path(folder).glob("stats_*.json")):
        out.update(json.loads(path.read_text()))
    return out


def table(stats, top) -> list:
    """The ``top`` tests of longest wall time and a total row, as CSV rows (strings)."""
    def row(name, v):
        return {"test": name, "wall s": f"{v.get('wall', 0.0):.1f}",
                **{label: f"{v.get(ev, 0.0):.1f}" for ev, label in EVENTS.items()},
                "compiles": f"{v.get('n_backend_compile_duration', 0):.0f}",
                "cache hits": f"{v.get('n_cache_hits', 0):.0f}"}

    ranked = sorted(stats.items(), key=lambda kv: -kv[1].get("wall", 0.0))
    total: dict = collections.defaultdict(float)
    for v in stats.values():
        for k, x in v.items():
            total[k] += x
    rows = [row(k.split("::", 1)[-1] if "::" in k else k, v) for k, v in ranked[:top]]
    rows.append(row(f"all {len(stats)} tests", total))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--top", type=int, default=15, help="tests listed, by wall time (default 15)")
    ap.add_argument("--docs", action="store_true", help="write docs/data/suite_compile.csv")
    ap.add_argument("--csv", default=None)
    ap.add_argument("pytest_args", nargs="*", help="more arguments for pytest (after --)")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    import speed_accuracy   # the benchmarks' CSV writer

    with tempfile.TemporaryDirectory() as folder:
        env = dict(os.environ, **{STATS_DIR_ENV: folder})
        env["PYTHONPATH"] = os.pathsep.join([str(HERE)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "suite_compile_stats", *a.pytest_args],
                             cwd=ROOT, env=env)
        wall = time.perf_counter() - t0
        stats = merge(folder)
    if not stats:
        print(f"pytest exited {rc} and no worker wrote its numbers")
        return 1
    rows = table(stats, a.top)
    cols = list(rows[0])
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(r[c] for c in cols))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    meta = [f"# command: python benchmarks/suite_compile_stats.py {' '.join(argv if argv is not None else sys.argv[1:])}",
            f"# note: pytest exit {rc}, {wall:.0f} s wall, {os.cpu_count()} cores, load average {load:.1f} at the "
            f"end; seconds charged to the test running in each test process (subprocesses not seen)"]
    paths = ([pathlib.Path(a.csv)] if a.csv else []) + ([ROOT / "docs/data/suite_compile.csv"] if a.docs else [])
    speed_accuracy.write_table_csv(paths, meta, rows)
    return 0 if rc == 0 else rc


if __name__ == "__main__":
    sys.exit(main())
