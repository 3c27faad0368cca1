"""A level-5 umbrella window started from a converged level-4 window, midpoint-subdivided (issue 19 experiment).

    python benchmarks/landscapes.py --devices cores --radii 0.3 --levels 4 --out runs/landscapes_eq
    python benchmarks/refined_start.py 4 outside        # window index 4 (chi* = 0.5)

Reads runs/landscapes_eq/R0.3_<side>_L4/window_NN.vtu and its CSV row, splits every triangle into
four (new vertices at the edge midpoints), and runs the window in the equilibrium preset at level 5
(remesh at the latest every 40 blocks, 8,000 steps), printing every fifth block.
"""
import csv, time, sys, dataclasses
import numpy as np, jax.numpy as jnp, meshio
import jaxvesicle  # noqa: F401  (float64)
from jaxvesicle import umbrella as U, dynamics as D
t_idx = int(sys.argv[1]) if len(sys.argv) > 1 else 4
side = sys.argv[2] if len(sys.argv) > 2 else "outside"
run = f"runs/landscapes_eq/R0.3_{side}_L4"
rows = list(csv.DictReader(open(f"{run}/landscape.csv")))
r = rows[t_idx]
m = meshio.read(f"{run}/window_{t_idx:02d}.vtu")
x, f = np.asarray(m.points, float), np.asarray(m.cells_dict["triangle"], np.int64)
# midpoint subdivision: one new vertex per edge
e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
uniq, inv = np.unique(e, axis=0, return_inverse=True)
mid = 0.5 * (x[uniq[:, 0]] + x[uniq[:, 1]])
V = len(x); F = len(f)
a, b, c = V + inv[:F], V + inv[F:2 * F], V + inv[2 * F:]
f2 = np.concatenate([np.stack([f[:, 0], a, c], 1), np.stack([a, f[:, 1], b], 1), np.stack([c, b, f[:, 2]], 1),
                     np.stack([a, b, c], 1)]).astype(np.int32)
x2 = np.concatenate([x, mid])
center = np.array([[float(r["center_x"]), float(r["center_y"]), float(r["center_z"])]])
target = float(r["chi_target"])
b0 = U.single_particle_windows([target], radius=0.3, side=side, level=5, start="touching", adhesion_rule="quad4",
                               normal_forces=True, force_mode="autodiff")
assert b0.faces.shape[1] == f2.shape[0] and b0.state.x.shape[1] == x2.shape[0]
st = D.State(x=jnp.asarray(x2[None]), centers=jnp.asarray(center[None]), step=b0.state.step, time=b0.state.time)
b = dataclasses.replace(b0, state=st, faces=f2[None])
t0 = time.time()
def cb(i):
    if i["block"] % 5 == 0:
        print(i["block"], i["status"], np.round(i["chi"], 4), np.round(i["energies"][:, 6] / (8 * np.pi * 0.01), 5),
              np.round(i["max_normal_force_density"], 5), flush=True)
out = U.run_windows(b, route="fire", test="equilibrium", f_tol=1e-3, remesh_every=40, max_steps=8000, callback=cb)[0]
print("L4:", r["chi"], r["E_total_norm"])
print("L5 from L4:", out["status"], out["steps"], out["remeshes"], out["chi"], out["E_total_norm"], out["pre_remesh_energies"],
      f"{time.time() - t0:.0f} s")
