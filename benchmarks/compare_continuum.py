"""The triangulated landscapes against the axisymmetric continuum reference, at matched chi.

For every window of the landscapes in ``--runs`` (the ``R{radius}_{side}_L{level}/landscape.csv``
folders of `benchmarks/landscapes.py`) the continuum (`benchmarks/continuum.py`, its own
independent model code) is solved at the chi the window reached (so the comparison is at matched
chi, not at matched target), and the table gives both E_total/8 pi kb, their relative
difference, and, for two levels of the same case, the level-to-level difference at matched chi
(the finer level interpolated linearly in chi between its windows, plus the continuum's curvature
correction). Prints markdown tables and writes a CSV.

    python benchmarks/compare_continuum.py --runs runs/landscapes_eq --out runs/compare_continuum.csv
    python benchmarks/compare_continuum.py --runs runs/levels --plot docs/landscapes_levels.png

``--plot``: one panel per (radius, side), E_total/8 pi kb against chi: the continuum through the
windows' chi (line), each level's windows (markers; hollow where a window did not converge).
"""

from __future__ import annotations

import argparse
import csv
import glob
import os
import re
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import continuum as C  # noqa: E402  (the benchmark beside this one: independent of the package)


def read_cases(runs):
    cases = {}
    for path in sorted(glob.glob(os.path.join(runs, "R*_*_L*", "landscape.csv"))):
        m = re.search(r"R([\d.]+)_(outside|inside)_L(\d+)", path)
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        cases[(float(m.group(1)), m.group(2), int(m.group(3)))] = rows
    return cases


def continuum_at(radius, side, chis, n):
    P = C.Params(rp=radius, side=side)
    out = []
    for chi in chis:
        res = C.solve_window(P, float(chi), n)
        out.append(res["E_total"])
    return np.array(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="runs/landscapes_eq")
    ap.add_argument("--n", type=int, default=C.N_DEFAULT, help="continuum grid (default: its own)")
    ap.add_argument("--out", default="runs/compare_continuum.csv")
    ap.add_argument("--plot", default=None, help="write the comparison figure here (PNG)")
    a = ap.parse_args(argv)
    C.keep_heap()
    cases = read_cases(a.runs)
    if not cases:
        raise SystemExit(f"no R*_*_L*/landscape.csv under {a.runs}")
    table = []
    for (radius, side, level), rows in cases.items():
        chi = np.array([float(r["chi"]) for r in rows])
        tri = np.array([float(r["E_total_norm"]) for r in rows])
        cont = continuum_at(radius, side, chi, a.n)
        print(f"\n**R_p = {radius} {side}, level {level}** (E_total/8 pi kb at the window's chi)\n")
        print("| chi* | chi | status | triangulated | continuum | rel. diff |")
        print("|---:|---:|---|---:|---:|---:|")
        for r, c, t, e in zip(rows, chi, tri, cont):
            d = t / e - 1.0
            print(f"| {float(r['chi_target']):.2f} | {c:.4f} | {r['status']} | {t:.4f} | {e:.4f} | {100 * d:+.2f}% |")
            table.append(dict(radius=radius, side=side, level=level, chi_target=float(r["chi_target"]), chi=c,
                              status=r["status"], E_total_norm=t, E_continuum_norm=e, rel_diff=d))
    # level to level at matched chi: the coarse window's chi, the fine curve's value there from its
    # two neighbouring windows, each moved to that chi along the continuum's own slope between them
    print("\n**Level to level at matched chi** (the finer level's value at the coarser window's chi)\n")
    print("| R_p | side | levels | chi | coarse | fine | rel. diff |")
    print("|---:|---|---|---:|---:|---:|---:|")
    for (radius, side, level), rows in cases.items():
        fine = cases.get((radius, side, level + 1))
        if fine is None:
            continue
        cf = np.array([float(r["chi"]) for r in fine])
        ef = np.array([float(r["E_total_norm"]) for r in fine])
        # the fine curve's departure from the continuum, interpolated in chi: smooth where the
        # landscape itself is curved
        dev = ef - np.array([t["E_continuum_norm"] for t in table
                             if (t["radius"], t["side"], t["level"]) == (radius, side, level + 1)])
        for t in [t for t in table if (t["radius"], t["side"], t["level"]) == (radius, side, level)]:
            if not cf.min() <= t["chi"] <= cf.max():
                continue
            e_fine = t["E_continuum_norm"] + float(np.interp(t["chi"], cf, dev))
            d = t["E_total_norm"] / e_fine - 1.0
            print(f"| {radius} | {side} | {level}/{level + 1} | {t['chi']:.4f} | {t['E_total_norm']:.4f} | "
                  f"{e_fine:.4f} | {100 * d:+.2f}% |")
            t[f"rel_diff_level_{level + 1}"] = d
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    keys = sorted({k for t in table for k in t}, key=lambda k: list(table[0]).index(k) if k in table[0] else 99)
    with open(a.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(table)
    print(f"\nwrote {a.out}")
    if a.plot:
        plot(table, a.plot)
        print(f"wrote {a.plot}")


def plot(table, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    radii = sorted({t["radius"] for t in table})
    sides = [s for s in ("outside", "inside") if any(t["side"] == s for t in table)]
    fig, axes = plt.subplots(len(sides), len(radii), figsize=(4.2 * len(radii), 3.4 * len(sides)), squeeze=False)
    markers = {3: "^", 4: "o", 5: "s", 6: "D"}
    for (i, side), (j, radius) in ((a, b) for a in enumerate(sides) for b in enumerate(radii)):
        ax = axes[i][j]
        rows = [t for t in table if (t["radius"], t["side"]) == (radius, side)]
        if not rows:
            ax.set_visible(False)
            continue
        cc = sorted((t["chi"], t["E_continuum_norm"]) for t in rows)
        ax.plot([c for c, _ in cc], [e for _, e in cc], "-", color="0.3", lw=1.2, label="continuum")
        for level in sorted({t["level"] for t in rows}):
            lv = [t for t in rows if t["level"] == level]
            conv = [t["status"] == "converged" for t in lv]
            for ok in (True, False):
                pts = [t for t, c in zip(lv, conv) if c == ok]
                if pts:
                    ax.plot([t["chi"] for t in pts], [t["E_total_norm"] for t in pts], markers.get(level, "x"),
                            ms=6, mfc=None if ok else "none", color=f"C{level - 3}",
                            label=f"level {level}" + ("" if ok else " (not converged)"))
        ax.set_title(f"R_p = {radius} {side}")
        ax.set_xlabel("chi")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("E_total / 8 pi kappa_b")
        if rows:
            ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
