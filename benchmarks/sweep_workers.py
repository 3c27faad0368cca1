"""How many LocalCluster workers a sweep should use, and whether pinning them matters.

Run:  python benchmarks/sweep_workers.py [--tasks 2] [--level 3] [--max-steps 400] [--csv PATH]

It runs one small sweep (``--tasks`` landscapes: R_p = 0.3 outside with u = 2, 3, ...; two
windows each, the analytic forces and the vertex adhesion) three ways, each into a fresh folder
with a fresh cluster (compiles included: every worker compiles its own programs):

* ``1 worker``: one landscape at a time, its windows sharded over every core (the default);
* ``N workers, pinned``: N = the cores, each worker pinned to one core with one XLA device
  (`sweep.run_sweep`'s default for ``--workers N``);
* ``N workers, unpinned``: the same N workers, each on every core with one XLA device per core
  (``pin_workers=False``): N XLA thread pools of all cores each, i.e. oversubscribed.

It prints the wall time of each sweep and of its tasks and writes a CSV in the docs' format
(default docs/data/sweep_workers.csv).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import tempfile
import time


DOCS_DATA = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "data"))


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", type=int, default=2)
    ap.add_argument("--level", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--csv", default=os.path.join(DOCS_DATA, "sweep_workers.csv"))
    a = ap.parse_args(argv)
    from jaxvesicle import sweep
    from jaxvesicle.umbrella import cpu_core_count

    cores = cpu_core_count()
    grid = {"u": [2.0 + i for i in range(a.tasks)], "level": [a.level]}
    options = {"targets": "0.3,0.6", "max_steps": a.max_steps, "block_steps": 50, "force_mode": "analytic",
               "adhesion": "vertex"}
    ways = [("1 worker", 1, True), (f"{cores} workers, pinned", cores, True),
            (f"{cores} workers, unpinned", cores, False)]
    load0 = os.getloadavg()[0]
    rows = []
    print("| sweep | tasks | wall s | task wall s (median) | cores per task | devices per task |\n"
          "|---|---:|---:|---:|---:|---:|")
    for name, workers, pin in ways:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            rec = sweep.run_sweep(os.path.join(tmp, "sw"), grid, options, workers=workers, pin_workers=pin)
            wall = time.perf_counter() - t0
        ts = [t["wall_s"] for t in rec["tasks"]]
        r = {"sweep": name, "tasks": len(ts), "wall s": f"{wall:.1f}",
             "task wall s (median)": f"{statistics.median(ts):.1f}", "cores per task": rec["tasks"][0]["cores"],
             "devices per task": rec["tasks"][0]["devices"]}
        rows.append(r)
        print("| " + " | ".join(str(v) for v in r.values()) + " |", flush=True)
    with open(a.csv, "w", newline="") as fh:
        fh.write(f"# command: python benchmarks/sweep_workers.py{' ' + ' '.join(argv) if argv else ''}\n")
        fh.write(f"# note: {cores} cores, level {a.level}, {a.tasks} tasks of 2 windows x {a.max_steps} steps, "
                 f"compiles included; 1-min load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the "
                 f"end (other jobs on the machine)\n")
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {a.csv}")
    return rows


if __name__ == "__main__":
    main()
