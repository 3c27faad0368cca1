"""Derivatives of umbrella-window equilibria (`jaxvesicle.equilibrium.solve`) against finite differences.

    python benchmarks/equilibrium_derivatives.py --levels 3 4 --out runs/eq_derivatives

For each level: one umbrella window (R_p = 0.3 outside, chi* = 0.5, the equilibrium preset) is
run to convergence by `umbrella.run_windows` (with remeshing); from its final state
`equilibrium.solve` relaxes at fixed connectivity, and the Jacobian of three observables (chi, the
bending energy E_b, the particle's distance from the vesicle's centroid) with respect to four
parameters (U, kappa_b, R_p, chi*) is taken by reverse mode through the solve (implicit
differentiation) and compared with central differences of re-solved equilibria (step 1e-3 of
each parameter; the same at 2e-3 estimates the differences' truncation error). It prints a table
and writes ``OUT/derivatives.csv`` and, with ``--docs``, ``docs/data/equilibrium_derivatives.csv``
(the format of `docs/gen_tables.py`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxvesicle import dynamics as D  # noqa: E402
from jaxvesicle import engine, umbrella  # noqa: E402
from jaxvesicle import equilibrium as Q  # noqa: E402

PARAMS = ("U", "kappa_b", "R_p", "chi*")
OBSERVABLES = ("chi", "E_b", "distance")


def window(level, radius=0.3, side="outside", target=0.5):
    pr = umbrella.PRESETS["equilibrium"]
    b = umbrella.single_particle_windows([target], radius=radius, side=side, level=level, force_mode=pr.force_mode,
                                         adhesion_rule=pr.adhesion_rule, normal_forces=pr.normal_forces)
    t0 = time.perf_counter()
    r = umbrella.run_windows(b, route=pr.route, max_steps=20_000, remesh_every=pr.remesh_blocks(b.faces.shape[1]),
                             test=pr.test, f_tol=pr.f_tol)[0]
    p = dataclasses.replace(engine.window(b.params, 0), chi_target=jnp.asarray([target]))
    return r, p, b.terms, time.perf_counter() - t0


def measure(level):
    r, p, t, t_window = window(level)
    x0, faces, c = jnp.asarray(r["x"]), jnp.asarray(r["faces"], jnp.int32), jnp.asarray(r["centers"])

    def obs(th):
        pp = dataclasses.replace(p, U=th[0:1], kappa_b=th[1], radius=th[2:3], chi_target=th[3:4])
        xs = Q.solve(x0, faces, pp, t, centers=c)
        e, chi = D.energy_terms(xs, c, faces, pp, t)
        return jnp.stack([chi[0], e[0], jnp.linalg.norm(c[0] - jnp.mean(xs, axis=0))])

    th = jnp.array([float(p.U[0]), float(p.kappa_b), float(p.radius[0]), float(p.chi_target[0])])
    t0 = time.perf_counter()
    jac = np.asarray(jax.block_until_ready(jax.jit(jax.jacrev(obs))(th)))
    t_jac = time.perf_counter() - t0
    f = jax.jit(obs)
    rows = []
    for j, name in enumerate(PARAMS):
        h = 1e-3 * float(th[j])
        fd = (np.asarray(f(th.at[j].add(h))) - np.asarray(f(th.at[j].add(-h)))) / (2 * h)
        fd2 = (np.asarray(f(th.at[j].add(2 * h))) - np.asarray(f(th.at[j].add(-2 * h)))) / (4 * h)
        for i, o in enumerate(OBSERVABLES):
            rows.append({"level": level, "window": f"{r['status']}, {r['steps']} steps", "observable": o,
                         "parameter": name, "implicit": jac[i, j], "finite difference": fd[i],
                         "rel. difference": (jac[i, j] - fd[i]) / abs(fd[i]),
                         "fd truncation": fd[i] / fd2[i] - 1.0})
    return rows, t_window, t_jac


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--out", default="runs/eq_derivatives")
    ap.add_argument("--docs", action="store_true", help="also write docs/data/equilibrium_derivatives.csv")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    rows = []
    for level in a.levels:
        got, tw, tj = measure(level)
        print(f"level {level}: window {tw:.0f} s, Jacobian (compile + 3 adjoint solves) {tj:.0f} s", flush=True)
        rows += got
    print("| level | observable | parameter | implicit | finite difference | rel. difference | fd truncation |")
    print("|---:|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['level']} | {r['observable']} | {r['parameter']} | {r['implicit']:.6g} | "
              f"{r['finite difference']:.6g} | {r['rel. difference']:+.1e} | {r['fd truncation']:+.1e} |")
    with open(os.path.join(a.out, "derivatives.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if a.docs:
        path = os.path.join("docs", "data", "equilibrium_derivatives.csv")
        with open(path, "w", newline="") as fh:
            fh.write(f"# command: python benchmarks/equilibrium_derivatives.py --levels {' '.join(map(str, a.levels))} "
                     f"--docs\n# align: rllrrrr\n")
            w = csv.writer(fh)
            w.writerow(["level", "observable", "parameter", "implicit", "finite difference", "rel. difference",
                        "fd truncation"])
            for r in rows:
                w.writerow([r["level"], r["observable"], r["parameter"], f"{r['implicit']:.6g}",
                            f"{r['finite difference']:.6g}", f"{r['rel. difference']:+.1e}",
                            f"{r['fd truncation']:+.1e}"])
        print("wrote", path)


if __name__ == "__main__":
    main()
