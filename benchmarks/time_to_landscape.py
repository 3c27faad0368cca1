"""Time to a converged landscape: where the wall time of `jaxvesicle landscape` goes.

Runs the landscape job (the CLI's defaults unless told otherwise: R_p = 0.3 outside, level 4,
chi* = 0.1 ... 0.9, the equilibrium preset) in fresh processes, one after another in this run
(a fresh process is what a user waits for: import, JAX start, compile), in three settings:

* ``cold``: an empty user cache folder (`jaxvesicle.cache`): everything compiles, every start
  is built;
* ``warm``: the same folder again: the compiled programs and the starts are read from it;
* ``warm, fixed slots`` (with ``--fixed-slots``): warm, with the windows kept in their batch
  slots (``engine.LoopOptions.rebalance=False``, the behaviour before the re-deal of the
  running windows over the devices).

For each it prints the process's wall time and the job's breakdown from ``landscape.json``
(``"timings"``: setup, start energies, first block with its compilation, the other jitted blocks,
convergence tests, host remeshing, run.h5 checkpoints, final numbers, output files), the
steps of the windows (sum and largest) and how many converged. Writes a CSV (``--csv``; the docs
table with ``--docs``).

    python benchmarks/time_to_landscape.py                     # the default job
    python benchmarks/time_to_landscape.py --level 5 --settings warm --docs-name time_to_landscape_level5
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
PARTS = ("setup_s", "start_s", "compile_s", "blocks_s", "judge_s", "remesh_s", "checkpoint_s", "final_s",
         "outputs_s")

FIXED_SLOTS = r"""
import functools, sys
from jaxvesicle import cli, engine
engine.LoopOptions = functools.partial(engine.LoopOptions, rebalance=False)
sys.exit(cli.main(sys.argv[1:]))
"""


def run_one(out: pathlib.Path, cache: pathlib.Path, extra: list, fixed_slots: bool) -> dict:
    env = dict(os.environ, JAXVESICLE_CACHE_DIR=str(cache))
    cmd = [sys.executable] + (["-c", FIXED_SLOTS] if fixed_slots else ["-m", "jaxvesicle.cli"])
    cmd += ["landscape", "--out", str(out), "--quiet", "--overwrite"] + extra
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    side = json.loads((out / "landscape.json").read_text())
    rows = list(csv.DictReader(open(out / "landscape.csv")))
    steps = [int(x["steps"]) for x in rows]
    return {"wall_s": wall, **{k: float(side["timings"][k]) for k in PARTS},
            "steps_sum": sum(steps), "steps_max": max(steps),
            "converged": f"{sum(x['status'] == 'converged' for x in rows)}/{len(rows)}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--level", type=int, default=None, help="landscape --level (default: the CLI's, 4)")
    ap.add_argument("--settings", nargs="+", default=["cold", "warm"], choices=["cold", "warm"],
                    help="which cache states to run (warm runs after a cold one in the same folder)")
    ap.add_argument("--fixed-slots", action="store_true", help="also run warm with rebalance=False")
    ap.add_argument("--extra", default="", help="more landscape options, one string")
    ap.add_argument("--csv", default=None, help="write the rows here")
    ap.add_argument("--docs", action="store_true", help="write docs/data/<docs-name>.csv")
    ap.add_argument("--docs-name", default="time_to_landscape")
    args = ap.parse_args(argv)
    extra = ([] if args.level is None else ["--level", str(args.level)]) + args.extra.split()
    work = pathlib.Path(tempfile.mkdtemp(prefix="jv-ttl-"))
    cache = work / "cache"
    rows = []
    plan = [(s, False) for s in args.settings] + ([("warm", True)] if args.fixed_slots else [])
    if "warm" in [s for s, _ in plan] and "cold" not in args.settings:
        plan.insert(0, ("cold (filling the cache, not reported)", False))
    for name, fixed in plan:
        r = run_one(work / "out", cache, extra, fixed)
        if name.startswith("cold (filling"):
            continue
        rows.append({"setting": name + (", fixed slots" if fixed else ""), **r})
        print(f"{rows[-1]['setting']}: {r['wall_s']:.1f} s", flush=True)
    cols = ["setting", "wall_s"] + list(PARTS) + ["steps_sum", "steps_max", "converged"]
    head = ["setting", "wall s", "setup", "start", "1st block", "blocks", "tests", "remesh", "run.h5",
            "final", "outputs", "steps sum", "steps max", "converged"]
    fmt = lambda r, c: r[c] if isinstance(r[c], str) else (f"{r[c]:.1f}" if isinstance(r[c], float) else str(r[c]))  # noqa: E731
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(fmt(r, c) for c in cols))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    meta = [f"# command: python benchmarks/time_to_landscape.py {' '.join(argv if argv is not None else sys.argv[1:])}",
            f"# note: jaxvesicle landscape {' '.join(extra) or '(defaults)'} in fresh processes, one after another; "
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at the "
            f"end; seconds of wall time (the parts from landscape.json's timings)"]
    paths = ([pathlib.Path(args.csv)] if args.csv else []) + \
        ([ROOT / "docs" / "data" / f"{args.docs_name}.csv"] if args.docs else [])
    for path in paths:
        with open(path, "w", newline="") as fh:
            fh.write("\n".join(meta) + "\n")
            w = csv.writer(fh)
            w.writerow(head)
            for r in rows:
                w.writerow([fmt(r, c) for c in cols])
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
