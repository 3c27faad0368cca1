"""One umbrella window in the equilibrium mode with three host remeshes: what keeps it from a fixed point.

The window (default: R_p = 0.2 outside, chi* = 0.7, level 4, one of the level-4 windows that end on
their step budget) is run by `umbrella.run_windows` with the equilibrium preset three times:

* ``flips and averaging``: the remesh as it is (`remesh.regularize`: Delaunay flips, tangential
  vertex averaging, flips again);
* ``flips only``: ``averaging=None``;
* ``averaging only``: ``flips=False``.

For each it prints the status, steps, remeshes, chi and E_total / 8 pi kappa_b of the final state and
the relative spread of the last recorded pre-remesh energies, and writes the rows to ``--csv``.

    python benchmarks/remesh_variants.py                               # about 5 min on one core
    python benchmarks/remesh_variants.py --radius 0.3 --chi 0.5 --max-steps 10000
"""

from __future__ import annotations

import argparse
import csv
import sys
import time

import numpy as np

VARIANTS = {"flips and averaging": {}, "flips only": {"averaging": None}, "averaging only": {"flips": False}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--radius", type=float, default=0.2)
    ap.add_argument("--side", default="outside", choices=["outside", "inside"])
    ap.add_argument("--chi", type=float, default=0.7, help="the window's chi*")
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=20_000)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--csv", default=None, help="write the rows here")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxvesicle import umbrella as U

    pre = U.PRESETS["equilibrium"]
    rows = []
    for name in a.variants:
        b = U.single_particle_windows([a.chi], radius=a.radius, side=a.side, level=a.level,
                                      adhesion_rule=pre.adhesion_rule, force_mode=pre.force_mode,
                                      normal_forces=pre.normal_forces)
        t0 = time.perf_counter()
        r = U.run_windows(b, route=pre.route, test=pre.test, f_tol=pre.f_tol, max_steps=a.max_steps,
                          remesh_every=pre.remesh_blocks(b.faces.shape[1]), **VARIANTS[name])[0]
        ep = np.asarray(r["pre_remesh_energies"], float)
        rows.append({"remesh": name, "status": r["status"], "steps": r["steps"], "remeshes": r["remeshes"],
                     "chi": round(r["chi"], 5), "E_total_norm": round(r["E_total_norm"], 5),
                     "pre_remesh_spread": (f"{float(np.ptp(ep) / np.abs(ep).mean()):.1e}" if ep.size > 1 else "-"),
                     "wall_s": round(time.perf_counter() - t0, 1)})
        print(rows[-1], flush=True)
    cols = list(rows[0])
    print(f"\nR_p = {a.radius} {a.side}, chi* = {a.chi}, level {a.level}, at most {a.max_steps} steps\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    if a.csv:
        with open(a.csv, "w", newline="") as fh:
            fh.write(f"# command: python benchmarks/remesh_variants.py {' '.join(argv if argv is not None else sys.argv[1:])}\n")
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
