"""Single-particle energy landscapes for several radii, sides and mesh levels (Fig. 3, Fig. S8).

Run from the repository root:

    python benchmarks/landscapes.py --devices cores                   # R_p 0.2 0.3 0.4, both sides, level 4
    python benchmarks/landscapes.py --devices cores --levels 5        # the finer mesh of Fig. S8
    python benchmarks/landscapes.py --start touching                  # the windows that start touching
    python benchmarks/landscapes.py --plot-only runs/landscapes_wrapped/landscapes.csv

Each (radius, side, level) is one `jaxvesicle landscape` job (`landscape.run_landscape`,
the job's defaults: FIRE, chi* = 0.1 .. 0.9, 10,000 steps per window (40,000 at level 5), each window
starting wrapped to its chi*; with ``--start touching`` the inside windows use a target
ramp of 0.05 per block and 20,000 steps, see ``--inside-ramp``) written to
``OUT/R{radius}_{side}_L{level}/`` (OUT: ``runs/landscapes_wrapped`` or
``runs/landscapes``); a run that finished earlier is read back, not redone,
so the script can be stopped and restarted. It writes ``OUT/landscapes.csv`` (one row
per window with ``radius, side, level, start`` and the landscape columns), ``OUT/landscapes.md``
(the tables) and the plot ``--plot`` (default ``docs/landscapes.png``, or
``docs/landscapes_touching.png`` with ``--start touching``): normalised total
and bending energy against the reached chi, one row per level, filled markers outside
(C_r > 0), open markers inside (C_r < 0); windows on the step budget drawn faint, diverged
windows (their last good state) as crosses.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import time

import numpy as np

COLORS = {0.2: "tab:blue", 0.3: "tab:orange", 0.4: "tab:green"}
FIELDS = ["radius", "side", "level", "start"]


def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(r, k):
    v = r[k]
    return v if k in ("status", "side") else (v in ("True", "1", True) if k == "converged" else float(v))


def run_all(a):
    from jaxvesicle import landscape as L
    from jaxvesicle import umbrella

    devices = umbrella.cpu_core_devices() if a.devices == "cores" else None
    rows = []
    for level in a.levels:
        for radius in a.radii:
            for side in a.sides:
                out = os.path.join(a.out, f"R{radius}_{side}_L{level}")
                csv_path = os.path.join(out, "landscape.csv")
                t0 = time.perf_counter()
                if os.path.exists(csv_path) and not a.redo:
                    got = _read_csv(csv_path)
                    how = "read back"
                else:
                    slow = side == "inside" and a.start == "touching"
                    L.run_landscape(out, L.LandscapeConfig(radius=radius, side=side, level=level, start=a.start,
                                                           max_steps=a.inside_max_steps if slow else a.max_steps,
                                                           ramp=a.inside_ramp if slow else None, preset=a.preset,
                                                           route=a.route, adhesion=a.adhesion,
                                                           grading=a.grading), devices=devices,
                                    overwrite=True)  # recomputed on purpose (--redo, or no CSV yet)
                    got = _read_csv(csv_path)
                    how = f"{time.perf_counter() - t0:.0f} s"
                print(f"R_p = {radius} {side} level {level}: {how}", flush=True)
                for r in got:
                    rows.append({"radius": radius, "side": side, "level": level, "start": a.start, **r})
    return rows


def write_tables(rows, out):
    cols = FIELDS + [k for k in rows[0] if k not in FIELDS]
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "landscapes.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    lines = []
    for key in sorted({(r["level"], r["radius"], r["side"]) for r in rows}):
        lines.append(f"\n**R_p = {key[1]} {key[2]}, level {key[0]}**\n")
        lines.append("| chi* | chi | E_total/8 pi kb | E_b/8 pi kb | area strain | status |")
        lines.append("|---:|---:|---:|---:|---:|---|")
        for r in rows:
            if (r["level"], r["radius"], r["side"]) == key:
                lines.append(f"| {float(r['chi_target']):.2f} | {float(r['chi']):.3f} | "
                             f"{float(r['E_total_norm']):.3f} | {float(r['E_bending_norm']):.3f} | "
                             f"{float(r.get('area_strain', 'nan')):+.3f} | {r['status']} |")
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "landscapes.md"), "w") as fh:
        fh.write(text)
    return text


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = sorted({int(float(r["level"])) for r in rows})
    fig, axes = plt.subplots(len(levels), 2, figsize=(10, 4.2 * len(levels)), squeeze=False)
    axes = axes.T  # axes[i, j]: quantity i, level j
    for j, level in enumerate(levels):
        for radius in sorted({float(r["radius"]) for r in rows}):
            for side in ("outside", "inside"):
                sel = [r for r in rows if int(float(r["level"])) == level and float(r["radius"]) == radius
                       and r["side"] == side]
                if not sel:
                    continue
                # windows still ramping together end on the same state: draw it once
                seen, uniq = set(), []
                for r in sorted(sel, key=lambda r: float(r["chi"])):
                    key = (round(float(r["chi"]), 9), round(float(r["E_total_norm"]), 9))
                    if key not in seen:
                        seen.add(key)
                        uniq.append(r)
                sel = uniq
                chi = np.array([float(r["chi"]) for r in sel])
                ok = np.array([r["converged"] in ("True", "1") for r in sel])
                div = np.array([r["status"].startswith("diverged") for r in sel])
                color = COLORS.get(radius, "k")
                cr = radius if side == "outside" else -radius
                for i, key in enumerate(("E_total_norm", "E_bending_norm")):
                    ax = axes[i, j]
                    e = np.array([float(r[key]) for r in sel])
                    ax.plot(chi, e, "-" if side == "outside" else "--", color=color, lw=1, alpha=0.7)
                    mfc = color if side == "outside" else "white"
                    ax.plot(chi[ok], e[ok], "o", color=color, mfc=mfc, label=f"C_r = {cr:+.1f}")
                    budget = ~ok & ~div
                    ax.plot(chi[budget], e[budget], "o", color=color, mfc=mfc, alpha=0.3)
                    ax.plot(chi[div], e[div], "x", color=color, alpha=0.5)
        axes[0, j].set_title(f"level {level}")
        axes[1, j].set_title(f"level {level}")
        axes[1, j].axhline(1.0, ls=":", color="0.5")
        axes[1, j].axhline(2.0, ls=":", color="0.5")
        for i, lab in enumerate((r"$E_{total}/8\pi\kappa_b$", r"$E_b/8\pi\kappa_b$")):
            axes[i, j].set_xlabel(r"$\chi_{eff}$")
            axes[i, j].set_ylabel(lab)
            axes[i, j].set_xlim(0, 1)
    for i in range(2):  # the same energy axis for every level
        lo = min(ax.get_ylim()[0] for ax in axes[i])
        hi = max(ax.get_ylim()[1] for ax in axes[i])
        for ax in axes[i]:
            ax.set_ylim(lo, hi)
    axes[0, 0].legend(fontsize=7, ncol=2)
    starts = sorted({r.get("start", "touching") for r in rows})
    fig.suptitle(f"single-particle landscapes ({', '.join(starts)} start): o converged, faint o step budget, "
                 f"x diverged (last good state)", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--radii", type=float, nargs="+", default=[0.2, 0.3, 0.4])
    ap.add_argument("--sides", nargs="+", choices=["outside", "inside"], default=["outside", "inside"])
    ap.add_argument("--levels", type=int, nargs="+", default=[4])
    ap.add_argument("--preset", choices=["equilibrium", "paper"], default="equilibrium",
                    help="how the windows run (umbrella.PRESETS; default equilibrium)")
    ap.add_argument("--route", choices=["fire", "euler"], help="override the preset's route")
    ap.add_argument("--adhesion", help="override the preset's adhesion rule (vertex, quad4, ...)")
    ap.add_argument("--grading", type=float, default=None,
                    help="the mesh's grading gain (jaxvesicle landscape --grading; default the preset's: "
                         "graded for one particle; 0: the even mesh) [dimensionless]")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="step budget per window (default: the job's, 10,000; 40,000 at level 5)")
    ap.add_argument("--start", choices=["wrapped", "touching"], default="wrapped",
                    help="window start (default wrapped: each window starts wrapped to its chi*)")
    ap.add_argument("--inside-max-steps", type=int, default=20000,
                    help="step budget of the inside windows that start touching (they wrap slowly with the "
                         "smaller ramp)")
    ap.add_argument("--inside-ramp", type=float, default=0.05,
                    help="target ramp of the inside windows that start touching (0.1 makes spikes at the "
                         "contact line)")
    ap.add_argument("--devices", choices=["one", "cores"], default="one",
                    help="cores: one XLA CPU device per core, the windows split over them (about 2x faster on "
                         "2 cores)")
    ap.add_argument("--out", help="output folder (default runs/landscapes_wrapped, or runs/landscapes with "
                                  "--start touching)")
    ap.add_argument("--plot", help="plot path (default docs/landscapes.png, or docs/landscapes_touching.png "
                                   "with --start touching)")
    ap.add_argument("--redo", action="store_true", help="rerun jobs whose landscape.csv exists")
    ap.add_argument("--plot-only", metavar="CSV", help="only redraw the plot and tables from a landscapes.csv")
    a = ap.parse_args(argv)
    touching = a.start == "touching"
    a.out = a.out or ("runs/landscapes" if touching else "runs/landscapes_wrapped")
    a.plot = a.plot or ("docs/landscapes_touching.png" if touching else "docs/landscapes.png")
    if a.plot_only:
        rows = _read_csv(a.plot_only)
    else:
        import jax

        print(f"jax {jax.__version__}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"load {os.getloadavg()[0]:.1f}", flush=True)
        rows = run_all(a)
    print(write_tables(rows, a.out if not a.plot_only else os.path.dirname(a.plot_only) or "."))
    plot(rows, a.plot)
    print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
