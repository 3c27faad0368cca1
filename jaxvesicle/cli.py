"""The ``jaxvesicle`` command line tool."""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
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


COMPILING = "compiling the first block"
"""What a progress bar's postfix says until the first block has run (it compiles the jitted step)."""


def _bar(total: int | None, desc: str, unit: str = "step"):
    """A tqdm bar on stderr: with a ``total`` it shows the fraction and an ETA; until its first
    update it says `COMPILING`."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)
    bar.set_postfix_str(COMPILING)
    return bar


def _progress(quiet: bool, total: int | None, desc: str, equilibrium_total: int | None = None):
    """A tqdm progress bar over steps (or a no-op when quiet); ``total``: the step budget (None:
    unknown, no ETA). The first row of a scene's equilibrium check (``stage_name ==
    "equilibrium"``, whose steps start at 0) restarts the bar with ``equilibrium_total``."""
    if quiet:
        return None, (lambda row: None)
    bar = _bar(total, desc)
    seen = {"equilibrium": False}

    def cb(row):
        if row.get("stage_name") == "equilibrium" and not seen["equilibrium"]:
            seen["equilibrium"] = True
            bar.reset(total=equilibrium_total)
            bar.set_description(f"{desc}: equilibrium check")
        bar.set_postfix(_postfix(row), refresh=False)
        bar.update(row["step"] - bar.n)

    return bar, cb


def _postfix(row: dict) -> dict:
    """Progress-bar fields of a history row: stage, block, time, E_total, E_b, v (and its target),
    max normal force, chi, distance."""
    post = {"stage": row["stage"]} if "stage" in row else {}
    post.update({"block": row["block"], "t": f"{row['time']:.4g}", "E": f"{row['E_total']:.5g}",
                 "E_b/8pi kb": f"{row['E_bending_norm']:.4f}", "v": f"{row['reduced_volume']:.4f}"})
    if "v_target" in row:
        post["v"] += f" (target {row['v_target']:g})"
    post["|f.n|/A"] = f"{row['max_normal_force_density']:.2e}"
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


def _mesh_level(n_vertices: int, n_faces: int) -> int | None:
    """The icosphere level of a mesh of these counts (20 4^L faces, 10 4^L + 2 vertices), or None."""
    level = round(math.log(max(n_faces, 1) / 20, 4)) if n_faces >= 20 else -1
    return level if level >= 0 and n_faces == 20 * 4 ** level and n_vertices == 10 * 4 ** level + 2 else None


def _relax_start(cfg):
    """``(start, info)``: a named start, or the mesh file of ``--from`` read and scaled to the
    model's unit vesicle (area 4 pi, R_v = 1: the units of the moduli, dt and the presets) with
    ``info`` the scale applied; its dt checked against its mean edge."""
    import numpy as np

    from .checks import check_dt
    from .config import RELAX_STARTS
    from .host_geometry import total_area
    from .mesh import Mesh, edges_of, load

    if cfg.start in RELAX_STARTS:
        return cfg.start, {"level": cfg.level, "mesh_scale": 1.0}
    m = load(cfg.start)
    x = np.asarray(m.vertices, np.float64)
    area = float(total_area(x, m.faces))
    scale = math.sqrt(4.0 * math.pi / area)
    x = x * scale
    e = edges_of(m.faces)
    check_dt(cfg.dt, route=cfg.route, mean_edge=float(np.mean(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1))),
             kappa_b=cfg.kappa_b, where=f" (--from {cfg.start}, scaled to area 4 pi)")
    if abs(scale - 1.0) > 1e-9:
        print(f"jaxvesicle: --from {cfg.start}: its area {area:.6g} is scaled to the model's unit vesicle (area "
              f"4 pi, R_v = 1: the units of the moduli and dt) by a factor {scale:.6g}; final.vtu and summary.json "
              f"are in these units (summary.json: mesh_scale)", file=sys.stderr)
    return Mesh(x, m.faces), {"level": _mesh_level(m.n_vertices, m.n_faces), "mesh": cfg.start,
                              "mesh_area": area, "mesh_scale": scale}


def _cmd_relax(args) -> int:
    import os
    import time

    import jax.numpy as jnp
    import numpy as np

    from . import driver, energies, io, paraview

    cfg = _relax_config(args)
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[cfg.dtype]
    start, start_info = _relax_start(cfg)
    os.makedirs(args.out, exist_ok=True)
    bar, cb = _progress(args.quiet, cfg.max_steps, "relax")
    kb = cfg.kappa_b

    def callback(row):
        row["E_bending_norm"] = row["E_bending"] / float(energies.energy_norm(kb))
        cb({**row, "v_target": cfg.reduced_volume})

    t0 = time.perf_counter()
    try:
        res = driver.reduced_volume_vesicle(
            cfg.reduced_volume, level=cfg.level, start=start, kappa_b=kb, kappa_a=cfg.kappa_a,
            kappa_v=cfg.kappa_v, route=cfg.route, force_mode=cfg.force_mode, dt=cfg.dt,
            max_steps=cfg.max_steps, block_steps=cfg.block_steps, dtype=dtype, callback=callback)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    last = res.last
    x = np.asarray(res.state.x, dtype=np.float64)
    summary = {
        "reduced_volume": last["reduced_volume"], "reduced_volume_target": cfg.reduced_volume,
        "reduced_volume_error": last["reduced_volume"] / cfg.reduced_volume - 1.0, "preset": cfg.preset,
        "E_bending_norm": last["E_bending"] / float(energies.energy_norm(kb)),
        "E_total": last["E_total"], "E_bending": last["E_bending"], "E_area": last["E_area"],
        "E_volume": last["E_volume"], "area": last["area"], "volume": last["volume"],
        "steps": last["step"], "time": last["time"], "converged": res.converged,
        "wall_time_s": wall, "compile_s": res.compile_s, "min_angle_deg": last["min_angle_deg"],
        "max_edge_ratio": last["max_edge_ratio"], **start_info,
        "vertices": int(x.shape[0]), "faces": int(np.asarray(res.faces).shape[0]), "start": cfg.start,
        "route": cfg.route, "force_mode": cfg.force_mode, "dtype": cfg.dtype,
        "kappa_b": kb, "kappa_a": cfg.kappa_a, "kappa_v": cfg.kappa_v, "dt": cfg.dt,
        "max_normal_force_density": last["max_normal_force_density"],
        "energy_rate": last["energy_rate"],
    }
    model = driver.reduced_volume_model(cfg.reduced_volume, kappa_b=kb, kappa_a=cfg.kappa_a, kappa_v=cfg.kappa_v,
                                        force_mode=cfg.force_mode, dt=cfg.dt, dtype=dtype)
    paraview.save_membrane(os.path.join(args.out, "final.vtu"), x, res.faces, model=model)
    io.write_json(os.path.join(args.out, "summary.json"), summary)
    if not args.quiet:
        print(json.dumps({k: summary[k] for k in ("reduced_volume", "reduced_volume_target", "E_bending_norm",
                                                  "steps", "converged", "wall_time_s")}, indent=2))
        print(f"reached v = {summary['reduced_volume']:.5f}, target {cfg.reduced_volume:g} "
              f"({100 * summary['reduced_volume_error']:+.2f}%; preset {cfg.preset}: kappa_a = {cfg.kappa_a:g}, "
              f"kappa_v = {cfg.kappa_v:g})")
    return 0


def _relax_in_folder(args) -> int:
    """`_cmd_relax` in its --out opened by `runfolder.run_folder` (its options checked first): a
    folder that holds a run is refused without --overwrite, and it is locked while relax runs."""
    from .config import RELAX_STARTS
    from .mesh import check_mesh_file
    from .runfolder import run_folder

    cfg = _relax_config(args)
    if cfg.start not in RELAX_STARTS:
        check_mesh_file(cfg.start)  # its format and size, before the folder is made
        if args.level is not None:
            raise ValueError(f"--level {args.level} sets the icosphere of the named starts; --from {cfg.start} is a "
                             f"mesh with its own resolution. Fix: drop --level (or remesh the file)")
    with run_folder(args.out, overwrite=args.overwrite, resumable=False):
        return _cmd_relax(args)


def _landscape_postfix(info: dict) -> dict:
    """Progress-bar fields of a landscape block report (`umbrella.run_windows`' ``callback``, in
    target order): block, windows converged of all, still running, the largest normal force
    density, each window's chi and E_total / 8 pi kappa_b."""
    import numpy as np

    from .dynamics import ENERGY_NAMES, make_params
    from .energies import energy_norm

    status = [s.partition(":")[0] for s in info["status"]]
    norm = float(energy_norm(make_params().kappa_b))  # the windows' kappa_b: Table 1's
    e = np.asarray(info["energies"])[:, ENERGY_NAMES.index("E_total")] / norm
    return {"block": info["block"], "converged": f"{status.count('converged')}/{len(status)}",
            "running": status.count("running"),
            "max|f.n|/A": f"{float(np.max(info['max_normal_force_density'])):.2g}",
            "chi": " ".join(f"{c:.2f}" for c in info["chi"]),
            "E_tot/8pi kb": " ".join(f"{v:.3f}" for v in e)}


def _cmd_landscape(args) -> int:
    import os

    import jax

    from . import io, landscape, runfolder, umbrella
    from .config import LandscapeConfig

    opts = {k: getattr(args, k) for k in landscape.DEFAULTS if getattr(args, k, None) is not None}
    runfolder.check_start(args.resume, args.overwrite)
    runfolder.check_out(args.out)
    if args.resume:  # options given with --resume must be the stored ones
        stored = io.check_resume(os.path.join(args.out, "run.h5"), "landscape", opts,
                                 predates=landscape.OPTIONS_PREDATED)["options"]
        config = None
    else:
        config = LandscapeConfig(**opts)  # every option checked before anything is built
        stored = dataclasses.asdict(config)
    devices = {"cores": umbrella.cpu_core_devices, "all": jax.devices, "one": lambda: None,
               "auto": umbrella.auto_devices}[args.devices]()
    # the bar counts the steps of the furthest window against the per-window budget (the
    # windows run side by side in one batch), so its ETA is that of the step budget
    bars = {"bar": None if args.quiet else _bar(stored["max_steps"], "landscape"), "thermal": False}

    def progress(info):
        bar = bars["bar"]
        if bar is None:
            return
        import numpy as np

        if info.get("stage") == "thermal":   # the sampling stage: a bar of its own steps
            if not bars["thermal"]:
                bar.close()
                bar = bars["bar"] = _bar(stored.get("equilibrate_steps", 0) + stored.get("sample_steps", 0),
                                         f"sampling at kT = {stored.get('temperature', 0.0):g}")
                bars["thermal"] = True
            status = [s.partition(":")[0] for s in info["status"]]
            bar.set_postfix({"block": info["block"], "diverged": status.count("diverged"),
                             "chi": " ".join(f"{c:.3f}" for c in info["chi"])}, refresh=False)
        else:
            bar.set_postfix(_landscape_postfix(info), refresh=False)
        bar.update(int(np.max(info["step"])) - bar.n)

    try:
        rows = landscape.run_landscape(args.out, config, resume=args.resume, overwrite=args.overwrite,
                                       devices=devices, progress=progress)
    finally:
        if bars["bar"] is not None:
            bars["bar"].close()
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
        print(f"wrote {args.out}/landscape.csv, landscape.json, landscape.png, window_*.vtu, windows.pvd, run.h5")
        if stored.get("temperature", 0.0) > 0:
            _print_free_energy(args.out)
    return 0


def _cmd_sweep(args) -> int:
    from . import cache, sweep
    from .landscape import DEFAULTS

    grid = {a: getattr(args, a) for a in sweep.SWEEP_AXES if getattr(args, a, None) is not None}
    options = {k: getattr(args, k) for k in DEFAULTS
               if k not in sweep.SWEEP_AXES and getattr(args, k, None) is not None}
    say = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    summary = sweep.run_sweep(args.out, grid, options, scheduler=args.scheduler, workers=args.workers,
                              devices=args.devices, overwrite=args.overwrite, connect_timeout=args.scheduler_timeout,
                              progress=say, cache_dir=cache.enabled())
    if not args.quiet:
        w = max(len(t["task"]) for t in summary["tasks"])
        print(f"{'task':<{w}}  {'action':<8} {'converged':>9} {'wall_s':>7}")
        for t in summary["tasks"]:
            conv = "" if t["windows"] is None else f"{t['converged']}/{t['windows']}"
            wall = "" if t["wall_s"] is None else f"{t['wall_s']:.0f}"
            print(f"{t['task']:<{w}}  {t['action']:<8} {conv:>9} {wall:>7}")
        print(f"wrote {args.out}/sweep.csv ({summary['rows']} rows), sweep.json, sweep.png; one folder per task")
    for t in summary["tasks"]:
        if t["action"] == "failed":
            print(f"jaxvesicle: sweep task {t['task']} failed: {t['error']}; rerun the same command to retry it "
                  f"(finished tasks are skipped)", file=sys.stderr)
    return 5 if summary["failed"] else 0


def _print_free_energy(out: str) -> None:
    """The thermal stage's tables, as the landscape job wrote them (free_energy.csv, thermal_windows.csv)."""
    import csv
    import os

    with open(os.path.join(out, "thermal_windows.csv")) as fh:
        wrows = list(csv.DictReader(fh))
    print(f"{'chi*':>6} {'<chi>':>7} {'sd':>7} {'n':>6} {'tau':>8} {'ess':>7}  status")
    for r in wrows:
        print(f"{float(r['chi_target']):6.3f} {float(r['chi_mean']):7.4f} {float(r['chi_std']):7.4f} "
              f"{int(r['n_samples']):6d} {float(r['tau']):8.3g} {float(r['ess']):7.1f}  {r['status']}")
    with open(os.path.join(out, "free_energy.csv")) as fh:
        frows = list(csv.DictReader(fh))
    dmax = max((float(r["dF"]) / float(r["F"]) * float(r["F_norm"]) if float(r["F"]) else 0.0) for r in frows)
    print(f"F(chi): {len(frows)} bins, chi {float(frows[0]['chi']):.3f} .. {float(frows[-1]['chi']):.3f}, "
          f"largest dF / 8 pi kappa_b = {dmax:.3g}")
    print(f"wrote {out}/free_energy.csv, thermal_windows.csv, free_energy.png (samples in run.h5: "
          "state/thermal_samples)")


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

    from . import runfolder, scenes

    runfolder.check_start(args.resume, args.overwrite)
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
        out = args.out or runfolder.default_out(scene.name)  # a scene's name never leaves runs/
    args.out = out  # the folder an interrupt names to resume from
    movie_path = None
    if args.movie is not None:
        from .movie import check_movie_path

        movie_path = os.path.join(out, f"snapshots.{args.movie}")
        check_movie_path(movie_path)  # an MP4 without ffmpeg is refused before the run
    # the bar's total: the stages' step budgets (a stage that converges early ends below it; a
    # resumed run's scene is read only later, so its bar has no total)
    total = sum(st.max_steps for st in scene.stages) if scene is not None else None
    eq_total = scene.output["equilibrium_max_steps"] if scene is not None else None
    bar, progress = _progress(args.quiet, total, "run", equilibrium_total=eq_total)

    try:
        summary = scenes.run_scene(scene if scene is not None else args.scene, out, resume=args.resume,
                                   overwrite=args.overwrite, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        keys = ("chi", "distance", "E_bending_norm", "E_total_norm", "reduced_volume", "converged", "stages",
                "equilibrium")
        print(json.dumps({k: summary[k] for k in keys}, indent=2))
        print(f"wrote {out}/timeseries.csv, timeseries.json, summary.json, final.vtu, snapshots/, "
              f"snapshots.pvd, run.h5")
    if movie_path is not None:
        from .movie import frames_from_run, write_movie

        n = write_movie(frames_from_run(os.path.join(out, "run.h5")), movie_path)
        if not args.quiet:
            print(f"wrote {movie_path} ({n} frames)")
    return _run_exit_status(summary, out)


def _run_exit_status(summary: dict, out: str) -> int:
    """3 with a line on stderr for each stage that failed (diverged, or stopped with two particles in
    contact through the membrane), else 0. An equilibrium check that failed after stages that all
    ran is reported on stderr too, but the scene's own result stands (0)."""
    from .engine import WindowStatus

    failed = [(i, st) for i, st in enumerate(summary["stages"])
              if st["status"] != "not run" and WindowStatus.parse(st["status"]).failed]
    for i, st in failed:
        print(f"jaxvesicle: stage {i + 1} ({st['name']}) {st['status']}; the outputs in {out} hold the run up "
              f"to its last good state", file=sys.stderr)
    eq = summary.get("equilibrium")
    if eq is not None and WindowStatus.parse(eq["status"]).failed:
        print(f"jaxvesicle: the equilibrium check of the end state {eq['status']} (summary.json: equilibrium); "
              f"the scene's stages ran", file=sys.stderr)
    return 3 if failed else 0


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with every option's default: argparse's ``(default: X)`` appended where the help
    text does not state the default itself (``default ...``); a flag reads ``(default: off)``. An
    option whose default is resolved later (None: a preset's, a route's) says so in its text."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is argparse.SUPPRESS or not action.option_strings:
            return text
        if action.nargs == 0:  # a flag
            return f"{text} (default: {'on' if action.default else 'off'})"
        if action.default is None:
            raise ValueError(f"{action.option_strings[0]}: its help must say what the default is")
        return f"{text} (default: %(default)s)"


def _version() -> str:
    from . import __version__

    return __version__


_OVERWRITE_HELP = ("start over in an --out that holds a run: its files are removed first (without it such "
                   "a folder is refused)")


def _cache_options(parser) -> None:
    """``--no-cache`` and ``--cache-dir`` (the user cache of compiled programs and starts, `cache`)."""
    parser.add_argument("--no-cache", action="store_true",
                        help="do not read or write the user cache of compiled programs and window starts "
                             "(each run then compiles again; results are the same)")
    parser.add_argument("--cache-dir", default=None, metavar="DIR",
                        help="the user cache folder (default: $JAXVESICLE_CACHE_DIR, else "
                             "$XDG_CACHE_HOME/jaxvesicle, else ~/.cache/jaxvesicle)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``jaxvesicle`` command. Units are the model's reduced units
    (lengths in R_v = 1, energies in the units of the moduli, time in the units of dt)."""
    fmt = HelpFormatter
    p = argparse.ArgumentParser(prog="jaxvesicle", description=__doc__, formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}",
                   help="print the package version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    pi = sub.add_parser("info", help="geometry report of an icosphere (V, F, area, volume, E_b)", formatter_class=fmt)
    pi.add_argument("--level", type=int, default=4, help="icosphere subdivision level")
    pi.add_argument("--radius", type=float, default=1.0, help="sphere radius [length]")
    pi.add_argument("--kappa-b", type=float, default=0.01, help="bending modulus [energy]")
    pi.add_argument("--dtype", choices=["float64", "float32"], default="float64", help="float dtype")
    pi.add_argument("--json", action="store_true", help="print JSON")
    _cache_options(pi)
    pi.set_defaults(func=_cmd_info)

    from .config import DTYPES, RELAX_DEFAULT_DT, RELAX_PRESETS, SAMPLE_FLIPS, RelaxConfig
    from .forces import FORCE_MODES
    from .energies import ADHESION_RULES
    from .integrators import PARTICLE_ROUTES, ROUTES

    RD = {f.name: f.default for f in dataclasses.fields(RelaxConfig)}  # option not given: RelaxConfig's default
    pr = sub.add_parser("relax", help="relax a particle-free vesicle at a reduced volume", formatter_class=fmt)
    pr.add_argument("--reduced-volume", type=float, required=True,
                    help="target reduced volume v = 6 sqrt(pi) V / A^1.5 in (0, 1] [dimensionless]; required, "
                         "no default")
    presets = "; ".join(f"{k}: kappa_a = {v['kappa_a']:g}, kappa_v = {v['kappa_v']:g}" for k, v in RELAX_PRESETS.items())
    pr.add_argument("--preset", choices=list(RELAX_PRESETS),
                    help=f"penalty moduli ({presets}): stiff holds the target v (0.65 -> 0.6507), paper is "
                         f"Table 1's soft penalties (0.65 -> 0.703); default {RD['preset']}")
    pr.add_argument("--level", type=int, help=f"icosphere level; default {RD['level']}, as the landscape's")
    pr.add_argument("--from", dest="start",
                    help=f"start shape: sphere, prolate, oblate or a mesh file; default {RD['start']}")
    pr.add_argument("--out", default="runs/relax", help="output folder")
    pr.add_argument("--route", choices=list(ROUTES),
                    help=f"precond (smoothed gradient flow: 5x FIRE's dt with the stiff penalties), fire (the same "
                         f"equilibrium) or euler (the paper's dynamics); default {RD['route']}")
    pr.add_argument("--force-mode", choices=list(FORCE_MODES), help=f"membrane forces; default {RD['force_mode']}")
    pr.add_argument("--dtype", choices=list(DTYPES), help=f"float dtype; default {RD['dtype']}")
    pr.add_argument("--kappa-b", type=float, help=f"bending modulus [energy]; default {RD['kappa_b']} (Table 1)")
    pr.add_argument("--kappa-a", type=float, help="area modulus [energy]; default: the preset's")
    pr.add_argument("--kappa-v", type=float, help="volume modulus [energy]; default: the preset's when v < 1, "
                                                  "else 0")
    pr.add_argument("--dt", type=float,
                    help="time step [time]; default by route: " + ", ".join(f"{k} {v:g}" for k, v in
                                                                        RELAX_DEFAULT_DT.items()))
    pr.add_argument("--max-steps", type=int, help=f"step budget [steps]; default {RD['max_steps']}")
    pr.add_argument("--quiet", action="store_true", help="no progress bar")
    pr.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    _cache_options(pr)
    pr.set_defaults(func=_relax_in_folder)

    from .landscape import DEFAULTS as LD
    from .umbrella import DEFAULT_RAMP, FINE_GRADING_LEVEL, FIRE_MASSES, PRESETS

    eq = PRESETS["equilibrium"]

    def graded_budget(level: int) -> str:   # the equilibrium preset's step budget at its default gain
        return f"{eq.step_budget(20 * 4 ** level, eq.grading_for(1, 0.0, level)):,}"

    def by_preset(get) -> str:
        return "default: the preset's (" + ", ".join(f"{n}: {get(pr)}" for n, pr in PRESETS.items()) + ")"

    # the model options of a landscape, shared by `landscape` and `sweep` (argparse parents)
    lo = argparse.ArgumentParser(add_help=False, formatter_class=fmt)
    lo.add_argument("--radius", type=float, help=f"particle radius R_p [length]; default {LD['radius']}")
    lo.add_argument("--side", choices=["outside", "inside"],
                    help=f"particle outside (C_r > 0) or inside; default {LD['side']}")
    lo.add_argument("--particles", type=int, choices=[1, 2],
                    help=f"1 or 2: two particles with the same target (Figs. 4-5; adds the column distance); "
                         f"default {LD['particles']}")
    lo.add_argument("--particle-frame", dest="particle_frame", choices=["body", "space"],
                    help="two particles: space (free, with excluded volume: the paper's) or body (held at "
                         "their start, 90 degrees apart); default: space")
    lo.add_argument("--k-distance", dest="k_distance", type=float,
                    help="two free particles: bias their centres' distance d too, k/2 (d - d*)^2 [energy/length^2] "
                         "(a two-dimensional window at (chi*, d*), e.g. 10); default: none")
    lo.add_argument("--distance", type=float,
                    help="the target d* of --k-distance [length, >= 2 R_p]; default: the start's distance")
    lo.add_argument("--level", type=int, help=f"icosphere level; default {LD['level']}")
    lo.add_argument("--targets", help="chi* list '0.1,0.5' or range 'start:stop:step' [dimensionless]; "
                                      f"default {LD['targets']}")
    lo.add_argument("--dtype", choices=["float64", "float32"], help=f"float dtype; default {LD['dtype']}")
    lo.add_argument("--preset", choices=["equilibrium", "paper"],
                    help="equilibrium: normal forces, triangle-quadrature adhesion, exact gradient, "
                         "FIRE, converged = |f.n|/A < f-tol and the pre-remesh energy flat over two remeshes; "
                         "paper: vertex Morse (eq. 14), full 3-D analytic forces, forward Euler, energy-rate "
                         "test (the paper's dynamics, not an equilibrium). The options that say so default to "
                         f"the preset's; default {LD['preset']}")
    lo.add_argument("--adhesion", choices=list(ADHESION_RULES),
                    help="vertex (eq. 14) or quadN: each triangle by an N-point rule; "
                         + by_preset(lambda pr: pr.adhesion_rule))
    lo.add_argument("--forces", choices=["normal", "full"],
                    help="membrane forces projected on the vertex normals, or full 3-D; "
                         + by_preset(lambda pr: "normal" if pr.normal_forces else "full"))
    lo.add_argument("--test", choices=["equilibrium", "rate"],
                    help="the convergence test; " + by_preset(lambda pr: pr.test))
    lo.add_argument("--f-tol", type=float,
                    help="normal force density max|f.n|/A of a converged window [energy/length^3]; "
                         + by_preset(lambda pr: f"{pr.f_tol:g}" if math.isfinite(pr.f_tol) else "not tested"))
    lo.add_argument("--force-mode", choices=["analytic", "autodiff"],
                    help="analytic (eqs. 8-16) or autodiff (exact gradient); " + by_preset(lambda pr: pr.force_mode))
    lo.add_argument("--route", choices=list(PARTICLE_ROUTES),
                    help="fire or euler; " + by_preset(lambda pr: pr.route))
    lo.add_argument("--fire-mass", dest="fire_mass", choices=list(FIRE_MASSES),
                    help="FIRE's fictitious vertex masses: area (each vertex's force scaled by its area over the "
                         "mean, the same equilibria in fewer steps on a graded mesh) or uniform; "
                         + by_preset(lambda pr: pr.fire_mass))
    lo.add_argument("--max-steps", type=int,
                    help="step budget per window [steps]; default: the equilibrium preset's ten of the longest "
                         f"unrelaxed cycles, {eq.step_budget(20 * 4 ** 5):,} up to level 5 and four times per "
                         "level above 5, times "
                         "1 + GAIN / 2 on a graded mesh (at the default --grading "
                         f"{graded_budget(4)} up to level 4, {graded_budget(5)} at level 5, "
                         f"{graded_budget(6)} at level 6); the paper preset's {PRESETS['paper'].max_steps:,}")
    lo.add_argument("--block-steps", type=int, help=f"steps per jitted block [steps]; default {LD['block_steps']}")
    lo.add_argument("--remesh-every", type=int,
                    help="blocks between remeshes (rate test), or the most blocks a window goes unrelaxed "
                         "(equilibrium test) [blocks]; "
                         + by_preset(lambda pr: f"{pr.remesh_every}" + (", x4 per level above 5" if pr.test ==
                                                                        "equilibrium" else "")))
    lo.add_argument("--averaging-relax", dest="averaging_relax", type=float,
                    help="how far each remesh's vertex averaging moves a vertex towards its target, in (0, 1] "
                         f"[dimensionless]; default {LD['averaging_relax']}")
    lo.add_argument("--redistribute-above", dest="redistribute_above", type=float, metavar="SPREAD",
                    help="remesh a window whose largest vertex area exceeds SPREAD times the median by letting "
                         "the vertices flow to an even density (remesh.redistribute; 0: never) [dimensionless]; "
                         + by_preset(lambda pr: f"{pr.redistribute_above:g}"))
    lo.add_argument("--grading", type=float, metavar="GAIN",
                    help="grade the mesh to a vertex density 1 + GAIN exp(-d / --grading-length) round the "
                         "particles (d: the distance from their surfaces; 0: even) [dimensionless]; "
                         + by_preset(lambda pr: f"{pr.grading:g}" + ("" if pr.fine_grading is None else
                                                                      f" ({pr.fine_grading:g} from level "
                                                                      f"{FINE_GRADING_LEVEL})"))
                         + " with one particle at zero temperature, else 0")
    lo.add_argument("--grading-length", dest="grading_length", type=float, metavar="L",
                    help=f"the length over which the graded density falls off [R_v]; default {LD['grading_length']}")
    lo.add_argument("--tangential-drift", dest="tangential_drift", type=float, metavar="RATE",
                    help="move the vertices, within the steps, along their tangent planes to the remesher's "
                         "averaging target at this rate (normal forces, even mesh; 0: off) [1/time]; default "
                         f"{LD['tangential_drift']:g}")
    lo.add_argument("--neighbour-restarts", dest="neighbour_restarts", type=int, metavar="N",
                    help="rounds in which each window that did not converge runs again from the end state of "
                         "the nearest converged window in chi* (0: none) [rounds]; "
                         + by_preset(lambda pr: f"{pr.neighbour_restarts}"))
    lo.add_argument("--k-chi", type=float, help=f"umbrella stiffness [energy]; default {LD['k_chi']}")
    lo.add_argument("--e-tol", type=float, help=f"energy-rate tolerance [1/time]; default {LD['e_tol']}")
    lo.add_argument("--ramp", type=float,
                    help="largest change of a window's effective target per block [dimensionless]; default "
                         "by route: " + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_RAMP.items()))
    lo.add_argument("--kappa-a", type=float, help=f"area modulus kappa_a [energy]; default {LD['kappa_a']} (Table 1)")
    lo.add_argument("--dt", type=float,
                    help="time step [time]; default 0.01 (Table 1; FIRE starts there and grows it)")
    lo.add_argument("--start", choices=["touching", "wrapped"],
                    help="wrapped: each window starts wrapped to its chi*; touching: the unit sphere touching "
                         "the particle, the bias wraps it (docs/landscapes_paper_discretisation.md); default: "
                         "wrapped for one particle, touching for two")
    lo.add_argument("--repair-inverted", action="store_true", default=None,
                    help="remesh a window whose block ended with inverted triangles and go on if that "
                         "repairs them (default off: the window stops; docs/numerics.md)")
    pl = sub.add_parser("landscape", help="umbrella windows over chi: the energy landscape (Fig. 3)",
                        formatter_class=fmt, parents=[lo])
    pl.add_argument("--temperature", type=float, metavar="KT",
                    help="kT [energy]: after the zero-temperature landscape, sample each window by Brownian "
                         "dynamics at this temperature and combine the samples by MBAR into F(chi) "
                         "(free_energy.csv, thermal_windows.csv, free_energy.png; needs pymbar: the [thermal] "
                         "extra). 5e-4 is kappa_b = 20 kT with Table 1; default 0 (no sampling)")
    pl.add_argument("--seed", type=int, help=f"base of the windows' random keys [integer >= 0]; default {LD['seed']}")
    pl.add_argument("--equilibrate-steps", dest="equilibrate_steps", type=int,
                    help=f"thermal steps before sampling [steps]; default {LD['equilibrate_steps']}")
    pl.add_argument("--sample-steps", dest="sample_steps", type=int,
                    help=f"thermal steps sampled per window [steps]; default {LD['sample_steps']}")
    pl.add_argument("--record-every", dest="record_every", type=int,
                    help=f"steps between samples (divides --block-steps) [steps]; default {LD['record_every']}")
    pl.add_argument("--sample-dt", dest="sample_dt", type=float,
                    help=f"time step of the thermal sampling [time]; default {LD['sample_dt']}")
    pl.add_argument("--sample-remesh-every", dest="sample_remesh_every", type=int, metavar="K",
                    help="blocks between the host remeshes of the thermal sampling [blocks >= 1]; default: "
                         "the mesh's (thermal.remesh_blocks: 5 at level 3, 2 at level 4, 1 from level 5)")
    pl.add_argument("--sample-flips", dest="sample_flips", choices=list(SAMPLE_FLIPS),
                    help="the thermal sampling's remesh: delaunay (Delaunay flips and tangential averaging) or "
                         "metropolis (Metropolis-accepted flips at kT, no averaging: exp(-E/kT) invariant; at "
                         f"level 4 the mesh does not survive it, docs/thermal.md); default {LD['sample_flips']}")
    pl.add_argument("--sample-tether", dest="sample_tether", action="store_const", const=True,
                    help="add the edge tether (zero within 0.7-1.3 times the start's mean edge, 100 kT; in "
                         "E_bias) to the sampled energy, e.g. with --sample-flips metropolis; default off")
    pl.add_argument("--out", default="runs/landscape", help="output folder")
    pl.add_argument("--resume", action="store_true", help="continue the run in --out from run.h5")
    pl.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    pl.add_argument("--devices", choices=["auto", "one", "all", "cores"], default="auto",
                    help="shard the windows over one CPU device per core ('cores'), all JAX devices "
                         "('all') or none ('one'); 'auto': 'cores' on the CPU, one device on "
                         "an accelerator (the default job: 100 s against 154 s on one device, 2-core CPU)")
    pl.add_argument("--quiet", action="store_true", help="no progress bar and no table")
    _cache_options(pl)
    pl.set_defaults(func=_cmd_landscape)

    from .sweep import DEVICE_CHOICES

    ps = sub.add_parser("sweep", help="a grid of landscapes (radius, side, u, level), each a task on Dask "
                                      "distributed; reruns skip finished tasks", formatter_class=fmt,
                        parents=[copy.deepcopy(lo)], conflict_handler="resolve")  # a copy: "resolve" edits it
    ps.add_argument("--radius", type=float, nargs="+",
                    help=f"grid: particle radii R_p [length]; default {LD['radius']}")
    ps.add_argument("--side", nargs="+", choices=["outside", "inside"],
                    help=f"grid: particle sides, outside and/or inside; default {LD['side']}")
    ps.add_argument("--u", type=float, nargs="+",
                    help=f"grid: reduced adhesions u, U = u kappa_b / R_p^2 [dimensionless]; default {LD['u']}")
    ps.add_argument("--level", type=int, nargs="+", help=f"grid: icosphere levels; default {LD['level']}")
    ps.add_argument("--out", default="runs/sweep",
                    help="the sweep's folder: one landscape folder per task (R0.3_outside_u2_L4), sweep.csv, "
                         "sweep.json, sweep.png")
    ps.add_argument("--scheduler",
                    help="address of a running Dask scheduler (tcp://HOST:8786), whose workers run the tasks "
                         "and see --out; default: a LocalCluster on this machine")
    ps.add_argument("--scheduler-timeout", type=float, default=10.0,
                    help="how long to wait for --scheduler to answer [s]")
    ps.add_argument("--workers", type=int,
                    help="worker processes of the LocalCluster [processes], each pinned to an equal share of "
                         "the cores; default 1 (one landscape at a time, sharded over every core)")
    ps.add_argument("--devices", choices=list(DEVICE_CHOICES), default="auto",
                    help="each task's devices, as `landscape --devices`, resolved in its worker: 'auto' is "
                         "one XLA CPU device per core of the worker's share, one device on an accelerator")
    ps.add_argument("--overwrite", action="store_true",
                    help="start every task over (each task folder's run removed first); without it finished "
                         "tasks are skipped and interrupted ones resumed")
    ps.add_argument("--quiet", action="store_true", help="no progress lines and no table")
    _cache_options(ps)
    ps.set_defaults(func=_cmd_sweep)

    prun = sub.add_parser("run", help="run a scene file or a shipped scene (see `jaxvesicle scenes`)",
                          formatter_class=fmt)
    prun.add_argument("scene", help="a scene file (TOML) or the name of a shipped scene")
    prun.add_argument("--out", help="output folder; default runs/<scene name>")
    prun.add_argument("--level", type=int, help="override the icosphere level of the scene; default: the scene's")
    prun.add_argument("--max-time", type=float,
                      help="override every stage's time budget [time; dt = 0.01 per step]; default: the scene's")
    prun.add_argument("--movie", choices=["gif", "mp4"],
                      help="also write the snapshots as a movie, OUT/snapshots.gif or .mp4 (mp4 needs ffmpeg); "
                           "default: none")
    prun.add_argument("--resume", action="store_true", help="continue the run in --out from run.h5")
    prun.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    prun.add_argument("--quiet", action="store_true", help="no progress bar")
    _cache_options(prun)
    prun.set_defaults(func=_cmd_run)

    psc = sub.add_parser("scenes", help="list the shipped scenes, one line each", formatter_class=fmt)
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


EXIT_CODES = {0: "done", 2: "refused before running: a bad option, scene or mesh file, an --out that is a file "
                            "or holds a run, a locked folder, a damaged or mismatched run.h5 on --resume",
              3: "a run diverged", 4: "the file system failed a read or write (full disk, read-only, no "
                                      "permission, I/O error); the last good checkpoint is intact",
              5: "jaxvesicle sweep: a task failed (each named on stderr with its error; the finished tasks are "
                 "in sweep.csv); rerun the same command to retry it",
              130: "SIGINT", 143: "SIGTERM"}
"""The exit status of `main` and what each means (one line on stderr says which and how to go on)."""


def _checkpoint_of(args) -> str | None:
    """The run.h5 a resumable command left in its --out, or None."""
    import os

    out = getattr(args, "out", None)
    if not hasattr(args, "resume") or not out:
        return None
    h5 = os.path.join(out, "run.h5")
    return h5 if os.path.isfile(h5) else None


def _os_error_line(err: OSError, args) -> str:
    """One line for a file-system fault: the file, the reason and how to go on."""
    import shlex

    from .io import WriteError

    if isinstance(err, WriteError):
        text = str(err)
    elif getattr(err, "filename", None):
        text = f"{err.filename}: {err.strerror or err}"
    else:
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
    h5 = _checkpoint_of(args)
    if h5 is not None:
        text += (f"; the last good checkpoint {h5} is whole: fix the fault, then resume with --resume --out "
                 f"{shlex.quote(args.out)}")
    return text


def _show_warning(original):
    """A `warnings.showwarning` that prints `runfolder.StaleLockWarning` and `cache.CacheWarning` as
    one ``jaxvesicle:`` line."""
    from .cache import CacheWarning
    from .runfolder import StaleLockWarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, (StaleLockWarning, CacheWarning)):
            print(f"jaxvesicle: warning: {message}", file=sys.stderr)
        else:
            original(message, category, filename, lineno, file, line)

    return show


def main(argv=None) -> int:
    """Run the command line; the exit status is one of `EXIT_CODES`: 0 ok, 2 refused (bad input),
    3 a run diverged, 4 a file-system fault, 5 a sweep's task failed, 130 SIGINT, 143 SIGTERM."""
    import shlex
    import signal
    import threading
    import warnings

    args = build_parser().parse_args(argv)
    shown = warnings.showwarning
    warnings.showwarning = _show_warning(shown)
    if hasattr(args, "no_cache") and not args.no_cache:
        from . import cache

        try:
            cache.enable(args.cache_dir)   # before anything compiles
        except ValueError as err:          # a bad $JAXVESICLE_CACHE_MIN_COMPILE_S
            print(f"jaxvesicle: error: {err}", file=sys.stderr)
            return 2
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
    except OSError as err:  # a full disk, a read-only file system, no permission: one line, not a traceback
        print(f"jaxvesicle: {_os_error_line(err, args)}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        _SIGNAL["handled"] = True
        term = _SIGNAL["signum"] == getattr(signal, "SIGTERM", None)
        h5 = _checkpoint_of(args)
        if h5 is not None:
            how = (f"every completed block is in {h5} (written atomically); "
                   f"resume with --resume --out {shlex.quote(args.out)}")
        elif getattr(args, "command", None) == "sweep":
            how = ("each task's completed blocks are in its folder's run.h5; rerun the same command: finished "
                   "tasks are skipped, interrupted ones resume")
        elif hasattr(args, "resume"):
            how = f"stopped before the first checkpoint, so {args.out} holds nothing to resume; run it again"
        else:
            how = "this command keeps no checkpoint; run it again"
        print(f"jaxvesicle: interrupted ({'SIGTERM' if term else 'SIGINT'}): {how}", file=sys.stderr)
        return 143 if term else 130
    finally:
        warnings.showwarning = shown
        _SIGNAL["handled"] = True
        if hasattr(signal, "setitimer") and old:
            signal.setitimer(signal.ITIMER_REAL, 0)
        for name, h in old.items():
            signal.signal(getattr(signal, name), h)


if __name__ == "__main__":
    sys.exit(main())
