"""Are the step blocks and the host loop as fast as before the one-engine change? (paired, one process)

Loads a checkout of an earlier commit as the package ``jaxvesicle_before`` beside the current
``jaxvesicle`` and times, in the same process, alternating before/after:

* ``kernel``: one jitted `compute_forces` (a window: R_p = 0.3 outside, wrapped start, chi* = 0.5);
* ``euler block`` / ``fire block``: one jitted 100-step block of the window
  (before: ``dynamics.run_block`` / ``run_block_fire``; after: ``integrators.run_block``);
* ``relax loop``: `driver.relax` of a particle-free ellipsoid for a fixed number of FIRE blocks
  (host loop included: the history rows, the remesh every 5 blocks);
* ``window loop``: `umbrella.run_windows` of the window for a fixed number of FIRE blocks.

Warm-up first (compilation apart), ``block_until_ready``, medians of ``--repeats`` paired runs
and their ratio after / before. Prints a table and writes a CSV.

    git worktree add /tmp/before <commit>       # e.g. the commit before the engine change
    python benchmarks/engine_overhead.py --before /tmp/before --levels 4 5
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import os
import pathlib
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def load_before(path):
    """The package of the checkout at ``path`` imported as ``jaxvesicle_before``."""
    pkg = pathlib.Path(path) / "jaxvesicle"
    if not (pkg / "__init__.py").exists():
        raise SystemExit(f"--before {path}: no jaxvesicle/__init__.py there (give a checkout of the repository)")
    spec = importlib.util.spec_from_file_location("jaxvesicle_before", pkg / "__init__.py",
                                                  submodule_search_locations=[str(pkg)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["jaxvesicle_before"] = mod
    spec.loader.exec_module(mod)
    return mod


def _ready(tree):
    jax.block_until_ready(tree)
    return tree


def cases(old, new, level, steps, blocks, only=None):
    """name -> (before, after) zero-argument callables, each warmed up (``only``: these names)."""
    import importlib

    od, ou, odr = (importlib.import_module(f"jaxvesicle_before.{m}") for m in ("dynamics", "umbrella", "driver"))
    from jaxvesicle import driver as ndr
    from jaxvesicle import dynamics as nd
    from jaxvesicle import integrators as I
    from jaxvesicle import umbrella as nu

    def window(U):
        b = U.single_particle_windows([0.5], radius=0.3, side="outside", level=level, start="wrapped")
        one = lambda t: jax.tree_util.tree_map(lambda a: a[0], t)  # noqa: E731
        return b, one(b.state), jnp.asarray(b.faces[0]), one(b.params), b.terms

    ob, os_, of, op, ot = window(ou)
    nb, ns, nf, np_, nt = window(nu)
    okern = jax.jit(lambda x, c, f, p: od.compute_forces(x, c, f, p, ot))
    nkern = jax.jit(lambda x, c, f, p: nd.compute_forces(x, c, f, p, nt))
    ofs, nfs = od.init_fire(os_, op), I.FIRE.init(ns, np_)
    out = {
        "kernel": (lambda: _ready(okern(os_.x, os_.centers, of, op)), lambda: _ready(nkern(ns.x, ns.centers, nf, np_))),
        "euler block": (lambda: _ready(od.run_block(os_, of, op, n_steps=steps, terms=ot)[1].energies),
                        lambda: _ready(I.run_block(ns, nf, np_, integrator=I.EULER, n_steps=steps,
                                                   terms=nt)[1].energies)),
        "fire block": (lambda: _ready(od.run_block_fire(ofs, of, op, n_steps=steps, terms=ot)[1].energies),
                       lambda: _ready(I.run_block(nfs, nf, np_, integrator=I.FIRE, n_steps=steps,
                                                  terms=nt)[1].energies)),
    }
    m = new.icosphere(level)
    x = jnp.asarray(np.asarray(m.vertices) * np.array([1.0, 1.0, 1.3]))
    mt = nd.Terms(bending=True, area=True)
    kw = dict(route="fire", block_steps=steps, max_steps=steps * blocks, remesh_every=5, e_tol=0.0)
    out["relax loop"] = (
        lambda: odr.relax(od.init_state(x), m.faces, od.make_params(), od.Terms(bending=True, area=True), **kw),
        lambda: ndr.relax(nd.init_state(x), m.faces, nd.make_params(), mt, **kw))
    wkw = dict(route="fire", block_steps=steps, max_steps=steps * blocks, e_tol=0.0)
    out["window loop"] = (lambda: ou.run_windows(ob, **wkw), lambda: nu.run_windows(nb, **wkw))
    out = {k: v for k, v in out.items() if only is None or k in only}
    for before, after in out.values():   # warm-up: compile both
        before(), after()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True, help="a checkout of the earlier commit")
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--steps", type=int, default=100, help="steps per block")
    ap.add_argument("--blocks", type=int, default=10, help="blocks of the loop cases")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cases", nargs="+", help="only these cases (kernel, 'euler block', 'fire block', "
                                               "'relax loop', 'window loop')")
    ap.add_argument("--out", default="runs/engine_overhead.csv")
    a = ap.parse_args(argv)
    old = load_before(a.before)
    import jaxvesicle as new

    rows = []
    for level in a.levels:
        for name, (before, after) in cases(old, new, level, a.steps, a.blocks, a.cases).items():
            tb, ta = [], []
            for _ in range(a.repeats):          # paired: before and after alternate
                t0 = time.perf_counter()
                before()
                tb.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                after()
                ta.append(time.perf_counter() - t0)
            mb, ma = statistics.median(tb), statistics.median(ta)
            rows.append(dict(level=level, case=name, before_ms=1e3 * mb, after_ms=1e3 * ma, ratio=ma / mb,
                             repeats=a.repeats, backend=jax.default_backend(), machine=platform.machine()))
            print(f"level {level} {name}: {1e3 * mb:.2f} ms -> {1e3 * ma:.2f} ms", flush=True)
    print("\n| level | case | before (ms) | after (ms) | after / before |")
    print("|---:|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['level']} | {r['case']} | {r['before_ms']:.2f} | {r['after_ms']:.2f} | {r['ratio']:.3f} |")
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
