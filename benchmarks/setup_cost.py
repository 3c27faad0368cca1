"""What a cold landscape waits for before its first block: the host side's starts and grading.

Times, with the start cache off (what a first run of a job builds), on this machine:

* ``edge_topology`` and ``equiangulate``: the remesh's two primitives, on an icosphere of the
  level with its vertices moved by 1% of the radius (so that flips are found);
* ``regularize``: one host pass (flips, tangential averaging, flips) on the same mesh;
* ``wrapped starts``: `umbrella.single_particle_windows` for the default job's nine targets
  (R_p = 0.3 outside, the wrapped start of every window; two threads where there are two cores);
* ``grading``: `umbrella.grade_windows` of those nine windows with the landscape job's default
  grading at the level (`config.LandscapeConfig.grading_spec`).

With ``--before PATH`` (a checkout of an earlier commit, e.g. ``git worktree add /tmp/before
<commit>``) each is timed for both packages in the same process, alternating, and the table has
their ratio. Medians of ``--repeats`` (the starts and grading: of ``--build-repeats``, as each
takes seconds). Prints a table and writes a CSV (``--csv``; ``--docs``: docs/data/setup_cost.csv).

    python benchmarks/setup_cost.py --levels 4 5 --before /tmp/before --docs
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
TARGETS = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]


def _load_sibling(name):
    """Import ``benchmarks/<name>.py`` (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


speed_accuracy = _load_sibling("speed_accuracy")   # its median timing and CSV writer (float64 on)


def cases(pkg: str, level: int):
    """name -> zero-argument callable, for the package imported as ``pkg``."""
    R = importlib.import_module(f"{pkg}.remesh")
    U = importlib.import_module(f"{pkg}.umbrella")
    M = importlib.import_module(f"{pkg}.mesh")
    cache = importlib.import_module(f"{pkg}.cache")
    if cache.enabled() is not None:
        raise SystemExit("the start cache is on in this process: the starts would be read, not built")
    m = M.icosphere(level)
    rng = np.random.default_rng(level)
    v = np.asarray(m.vertices) * (1.0 + 0.01 * rng.standard_normal((m.n_vertices, 1)))
    f = np.asarray(m.faces)
    grading = importlib.import_module(f"{pkg}.config").LandscapeConfig(level=level).grading_spec()
    batch = U.single_particle_windows(TARGETS, radius=0.3, side="outside", level=level)
    out = {
        "edge_topology": lambda: R.edge_topology(f, v.shape[0]),
        "equiangulate": lambda: R.equiangulate(v, f),
        "regularize": lambda: R.regularize(v, f, quality=False),
        "wrapped starts": lambda: U.single_particle_windows(TARGETS, radius=0.3, side="outside", level=level),
    }
    if grading is not None:
        out["grading"] = lambda: U.grade_windows(batch, grading)
    return out


BUILDS = ("wrapped starts", "grading")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--before", default=None, help="a checkout of an earlier commit, timed beside this one")
    ap.add_argument("--repeats", type=int, default=15, help="[runs] of each primitive")
    ap.add_argument("--build-repeats", type=int, default=3, help="[runs] of the starts and the grading")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--docs", action="store_true", help="write docs/data/setup_cost.csv")
    args = ap.parse_args(argv)
    pkgs = ["jaxvesicle"]
    if args.before:
        _load_sibling("engine_overhead").load_before(args.before)
        pkgs.append("jaxvesicle_before")
    rows = []
    for level in args.levels:
        per_pkg = {p: cases(p, level) for p in pkgs}
        for name in per_pkg["jaxvesicle"]:
            reps = args.build_repeats if name in BUILDS else args.repeats
            t = {}
            if len(pkgs) == 1:
                t["jaxvesicle"] = speed_accuracy.median_time(per_pkg["jaxvesicle"][name], reps)  # warm-up first
            else:   # alternate the two packages, so that load lands on both
                both = {p: [] for p in pkgs}
                for p in pkgs:
                    per_pkg[p][name]()
                for _ in range(reps):
                    for p in pkgs:
                        t0 = time.perf_counter()
                        per_pkg[p][name]()
                        both[p].append(time.perf_counter() - t0)
                t = {p: statistics.median(both[p]) for p in pkgs}
            unit, k = ("s", 1.0) if name in BUILDS else ("ms", 1e3)
            row = {"level": level, "what": name, "unit": unit, "now": f"{k * t['jaxvesicle']:.3g}"}
            if args.before:
                row["before"] = f"{k * t['jaxvesicle_before']:.3g}"
                row["now / before"] = f"{t['jaxvesicle'] / t['jaxvesicle_before']:.2f}"
            rows.append(row)
            print(" | ".join(f"{a}: {b}" for a, b in row.items()), flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    meta = [f"# command: python benchmarks/setup_cost.py {' '.join(argv if argv is not None else sys.argv[1:])}",
            f"# note: {platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at the end; medians"
            + (", the two packages alternating in one process" if args.before else "")]
    paths = ([pathlib.Path(args.csv)] if args.csv else []) + ([ROOT / "docs/data/setup_cost.csv"] if args.docs else [])
    speed_accuracy.write_table_csv(paths, meta, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
