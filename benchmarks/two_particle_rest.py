"""Two-particle umbrella windows started where free particles come to rest (issue 19 measurement).

    python benchmarks/two_particle_rest.py --side outside --separation 28     # in contact (distance 0.63)
    python benchmarks/two_particle_rest.py --side inside --separation 180     # opposite poles

Both particles (R_p = 0.3) are biased to the same chi* = 0.1 ... 0.9 and move (space frame,
mobility 0.01, excluded volume), in the equilibrium preset (`umbrella.PRESETS["equilibrium"]`)
at level 4: outside pairs attract and aggregate, inside pairs push apart, so these starts are the
free pair's rest separations. Prints every 20th block and a table per window (chi, the centre
distance, E_total/8 pi kb, status, steps, max |f.n|/A) and writes ``--out`` (JSON, one row per
window). docs/landscapes_equilibrium.md ("Two particles") has the numbers measured.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--side", choices=["outside", "inside"], default="outside")
    ap.add_argument("--separation", type=float, default=28.0, help="degrees between the particles (seen from the centre)")
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=20000)
    ap.add_argument("--devices", choices=["one", "cores"], default="one")
    ap.add_argument("--out", help="JSON file (default runs/two_particle_rest_SIDE_SEP.json)")
    a = ap.parse_args(argv)
    from jaxvesicle import umbrella as U

    devs = U.cpu_core_devices() if a.devices == "cores" else None
    pr = U.PRESETS["equilibrium"]
    targets = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    pad = (-len(targets)) % (len(devs) if devs else 1)
    b = U.two_particle_windows(targets + targets[-1:] * pad, radius=0.3, side=a.side, level=a.level,
                               separation_deg=a.separation, frame="space", adhesion_rule=pr.adhesion_rule,
                               normal_forces=pr.normal_forces, force_mode=pr.force_mode)
    c = np.asarray(b.state.centers[0])
    print(f"# {a.side}, {a.separation:g} degrees apart: start distance {np.linalg.norm(c[0] - c[1]):.4f}")
    t0 = time.perf_counter()

    def progress(info):
        if info["block"] % 20 == 0:
            print(f"  block {info['block']}: {time.perf_counter() - t0:.0f} s, chi {np.round(info['chi'][:9], 3).tolist()}",
                  flush=True)

    n_faces = b.faces.shape[1]
    res = U.run_windows(b, route=pr.route, test=pr.test, f_tol=pr.f_tol, remesh_every=pr.remesh_blocks(n_faces),
                        max_steps=a.max_steps, callback=progress, devices=devs,
                        padding=np.array([False] * 9 + [True] * pad) if pad else None)[:9]
    print("\n| chi* | chi | distance | E_total/8 pi kb | status | steps | max abs(f.n)/A |")
    print("|---:|---:|---:|---:|---|---:|---:|")
    for r in res:
        print(f"| {r['chi_target']:.1f} | {r['chi']:.4f} | {r['distance']:.4f} | {r['E_total_norm']:.5f} | "
              f"{r['status']} | {r['steps']} | {r['max_normal_force_density']:.2e} |")
    out = a.out or f"runs/two_particle_rest_{a.side}_{a.separation:g}.json"
    with open(out, "w") as fh:
        json.dump([{k: v for k, v in r.items() if k not in ("x", "faces", "centers", "pre_remesh_energies")}
                   for r in res], fh, indent=1, default=float)
    print(f"\nwall {time.perf_counter() - t0:.0f} s; wrote {out}")


if __name__ == "__main__":
    main()
