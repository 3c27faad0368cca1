"""Sweeps over parameter values and umbrella targets compile nothing after the first run.

Issue 4, target 4: the whole host loop (`driver.relax`, `umbrella.run_windows`),
not only the jitted block, must reuse its compilations when only traced values
change. Compilations are counted from JAX's own log (``jax_log_compiles``).
The timing side lives in ``benchmarks/speed_accuracy.py``.
"""

import contextlib
import logging

import jax

from jaxvesicle import driver, dynamics as D, umbrella as U
import jaxvesicle as jv


@contextlib.contextmanager
def count_compiles():
    names = []

    class H(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Compiling "):
                names.append(msg.split(" ")[1])

    h = H(level=logging.DEBUG)
    lg = logging.getLogger("jax")
    prev = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    lg.addHandler(h)
    try:
        yield names
    finally:
        lg.removeHandler(h)
        jax.config.update("jax_log_compiles", prev)


def _relax(kappa_b, dt, kappa_a):
    m = jv.spheroid_with_reduced_volume(1, 0.9, "oblate")
    p = D.make_params(kappa_b=kappa_b, dt=dt, kappa_a=kappa_a, kappa_v=kappa_a, V0=3.0)
    t = D.Terms(bending=True, area=True, volume=True)
    driver.relax(D.init_state(m.vertices), m.faces, p, t, block_steps=10, max_steps=40, remesh_every=2)


def test_counter_counts_a_fresh_compilation():
    # guards the sweep tests against a counter that never counts
    with count_compiles() as names:
        jax.jit(lambda x: x * 3.0 + 1.0)(2.0)
    assert names


def test_relax_parameter_sweep_does_not_recompile():
    _relax(0.01, 0.01, 10.0)
    with count_compiles() as names:
        for kb, dt, ka in ((0.02, 0.005, 50.0), (0.005, 0.002, 5.0)):
            _relax(kb, dt, ka)
    assert names == [], f"a parameter sweep recompiled: {names}"


def test_window_target_sweep_does_not_recompile():
    def once(targets, k_chi):
        b = U.single_particle_windows(targets, level=1, k_chi=k_chi, start="touching")
        U.run_windows(b, route="fire", block_steps=10, max_steps=40, remesh_every=2)

    once([0.3, 0.6], 10.0)
    with count_compiles() as names:
        for targets, k in (([0.2, 0.5], 5.0), ([0.4, 0.8], 20.0)):
            once(targets, k)
    assert names == [], f"a target sweep recompiled: {names}"

