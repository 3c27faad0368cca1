"""Finite-temperature umbrella sampling: speed, and the membrane's F(chi) against the kT = 0 landscape.

Run:  python benchmarks/thermal.py speed [--levels 3 4] [--windows 4] [--blocks 3]
      python benchmarks/thermal.py profile [--level 3] [--targets 0.36:0.52:0.02] [--k-chi 5]
                                           [--kts 1e-3 5e-4] [--seeds 0 1] [--sample-steps 10000]
      python benchmarks/thermal.py extrapolate [--profile benchmarks/data/thermal_profile.csv] [--seed 0]
      python benchmarks/thermal.py compare A.csv B.csv [--kt 5e-4] [--seed 0]
      python benchmarks/thermal.py sphere [--flips metropolis] [--averaging none] [--sample-steps 20000]

``speed``: for each level, W single-particle windows (R_p = 0.3 outside, wrapped start) sampled by
`integrators.Brownian` in one batch of the default batching; the first block (compilation) is
timed apart, then ``--blocks`` blocks of 100 steps with ``block_until_ready``. It prints, per
level, steps and samples (one per 10 steps) per second per window, and writes
docs/data/thermal_speed.csv.

``profile``: the zero-temperature windows (the equilibrium preset, FIRE, to convergence or 10,000
steps), then from their relaxed states the sampling at each kT (and each seed at the last kT),
MBAR's F(chi), and the comparison with E(chi) of the kT = 0 landscape: the RMS of F - E over the
bins (after the best constant shift, weighted by 1/dF^2), in units of 8 pi kappa_b and of dF; for
two seeds the RMS of (F_1 - F_2) / sqrt(dF_1^2 + dF_2^2); the area equipartition
(kappa_a / A0) Var(A) / (kT / 2) of each window; and the wall time to an F(chi) whose largest
dF is below 0.02 x 8 pi kappa_b (MBAR on the first n samples of every window, n growing, plus the
measured sampling rate). Writes benchmarks/data/thermal_profile.csv (one row per bin and run) and
benchmarks/data/thermal_summary.csv (one row per run; docs/data/thermal_validation.csv is its table
in docs/lab-notes.md).

``profile --flips metropolis``: the sampling's remesh is the Metropolis flip sweep
(`engine.metropolis_flip_sweep`, no averaging unless ``--averaging`` asks), and the summary row adds
the flips proposed, kept and accepted, the acceptance rate, the host time per sweep and the final
mesh quality (smallest angle, largest edge ratio, largest degree over the windows).

``profile --tether`` (and ``sphere --tether``): the sampled energy gains the edge tether
(`thermal.Tether`: ``--tether-k`` in units of kT, bounds ``--tether-min``/``--tether-max`` in units
of each window's mean edge length at the start); the summary adds the tether's settings and, over
the final meshes, the shortest and longest edge in units of l_ref and the tether energy in kT.

``extrapolate``: from a profile CSV, F - E at each bin against kT and its straight-line intercept
at kT = 0 with a standard error (`extrapolate`'s docstring).

``sphere``: the level-2 sphere of tests/test_thermal.py (kappa_a = 10, no particle, two windows,
kT = 5e-4, dt = 0.01, a remesh every 5 blocks, 500 + ``--sample-steps`` steps) with the chosen
flips and averaging: per window the area equipartition, the repairs, the Metropolis flips and the
final mesh quality (benchmarks/data/thermal_sphere.csv, rows appended).

``compare``: two profile CSVs' F(chi) at one kT and seed: B interpolated onto A's bins over the
shared chi range, the weighted mean difference removed, z = difference / sqrt(dF_A^2 + dF_B^2);
prints the RMS and largest |z| and the number of bins.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "docs", "data")   # tables the docs render (docs/gen_tables.py)
RAW = os.path.join(HERE, "data")                    # the full outputs


def _write(path, rows, comments=()):
    with open(path, "w", newline="") as fh:
        for c in comments:
            fh.write(f"# {c}\n")
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {os.path.relpath(path)}")


def speed(a):
    import jax

    from jaxvesicle import engine, thermal as T, umbrella as U
    from jaxvesicle import integrators as I

    rows = []
    targets = list(np.linspace(0.3, 0.6, a.windows))
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, cores {U.cpu_core_count()}, "
          f"W = {a.windows}, 100 steps per block, a sample every 10 steps")
    print("| level | vertices | compile_s | block_s | steps/s per window | samples/s per window |")
    print("|---:|---:|---:|---:|---:|---:|")
    for level in a.levels:
        b = U.single_particle_windows(targets, level=level, adhesion_rule="quad4", force_mode="autodiff")
        terms = T.thermal_terms(b.terms)
        integ = I.Brownian(record_every=10, records_per_block=10)
        params = dataclasses.replace(b.params, kT=b.params.dt * 0 + T.DEFAULT_KT, dt=b.params.dt * 0 + T.DEFAULT_DT)
        batching = engine.default_batching()
        block = engine.batched_block(integ, 100, terms, batching=batching, skip_inactive=batching == "map")
        carry = integ.init_batch(b.state, params)
        faces = jax.numpy.asarray(b.faces)
        extra = (jax.numpy.ones(len(targets), bool),) if batching == "map" else ()
        t0 = time.perf_counter()
        carry, st = block(carry, faces, params, *extra)
        jax.block_until_ready(carry)
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(a.blocks):
            t0 = time.perf_counter()
            carry, st = block(carry, faces, params, *extra)
            jax.block_until_ready(carry)
            times.append(time.perf_counter() - t0)
        blk = float(np.median(times))
        steps = 100 / blk   # every window of the batch advances 100 steps per block
        V = b.state.x.shape[1]
        rows.append({"level": level, "vertices": V, "windows": len(targets), "batching": batching,
                     "compile_s": round(compile_s, 2), "block_s": round(blk, 3),
                     "steps_per_s_per_window": round(steps, 1),
                     "samples_per_s_per_window": round(steps / 10, 2),
                     "window_steps_per_s": round(steps * len(targets), 1)})
        r = rows[-1]
        print(f"| {level} | {V} | {r['compile_s']} | {r['block_s']} | {r['steps_per_s_per_window']} | "
              f"{r['samples_per_s_per_window']} |")
    _write(os.path.join(DATA, "thermal_speed.csv"), rows,
           comments=[f"command: python benchmarks/thermal.py speed --levels {' '.join(map(str, a.levels))} "
                     f"--windows {a.windows} --blocks {a.blocks}",
                     f"note: jax {jax.__version__}, {jax.default_backend()}, {U.cpu_core_count()} cores, float64, "
                     "kT = 5e-4, dt = 0.002; median block of the batch, compilation apart (first block)"])


def _compare(fe, chi0, e0, norm):
    """RMS of F - E (E interpolated at the bins inside the landscape's range), after the weighted
    best shift: in units of 8 pi kappa_b and of dF."""
    inside = (fe.chi >= chi0.min()) & (fe.chi <= chi0.max()) & (fe.dF > 0)
    e = np.interp(fe.chi[inside], chi0, e0)
    d = fe.F[inside] - e
    w = 1.0 / fe.dF[inside] ** 2
    d = d - np.sum(w * d) / np.sum(w)
    return float(np.sqrt(np.mean(d ** 2)) / norm), float(np.sqrt(np.mean((d / fe.dF[inside]) ** 2))), int(inside.sum())


def _mesh_columns(res, a):
    """The remesh's numbers of a sampling run: its mode, the Metropolis flips and the final mesh."""
    from jaxvesicle import remesh as R

    fc = np.asarray(res.loop.flip_counts).sum(axis=0)
    n_edges = 3 * res.loop.faces.shape[1] // 2
    sweeps = fc[0] / (a.flip_sweeps * n_edges)
    q = [R.mesh_quality(np.asarray(res.loop.state.x[w]), res.loop.faces[w]) for w in range(res.loop.faces.shape[0])]
    return {"flips": a.flips, "averaging": a.averaging or "default",
            "sampled_to_end": sum(str(s) == "step budget" for s in res.status), "flips_proposed": int(fc[0]),
            "flips_kept": int(fc[1]), "flips_accepted": int(fc[2]),
            "acceptance": round(float(fc[2] / fc[1]), 3) if fc[1] else "",
            "host_ms_per_sweep": round(float(1e3 * res.loop.flip_s / sweeps), 1) if sweeps else "",
            "remesh_s": round(res.loop.timings.get("remesh_s", float("nan")), 1),
            "final_min_angle_deg": round(min(x["min_angle_deg"] for x in q), 2),
            "final_max_edge_ratio": round(max(x["max_edge_ratio"] for x in q), 1),
            "final_max_degree": max(x["max_degree"] for x in q)}


def _tether(a):
    """The `thermal.Tether` of the command line, or None."""
    from jaxvesicle import thermal as T

    if not a.tether:
        return None
    return {"k_kT": a.tether_k, "tether": T.Tether(l_min=a.tether_min, l_max=a.tether_max)}


def _tether_columns(res, tether, kT, start):
    """The tether's settings and its state at the end: the extreme edges in units of l_ref (each
    window's mean edge in the batch ``start``, as `thermal.sample_windows` has it), the tether
    energy in kT (mean over the windows)."""
    import jax.numpy as jnp

    from jaxvesicle import energies as E, remesh as R
    from jaxvesicle.geometry import mean_edge_length

    if tether is None:
        return {}
    t = tether["tether"]
    W = res.loop.faces.shape[0]
    lo, hi, et = [], [], []
    for w in range(W):
        x, f = np.asarray(res.loop.state.x[w]), res.loop.faces[w]
        q = R.mesh_quality(x, f)
        lr = float(mean_edge_length(jnp.asarray(start.state.x[w]), jnp.asarray(start.faces[w])))
        lo.append(q["min_edge"] / lr)
        hi.append(q["max_edge"] / lr)
        et.append(float(E.tether(jnp.asarray(x), jnp.asarray(f), tether["k_kT"] * kT, t.l_min * lr, t.l_max * lr, lr)) / kT)
    return {"tether": f"k_t {tether['k_kT']:g} kT, [{t.l_min:g}, {t.l_max:g}] l_ref",
            "final_min_edge_over_lref": round(min(lo), 3), "final_max_edge_over_lref": round(max(hi), 3),
            "final_tether_energy_kT": round(float(np.mean(et)), 3)}


def sphere(a):
    import jax
    import jax.numpy as jnp

    from jaxvesicle import dynamics as D, mesh as M, remesh as R, thermal as T, umbrella as U
    from jaxvesicle.geometry import total_area

    m, W = M.icosphere(2), 2
    A0 = float(total_area(m.vertices, m.faces))
    p = D.make_params(kappa_a=10.0, A0=A0)
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (W,) + x.shape), p)
    st = D.State(x=jnp.asarray(np.stack([np.asarray(m.vertices)] * W)), centers=jnp.zeros((W, 0, 3)),
                 step=jnp.zeros(W, jnp.int64), time=jnp.zeros(W))
    batch = U.WindowBatch(state=st, faces=np.stack([np.asarray(m.faces, np.int32)] * W), params=params,
                          terms=D.Terms(force_mode="autodiff"), targets=np.zeros((W, 0)))
    flips = "metropolis" if a.flips == "metropolis" else True
    averaging = "default" if a.averaging is None else (None if a.averaging == "none" else a.averaging)
    t0 = time.perf_counter()
    tether = _tether(a)
    r = T.sample_windows(batch, kT=5e-4, dt=0.01, record_every=20, block_steps=100, remesh_every=5,
                         equilibrate_steps=500, sample_steps=a.sample_steps, seed=a.seed, flips=flips,
                         averaging=averaging,
                         tether=None if tether is None else dataclasses.replace(tether["tether"], k_t=tether["k_kT"] * 5e-4))
    wall = time.perf_counter() - t0
    rows = []
    for w in range(W):
        eq = T.equipartition(r.column("area", w), stiffness=10.0, reference=A0, kT=5e-4)
        q = R.mesh_quality(np.asarray(r.loop.state.x[w]), r.loop.faces[w])
        fc = r.loop.flip_counts[w]
        rows.append({"flips": a.flips, "averaging": a.averaging or "default", "sample_steps": a.sample_steps,
                     "seed": a.seed, "window": w, "status": str(r.status[w]), "repairs": int(r.loop.repairs[w]),
                     "area_equipartition": round(eq["ratio"], 3), "area_equipartition_err": round(eq["error"], 3),
                     "flips_proposed": int(fc[0]), "flips_kept": int(fc[1]), "flips_accepted": int(fc[2]),
                     "final_min_angle_deg": round(q["min_angle_deg"], 2), "final_max_edge_ratio": round(q["max_edge_ratio"], 1),
                     "final_max_degree": q["max_degree"], "wall_s": round(wall, 1)})
        if tether is not None:
            rows[-1]["tether"] = _tether_columns(r, tether, 5e-4, batch)["tether"]
        print(rows[-1], flush=True)
    path = os.path.join(RAW, "thermal_sphere.csv")
    old = list(csv.DictReader(open(path))) if os.path.exists(path) else []
    keys = list(dict.fromkeys(k for r in old + rows for k in r))
    _write(path, [{k: r.get(k, "") for k in keys} for r in old + rows])


def compare(a):
    """RMS z of F_B - F_A (module docstring: ``compare``)."""
    def load(path):
        rows = [r for r in csv.DictReader(open(path)) if float(r["kT"]) == a.kt and r["seed"] == str(a.seed)]
        if not rows:
            raise SystemExit(f"{path}: no rows at kT = {a.kt:g}, seed {a.seed}")
        rows.sort(key=lambda r: float(r["chi"]))
        return (np.array([float(r[k]) for r in rows]) for k in ("chi", "F_norm", "dF_norm"))

    ca, fa, da = load(a.a)
    cb, fb, db = load(a.b)
    lo, hi = max(ca.min(), cb.min()), min(ca.max(), cb.max())
    sel = (ca >= lo) & (ca <= hi)
    d = fa[sel] - np.interp(ca[sel], cb, fb)
    sd = np.sqrt(da[sel] ** 2 + np.interp(ca[sel], cb, db) ** 2)
    ok = sd > 0
    w = 1 / sd[ok] ** 2
    d = d[ok] - np.sum(w * d[ok]) / np.sum(w)
    z = d / sd[ok]
    print(f"{a.b} against {a.a} at kT = {a.kt:g}, seed {a.seed}: RMS z {np.sqrt(np.mean(z ** 2)):.2f}, "
          f"max |z| {np.max(np.abs(z)):.2f} on {z.size} bins")


def profile(a):
    import jax.numpy as jnp

    from jaxvesicle import energies as E
    from jaxvesicle import thermal as T, umbrella as U
    from jaxvesicle.config import parse_targets
    from jaxvesicle.dynamics import State

    targets = parse_targets(a.targets)
    pre = U.PRESETS["equilibrium"]
    b = U.single_particle_windows(targets, level=a.level, k_chi=a.k_chi, adhesion_rule=pre.adhesion_rule,
                                  force_mode=pre.force_mode, normal_forces=pre.normal_forces)
    t0 = time.perf_counter()
    if a.zero_t_cache and os.path.exists(a.zero_t_cache):
        import pickle

        with open(a.zero_t_cache, "rb") as fh:
            rows = pickle.load(fh)
    else:
        rows = U.run_windows(b, route=pre.route, test=pre.test, f_tol=pre.f_tol, max_steps=a.zero_t_steps,
                             remesh_every=pre.remesh_blocks(b.faces.shape[1]))
        if a.zero_t_cache:
            import pickle

            with open(a.zero_t_cache, "wb") as fh:
                pickle.dump(rows, fh)
    zt = time.perf_counter() - t0
    norm = float(E.energy_norm(0.01))
    chi0 = np.array([r["chi"] for r in rows])
    e0 = np.array([r["E_total"] for r in rows])
    order = np.argsort(chi0)
    chi0, e0 = chi0[order], e0[order]
    print(f"kT = 0: {sum(r['converged'] for r in rows)}/{len(rows)} converged in {zt:.0f} s; "
          + " ".join(f"{c:.3f}:{e / norm:.4f}" for c, e in zip(chi0, e0)))
    W = len(targets)
    start = dataclasses.replace(b, state=State(
        x=jnp.asarray(np.stack([r["x"] for r in rows])), centers=jnp.asarray(np.stack([r["centers"] for r in rows])),
        step=jnp.zeros((W,), b.state.step.dtype), time=jnp.zeros((W,))),
        faces=np.stack([r["faces"] for r in rows]))
    runs = [(kT, a.seeds[0]) for kT in a.kts] + [(a.kts[-1], s) for s in a.seeds[1:]]
    prof, summ, fes = [], [], {}
    A0 = float(np.asarray(b.params.A0)[0])
    ka = float(np.asarray(b.params.kappa_a)[0])
    for kT, seed in runs:
        t0 = time.perf_counter()
        flips = "metropolis" if a.flips == "metropolis" else True
        averaging = "default" if a.averaging is None else (None if a.averaging == "none" else a.averaging)
        tether = _tether(a)
        res = T.sample_windows(start, kT=kT, seed=seed, equilibrate_steps=a.equilibrate_steps,
                               sample_steps=a.sample_steps, record_every=10,
                               remesh_every=a.remesh_every, flips=flips, averaging=averaging,
                               flip_sweeps=a.flip_sweeps,
                               tether=None if tether is None else dataclasses.replace(tether["tether"],
                                                                                      k_t=tether["k_kT"] * kT))
        wall = time.perf_counter() - t0
        chis = [res.column("chi_0", w) for w in range(W)]
        ok = [w for w in range(W) if len(chis[w]) > 10]
        if len(ok) < 2:
            print(f"kT = {kT}, seed {seed}: {len(ok)} windows sampled ({[str(s) for s in res.status]}); skipped")
            summ.append({"kT": kT, "seed": seed, "status": ";".join(sorted({str(s) for s in res.status}))})
            continue
        t1 = time.perf_counter()
        fe = T.free_energy_profile([chis[w] for w in ok], np.asarray(targets)[ok], k_chi=a.k_chi, kT=kT)
        mbar_s = time.perf_counter() - t1
        fes[(kT, seed)] = fe
        ov, warn = T.check_overlap([chis[w] for w in ok], np.asarray(targets)[ok], k_chi=a.k_chi, kT=kT)
        rms_norm, rms_z, nb = _compare(fe, chi0, e0, norm)
        eq = [T.equipartition(res.column("area", w), stiffness=ka, reference=A0, kT=kT) for w in ok]
        stats = [T.window_statistics(c, interval=10 * T.DEFAULT_DT) for c in chis]
        # wall time to max dF < 0.02 x 8 pi kappa_b: MBAR on the first n samples of each window
        n_all = min(len(chis[w]) for w in ok)
        t_goal = float("nan")
        rate = (a.equilibrate_steps + a.sample_steps) / max(wall - res.compile_s, 1e-9)   # steps/s, all windows
        for frac in (0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0):
            n = max(int(frac * n_all), 20)
            try:
                f2 = T.free_energy_profile([chis[w][:n] for w in ok], np.asarray(targets)[ok], k_chi=a.k_chi, kT=kT)
            except Exception:   # noqa: BLE001 - too few samples for MBAR: not yet
                continue
            if np.nanmax(f2.dF) / norm < 0.02:
                t_goal = res.compile_s + (a.equilibrate_steps + 10 * n) / rate + mbar_s
                break
        srow = {"kT": kT, "seed": seed, "level": a.level, "windows": W, "k_chi": a.k_chi,
                "sample_steps": a.sample_steps, "status": ";".join(sorted({str(s) for s in res.status})),
                "repairs": int(np.sum(res.loop.repairs)), "wall_s": round(wall, 1), "compile_s": round(res.compile_s, 1), "mbar_s": round(mbar_s, 1),
                "steps_per_s_per_window": round(rate, 1), "bins": len(fe.chi),
                "max_dF_norm": round(float(np.nanmax(fe.dF) / norm), 5),
                "rms_F_minus_E_norm": round(rms_norm, 5), "rms_F_minus_E_over_dF": round(rms_z, 2), "bins_compared": nb,
                "min_overlap": round(float(ov.min()), 3) if ov.size else float("nan"), "overlap_warnings": len(warn),
                "mean_g": round(float(np.mean([s["g"] for s in stats])), 1),
                "min_ess": round(float(min(s["ess"] for s in stats)), 1),
                "area_equipartition": round(float(np.mean([e["ratio"] for e in eq])), 3),
                "area_equipartition_err": round(float(np.sqrt(np.sum([e["error"] ** 2 for e in eq])) / len(eq)), 3),
                "wall_s_to_dF_0.02": round(t_goal, 1)}
        srow.update(_mesh_columns(res, a))
        srow.update(_tether_columns(res, tether, kT, start))
        summ.append(srow)
        print(srow, flush=True)
        for c, f, d in zip(fe.chi, fe.F, fe.dF):
            prof.append({"kT": kT, "seed": seed, "chi": float(c), "F_norm": float(f / norm), "dF_norm": float(d / norm),
                         "E0_norm": float(np.interp(c, chi0, e0) / norm) if chi0.min() <= c <= chi0.max() else ""})
    if len(a.seeds) > 1:
        f1, f2 = fes[(a.kts[-1], a.seeds[0])], fes[(a.kts[-1], a.seeds[1])]
        common = np.intersect1d(np.round(f1.chi, 9), np.round(f2.chi, 9))
        print("seeds: the bins differ (each run bins its own range); comparing on the shared interpolation")
        lo, hi = max(f1.chi.min(), f2.chi.min()), min(f1.chi.max(), f2.chi.max())
        x = f1.chi[(f1.chi >= lo) & (f1.chi <= hi)]
        F2, d2 = np.interp(x, f2.chi, f2.F), np.interp(x, f2.chi, f2.dF)
        sel = (f1.chi >= lo) & (f1.chi <= hi)
        d = f1.F[sel] - F2
        s = np.sqrt(f1.dF[sel] ** 2 + d2 ** 2)
        w = 1 / np.maximum(s, 1e-12) ** 2
        d = d - np.sum(w * d) / np.sum(w)
        z = d[s > 0] / s[s > 0]
        print(f"two seeds at kT = {a.kts[-1]}: {len(z)} bins, RMS z = {np.sqrt(np.mean(z ** 2)):.2f}, "
              f"max |z| = {np.max(np.abs(z)):.2f} ({len(common)} identical bin centres)")
        summ.append({"kT": a.kts[-1], "seed": f"{a.seeds[0]} vs {a.seeds[1]}",
                     "rms_F_minus_E_over_dF": round(float(np.sqrt(np.mean(z ** 2))), 2), "bins_compared": len(z),
                     "status": f"two seeds: RMS z of F1 - F2, max |z| = {np.max(np.abs(z)):.2f}"})
    tag = f"_{a.tag}" if a.tag else ""
    _write(os.path.join(RAW, f"thermal_profile{tag}.csv"), prof)
    keys = list(dict.fromkeys(k for r in summ for k in r))
    _write(os.path.join(RAW, f"thermal_summary{tag}.csv"), [{k: r.get(k, "") for k in keys} for r in summ])


def extrapolate(a):
    """F - E at each chi extrapolated to kT = 0 from the profile CSV's runs (one seed).

    At small kT, F(chi; kT) = E(chi) + c(kT) + kT s(chi) + O(kT^2): s is the entropy of the other
    coordinates at fixed chi, c a constant. Each run's F - E is interpolated onto the bins of the
    run with the fewest bins inside the shared chi range, its weighted mean removed (c), and per
    bin a weighted straight line in kT is fitted; its intercept a(chi) is what is left of F - E at
    kT = 0. If F tends to E, a is zero within its standard error sigma_a: the RMS of a / sigma_a
    is about 1."""
    rows = [r for r in csv.DictReader(open(a.profile)) if r["seed"] == str(a.seed) and r["E0_norm"] not in ("", None)]
    kts = sorted({float(r["kT"]) for r in rows} if not a.kts else {float(k) for k in a.kts})
    rows = [r for r in rows if float(r["kT"]) in kts]
    if len(kts) < 2:
        raise SystemExit(f"{a.profile}: fewer than two temperatures for seed {a.seed}")
    runs = {}
    for kT in kts:
        rr = sorted((r for r in rows if float(r["kT"]) == kT), key=lambda r: float(r["chi"]))
        runs[kT] = {k: np.array([float(r[k]) for r in rr]) for k in ("chi", "F_norm", "dF_norm", "E0_norm")}
    lo = max(r["chi"].min() for r in runs.values())
    hi = min(r["chi"].max() for r in runs.values())
    base = min(runs.values(), key=lambda r: int(((r["chi"] >= lo) & (r["chi"] <= hi)).sum()))
    x = base["chi"][(base["chi"] >= lo) & (base["chi"] <= hi)]
    e = np.interp(x, base["chi"], base["E0_norm"])
    D, S = [], []
    for kT in kts:
        r = runs[kT]
        d = np.interp(x, r["chi"], r["F_norm"]) - e
        s = np.maximum(np.interp(x, r["chi"], r["dF_norm"]), 1e-12)
        w = 1 / s ** 2
        D.append(d - np.sum(w * d) / np.sum(w))
        S.append(s)
    D, S, K = np.array(D), np.array(S), np.array(kts)
    out = []
    print(f"{a.profile}, seed {a.seed}: kT = {', '.join(f'{k:g}' for k in kts)}; {len(x)} bins in chi {lo:.3f} ... {hi:.3f}")
    print("| chi | " + " | ".join(f"F - E at kT = {k:g}" for k in kts) + " | intercept a | sigma_a | a / sigma_a |")
    print("|---:|" + "---:|" * (len(kts) + 3))
    for j, c in enumerate(x):
        w = 1 / S[:, j] ** 2
        A = np.stack([np.ones_like(K), K], axis=1)
        cov = np.linalg.inv(A.T @ (A * w[:, None]))
        coef = cov @ (A.T @ (w * D[:, j]))
        sa = float(np.sqrt(cov[0, 0]))
        out.append({"chi": round(float(c), 5), **{f"F_minus_E_kT_{k:g}": round(float(D[i, j]), 5) for i, k in enumerate(kts)},
                    "intercept": round(float(coef[0]), 5), "sigma_intercept": round(sa, 5),
                    "slope_per_kT": round(float(coef[1]), 2), "z": round(float(coef[0] / sa), 2)})
        print(f"| {c:.4f} | " + " | ".join(f"{D[i, j]:+.4f}" for i in range(len(kts)))
              + f" | {coef[0]:+.4f} | {sa:.4f} | {coef[0] / sa:+.2f} |")
    z = np.array([r["z"] for r in out])
    rms_kt = [float(np.sqrt(np.mean(D[i] ** 2))) for i in range(len(kts))]
    print("RMS of F - E (8 pi kappa_b): " + ", ".join(f"{r:.4f} at kT = {k:g}" for r, k in zip(rms_kt, kts))
          + f"; intercepts: RMS {np.sqrt(np.mean([r['intercept'] ** 2 for r in out])):.4f}, RMS z {np.sqrt(np.mean(z ** 2)):.2f}, "
          f"max |z| {np.max(np.abs(z)):.2f}")
    if a.csv:
        kt_arg = f" --kts {' '.join(f'{k:g}' for k in kts)}" if a.kts else ""
        _write(a.csv, out, comments=[f"command: python benchmarks/thermal.py extrapolate --profile {a.profile} --seed {a.seed}{kt_arg}",
                                     "note: F - E per bin (8 pi kappa_b, each run's weighted mean removed) and its weighted "
                                     "straight-line fit in kT: the intercept at kT = 0, its standard error, intercept / error"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    s.add_argument("--windows", type=int, default=4)
    s.add_argument("--blocks", type=int, default=3)
    p = sub.add_parser("profile")
    p.add_argument("--level", type=int, default=3)
    p.add_argument("--targets", default="0.36:0.52:0.02")
    p.add_argument("--k-chi", type=float, default=5.0)
    p.add_argument("--kts", type=float, nargs="+", default=[1e-3, 5e-4])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--equilibrate-steps", type=int, default=2000)
    p.add_argument("--sample-steps", type=int, default=10000)
    p.add_argument("--zero-t-steps", type=int, default=20000)
    p.add_argument("--zero-t-cache", default=None, help="pickle of the kT = 0 windows (reused when it exists)")
    p.add_argument("--remesh-every", type=int, default=None, help="blocks of 100 steps between host remeshes "
                   "(default: thermal.remesh_blocks of the mesh, 5 at level 3, 2 at level 4)")
    p.add_argument("--tag", default="", help="written to thermal_profile_TAG.csv and thermal_summary_TAG.csv "
                   "(default: thermal_profile.csv, thermal_summary.csv)")
    p.add_argument("--flips", choices=["delaunay", "metropolis"], default="delaunay",
                   help="the sampling's flips: the Delaunay flips with the tangential averaging (default) or the "
                        "Metropolis flip sweep (engine.metropolis_flip_sweep; no averaging unless --averaging)")
    p.add_argument("--averaging", choices=["tangential", "paper", "none"], default=None,
                   help="the sampling's vertex averaging (default: tangential with Delaunay flips, none with metropolis)")
    p.add_argument("--flip-sweeps", type=float, default=1.0, help="Metropolis proposals per remesh per edge")
    sp = sub.add_parser("sphere")
    sp.add_argument("--flips", choices=["delaunay", "metropolis"], default="delaunay")
    sp.add_argument("--averaging", choices=["tangential", "paper", "none"], default=None)
    sp.add_argument("--sample-steps", type=int, default=20000)
    sp.add_argument("--seed", type=int, default=0)
    for q in (p, sp):
        q.add_argument("--tether", action="store_true", help="add the edge tether (thermal.Tether) to the sampled energy")
        q.add_argument("--tether-k", type=float, default=100.0, help="its stiffness k_t in units of kT (default 100)")
        q.add_argument("--tether-min", type=float, default=0.7, help="its lower bound in units of l_ref (default 0.7)")
        q.add_argument("--tether-max", type=float, default=1.3, help="its upper bound in units of l_ref (default 1.3)")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("--kt", type=float, default=5e-4)
    c.add_argument("--seed", type=int, default=0)
    x = sub.add_parser("extrapolate")
    x.add_argument("--profile", default=os.path.join(RAW, "thermal_profile.csv"))
    x.add_argument("--seed", type=int, default=0)
    x.add_argument("--kts", type=float, nargs="+", default=None, help="the temperatures to use (default: all)")
    x.add_argument("--csv", default=None)
    a = ap.parse_args(argv)
    if a.cmd == "extrapolate":
        return extrapolate(a)
    if a.cmd == "compare":
        return compare(a)
    import jax

    jax.config.update("jax_enable_x64", True)
    {"speed": speed, "profile": profile, "sphere": sphere}[a.cmd](a)


if __name__ == "__main__":
    main()
