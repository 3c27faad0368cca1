"""The force kernel's paths, paired in one process, against a numba bending-energy loop.

For each level (icosphere, float64, a perturbed sphere with a particle touching it; Table 1's
moduli, kappa_v = 2, the vertex rule of eq. 14) this times, jitted over the positions and the faces
(both arguments, as in the engine's blocks: faces closed over as constants let XLA fold the index
arithmetic, which a remeshed run cannot have), compiled ahead and warmed up, ``block_until_ready``,
the median of ``--repeats`` alternating pairs:

* ``fused``: `jaxvesicle.forces.total` (one geometry, one scatter for every per-corner term),
  the paper preset's force evaluation;
* ``per-term sum``: ``forces.bending + forces.area + forces.volume + forces.adhesion`` summed by a
  user in one ``jax.jit`` (each public function computes its own geometry; XLA may share it);
* ``equilibrium step forces``: `dynamics.compute_forces` with the equilibrium preset's terms
  (autodiff gradient of the discrete energy, the quad4 adhesion rule, normal projection, the
  umbrella bias): what one umbrella-window step of the default job evaluates;
* ``numba E_b``: benchmarks/forces.py's single-threaded ``@njit`` loop computing the discrete
  bending energy alone (the compiled-loop reference of issue 24).

Ratios are medians of the per-pair ratios (load lands on both sides of a pair). Prints a table
and writes a CSV (``--docs``: docs/data/kernel_paths.csv). With ``--before PATH`` (a checkout of
another commit, e.g. ``git worktree add /tmp/before HEAD~1``) the fused and the equilibrium step
forces of that checkout's package are paired with this one's too (columns ``fused / before``,
``equilibrium / before``), after checking that both give the same forces.

    pip install -e '.[bench]'
    python benchmarks/kernel_paths.py --levels 3 4 5 6 --repeats 30 --docs
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxvesicle import dynamics as D  # noqa: E402
from jaxvesicle import forces as Fo  # noqa: E402
from jaxvesicle import umbrella  # noqa: E402
from jaxvesicle.mesh import icosphere  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent


def _load_sibling(name):
    """Import ``benchmarks/<name>.py`` (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


speed_accuracy = _load_sibling("speed_accuracy")   # its paired timing and its numba module
bench_forces = speed_accuracy.bench_forces
KW = dict(kappa_b=0.01, kappa_a=1.0, A0=4 * np.pi, kappa_v=2.0, V0=4 / 3 * np.pi, radius=0.3, U=0.2222, rho=0.01)


def paired(fa, fb, repeats):
    """Median over alternating pairs of t(fa)/t(fb), and each one's median time (s):
    `speed_accuracy.paired_ratio`."""
    return tuple(float(v) for v in speed_accuracy.paired_ratio(fa, fb, repeats))


def problem(level):
    m = icosphere(level)
    rng = np.random.default_rng(level)
    x = np.asarray(m.vertices) * (1.0 + 0.01 * rng.standard_normal((m.n_vertices, 1)))
    center = np.array([0.0, 0.0, 1.0 + KW["radius"]])
    return jnp.asarray(x), jnp.asarray(m.faces), jnp.asarray(center)


def force_paths(Fo, D, umbrella, c):
    """The fused forces and the equilibrium step forces of one package (its modules given), jitted
    over the positions and the faces (arguments, as in the engine's blocks, not constants)."""
    k = KW
    fused = jax.jit(lambda x, f: Fo.total(x, f, kappa_b=k["kappa_b"], kappa_a=k["kappa_a"], A0=k["A0"],
                                       kappa_v=k["kappa_v"], V0=k["V0"], center=c, radius=k["radius"],
                                       U=k["U"], rho=k["rho"]))
    preset = umbrella.PRESETS["equilibrium"]
    terms = D.Terms(bending=True, area=True, n_particles=1, bias=True, frame="body",
                    force_mode=preset.force_mode, adhesion_rule=preset.adhesion_rule,
                    normal_forces=preset.normal_forces)
    p = D.make_params(radius=[k["radius"]], u=2.0, rho=k["rho"], chi_target=0.3)
    eq = jax.jit(lambda x, f: D.compute_forces(x, c[None], f, p, terms)[0])
    return fused, eq


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5, 6])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--docs", action="store_true", help="write docs/data/kernel_paths.csv")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--before", metavar="PATH", default=None,
                    help="a checkout of another commit: pair its fused and equilibrium forces with this one's")
    args = ap.parse_args(argv)
    old = None
    if args.before:
        import importlib

        _load_sibling("engine_overhead").load_before(args.before)
        old = [importlib.import_module(f"jaxvesicle_before.{m}") for m in ("forces", "dynamics", "umbrella")]
    if bench_forces.numba is None:
        print("numba is not installed: pip install -e '.[bench]'")
        return 1
    k = KW
    rows = []
    for level in args.levels:
        x, f, c = problem(level)
        fused, eq = force_paths(Fo, D, umbrella, c)
        summed = jax.jit(lambda x, f: Fo.bending(x, f, k["kappa_b"]) + Fo.area(x, f, k["kappa_a"], k["A0"])
                         + Fo.volume(x, f, k["kappa_v"], k["V0"]) + Fo.adhesion(x, f, c, k["radius"], k["U"], k["rho"]))
        comp = {}
        for name, fn in (("fused", fused), ("summed", summed), ("eq", eq)):
            t0 = time.perf_counter()
            fn.lower(x, f).compile()
            comp[name] = time.perf_counter() - t0
        np.testing.assert_allclose(np.asarray(fused(x, f)), np.asarray(summed(x, f)), rtol=0,
                                   atol=1e-11 * float(jnp.max(jnp.abs(summed(x, f)))))
        xn, fn_ = np.asarray(x), np.asarray(f)
        cst = bench_forces.numba_constants(bench_forces.KAPPA_B, xn.dtype)
        nb = lambda: bench_forces.bending_loop(xn, fn_, cst)  # noqa: E731
        run = lambda fn: (lambda: jax.block_until_ready(fn(x, f)))  # noqa: E731
        r_fused_nb, t_fused, t_nb = paired(run(fused), nb, args.repeats)
        r_sum_fused, t_sum, _ = paired(run(summed), run(fused), args.repeats)
        r_eq_nb, t_eq, _ = paired(run(eq), nb, args.repeats)
        before = {}
        if old is not None:
            fused_b, eq_b = force_paths(*old, c)
            for new_fn, old_fn in ((fused, fused_b), (eq, eq_b)):
                ref = np.asarray(old_fn(x, f))
                np.testing.assert_allclose(np.asarray(new_fn(x, f)), ref, rtol=0, atol=1e-11 * float(np.max(np.abs(ref))))
            before = {"fused / before": f"{paired(run(fused), run(fused_b), args.repeats)[0]:.3f}",
                      "equilibrium / before": f"{paired(run(eq), run(eq_b), args.repeats)[0]:.3f}"}
        rows.append({"level": level, "V": int(x.shape[0]), "fused ms": f"{1e3 * t_fused:.3f}",
                     "per-term sum ms": f"{1e3 * t_sum:.3f}", "per-term sum / fused": f"{r_sum_fused:.2f}",
                     "numba E_b ms": f"{1e3 * t_nb:.3f}", "fused / numba": f"{r_fused_nb:.2f}",
                     "equilibrium step forces ms": f"{1e3 * t_eq:.3f}", "equilibrium / numba": f"{r_eq_nb:.2f}",
                     "fused ns per vertex": f"{1e9 * t_fused / x.shape[0]:.0f}",
                     "compile s (fused / sum / eq)": f"{comp['fused']:.1f} / {comp['summed']:.1f} / {comp['eq']:.1f}",
                     **before})
        print(" | ".join(f"{a}: {b}" for a, b in rows[-1].items()), flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    meta = [f"# command: python benchmarks/kernel_paths.py {' '.join(argv if argv is not None else sys.argv[1:])}",
            f"# note: float64, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
            f"average {load:.1f} at the end; medians of {args.repeats} alternating pairs; ratios are medians of "
            f"the pairs' ratios"]
    paths = ([pathlib.Path(args.csv)] if args.csv else []) + ([ROOT / "docs/data/kernel_paths.csv"] if args.docs else [])
    speed_accuracy.write_table_csv(paths, meta, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
