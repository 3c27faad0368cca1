"""The ``jaxvesicle`` command line tool."""

from __future__ import annotations

import argparse
import dataclasses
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


def _progress(quiet: bool, total: int, desc: str):
    """A tqdm progress bar over steps (or a no-op when quiet)."""
    if quiet:
        return None, (lambda row: None)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True, file=sys.stderr)

    def cb(row):
        bar.update(row["step"] - bar.n)
        bar.set_postfix(_postfix(row), refresh=False)

    return bar, cb


def _postfix(row: dict) -> dict:
    """Progress-bar fields of a history row: stage, block, time, E_b, v, max normal force, chi, distance."""
    post = {"stage": row["stage"]} if "stage" in row else {}
    post.update({"block": row["block"], "t": f"{row['time']:.4g}", "E_b/8pi kb": f"{row['E_bending_norm']:.4f}",
                 "v": f"{row['reduced_volume']:.4f}", "|f.n|/A": f"{row['max_normal_force_density']:.2e}"})
    for k in row:
        if k.startswith("chi_") and k != "chi_target_eff":
            post[k] = f"{row[k]:.3f}"
    if "distance" in row:
        post["d"] = f"{row['distance']:.3f}"
    return post


def _relax_config(args):
    """The `config.RelaxConfig` of the command line (options not given take its defaults)."""
    from .config import RelaxConfig

    names = [f.name for f in dataclasses.fields(RelaxConfig)]
    return RelaxConfig(**{k: getattr(args, k) for k in names if getattr(args, k, None) is not None})


def _cmd_relax(args) -> int:
    import os
    import time

    import jax.numpy as jnp
    import numpy as np

    from . import driver, energies, io
    from .config import RELAX_STARTS
    from .mesh import Mesh, load, save

    cfg = _relax_config(args)
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[cfg.dtype]
    start = cfg.start if cfg.start in RELAX_STARTS else load(cfg.start)
    os.makedirs(args.out, exist_ok=True)
    bar, cb = _progress(args.quiet, cfg.max_steps, "relax")
    kb = cfg.kappa_b

    def callback(row):
        row["E_bending_norm"] = row["E_bending"] / float(energies.energy_norm(kb))
        cb(row)

    t0 = time.perf_counter()
    try:
        res = driver.reduced_volume_vesicle(
            cfg.reduced_volume, level=cfg.level, start=start, kappa_b=kb, kappa_a=cfg.kappa_a,
            kappa_v=cfg.kappa_v, route=cfg.route, force_mode=cfg.force_mode, dt=cfg.dt,
            max_steps=cfg.max_steps, dtype=dtype, callback=callback)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    last = res.last
    x = np.asarray(res.state.x, dtype=np.float64)
    summary = {
        "reduced_volume": last["reduced_volume"], "reduced_volume_target": cfg.reduced_volume,
        "E_bending_norm": last["E_bending"] / float(energies.energy_norm(kb)),
        "E_total": last["E_total"], "E_bending": last["E_bending"], "E_area": last["E_area"],
        "E_volume": last["E_volume"], "area": last["area"], "volume": last["volume"],
        "steps": last["step"], "time": last["time"], "converged": res.converged,
        "wall_time_s": wall, "compile_s": res.compile_s, "min_angle_deg": last["min_angle_deg"],
        "max_edge_ratio": last["max_edge_ratio"], "level": cfg.level,
        "start": cfg.start, "route": cfg.route, "force_mode": cfg.force_mode, "dtype": cfg.dtype,
        "kappa_b": kb, "kappa_a": cfg.kappa_a, "kappa_v": cfg.kappa_v, "dt": cfg.dt,
        "max_normal_force_density": last["max_normal_force_density"],
        "energy_rate": last["energy_rate"],
    }
    save(Mesh(x, res.faces), os.path.join(args.out, "final.vtu"))
    io.write_json(os.path.join(args.out, "summary.json"), summary)
    if not args.quiet:
        print(json.dumps({k: summary[k] for k in ("reduced_volume", "E_bending_norm", "steps",
                                                  "converged", "wall_time_s")}, indent=2))
    return 0


def _cmd_landscape(args) -> int:
    import os

    import jax

    from . import io, landscape, umbrella
    from .config import LandscapeConfig

    opts = {k: getattr(args, k) for k in landscape.DEFAULTS if getattr(args, k, None) is not None}
    if args.resume:  # options given with --resume must be the stored ones
        io.check_resume(os.path.join(args.out, "run.h5"), "landscape", opts)
        config = None
    else:
        config = LandscapeConfig(**opts)  # every option checked before anything is built
    devices = {"cores": umbrella.cpu_core_devices, "all": jax.devices, "one": lambda: None,
               "auto": umbrella.auto_devices}[args.devices]()
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc="landscape", unit="block", dynamic_ncols=True, file=sys.stderr)

    def progress(info):
        if bar is None:
            return
        import numpy as np

        bar.update(1)
        running = sum(s == "running" for s in info["status"])
        bar.set_postfix({"block": info["block"], "step": int(np.max(info["step"])), "running": running,
                         "max|f.n|/A": f"{float(np.max(info['max_normal_force_density'])):.2g}",
                         "chi": " ".join(f"{c:.2f}" for c in info["chi"])}, refresh=False)

    try:
        rows = landscape.run_landscape(args.out, config, resume=args.resume, devices=devices, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        print(f"{'chi*':>6} {'chi':>7} {'E_tot/8pikb':>12} {'E_b/8pikb':>10}  status")
        for r in rows:
            print(f"{r['chi_target']:6.3f} {r['chi']:7.4f} {r['E_total_norm']:12.4f} "
                  f"{r['E_bending_norm']:10.4f}  {r['status']}")
        from collections import Counter

        from .engine import Status, WindowStatus

        kinds = Counter(WindowStatus.parse(r["status"]).kind for r in rows)
        print(", ".join(f"{n} {k.value}" for k, n in kinds.items()) + f" (of {len(rows)} windows)")
        stalled = kinds[Status.STALLED]
        if stalled:
            print(f"{stalled} of {len(rows)} windows stalled: FIRE's step collapsed (at a contact line the "
                  f"force field is discontinuous), so their energies are constrained states, not equilibria "
                  f"(docs/numerics.md: \"FIRE stalls at the contact line\")")
        print(f"wrote {args.out}/landscape.csv, landscape.png, window_*.vtu, run.h5")
    return 0


def _cmd_scenes(args) -> int:
    from .scenes import SCENE_DIR, shipped_scenes

    sc = shipped_scenes()
    w = max(len(n) for n in sc)
    for name, desc in sc.items():
        print(f"{name:<{w}}  {desc}")
    if not args.quiet:
        print(f"\n{len(sc)} scenes in {SCENE_DIR}; run one with `jaxvesicle run NAME --out DIR`")
    return 0


def _cmd_run(args) -> int:
    import os

    from . import scenes

    if args.resume:
        scene = None
        out = args.out
        if out is None:
            raise ValueError("--resume needs --out DIR (the folder of the interrupted run)")
        if args.level is not None or args.max_time is not None:
            raise ValueError("--resume continues the stored scene: drop --level and --max-time")
    else:
        scene = scenes.load_scene(args.scene)
        if args.level is not None:
            scene = scene.with_level(args.level)
        if args.max_time is not None:
            scene = scene.with_max_time(args.max_time)
        out = args.out or os.path.join("runs", scene.name)
    bar, progress = _progress(args.quiet, None, "run")

    try:
        summary = scenes.run_scene(scene if scene is not None else args.scene, out, resume=args.resume,
                                   progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        keys = ("chi", "distance", "E_bending_norm", "E_total_norm", "reduced_volume", "converged", "stages",
                "equilibrium")
        print(json.dumps({k: summary[k] for k in keys}, indent=2))
        print(f"wrote {out}/timeseries.csv, summary.json, final.vtu, snapshots/, run.h5")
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

    from .config import DTYPES, RelaxConfig
    from .forces import FORCE_MODES
    from .energies import ADHESION_RULES
    from .integrators import PARTICLE_ROUTES, ROUTES

    RD = {f.name: f.default for f in dataclasses.fields(RelaxConfig)}  # option not given: RelaxConfig's default
    pr = sub.add_parser("relax", help="relax a particle-free vesicle at a reduced volume")
    pr.add_argument("--reduced-volume", type=float, required=True,
                    help="target reduced volume v = 6 sqrt(pi) V / A^1.5 in (0, 1]")
    pr.add_argument("--level", type=int, help=f"icosphere level (default {RD['level']})")
    pr.add_argument("--from", dest="start",
                    help="start shape: sphere, prolate, oblate (default) or a mesh file")
    pr.add_argument("--out", default="runs/relax", help="output folder (default runs/relax)")
    pr.add_argument("--route", choices=list(ROUTES),
                    help="fire (fast equilibrium, default), precond (smoothed gradient flow: the same "
                         "equilibrium at a larger dt) or euler (the paper's dynamics)")
    pr.add_argument("--force-mode", choices=list(FORCE_MODES))
    pr.add_argument("--dtype", choices=list(DTYPES))
    pr.add_argument("--kappa-b", type=float)
    pr.add_argument("--kappa-a", type=float, help="area modulus (Table 1: 1.0)")
    pr.add_argument("--kappa-v", type=float,
                    help="volume modulus (default 2.0 when v < 1, as in the paper)")
    pr.add_argument("--dt", type=float,
                    help="time step (default: 0.01 for euler and fire, Table 1; 0.05 for precond)")
    pr.add_argument("--max-steps", type=int)
    pr.add_argument("--quiet", action="store_true", help="no progress bar")
    pr.set_defaults(func=_cmd_relax)

    from .landscape import DEFAULTS as LD

    pl = sub.add_parser("landscape", help="umbrella windows over chi: the energy landscape (Fig. 3)")
    pl.add_argument("--radius", type=float, help=f"particle radius R_p (default {LD['radius']})")
    pl.add_argument("--side", choices=["outside", "inside"], help="particle outside (C_r > 0) or inside")
    pl.add_argument("--particles", type=int, choices=[1, 2],
                    help="1 (default) or 2: two particles with the same target (Figs. 4-5; adds "
                         "the column distance)")
    pl.add_argument("--particle-frame", dest="particle_frame", choices=["body", "space"],
                    help="two particles: body (held at their start, 90 degrees apart: a constrained "
                         "equilibrium; equilibrium preset's default) or space (free, with excluded volume: "
                         "the paper's; paper preset's default)")
    pl.add_argument("--level", type=int, help=f"icosphere level (default {LD['level']})")
    pl.add_argument("--targets", help="chi* list '0.1,0.5' or range 'start:stop:step' "
                                      f"(default {LD['targets']})")
    pl.add_argument("--dtype", choices=["float64", "float32"])
    pl.add_argument("--preset", choices=["equilibrium", "paper"],
                    help="equilibrium (default): normal forces, triangle-quadrature adhesion, exact gradient, "
                         "FIRE, converged = |f.n|/A < f-tol and the pre-remesh energy flat over two remeshes; "
                         "paper: vertex Morse (eq. 14), full 3-D analytic forces, forward Euler, energy-rate "
                         "test (the paper's dynamics, not an equilibrium). The options below default to the "
                         "preset's")
    pl.add_argument("--adhesion", choices=list(ADHESION_RULES),
                    help="vertex (eq. 14) or quadN: each triangle by an N-point rule (equilibrium: quad4)")
    pl.add_argument("--forces", choices=["normal", "full"],
                    help="membrane forces projected on the vertex normals, or full 3-D (paper)")
    pl.add_argument("--test", choices=["equilibrium", "rate"], help="the convergence test")
    pl.add_argument("--f-tol", type=float,
                    help="normal force density max|f.n|/A of a converged window (equilibrium: 1e-3)")
    pl.add_argument("--force-mode", choices=["analytic", "autodiff"],
                    help="analytic (eqs. 8-16) or autodiff (exact gradient; equilibrium preset)")
    pl.add_argument("--route", choices=list(PARTICLE_ROUTES), help="fire (equilibrium) or euler (paper)")
    pl.add_argument("--max-steps", type=int, help=f"step budget per window (default {LD['max_steps']})")
    pl.add_argument("--block-steps", type=int, help="steps per jitted block (default 100)")
    pl.add_argument("--remesh-every", type=int, help="blocks between remeshes (rate test; paper: 5), or the most "
                                                     "blocks a window goes unrelaxed (equilibrium: 10 up to level 4, x4 per "
                                                     "level above)")
    pl.add_argument("--k-chi", type=float, help=f"umbrella stiffness (default {LD['k_chi']})")
    pl.add_argument("--e-tol", type=float, help="energy-rate tolerance (default 1e-4)")
    pl.add_argument("--ramp", type=float, help="largest change of a window's effective target per block "
                                               "(default: 0.1 for fire, 0.02 for euler)")
    pl.add_argument("--kappa-a", type=float, help="area modulus kappa_a (default 1.0, Table 1)")
    pl.add_argument("--dt", type=float, help="time step (default 0.01, Table 1; FIRE starts there)")
    pl.add_argument("--start", choices=["touching", "wrapped"],
                    help="wrapped (default, one particle): each window starts wrapped to its chi*; touching: "
                         "the unit sphere touching the particle, the bias wraps it (docs/landscapes_paper_discretisation.md)")
    pl.add_argument("--repair-inverted", action="store_true", default=None,
                    help="remesh a window whose block ended with inverted triangles and go on if that "
                         "repairs them (default: the window stops; docs/numerics.md)")
    pl.add_argument("--out", default="runs/landscape", help="output folder (default runs/landscape)")
    pl.add_argument("--resume", action="store_true", help="continue the run in --out from run.h5")
    pl.add_argument("--devices", choices=["auto", "one", "all", "cores"], default="auto",
                    help="shard the windows over one CPU device per core ('cores'), all JAX devices "
                         "('all') or none ('one'); 'auto' (default): 'cores' on the CPU, one device on "
                         "an accelerator (the default job: 100 s against 154 s on one device, 2-core CPU)")
    pl.add_argument("--quiet", action="store_true")
    pl.set_defaults(func=_cmd_landscape)

    prun = sub.add_parser("run", help="run a scene file or a shipped scene (see `jaxvesicle scenes`)")
    prun.add_argument("scene", help="a scene file (TOML) or the name of a shipped scene")
    prun.add_argument("--out", help="output folder (default runs/<scene name>)")
    prun.add_argument("--level", type=int, help="override the icosphere level of the scene")
    prun.add_argument("--max-time", type=float,
                      help="override every stage's time budget (time units; dt = 0.01 per step)")
    prun.add_argument("--resume", action="store_true", help="continue the run in --out from run.h5")
    prun.add_argument("--quiet", action="store_true", help="no progress bar")
    prun.set_defaults(func=_cmd_run)

    psc = sub.add_parser("scenes", help="list the shipped scenes, one line each")
    psc.add_argument("--quiet", action="store_true", help="names and descriptions only")
    psc.set_defaults(func=_cmd_scenes)
    return p


class _Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised in the main thread so that the same cleanup runs for both."""

    def __init__(self, signum):
        super().__init__(f"signal {signum}")
        self.signum = signum


_SIGNAL = {"signum": None, "handled": False}


def _on_signal(signum, frame):
    # Python prints and swallows an exception raised while a weakref or __del__
    # callback runs (seen: the run then finished with status 0), so while the
    # interrupt is pending it is raised again every 0.5 s (SIGALRM) until main sees it.
    import signal

    if _SIGNAL["handled"]:
        return
    if signum != getattr(signal, "SIGALRM", None):
        _SIGNAL["signum"] = _SIGNAL["signum"] or signum
        if hasattr(signal, "setitimer"):
            signal.setitimer(signal.ITIMER_REAL, 0.5, 0.5)
    if _SIGNAL["signum"] is not None:
        raise _Interrupted(_SIGNAL["signum"])


def main(argv=None) -> int:
    """Run the command line; exit status 0 ok, 2 bad input, 3 a run diverged, 130 SIGINT, 143 SIGTERM."""
    import signal
    import threading

    args = build_parser().parse_args(argv)
    old = {}
    if threading.current_thread() is threading.main_thread():  # signal handlers: main thread only
        _SIGNAL.update(signum=None, handled=False)
        for name in ("SIGINT", "SIGTERM", "SIGALRM"):
            if hasattr(signal, name):
                old[name] = signal.signal(getattr(signal, name), _on_signal)
    from .driver import DivergenceError

    try:
        return args.func(args)
    except DivergenceError as err:  # a run that diverged: its message says where and what to change
        print(f"jaxvesicle: {err}", file=sys.stderr)
        return 3
    except ValueError as err:
        print(f"jaxvesicle: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _SIGNAL["handled"] = True
        term = _SIGNAL["signum"] == getattr(signal, "SIGTERM", None)
        if hasattr(args, "resume"):
            how = (f"every completed block is in {args.out}/run.h5 (written atomically); "
                   f"resume with --resume --out {args.out}")
        else:
            how = "this command keeps no checkpoint; run it again"
        print(f"jaxvesicle: interrupted ({'SIGTERM' if term else 'SIGINT'}): {how}", file=sys.stderr)
        return 143 if term else 130
    finally:
        _SIGNAL["handled"] = True
        if hasattr(signal, "setitimer") and old:
            signal.setitimer(signal.ITIMER_REAL, 0)
        for name, h in old.items():
            signal.signal(getattr(signal, name), h)


if __name__ == "__main__":
    sys.exit(main())
