"""The user cache (jaxvesicle.cache): start meshes kept between runs, the command line's switch."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jaxvesicle import cache, shapes


@pytest.fixture(autouse=True)
def _restore_the_suites_cache():
    before = cache.enabled()   # conftest turns the cache on for the suite
    yield
    if before is None:
        cache.disable()
    else:
        cache.enable(before, compilation=False)


@pytest.fixture
def starts_cache(tmp_path):
    return cache.enable(tmp_path, compilation=False)   # the test process keeps its own XLA cache


def test_start_mesh_built_once_then_read(starts_cache):
    calls = []

    def build():
        calls.append(1)
        return np.arange(12.0).reshape(4, 3), np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.array([0, 0, 1.3])

    a = cache.start_mesh("demo", {"level": 1, "chi": 0.5}, build)
    b = cache.start_mesh("demo", {"level": 1, "chi": 0.5}, build)
    assert len(calls) == 1
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    cache.start_mesh("demo", {"level": 1, "chi": 0.6}, build)   # another key: built again
    assert len(calls) == 2
    assert len(list((starts_cache / "starts").glob("demo-*.npz"))) == 2


def test_wrapped_vesicle_from_the_cache_is_the_built_one(starts_cache):
    m1, c1 = shapes.wrapped_vesicle(2, 0.3, "outside", 0.5)
    assert len(list((starts_cache / "starts").glob("wrapped_vesicle-*.npz"))) == 1
    m2, c2 = shapes.wrapped_vesicle(2, 0.3, "outside", 0.5)
    cache.disable()
    m3, c3 = shapes.wrapped_vesicle(2, 0.3, "outside", 0.5)   # built afresh
    for m, c in ((m2, c2), (m3, c3)):
        np.testing.assert_array_equal(np.asarray(m.vertices), np.asarray(m1.vertices))
        np.testing.assert_array_equal(np.asarray(m.faces), np.asarray(m1.faces))
        np.testing.assert_array_equal(c, c1)


def test_off_builds_every_time(tmp_path):
    cache.disable()
    calls = []
    build = lambda: (calls.append(1), (np.zeros((3, 3)), np.zeros((1, 3), np.int32), np.zeros(3)))[1]  # noqa: E731
    cache.start_mesh("demo", {"k": 1}, build)
    cache.start_mesh("demo", {"k": 1}, build)
    assert len(calls) == 2 and cache.enabled() is None


def test_a_file_in_the_way_warns_and_runs_uncached(tmp_path):
    (tmp_path / "c").write_text("not a folder")
    with pytest.warns(cache.CacheWarning, match="cannot be used"):
        assert cache.enable(tmp_path / "c", compilation=False) is None
    assert cache.enabled() is None


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXVESICLE_CACHE_DIR", str(tmp_path / "a"))
    assert cache.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("JAXVESICLE_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache.cache_dir() == tmp_path / "x" / "jaxvesicle"


def test_the_shortest_cached_compile_follows_the_environment(monkeypatch):
    monkeypatch.delenv(cache.MIN_COMPILE_ENV, raising=False)
    assert cache.min_compile_time() == cache.MIN_COMPILE_TIME_S == 0.2
    monkeypatch.setenv(cache.MIN_COMPILE_ENV, "1.5")
    assert cache.min_compile_time() == 1.5
    for bad in ("-1", "soon", "nan"):
        monkeypatch.setenv(cache.MIN_COMPILE_ENV, bad)
        with pytest.raises(ValueError, match="JAXVESICLE_CACHE_MIN_COMPILE_S must be a number of seconds >= 0"):
            cache.min_compile_time()
    # the suite's own enable (tests/conftest.py sets the variable to 0, then calls enable()) reached JAX
    import jax
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0


def test_the_cli_refuses_a_bad_shortest_cached_compile(tmp_path):
    r = _info(tmp_path, env={cache.MIN_COMPILE_ENV: "soon"})
    assert r.returncode == 2 and "JAXVESICLE_CACHE_MIN_COMPILE_S must be a number" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def _info(tmp_path, *extra, env=None):
    env = dict(os.environ, JAXVESICLE_CACHE_DIR=str(tmp_path / "cache"), **(env or {}))
    return subprocess.run([sys.executable, "-m", "jaxvesicle.cli", "info", "--level", "1", "--json", *extra],
                          env=env, capture_output=True, text=True, timeout=300)


def test_cli_uses_the_cache_unless_told_not_to(tmp_path):
    r = _info(tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "cache" / "xla").is_dir() and (tmp_path / "cache" / "starts").is_dir()
    tmp_path = tmp_path / "second"
    r = _info(tmp_path, "--no-cache")
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "cache").exists()
    r = _info(tmp_path, "--cache-dir", str(tmp_path / "other"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "other" / "xla").is_dir() and not (tmp_path / "cache").exists()


def test_a_graded_start_is_read_back_from_the_cache(starts_cache, monkeypatch):
    """umbrella.grade_windows keeps each graded window in the start cache: the second call grades
    nothing (remesh.grade is not called) and gives the same arrays; another grading is graded anew."""
    from jaxvesicle import remesh, umbrella

    b = umbrella.single_particle_windows([0.5], radius=0.3, level=2)
    first = umbrella.grade_windows(b, remesh.Grading(2.0, 0.15))
    assert len(list((starts_cache / "starts").glob("graded_window-*.npz"))) == 1
    calls = []
    real = remesh.grade
    monkeypatch.setattr(remesh, "grade", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    again = umbrella.grade_windows(b, remesh.Grading(2.0, 0.15))
    assert calls == []
    np.testing.assert_array_equal(np.asarray(again.state.x), np.asarray(first.state.x))
    np.testing.assert_array_equal(np.asarray(again.faces), np.asarray(first.faces))
    assert again.faces.dtype == first.faces.dtype
    umbrella.grade_windows(b, remesh.Grading(2.0, 0.2))
    assert calls == [1]
    cache.disable()
    fresh = umbrella.grade_windows(b, remesh.Grading(2.0, 0.15))    # built afresh, the same mesh
    np.testing.assert_array_equal(np.asarray(fresh.state.x), np.asarray(first.state.x))
