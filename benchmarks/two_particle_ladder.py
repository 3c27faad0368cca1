"""Two-particle umbrella windows run one after another, each started from its neighbour's end state
(issue 19 measurement).

    python benchmarks/two_particle_ladder.py --side outside                # 90 degrees apart, held
    python benchmarks/two_particle_ladder.py --side inside --targets 0.1 0.2 0.3

Both particles (R_p = 0.3) are held where the touching start puts them (body frame: each window is
a constrained equilibrium at that separation) and biased to the same chi*, in the equilibrium
preset (`umbrella.PRESETS["equilibrium"]`, its default schedule) at level 4. The first window
starts from the touching sphere (`umbrella.two_particle_windows`); window k + 1 starts from window
k's final mesh (positions and triangulation), so that each window's membrane has only the step
from chi*_k to chi*_{k+1} to make, where the landscape job makes every window wrap its particles
from the touching sphere. Prints a table per window (chi of each particle, E_total/8 pi kb, status,
steps, remeshes, max |f.n|/A, wall time) and writes ``--out`` (JSON, one row per window).
docs/landscapes_equilibrium.md ("Two particles") has the numbers measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np


def _where(r, b):
    """Print the five vertices of largest |f.n|/A_i of a window's end state: the density, the
    distance to each particle's surface (in units of rho), the angle between the vertex normal and
    the direction from the nearest particle's centre, the vertex degree and smallest corner angle."""
    import jax.numpy as jnp

    from jaxvesicle import dynamics as D
    from jaxvesicle import geometry as G
    from jaxvesicle import remesh as R

    x, f, c = np.asarray(r["x"]), np.asarray(r["faces"], np.int32), np.asarray(r["centers"]).reshape(-1, 3)
    p = jax_window(b.params)
    p = dataclasses.replace(p, chi_target=jnp.asarray(np.full(c.shape[0], r["chi_target"])))
    fx, _ = D.compute_forces(jnp.asarray(x), jnp.asarray(c), jnp.asarray(f), p, b.terms)
    g = G.compute_geometry(jnp.asarray(x), jnp.asarray(f))
    n, A = np.asarray(g.vertex_normal), np.asarray(g.vertex_area)
    dens = np.abs(np.sum(np.asarray(fx) * n, axis=1)) / A
    rad = np.asarray(p.radius).reshape(-1)
    rho = float(np.asarray(p.rho).reshape(-1)[0])
    ang = R.corner_angles(x, f)
    deg = np.bincount(f.ravel(), minlength=len(x))
    for i in np.argsort(dens)[::-1][:5]:
        d = np.linalg.norm(x[i] - c, axis=1) - rad
        k = int(np.argmin(d))
        u = (x[i] - c[k]) / np.linalg.norm(x[i] - c[k])
        corner = np.degrees(np.min(ang[np.any(f == i, axis=1)]))
        print(f"    vertex {i}: |f.n|/A {dens[i]:.3g}, d/rho {np.round(d / rho, 2).tolist()}, "
              f"angle(n, radial) {np.degrees(np.arccos(np.clip(abs(n[i] @ u), 0, 1))):.1f} deg, "
              f"degree {deg[i] // 1}, smallest corner {corner:.1f} deg", flush=True)


def jax_window(params):
    from jaxvesicle import engine
    return engine.window(params, 0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--side", choices=["outside", "inside"], default="outside")
    ap.add_argument("--separation", type=float, default=90.0, help="degrees between the particles (seen from the centre)")
    ap.add_argument("--targets", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=None, help="per window (default: the preset's budget)")
    ap.add_argument("--redistribute-above", type=float, default=None,
                    help="the vertex area spread that triggers a redistribution (0: never; default: the preset's)")
    ap.add_argument("--push-out", choices=["surface", "no-deeper"], default="surface",
                    help="how a remesh puts back vertices it left inside a particle (engine.PUSH_OUTS)")
    ap.add_argument("--k-chi", type=float, default=None, help="the umbrella stiffness (default: dynamics.DEFAULT_K_CHI)")
    ap.add_argument("--tangential-drift", type=float, default=0.0,
                    help="dynamics.Terms.tangential_drift (1 / time; 0: off): the vertices drift to the "
                         "remesher's averaging target within the steps")
    ap.add_argument("--start", help="an .npz of --save (x, faces, centers): the first window starts from it")
    ap.add_argument("--out", help="JSON file (default runs/two_particle_ladder_SIDE.json)")
    ap.add_argument("--save", help="prefix of one .npz per window (final x, faces, centers) and a line on the "
                                   "vertex with the largest |f.n|/A")
    a = ap.parse_args(argv)
    import jax.numpy as jnp

    from jaxvesicle import umbrella as U

    pr = U.PRESETS["equilibrium"]
    kw = dict(radius=0.3, side=a.side, level=a.level, separation_deg=a.separation, frame="body",
              adhesion_rule=pr.adhesion_rule, normal_forces=pr.normal_forces, force_mode=pr.force_mode,
              **({} if a.k_chi is None else {"k_chi": a.k_chi}))
    rows, prev = [], None
    if a.start:
        z = np.load(a.start)
        prev = {"x": z["x"], "faces": z["faces"], "chi_target": float("nan")}
    t_all = time.perf_counter()
    print("| chi* | start | chi_0 | chi_1 | E_total/8 pi kb | status | steps | remeshes | redistributions | "
          "max abs(f.n)/A | wall s |")
    print("|---:|---|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for t in a.targets:
        b = U.two_particle_windows([t], **kw)
        if a.tangential_drift:
            b = dataclasses.replace(b, terms=dataclasses.replace(b.terms, tangential_drift=a.tangential_drift))
        if prev is not None:   # the neighbour's end state: its positions and its triangulation
            st = dataclasses.replace(b.state, x=jnp.asarray(np.asarray(prev["x"])[None], b.state.x.dtype))
            b = dataclasses.replace(b, state=st, faces=np.asarray(prev["faces"], np.int32)[None])
        n_faces = b.faces.shape[1]
        t0 = time.perf_counter()
        r = U.run_windows(b, route=pr.route, test=pr.test, f_tol=pr.f_tol, remesh_every=pr.remesh_blocks(n_faces),
                          max_steps=a.max_steps or pr.step_budget(n_faces),
                          redistribute_above=pr.redistribute_above if a.redistribute_above is None
                          else a.redistribute_above, fire_mass=pr.fire_mass, push_out=a.push_out)[0]
        wall = time.perf_counter() - t0
        chis = np.array([r["chi_0"], r["chi_1"]])
        start = ("touching" if prev is None else a.start if np.isnan(prev["chi_target"])
                 else f"chi* = {prev['chi_target']:g}")
        print(f"| {t:.2f} | {start} | {chis[0]:.4f} | {chis[1]:.4f} | {r['E_total_norm']:.4f} | {r['status']} | "
              f"{r['steps']} | {r['remeshes']} | {r['redistributions']} | {r['max_normal_force_density']:.2e} | "
              f"{wall:.0f} |", flush=True)
        rows.append({"chi_target": t, "start": start, "chi_0": float(chis[0]), "chi_1": float(chis[1]),
                     "wall_s": wall, **{k: v for k, v in r.items() if k in (
                         "E_total_norm", "E_bending_norm", "status", "steps", "remeshes", "max_normal_force_density",
                         "distance", "redistributions")}})
        if a.save:   # the end state, and where its largest normal force sits
            np.savez(f"{a.save}_{t:g}.npz", x=np.asarray(r["x"]), faces=np.asarray(r["faces"]),
                     centers=np.asarray(r["centers"]))
            _where(r, b)
        if not str(r["status"]).startswith("diverged"):
            prev = r
    out = a.out or f"runs/two_particle_ladder_{a.side}.json"
    with open(out, "w") as fh:
        json.dump(rows, fh, indent=1, default=str)
    print(f"\nwall {time.perf_counter() - t_all:.0f} s; wrote {out}")


if __name__ == "__main__":
    main()
