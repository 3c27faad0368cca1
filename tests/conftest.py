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

_cache.enable(min_compile_time_s=0.2)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="run the long physics tests marked 'slow'")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long physics run: opt in with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(1234)
