"""One umbrella window in the equilibrium mode with three host remeshes: what keeps it from a fixed point.

The window (default: R_p = 0.2 outside, chi* = 0.7, level 4, one of the level-4 windows that end on
their step budget) is run by `umbrella.run_windows` with the equilibrium preset three times:

* ``flips and averaging``: the remesh as it is (`remesh.regularize`: Delaunay flips, tangential
  vertex averaging, flips again);
* ``flips only``: ``averaging=None``;
* ``averaging only``: ``flips=False``;
* ``curvature-weighted``: the averaging's face weights A_t multiplied by the density
  ``rho_t = (1 + (kappa_t / (A kappa_med))^2)^Q`` (``--density A Q``), with kappa_t the face's
  dihedral curvature (sum over its edges of angle x length / (4 A_t), 1/R on a sphere) and
  kappa_med its median: Q > 0 puts more vertices where the surface bends, Q < 0 fewer (an
  experiment: `remesh.vertex_averaging` is replaced in this process only).

For each it prints the status, steps, remeshes, chi and E_total / 8 pi kappa_b of the final state and
the relative spread of the last recorded pre-remesh energies, and writes the rows to ``--csv``.

    python benchmarks/remesh_variants.py                               # about 5 min on one core
    python benchmarks/remesh_variants.py --radius 0.3 --chi 0.5 --max-steps 10000
    python benchmarks/remesh_variants.py --radius 0.3 --chi 0.5 0.8 0.9 --max-steps 10000 \
        --variants "flips and averaging" curvature-weighted --density 2 1
"""

from __future__ import annotations

import argparse
import csv
import sys
import time

import numpy as np

VARIANTS = {"flips and averaging": {}, "flips only": {"averaging": None}, "averaging only": {"flips": False},
            "curvature-weighted": {}}


def curvature_weighted_averaging(A: float, Q: float):
    """A replacement of `remesh.vertex_averaging` whose face weights are the density ``rho_t``
    (the module docstring), passed as its ``face_weights``."""
    from jaxvesicle import remesh as R

    uniform = R.vertex_averaging

    def averaging(vertices, faces, **kw):
        v, f = np.asarray(vertices, float), np.asarray(faces)
        topo = R.edge_topology(f, v.shape[0])
        cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        area = 0.5 * np.linalg.norm(cr, axis=1)
        n = cr / (2 * area[:, None])
        cos = np.einsum("ij,ij->i", n[topo.faces[:, 0]], n[topo.faces[:, 1]])
        length = np.linalg.norm(v[topo.edges[:, 0]] - v[topo.edges[:, 1]], axis=1)
        kappa = (np.arccos(np.clip(cos, -1, 1)) * length / 4)[topo.face_edges].sum(1) / area
        return uniform(vertices, faces, face_weights=(1 + (kappa / (A * np.median(kappa))) ** 2) ** Q, **kw)

    return averaging


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--radius", type=float, default=0.2)
    ap.add_argument("--side", default="outside", choices=["outside", "inside"])
    ap.add_argument("--chi", type=float, nargs="+", default=[0.7], help="the windows' chi* (one batch)")
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=20_000)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS)[:3], choices=list(VARIANTS))
    ap.add_argument("--density", type=float, nargs=2, default=[2.0, 1.0], metavar=("A", "Q"),
                    help="the curvature-weighted variant's density (module docstring)")
    ap.add_argument("--csv", default=None, help="write the rows here")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxvesicle import umbrella as U

    from jaxvesicle import remesh as R

    pre = U.PRESETS["equilibrium"]
    rows = []
    uniform = R.vertex_averaging
    for name in a.variants:
        R.vertex_averaging = curvature_weighted_averaging(*a.density) if name == "curvature-weighted" else uniform
        label = f"curvature-weighted (A = {a.density[0]:g}, Q = {a.density[1]:g})" if name == "curvature-weighted" else name
        b = U.single_particle_windows(a.chi, radius=a.radius, side=a.side, level=a.level,
                                      adhesion_rule=pre.adhesion_rule, force_mode=pre.force_mode,
                                      normal_forces=pre.normal_forces)
        t0 = time.perf_counter()
        out = U.run_windows(b, route=pre.route, test=pre.test, f_tol=pre.f_tol, max_steps=a.max_steps,
                            remesh_every=pre.remesh_blocks(b.faces.shape[1]), **VARIANTS[name])
        wall = time.perf_counter() - t0
        for chi_t, r in zip(a.chi, out):
            ep = np.asarray(r["pre_remesh_energies"], float)
            rows.append({"remesh": label, "chi*": chi_t, "status": r["status"], "steps": r["steps"],
                         "remeshes": r["remeshes"], "chi": round(r["chi"], 5), "E_total_norm": round(r["E_total_norm"], 5),
                         "pre_remesh_spread": (f"{float(np.ptp(ep) / np.abs(ep).mean()):.1e}" if ep.size > 1 else "-"),
                         "wall_s (batch)": round(wall, 1)})
            print(rows[-1], flush=True)
    R.vertex_averaging = uniform
    cols = list(rows[0])
    print(f"\nR_p = {a.radius} {a.side}, chi* = {', '.join(map(str, a.chi))}, level {a.level}, at most {a.max_steps} steps\n")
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
