"""Numerical extremes (issue 7): Euler stability limits, chi* = 0.05 / 0.95, float32 vs float64.

Run:  python benchmarks/extremes.py dt      [--levels 3 4 5 6] [--steps 2000]
      python benchmarks/extremes.py chi     [--levels 4] [--max-steps 10000]
      python benchmarks/extremes.py dtype   [--level 4] [--max-steps 10000] [--targets 0.05 0.5 0.9]
      python benchmarks/extremes.py all     (the three, with their defaults)

Every umbrella window here starts touching (``start="touching"``, the set-up the tables in
docs/numerics.md were measured with; the landscape job's default is the wrapped start).

``dt``: the largest stable forward-Euler dt per mesh level, for two scenes
with Table 1 moduli (kappa_b = 0.01, kappa_a = 1, gamma = 1):

* **membrane**: a sphere with random radial jitter of 5% of the mean edge
  (every mode excited), bending + area terms. All trial dts run as one
  vmapped batch of `integrators.run_block` (dt is a traced per-window value);
  a dt is *stable* when, over ``--steps`` steps in blocks of 100, no position
  becomes NaN/inf, no triangle inverts and the total energy never rises
  from one block to the next (forward Euler on a gradient flow decreases
  the energy exactly when dt is below 2 / (largest stiffness eigenvalue)).
* **particle**: one umbrella window (R_p = 0.3 outside, chi* = 0.3, Euler,
  remeshing as the landscape job runs it); stable when the window neither
  diverges (`umbrella.run_windows` status) nor loses contact (chi < 0.02) in
  ``--steps``.

A geometric grid of dts is scanned, then refined between the last stable
and the first unstable value; the table gives that bracket.

``chi``: umbrella windows at chi* = 0.05 and 0.95 for R_p = 0.2 and 0.3,
outside and inside (8 windows in one batch per level, FIRE); prints the
reached chi, the energies and each window's status.

``dtype``: the same level-4 window scene (chi* = 0.05, 0.5 and 0.9, R_p = 0.3
outside) in float32 and float64; prints the differences in E_b and chi, and
the same final float64 mesh evaluated in both precisions.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import energies as E
from jaxvesicle import integrators as I
from jaxvesicle import umbrella as U


# --------------------------------------------------------------------------
# dt stability


def jittered_sphere(level, frac=0.05, seed=0):
    """Icosphere with radial jitter of ``frac`` times the mean edge length; ``(x (V, 3), faces)``."""
    m = jv.icosphere(level)
    e = np.linalg.norm(m.vertices[m.faces[:, 0]] - m.vertices[m.faces[:, 1]], axis=1).mean()
    r = np.random.default_rng(seed)
    x = m.vertices * (1.0 + frac * e * r.standard_normal((m.n_vertices, 1)))
    return x, m.faces, float(e)


@partial(jax.jit, static_argnames=("n_steps", "terms"))
def _batched_run_block(state, faces, params, *, n_steps, terms):
    return jax.vmap(lambda s, p: I.run_block(s, faces, p, integrator=I.EULER, n_steps=n_steps, terms=terms))(state, params)


def membrane_stability(level, dts, *, steps=2000, block=100, frac=0.05, **param_kw):
    """Stable flags ``(len(dts),)`` and a reason per dt for the jittered-sphere scene."""
    x, f, _ = jittered_sphere(level, frac)
    W = len(dts)
    terms = D.Terms(bending=True, area=True)
    p1 = D.make_params(**param_kw)
    params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), p1)
    params = dataclasses.replace(params, dt=jnp.asarray(dts, jnp.float64))
    s1 = D.init_state(x)
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), s1)
    faces = jnp.asarray(f, jnp.int32)
    e_prev = None
    ok = np.ones(W, bool)
    why = ["stable"] * W
    for b in range(steps // block):
        state, st = _batched_run_block(state, faces, params, n_steps=block, terms=terms)
        e = np.asarray(st.energies[:, 6])
        bad, inv = np.asarray(st.first_bad_step), np.asarray(st.n_inverted)
        for w in range(W):
            if not ok[w]:
                continue
            if bad[w] >= 0:
                ok[w], why[w] = False, f"NaN at step {bad[w]}"
            elif inv[w] > 0:
                ok[w], why[w] = False, f"{inv[w]} inverted (block {b})"
            elif e_prev is not None and not e[w] <= e_prev[w] * (1 + 1e-12):
                ok[w], why[w] = False, f"energy rose (block {b})"
        e_prev = e
        if not ok.any():
            break
    return ok, why


def particle_stability(level, dts, *, steps=2000, radius=0.3, target=0.3):
    """Stable flags for one umbrella window per dt (Euler, remeshing as in the landscape job)."""
    W = len(dts)
    b = U.single_particle_windows([target] * W, radius=radius, level=level, start="touching")
    b = dataclasses.replace(b, params=dataclasses.replace(b.params, dt=jnp.asarray(dts, jnp.float64)))
    out = U.run_windows(b, route="euler", block_steps=100, max_steps=steps, e_tol=0.0)
    # an unstable dt can also kick the membrane out of the Morse well without a NaN
    # (seen at level 2, dt = 0.012: chi fell to 5e-14): that is unstable too
    ok = np.array([not r["status"].startswith("diverged") and r["chi"] > 0.02 for r in out])
    return ok, [r["status"] if r["status"].startswith("diverged") or r["chi"] > 0.02
                else f"lost contact (chi {r['chi']:.2g})" for r in out]


def scan(fn, level, lo, hi, n=5, refine=4, **kw):
    """Geometric scan of ``n`` dts in [lo, hi], then ``refine`` more inside the bracket."""
    dts = np.geomspace(lo, hi, n)
    ok, why = fn(level, dts, **kw)
    if ok.all() or not ok.any():
        return dts, ok, why, None
    i = int(np.argmin(ok))  # first unstable
    a = dts[i - 1] if i > 0 else dts[0] / 2
    dts2 = np.geomspace(a, dts[i], refine + 2)[1:-1]
    ok2, why2 = fn(level, dts2, **kw)
    all_dt = np.concatenate([dts, dts2])
    all_ok = np.concatenate([ok, ok2])
    order = np.argsort(all_dt)
    all_dt, all_ok = all_dt[order], all_ok[order]
    all_why = [(list(why) + list(why2))[k] for k in order]
    stable = all_dt[all_ok]
    unstable = all_dt[~all_ok]
    bracket = (float(stable[stable < unstable.min()].max()) if (stable < unstable.min()).any() else None,
               float(unstable.min()))
    return all_dt, all_ok, all_why, bracket


def run_dt(a):
    print(f"## Largest stable Euler dt (Table 1 moduli, gamma = 1; {a.steps} steps per trial)\n")
    print("| scene | level | V | mean edge | largest stable dt | smallest unstable dt | "
          "unstable because | wall s |")
    print("|---|---:|---:|---:|---:|---:|---|---:|")
    # starting brackets: with the per-vertex drag (x += dt f_i / gamma, f_i ~ kappa_b A_i / h^4) the
    # membrane limit scales like h^2 / kappa_b ~ 4^-level (measured at level 3: 0.127)
    for scene in a.scenes:
        prev = None
        for level in a.levels:
            if scene == "particle" and level > a.particle_max_level:
                continue
            t0 = time.perf_counter()
            # measured: 0.127 at level 3, then / 3.7 and / 2.8 per level
            g = (a.guess if a.guess and prev is None else prev / 3.0 if prev else 0.127 * 4.0 ** (3 - level))
            fn = membrane_stability if scene == "membrane" else particle_stability
            lo, hi = (g / 2, g * 2) if scene == "membrane" else (1e-3, 0.3)
            dts, ok, why, br = scan(fn, level, lo, hi, steps=a.steps)
            m = jv.icosphere(level)
            e = np.linalg.norm(m.vertices[m.faces[:, 0]] - m.vertices[m.faces[:, 1]], axis=1).mean()
            wall = time.perf_counter() - t0
            if br is None:
                s = "all stable" if ok.all() else "all unstable"
                print(f"| {scene} | {level} | {m.n_vertices} | {e:.4f} | {s} in [{dts.min():.3g}, "
                      f"{dts.max():.3g}] | | | {wall:.0f} |", flush=True)
                continue
            reason = why[int(np.flatnonzero(dts == br[1])[0])]
            prev = br[0] if br[0] else None
            print(f"| {scene} | {level} | {m.n_vertices} | {e:.4f} | {br[0]:.3g} | {br[1]:.3g} | {reason} | "
                  f"{wall:.0f} |", flush=True)


# --------------------------------------------------------------------------
# chi* = 0.05 / 0.95


def extreme_windows(level, *, targets=(0.05, 0.95), radii=(0.2, 0.3), sides=("outside", "inside"),
                    dtype=jnp.float64):
    """One batch holding every (radius, side, target) window; returns (batch, labels)."""
    bs, labels = [], []
    for R in radii:
        for side in sides:
            bs.append(U.single_particle_windows(list(targets), radius=R, side=side, level=level, dtype=dtype,
                                                start="touching"))
            labels += [(R, side, t) for t in targets]
    cat = lambda *xs: jnp.concatenate(xs) if isinstance(xs[0], jax.Array) else np.concatenate(xs)  # noqa: E731
    batch = U.WindowBatch(state=jax.tree_util.tree_map(cat, *[b.state for b in bs]),
                          faces=np.concatenate([b.faces for b in bs]),
                          params=jax.tree_util.tree_map(cat, *[b.params for b in bs]),
                          terms=bs[0].terms, targets=np.concatenate([b.targets for b in bs]))
    return batch, labels


def run_chi(a):
    print(f"## chi* = 0.05 and 0.95 (FIRE, max {a.max_steps} steps, k_chi = {D.DEFAULT_K_CHI})\n")
    print("| level | R_p | side | chi* | chi | E_b / 8 pi kb | E_total / 8 pi kb | steps | status |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|---|")
    for level in a.levels:
        t0 = time.perf_counter()
        batch, labels = extreme_windows(level)
        rows = U.run_windows(batch, route="fire", max_steps=a.max_steps)
        for (R, side, t), r in zip(labels, rows):
            print(f"| {level} | {R} | {side} | {t} | {r['chi']:.4f} | {r['E_bending_norm']:.4f} | "
                  f"{r['E_total_norm']:.4f} | {r['steps']} | {r['status']} |", flush=True)
        print(f"\nlevel {level}: {time.perf_counter() - t0:.0f} s wall\n", flush=True)


# --------------------------------------------------------------------------
# float32 vs float64


def run_dtype(a):
    print(f"## float32 vs float64 (level {a.level}, R_p = 0.3 outside, FIRE, {a.max_steps} steps)\n")
    res = {}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        t0 = time.perf_counter()
        b = U.single_particle_windows(list(a.targets), radius=0.3, level=a.level, dtype=dt, start="touching")
        res[name] = (U.run_windows(b, route="fire", max_steps=a.max_steps), time.perf_counter() - t0)
    print("| chi* | chi (f64) | chi (f32) | |d chi| | E_b/8pikb (f64) | E_b/8pikb (f32) | rel d E_b | "
          "status f64 / f32 |")
    print("|---:|---:|---:|---:|---:|---:|---:|---|")
    for r64, r32 in zip(res["float64"][0], res["float32"][0]):
        print(f"| {r64['chi_target']} | {r64['chi']:.5f} | {r32['chi']:.5f} | {abs(r64['chi'] - r32['chi']):.2e} | "
              f"{r64['E_bending_norm']:.5f} | {r32['E_bending_norm']:.5f} | "
              f"{abs(r64['E_bending'] - r32['E_bending']) / abs(r64['E_bending']):.2e} | "
              f"{r64['status']} / {r32['status']} |")
    print(f"\nwall: float64 {res['float64'][1]:.0f} s, float32 {res['float32'][1]:.0f} s")
    # the same final float64 mesh evaluated in both precisions
    r = res["float64"][0][0]
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        x = jnp.asarray(r["x"], dt)
        g = jv.compute_geometry(x, jnp.asarray(r["faces"]))
        eb = float(E.bending_from_geometry(g, 0.01))
        chi = float(E.wrapping_fraction_from_geometry(g, x, jnp.asarray([0, 0, 1.3], dt), 0.3, 0.01))
        print(f"static evaluation of the chi* = {r['chi_target']} float64 mesh in {name}: "
              f"E_b = {eb:.9g}, chi = {chi:.9g}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["dt", "chi", "dtype", "all"])
    ap.add_argument("--levels", type=int, nargs="+", default=None)
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--steps", type=int, default=2000, help="steps per dt trial")
    ap.add_argument("--scenes", nargs="+", default=["membrane", "particle"], choices=["membrane", "particle"])
    ap.add_argument("--particle-max-level", type=int, default=4)
    ap.add_argument("--guess", type=float, default=None,
                    help="centre of the first membrane dt scan (default 0.127 * 4^(3 - level))")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--targets", type=float, nargs="+", default=[0.05, 0.5, 0.9])
    a = ap.parse_args(argv)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, cores {os.cpu_count()}, "
          f"command: python benchmarks/extremes.py {' '.join(sys.argv[1:] if argv is None else argv)}\n")
    if a.what in ("dt", "all"):
        run_dt(argparse.Namespace(**{**vars(a), "levels": a.levels or [3, 4, 5, 6]}))
    if a.what in ("chi", "all"):
        run_chi(argparse.Namespace(**{**vars(a), "levels": a.levels or [4], "max_steps": a.max_steps or 10000}))
    if a.what in ("dtype", "all"):
        run_dtype(argparse.Namespace(**{**vars(a), "max_steps": a.max_steps or 10000}))


if __name__ == "__main__":
    main()
