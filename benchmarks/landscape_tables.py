"""The landscape tables of docs/validation.md, from `compare_continuum.py`'s CSV output.

    python benchmarks/landscapes.py --devices cores --levels 4 --out runs/eq
    python benchmarks/landscapes.py --devices cores --levels 5 --max-steps 20000 --out runs/eq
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
"""

from __future__ import annotations

import argparse
import collections
import csv
import os

COMMANDS = [
    "python benchmarks/landscapes.py --devices cores --levels 4 --out runs/eq",
    "python benchmarks/landscapes.py --devices cores --levels 5 --max-steps 20000 --out runs/eq",
    "python benchmarks/refined_start.py --source runs/eq/R0.3_outside_L5 --targets 0.3 0.5 0.7 --max-steps 8000",
    "python benchmarks/refined_start.py --source runs/eq/R0.3_inside_L5 --targets 0.3 0.5 0.7 --max-steps 8000",
    "jaxvesicle landscape --radius 0.4 --side outside --level 5 --devices cores --out runs/eq/R0.4_outside_L5 --overwrite",
    "python benchmarks/compare_continuum.py --runs runs/eq --out runs/eq/compare.csv --plot docs/landscapes_levels.png",
    "python benchmarks/landscape_tables.py --compare runs/eq/compare.csv",
]


def _pct(x: float) -> str:
    return f"{100 * x:+.2f}%"


def _write(path, header, rows, align, notes=()):
    with open(path, "w", newline="") as fh:
        for c in COMMANDS:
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
    a = ap.parse_args(argv)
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
