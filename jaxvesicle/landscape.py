"""The landscape job: umbrella windows -> landscape.csv (+ landscape.json), landscape.png, meshes, run.h5.

Host side: it builds the windows (`umbrella`) from a `config.LandscapeConfig`,
runs them with checkpoints after every block into ``OUT/run.h5`` (`io`: the
named loop state, the per-block history and at the end the landscape table),
and writes the results. A run interrupted at any point resumes from
``run.h5`` (``resume=True``) to the same result.

With ``config.temperature > 0`` a second stage follows: every window is sampled from its relaxed
state by Brownian dynamics (`thermal.sample_windows`, checkpointed into the same run.h5, whose
state then holds ``thermal_samples``), and the samples are combined by MBAR into free_energy.csv
(`thermal.FREE_ENERGY_COLUMNS`), with thermal_windows.csv, free_energy.png and an
`thermal.OverlapWarning` for every pair of neighbouring windows that do not overlap.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from . import engine, io, paraview, runfolder, sidecar, umbrella
from .config import LandscapeConfig, parse_targets
from .driver import relax_checkpoint_keys
from .dynamics import ENERGY_NAMES
from .engine import STATS_NAMES

__all__ = ["landscape_complete", "NOT_RESTARTED", "OPTIONS_PREDATED",
           "device_slots", "LANDSCAPE_COLUMNS", "TWO_PARTICLE_COLUMNS", "ONE_PARTICLE_COLUMNS", "DEFAULTS", "LandscapeConfig",
           "parse_targets", "run_landscape"]

LANDSCAPE_COLUMNS = ["chi_target", "chi", "E_total", "E_bending", "E_area", "E_volume", "E_adhesion",
                     "E_bias", "E_total_norm", "E_bending_norm", "steps", "converged", "status", "repairs",
                     "area_strain", "chi_vertex", "E_adhesion_vertex", "max_normal_force_density", "remeshes",
                     "redistributions", "restarted_from"]
"""Columns of landscape.csv (E_total excludes the bias; *_norm divide by 8 pi kappa_b).
``chi`` and ``E_adhesion`` are by the run's adhesion rule; ``chi_vertex`` and
``E_adhesion_vertex`` by eq. (14) on the same final mesh (equal under ``adhesion = "vertex"``);
``max_normal_force_density`` is max |f.n|/A_i of the last block; ``remeshes`` how many the window had,
``redistributions`` how many of them evened out the vertex density (``redistribute_above``);
``restarted_from`` the chi* of the converged window whose end state the window was last restarted
from (``neighbour_restarts``; NaN: not restarted), with ``steps``, ``remeshes``, ``redistributions``
and ``repairs`` then the sums over all its runs."""

DEFAULTS = dataclasses.asdict(LandscapeConfig())

NOT_RESTARTED = float("nan")
"""``restarted_from`` of a window that was not restarted (one float object, so that two tables of
the same run compare equal in Python, as NaN != NaN)."""
"""The embedded default job, `config.LandscapeConfig`'s defaults as a dict (its fields say
what each option means): R_p = 0.3 outside, level 4, chi* = 0.1 .. 0.9, one particle."""

TWO_PARTICLE_COLUMNS = ["chi_0", "chi_1", "distance"]
"""Extra columns of landscape.csv with ``particles=2``."""

ONE_PARTICLE_COLUMNS = ["center_x", "center_y", "center_z"]
"""Extra columns of landscape.csv with one particle: its (fixed, body-frame) centre,
one per window with the wrapped start."""


def _params_dict(params) -> dict:
    """The `dynamics.Params` of the first window as JSON-ready lists/floats."""
    return {f.name: np.asarray(getattr(params, f.name))[0].tolist() for f in dataclasses.fields(params)}


def device_slots(n_windows: int, n_devices: int) -> np.ndarray:
    """``(n_windows,)`` the batch slot of each window (target order) when the batch is split into
    ``n_devices`` equal contiguous shares: round robin, window i on device ``i % n_devices``, so
    that every device gets low and high chi* alike (the high-chi windows take the most steps:
    1,500-2,900 FIRE steps at chi* <= 0.8 against 6,100 at 0.9 in the default job) and the
    padding windows, last, are spread too. One device: the identity."""
    if n_windows % max(n_devices, 1):
        raise ValueError(f"{n_windows} windows do not split over {n_devices} devices")
    per = n_windows // max(n_devices, 1)
    i = np.arange(n_windows)
    return (i % max(n_devices, 1)) * per + i // max(n_devices, 1)


def _in_target_order(info: dict, slot_of) -> dict:
    """A progress report of `umbrella.run_windows` with its per-window entries in target order."""
    W = len(slot_of)
    out = {}
    for k, v in info.items():
        if isinstance(v, (list, tuple)) and len(v) == W:
            out[k] = [v[j] for j in slot_of]
        elif isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == W:
            out[k] = v[slot_of]
        else:
            out[k] = v
    return out


OPTIONS_PREDATED = {"grading": 0.0, "fire_mass": "uniform", "tangential_drift": 0.0}
"""The `LandscapeConfig` options added after run files were written, each with the value it stood
for before (`io.check_resume` ``predates``): before the grading option (2026-12-24) every mesh was
even, and the default is graded since; before fire_mass (2026-12-25) FIRE had one mass; before
tangential_drift (2026-12-25) there was none. A run file without them resumes, and a sweep skips or
resumes its folder, as the run it was."""

RESUME_KEYS = tuple(k for k in relax_checkpoint_keys if k != "history") + tuple(f"stats_{k}" for k in STATS_NAMES)
"""The state datasets of run.h5 a landscape resumes from (`io.check_resume` ``required``)."""


LANDSCAPE_TIMINGS = ("setup_s",) + engine.LOOP_TIMINGS + ("final_s", "outputs_s")
"""The parts of a landscape's wall time (seconds) in ``landscape.json``'s ``"timings"``."""


def landscape_complete(out) -> bool:
    """Whether the folder ``out`` holds a finished landscape: `run_landscape` wrote its last
    outputs, the final table into ``run.h5`` (`io.read_table` finds it) and then ``landscape.png``
    (``landscape.csv`` before both). An interrupted run has at most its checkpoints in run.h5
    (no table) and is resumed with ``resume=True``; a run.h5 that is damaged raises
    `io.RunFileError` (it is never taken for finished).
    """
    out = os.fspath(out)
    h5 = os.path.join(out, "run.h5")
    if not os.path.isfile(h5):
        return False
    return (io.read_table(h5) is not None and os.path.isfile(os.path.join(out, "landscape.csv"))
            and os.path.isfile(os.path.join(out, "landscape.png")))


def run_landscape(out: str, config: LandscapeConfig | None = None, *, resume: bool = False,
                  overwrite: bool = False, devices=None, progress=None, timings: dict | None = None) -> list:
    """Run the landscape job into the folder ``out``; returns the CSV rows.

    ``config``: the job's options (None: the defaults, or on resume the ones
    stored in ``out/run.h5``). ``progress(info)`` is called after every block.
    With ``resume=True`` the run continues from its last completed block of
    ``out/run.h5`` with the options stored there; a ``config`` that differs
    from them is refused (`io.check_resume`), as is a run file of another
    schema or job. ``devices``: shard the windows over these JAX devices
    (`umbrella.run_windows`); when their number does not divide the number
    of targets, the last target is repeated to fill the batch and the extra
    windows are dropped from the results (``padded_windows`` in run.h5). A resume must
    shard over as many devices as the run did (``devices`` in run.h5: the checkpoint
    holds the windows in their `device_slots` layout); else ValueError.

    The folder is opened with `runfolder.run_folder`: a fresh run into a folder that holds
    a run is refused unless ``overwrite`` (the earlier run's files are then removed), and
    the folder is locked while the job runs. On resume, run.h5 is verified
    (`io.check_resume`: checksums, schema, job, options, the datasets of `RESUME_KEYS`) and
    its arrays must have the shapes the stored options give (windows, vertices, faces,
    particles) and the run's dtype; else `io.RunFileError`.

    Where the wall time went (seconds, `LANDSCAPE_TIMINGS`) is written to ``landscape.json``
    under ``"timings"`` and, when ``timings`` is a dict, into it: ``setup_s`` (the windows'
    start meshes), the host loop's parts (`engine.LOOP_TIMINGS`; ``checkpoint_s`` is the
    writing of run.h5 after every block), ``final_s`` (the final numbers) and ``outputs_s``
    (ParaView files, CSV, plot, the final run.h5).
    """
    with runfolder.run_folder(out, resume=resume, overwrite=overwrite) as out:
        return _run_landscape(out, config, resume, devices, progress, {} if timings is None else timings)


def _check_stored_shapes(h5, state: dict, batch, dtype) -> None:
    """Refuse a resume whose stored arrays do not fit the windows the stored options build."""
    for name, want in (("x", batch.state.x.shape), ("centers", batch.state.centers.shape),
                       ("faces", np.shape(batch.faces))):
        got = np.shape(state[name])
        if tuple(got) != tuple(want):
            raise io.RunFileError(f"--resume: {h5}: dataset state/{name} has shape {tuple(got)}, the stored options "
                                  f"give {tuple(want)} (windows, vertices, ...): the file does not belong to them. "
                                  f"{io.RESUME_FIX}")
    got = np.asarray(state["x"]).dtype
    if got != np.dtype(dtype):
        raise io.RunFileError(f"--resume: {h5}: state/x is {got}, the run's dtype is {np.dtype(dtype)}. "
                              f"{io.RESUME_FIX}")


def _two_particle_options(config) -> dict:
    """The keywords of `umbrella.two_particle_windows` that come from the config."""
    return {"frame": config.particle_frame, "k_dist": config.k_distance, "distance": config.distance}


def _run_landscape(out, config, resume, devices, progress, timings) -> list:
    import jax.numpy as jnp

    t_setup = time.perf_counter()
    h5 = os.path.join(out, "run.h5")
    state = None
    history: list = []
    if resume:
        meta = io.check_resume(h5, "landscape", None if config is None else dataclasses.asdict(config),
                               required=RESUME_KEYS, predates=OPTIONS_PREDATED)
        _, state, history, _ = io.read_run(h5)
        # options a run file predates take the value they stood for then (OPTIONS_PREDATED)
        config = LandscapeConfig(**{**OPTIONS_PREDATED, **meta["options"]})
        if "thermal_counts" in state:   # interrupted in the thermal stage: the landscape is done
            return _resume_thermal(out, h5, config, state, history, devices, progress)
        stored_pad = int(meta["padded_windows"])
    elif config is None:
        config = LandscapeConfig()
    targets = parse_targets(config.targets)
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[config.dtype]
    n_part = config.particles
    make = umbrella.single_particle_windows if n_part == 1 else umbrella.two_particle_windows
    n_dev = len(list(devices)) if devices is not None else 1
    pad = (-len(targets)) % max(n_dev, 1)  # sharding needs a multiple of the devices: repeat the last
    slot_of = device_slots(len(targets) + pad, n_dev)
    order = np.argsort(slot_of)            # the window (target index) in each slot of the batch
    run_targets = [(list(targets) + [targets[-1]] * pad)[i] for i in order]
    if resume and meta.get("devices", n_dev) != n_dev:  # files before "devices" was stored: the padding check
        raise ValueError(f"--resume: {h5} was run with its windows sharded over {meta['devices']} device(s), this "
                         f"call shards them over {n_dev}: the checkpoint holds the windows in that layout "
                         f"(`device_slots`). Resume on {meta['devices']} device(s) (--devices; for a sweep: the "
                         f"same --workers on the same machine)")
    if resume and pad != stored_pad:
        raise ValueError(f"--resume: {h5} was run with {stored_pad} padding windows for its devices, this "
                         f"call needs {pad}: resume on the same number of devices (--devices)")
    model = dict(radius=config.radius, side=config.side, level=config.level, u=config.u,
                 rho=config.rho, k_chi=config.k_chi, force_mode=config.force_mode, dtype=dtype,
                 adhesion_rule=config.adhesion, normal_forces=config.forces == "normal",
                 kappa_a=config.kappa_a, tangential_drift=config.tangential_drift,
                 **({"start": config.start} if n_part == 1 else _two_particle_options(config)),
                 **({} if config.dt is None else {"dt": config.dt}))
    batch = make(run_targets, **model)
    grading = config.grading_spec()
    if resume:
        _check_stored_shapes(h5, state, batch, dtype)
    elif grading is not None:
        batch = umbrella.grade_windows(batch, grading)
    timings["setup_s"] = time.perf_counter() - t_setup
    columns = LANDSCAPE_COLUMNS + (TWO_PARTICLE_COLUMNS if n_part == 2 else ONE_PARTICLE_COLUMNS)
    meta = {"job": "landscape", "options": dataclasses.asdict(config), "targets": targets, "padded_windows": pad,
            "devices": n_dev,  # the devices the windows are sharded over: their layout in the checkpoint
            "dtype": config.dtype,
            "params": _params_dict(batch.params)}  # every effective model parameter (window 0)
    energy_columns = {"stats_energies": ENERGY_NAMES}
    last = {"arrays": state}  # the latest loop state, for the final write with the table
    t0 = time.perf_counter()

    def checkpoint(arrays):
        # chi is (W, P): the history keeps the mean over the particles (W,), in target order (the
        # batch holds the windows in device slots); E_total excludes the bias
        history.append({"block": int(arrays["n_blocks"]), "chi": arrays["chi"].astype(float).mean(axis=1)[slot_of],
                        "E_total": np.asarray(arrays["stats_energies"])[slot_of, ENERGY_NAMES.index("E_total")]
                        .astype(float),
                        "energy_rate": arrays["rates"].astype(float)[slot_of],
                        "wall_s": time.perf_counter() - t0})
        io.write_run(h5, meta, arrays, history, columns=energy_columns)
        last["arrays"] = arrays

    loop_kw = dict(route=config.route, block_steps=config.block_steps, max_steps=config.max_steps,
                   remesh_every=config.remesh_every, averaging_relax=config.averaging_relax, e_tol=config.e_tol,
                   redistribute_above=config.redistribute_above, grading=grading, fire_mass=config.fire_mass,
                   ramp=config.ramp, test=config.test,
                   f_tol=config.f_tol, repair_inverted=config.repair_inverted, devices=devices)
    rows = umbrella.run_windows(
        batch, **loop_kw,
        callback=None if progress is None else (lambda info: progress(_in_target_order(info, slot_of))),
        checkpoint=checkpoint, resume=state, padding=order >= len(targets), timings=timings)
    slot_rows = rows
    rows = [rows[slot_of[i]] for i in range(len(targets))]  # target order, without the padding windows
    for r in rows:
        r["restarted_from"] = NOT_RESTARTED
    tried = {}                                  # window -> the windows it was restarted from
    for _ in range(config.neighbour_restarts):
        if not _restart_from_neighbours(rows, targets, tried, make, model, loop_kw, n_dev, progress, timings):
            break
    for i in range(len(targets)):
        slot_rows[slot_of[i]] = rows[i]
    t_out = time.perf_counter()
    if n_part == 1:
        for r in rows:
            r.update(zip(ONE_PARTICLE_COLUMNS, map(float, np.asarray(r["centers"])[0])))
    paraview.save_windows(out, rows, batch.params, batch.terms, slots=slot_of)
    table = [{k: r[k] for k in columns} for r in rows]
    io.write_csv(os.path.join(out, "landscape.csv"), table, columns)
    if last["arrays"] is not None:  # the final landscape beside the last checkpoint
        io.write_run(h5, meta, last["arrays"], history, table=table, columns=energy_columns)
    from .plots import plot_landscape

    plot_landscape(rows, os.path.join(out, "landscape.png"),
                   title=f"{'two particles, ' if n_part == 2 else ''}R_p = {config.radius} {config.side}, "
                         f"level {config.level}" + (", wrapped start" if config.start == "wrapped" else ""))
    timings["outputs_s"] = time.perf_counter() - t_out
    sidecar.write_sidecar(os.path.join(out, "landscape.csv"), job="landscape", columns=columns,
                          parameters={k: meta[k] for k in ("options", "targets", "params")},
                          timings={k: timings.get(k, 0.0) for k in LANDSCAPE_TIMINGS})
    if config.temperature > 0:
        tb = _started_from_rows(batch, slot_rows)
        _thermal_stage(out, h5, config, meta, tb, table, history, slot_of, order >= len(targets), devices,
                       progress, resume=None, start_block=len(history))
    return table


def _started_from_rows(batch, rows):
    """``batch`` (its model, one window per row) started from the end states of ``rows`` (result
    rows of `umbrella.run_windows`: ``x``, ``centers``, ``faces``), at step and time 0."""
    import jax.numpy as jnp

    from .dynamics import State

    dtype = batch.state.x.dtype
    return dataclasses.replace(
        batch, state=State(x=jnp.asarray(np.stack([r["x"] for r in rows]), dtype),
                           centers=jnp.asarray(np.stack([r["centers"] for r in rows]), dtype),
                           step=jnp.zeros((len(rows),), batch.state.step.dtype), time=jnp.zeros((len(rows),), dtype)),
        faces=np.stack([np.asarray(r["faces"], np.int32) for r in rows]))


def _restart_from_neighbours(rows, targets, tried, make, model, loop_kw, n_dev, progress, timings) -> bool:
    """One round of `LandscapeConfig.neighbour_restarts`: every window of ``rows`` (target order)
    that did not converge runs again from the end state of the nearest converged window in chi*
    (the lower on a tie) that it has not been restarted from before (``tried``: window -> the
    set of windows it was started from, updated here), with a fresh step budget; its row is
    replaced in place, with ``restarted_from`` the neighbour's chi* and the steps, remeshes,
    redistributions and repairs of all its runs added. A window with no converged window left
    to try is not run again. Returns False when there is nothing to restart.

    Not checkpointed: a resume finds the first run finished and runs the rounds again (the same
    windows from the same states, so the same result)."""
    done = [i for i, r in enumerate(rows) if r["converged"]]
    src = {}
    for i, r in enumerate(rows):
        fresh = [j for j in done if j not in tried.get(i, ())]
        if not r["converged"] and fresh:
            src[i] = min(fresh, key=lambda j: (abs(targets[j] - targets[i]), targets[j] > targets[i]))
    todo = sorted(src)
    if not todo:
        return False
    for i in todo:
        tried.setdefault(i, set()).add(src[i])
    pad = (-len(todo)) % max(n_dev, 1)
    slot_of = device_slots(len(todo) + pad, n_dev)
    order = np.argsort(slot_of)
    run = [(todo + [todo[-1]] * pad)[k] for k in order]     # the window (row index) in each slot
    sub = _started_from_rows(make([targets[i] for i in run], **model), [rows[src[i]] for i in run])
    t = {}
    new = umbrella.run_windows(
        sub, **loop_kw, padding=order >= len(todo), timings=t,
        callback=None if progress is None else (lambda info: progress(_in_target_order(info, slot_of))))
    for k, v in t.items():
        timings[k] = timings.get(k, 0.0) + v
    for k, i in enumerate(todo):
        r, old = new[slot_of[k]], rows[i]
        r["restarted_from"] = float(targets[src[i]])
        for name in ("steps", "remeshes", "redistributions", "repairs"):
            r[name] += old[name]
        rows[i] = r
    return True


THERMAL_UNITS = {"thermal_samples": "mixed (columns: step, chi, energies, area, volume)", "thermal_counts": "1",
                 "thermal_first": "steps", "thermal_tether_ref": "length",
                 "thermal_start_block": "1", "thermal_slots": "1", "brownian_key": "1", "brownian_records": "mixed", "free_energy": "energy (columns chi: 1, F, dF, F_norm: 1)"}
"""Units of the thermal stage's arrays in run.h5 (``state/``)."""


def _thermal_batch(config, state):
    """The sampled windows rebuilt for a resume of the thermal stage: the stored options' model
    with the stored state's shapes and window slots (the carry itself comes from the checkpoint)."""
    import jax.numpy as jnp

    from .dynamics import state_from_arrays

    targets = parse_targets(config.targets)
    slot_of = np.asarray(state["thermal_slots"]).astype(int)
    order = np.argsort(slot_of)
    pad = slot_of.size - len(targets)
    run_targets = [(list(targets) + [targets[-1]] * pad)[i] for i in order]
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[config.dtype]
    make = umbrella.single_particle_windows if config.particles == 1 else umbrella.two_particle_windows
    batch = make(run_targets, radius=config.radius, side=config.side, level=config.level, u=config.u,
                 rho=config.rho, k_chi=config.k_chi, force_mode=config.force_mode, dtype=dtype,
                 adhesion_rule=config.adhesion, normal_forces=config.forces == "normal", kappa_a=config.kappa_a,
                 **({"start": config.start} if config.particles == 1 else _two_particle_options(config)),
                 **({} if config.dt is None else {"dt": config.dt}))
    batch = dataclasses.replace(batch, state=state_from_arrays(state, batch.state),
                                faces=np.asarray(state["faces"], np.int32))
    return batch, slot_of, order >= len(targets)


def _resume_thermal(out, h5, config, state, history, devices, progress) -> list:
    meta = io.check_resume(h5, "landscape", dataclasses.asdict(config), required=RESUME_KEYS,
                           predates=OPTIONS_PREDATED)
    table = io.read_table(h5)
    batch, slot_of, padding = _thermal_batch(config, state)
    _thermal_stage(out, h5, config, meta, batch, table, history, slot_of, padding, devices, progress, resume=state,
                   start_block=int(state["thermal_start_block"]))
    return table


def _thermal_stage(out, h5, config, meta, batch, table, history, slot_of, padding, devices, progress, *, resume,
                   start_block) -> None:
    """Sample the relaxed windows at ``config.temperature`` and write free_energy.csv,
    thermal_windows.csv, free_energy.png and the samples into run.h5 (`thermal`)."""
    import warnings

    from . import thermal
    from .energies import energy_norm
    from .plots import plot_free_energy

    thermal.require_pymbar()   # before the sampling, not after it
    t0 = time.perf_counter()
    columns = {"stats_energies": ENERGY_NAMES}
    last = {}

    def checkpoint(arrays):
        arrays = dict(arrays, thermal_start_block=np.asarray(start_block),
                      thermal_slots=np.asarray(slot_of))
        history.append({"block": start_block + int(arrays["n_blocks"]),
                        "chi": arrays["chi"].astype(float).mean(axis=1)[slot_of],
                        "E_total": np.asarray(arrays["stats_energies"])[slot_of, ENERGY_NAMES.index("E_total")]
                        .astype(float),
                        "energy_rate": arrays["rates"].astype(float)[slot_of],
                        "wall_s": time.perf_counter() - t0})
        io.write_run(h5, meta, arrays, history, table=table, units=THERMAL_UNITS, columns=columns)
        last["arrays"] = arrays

    res = thermal.sample_windows(
        batch, kT=config.temperature, dt=config.sample_dt, seed=config.seed, equilibrate_steps=config.equilibrate_steps,
        remesh_every=config.sample_remesh_every, flips="metropolis" if config.sample_flips == "metropolis" else True,
        tether=thermal.Tether() if config.sample_tether else None,
        sample_steps=config.sample_steps, record_every=config.record_every, block_steps=config.block_steps,
        devices=devices, padding=padding, checkpoint=checkpoint, resume=resume,
        callback=None if progress is None else (lambda info: progress(dict(_in_target_order(info, slot_of),
                                                                           stage="thermal"))))
    columns["thermal_samples"] = res.names
    W = len(table)
    cols = [res.names.index(f"chi_{p}") for p in range(config.particles)]
    per_particle = [res.samples[slot_of[i]][:, cols] for i in range(W)]       # (N, P) per window
    chis = [c.mean(axis=1) for c in per_particle]
    targets = np.array([r["chi_target"] for r in table])
    interval = config.record_every * config.sample_dt
    wrows = []
    for i in range(W):
        st = thermal.window_statistics(chis[i], interval=interval)
        s = slot_of[i]
        wrows.append({"chi_target": float(targets[i]), "chi_mean": st["mean"], "chi_std": st["std"],
                      "n_samples": st["n"], "g": st["g"], "tau": st["tau"], "ess": st["ess"],
                      "status": "sampled" if str(res.status[s]) == "step budget" else str(res.status[s]),
                      "E_area_mean": float(np.mean(res.column("E_area", s))) if st["n"] else float("nan"),
                      "E_volume_mean": float(np.mean(res.column("E_volume", s))) if st["n"] else float("nan"),
                      "repairs": int(res.loop.repairs[s])})
    _, warn = thermal.check_overlap(chis, targets, k_chi=config.k_chi, kT=config.temperature)
    for w in warn:
        warnings.warn(w, thermal.OverlapWarning, stacklevel=2)
    kappa_b = float(meta["params"]["kappa_b"])
    ok = [i for i in range(W) if len(chis[i]) > 0]
    fe = thermal.free_energy_profile([per_particle[i] for i in ok], targets[ok], k_chi=config.k_chi,
                                     kT=config.temperature, kappa_b=kappa_b)
    fe_rows = fe.rows()
    io.write_csv(os.path.join(out, "free_energy.csv"), fe_rows, thermal.FREE_ENERGY_COLUMNS)
    io.write_csv(os.path.join(out, "thermal_windows.csv"), wrows, thermal.WINDOW_COLUMNS)
    params = {k: meta[k] for k in ("options", "targets", "params")}
    sidecar.write_sidecar(os.path.join(out, "free_energy.csv"), job="landscape", columns=thermal.FREE_ENERGY_COLUMNS,
                          parameters=dict(params, overlap_warnings=warn))
    sidecar.write_sidecar(os.path.join(out, "thermal_windows.csv"), job="landscape", columns=thermal.WINDOW_COLUMNS,
                          parameters=params)
    arrays = dict(last.get("arrays") or resume or {})
    if arrays:
        arrays["free_energy"] = np.array([[r[k] for k in thermal.FREE_ENERGY_COLUMNS] for r in fe_rows])
        columns["free_energy"] = thermal.FREE_ENERGY_COLUMNS
        io.write_run(h5, meta, arrays, history, table=table, units=THERMAL_UNITS, columns=columns)
    plot_free_energy(fe_rows, table, os.path.join(out, "free_energy.png"), norm=float(energy_norm(kappa_b)),
                     title=f"R_p = {config.radius} {config.side}, level {config.level}, kT = {config.temperature:g}")
