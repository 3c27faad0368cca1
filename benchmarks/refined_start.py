"""Umbrella windows one level finer, started from the converged windows of a coarser landscape.

    python benchmarks/landscapes.py --devices cores --levels 5 --max-steps 20000 --out runs/eq
    python benchmarks/refined_start.py --source runs/eq/R0.3_outside_L5 --targets 0.3 0.5 0.7 --devices cores
    python benchmarks/compare_continuum.py --runs runs/eq --out runs/eq/compare.csv

Reads the source landscape's ``landscape.csv`` and ``window_NN.vtu`` (its converged final meshes),
splits every triangle into four (`jaxvesicle.mesh.refine`: the old vertices kept, each edge's new
vertex on the surface through its ends' normals), keeps each window's particle where it was, and
runs the windows in the equilibrium preset (`umbrella.PRESETS["equilibrium"]`: the same test as the
landscape job) one level finer. Writes ``--out`` (default: the source folder's name with the next
level, beside it) with a ``landscape.csv`` of the same columns as the landscape job's (so that
`compare_continuum.py` compares the two levels at matched chi) and one ``window_NN.vtu`` per
window, and prints a table with the wall time, steps and status of each window.

Level 6 from a wrapped start did not get far on this machine (lab notes: 1,400 steps in 8 min,
E_total/8 pi kb 1.128 and falling where the continuum gives 1.107): from the refined level-5 state
the long-wavelength shape is already relaxed and only the mesh-scale modes and the contact line
have to settle.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import platform
import re
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", required=True, help="a landscape folder R{radius}_{side}_L{level} (converged windows)")
    ap.add_argument("--targets", type=float, nargs="+", help="chi* of the source windows to refine (default: all)")
    ap.add_argument("--max-steps", type=int, default=20000)
    ap.add_argument("--devices", choices=["one", "cores"], default="one")
    ap.add_argument("--grading", type=float, default=0.0,
                    help="the gain the remesh keeps the refined mesh graded to (remesh.Grading with the "
                         "landscape job's length; 0: even; a graded source: its gain) [dimensionless]")
    from jaxvesicle.umbrella import FIRE_MASSES

    ap.add_argument("--fire-mass", dest="fire_mass", choices=list(FIRE_MASSES), default="uniform",
                    help="FIRE's vertex masses (jaxvesicle landscape --fire-mass; the equilibrium preset's: area; "
                         "default uniform, as the level-6 runs of docs/validation.md)")
    ap.add_argument("--flat", action="store_true", help="plain edge midpoints instead of `mesh.refine`'s curved ones")
    ap.add_argument("--out", help="output folder (default: beside the source, the next level)")
    a = ap.parse_args(argv)

    from jaxvesicle import umbrella as U
    devices = U.cpu_core_devices() if a.devices == "cores" else None
    import jax
    import jax.numpy as jnp
    import meshio

    from jaxvesicle import io, paraview
    from jaxvesicle import landscape as L
    from jaxvesicle import mesh as M

    src = a.source.rstrip("/")
    m = re.search(r"R([\d.]+)_(outside|inside)_L(\d+)$", src)
    if m is None:
        raise SystemExit(f"--source must end in R{{radius}}_{{side}}_L{{level}}, got {src!r}")
    radius, side, level = float(m.group(1)), m.group(2), int(m.group(3))
    out = a.out or os.path.join(os.path.dirname(src), f"R{m.group(1)}_{side}_L{level + 1}")
    with open(os.path.join(src, "landscape.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    picks = [i for i, r in enumerate(rows) if a.targets is None
             or any(abs(float(r["chi_target"]) - t) < 1e-9 for t in a.targets)]
    if not picks:
        raise SystemExit(f"no window of {src} has chi* in {a.targets}")
    not_conv = [rows[i]["chi_target"] for i in picks if rows[i]["status"] != "converged"]
    if not_conv:
        print(f"# note: source windows chi* = {', '.join(not_conv)} are not converged")
    targets = [float(rows[i]["chi_target"]) for i in picks]
    pad = (-len(picks)) % (len(devices) if devices else 1)
    pr = U.PRESETS["equilibrium"]
    b0 = U.single_particle_windows(targets + targets[-1:] * pad, radius=radius, side=side, level=level + 1,
                                   start="touching", adhesion_rule=pr.adhesion_rule, normal_forces=pr.normal_forces,
                                   force_mode=pr.force_mode)
    xs, fs, cs = [], [], []
    for i in picks + picks[-1:] * pad:
        mm = meshio.read(os.path.join(src, f"window_{i:02d}.vtu"))
        ref = M.refine(np.asarray(mm.points, np.float64), np.asarray(mm.cells_dict["triangle"]), curved=not a.flat)
        xs.append(ref.vertices)
        fs.append(ref.faces)
        r = rows[i]
        cs.append([[float(r["center_x"]), float(r["center_y"]), float(r["center_z"])]])
    if np.asarray(xs).shape[1:] != b0.state.x.shape[1:]:
        raise SystemExit(f"the refined meshes have {np.asarray(xs).shape[1]} vertices, level {level + 1} "
                         f"{b0.state.x.shape[1]}: is the source folder level {level}?")
    st = dataclasses.replace(b0.state, x=jnp.asarray(np.stack(xs)), centers=jnp.asarray(np.asarray(cs)))
    b = dataclasses.replace(b0, state=st, faces=np.stack(fs).astype(np.int32))
    n_faces = b.faces.shape[1]
    print(f"# {platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, devices {a.devices}, "
          f"grading {a.grading:g}, FIRE masses {a.fire_mass}; "
          f"R_p = {radius} {side}: level {level} -> {level + 1} ({n_faces} triangles), chi* = {targets}")
    t0 = time.perf_counter()

    def progress(info):
        if info["block"] % 10 == 0:
            print(f"  block {info['block']}: {time.perf_counter() - t0:.0f} s, status {info['status'][:len(picks)]}, "
                  f"E/8pi kb {np.round(info['energies'][:len(picks), 6] / (8 * np.pi * 0.01), 5).tolist()}, "
                  f"max|f.n|/A {np.round(info['max_normal_force_density'][:len(picks)], 4).tolist()}", flush=True)

    timings = {}
    padding = np.array([False] * len(picks) + [True] * pad)
    grading = None
    if a.grading:
        from jaxvesicle.config import LandscapeConfig
        from jaxvesicle.remesh import Grading
        grading = Grading(a.grading, LandscapeConfig.grading_length)
    res = U.run_windows(b, route=pr.route, test=pr.test, f_tol=pr.f_tol, remesh_every=pr.remesh_blocks(n_faces),
                        max_steps=a.max_steps, devices=devices, padding=padding if pad else None, grading=grading,
                        fire_mass=a.fire_mass,
                        callback=progress, timings=timings)[:len(picks)]
    wall = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    # the landscape job's columns, writer and window files (landscape.csv, window_NN.vtu with its
    # point data), so that compare_continuum.py and ParaView read this folder like a job's
    for k, r in enumerate(res):
        r.update(zip(L.ONE_PARTICLE_COLUMNS, map(float, np.asarray(r["centers"]).reshape(-1, 3)[0])),
                 source=f"{src}/window_{picks[k]:02d}.vtu refined")
    io.write_csv(os.path.join(out, "landscape.csv"), res, L.LANDSCAPE_COLUMNS + L.ONE_PARTICLE_COLUMNS + ["source"])
    paraview.save_windows(out, res, b.params, b.terms, slots=np.arange(len(res)))
    print(f"\n| chi* | level {level} chi | level {level} E/8pi kb | level {level + 1} chi | level {level + 1} E/8pi kb "
          f"| status | steps | remeshes | max abs(f.n)/A |")
    print("|---:|---:|---:|---:|---:|---|---:|---:|---:|")
    for k, r in enumerate(res):
        s = rows[picks[k]]
        print(f"| {r['chi_target']:.2f} | {float(s['chi']):.4f} | {float(s['E_total_norm']):.4f} | {r['chi']:.4f} | "
              f"{r['E_total_norm']:.4f} | {r['status']} | {r['steps']} | {r['remeshes']} | "
              f"{r['max_normal_force_density']:.2e} |")
    print(f"\nwall {wall:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items() if v >= 1)}); wrote {out}")


if __name__ == "__main__":
    main()
