"""The landscape job: umbrella windows -> landscape.csv, landscape.png, meshes, run.h5.

Host side: it builds the windows (`umbrella`), runs them with checkpoints
after every block into ``OUT/run.h5`` (`io`), and writes the results. A run
interrupted at any point resumes from ``run.h5`` (``resume=True``) to the
same result.
"""

from __future__ import annotations

import os
import time

import numpy as np

from . import io, umbrella
from .checks import check_run_options
from .mesh import Mesh, save

__all__ = ["LANDSCAPE_COLUMNS", "TWO_PARTICLE_COLUMNS", "ONE_PARTICLE_COLUMNS", "DEFAULTS", "parse_targets", "run_landscape"]

LANDSCAPE_COLUMNS = ["chi_target", "chi", "E_total", "E_bending", "E_area", "E_volume", "E_adhesion",
                     "E_bias", "E_total_norm", "E_bending_norm", "steps", "converged", "status", "repairs",
                     "area_strain"]
"""Columns of landscape.csv (E_total excludes the bias; *_norm divide by 8 pi kappa_b)."""

DEFAULTS = dict(radius=0.3, side="outside", level=4, targets="0.1:0.9:0.1", particles=1, dtype="float64",
                force_mode="analytic", route="fire", max_steps=10000, block_steps=100,
                remesh_every=5, k_chi=umbrella.D.DEFAULT_K_CHI, u=2.0, rho=0.01, e_tol=1e-4,
                ramp=None, kappa_a=1.0, repair_inverted=False, start="wrapped", dt=None)
"""The embedded default job: R_p = 0.3 outside, level 4, chi* = 0.1 .. 0.9, one particle.
``particles=2``: two particles 90 degrees apart, both biased to chi*, free to
move (space frame, excluded volume; Figs. 4-5); the CSV then adds
``chi_0, chi_1`` and ``distance`` (``chi`` is their mean). ``ramp``: the largest
change of a window's effective target per block (None: `umbrella.DEFAULT_RAMP` of
the route). ``kappa_a``: the area modulus (Table 1: 1; the windows stretch the
membrane by up to several per cent with it, see the README). ``repair_inverted``:
see `umbrella.run_windows` (off by default). ``start``: ``"wrapped"`` (default: each
window starts wrapped to its chi*; one particle only) or ``"touching"`` (the unit
sphere touching the particle), see `umbrella.single_particle_windows`. ``dt``: the time
step (None: `dynamics.make_params`' Table 1 default, 0.01; FIRE's starting step, which it
grows up to 10 dt)."""

TWO_PARTICLE_COLUMNS = ["chi_0", "chi_1", "distance"]
"""Extra columns of landscape.csv with ``particles=2``."""

ONE_PARTICLE_COLUMNS = ["center_x", "center_y", "center_z"]
"""Extra columns of landscape.csv with one particle: its (fixed, body-frame) centre,
one per window with the wrapped start."""


def parse_targets(text) -> list:
    """``"0.1,0.3,0.5"`` or a range ``"start:stop:step"`` (stop included) -> floats in (0, 1)."""
    if isinstance(text, (list, tuple)):
        vals = [float(t) for t in text]
    elif ":" in str(text):
        parts = str(text).split(":")
        if len(parts) != 3:
            raise ValueError(f"--targets range must be start:stop:step, got {text!r}")
        a, b, s = map(float, parts)
        if s <= 0:
            raise ValueError(f"--targets step must be positive, got {s}")
        vals = list(np.round(np.arange(a, b + 0.5 * s, s), 10))
    else:
        try:
            vals = [float(t) for t in str(text).split(",") if t.strip()]
        except ValueError:
            raise ValueError(f"--targets must be numbers separated by commas or start:stop:step, got {text!r}") from None
    if not vals:
        raise ValueError("--targets is empty")
    bad = [v for v in vals if not 0.0 < v < 1.0]
    if bad:
        raise ValueError(f"target wrapping fractions chi* must lie in (0, 1), got {bad}")
    return vals


def _params_dict(params) -> dict:
    """The `dynamics.Params` of the first window as JSON-ready lists/floats."""
    import dataclasses

    return {f.name: np.asarray(getattr(params, f.name))[0].tolist() for f in dataclasses.fields(params)}


def run_landscape(out: str, *, resume: bool = False, devices=None, progress=None, **options) -> list:
    """Run the landscape job into the folder ``out``; returns the CSV rows.

    ``options`` are those of `DEFAULTS`. ``progress(info)`` is called after
    every block. With ``resume=True`` the options stored in ``out/run.h5``
    are used and the run continues from its last completed block.
    ``devices``: shard the windows over these JAX devices
    (`umbrella.run_windows`); when their number does not divide the number
    of targets, the last target is repeated to fill the batch and the extra
    windows are dropped from the results (``padded_windows`` in run.h5).
    """
    import jax.numpy as jnp

    os.makedirs(out, exist_ok=True)
    h5 = os.path.join(out, "run.h5")
    state = None
    history: list = []
    if resume:
        if not os.path.exists(h5):
            raise ValueError(f"--resume: {h5} does not exist; start the run without --resume")
        meta, state, history, _ = io.read_run(h5)
        opts = meta["options"]
        stored_pad = int(meta.get("padded_windows", 0))
    else:
        opts = dict(DEFAULTS)
        unknown = set(options) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"unknown landscape options {sorted(unknown)}")
        opts.update({k: v for k, v in options.items() if v is not None})
    targets = parse_targets(opts["targets"])
    dtype = {"float64": jnp.float64, "float32": jnp.float32}.get(opts["dtype"])
    if dtype is None:
        raise ValueError(f"dtype must be float64 or float32, got {opts['dtype']!r}")
    n_part = int(opts.get("particles", 1))
    if n_part not in (1, 2):
        raise ValueError(f"particles must be 1 or 2, got {opts.get('particles')!r}")
    # the loop options first: building the starts takes seconds (a wrapped start is bisected per target)
    check_run_options(block_steps=opts["block_steps"], max_steps=opts["max_steps"],
                      remesh_every=opts["remesh_every"], e_tol=opts["e_tol"])
    start = opts.get("start", "touching")  # runs stored before the option existed started touching
    if start not in umbrella.STARTS:
        raise ValueError(f"start must be one of {umbrella.STARTS}, got {start!r}")
    if n_part == 2 and start != "touching":
        if not resume and options.get("start") == "wrapped":
            raise ValueError("--start wrapped is for one particle; two-particle windows start touching")
        start = opts["start"] = "touching"  # the default start of two-particle windows
    start_kw = {"start": start} if n_part == 1 else {}
    make = umbrella.single_particle_windows if n_part == 1 else umbrella.two_particle_windows
    n_dev = len(list(devices)) if devices is not None else 1
    pad = (-len(targets)) % max(n_dev, 1)  # sharding needs a multiple of the devices: repeat the last
    run_targets = list(targets) + [targets[-1]] * pad
    if resume and pad != stored_pad:
        raise ValueError(f"--resume: {h5} was run with {stored_pad} padding windows for its devices, this "
                         f"call needs {pad}: resume on the same number of devices (--devices)")
    batch = make(run_targets, radius=opts["radius"], side=opts["side"], level=opts["level"], u=opts["u"],
                 rho=opts["rho"], k_chi=opts["k_chi"], force_mode=opts["force_mode"], dtype=dtype,
                 kappa_a=float(opts.get("kappa_a", 1.0)), **start_kw,
                 **({} if opts.get("dt") is None else {"dt": float(opts["dt"])}))
    columns = LANDSCAPE_COLUMNS + (TWO_PARTICLE_COLUMNS if n_part == 2 else ONE_PARTICLE_COLUMNS)
    meta = {"job": "landscape", "options": opts, "targets": targets, "padded_windows": pad,
            "dtype": opts["dtype"],
            "params": _params_dict(batch.params)}  # every effective model parameter (window 0)
    t0 = time.perf_counter()

    def checkpoint(arrays):
        # stats_0 is BlockStats.energies (W, 7); column 6 is E_total (bias excluded);
        # chi is (W, P): the history keeps the mean over the particles (W,)
        history.append({"block": int(arrays["n_blocks"]), "chi": arrays["chi"].astype(float).mean(axis=1),
                        "E_total": np.asarray(arrays["stats_0"])[:, 6].astype(float),
                        "energy_rate": arrays["rates"].astype(float),
                        "wall_s": time.perf_counter() - t0})
        io.write_run(h5, meta, arrays, history)

    rows = umbrella.run_windows(
        batch, route=opts["route"], block_steps=int(opts["block_steps"]),
        max_steps=int(opts["max_steps"]), remesh_every=int(opts["remesh_every"]),
        e_tol=float(opts["e_tol"]), ramp=opts.get("ramp"),
        repair_inverted=bool(opts.get("repair_inverted", False)), devices=devices, callback=progress, checkpoint=checkpoint,
        resume=state)
    rows = rows[:len(targets)]  # drop the padding windows
    if n_part == 1:
        for r in rows:
            r.update(zip(ONE_PARTICLE_COLUMNS, map(float, np.asarray(r["centers"])[0])))
    for i, r in enumerate(rows):
        save(Mesh(np.asarray(r["x"], np.float64), r["faces"]), os.path.join(out, f"window_{i:02d}.vtu"))
    io.write_csv(os.path.join(out, "landscape.csv"), rows, columns)
    from .plots import plot_landscape

    plot_landscape(rows, os.path.join(out, "landscape.png"),
                   title=f"{'two particles, ' if n_part == 2 else ''}R_p = {opts['radius']} {opts['side']}, "
                         f"level {opts['level']}" + (", wrapped start" if start == "wrapped" else ""))
    return [{k: r[k] for k in columns} for r in rows]
