import os
import tempfile

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# One XLA compilation cache for the run, shared by the pytest-xdist workers (they run different
# modules that compile many of the same programs: a program compiled by one is loaded by the
# other). A fresh folder per run (PYTEST_XDIST_TESTRUNUID is the run's id), so nothing carries
# over between runs; in the system's temporary folder.
# The command lines the tests start use the same folder (JAXVESICLE_CACHE_DIR: jaxvesicle.cache),
# so a program compiled in the test process is loaded by a subprocess and the other way round,
# and the window starts (shapes.wrapped_vesicle) are built once per run.
_run = os.environ.get("PYTEST_XDIST_TESTRUNUID", f"solo-{os.getpid()}")
os.environ["JAXVESICLE_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), f"jaxvesicle-tests-{_run}")

from jaxvesicle import cache as _cache  # noqa: E402

# Every program is cached, however fast it compiles (the CLI's default keeps those of 0.2 s and
# more), here and in the command lines and notebook kernels the tests start (they read
# JAXVESICLE_CACHE_MIN_COMPILE_S): the unit tests' op-by-op dispatch compiles hundreds of small
# programs per worker, and a worker loads the ones the other compiled. Measured (forces, geometry,
# energies, production and fused forces, paraview: 90 tests, two workers): 82 s against 91-101 s,
# user CPU 155 s against 175-190 s; the whole suite 795 s against 797 s (docs/performance.md).
os.environ[_cache.MIN_COMPILE_ENV] = "0"
_cache.enable()


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="run the long physics tests marked 'slow'")


LONG_FIRST = (
    "test_notebooks.py::test_notebook_runs",
    "test_readme.py::test_readme_python_blocks_run",
    "test_equilibrium_solve.py::test_free_vesicle_equilibrium_envelope_theorem_and_finite_differences",
    "test_equilibrium_solve.py::test_a_failed_solve_gives_nan_derivatives_with_a_warning",
    "test_landscape_devices.py::test_sharded_landscape_pads_an_odd_number_of_windows",
    "test_landscape.py::test_cli_landscape_writes_every_output",
    "test_equilibrium.py::test_the_default_job_converges_to_a_fixed_point_of_relax_then_remesh",
    "test_landscape.py::test_two_particle_windows_can_hold_the_particles",
    "test_extremes.py::test_extreme_targets_level3_and_float32_against_float64",
)
"""Tests of 25 s and more on one core (``--durations``, 2026-12-18), started first: pytest-xdist
then never begins a minute-long test at the end of the run, when the other worker has nothing left."""


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONG_FIRST)}

    def key(item):
        name = item.nodeid.split("/")[-1].split("[")[0]
        return rank.get(name, len(LONG_FIRST))

    items.sort(key=key)   # stable: the rest keep their order
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long physics run: opt in with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(1234)
