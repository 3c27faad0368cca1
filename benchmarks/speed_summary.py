"""The README's speed table, collected from the benchmark CSVs in docs/data/ (no timing here).

Each row names what was timed, the figure, the machine and load it was measured on (from the
CSV's ``# note:`` line) and the CSV it comes from; a CSV that is missing gives no row. Rerun the
benchmarks behind a row (their commands are in their CSVs), then

    python benchmarks/speed_summary.py && python docs/gen_tables.py
"""

from __future__ import annotations

import csv
import io
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "data"


def read(name):
    path = DATA / f"{name}.csv"
    if not path.exists():
        return None, []
    meta, body = {}, []
    for line in path.read_text().splitlines(keepends=True):
        if not body and line.startswith("#"):
            k, _, v = line[1:].strip().partition(":")
            meta.setdefault(k.strip(), []).append(v.strip())
        else:
            body.append(line)
    return meta, list(csv.DictReader(io.StringIO("".join(body))))


def machine(meta) -> str:
    note = " ".join(meta.get("note", []))
    load = re.findall(r"load average[^;,]*?(\d+(?:\.\d+)?)", note)
    cores = re.search(r"(\d+) cores", note)
    where = "GPU" if "backend gpu" in note or "backend cuda" in note else "CPU"
    return (f"{where}, {cores.group(1) if cores else 2} cores"
            + (f", load {', '.join(load[:2])}" if load else ""))


def rows():
    out = []
    meta, tt = read("time_to_landscape")
    for r in tt:
        cache, _, variant = r["setting"].partition(", ")   # e.g. "warm, --fire-mass uniform"
        if variant:
            continue   # a variant the benchmark compares against (docs/performance.md), not what a user runs
        out.append([f"default landscape (level 4, 9 windows), {cache} cache",
                    f"{r['wall s']} s wall, "
                    f"{r['converged']} converged", machine(meta), "time_to_landscape.csv"])
    meta, t5 = read("time_to_landscape_level5")
    for r in t5:
        out.append([f"level-5 landscape (9 windows), {r['setting']} cache", f"{r['wall s']} s wall, "
                    f"{r['converged']} converged", machine(meta), "time_to_landscape_level5.csv"])
    meta, kp = read("kernel_paths")
    for r in kp:
        if r["level"] == "5":
            out.append(["all analytic forces, level 5 (forces.total)",
                        f"{r['fused ms']} ms", machine(meta),
                        "kernel_paths.csv"])
            out.append(["public per-term forces summed in one jit, level 5", f"{r['per-term sum / fused']}x the fused",
                        machine(meta), "kernel_paths.csv"])
            out.append(["equilibrium-mode step forces, level 5", f"{r['equilibrium step forces ms']} ms",
                        machine(meta), "kernel_paths.csv"])
    meta, peers = read("peers")
    ratio = "speed-up (Mem3DG / jaxvesicle)"
    for r in peers:
        m = r.get("measurement", "")
        if (m.startswith("one force evaluation") and r["level"] in ("4", "5", "6")) or m.startswith("time to equilibrium"):
            what = ("one force evaluation" if m.startswith("one force") else "time to the relaxed v = 0.9 prolate")
            out.append([f"{what} against Mem3DG, level {r['level']}", f"{r[ratio]} faster", machine(meta),
                        "peers.csv"])
    return out


def main() -> int:
    table = rows()
    path = DATA / "speed_summary.csv"
    with open(path, "w", newline="") as fh:
        fh.write("# command: python benchmarks/speed_summary.py\n")
        fh.write("# note: collected from the CSVs named in the last column; each figure is from the machine "
                 "and load in its row\n")
        fh.write("# align: lrll\n")
        w = csv.writer(fh)
        w.writerow(["what", "measured", "machine", "from"])
        w.writerows(table)
    print(f"wrote {path} ({len(table)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
