"""Reproduce the paper's multi-particle scenes (§3.2-3.3, Figs. 4-10) with the shipped scene files.

Runs each shipped scene (`jaxvesicle scenes`) and compares what the paper
reports with what jaxvesicle gives, as a printed markdown table, with the
end state's equilibrium check (`scenes.equilibrium_check`: the particles held,
the membrane relaxed in the equilibrium mode; its status and numbers); writes each
run into ``--out/NAME`` (timeseries.csv, summary.json, snapshots) and a
Fig.-8-style plot of chi and the distance against time into
``--out/NAME.png``.

    python benchmarks/scenes.py                      # every scene, level 4, the files' budgets
    python benchmarks/scenes.py --level 3 --max-time 300 --scenes biconcave-sequential

The paper's runs are at level 4 (5,120 triangles) with its own, unstated, time
budgets; ``--max-time`` shortens every stage (time units, dt = 0.01).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from jaxvesicle import scenes as S

# what the paper reports (SPEC §2 scene 3-4), as (quantity, paper value text, function of the summary)
EXPECT = {
    "two-outside": [("distance at chi* = 0.5 vs start 1.84", "shrinks (towards 2 R_p = 0.6 at high chi)",
                     lambda s, ts: s["distance"])],
    "two-inside": [("distance at chi* = 0.5 vs start 0.99", "grows (particles to opposite poles)",
                    lambda s, ts: s["distance"])],
    "two-adjacent": [("distance (contact: 0.6)", "stays adjacent; vesicle oblate then spherical",
                      lambda s, ts: s["distance"])],
    "biconcave-sequential": [("chi of particle 1 (top dimple)", "> 0.8", lambda s, ts: s["chi"][0]),
                             ("chi of particle 2 (below)", "about 0.2", lambda s, ts: s["chi"][1]),
                             ("distance (contact: 0.6)", "0.6 (contact)", lambda s, ts: s["distance"])],
    "biconcave-waist": [("chi of the waist particles", "< 0.1", lambda s, ts: max(s["chi"]))],
    "biconcave-dimples": [("chi of each dimple particle", "about 0.45", lambda s, ts: float(np.mean(s["chi"]))),
                          ("distance (contact: 0.6)", "0.6 (contact)", lambda s, ts: s["distance"])],
    "biconcave-waist-biased": [("largest distance", "about 5.4",
                                lambda s, ts: max(float(r["distance"]) for r in ts)),
                               ("final distance (contact: 0.6)", "0.6 (contact)", lambda s, ts: s["distance"]),
                               ("final E_b / 8 pi kappa_b", "about 2.25", lambda s, ts: s["E_bending_norm"])],
}


def _read_ts(path):
    import csv

    with open(path) as fh:
        return list(csv.DictReader(fh))


def _plot(name, ts, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([float(r["time"]) for r in ts])
    chis = sorted(k for k in ts[0] if k.startswith("chi_"))
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for k in chis:
        vals = np.array([float(r[k]) if r[k] != "" else np.nan for r in ts])
        ax.plot(t, vals, ".", ms=3, label=f"particle {int(k[4:]) + 1}")
    ax.set_xlabel("time")
    ax.set_ylabel(r"$\chi_{eff}$")
    ax.set_ylim(0, 1)
    if "distance" in ts[0]:
        ax2 = ax.twinx()
        d = np.array([float(r["distance"]) if r["distance"] != "" else np.nan for r in ts])
        ax2.plot(t, d, "r-", lw=1, label="distance")
        ax2.axhline(0.6, color="r", ls="--", lw=0.8)
        ax2.set_ylabel("distance", color="r")
    stages = np.array([int(r["stage"]) for r in ts])
    for k in np.unique(stages)[1:]:
        ax.axvline(t[np.argmax(stages == k)], color="0.6", lw=0.8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(name)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=list(EXPECT), help="scene names (default: all)")
    ap.add_argument("--level", type=int, default=4, help="icosphere level (paper: 4)")
    ap.add_argument("--max-time", type=float, help="override every stage's budget (time units)")
    ap.add_argument("--out", default="runs/scenes", help="output folder")
    ap.add_argument("--read-back", action="store_true",
                    help="run nothing: print the table from the summary.json and timeseries.csv already in --out")
    args = ap.parse_args(argv)
    import jax

    print(f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"jax {jax.__version__}, {jax.devices()[0].platform}")
    print(f"# level {args.level}, max_time {args.max_time or 'from the files'}")
    os.makedirs(args.out, exist_ok=True)
    lines = ["| scene | quantity | paper | jaxvesicle | stages | equilibrium check | wall |",
             "|---|---|---|---|---|---|---|"]
    results = {}
    for name in args.scenes:
        sc = S.load_scene(name).with_level(args.level)
        if args.max_time is not None:
            sc = sc.with_max_time(args.max_time)
        out = os.path.join(args.out, name)
        t0 = time.perf_counter()
        if args.read_back:
            with open(os.path.join(out, "summary.json")) as fh:
                summary = json.load(fh)
            wall = float(summary.get("wall_time_s") or 0.0)
        else:
            summary = S.run_scene(sc, out, overwrite=True)  # a benchmark reruns its scenes
            wall = time.perf_counter() - t0
        ts = _read_ts(os.path.join(out, "timeseries.csv"))
        if ts:
            _plot(name, ts, os.path.join(args.out, f"{name}.png"))
        status = ", ".join(s["status"].split(":")[0] for s in summary["stages"])
        results[name] = {"summary": summary, "wall_s": wall}
        eq = summary.get("equilibrium")
        eq_txt = "not run (a stage diverged)" if not eq else (
            f"{eq['status']} in {eq['steps']} steps: chi {'/'.join(f'{c:.3f}' for c in eq['chi'] or [])}, "
            f"E_b/8 pi kb {eq['E_bending_norm']:.3f}"
            + (f", distance {eq['distance']:.3f}" if eq.get("distance") is not None else ""))
        for q, paper, fn in EXPECT.get(name, []):
            try:
                val = fn(summary, ts)
                got = "n/a" if val is None else f"{val:.3f}"
            except (TypeError, ValueError, KeyError):
                got = "n/a"
            lines.append(f"| {name} | {q} | {paper} | {got} | {status} | {eq_txt} | {wall:.0f} s |")
        print(lines[-1], flush=True)
    print("\n".join(lines))
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump({k: {"wall_s": v["wall_s"], **{kk: v["summary"][kk] for kk in
                                                   ("chi", "distance", "E_bending_norm", "E_total_norm",
                                                    "reduced_volume", "converged", "stages", "time")},
                       "equilibrium": v["summary"].get("equilibrium")}
                   for k, v in results.items()}, fh, indent=2)


if __name__ == "__main__":
    main()
