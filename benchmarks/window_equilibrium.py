"""Why the umbrella window of issue 4's target 3 has no equilibrium to compare routes against.

The window: R_p = 0.3 outside, chi* = 0.5, level 4, Table 1 parameters, the wrapped start
(`umbrella.single_particle_windows`). Four measurements, printed as tables:

1. **FIRE's step collapses.** FIRE with the default settings, its step ``dt`` read every
   block from the checkpoint arrays: the smallest step, the step and the fictitious time of the
   last block, and the status (``"stalled"`` when the energy test passed in a block that
   advanced less than `integrators.Fire.stall_fraction` of an Euler block).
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

Two opt-in parts:

5. ``--landscape``: FIRE on the nine windows chi* = 0.1 ... 0.9 of the default landscape, with
   the smallest step of each window, its last block's time and its status.
6. ``--projected-h``: FIRE on the window with ``H_i = K_i . n_i / 2`` (continuous) patched into
   `geometry.compute_geometry` for this process. That is *not* the SPEC's convention; it shows
   what the sign discontinuity costs.

Run from the repository root (parts 1-4: about 90 s on 2 idle cores)::

    python benchmarks/window_equilibrium.py
    python benchmarks/window_equilibrium.py --landscape --projected-h
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle  # noqa: F401  (float64)
from jaxvesicle import dynamics as D
from jaxvesicle import engine, integrators as I
from jaxvesicle import forces as Fo
from jaxvesicle import umbrella as U
from jaxvesicle.geometry import compute_geometry

RADIUS, SIDE, TARGET = 0.3, "outside", 0.5


def batch(level, dt, targets=(TARGET,)):
    """The wrapped-start windows of this study (`umbrella.single_particle_windows`)."""
    return U.single_particle_windows(list(targets), radius=RADIUS, side=SIDE, level=level, dt=dt, start="wrapped")


def fire_windows(level, max_steps, targets=(TARGET,)):
    """FIRE on windows at ``targets``; per window the result, the smallest step, the step at the
    end and the last block's fictitious time / an Euler block's."""
    b = batch(level, 0.01, targets)
    W = len(targets)
    dts, times = [], []
    t0 = time.perf_counter()

    def ck(a):   # the step of a window that has stopped stays frozen, so the last rows are its own
        dts.append(np.asarray(a["fire_dt"], float).copy())
        times.append(np.asarray(a["t_prev"], float).copy())

    rs = U.run_windows(b, route="fire", max_steps=max_steps, checkpoint=ck)
    wall = time.perf_counter() - t0
    dts, times = np.array(dts), np.array(times)
    out = []
    for w in range(W):
        n = int(np.ceil(rs[w]["steps"] / 100))            # the window's own blocks
        last = times[n - 1, w] - (times[n - 2, w] if n > 1 else 0.0)
        out.append(dict(r=rs[w], min_dt=float(dts[:n, w].min()), end_dt=float(dts[n - 1, w]),
                        last_block=last / (100 * 0.01)))
    return b, out, wall


def fire_collapse(level, max_steps):
    b, (o,), wall = fire_windows(level, max_steps)
    r = o["r"]
    print("\n## 1. FIRE's step (default settings: 100-step blocks, remesh every 5, e_tol 1e-4, chi_tol 2e-3)\n")
    print("| status | steps | wall s | smallest dt | dt at the end | last block's time / Euler block's "
          "| E_total/8 pi kb | chi |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {r['status']} | {r['steps']} | {wall:.1f} | {o['min_dt']:.2e} | {o['end_dt']:.2e} | "
          f"{o['last_block']:.2e} | {r['E_total_norm']:.4f} | {r['chi']:.4f} |")
    return b, r


def landscape_steps(level, max_steps):
    targets = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    _, out, wall = fire_windows(level, max_steps, targets)
    print(f"\n## 5. FIRE's step in the nine windows of the default landscape ({wall:.0f} s)\n")
    print("| chi* | status | steps | smallest dt | last block's time / Euler block's | E_total/8 pi kb | chi |")
    print("|---|---|---|---|---|---|---|")
    for t, o in zip(targets, out):
        r = o["r"]
        print(f"| {t} | {r['status']} | {r['steps']} | {o['min_dt']:.1e} | {o['last_block']:.1e} | "
              f"{r['E_total_norm']:.4f} | {r['chi']:.4f} |")
    print(f"\n{sum(o['r']['status'] == 'stalled' for o in out)} of {len(out)} stalled")


def projected_h(level, max_steps):
    """Part 6: patch H = K.n / 2 into compute_geometry (this process only) and rerun FIRE."""
    import jaxvesicle.energies as En
    import jaxvesicle.geometry as G

    orig = G.compute_geometry

    def cg(vertices, faces):
        g = orig(vertices, faces)
        return dataclasses.replace(g, H=0.5 * G.dot_last(g.K, g.vertex_normal))

    mods = [m for m in (G, D, Fo, En, U) if getattr(m, "compute_geometry", None) is orig]
    for m in mods:
        m.compute_geometry = cg
    jax.clear_caches()
    engine.batched_block.cache_clear()
    try:
        b = batch(level, 0.01)
        rows = []
        t0 = time.perf_counter()
        r = U.run_windows(b, route="fire", max_steps=max_steps,
                          callback=lambda i: rows.append((i["block"], i["energies"][0][6], i["energy_rate"][0])))[0]
        wall = time.perf_counter() - t0
    finally:
        for m in mods:
            m.compute_geometry = orig
        jax.clear_caches()
        engine.batched_block.cache_clear()
    print("\n## 6. FIRE with H = K.n/2 (not the SPEC's convention)\n")
    print(f"status {r['status']} after {r['steps']} steps ({wall:.1f} s); E_total {rows[0][1]:.5f} (block 1) -> "
          f"{rows[-1][1]:.5f}; median energy rate over the last 20 blocks "
          f"{np.median([x[2] for x in rows[-20:]]):.1e} (tolerance 1e-4)")


def reversing_vertices(b, r, hs=(1e-6, 1e-4)):
    p, t = engine.window(b.params, 0), b.terms
    x, f, c = jnp.asarray(r["x"]), jnp.asarray(r["faces"]), jnp.asarray(r["centers"])
    fx, _ = D.compute_forces(x, c, f, p, t)
    g = compute_geometry(x, f)
    d = np.asarray(Fo.unit_vectors(x, c[0])[1]) - RADIUS   # the package's distance to the centre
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
    ap.add_argument("--landscape", action="store_true", help="part 5: the nine default windows")
    ap.add_argument("--projected-h", action="store_true", help="part 6: FIRE with H = K.n/2 patched in")
    ap.add_argument("--only-optional", action="store_true", help="skip parts 1-4")
    a = ap.parse_args(argv)
    print(f"# window_equilibrium: level {a.level}, R_p = {RADIUS} {SIDE}, chi* = {TARGET}, wrapped start; "
          f"jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"stall threshold {I.FIRE.stall_fraction} of an Euler block")
    if not a.only_optional:
        b, r = fire_collapse(a.level, a.fire_steps)
        reversing_vertices(b, r)
        euler_paper(a.level, a.euler_steps)
        euler_fixed(a.level, a.fixed_steps, r["E_total"])
    if a.landscape:
        landscape_steps(a.level, a.fire_steps)
    if a.projected_h:
        projected_h(a.level, a.fire_steps)


if __name__ == "__main__":
    main()
