"""The landscape tables of docs/validation.md, from `compare_continuum.py`'s CSV output.

    python benchmarks/landscapes.py --devices cores --levels 4 --grading 0 --out runs/eq
    python benchmarks/landscapes.py --devices cores --levels 5 --grading 0 --max-steps 20000 --out runs/eq
    python benchmarks/compare_continuum.py --runs runs/eq --out runs/eq/compare.csv --plot docs/landscapes_levels.png
    python benchmarks/landscape_tables.py --compare runs/eq/compare.csv     # writes docs/data/*.csv
    python docs/gen_tables.py                                                # renders them into the pages

Writes (in the format of `docs/gen_tables.py`: ``# command:`` lines, a header, the rows):

* ``docs/data/levels_continuum.csv``: R_p = 0.3 outside and inside, every chi*: E_total/8 pi kb
  (chi reached) at each level run, the finest level that ran the window and its status, the
  continuum at that level's chi, that level against the continuum, and each pair of levels at
  matched chi (level 6: a few windows of `benchmarks/refined_start.py`);
* ``docs/data/landscapes_status.csv``: for every (R_p, side, level), the windows converged and the
  largest difference from the continuum at the windows' chi.

With ``--graded GRADED.csv --even EVEN.csv`` (two `compare_continuum.py` outputs: landscapes run
with ``--grading`` and without) it writes ``docs/data/graded_levels.csv`` instead: R_p = 0.3, each
side and chi*, every level of either run against the continuum, and each level against the next (4/5, 5/6) at
matched chi where both ran; and ``docs/data/graded_status.csv``: every (R_p, side, level) of either
run, its windows converged and its largest difference from the continuum.

With ``--fig3 RUNS`` (the folder the compared landscapes ran in) it writes
``docs/data/fig3_against_paper.csv`` from ``--compare``: level 4's outside maxima and inside
minima (E_total/8 pi kb at the window's chi; the continuum's at the same chi beside them), the
spread of the inside minima, and E_b/8 pi kb of the first and last window of each landscape
(``RUNS/R{R_p}_{side}_L4/landscape.csv``), against Section 3.1's statements::

    jaxvesicle landscape --side outside --grading 2 --out runs/graded/R0.3_outside_L4   # and inside
    jaxvesicle landscape --side outside --level 5 --targets 0.3,0.5,0.7,0.8,0.9 \
        --out runs/graded/R0.3_outside_L5                                             # inside: 0.3,0.5,0.6,0.7,0.8
    jaxvesicle landscape --side outside --grading 0 --out runs/even/R0.3_outside_L4      # and inside
    python benchmarks/compare_continuum.py --runs runs/graded --out runs/graded/compare.csv
    python benchmarks/compare_continuum.py --runs runs/even --out runs/even/compare.csv
    python benchmarks/landscape_tables.py --graded runs/graded/compare.csv --even runs/even/compare.csv
"""

from __future__ import annotations

import argparse
import collections
import csv
import os

COMMANDS = [
    "python benchmarks/landscapes.py --devices cores --levels 4 --grading 0 --out runs/eq",
    "python benchmarks/landscapes.py --devices cores --levels 5 --grading 0 --max-steps 20000 --out runs/eq",
    "python benchmarks/refined_start.py --source runs/eq/R0.3_outside_L5 --targets 0.3 0.5 0.7 --max-steps 8000",
    "python benchmarks/refined_start.py --source runs/eq/R0.3_inside_L5 --targets 0.3 0.5 0.7 --max-steps 8000",
    "jaxvesicle landscape --radius 0.4 --side outside --level 5 --grading 0 --devices cores --out runs/eq/R0.4_outside_L5 --overwrite",
    "python benchmarks/compare_continuum.py --runs runs/eq --out runs/eq/compare.csv --plot docs/landscapes_levels.png",
    "python benchmarks/landscape_tables.py --compare runs/eq/compare.csv",
]


def _pct(x: float) -> str:
    return f"{100 * x:+.2f}%"


GRADED_COMMANDS = [
    "jaxvesicle landscape --side outside --grading 2 --out runs/graded/R0.3_outside_L4",
    "jaxvesicle landscape --side inside --grading 2 --out runs/graded/R0.3_inside_L4",
    "jaxvesicle landscape --side outside --level 5 --targets 0.3,0.5,0.7,0.8,0.9 --out runs/graded/R0.3_outside_L5 "
    "(the default graded mesh: --grading 1 at level 5)",
    "jaxvesicle landscape --side inside --level 5 --targets 0.3,0.5,0.6,0.7,0.8 --out runs/graded/R0.3_inside_L5",
    "jaxvesicle landscape --side outside --grading 0 --out runs/even/R0.3_outside_L4",
    "jaxvesicle landscape --side inside --grading 0 --out runs/even/R0.3_inside_L4",
    "jaxvesicle landscape --radius RP --side SIDE --grading 2 --out runs/graded/RRP_SIDE_L4 (RP = 0.2, 0.4; SIDE = outside, inside)",
    "jaxvesicle landscape --radius RP --side SIDE --grading 0 --out runs/even/RRP_SIDE_L4",
    "jaxvesicle landscape --radius 0.2 --side SIDE --level 5 --devices cores --out runs/graded/R0.2_SIDE_L5",
    "jaxvesicle landscape --radius 0.4 --side outside --level 5 --targets 0.3,0.5,0.7,0.8,0.9 --devices cores "
    "--out runs/graded/R0.4_outside_L5 (inside: 0.3,0.5,0.6,0.7,0.8)",
    "python benchmarks/refined_start.py --source runs/graded/R0.3_SIDE_L5 --targets 0.3 0.5 0.7 --grading 1 "
    "--fire-mass area --devices cores --max-steps 40000 --out runs/graded/R0.3_SIDE_L6 (SIDE = outside, inside)",
    "python benchmarks/compare_continuum.py --runs runs/graded --out runs/graded/compare.csv",
    "python benchmarks/compare_continuum.py --runs runs/even --out runs/even/compare.csv",
    "python benchmarks/landscape_tables.py --graded runs/graded/compare.csv --even runs/even/compare.csv",
]


def _read_cases(path):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    cases = collections.defaultdict(list)
    for r in rows:
        cases[(float(r["radius"]), r["side"], int(r["level"]))].append(r)
    return cases


def graded_table(graded_csv, even_csv, out, notes):
    """docs/data/graded_levels.csv (module docstring)."""
    runs = {"even": _read_cases(even_csv), "graded": _read_cases(graded_csv)}
    cols = [(kind, lv) for kind in ("even", "graded") for lv in sorted({k[2] for k in runs[kind] if k[0] == 0.3})]
    table = []
    for side in ("outside", "inside"):
        by = {(kind, lv): {r["chi_target"]: r for r in runs[kind].get((0.3, side, lv), [])} for kind, lv in cols}
        for target in sorted({t for d in by.values() for t in d}, key=float):
            line = [side, f"{float(target):.1f}"]
            for key in cols:
                r = by[key].get(target)
                line += ([f"{float(r['E_total_norm']):.4f} ({float(r['chi']):.3f}){'' if r['status'] == 'converged' else ' ' + r['status']}",
                          _pct(float(r["rel_diff"]))] if r else ["–", "–"])
            pairs = [(kind, lv) for lv in (4, 5) for kind in ("even", "graded")
                     if (kind, lv) in by and (kind, lv + 1) in by]
            for kind, lv in pairs:
                r = by[(kind, lv)].get(target)
                d = r.get(f"rel_diff_level_{lv + 1}") if r else None
                line.append(_pct(float(d)) if d not in (None, "") else "–")
            table.append(line)
    header = ["side", "chi*"]
    for kind, lv in cols:
        header += [f"level {lv} {kind}", "against the continuum"]
    header += [f"{lv}/{lv + 1} {kind} at matched chi" for kind, lv in pairs]
    _write(os.path.join(out, "graded_levels.csv"), header, table, "lr" + "r" * (len(header) - 2), notes,
           commands=GRADED_COMMANDS)
    # every case of either run: windows converged and the largest difference from the continuum
    status = []
    for key in sorted({k for kind in runs for k in runs[kind]}):
        for kind in ("even", "graded"):
            rs = runs[kind].get(key)
            if not rs:
                continue
            worst = max(rs, key=lambda r: abs(float(r["rel_diff"])))
            status.append([f"{key[0]:g}", key[1], key[2], kind,
                           f"{sum(r['status'] == 'converged' for r in rs)} of {len(rs)}",
                           f"{_pct(float(worst['rel_diff']))} at chi = {float(worst['chi']):.3f}"])
    _write(os.path.join(out, "graded_status.csv"),
           ["R_p", "side", "level", "mesh", "converged", "largest difference from the continuum"], status, "lllllr",
           notes, commands=GRADED_COMMANDS)


def fig3_table(compare_csv, runs, out, notes, commands):
    """docs/data/fig3_against_paper.csv (module docstring)."""
    cases = _read_cases(compare_csv)
    radii = sorted({k[0] for k in cases if k[2] == 4})

    def extreme(radius, side):
        rs = cases[(radius, side, 4)]
        pick = max if side == "outside" else min
        r = pick(rs, key=lambda r: float(r["E_total_norm"]))
        c = pick(rs, key=lambda r: float(r["E_continuum_norm"]))
        where = "" if c is r else f" at {float(c['chi']):.2f}"
        return (f"{float(r['E_total_norm']):.3f} at {float(r['chi']):.2f} "
                f"({float(c['E_continuum_norm']):.3f}{where})"), float(r["E_total_norm"])

    def bending(radius, side):
        path = os.path.join(runs, f"R{radius:g}_{side}_L4", "landscape.csv")
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh)]
        rows.sort(key=lambda r: float(r["chi_target"]))
        return f"{float(rows[0]['E_bending_norm']):.2f} -> {float(rows[-1]['E_bending_norm']):.2f}"

    maxima = [extreme(r, "outside")[0] for r in radii]
    minima = [extreme(r, "inside") for r in radii]
    lo, hi = min(m[1] for m in minima), max(m[1] for m in minima)
    table = [["outside maximum: E_total/8 pi kb at chi (level 4; continuum)", "above chi = 0.5", *maxima],
             ["inside minimum", "above chi = 0.5", *[m[0] for m in minima]],
             ["inside curves collapse", "yes", f"minima within {lo:.3f}–{hi:.3f} ({100 * (hi - lo) / lo:.1f}%)",
              *[""] * (len(radii) - 1)],
             ["E_b/8 pi kb from about 1 to about 2", "yes",
              *[f"outside {bending(r, 'outside')}, inside {bending(r, 'inside')}" for r in radii]]]
    _write(os.path.join(out, "fig3_against_paper.csv"),
           ["quantity", "paper (Section 3.1)", *[f"R_p = {r:g}" for r in radii]], table, "l" * (2 + len(radii)),
           notes, commands=commands)


def _write(path, header, rows, align, notes=(), commands=COMMANDS):
    with open(path, "w", newline="") as fh:
        for c in commands:
            fh.write(f"# command: {c}\n")
        for n in notes:
            fh.write(f"# note: {n}\n")
        fh.write(f"# align: {align}\n")
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
    print("wrote", path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare", default="runs/eq/compare.csv", help="compare_continuum.py's --out CSV")
    ap.add_argument("--out", default="docs/data")
    ap.add_argument("--note", action="append", default=[], help="a note line for both CSVs")
    ap.add_argument("--graded", default=None, help="compare_continuum.py's CSV of graded landscapes (with --even)")
    ap.add_argument("--even", default=None, help="compare_continuum.py's CSV of the same landscapes without grading")
    ap.add_argument("--fig3", default=None, metavar="RUNS",
                    help="write fig3_against_paper.csv from --compare and the landscapes in RUNS")
    ap.add_argument("--command", action="append", default=[],
                    help="a '# command:' line for the --fig3 CSV (how its landscapes were run)")
    a = ap.parse_args(argv)
    if (a.graded is None) != (a.even is None):
        ap.error("--graded and --even go together")
    if a.graded:
        graded_table(a.graded, a.even, a.out, a.note)
        return
    if a.fig3:
        fig3_table(a.compare, a.fig3, a.out, a.note, a.command or COMMANDS[:1])
        return
    with open(a.compare, newline="") as fh:
        rows = list(csv.DictReader(fh))
    cases = collections.defaultdict(list)
    for r in rows:
        cases[(float(r["radius"]), r["side"], int(r["level"]))].append(r)

    # windows converged and the distance from the continuum, per case
    status = []
    for (radius, side, level), rs in sorted(cases.items()):
        n_conv = sum(r["status"] == "converged" for r in rs)
        others = collections.Counter(r["status"] for r in rs if r["status"] != "converged")
        worst = max(rs, key=lambda r: abs(float(r["rel_diff"])))
        rest = "; ".join(f"{k}: chi* = {', '.join(r['chi_target'] for r in rs if r['status'] == k)}"
                         for k in others)
        status.append([f"{radius:g}", side, level, f"{n_conv} of {len(rs)}", rest or "–",
                       f"{_pct(float(worst['rel_diff']))} at chi = {float(worst['chi']):.3f}"])
    _write(os.path.join(a.out, "landscapes_status.csv"),
           ["R_p", "side", "level", "converged", "not converged", "largest difference from the continuum"],
           status, "lllllr", a.note)

    # R_p = 0.3 at every level, side by side
    levels = sorted({lv for (rp, _, lv) in cases if rp == 0.3})
    table = []
    for side in ("outside", "inside"):
        by = {lv: {r["chi_target"]: r for r in cases[(0.3, side, lv)]} for lv in levels if (0.3, side, lv) in cases}
        if not by:
            continue
        for target in sorted(by[min(by)], key=float):
            line = [side, f"{float(target):.1f}"]
            for lv in levels:
                r = by.get(lv, {}).get(target)
                line.append(f"{float(r['E_total_norm']):.4f} ({float(r['chi']):.3f})" if r else "–")
            finest = max(lv for lv in by if target in by[lv])
            fr = by[finest].get(target)
            line.append(f"{finest}: {fr['status']}")
            line.append(f"{float(fr['E_continuum_norm']):.4f}" if fr else "–")
            line.append(_pct(float(fr["rel_diff"])) if fr else "–")
            for lv in levels[:-1]:
                r = by.get(lv, {}).get(target)
                d = r.get(f"rel_diff_level_{lv + 1}") if r else None
                line.append(_pct(float(d)) if d not in (None, "") else "–")
            table.append(line)
    header = (["side", "chi*"] + [f"level {lv}" for lv in levels] + ["finest level: status",
              "continuum at its chi", "finest - continuum"]
              + [f"{lv}/{lv + 1} at matched chi" for lv in levels[:-1]])
    _write(os.path.join(a.out, "levels_continuum.csv"), header, table, "lr" + "r" * (len(header) - 2), a.note)


if __name__ == "__main__":
    main()
