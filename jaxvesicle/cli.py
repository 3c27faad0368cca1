"""The ``jaxvesicle`` command line tool."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_info(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import energies, geometry
    from .mesh import icosphere

    dtype = {"float64": jnp.float64, "float32": jnp.float32}[args.dtype]
    m = icosphere(args.level, args.radius)
    x = jnp.asarray(m.vertices, dtype)
    f = jnp.asarray(m.faces)
    g = jax.jit(geometry.compute_geometry)(x, f)
    eb = energies.bending_from_geometry(g, args.kappa_b)
    out = {
        "level": args.level, "radius": args.radius, "dtype": args.dtype,
        "vertices": m.n_vertices, "faces": m.n_faces,
        "area": float(g.area), "area_exact": float(4 * np.pi * args.radius ** 2),
        "volume": float(g.volume), "volume_exact": float(4 / 3 * np.pi * args.radius ** 3),
        "E_bending_norm": float(eb / energies.energy_norm(args.kappa_b)),
        "H_mean": float(jnp.mean(g.H)), "gauss_bonnet": float(jnp.sum(g.angle_defect) / (4 * np.pi)),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        w = max(len(k) for k in out)
        for k, v in out.items():
            print(f"{k:<{w}}  {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxvesicle", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    pi = sub.add_parser("info", help="geometry report of an icosphere (V, F, area, volume, E_b)")
    pi.add_argument("--level", type=int, default=4, help="icosphere subdivision level (default 4)")
    pi.add_argument("--radius", type=float, default=1.0, help="sphere radius (default 1)")
    pi.add_argument("--kappa-b", type=float, default=0.01, help="bending modulus (default 0.01)")
    pi.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    pi.add_argument("--json", action="store_true", help="print JSON")
    pi.set_defaults(func=_cmd_info)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"jaxvesicle: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
