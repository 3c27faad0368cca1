"""Host remesh cost per pass against the cost of one jitted step block.

Run:  python benchmarks/remesh.py [--levels 4 5] [--block-steps 100] [--repeats 7]
      python benchmarks/remesh.py --averaging   # what one averaging pass does to the shape

For each level it relaxes a prolate (1:1:1.3) vesicle for a few blocks so the
mesh is realistic, then times (medians, after a warm-up; compile time apart):
  * one jitted Euler block of `--block-steps` steps (bending + area), and
  * one host `remesh.regularize` pass (flips, tangential averaging, flips),
    including the device->host->device copies,
and prints the ratio, i.e. the overhead of remeshing every k blocks is
ratio / k. Use it to choose `relax(..., remesh_every=k)`.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import integrators as I
from jaxvesicle import remesh as R


def _cpu():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def averaging_table(level: int = 4) -> None:
    """One vertex-averaging pass of each mode on the 1:1:1.5 ellipsoid: relative change of
    area, volume and bending energy (docs/numerics.md, "Remeshing")."""
    from jaxvesicle import energies
    from jaxvesicle import host_geometry as hg

    m = jv.icosphere(level)
    v, f = m.vertices * np.array([1.0, 1.0, 1.5]), m.faces
    eb = lambda x: float(energies.bending(x, f, 0.01))  # noqa: E731
    print(f"averaging,dA/A,dV/V,dE_b/E_b  (level {level}, 1:1:1.5 ellipsoid, one pass)")
    for mode in ("paper", "tangential"):
        w = R.vertex_averaging(v, f, mode=mode)
        print(f"{mode},{hg.total_area(w, f) / hg.total_area(v, f) - 1:+.1e},"
              f"{hg.enclosed_volume(w, f) / hg.enclosed_volume(v, f) - 1:+.1e},{eb(w) / eb(v) - 1:+.1e}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--block-steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--averaging", action="store_true", help="only the averaging table (shape change of one pass)")
    a = ap.parse_args(argv)
    if a.averaging:
        averaging_table()
        return
    import os
    print(f"CPU: {_cpu()}  cores: {os.cpu_count()}  jax {jax.__version__}  backend {jax.default_backend()}")
    print()
    print("| level | V | compile_s | block_ms (%d steps) | step_ms | remesh_ms | remesh/block |" % a.block_steps)
    print("|---:|---:|---:|---:|---:|---:|---:|")
    t = D.Terms(bending=True, area=True)
    p = D.make_params(dt=0.005)
    for level in a.levels:
        m = jv.icosphere(level)
        s = D.init_state(m.vertices * np.array([1.0, 1.0, 1.3]))
        f = jnp.asarray(m.faces)
        t0 = time.perf_counter()
        s, _ = I.run_block(s, f, p, integrator=I.EULER, n_steps=a.block_steps, terms=t)
        jax.block_until_ready(s.x)
        compile_s = time.perf_counter() - t0
        blocks, rem = [], []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            s, _ = I.run_block(s, f, p, integrator=I.EULER, n_steps=a.block_steps, terms=t)
            jax.block_until_ready(s.x)
            blocks.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            x, ff, _ = R.regularize(np.asarray(s.x), np.asarray(f))
            s = D.State(x=jnp.asarray(x), centers=s.centers, step=s.step, time=s.time)
            f = jnp.asarray(ff)
            jax.block_until_ready(s.x)
            rem.append(time.perf_counter() - t0)
        b, r = statistics.median(blocks), statistics.median(rem)
        print(f"| {level} | {m.n_vertices} | {compile_s:.2f} | {1e3 * b:.1f} | {1e3 * b / a.block_steps:.3f} "
              f"| {1e3 * r:.1f} | {r / b:.2f} |")


if __name__ == "__main__":
    main()
