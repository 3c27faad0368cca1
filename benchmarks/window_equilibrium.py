"""Why the umbrella window of issue 4's target 3 has no equilibrium to compare routes against.

The window: R_p = 0.3 outside, chi* = 0.5, level 4, Table 1 parameters, the wrapped start
(`umbrella.single_particle_windows`). Four measurements, printed as tables:

1. **FIRE's step collapses.** FIRE with the default settings, its step ``dt`` read every
   block from the checkpoint arrays: the smallest step, the step and the fictitious time of the
   last block, and the status (``"stalled"`` when the energy test passed in a block that
   advanced less than `driver.FIRE_STALL_FRACTION` of an Euler block).
2. **Where: the force field is discontinuous at the contact line.** At FIRE's last state, the
   vertices whose force reverses (``f(x + h f) . f(x) < 0``) for steps ``h`` far too small for any
   smooth force to reverse, with their distance to the particle, ``cos(K_i, n_i)`` and ``|K_i|``.
   ``H_i = sign(K_i . n_i) |K_i| / 2`` (SPEC) jumps by ``|K_i|`` where ``K_i`` is tangent to
   ``n_i``.
3. **Euler at the paper's dt never settles.** Forward Euler at dt = 0.01 with the default remesh
   (every 5 blocks): E_total per block, the mean jump at the blocks after a remesh against the
   others, and the energy rate against the window's tolerance.
4. **Euler without any remesh slides on.** Forward Euler at dt = 0.0025 on fixed connectivity:
   E_total keeps falling past FIRE's stopping point while the largest normal force density grows.

Run from the repository root (about 3 minutes on 2 idle cores)::

    python benchmarks/window_equilibrium.py
    python benchmarks/window_equilibrium.py --euler-steps 20000 --fixed-steps 40000 --level 4
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle  # noqa: F401  (float64)
from jaxvesicle import driver
from jaxvesicle import dynamics as D
from jaxvesicle import umbrella as U
from jaxvesicle.geometry import compute_geometry

RADIUS, SIDE, TARGET = 0.3, "outside", 0.5


def batch(level, dt):
    return U.single_particle_windows([TARGET], radius=RADIUS, side=SIDE, level=level, dt=dt, start="wrapped")


def _dt_leaf(b):
    """Index of FIRE's ``dt`` among the checkpointed carry leaves."""
    fs = jax.vmap(D.init_fire)(b.state, b.params)
    leaves = jax.tree_util.tree_leaves(fs)
    marked = jax.tree_util.tree_leaves(D.FireState(state=jax.tree_util.tree_map(lambda a: 0, fs.state),
                                                   v=0, vc=0, dt=1, alpha=0, n_pos=0))
    assert len(leaves) == len(marked)
    return marked.index(1)


def fire_collapse(level, max_steps):
    b = batch(level, 0.01)
    k = _dt_leaf(b)
    steps, times, dts = [], [], []

    def ck(a):
        dts.append(float(a[f"carry_{k}"][0]))
        times.append(float(a["t_prev"][0]))

    t0 = time.perf_counter()
    r = U.run_windows(b, route="fire", max_steps=max_steps, checkpoint=ck)[0]
    wall = time.perf_counter() - t0
    last_block_time = times[-1] - times[-2] if len(times) > 1 else times[-1]
    print("\n## 1. FIRE's step (default settings: 100-step blocks, remesh every 5, e_tol 1e-4, chi_tol 2e-3)\n")
    print("| status | steps | wall s | smallest dt | dt at the end | last block's time / Euler block's "
          "| E_total/8 pi kb | chi |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {r['status']} | {r['steps']} | {wall:.1f} | {min(dts):.2e} | {dts[-1]:.2e} | "
          f"{last_block_time / (100 * 0.01):.2e} | {r['E_total_norm']:.4f} | {r['chi']:.4f} |")
    return b, r


def reversing_vertices(b, r, hs=(1e-6, 1e-4)):
    p, t = U._take(b.params, 0), b.terms
    x, f, c = jnp.asarray(r["x"]), jnp.asarray(r["faces"]), jnp.asarray(r["centers"])
    fx, _ = D.compute_forces(x, c, f, p, t)
    g = compute_geometry(x, f)
    d = np.linalg.norm(np.asarray(x) - np.asarray(c)[0], axis=1) - RADIUS
    K, n = np.asarray(g.K), np.asarray(g.vertex_normal)
    cos = np.sum(K * n, 1) / np.linalg.norm(K, axis=1)
    dens = np.linalg.norm(np.asarray(fx), axis=1) / np.asarray(g.vertex_area)
    print("\n## 2. Vertices whose force reverses under a tiny step along it (FIRE's last state)\n")
    print("| h | vertices reversing | power f(x + h f) . f(x) |")
    print("|---|---|---|")
    flips = None
    for h in hs:
        fx2, _ = D.compute_forces(x + h * fx, c, f, p, t)
        dot = np.sum(np.asarray(fx2) * np.asarray(fx), 1)
        rev = np.where(dot < 0)[0]
        flips = rev if flips is None else flips
        print(f"| {h:g} | {len(rev)} | {float(jnp.sum(fx2 * fx)):+.3e} |")
    print("\n| vertex | distance to the particle | cos(K, n) | abs K | force density |")
    print("|---|---|---|---|---|")
    for i in flips[np.argsort(-dens[flips])][:8]:
        print(f"| {i} | {d[i]:.4f} | {cos[i]:+.3f} | {np.linalg.norm(K[i]):.3f} | {dens[i]:.3g} |")


def euler_series(level, dt, max_steps, **kw):
    b = batch(level, dt)
    rows = []

    def cb(info):
        e = info["energies"][0]
        rows.append((info["block"], e[6], info["chi"][0], info["energy_rate"][0],
                     info["max_normal_force_density"][0]))

    t0 = time.perf_counter()
    r = U.run_windows(b, route="euler", max_steps=max_steps, callback=cb, **kw)[0]
    return r, np.array(rows, float), time.perf_counter() - t0


def euler_paper(level, max_steps):
    r, a, wall = euler_series(level, 0.01, max_steps)
    E = a[:, 1]
    jump = np.diff(E)                         # E[b] - E[b-1]; a remesh after block b-1 if (b-1) % 5 == 0
    after = np.array([(int(blk) - 1) % 5 == 0 for blk in a[1:, 0]])
    half = len(a) // 2
    print("\n## 3. Forward Euler, dt = 0.01, remesh every 5 blocks\n")
    print("| status | steps | wall s | E_total first -> last | mean jump after a remesh | mean change "
          "otherwise | median energy rate, 2nd half (tolerance 1e-4) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {r['status']} | {r['steps']} | {wall:.1f} | {E[0]:.5f} -> {E[-1]:.5f} | "
          f"{np.mean(jump[after]):+.5f} | {np.mean(jump[~after]):+.5f} | {np.median(a[half:, 3]):.2e} |")


def euler_fixed(level, max_steps, fire_E):
    r, a, wall = euler_series(level, 0.0025, max_steps, remesh_every=0, remesh_min_angle=0.0)
    print("\n## 4. Forward Euler, dt = 0.0025, fixed connectivity (no remesh)\n")
    print("| step | E_total | chi | largest normal force density |")
    print("|---|---|---|---|")
    for i in np.unique(np.linspace(0, len(a) - 1, 8).astype(int)):
        print(f"| {int(a[i, 0]) * 100} | {a[i, 1]:.5f} | {a[i, 2]:.4f} | {a[i, 4]:.3g} |")
    print(f"\nFIRE stopped at E_total = {fire_E:.5f}; Euler's status: {r['status']} after {r['steps']} steps "
          f"({wall:.1f} s)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--fire-steps", type=int, default=20_000)
    ap.add_argument("--euler-steps", type=int, default=20_000)
    ap.add_argument("--fixed-steps", type=int, default=40_000)
    a = ap.parse_args(argv)
    print(f"# window_equilibrium: level {a.level}, R_p = {RADIUS} {SIDE}, chi* = {TARGET}, wrapped start; "
          f"jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"stall threshold {driver.FIRE_STALL_FRACTION} of an Euler block")
    b, r = fire_collapse(a.level, a.fire_steps)
    reversing_vertices(b, r)
    euler_paper(a.level, a.euler_steps)
    euler_fixed(a.level, a.fixed_steps, r["E_total"])


if __name__ == "__main__":
    main()
