"""Speed and accuracy of jaxvesicle: what a setting costs and what it buys (issue 4).

Parts (``--parts``; all by default), each printed as a markdown table:

``kernel``
    One evaluation of all analytic membrane forces (bending, area, volume, one
    particle's adhesion, from one shared geometry) against a single-threaded
    numba loop computing the bending energy alone on the same mesh
    (`benchmarks/forces.py` provides both). The two are called alternately and
    the ratio is the median of the per-pair ratios, so load from other
    processes hits both sides alike. Target: <= 6x at level 5, float64; cost
    linear in V (the fitted exponent of time vs V is printed).
``step``
    Time per step of a jitted step block (``integrators.run_block`` /
    ``run_block_fire`` / ``run_block_precond``, 50 steps per call) for level x dtype x force mode x
    route (quick mode: float64/analytic with both routes, and float32 and
    autodiff with Euler), for the two scenes: ``membrane`` (bending + area +
    volume: the sphere and the biconcave vesicle) and ``window`` (bending +
    area + one particle's adhesion + the umbrella bias). The first call's
    time minus a steady call is reported as the compile time.
``compile``
    The first call of a 100-step block at ``--compile-level`` (5 by default)
    for both scenes, force modes and routes (target < 20 s; the CPU time of
    the compilation is reported beside the wall time), and a sweep over
    parameter values (moduli, dt, targets) through ``driver.relax`` and
    ``umbrella.run_windows`` counted with ``jax_log_compiles``: after the first
    run, a sweep must compile nothing.
``batch``
    At ``--batch-level`` (4), a window-step in a vmapped batch of 8 windows
    (each with its own faces after a remesh) against a lone window-step
    (``run_block`` on one window), measured alternately in one process:
    ``engine.batched_block`` with ``batching="vmap"`` (one vectorised
    program) and ``"map"`` (``lax.map``: the windows one after another, the
    CPU default), each on one device and sharded over the CPU cores as host
    devices (a subprocess with ``--xla_force_host_platform_device_count``;
    ``"map"`` then maps over each device's share with ``jax.shard_map``, as
    ``jaxvesicle landscape --devices cores`` does). Targets: <= 0.8x on the
    2-core CPU, 0.1x on a GPU (the same code runs there when
    ``jax.default_backend()`` is ``gpu``).
``dt``
    The largest Euler dt per level that survives ``--dt-steps`` steps of the
    real protocol (remeshing every 5 blocks), by bisection in log dt, for the
    biconcave start and for the chi* = 0.5 window. Measured here, not
    imported from ``benchmarks/extremes.py`` (which uses other scenes: a
    jittered sphere and a chi* = 0.3 window). Surviving N steps is an upper
    bound: a window that survives 2000 steps can still diverge later (the
    equilibrium part shows where).
``equilibrium``
    Wall time to equilibrium and the accuracy reached, for (a) the
    unperturbed sphere (exact E_b = 8 pi kappa_b), (b) the R_p = 0.3 outside
    umbrella window at chi* = 0.5 (``umbrella.single_particle_windows`` +
    ``run_windows``) and (c) the biconcave vesicle at v = 0.65
    (``driver.reduced_volume_vesicle``), for each route. Errors of E_b,
    E_total and chi are against the reference file (``--reference``; made by
    ``--make-reference``: FIRE to a tight tolerance, at level 5 for the sphere
    and level 4 for the others, as recorded in
    ``benchmarks/data/speed_accuracy_reference.json``; unconverged entries
    are not used) and, for
    E_b of (a) and (c), also against the exact / continuum value. For every
    fast route the wall-time ratio to Euler at the same setting and whether it
    matches Euler's equilibrium (E_total within 0.1 %, chi within 0.005) are
    printed.

Routes. ``euler`` is the paper's forward Euler (eq. 18) at the paper's
dt = 0.01, gamma = 1: it follows the paper's dynamics in physical time.
``fire`` (FIRE 2.0, starting at dt = 0.01, dt_max = 0.1) only reaches the
equilibria of the same forces; its time is fictitious and its trajectory is
not the paper's. ``precond`` (the smoothed gradient flow
``integrators.SmoothedHeavyBall``, at ``PRECOND_DT`` per level) also reaches the same
equilibria in fictitious time, for particle-free membranes only: it is run for
the sphere and the biconcave vesicle, not for the window (``WINDOW_ROUTES``), nor
in the batch part. Where Euler at dt = 0.01 diverges (measured: the level-4
biconcave start and the umbrella windows, see ``dt``), the ``euler`` route is
rerun at the next of ``--euler-dts`` and the row says which dt it used; the
diverged attempts are rows too.

Penalties of the biconcave vesicle: Table 1's kappa_a = 1, kappa_v = 2 are
penalties that let the vesicle settle at v = 0.703 instead of 0.65, so (c)
uses kappa_a = kappa_v = 100 (v within 0.1 %), as the shape-diagram
benchmark and tests do. The sphere (a) keeps Table 1 (v = 1 is exact there).

Timings: the CPU is shared with other processes, so every ratio is measured
side by side in one process and the medians are reported; wall times to
equilibrium are single runs (the step counts beside them are noise-free).

Run from the repository root::

    python benchmarks/speed_accuracy.py --quick          # levels 3-4 (see docs/performance.md for its time)
    python benchmarks/speed_accuracy.py                  # full: levels 3-6 (hours; see --help)
    python benchmarks/speed_accuracy.py --parts kernel compile --levels 3 4 5 6
    python benchmarks/speed_accuracy.py --make-reference --ref-level 4 --ref-scenes window biconcave
    python benchmarks/speed_accuracy.py --plot-only runs/*/speed_accuracy.csv   # merge runs into one plot

Writes ``OUT/speed_accuracy.csv`` (one row per measurement, a ``part``
column), ``OUT/speed_accuracy.md`` (the tables) and the plot ``--plot``
(default ``docs/speed_accuracy.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import math
import os
import pathlib
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle as jv  # noqa: F401  (enables float64)
from jaxvesicle import driver, dynamics as D, energies as E, remesh as R, umbrella as U
from jaxvesicle import io as jio
from jaxvesicle import engine, integrators as I
from jaxvesicle import mesh as M
from jaxvesicle import shapes

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
REFERENCE_FILE = HERE / "data" / "speed_accuracy_reference.json"
CONTINUUM_FILE = ROOT / "tests" / "data" / "shapes_h0.csv"


def _load_sibling(name):
    """Import ``benchmarks/<name>.py`` (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


bench_forces = _load_sibling("forces")

# ---------------------------------------------------------------------------
# the scenes

PAPER_DT = 0.01
BICONCAVE_V = 0.65
BICONCAVE_KAPPA = 100.0          # kappa_a = kappa_v for (c); see the module docstring
WINDOW_TARGET = 0.5
WINDOW_RADIUS = 0.3
WINDOW_START = {"start": "wrapped"}
"""How the umbrella-window scene starts (``--window-start``; tables in docs/performance.md
measured before the wrapped start existed used "touching")."""
MATCH_E_REL = 1e-3               # a fast route matches Euler: E_total within 0.1 %
MATCH_CHI = 5e-3                 # and chi within 0.005
SCENES = ("sphere", "window", "biconcave")
ROUTES = ("euler", "fire", "precond")
WINDOW_ROUTES = ("euler", "fire")   # precond windows lose contact (docs/numerics.md: Routes); not timed for windows
PRECOND_DT = {2: 0.05, 3: 0.05, 4: 0.05, 5: 0.02, 6: 0.005}
"""dt of the precond route per level (measured stable on the v = 0.65 vesicle at levels 3-5: 0.07
diverges at level 3 and 0.1 at level 4; levels 2 and 6 are not measured)."""


def route_dt(route, level):
    """The dt a fast route runs at: Table 1's 0.01 for FIRE, `PRECOND_DT` for precond."""
    return PRECOND_DT[level] if route == "precond" else PAPER_DT
NORM = float(E.energy_norm(0.01))   # 8 pi kappa_b with Table 1


def membrane_problem(level, dtype, force_mode, *, v=BICONCAVE_V, kappa=BICONCAVE_KAPPA, dt=PAPER_DT):
    """``(state, faces, params, terms)`` of the particle-free vesicle at reduced volume v.

    v = 1 gives the sphere of scene (a) with Table 1 penalties (kappa_a = 1,
    kappa_v = 2); v < 1 the oblate start of scene (c) with
    kappa_a = kappa_v = ``kappa``.
    """
    A0 = 4.0 * np.pi
    if v >= 0.999:
        mesh = shapes.spheroid(level, 1.0, area=A0)
        ka, kv = 1.0, 2.0
    else:
        mesh = shapes.spheroid_with_reduced_volume(level, v, "oblate", area=A0)
        ka, kv = kappa, kappa
    terms = D.Terms(bending=True, area=True, volume=True, force_mode=force_mode)
    params = D.make_params(kappa_a=ka, kappa_v=kv, A0=A0, V0=driver.volume_for_reduced_volume(v, A0),
                           dt=dt, dtype=dtype)
    return D.init_state(np.asarray(mesh.vertices), dtype=dtype), mesh.faces, params, terms


def window_batch(level, dtype, force_mode, targets=(WINDOW_TARGET,), dt=PAPER_DT, start=None):
    """The R_p = 0.3 outside umbrella windows (`umbrella.single_particle_windows`; ``start``
    None: `WINDOW_START`)."""
    start = start or WINDOW_START["start"]
    return U.single_particle_windows(list(targets), radius=WINDOW_RADIUS, side="outside", level=level,
                                     force_mode=force_mode, dtype=getattr(jnp, dtype), dt=dt, start=start)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def window_problem(level, dtype, force_mode, dt=PAPER_DT):
    """``(state, faces, params, terms)`` of one chi* = 0.5 window (no batch axis)."""
    b = window_batch(level, dtype, force_mode, dt=dt)
    return _take(b.state, 0), b.faces[0], _take(b.params, 0), b.terms


# ---------------------------------------------------------------------------
# timing helpers


def _ready(out):
    jax.block_until_ready(out)
    return out


def paired_ratio(fn_a, fn_b, repeats, with_min=False):
    """Median of ``t(fn_a) / t(fn_b)`` over alternating calls, and both medians (s).

    ``with_min``: also the ratio of the two fastest calls (less sensitive to load).

    Each repeat calls a then b (the order alternates between repeats), so a
    burst of load from another process lands on both sides of most pairs.
    """
    fn_a()
    fn_b()
    ta, tb, ratios = [], [], []
    for k in range(repeats):
        pair = []
        for fn in ((fn_a, fn_b) if k % 2 == 0 else (fn_b, fn_a)):
            t0 = time.perf_counter()
            fn()
            pair.append(time.perf_counter() - t0)
        a, b = pair if k % 2 == 0 else pair[::-1]
        ta.append(a)
        tb.append(b)
        ratios.append(a / b)
    out = (statistics.median(ratios), statistics.median(ta), statistics.median(tb))
    return out + (min(ta) / min(tb),) if with_min else out


def median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def write_table_csv(paths, meta: list, rows: list) -> None:
    """Write ``rows`` (dicts, the first one's keys the header) under the comment lines ``meta``
    (``# command: ...``, ``# note: ...``: docs/gen_tables.py's format) to each of ``paths``."""
    import csv

    for path in paths:
        with open(path, "w", newline="") as fh:
            fh.write("\n".join(meta) + "\n")
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {path}")


# ---------------------------------------------------------------------------
# report helpers


def header(mode):
    """Machine, cores, JAX version (the forces benchmark's header) and the mode."""
    lines = bench_forces.header().replace("# jaxvesicle force benchmark",
                                          "# jaxvesicle speed and accuracy benchmark").splitlines()
    lines.append(f"mode:    {mode}")
    lines.append(f"load:    {load()} (1/5/15-min load average at the start; 2 cores)")
    lines.append(f"x64:     {jax.config.jax_enable_x64}")
    lines.append("timings: the CPU is shared; ratios are measured side by side in one process "
                 "(medians of alternating calls)")
    return "\n".join(lines)


def load():
    """The 1/5/15-minute load average as text (the CPU is shared with other jobs)."""
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def md_table(rows, cols, fmts=None):
    """A markdown table of ``rows`` (dicts) over ``cols``; ``fmts`` maps a column to a format."""
    fmts = fmts or {}

    def cell(r, c):
        v = r.get(c)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "n/a"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if c in fmts and isinstance(v, (int, float)):
            return format(v, fmts[c])
        return str(v)

    out = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    out += ["| " + " | ".join(cell(r, c) for c in cols) + " |" for r in rows]
    return "\n".join(out)


class Report:
    """Collects the rows (for the CSV) and the printed tables (for the .md)."""

    def __init__(self):
        self.rows, self.text = [], []

    def say(self, s=""):
        print(s, flush=True)
        self.text.append(s)

    def table(self, part, rows, cols, fmts=None, title=None):
        for r in rows:
            self.rows.append({"part": part, **r})
        if title:
            self.say(f"\n## {title}\n")
        self.say(md_table(rows, cols, fmts))


# ---------------------------------------------------------------------------
# part: kernel


def part_kernel(rep, levels, dtypes, repeats):
    rows = []
    nb = bench_forces.numba
    if nb is None:
        rep.say("numba is not installed: the kernel part needs it (pip install -e '.[bench]')")
        return rows
    for level in levels:
        mesh = M.icosphere(level)
        for dtype in dtypes:
            x_np = bench_forces.perturbed(mesh.vertices).astype(dtype)
            x, faces = jnp.asarray(x_np), jnp.asarray(mesh.faces)
            center = jnp.asarray(bench_forces.CENTER, dtype=dtype)
            fn, t_c = bench_forces.compile_timed(bench_forces.analytic_force, (x, faces, center))
            nb_args = (np.ascontiguousarray(x_np), mesh.faces,
                       bench_forces.numba_constants(bench_forces.KAPPA_B, x_np.dtype))
            ratio, t_jax, t_nb, rmin = paired_ratio(lambda: _ready(fn(x, faces, center)),
                                                    lambda: bench_forces.bending_loop(*nb_args), repeats,
                                                    with_min=True)
            rows.append(dict(level=level, V=mesh.vertices.shape[0], dtype=dtype, compile_s=t_c,
                             analytic_ms=1e3 * t_jax, numba_bending_ms=1e3 * t_nb,
                             ratio_to_numba=ratio, ratio_of_fastest=rmin,
                             ns_per_vertex=1e9 * t_jax / mesh.vertices.shape[0]))
    cols = ["level", "V", "dtype", "compile_s", "analytic_ms", "numba_bending_ms", "ratio_to_numba",
            "ratio_of_fastest", "ns_per_vertex"]
    rep.table("kernel", rows, cols, dict(compile_s=".2f", analytic_ms=".3f", numba_bending_ms=".3f",
                                         ratio_to_numba=".2f", ratio_of_fastest=".2f", ns_per_vertex=".1f"),
              title="Kernel: all analytic forces vs a numba bending-energy loop (paired medians)")
    for dtype in dtypes:
        rs = [r for r in rows if r["dtype"] == dtype]
        if len(rs) >= 2:
            k = np.polyfit(np.log([r["V"] for r in rs]), np.log([r["analytic_ms"] for r in rs]), 1)[0]
            big = [r for r in rs if r["level"] >= 4]
            kb = (np.polyfit(np.log([r["V"] for r in big]), np.log([r["analytic_ms"] for r in big]), 1)[0]
                  if len(big) >= 2 else float("nan"))
            rep.say(f"\n{dtype}: analytic time ~ V^{k:.2f} over levels {[r['level'] for r in rs]}"
                    f" (V^{kb:.2f} from level 4 up; 1.00 is linear)")
    t5 = [r for r in rows if r["level"] == 5 and r["dtype"] == "float64"]
    if t5:
        rep.say(f"target 1 (level 5, float64, <= 6x numba): {t5[0]['ratio_to_numba']:.2f}x -> "
                f"{'met' if t5[0]['ratio_to_numba'] <= 6 else 'NOT met'}")
    return rows


# ---------------------------------------------------------------------------
# part: step (and its compile time)


def _block_fn(scene, level, dtype, mode, route, n_steps):
    """A zero-argument callable running one jitted block, plus its first call's wall and CPU time."""
    if scene == "window":
        s, f, p, t = window_problem(level, dtype, mode)
    else:
        s, f, p, t = membrane_problem(level, dtype, mode)
    f = jnp.asarray(f, jnp.int32)
    integ = I.route(route)
    carry = integ.init(s, p)
    run = lambda: _ready(I.run_block(carry, f, p, integrator=integ, n_steps=n_steps, terms=t)[1].energies)  # noqa: E731
    t0, c0 = time.perf_counter(), time.process_time()
    run()
    return run, time.perf_counter() - t0, time.process_time() - c0


def cpu_time(fn):
    """CPU seconds of this process (all threads) for one call of ``fn``."""
    c0 = time.process_time()
    fn()
    return time.process_time() - c0


def step_combos(quick, dtypes, modes, routes):
    """(dtype, mode, route) combinations of the step part: all of them, or in quick mode
    float64/analytic with every route plus one change at a time (dtype, force mode) with Euler."""
    every = [(d, m, r) for d in dtypes for m in modes for r in routes]
    if not quick:
        return every
    return [c for c in every if c[1:] == ("analytic", c[2]) and c[0] == "float64"
            or (c[2] == "euler" and (c[0] == "float64" or c[1] == "analytic"))]


def part_step(rep, levels, combos, repeats, n_steps=50):
    rows = []
    for level in levels:
        V = M.icosphere(level).vertices.shape[0]
        for scene in ("membrane", "window"):
            for dtype, mode, route in combos:
                if scene == "window" and route not in WINDOW_ROUTES:
                    continue
                run, first, _ = _block_fn(scene, level, dtype, mode, route, n_steps)
                steady = median_time(run, repeats)
                rows.append(dict(scene=scene, level=level, V=V, dtype=dtype, force_mode=mode, route=route,
                                 ms_per_step=1e3 * steady / n_steps,
                                 us_per_vertex_step=1e6 * steady / n_steps / V, compile_s=first - steady))
                print(f"  step {scene} L{level} {dtype} {mode} {route}: {rows[-1]['ms_per_step']:.3f} ms",
                      flush=True)
    cols = ["scene", "level", "V", "dtype", "force_mode", "route", "ms_per_step", "us_per_vertex_step",
            "compile_s"]
    rep.table("step", rows, cols, dict(ms_per_step=".3f", us_per_vertex_step=".3f", compile_s=".2f"),
              title=f"Time per step ({n_steps}-step jitted blocks, median of {repeats})")
    return rows


# ---------------------------------------------------------------------------
# part: compile


class CompileCounter(logging.Handler):
    """Counts XLA compilations while ``jax_log_compiles`` is on."""

    def __init__(self):
        super().__init__(level=logging.DEBUG)
        self.names = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.names.append(msg.split(" ")[1])

    def __enter__(self):
        self._prev = jax.config.jax_log_compiles
        jax.config.update("jax_log_compiles", True)
        self._loggers = [logging.getLogger("jax")]
        for lg in self._loggers:
            lg.addHandler(self)
        return self

    def __exit__(self, *exc):
        for lg in self._loggers:
            lg.removeHandler(self)
        jax.config.update("jax_log_compiles", self._prev)


def sweep_compiles(level=2, steps=200):
    """Compilations during parameter sweeps after a first run (should be 0 each).

    Returns a list of ``(what, first_run_compiles, sweep_compiles, n_sweep_values)``.
    """
    out = []
    # (1) driver.relax over moduli and dt (the biconcave scene)
    def relax_once(kb, dt, kappa):
        s, f, p, t = membrane_problem(level, "float64", "analytic", kappa=kappa, dt=dt)
        p = dataclasses.replace(p, kappa_b=jnp.asarray(kb, p.kappa_b.dtype))
        driver.relax(s, f, p, t, block_steps=50, max_steps=steps, remesh_every=2)

    with CompileCounter() as c0:
        relax_once(0.01, 0.01, 100.0)
    with CompileCounter() as c1:
        for kb, dt, kappa in ((0.02, 0.005, 50.0), (0.005, 0.002, 200.0), (0.015, 0.008, 10.0)):
            relax_once(kb, dt, kappa)
    out.append(("driver.relax: kappa_b, dt, kappa_a = kappa_v", len(c0.names), len(c1.names), 3, c1.names))
    # (2) umbrella.run_windows over targets (and k_chi), same number of windows
    def windows_once(targets, k_chi):
        b = U.single_particle_windows(targets, level=level, k_chi=k_chi, start="touching")
        U.run_windows(b, route="fire", block_steps=50, max_steps=steps, remesh_every=2)

    with CompileCounter() as c0:
        windows_once([0.3, 0.6], 10.0)
    with CompileCounter() as c1:
        for targets, k in (([0.2, 0.5], 5.0), ([0.4, 0.8], 20.0), ([0.1, 0.9], 10.0)):
            windows_once(targets, k)
    out.append(("umbrella.run_windows: chi* targets, k_chi (W = 2)", len(c0.names), len(c1.names), 3,
                c1.names))
    return out


def part_compile(rep, level, modes, routes):
    rows = []
    V = M.icosphere(level).vertices.shape[0]
    for scene in ("membrane", "window"):
        for mode in modes:
            for route in routes:
                if scene == "window" and route not in WINDOW_ROUTES:
                    continue
                run, first, first_cpu = _block_fn(scene, level, "float64", mode, route, 100)
                steady = median_time(run, 2)
                steady_cpu = cpu_time(run)
                rows.append(dict(scene=scene, level=level, V=V, dtype="float64", force_mode=mode,
                                 route=route, first_call_s=first, steady_call_s=steady,
                                 compile_s=first - steady, compile_cpu_s=first_cpu - steady_cpu,
                                 under_20s=first < 20.0))
                print(f"  compile {scene} L{level} {mode} {route}: first call {first:.2f} s", flush=True)
    cols = ["scene", "level", "V", "force_mode", "route", "first_call_s", "steady_call_s", "compile_s",
            "compile_cpu_s", "under_20s"]
    rep.table("compile", rows, cols, dict(first_call_s=".2f", steady_call_s=".3f", compile_s=".2f",
                                          compile_cpu_s=".2f"),
              title=f"Compile time: first call of a 100-step block at level {level} (float64; "
                    "compile_s = first minus steady call in wall time; compile_cpu_s the same in this "
                    "process's CPU time, which other jobs on the machine inflate much less)")
    sw = sweep_compiles()
    srows = [dict(sweep=w, first_run_compiles=a, sweep_compiles=b, values=n,
                  recompiled=", ".join(sorted(set(names))) or "-") for w, a, b, n, names in sw]
    rep.table("compile_sweep", srows, ["sweep", "values", "first_run_compiles", "sweep_compiles",
                                       "recompiled"],
              title="Parameter sweeps after a first run (level 2; compilations counted with jax_log_compiles)")
    ok = all(r["under_20s"] for r in rows) and all(r["sweep_compiles"] == 0 for r in srows)
    rep.say(f"target 4 (first call at level {level} < 20 s, sweeps compile nothing): "
            f"{'met' if ok else 'NOT met'}")
    return rows + srows


# ---------------------------------------------------------------------------
# part: batch


def _remeshed_batch(level, W, dtype="float64", route="euler"):
    """W windows (targets 0.1..0.9) whose faces differ: one FIRE block, then a remesh each."""
    b = window_batch(level, dtype, "analytic", targets=[0.1 + 0.8 * i / max(W - 1, 1) for i in range(W)])
    blk = engine.batched_block(I.FIRE, 100, b.terms)
    fs, _ = blk(jax.vmap(I.FIRE.init)(b.state, b.params), jnp.asarray(b.faces), b.params)
    xs, fcs, _ = R.regularize_batch(np.asarray(fs.state.x), b.faces)
    state = dataclasses.replace(fs.state, x=jnp.asarray(xs, fs.state.x.dtype))
    return dataclasses.replace(b, state=state, faces=np.asarray(fcs, np.int32))


def batch_measure(level, W, steps, repeats, devices=None):
    """Paired per-window-step ratio batch(W) / lone, for both routes; a list of dicts."""
    out = []
    b = _remeshed_batch(level, W)
    distinct = int(sum(not np.array_equal(b.faces[0], b.faces[w]) for w in range(1, W)))
    for route in WINDOW_ROUTES:
        s1, f1, p1 = _take(b.state, 0), jnp.asarray(b.faces[0]), _take(b.params, 0)
        integ = I.route(route)
        c1 = integ.init(s1, p1)
        lone = lambda: _ready(I.run_block(c1, f1, p1, integrator=integ, n_steps=steps, terms=b.terms)[1].energies)  # noqa: E731
        cW = jax.vmap(integ.init)(b.state, b.params)
        fW, pW = jnp.asarray(b.faces), b.params
        if devices is not None:
            place = engine.window_placer(devices, W)
            cW, fW, pW = place(cW), place(fW), place(pW)
        devs = None if devices is None else tuple(devices)
        variants = [("vmap (batching='vmap')", engine.batched_block(integ, steps, b.terms, batching="vmap")),
                    ("map (batching='map', lax.map per device)",
                     engine.batched_block(integ, steps, b.terms, batching="map", devices=devs))]
        for name, blk in variants:
            batched = lambda: _ready(blk(cW, fW, pW)[1].energies)  # noqa: E731
            ratio, t_b, t_1 = paired_ratio(batched, lone, repeats)
            out.append(dict(variant=name, route=route, level=level, W=W,
                            devices=1 if devices is None else len(devices),
                            backend=jax.default_backend(), distinct_faces=distinct + 1,
                            lone_ms_per_step=1e3 * t_1 / steps,
                            batch_ms_per_window_step=1e3 * t_b / (W * steps), ratio=ratio / W))
    return out


def _batch_worker(args):
    """Subprocess entry: the batch sharded over all host devices; prints one JSON line."""
    rows = batch_measure(args.batch_level, args.batch_size, args.batch_steps, args.repeats,
                         devices=jax.devices())
    print("BATCH_JSON " + json.dumps(rows))


def part_batch(rep, level, W, steps, repeats):
    rows = batch_measure(level, W, steps, repeats)
    ncores = U.cpu_core_count()
    if jax.default_backend() == "cpu" and ncores > 1 and W % ncores == 0:
        env = dict(os.environ)
        env["XLA_FLAGS"] = U.xla_flags_with_host_devices(env.get("XLA_FLAGS", ""), ncores)
        cmd = [sys.executable, __file__, "--_batch-worker", "--batch-level", str(level), "--batch-size", str(W),
               "--batch-steps", str(steps), "--repeats", str(repeats)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        line = [ln for ln in res.stdout.splitlines() if ln.startswith("BATCH_JSON ")]
        if res.returncode != 0 or not line:
            rep.say(f"sharded batch worker failed (rc {res.returncode}):\n{res.stderr[-2000:]}")
        else:
            for r in json.loads(line[0][len("BATCH_JSON "):]):
                r["variant"] = r["variant"].split(" (")[0] + f" sharded over {r['devices']} host devices"
                rows.append(r)
    cols = ["variant", "route", "level", "W", "distinct_faces", "backend", "lone_ms_per_step",
            "batch_ms_per_window_step", "ratio"]
    rep.table("batch", rows, cols, dict(lone_ms_per_step=".3f", batch_ms_per_window_step=".3f", ratio=".2f"),
              title=f"Batch: a window-step in a batch of {W} vs a lone window-step (level {level}, "
                    f"{steps}-step blocks, paired medians)")
    target = 0.1 if jax.default_backend() == "gpu" else 0.8  # the targets
    best = min((r["ratio"] for r in rows if r["route"] == "euler"), default=float("nan"))
    rep.say(f"target 2 ({jax.default_backend()}: <= {target}x): best Euler ratio {best:.2f}x -> "
            f"{'met' if best <= target else 'NOT met'}")
    return rows


# ---------------------------------------------------------------------------
# part: dt


def survives(scene, level, dt, steps, dtype="float64", mode="analytic"):
    """True if Euler at ``dt`` runs ``steps`` steps of the real protocol without diverging
    (and, for a window, without losing contact: chi > 0.02)."""
    if scene == "window":
        b = window_batch(level, dtype, mode, dt=dt)
        out = U.run_windows(b, route="euler", block_steps=100, max_steps=steps, e_tol=0.0)
        # an unstable dt can also throw the membrane out of the Morse well without a NaN
        # (chi -> 1e-17 at level 3): that is unstable too (the rule of benchmarks/extremes.py)
        return not out[0]["status"].startswith("diverged") and out[0]["chi"] > 0.02
    s, f, p, t = membrane_problem(level, dtype, mode, dt=dt)
    try:
        driver.relax(s, f, p, t, route="euler", block_steps=100, max_steps=steps, e_tol=0.0)
    except driver.DivergenceError:
        return False
    return True


def largest_stable_dt(scene, level, steps, lo=1e-4, hi=0.2, iters=7):
    """Bisection in log dt between a stable ``lo`` and an unstable ``hi``; returns (lo, hi)."""
    if not survives(scene, level, lo, steps):
        return float("nan"), lo
    if survives(scene, level, hi, steps):
        return hi, float("inf")
    for _ in range(iters):
        mid = math.sqrt(lo * hi)
        if survives(scene, level, mid, steps):
            lo = mid
        else:
            hi = mid
    return lo, hi


def part_dt(rep, levels, steps, scenes=("biconcave", "window")):
    rows = []
    for level in levels:
        for scene in scenes:
            t0 = time.perf_counter()
            lo, hi = largest_stable_dt(scene, level, steps)
            rows.append(dict(scene=scene, level=level, V=M.icosphere(level).vertices.shape[0],
                             steps=steps, stable_dt=lo, unstable_dt=hi,
                             paper_dt_stable=bool(lo >= PAPER_DT), seconds=time.perf_counter() - t0))
            print(f"  dt {scene} L{level}: stable {lo:.3g}, unstable {hi:.3g}", flush=True)
    rep.table("dt", rows, ["scene", "level", "V", "steps", "stable_dt", "unstable_dt", "paper_dt_stable",
                           "seconds"], dict(stable_dt=".3g", unstable_dt=".3g", seconds=".0f"),
              title=f"Largest stable Euler dt (survives {steps} steps of the real protocol, bisection "
                    "in log dt, float64 analytic)")
    return rows


# ---------------------------------------------------------------------------
# part: equilibrium


def continuum_biconcave():
    """E_b / (8 pi kappa_b) of the axisymmetric oblate minimiser at v = 0.65 (shapes_h0.csv)."""
    import csv

    rows = [ln for ln in CONTINUUM_FILE.read_text().splitlines() if not ln.startswith("#")]
    for r in csv.DictReader(rows):
        if abs(float(r["v"]) - BICONCAVE_V) < 1e-9:
            return float(r["oblate"])
    raise KeyError(f"v = {BICONCAVE_V} not in {CONTINUUM_FILE}")


def _relax_scene(scene, level, dtype, mode, route, *, max_steps, tight, dt):
    if scene == "window":
        b = window_batch(level, dtype, mode, dt=dt)
        kw = dict(e_tol=1e-5, chi_tol=5e-4, patience=3) if tight else {}
        t0 = time.perf_counter()
        w = U.run_windows(b, route=route, max_steps=max_steps, **kw)[0]
        return dict(E_b=w["E_bending"], E_total=w["E_total"], chi=w["chi"], steps=w["steps"],
                    status=w["status"], converged=w["converged"], wall_s=time.perf_counter() - t0)
    s, f, p, t = membrane_problem(level, dtype, mode, v=1.0 if scene == "sphere" else BICONCAVE_V, dt=dt)
    kw = dict(e_tol=1e-6, patience=3) if tight else {}
    t0 = time.perf_counter()
    try:
        res = driver.relax(s, f, p, t, route=route, max_steps=max_steps, **kw)
    except driver.DivergenceError as exc:
        return dict(E_b=float("nan"), E_total=float("nan"), chi=float("nan"), steps=exc.step,
                    status=f"diverged at step {exc.step}", converged=False, wall_s=time.perf_counter() - t0)
    last = res.last
    return dict(E_b=last["E_bending"], E_total=last["E_total"], chi=float("nan"), steps=last["step"],
                status=res.reason, converged=res.converged, wall_s=res.wall_time_s,
                reduced_volume=last["reduced_volume"])


def run_equilibrium(scene, level, dtype, mode, route, *, max_steps, tight=False, dt=PAPER_DT):
    """Relax one scene to equilibrium; a dict with energies, chi, steps, wall time and status.

    Everything is compiled first by a one-block run of the same configuration
    (its time is ``compile_s``), so ``wall_s`` is the warm wall time of the run
    itself: blocks, host remeshing and checks.
    """
    t0 = time.perf_counter()
    _relax_scene(scene, level, dtype, mode, route, max_steps=100, tight=tight, dt=dt)
    compile_s = time.perf_counter() - t0
    r = _relax_scene(scene, level, dtype, mode, route, max_steps=max_steps, tight=tight, dt=dt)
    r["compile_s"] = compile_s
    return r


def make_reference(rep, level, max_steps, path, scenes=SCENES):
    """FIRE at ``level`` to a tight tolerance for ``scenes``; merged into the JSON at ``path``."""
    path = pathlib.Path(path)
    old = json.loads(path.read_text()) if path.is_file() else {}
    ref = {"level": "per scene", "route": "fire", "dtype": "float64", "force_mode": "analytic",
           "tolerance": "relax: e_tol 1e-6, patience 3; windows: e_tol 1e-5, chi_tol 5e-4, patience 3",
           "jax": jax.__version__, "scenes": {}}
    ref["scenes"].update(old.get("scenes", {}))
    for scene in scenes:
        r = run_equilibrium(scene, level, "float64", "analytic", "fire", max_steps=max_steps, tight=True)
        r["level"] = level
        ref["scenes"][scene] = r
        rep.say(f"reference {scene} (level {level}): {r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(ref, indent=1, default=float) + "\n")  # after every scene
    rep.say(f"reference written to {path}")
    return ref


def part_equilibrium(rep, grid, reference, max_steps, euler_dts):
    """``grid``: list of (scene, level, dtype, mode, route) to run."""
    rows = []
    exact = {"sphere": 1.0, "biconcave": continuum_biconcave()}
    rs = {k: v for k, v in (reference["scenes"] if reference else {}).items() if v.get("converged")}
    for scene, level, dtype, mode, route in grid:
        dts = euler_dts if route == "euler" else [route_dt(route, level)]
        for k, dt in enumerate(dts):
            r = run_equilibrium(scene, level, dtype, mode, route, max_steps=int(max_steps * PAPER_DT / dt), dt=dt)
            r.update(scene=scene, level=level, dtype=dtype, force_mode=mode, route=route, dt=dt)
            print(f"  eq {scene} L{level} {dtype} {mode} {route} dt={dt}: {r['status']}, "
                  f"{r['steps']} steps, {r['wall_s']:.1f} s", flush=True)
            if not r["status"].startswith("diverged") or k == len(dts) - 1:
                break
            r["ms_per_step"] = 1e3 * r["wall_s"] / max(r["steps"], 1)
            rows.append(r)  # the diverged attempt is reported too
        ref = rs.get(scene)
        if ref:
            r["err_E_b"] = (r["E_b"] - ref["E_b"]) / abs(ref["E_b"])
            r["err_E_total"] = (r["E_total"] - ref["E_total"]) / abs(ref["E_total"])
            r["err_chi"] = r["chi"] - ref["chi"] if scene == "window" else float("nan")
        if scene in exact:
            r["err_E_b_exact"] = (r["E_b"] / NORM - exact[scene]) / exact[scene]
        r["ms_per_step"] = 1e3 * r["wall_s"] / max(r["steps"], 1)
        rows.append(r)
    # route comparison: each fast route against Euler at the same setting
    for r in rows:
        if r["route"] == "euler" or r["status"] != "converged":
            continue
        # only a converged Euler run defines "the same equilibrium" (a step-budget run has not arrived)
        eul = [e for e in rows if e["route"] == "euler" and e["status"] == "converged"
               and all(e[k] == r[k] for k in ("scene", "level", "dtype", "force_mode"))]
        if not eul:
            continue
        e = eul[0]
        r["speedup_vs_euler"] = e["wall_s"] / r["wall_s"]
        r["steps_ratio_vs_euler"] = e["steps"] / max(r["steps"], 1)
        r["dE_total_vs_euler"] = (r["E_total"] - e["E_total"]) / abs(e["E_total"])
        r["dchi_vs_euler"] = r["chi"] - e["chi"] if r["scene"] == "window" else float("nan")
        r["matches_euler"] = bool(abs(r["dE_total_vs_euler"]) <= MATCH_E_REL and
                                  (r["scene"] != "window" or abs(r["dchi_vs_euler"]) <= MATCH_CHI))
    cols = ["scene", "level", "dtype", "force_mode", "route", "dt", "status", "steps", "compile_s", "wall_s",
            "ms_per_step",
            "E_b", "E_total", "chi", "err_E_b", "err_E_total", "err_chi", "err_E_b_exact",
            "speedup_vs_euler", "dE_total_vs_euler", "dchi_vs_euler", "matches_euler"]
    src = ("reference: FIRE to a tight tolerance (" + reference["tolerance"] + ") at level "
           + ", ".join(f"{k} {v.get('level', reference.get('level'))}" for k, v in rs.items())
           if reference else "no reference file: errors against it are n/a")
    rep.table("equilibrium", rows, cols,
              dict(compile_s=".1f", wall_s=".1f", ms_per_step=".3f", E_b=".5f", E_total=".5f", chi=".4f", err_E_b="+.2e",
                   err_E_total="+.2e", err_chi="+.4f", err_E_b_exact="+.2e", speedup_vs_euler=".1f",
                   dE_total_vs_euler="+.1e", dchi_vs_euler="+.4f"),
              title=f"Time to equilibrium and accuracy ({src}; err_E_b_exact: against 8 pi kappa_b for the "
                    f"sphere and the continuum minimiser {exact['biconcave']:.6f} x 8 pi kappa_b for the "
                    "biconcave)")
    for scene in ("window", "biconcave"):
        cand = [r for r in rows if r["scene"] == scene and r.get("matches_euler") is not None]
        if not cand and any(r["scene"] == scene for r in rows):
            rep.say(f"target 3 ({scene}): no comparison: Euler did not converge at any dt tried "
                    f"({euler_dts}), or no fast route converged")
        if cand:
            best = max(cand, key=lambda r: r["speedup_vs_euler"])
            ok = best["matches_euler"] and best["speedup_vs_euler"] >= 10
            rep.say(f"target 3 ({scene}): best fast route {best['route']} at level {best['level']} "
                    f"{best['dtype']} {best['force_mode']}: {best['speedup_vs_euler']:.1f}x faster in wall time, "
                    f"dE_total {best['dE_total_vs_euler']:+.1e}"
                    + (f", dchi {best['dchi_vs_euler']:+.4f}" if scene == "window" else "")
                    + f" -> {'met' if ok else 'NOT met'}")
    return rows


def default_grid(quick, levels, dtypes, modes, routes):
    """The (scene, level, dtype, mode, route) runs of the equilibrium part.

    The sphere runs every combination at every level (quick: float64/analytic with
    both routes, and the other dtype/force-mode combinations with FIRE at level 4). The window
    and the biconcave vesicle run both routes in float64/analytic at levels
    <= 4 (quick) or <= 5 (full; Euler to equilibrium at level 6 would take
    hours), and FIRE for the other dtype/force-mode combinations at level 4.
    """
    grid = [("sphere", lv, dt, md, rt) for lv in levels for dt in dtypes for md in modes for rt in routes
            if not quick or (dt, md) == ("float64", "analytic") or (lv == 4 and rt == "fire")]
    top = 4 if quick else 5
    for scene in ("window", "biconcave"):
        grid += [(scene, lv, "float64", "analytic", rt) for lv in levels if lv <= top for rt in routes
                 if scene != "window" or rt in WINDOW_ROUTES]
        grid += [(scene, 4, dt, md, "fire") for dt in dtypes for md in modes
                 if (dt, md) != ("float64", "analytic") and "fire" in routes]
    return grid


# ---------------------------------------------------------------------------
# plot


def load_rows(paths):
    """Rows of earlier ``speed_accuracy.csv`` files (numbers parsed back), for ``--plot-only``."""
    import csv

    def conv(v):
        if v in ("", None):
            return None
        if v in ("True", "False"):
            return v == "True"
        try:
            return int(v)
        except ValueError:
            try:
                return float(v)
            except ValueError:
                return v

    rows = []
    for p in paths:
        with open(p, newline="") as fh:
            rows += [{k: conv(v) for k, v in r.items()} for r in csv.DictReader(fh)]
    return rows


def _latest(rows, key):
    """One row per ``key`` (a tuple of column names): the last one, so a later run replaces an
    earlier one when several CSVs are merged (``--plot-only``); sorted by the key."""
    out = {}
    for r in rows:
        out[tuple(r[k] for k in key)] = r
    return [out[k] for k in sorted(out)]


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    ax = axes[0]
    step = [r for r in rows if r["part"] == "step"]
    for key in sorted({(r["scene"], r["dtype"], r["force_mode"], r["route"]) for r in step}):
        rs = sorted((r for r in step if (r["scene"], r["dtype"], r["force_mode"], r["route"]) == key),
                    key=lambda r: r["V"])
        ax.loglog([r["V"] for r in rs], [r["ms_per_step"] for r in rs], "o-" if key[0] == "window" else "s--",
                  label=" ".join(key), lw=1, ms=3)
    kern = _latest([r for r in rows if r["part"] == "kernel" and r["dtype"] == "float64"], ("level",))
    if kern:
        ax.loglog([r["V"] for r in kern], [r["numba_bending_ms"] for r in kern], "k:", lw=2,
                  label="numba bending energy alone")
        ax.loglog([r["V"] for r in kern], [r["analytic_ms"] for r in kern], "k-", lw=2,
                  label="all analytic forces, one evaluation")
    ax.set_xlabel("vertices V")
    ax.set_ylabel("ms per step")
    ax.set_title("Cost per step")
    ax.legend(fontsize=5, ncol=2)

    ax = axes[1]
    eq = _latest([r for r in rows if r["part"] == "equilibrium" and not str(r["status"]).startswith("diverged")],
                 ("scene", "level", "dtype", "force_mode", "route"))
    marker = {"sphere": "o", "window": "^", "biconcave": "s"}
    color = {"euler": "C0", "fire": "C1", "precond": "C2"}
    for r in eq:
        err = r.get("err_E_total")
        if err is None or not np.isfinite(err):
            err = r.get("err_E_b_exact")
        if err is None or not np.isfinite(err):
            continue
        ax.loglog(r["wall_s"], max(abs(err), 1e-7), marker[r["scene"]], color=color.get(r["route"], "C2"),
                  mfc="none" if r["dtype"] == "float32" or r["force_mode"] == "autodiff" else None)
        ax.annotate(f"L{r['level']}", (r["wall_s"], max(abs(err), 1e-7)), fontsize=6)
    for s, m in marker.items():
        ax.plot([], [], m, color="gray", label=s)
    for rt, c in color.items():
        ax.plot([], [], "o", color=c, label=rt)
    ax.set_xlabel("wall time to equilibrium (s)")
    ax.set_ylabel("|relative error of E_total| vs reference")
    ax.set_title("Accuracy vs time (open: float32 or autodiff)")
    ax.legend(fontsize=6)

    ax = axes[2]
    dt = [r for r in rows if r["part"] == "dt"]
    for scene in sorted({r["scene"] for r in dt}):
        rs = sorted((r for r in dt if r["scene"] == scene), key=lambda r: r["level"])
        ax.semilogy([r["level"] for r in rs], [r["stable_dt"] for r in rs], "o-", label=scene)
    ax.axhline(PAPER_DT, color="k", ls=":", label="paper dt = 0.01")
    ax.set_xlabel("icosphere level")
    ax.set_ylabel("largest stable Euler dt")
    ax.set_title("Euler stability")
    ax.legend(fontsize=7)
    fig.suptitle(f"jaxvesicle speed and accuracy (jax {jax.__version__}, {bench_forces.cpu_model()})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------
# main

PARTS = ("kernel", "step", "compile", "batch", "dt", "equilibrium")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="levels 3-4 and a few combinations (< 10 min)")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--levels", type=int, nargs="+", help="icosphere levels (quick: 3 4; full: 3 4 5 6)")
    ap.add_argument("--dtypes", nargs="+", choices=["float32", "float64"], default=["float32", "float64"])
    ap.add_argument("--modes", nargs="+", choices=["analytic", "autodiff"],
                    default=["analytic", "autodiff"])
    ap.add_argument("--routes", nargs="+", choices=list(ROUTES), default=list(ROUTES))
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats (quick 7, full 11)")
    ap.add_argument("--compile-level", type=int, default=5)
    ap.add_argument("--batch-level", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--batch-steps", type=int, default=50)
    ap.add_argument("--dt-steps", type=int, default=2000, help="steps a stable Euler dt must survive")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="step budget to equilibrium at dt = 0.01 (quick 100000, full 400000)")
    ap.add_argument("--euler-dts", type=float, nargs="+", default=None,
                    help="Euler dts tried in order until one does not diverge "
                         "(quick: 0.01 0.005 0.0025; full: 0.01 0.005 0.0025 0.001)")
    ap.add_argument("--eq", nargs="+", metavar="SCENE:LEVEL:DTYPE:MODE:ROUTE",
                    help="explicit equilibrium runs instead of the default grid, e.g. window:4:float64:analytic:fire")
    ap.add_argument("--reference", default=str(REFERENCE_FILE), help="reference JSON (see --make-reference)")
    ap.add_argument("--make-reference", action="store_true", help="compute the reference and exit")
    ap.add_argument("--ref-level", type=int, default=5)
    ap.add_argument("--ref-scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--window-start", choices=["wrapped", "touching"], default="wrapped",
                    help="how the umbrella-window scene starts (default wrapped, the landscape job's default)")
    ap.add_argument("--out", default="runs/speed_accuracy")
    ap.add_argument("--plot", default="docs/speed_accuracy.png")
    ap.add_argument("--plot-only", nargs="+", metavar="CSV",
                    help="only redraw the plot from earlier speed_accuracy.csv files (merged; for the kernel "
                         "and equilibrium panels a later file's row replaces an earlier one's)")
    ap.add_argument("--_batch-worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    WINDOW_START["start"] = a.window_start
    a.levels = a.levels or ([3, 4] if a.quick else [3, 4, 5, 6])
    a.repeats = a.repeats or (7 if a.quick else 11)
    a.max_steps = a.max_steps or (100_000 if a.quick else 400_000)
    a.euler_dts = a.euler_dts or ([0.01, 0.005, 0.0025] if a.quick else [0.01, 0.005, 0.0025, 0.001])
    if a._batch_worker:
        return _batch_worker(a)
    if a.plot_only:
        plot(load_rows(a.plot_only), pathlib.Path(a.plot))
        print(f"wrote {a.plot}")
        return 0

    rep = Report()
    rep.say(header("quick" if a.quick else "full"))
    t_start = time.perf_counter()
    if a.make_reference:
        make_reference(rep, a.ref_level, a.max_steps, a.reference, a.ref_scenes)
        return 0
    rep.say(f"levels {a.levels}, dtypes {a.dtypes}, force modes {a.modes}, routes {a.routes}, "
            f"repeats {a.repeats}, parts {a.parts}")
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for part in a.parts:
        t0 = time.perf_counter()
        if part == "kernel":
            part_kernel(rep, a.levels if not a.quick else a.levels + [5], ["float64"], a.repeats * 3)
        elif part == "step":
            part_step(rep, a.levels, step_combos(a.quick, a.dtypes, a.modes, a.routes), a.repeats)
        elif part == "compile":
            part_compile(rep, a.compile_level, a.modes, a.routes)
        elif part == "batch":
            part_batch(rep, a.batch_level, a.batch_size, a.batch_steps, a.repeats)
        elif part == "dt":
            part_dt(rep, a.levels, a.dt_steps)
        elif part == "equilibrium":
            if a.eq:
                grid = []
                for spec in a.eq:
                    sc, lv, dt_, md, rt = spec.split(":")
                    grid.append((sc, int(lv), dt_, md, rt))
            else:
                grid = default_grid(a.quick, a.levels, a.dtypes, a.modes, a.routes)
            ref_path = pathlib.Path(a.reference)
            reference = json.loads(ref_path.read_text()) if ref_path.is_file() else None
            part_equilibrium(rep, grid, reference, a.max_steps, a.euler_dts)
        rep.say(f"\n({part}: {time.perf_counter() - t0:.0f} s; load average now {load()})")
        # write after every part, so an interrupted run keeps what it measured
        cols = sorted({k for r in rep.rows for k in r}, key=lambda k: (k != "part", k))
        jio.write_csv(out / "speed_accuracy.csv", rep.rows, cols)
        (out / "speed_accuracy.md").write_text("\n".join(rep.text) + "\n")
    plot(rep.rows, pathlib.Path(a.plot))
    rep.say(f"\ntotal {time.perf_counter() - t_start:.0f} s; wrote {out / 'speed_accuracy.csv'}, "
            f"{out / 'speed_accuracy.md'}, {a.plot}")
    (out / "speed_accuracy.md").write_text("\n".join(rep.text) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
