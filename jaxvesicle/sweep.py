"""The sweep job: one landscape per point of a grid, each a task on a Dask distributed cluster.

Host side (``jaxvesicle sweep``). The grid is the product of `SWEEP_AXES` (particle radius,
side, reduced adhesion u, icosphere level; every other landscape option is shared by the
tasks). Each task is one `landscape.run_landscape` into its own folder ``OUT/<task>``
(`task_name`: ``R0.3_outside_u2_L4``), run by `run_task` in a worker process of

* a ``distributed.LocalCluster`` on this machine (the default): ``workers`` worker processes
  of one thread each; the cores this process may use are split between them and each worker
  is pinned to its share (``os.sched_setaffinity``, Linux), with ``XLA_FLAGS`` asking for one
  XLA CPU device per core of that share, so N workers never run more than the machine's cores
  of XLA threads and each landscape keeps JAX's own sharding over its cores (`umbrella`); or
* an existing cluster, ``scheduler="tcp://HOST:8786"``: its workers as they are (start them
  with ``--nthreads 1``: a landscape uses every core of its worker through its own sharding).
  The folder ``OUT`` must then be on a file system every worker and this process see.

A rerun of the same sweep skips every task whose folder holds a finished landscape
(`landscape.landscape_complete`) and resumes every task with an interrupted one (its run.h5
checkpoints, ``resume=True``); a task folder written with other options is refused before
anything runs. At the end the finished tasks' tables are merged into ``OUT/sweep.csv`` (one row
per window of every finished task: `SWEEP_COLUMNS` then the landscape's columns), its sidecar
``OUT/sweep.json`` (what every column means, and under ``parameters.tasks`` what this call did
with each task: `TASK_ACTIONS`) and ``OUT/sweep.png`` (`plots.plot_sweep`).

Dask distributed is the optional extra ``cluster`` (`INSTALL_HINT`); without it `run_sweep`
raises `SweepError` before anything is made.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import os
import socket
import time

from . import io, runfolder, sidecar
from .config import LandscapeConfig

__all__ = ["SWEEP_AXES", "SWEEP_COLUMNS", "TASK_ACTIONS", "DEVICE_CHOICES", "INSTALL_HINT", "SweepError",
           "SweepTask", "task_name", "sweep_tasks", "task_state", "run_task", "run_sweep", "sweep_columns"]

SWEEP_AXES = ("radius", "side", "u", "level")
"""The grid's axes, `config.LandscapeConfig` fields, in the order of the task names and of the
product (the first varies slowest): particle radius R_p (length), side (``"outside"`` /
``"inside"``), reduced adhesion u (dimensionless), icosphere level."""

SWEEP_COLUMNS = ["task", *SWEEP_AXES]
"""The first columns of sweep.csv: the task's folder name and its grid values; the landscape's
columns (`landscape.LANDSCAPE_COLUMNS` and the particle columns) follow (`sweep_columns`)."""

TASK_ACTIONS = ("ran", "resumed", "skipped", "failed")
"""What a sweep did with a task (sweep.json ``parameters.tasks[i].action``): ran it from the
start, resumed its interrupted run, skipped it (its folder holds a finished landscape), or it
failed (``error`` says why; a rerun tries it again)."""

DEVICE_CHOICES = ("auto", "one", "all", "cores")
"""``devices`` of a task: as ``jaxvesicle landscape --devices``, chosen in the worker."""

INSTALL_HINT = 'pip install "jaxvesicle[cluster]"   (or: pip install "dask[distributed]")'
"""How to install the optional Dask distributed engine the sweep runs on."""

_PREFIX = {"radius": "R", "side": "", "u": "u", "level": "L"}


class SweepError(ValueError):
    """A sweep refused before its tasks run (a bad grid, no Dask, an unreachable scheduler, a
    task folder of other options); the message names the value and the fix."""


@dataclasses.dataclass(frozen=True)
class SweepTask:
    """One point of the grid: its folder name, its grid values (`SWEEP_AXES` -> value) and the
    landscape it runs (its options checked when the task is made)."""

    name: str
    values: dict
    config: LandscapeConfig


def _fmt(v) -> str:
    return format(v, ".10g") if isinstance(v, float) else str(v)


def task_name(values: dict) -> str:
    """The folder name of a task: ``{"radius": 0.3, "side": "outside", "u": 2.0, "level": 4}`` ->
    ``"R0.3_outside_u2_L4"`` (numbers to 10 significant digits), checked safe
    (`runfolder.check_folder_name`)."""
    name = "_".join(_PREFIX[a] + _fmt(values[a]) for a in SWEEP_AXES)
    return runfolder.check_folder_name(name, what="sweep task")


def sweep_tasks(grid: dict | None = None, options: dict | None = None) -> list:
    """The tasks of a sweep: the product of the ``grid``'s values, each a `SweepTask`.

    Args:
      grid: axis (`SWEEP_AXES`) -> list of values; an axis not given takes the
        `config.LandscapeConfig` default (one value). None: the default landscape alone.
      options: the other `config.LandscapeConfig` fields, shared by every task (None: defaults).

    Raises:
      SweepError: an unknown axis, an axis with no values, a value listed twice, two tasks with
        one name, or an option that is an axis or no landscape option.
      ValueError: a task's options do not make a valid `config.LandscapeConfig` (its message).
    """
    grid = dict(grid or {})
    options = dict(options or {})
    fields = {f.name: f.default for f in dataclasses.fields(LandscapeConfig)}
    unknown = [a for a in grid if a not in SWEEP_AXES]
    if unknown:
        raise SweepError(f"unknown grid axis {', '.join(map(repr, unknown))}; the axes are "
                         f"{', '.join(SWEEP_AXES)}")
    clash = [k for k in options if k in SWEEP_AXES]
    if clash:
        raise SweepError(f"{', '.join(clash)} is a grid axis: give it in the grid, not in the shared options")
    bad = [k for k in options if k not in fields]
    if bad:
        raise SweepError(f"no landscape option {', '.join(map(repr, bad))}; the options are those of "
                         f"config.LandscapeConfig")
    axes = {}
    for a in SWEEP_AXES:
        vals = grid.get(a, [fields[a]])
        vals = [vals] if isinstance(vals, (str, int, float)) else list(vals)
        if not vals:
            raise SweepError(f"the grid axis --{a} has no values, so the grid is empty. Fix: give at least one, "
                             f"e.g. --{a} {_fmt(fields[a])}")
        dup = sorted({_fmt(v) for v in vals if sum(_fmt(w) == _fmt(v) for w in vals) > 1})
        if dup:
            raise SweepError(f"--{a} lists {', '.join(dup)} more than once; each value is one set of tasks. "
                             f"Fix: list each value once")
        if a == "side":
            wrong = [v for v in vals if v not in ("outside", "inside")]
            if wrong:
                raise SweepError(f"--side {wrong[0]!r} is no side: the particle sits 'outside' or 'inside'")
        axes[a] = vals
    tasks, names = [], set()
    for combo in itertools.product(*(axes[a] for a in SWEEP_AXES)):
        values = dict(zip(SWEEP_AXES, combo))
        try:
            config = LandscapeConfig(**values, **options)
        except ValueError as err:
            raise SweepError(f"task {', '.join(f'{k}={_fmt(v)}' for k, v in values.items())}: {err}") from None
        values = {a: getattr(config, a) for a in SWEEP_AXES}  # as the config stores them (float, int)
        name = task_name(values)
        if name in names:
            raise SweepError(f"two tasks have the folder name {name}: their values agree to 10 digits. Fix: "
                             f"drop one of them")
        names.add(name)
        tasks.append(SweepTask(name=name, values=values, config=config))
    return tasks


def sweep_columns(particles: int) -> list:
    """The columns of sweep.csv for landscapes of ``particles`` particles."""
    from .landscape import LANDSCAPE_COLUMNS, ONE_PARTICLE_COLUMNS, TWO_PARTICLE_COLUMNS

    return SWEEP_COLUMNS + LANDSCAPE_COLUMNS + (TWO_PARTICLE_COLUMNS if particles == 2 else ONE_PARTICLE_COLUMNS)


def task_state(folder, config: LandscapeConfig) -> str:
    """What a task's folder holds: ``"new"`` (nothing of a run), ``"unfinished"`` (an interrupted
    landscape of these options: resume it) or ``"finished"`` (`landscape.landscape_complete`).

    Raises:
      io.RunFileError: run.h5 is damaged, of another job, or written with other options
        (`io.check_resume`); the message names the folder.
      SweepError: the folder holds a run's files but no run.h5.
    """
    from .landscape import OPTIONS_PREDATED, RESUME_KEYS, landscape_complete

    folder = os.fspath(folder)
    found = runfolder.run_files(folder) if os.path.isdir(folder) else []
    if not found:
        return "new"
    h5 = os.path.join(folder, "run.h5")
    if not os.path.isfile(h5):
        raise SweepError(f"{folder} holds {', '.join(found)} but no run.h5, so it can be neither resumed nor "
                         f"skipped. Fix: rerun with --overwrite (every task starts over), or remove {folder}")
    try:
        io.check_resume(h5, "landscape", dataclasses.asdict(config), required=RESUME_KEYS,
                        predates=OPTIONS_PREDATED)
    except io.RunFileError as err:
        raise io.RunFileError(f"sweep task folder {folder} can be neither resumed nor skipped: {err}. For a "
                              f"sweep: rerun with the options that made it, give another --out, or --overwrite "
                              f"to start every task over") from None
    return "finished" if landscape_complete(folder) else "unfinished"


def _devices(devices: str):
    import jax

    from . import umbrella

    return {"cores": umbrella.cpu_core_devices, "all": jax.devices, "one": lambda: None,
            "auto": umbrella.auto_devices}[devices]()


def run_task(folder, options: dict, *, resume: bool = False, overwrite: bool = False, devices: str = "auto",
             core_sets=None, cache_dir=None) -> dict:
    """Run one landscape into ``folder`` (`landscape.run_landscape`); what a sweep's worker calls.

    Args:
      folder: the task's folder. options: its `config.LandscapeConfig` as a dict.
      resume, overwrite: as `landscape.run_landscape`'s.
      devices: one of `DEVICE_CHOICES`, resolved here, in the worker's own JAX. A resumed task
        runs on as many devices as its checkpoint was sharded over (run.h5 ``devices``), the
        first of the worker's, when it has them: a rerun with other ``--workers`` resumes too.
      core_sets: a LocalCluster's per-worker core lists: worker ``i`` (its Dask name) pins itself
        to ``core_sets[i]`` before JAX starts. None: the worker's cores as they are.
      cache_dir: the user cache folder the worker uses (`cache.enable`: tasks of one level share
        their compiled programs and starts); None: none.

    Returns:
      ``{"wall_s", "host", "pid", "cores", "devices", "backend"}``: the task's wall time (s), where
      it ran, the cores it could use and the JAX devices its windows were sharded over.
    """
    if core_sets is not None:
        from distributed import get_worker

        cores = core_sets[int(get_worker().name) % len(core_sets)]
        os.sched_setaffinity(0, cores)  # this thread: JAX's CPU threads start from it and inherit it
    import jax

    from .landscape import run_landscape

    if cache_dir is not None:
        from . import cache

        cache.enable(cache_dir)
    devs = _devices(devices)
    if resume:
        devs = _checkpoint_devices(folder, devs, jax.devices())
    t0 = time.perf_counter()
    run_landscape(folder, LandscapeConfig(**options), resume=resume, overwrite=overwrite, devices=devs)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"wall_s": time.perf_counter() - t0, "host": socket.gethostname(), "pid": os.getpid(), "cores": cores,
            "devices": 1 if devs is None else len(list(devs)), "backend": jax.default_backend()}


def _checkpoint_devices(folder, devs, pool):
    """The devices to resume the landscape in ``folder`` on: as many as its checkpoint's windows
    were sharded over (run.h5 ``devices``, their layout in the checkpoint), the first of ``pool``,
    when that differs from ``devs`` and ``pool`` has them (a rerun with other ``--workers``);
    else ``devs`` (too few: `landscape.run_landscape` refuses, naming the count)."""
    meta = io.check_resume(os.path.join(os.fspath(folder), "run.h5"), "landscape")
    n = meta.get("devices")
    have = 1 if devs is None else len(list(devs))
    if n is None or n == have or n > len(pool):
        return devs
    return None if n == 1 else list(pool)[:n]


def _distributed():
    try:
        import distributed
    except ImportError:
        raise SweepError(f"jaxvesicle sweep runs its tasks on Dask distributed, which is not installed. Fix: "
                         f"{INSTALL_HINT}") from None
    return distributed


def _core_sets(n_workers: int) -> list:
    """This process's cores split into ``n_workers`` equal contiguous shares (the rest unused)."""
    from .umbrella import cpu_core_count

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(cpu_core_count()))
    if n_workers > len(cores):
        raise SweepError(f"--workers {n_workers} is more than the {len(cores)} cores this process may use: the "
                         f"workers would share cores. Fix: --workers {len(cores)} or fewer")
    k = len(cores) // n_workers
    return [cores[i * k:(i + 1) * k] for i in range(n_workers)]


def _local_env(k: int, extra: dict | None) -> dict:
    """The environment of a LocalCluster worker pinned to ``k`` cores: one XLA CPU device per core
    (replacing a count inherited from this process) and k threads for the numpy libraries."""
    from .umbrella import xla_flags_with_host_devices

    env = {"XLA_FLAGS": xla_flags_with_host_devices(os.environ.get("XLA_FLAGS", ""), k),
           "OMP_NUM_THREADS": str(k), "OPENBLAS_NUM_THREADS": str(k), "MKL_NUM_THREADS": str(k)}
    env.update(extra or {})
    return env


def _connect(distributed, scheduler, n_workers, timeout, worker_env, pin=True):
    """``(client, cluster, core_sets)``: a client of the scheduler at ``scheduler``, or of a new
    LocalCluster of ``n_workers`` workers, pinned to their cores unless not ``pin`` (``cluster``
    then to be closed too; ``core_sets`` None when unpinned)."""
    if scheduler is None:
        core_sets = _core_sets(n_workers) if pin else None
        k = len(core_sets[0]) if pin else len(_core_sets(1)[0])
        cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=logging.ERROR,
                                           env=_local_env(k, worker_env))
        return distributed.Client(cluster), cluster, core_sets
    try:
        client = distributed.Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SweepError(f"--scheduler {scheduler}: no Dask scheduler answered within {timeout:g} s ({first}). "
                         f"Fix: give the address the scheduler prints (tcp://HOST:8786), check that it runs "
                         f"and is reachable, or drop --scheduler to run on a LocalCluster here") from None
    return client, None, None


def _read_rows(task: SweepTask, folder: str) -> list:
    table = io.read_table(os.path.join(folder, "run.h5")) or []
    return [{"task": task.name, **task.values, **row} for row in table]


def run_sweep(out, grid: dict | None = None, options: dict | None = None, *, scheduler: str | None = None,
              workers: int | None = None, devices: str = "auto", overwrite: bool = False,
              connect_timeout: float = 10.0, worker_env: dict | None = None, pin_workers: bool = True,
              progress=None, cache_dir=None) -> dict:
    """Run every landscape of the grid as a task into ``out/<task>``; merge them into ``out/sweep.csv``.

    The LocalCluster's workers are new processes (multiprocessing's spawn), which import the
    calling script again: call this from a script under ``if __name__ == "__main__":`` (the
    ``jaxvesicle`` command is), as for any Dask LocalCluster or multiprocessing pool.

    Args:
      out: the sweep's folder (locked while the sweep runs, `runfolder.folder_lock`; a landscape's
        own folder is refused).
      grid, options: the tasks (`sweep_tasks`).
      scheduler: the address of a running Dask scheduler; None: a LocalCluster here.
      workers: the LocalCluster's worker processes (default 1: one landscape at a time on every
        core; more run landscapes side by side, each on its share of the cores), at most this
        process's cores; only without ``scheduler``.
      devices: each task's devices (`DEVICE_CHOICES`), as ``jaxvesicle landscape --devices``.
      overwrite: start every task over (its folder's earlier run removed); else finished tasks
        are skipped and interrupted ones resumed.
      connect_timeout: seconds to wait for ``scheduler`` to answer.
      worker_env: extra environment of the LocalCluster's workers (e.g. a JAX compilation cache).
      pin_workers: pin each LocalCluster worker to its share of the cores (the default); False
        leaves every worker on every core, each with one XLA device per core (what
        benchmarks/sweep_workers.py compares against: the workers then oversubscribe the cores).
      progress: called with one line (str) when the sweep starts and as each task ends.
      cache_dir: the user cache folder of the tasks (`run_task`; the command line passes its own,
        `cache.enabled`); None: the tasks run uncached.

    Returns:
      The sweep's record, as stored in sweep.json under ``parameters``: ``grid``, ``options``,
      ``cluster`` (None when nothing ran), ``tasks`` (per task: ``task, folder, action, windows,
      converged, wall_s, error`` and where it ran), ``rows`` (how many in sweep.csv), ``failed``.

    Raises:
      SweepError: refused before any task runs (see `sweep_tasks`, `task_state`; Dask missing;
        ``scheduler`` does not answer; ``workers`` out of range).
      io.RunFileError: a task folder's run.h5 is damaged or of other options.
      runfolder.RunFolderError: ``out`` cannot be a folder, holds a landscape, or is locked.
    """
    say = progress or (lambda line: None)
    tasks = sweep_tasks(grid, options)
    if devices not in DEVICE_CHOICES:
        raise SweepError(f"devices must be one of {', '.join(DEVICE_CHOICES)}, got {devices!r}")
    if scheduler is not None and workers is not None:
        raise SweepError("--workers sizes the LocalCluster made here; the cluster of --scheduler has its own "
                         "workers. Fix: drop one of them")
    workers = 1 if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"--workers must be a whole number >= 1, got {workers!r}")
    if not (isinstance(connect_timeout, (int, float)) and math.isfinite(connect_timeout) and connect_timeout > 0):
        raise SweepError(f"--scheduler-timeout must be a positive number of seconds, got {connect_timeout!r}")
    if scheduler is None:
        _core_sets(workers)  # refuses more workers than cores before anything is made
    distributed = _distributed()
    with runfolder.folder_lock(out) as out:
        found = runfolder.run_files(out)
        if found:
            raise runfolder.RunFolderError(f"{out} holds a run ({', '.join(found)}), not a sweep: a sweep writes "
                                           f"one folder per task inside its --out. Fix: give another --out")
        folders = {t.name: os.path.join(out, t.name) for t in tasks}
        state = {t.name: ("new" if overwrite else task_state(folders[t.name], t.config)) for t in tasks}
        todo = [t for t in tasks if state[t.name] != "finished"]
        record = {t.name: {"task": t.name, "folder": t.name, **t.values,
                           "action": "skipped" if state[t.name] == "finished" else None,
                           "windows": None, "converged": None, "wall_s": None, "error": None} for t in tasks}
        cluster_name = None
        if todo:
            client, cluster, core_sets = _connect(distributed, scheduler, min(workers, len(todo)), connect_timeout,
                                                  worker_env, pin_workers)
            cluster_name = scheduler or f"LocalCluster({min(workers, len(todo))} workers)"
            try:
                say(f"sweep: {len(todo)} of {len(tasks)} tasks to run on {cluster_name} "
                    f"({len(tasks) - len(todo)} finished)")
                futures = {}
                for t in todo:
                    resume = state[t.name] == "unfinished"
                    fut = client.submit(run_task, folders[t.name], dataclasses.asdict(t.config), resume=resume,
                                        overwrite=overwrite, devices=devices, core_sets=core_sets,
                                        cache_dir=None if cache_dir is None else os.fspath(cache_dir),
                                        key=f"jaxvesicle-sweep-{t.name}-{os.getpid()}-{time.time_ns()}",
                                        pure=False, retries=0)
                    futures[fut] = (t, "resumed" if resume else "ran")
                done = 0
                for fut in distributed.as_completed(list(futures)):
                    t, action = futures[fut]
                    rec = record[t.name]
                    done += 1
                    err = fut.exception()
                    if err is not None:
                        first = str(err).splitlines()[0] if str(err) else ""
                        rec.update(action="failed", error=f"{type(err).__name__}: {first}")
                        say(f"sweep: [{done}/{len(todo)}] {t.name}: failed: {rec['error']}")
                        continue
                    rec.update(action=action, **fut.result())
                    say(f"sweep: [{done}/{len(todo)}] {t.name}: {action} in {rec['wall_s']:.0f} s "
                        f"({rec['cores']} cores, {rec['devices']} devices)")
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
        rows = []
        for t in tasks:
            rec = record[t.name]
            if rec["action"] == "failed":
                continue
            got = _read_rows(t, folders[t.name])
            rec.update(windows=len(got), converged=sum(bool(r["converged"]) for r in got))
            rows.extend(got)
        particles = tasks[0].config.particles
        columns = sweep_columns(particles)
        summary = {"grid": {a: sorted({t.values[a] for t in tasks}, key=[t.values[a] for t in tasks].index)
                            for a in SWEEP_AXES},
                   "options": dict(options or {}), "devices": devices, "cluster": cluster_name,
                   "tasks": [record[t.name] for t in tasks], "rows": len(rows),
                   "failed": [t.name for t in tasks if record[t.name]["action"] == "failed"]}
        csv_path = os.path.join(out, "sweep.csv")
        io.write_csv(csv_path, rows, columns)
        sidecar.write_sidecar(csv_path, job="sweep", columns=columns, parameters=summary)
        from .plots import plot_sweep

        plot_sweep(rows, os.path.join(out, "sweep.png"),
                   title=f"{len(tasks) - len(summary['failed'])} of {len(tasks)} landscapes")
    return summary
