"""benchmarks/suite_compile_stats.py: JAX's compile events are charged to the test that runs, each
worker's numbers are merged, and the table lists the longest tests and a total row. Nothing is timed
here and no pytest is started: the plugin's hooks are called as pytest would call them."""

import json
import types

from helpers import load_script


def test_events_are_charged_to_the_running_test_and_merged_into_a_table(tmp_path, monkeypatch):
    m = load_script("benchmarks/suite_compile_stats.py")
    item = types.SimpleNamespace(nodeid="tests/test_x.py::test_a", user_properties=[])
    m._on_duration("/jax/core/compile/backend_compile_duration", 2.0)      # between tests: not charged
    m.pytest_runtest_protocol(item, None)
    m._on_duration("/jax/core/compile/backend_compile_duration", 1.5)
    m._on_duration("/jax/core/compile/backend_compile_duration", 0.5)
    m._on_duration("/jax/core/compile/jaxpr_trace_duration", 0.25)
    m._on_event("/jax/compilation_cache/cache_hits")
    m.pytest_runtest_makereport(item, types.SimpleNamespace(when="teardown"))
    m.pytest_runtest_logfinish(item.nodeid, None)
    m._on_duration("/jax/core/compile/backend_compile_duration", 4.0)      # after it: not charged
    got = m._stats[item.nodeid]
    assert got["backend_compile_duration"] == 2.0 and got["n_backend_compile_duration"] == 2
    assert got["jaxpr_trace_duration"] == 0.25 and got["n_cache_hits"] == 1 and got["wall"] >= 0.0
    assert list(m._stats) == [item.nodeid]

    monkeypatch.setenv(m.STATS_DIR_ENV, str(tmp_path))
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw0")
    m.pytest_sessionfinish(None)
    (tmp_path / "stats_gw1.json").write_text(json.dumps(
        {"tests/test_y.py::test_b": {"wall": 9.0, "backend_compile_duration": 6.0, "n_backend_compile_duration": 3}}))
    stats = m.merge(tmp_path)
    assert set(stats) == {"tests/test_x.py::test_a", "tests/test_y.py::test_b"}
    rows = m.table(stats, top=1)
    assert [r["test"] for r in rows] == ["test_b", "all 2 tests"]   # longest first, then the total
    assert rows[-1]["backend compile s"] == "8.0" and rows[-1]["compiles"] == "5" and rows[-1]["cache hits"] == "1"
