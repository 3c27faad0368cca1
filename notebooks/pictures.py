"""Render the pictures of docs/validation.md into docs/ (the biconcave tour of notebook 03, longer).

    python notebooks/pictures.py                       # level 4, 30,000 Euler steps: ~5 min on 2 cores
    python notebooks/pictures.py --level 3 --steps 4000 --out /tmp/pics   # a quick look

Writes ``mesh_curvature.png`` (the discocyte with a particle in its top dimple
after the run, coloured by mean curvature) and ``chi_timeseries.png`` (chi of
the particle against time, Fig. 8 style) into ``--out`` (default: docs/), and
prints the numbers docs/validation.md quotes.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--steps", type=int, default=30000, help="Euler steps with the particle (dt = 0.01)")
    ap.add_argument("--fire-steps", type=int, default=20000, help="budget of the particle-free relaxation")
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from jaxvesicle import driver
    from jaxvesicle import dynamics as D
    from jaxvesicle.geometry import compute_geometry
    from jaxvesicle.plots import plot_mesh, plot_timeseries

    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    v, rho, R = 0.65, 0.01, args.radius
    res0 = driver.reduced_volume_vesicle(v, level=args.level, start="oblate", route="fire",
                                         max_steps=args.fire_steps)
    x0, f0 = np.asarray(res0.state.x), np.asarray(res0.faces)
    print(f"discocyte: {res0.reason} after {res0.last['step']} FIRE steps, v = {res0.last['reduced_volume']:.4f},"
          f" {time.perf_counter() - t0:.0f} s")
    # the top dimple: the lowest vertex of the upper surface near the axis (notebook 03)
    r = np.hypot(x0[:, 0], x0[:, 1])
    near = np.flatnonzero((r < 0.25 * r.max()) & (x0[:, 2] > 0))
    i = near[np.argmin(x0[near, 2])]
    n = np.asarray(jax.jit(compute_geometry)(jnp.asarray(x0), jnp.asarray(f0)).vertex_normal)[i]
    center = x0[i] + (R + rho) * n
    gap = np.linalg.norm(x0 - center, axis=1).min() - R
    if gap < rho - 1e-9:
        center = center + (rho - gap) * n
    terms = D.Terms(bending=True, area=True, volume=True, n_particles=1, frame="space")
    params = D.make_params(kappa_v=2.0, V0=driver.volume_for_reduced_volume(v), radius=[R], rho=rho)
    history = []
    res = driver.relax(D.init_state(x0, center[None]), f0, params, terms, route="euler",
                       max_steps=args.steps, callback=history.append)
    last = res.last
    print(f"particle run: {res.reason} after {last['step']} steps (t = {last['time']:.0f}), chi = {last['chi_0']:.3f},"
          f" E_b / 8 pi kb = {last['E_bending'] / (8 * np.pi * 0.01):.3f}, {res.wall_time_s:.0f} s")
    mesh_png = os.path.join(args.out, "mesh_curvature.png")
    plot_mesh(res.state.x, res.faces, centers=res.state.centers, radii=[R], view=(25, -60), clim=(-2.0, 2.0),
              path=mesh_png, title=f"t = {last['time']:.0f}: chi = {last['chi_0']:.2f} (level {args.level})")
    ts_png = os.path.join(args.out, "chi_timeseries.png")
    plot_timeseries(history, path=ts_png, title=f"particle in the top dimple, R_p = {R}, level {args.level}")
    print(f"wrote {mesh_png}, {ts_png} ({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
