"""Exact relaxation alternated with the landscape's remesh, on a saved two-particle window (issue 19).

    python benchmarks/two_particle_ladder.py --side outside --targets 0.6 0.65 0.7 --save runs/lad
    python benchmarks/relax_remesh_cycles.py --state runs/lad_0.7.npz --target 0.7 --cycles 10
    python benchmarks/relax_remesh_cycles.py --state runs/lad_0.7.npz --target 0.7 --remesh push-only

Each cycle relaxes the membrane at its fixed mesh by Newton's method in the normal coordinates of
`equilibrium` (`stationarity`, `hessian_vector_product`; conjugate gradients in the complement of
`symmetry_modes`), every step rebased on the moved normals and damped by a backtracking line search on
``E_total + E_bias``, to a normal force density below ``--newton-tol``; then prints the energy (the
one the equilibrium test records before a remesh), chi and the energy terms, and remeshes:

* ``job``: `remesh.regularize` (flips, tangential averaging) and `engine.push_out_of_particles`, as
  the landscape job's remesh;
* ``push-only``: the push-out alone; ``averaging-only``: the averaging alone (no flips, no push-out);
* ``no-deeper``: flips and averaging, then the push-out with ``before`` (`engine.PUSH_OUTS`).

A fixed point of relax-then-remesh prints the same energy every cycle; docs/landscapes_equilibrium.md
("Where the three high windows are held up") has what the held pair's chi* = 0.7 window printed.
The window is rebuilt as `two_particle_ladder.py` builds it (R_p = 0.3, 90 degrees, body frame,
the equilibrium preset's model), at the level of the saved mesh.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

REMESHES = ("job", "push-only", "averaging-only", "no-deeper")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--state", required=True, help="an .npz of two_particle_ladder.py --save (x, faces, centers)")
    ap.add_argument("--target", type=float, required=True, help="the window's chi*")
    ap.add_argument("--side", choices=["outside", "inside"], default="outside")
    ap.add_argument("--cycles", type=int, default=10)
    ap.add_argument("--remesh", choices=REMESHES, default="job")
    ap.add_argument("--newton-tol", type=float, default=1e-5, help="max |g_i|/A_i that ends a relaxation")
    ap.add_argument("--save", help="an .npz for the last state")
    a = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jaxvesicle import engine
    from jaxvesicle import equilibrium as EQ
    from jaxvesicle import dynamics as D
    from jaxvesicle import geometry as G
    from jaxvesicle import remesh as R
    from jaxvesicle import umbrella as U
    from jaxvesicle.mesh import icosphere

    z = np.load(a.state)
    x, f = jnp.asarray(z["x"]), jnp.asarray(z["faces"], jnp.int32)
    c = jnp.asarray(z["centers"]).reshape(-1, 3)
    level = next(k for k in range(9) if len(icosphere(k).vertices) == x.shape[0])
    pr = U.PRESETS["equilibrium"]
    b = U.two_particle_windows([a.target], radius=0.3, side=a.side, level=level, separation_deg=90.0, frame="body",
                               adhesion_rule=pr.adhesion_rule, normal_forces=pr.normal_forces,
                               force_mode=pr.force_mode)
    p = dataclasses.replace(engine.window(b.params, 0), chi_target=jnp.full((2,), a.target))
    terms = b.terms
    norm = 8.0 * np.pi * float(np.asarray(p.kappa_b))
    radii = np.asarray(p.radius)

    @jax.jit
    def energy(s, x0, faces):
        return D.gradient_energy(x0 + s[:, None] * G.vertex_normals(x0, faces), c, faces, p, terms)

    @jax.jit
    def newton_direction(x0, faces):
        s0 = jnp.zeros(x0.shape[0], x0.dtype)
        g = EQ.stationarity(s0, x0, c, faces, p, terms)
        q = EQ.symmetry_modes(x0, G.vertex_normals(x0, faces), c)
        proj = lambda v: v - q @ (q.T @ v)  # noqa: E731
        hv = lambda v: proj(EQ.hessian_vector_product(s0, proj(v), x0, c, faces, p, terms))  # noqa: E731
        ds, _ = jax.scipy.sparse.linalg.cg(hv, -proj(g), tol=1e-8, maxiter=3000)
        return ds, jnp.max(jnp.abs(g) / G.vertex_areas(x0, faces)), jnp.vdot(g, ds)

    def relax(x, faces, max_iter=20):
        for k in range(max_iter):
            ds, dens, slope = newton_direction(x, faces)
            if float(dens) < a.newton_tol:
                return x, float(dens), k
            e0, step = float(energy(jnp.zeros_like(ds), x, faces)), 1.0
            while step > 1e-4 and float(energy(step * ds, x, faces)) >= e0 + 1e-4 * step * float(slope):
                step *= 0.5
            x = x + step * ds[:, None] * G.vertex_normals(x, faces)
        return x, float(dens), max_iter

    print(f"{a.state}: chi* = {a.target:g}, level {level}, remesh {a.remesh!r}")
    print("| cycle | Newton steps | max abs(g)/A | E_total/8 pi kb | relative change | chi | E_bending/8 pi kb | "
          "E_adhesion/8 pi kb | remesh: flips | largest move | wall s |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    prev = None
    for cyc in range(a.cycles):
        t0 = time.perf_counter()
        x, dens, its = relax(x, f)
        e, chi = engine.energy_terms_jit(x, c, f, p, terms)
        E = float(e[6]) / norm
        xh, fh = np.asarray(x), np.asarray(f)
        if a.remesh == "push-only":
            xn, fn, flips = xh, fh, 0
        else:
            xn, fn, info = R.regularize(xh, fh, flips=a.remesh != "averaging-only", averaging="tangential")
            flips = info["n_flipped"]
        move = float(np.max(np.linalg.norm(xn - xh, axis=1)))   # before the push-out
        if a.remesh != "averaging-only":
            xn = engine.push_out_of_particles(xn, np.asarray(c), radii,
                                              before=xh if a.remesh == "no-deeper" else None)
        change = "" if prev is None else f"{(E - prev) / abs(prev):+.2e}"
        print(f"| {cyc} | {its} | {dens:.1e} | {E:.6f} | {change} | {float(np.mean(chi)):.5f} | "
              f"{float(e[0]) / norm:.5f} | {float(e[3]) / norm:.5f} | {flips} | {move:.2e} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
        prev = E
        x, f = jnp.asarray(xn), jnp.asarray(fn, jnp.int32)
    if a.save:
        np.savez(a.save, x=np.asarray(x), faces=np.asarray(f), centers=np.asarray(c))


if __name__ == "__main__":
    main()
