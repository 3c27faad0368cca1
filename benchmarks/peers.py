"""Peers side by side: jaxvesicle against Mem3DG on the same meshes, in one run (issue 24).

Mem3DG (pymem3dg 0.0.7; Zhu, Lee & Rangamani) is the best-known open membrane simulator
with a Python interface. It is not a dependency of jaxvesicle: it builds from its source
distribution into its own virtual environment (the recipe: ``../shared/peers/mem3dg.md``),
and this script runs it in a subprocess of that environment's python
(`benchmarks/peers_mem3dg_worker.py`: commands and answers as JSON lines, meshes as .npz).

The model is the same on both sides: the particle-free vesicle of ``jaxvesicle relax`` at
reduced volume v = 0.9 with the stiff penalties (`config.RELAX_PRESETS`: kappa_b = 0.01,
``E_a = kappa_a (A - A0)^2 / A0``, ``E_v = kappa_v (V - V0)^2 / V0``, kappa_a = kappa_v = 100,
A0 = 4 pi, V0 from v), H0 = 0, float64. Mem3DG gets it as ``Kb = 0, Kbc = kappa_b`` and the
penalties as its tension and osmotic callbacks (tension = dE_a/dA, pressure = -dE_v/dV; the
worker's docstring has the sign conventions). The mesh is jaxvesicle's: the icosphere of each
level stretched into the prolate spheroid of discrete reduced volume 0.9
(`shapes.spheroid_with_reduced_volume`), handed to Mem3DG as ``dg.Geometry(faces, vertices)``.

Measured, for each ``--levels`` (3 4 5 6):

``evaluation``
    One full force evaluation: jaxvesicle's jitted energies and membrane forces from one
    geometry (``dynamics.energy_terms`` + ``dynamics.compute_forces``, compiled ahead of time,
    the compile time apart) against Mem3DG's ``setInputVertexPositions``,
    ``updateConfigurations``, ``computeConservativeForcing``, ``computeTotalEnergy`` and the
    forces copied out (``getMechanicalForceVec``).
``step``
    One forward-Euler step, x += dt f: jaxvesicle's jitted ``dynamics.euler_step`` (one call
    per step) against one ``dg.Euler.step(1)`` (its status and march: forces, energy, the
    move, the new geometry) without its backtracking line search. Mem3DG 0.0.7 has no FIRE
    (its integrators are Euler, conjugate gradient and velocity Verlet).

Both sides are timed in alternating batches (``--batches``; the order flips every batch), so
load from other processes lands on both alike; the table shows the medians of all calls and
the speed-up is the median of the per-batch ratios of medians.

``relax`` (``--relax-levels``, 4 by default; ``--skip-relax`` skips it)
    Wall time to the relaxed prolate vesicle from the same start, each code with its own
    route and convergence test: jaxvesicle ``driver.reduced_volume_vesicle`` (``jaxvesicle
    relax``'s defaults: the precond route at dt = 0.05, host remeshing, converged when
    max |f.n|/A < 0.05 and the relative energy rate < 1e-5 on two consecutive 100-step
    blocks; compiled first by a one-block run, reported apart) against Mem3DG's conjugate
    gradient with backtracking line search (its equilibrium route, faster than its Euler with
    line search: at level 3, 2.4 s against 8.6 s; no remeshing, as Mem3DG runs without mesh
    mutation here; first try of the line search ``0.1 l^2 / kappa_b``, l the mean edge, which
    halved the time of 0.5 l^2 / kappa_b at level 3), stopped when its error norm (``|f|^2``,
    tested after every 100 steps; the conjugate gradient's binding does not expose its own
    EXIT flag) is below ``--mem3dg-tol``, by default ``(f_tol A0)^2 / (10 V)``: an RMS force
    per mean vertex area of f_tol / sqrt(10) = 0.016, about the largest normal force density
    jaxvesicle's run ends with. The table also gives the time after which each E_total stays
    within 0.1% of its final value. Each final E_b / (8 pi kappa_b) is
    compared with the axisymmetric reference ``../shared/reference/shapes_h0.csv`` (v = 0.9,
    prolate branch), not with the other's: Mem3DG's discrete bending energy is not
    jaxvesicle's. The relax rows also give each final state's max |f.n|/A by its own forces.

Without Mem3DG (its python missing, or ``import pymem3dg`` failing there) the script says
how to get it, times jaxvesicle alone, marks the Mem3DG cells "skipped" and exits 0.

Run from the repository root::

    python benchmarks/peers.py                                   # levels 3-6, relax at level 4
    python benchmarks/peers.py --levels 4 5 --repeats 40 --skip-relax
    python benchmarks/peers.py --levels 5 --relax-levels 5 --relax-max-steps 40000 --relax-max-wall 1200
    python benchmarks/peers.py --mem3dg-python /path/to/venv/bin/python --csv out.csv
    M3DG_PYTHON=/path/to/venv/bin/python python benchmarks/peers.py --skip-relax

The default run took 371 s on the shared 2-core machine at load 3-5 (260 s of it Mem3DG's
relaxation). ``--relax-levels 5`` with ``--relax-max-wall SECONDS`` caps Mem3DG's relaxation
there (a run stopped by the cap gives a lower bound of the speed-up, marked ">=").

It writes ``--csv`` (``docs/data/peers.csv`` by default; ``# command:`` and ``# note:`` lines
first, the table of docs/performance.md "Peers side by side": run ``python docs/gen_tables.py``
after it).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import os
import pathlib
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvesicle  # noqa: F401 - enables float64
from jaxvesicle import dynamics as D
from jaxvesicle import driver
from jaxvesicle.config import RELAX_DEFAULT_DT, RELAX_PRESETS
from jaxvesicle.geometry import compute_geometry
from jaxvesicle.shapes import spheroid_with_reduced_volume

ROOT = pathlib.Path(__file__).resolve().parents[1]
WORKER = pathlib.Path(__file__).resolve().parent / "peers_mem3dg_worker.py"
RECIPE = "../shared/peers/mem3dg.md"
DEFAULT_M3DG_PYTHON = "/work/m3dg-venv/bin/python"
REFERENCE = ROOT.parent / "shared" / "reference" / "shapes_h0.csv"
REFERENCE_COPY = ROOT / "tests" / "data" / "shapes_h0.csv"   # the same file, kept with the tests
DEFAULT_CSV = ROOT / "docs" / "data" / "peers.csv"

V_REDUCED = 0.9
KAPPA_B = 0.01
KAPPA_A = RELAX_PRESETS["stiff"]["kappa_a"]
KAPPA_V = RELAX_PRESETS["stiff"]["kappa_v"]
A0 = 4.0 * np.pi
V0 = driver.volume_for_reduced_volume(V_REDUCED, A0)
STEP_DT = 1e-5          # the step benchmark's dt: small enough for level 6, the cost does not depend on it
RELAX_ROUTE = "precond"
RELAX_DT = RELAX_DEFAULT_DT[RELAX_ROUTE]
F_TOL = driver.DEFAULT_F_TOL
SKIPPED = "skipped"


# ---------------------------------------------------------------------------
# the Mem3DG worker


class Mem3DG:
    """The Mem3DG worker subprocess (`peers_mem3dg_worker.py` under Mem3DG's python)."""

    def __init__(self, python: str):
        self.python = python
        self.proc = subprocess.Popen([python, str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)

    def call(self, cmd: str, **kw) -> dict:
        try:
            self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass  # it has stopped: its last line (an import error) is still to be read
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read()
            raise RuntimeError(f"the Mem3DG worker stopped (exit {self.proc.wait()}): {err.strip()[-2000:]}")
        out = json.loads(line)
        if not out.get("ok"):
            raise RuntimeError(f"Mem3DG worker, {cmd}: {out.get('error')}")
        return out

    def close(self):
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()


def start_mem3dg(python: str):
    """``(worker, hello)`` or ``(None, reason)`` when Mem3DG cannot be run from ``python``."""
    if not (os.path.isfile(python) and os.access(python, os.X_OK)):
        return None, f"no python at {python}"
    try:
        w = Mem3DG(python)
        hello = w.call("hello")
    except (OSError, RuntimeError, json.JSONDecodeError) as exc:
        return None, str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
    return w, hello


def how_to_get_it(python: str, reason: str) -> str:
    return (f"Mem3DG is not available ({reason}), so its columns are {SKIPPED}.\n"
            f"  To compare with it, build pymem3dg 0.0.7 from its source distribution into a separate\n"
            f"  virtual environment as described in {RECIPE} (about 10 minutes on 2 cores; it is not a\n"
            f"  dependency of jaxvesicle), then pass its python with --mem3dg-python or M3DG_PYTHON\n"
            f"  (looked for: {python}). Timing jaxvesicle alone.")


# ---------------------------------------------------------------------------
# the jaxvesicle side


def model():
    """``(params, terms)`` of the v = 0.9 vesicle with the stiff penalties (`driver.reduced_volume_model`)."""
    return driver.reduced_volume_model(V_REDUCED, kappa_b=KAPPA_B, kappa_a=KAPPA_A, kappa_v=KAPPA_V, A0=A0,
                                       dt=STEP_DT)


def make_evaluation(terms):
    """Energy and membrane forces from one shared geometry: one full evaluation."""
    def evaluation(x, centers, faces, params):
        g = compute_geometry(x, faces)
        e, _ = D.energy_terms(x, centers, faces, params, terms, g)
        f, _ = D.compute_forces(x, centers, faces, params, terms, g)
        return e, f
    return evaluation


def compile_timed(fn, args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def mem3dg_times(worker, cmd, key, n, **kw):
    """The worker's per-call times (s) of ``n`` calls of ``cmd`` on system ``key``."""
    return worker.call(cmd, key=key, n=n, **kw)["times"]


def timed_calls(fn, n):
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


# ---------------------------------------------------------------------------
# interleaved timing


def paired(jax_batch, m3dg_batch, batches, per_batch):
    """Alternating batches of both sides (the order flips every batch).

    Returns ``(jax_times, m3dg_times, ratios)``; ``ratios`` are the per-batch ratios of
    medians (Mem3DG / jaxvesicle); Mem3DG's lists are empty when it is absent.
    """
    tj, tm, ratios = [], [], []
    for b in range(batches):
        order = (0, 1) if b % 2 == 0 else (1, 0)
        got = {}
        for side in order:
            if side == 0:
                got[0] = jax_batch(per_batch)
            elif m3dg_batch is not None:
                got[1] = m3dg_batch(per_batch)
        tj += got[0]
        if 1 in got:
            tm += got[1]
            ratios.append(statistics.median(got[1]) / statistics.median(got[0]))
    return tj, tm, ratios


def reference_value():
    """E_b / (8 pi kappa_b) of the axisymmetric prolate at v = 0.9 (shapes_h0.csv)."""
    path = REFERENCE if REFERENCE.exists() else REFERENCE_COPY
    with open(path) as fh:
        rows = csv.DictReader(ln for ln in fh if not ln.startswith("#"))
        for r in rows:
            if abs(float(r["v"]) - V_REDUCED) < 1e-9:
                return float(r["prolate"]), path
    raise ValueError(f"{path}: no row v = {V_REDUCED}")


# ---------------------------------------------------------------------------
# report helpers


def cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load():
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def fmt_ms(s):
    return SKIPPED if s is None else f"{1e3 * s:.3f}" if s < 0.01 else f"{1e3 * s:.2f}" if s < 1 else f"{1e3 * s:.0f}"


def ms(s):
    return SKIPPED if s is None else f"{fmt_ms(s)} ms"


def fmt_ratio(r):
    return SKIPPED if r is None else f"{r:.1f}x"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5, 6],
                    help="icosphere levels of the evaluation and step timings (default: 3 4 5 6)")
    ap.add_argument("--repeats", type=int, default=20,
                    help="timed calls per side and measurement, split over the batches (default: 20)")
    ap.add_argument("--batches", type=int, default=4,
                    help="alternating batches per measurement (default: 4)")
    ap.add_argument("--relax-levels", type=int, nargs="+", default=[4],
                    help="levels of the time to equilibrium (default: 4)")
    ap.add_argument("--skip-relax", action="store_true", help="skip the time to equilibrium")
    ap.add_argument("--relax-max-steps", type=int, default=20_000,
                    help="step budget of each relaxation, either code (default: 20000)")
    ap.add_argument("--relax-max-wall", type=float, default=None,
                    help="wall-clock budget (s) of Mem3DG's relaxation; a run that stops on it gives a lower "
                         "bound of the speed-up (default: none)")
    ap.add_argument("--mem3dg-python", default=os.environ.get("M3DG_PYTHON", DEFAULT_M3DG_PYTHON),
                    help=f"python of Mem3DG's own virtual environment (default: $M3DG_PYTHON or "
                         f"{DEFAULT_M3DG_PYTHON}); recipe: {RECIPE}")
    ap.add_argument("--mem3dg-route", choices=["cg", "euler"], default="cg",
                    help="Mem3DG's relaxation route: conjugate gradient or Euler, both with its "
                         "backtracking line search (default: cg)")
    ap.add_argument("--mem3dg-dt", type=float, default=None,
                    help="Mem3DG's characteristic step (the line search's first try; default: 0.1 l^2 / kappa_b "
                         "with l the mean edge length of the start)")
    ap.add_argument("--mem3dg-tol", type=float, default=None,
                    help="Mem3DG's tolerance on its error norm |f|^2 (default: (f_tol A0)^2 / (10 V): an RMS "
                         "force per mean vertex area of f_tol / sqrt(10))")
    ap.add_argument("--csv", default=str(DEFAULT_CSV), help=f"CSV to write (default: {DEFAULT_CSV.relative_to(ROOT)})")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.batches < 1:
        ap.error("--repeats and --batches must be >= 1")
    per_batch = max(1, math.ceil(args.repeats / args.batches))
    given = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python benchmarks/peers.py"] + [shlex.quote(a) for a in given])

    t_start = time.perf_counter()
    load_start = load()
    print("# peers side by side: jaxvesicle and Mem3DG")
    print(f"CPU:     {cpu_model()}, {len(os.sched_getaffinity(0))} usable cores")
    print(f"load:    {load_start} (1/5/15-min load average at the start)")
    print(f"jax:     {jax.__version__}, backend {jax.default_backend()}, x64 {jax.config.jax_enable_x64}")
    worker, hello = start_mem3dg(args.mem3dg_python)
    if worker is None:
        print(how_to_get_it(args.mem3dg_python, hello))
    else:
        print(f"Mem3DG:  pymem3dg {hello['pymem3dg']} (numpy {hello['numpy']}, python {hello['python']}) "
              f"from {args.mem3dg_python}")
    print(f"model:   v = {V_REDUCED} prolate start, kappa_b = {KAPPA_B}, kappa_a = {KAPPA_A}, "
          f"kappa_v = {KAPPA_V}, float64; {args.batches} alternating batches of {per_batch} calls\n", flush=True)

    params, terms = model()
    evaluation = make_evaluation(terms)
    tmp = tempfile.mkdtemp(prefix="peers-")
    rows = []
    try:
        for level in args.levels:
            mesh = spheroid_with_reduced_volume(level, V_REDUCED, "prolate", area=A0)
            V = mesh.vertices.shape[0]
            x = jnp.asarray(mesh.vertices)
            faces = jnp.asarray(mesh.faces)
            c0 = jnp.zeros((0, 3), x.dtype)
            ev, t_compile = compile_timed(evaluation, (x, c0, faces, params))
            step, _ = compile_timed(lambda s, f, p: D.euler_step(s, f, p, terms), (D.init_state(x), faces, params))
            e_jax, f_jax = ev(x, c0, faces, params)
            jax.block_until_ready(f_jax)

            def jax_eval(n):
                return timed_calls(lambda: jax.block_until_ready(ev(x, c0, faces, params)), n)

            def jax_step(n):
                s = D.init_state(x)
                out = []
                for _ in range(n):
                    t0 = time.perf_counter()
                    s = jax.block_until_ready(step(s, faces, params))
                    out.append(time.perf_counter() - t0)
                return out

            m_eval = m_step = None
            check = ""
            if worker is not None:
                mpath = os.path.join(tmp, f"mesh{level}.npz")
                np.savez(mpath, vertices=mesh.vertices, faces=mesh.faces)
                fpath = os.path.join(tmp, f"forces{level}.npy")
                info = worker.call("setup", key=level, mesh=mpath, kappa_b=KAPPA_B, kappa_a=KAPPA_A, A0=A0,
                                   kappa_v=KAPPA_V, V0=V0, forces_out=fpath)
                f_m = np.load(fpath)
                fj = np.asarray(f_jax)
                # the normal parts: the tangential ones belong to each discretisation (they only slide
                # vertices within the membrane) and differ between the two
                n = np.asarray(compute_geometry(x, faces).vertex_normal)
                fnj, fnm = np.sum(fj * n, axis=1), np.sum(f_m * n, axis=1)
                rel = np.linalg.norm(fnm - fnj) / np.linalg.norm(fnj)
                e = np.asarray(e_jax)
                check = (f"E_b {e[0]:.6f} / {info['E_bending']:.6f}, E_a {e[1]:.3e} / {info['E_area']:.3e}, "
                         f"E_v {e[2]:.3e} / {info['E_volume']:.3e} (jaxvesicle / Mem3DG); normal forces "
                         f"|f.n_Mem3DG - f.n_jaxvesicle| / |f.n_jaxvesicle| = {rel:.2e}")

                m_eval = functools.partial(mem3dg_times, worker, "eval", level)
                m_step = functools.partial(mem3dg_times, worker, "step", level, dt=STEP_DT)

            # warm-up both sides once, then the alternating batches
            jax_eval(2)
            jax_step(2)
            if worker is not None:
                m_eval(1)
                m_step(1)
            for what, fj_, fm_ in (("evaluation", jax_eval, m_eval), ("step", jax_step, m_step)):
                tj, tm, ratios = paired(fj_, fm_, args.batches, per_batch)
                rows.append(dict(what=what, level=level, V=V, jax=statistics.median(tj),
                                 m3dg=statistics.median(tm) if tm else None,
                                 ratio=statistics.median(ratios) if ratios else None, compile=t_compile))
            r_e, r_s = rows[-2], rows[-1]
            print(f"level {level} (V = {V}): evaluation {ms(r_e['jax'])} / {ms(r_e['m3dg'])} "
                  f"({fmt_ratio(r_e['ratio'])}), step {ms(r_s['jax'])} / {ms(r_s['m3dg'])} "
                  f"({fmt_ratio(r_s['ratio'])}); compile {t_compile:.2f} s "
                  f"[{time.perf_counter() - t_start:.0f} s elapsed]", flush=True)
            if check:
                print(f"  same model: {check}", flush=True)

        relax_rows = []
        if not args.skip_relax:
            ref, ref_path = reference_value()
            print(f"\ntime to equilibrium: reference E_b/(8 pi kappa_b) = {ref} (v = {V_REDUCED} prolate, "
                  f"{ref_path})", flush=True)
            for level in args.relax_levels:
                relax_rows.append(relax_both(level, worker, args, ref, tmp))
    finally:
        if worker is not None:
            worker.close()

    total = time.perf_counter() - t_start
    load_end = load()
    table = csv_rows(rows, relax_rows)
    print()
    print(markdown(table))
    print(f"\ntotal time: {total:.0f} s; load {load_start} at the start, {load_end} at the end")
    note = (f"{cpu_model()}, {len(os.sched_getaffinity(0))} usable cores, shared with other jobs; 1/5/15-min load "
            f"average {load_start} at the start and {load_end} at the end; medians of {args.batches} alternating "
            f"batches of {per_batch} calls per side; speed-up = median of the per-batch ratios "
            f"(Mem3DG / jaxvesicle); {time.strftime('%Y-%m-%d', time.gmtime())}")
    if worker is not None:
        note += f"; Mem3DG = pymem3dg {hello['pymem3dg']} built from its sdist ({RECIPE}) without OpenMP (its default): one thread, where XLA may use both cores"
    else:
        note += f"; Mem3DG not available ({hello}): its cells are {SKIPPED}, see {RECIPE}"
    write_csv(args.csv, table, command, note)
    print(f"CSV written to {args.csv}")
    return 0


def relax_both(level, worker, args, ref, tmp):
    """Both codes relax the v = 0.9 prolate start at ``level``; one dict of results."""
    mesh = spheroid_with_reduced_volume(level, V_REDUCED, "prolate", area=A0)
    V = mesh.vertices.shape[0]
    eight_pi_k = 8.0 * np.pi * KAPPA_B
    kw = dict(level=level, start="prolate", kappa_b=KAPPA_B, kappa_a=KAPPA_A, kappa_v=KAPPA_V, A0=A0,
              route=RELAX_ROUTE, dt=RELAX_DT)
    t0 = time.perf_counter()
    driver.reduced_volume_vesicle(V_REDUCED, max_steps=100, **kw)      # compiles the blocks
    warm = time.perf_counter() - t0
    res = driver.reduced_volume_vesicle(V_REDUCED, max_steps=args.relax_max_steps, **kw)
    last = res.last
    jax_hist = [(h["wall_s"], h["E_total"]) for h in res.history]
    out = dict(level=level, V=V, ref=ref, jax_wall=res.wall_time_s, jax_t01=time_within(jax_hist), jax_compile=warm,
               jax_steps=last["step"], jax_status=res.reason, jax_eb=last["E_bending"] / eight_pi_k, jax_v=last["reduced_volume"],
               jax_fn=last["max_normal_force_density"], m3dg=None)
    print(f"  level {level}: jaxvesicle {RELAX_ROUTE} {res.reason} in {last['step']} steps, {res.wall_time_s:.2f} s "
          f"(first one-block run, compile included: {warm:.1f} s); E_b/8pi kappa_b = {out['jax_eb']:.5f} "
          f"({100 * (out['jax_eb'] / ref - 1):+.2f}%), v = {last['reduced_volume']:.4f}, "
          f"max |f.n|/A = {last['max_normal_force_density']:.3g}", flush=True)
    if worker is None:
        return out
    mpath = os.path.join(tmp, f"relax{level}.npz")
    np.savez(mpath, vertices=mesh.vertices, faces=mesh.faces)
    edges = mesh.vertices[mesh.faces] - np.roll(mesh.vertices[mesh.faces], 1, axis=1)
    mean_edge = float(np.mean(np.linalg.norm(edges, axis=-1)))
    dt = args.mem3dg_dt if args.mem3dg_dt is not None else 0.1 * mean_edge ** 2 / KAPPA_B
    tol = args.mem3dg_tol if args.mem3dg_tol is not None else (F_TOL * A0) ** 2 / (10.0 * V)
    m = worker.call("relax", mesh=mpath, out=os.path.join(tmp, f"relaxed{level}.npz"), kappa_b=KAPPA_B,
                    kappa_a=KAPPA_A, A0=A0, kappa_v=KAPPA_V, V0=V0, route=args.mem3dg_route, dt=dt, tolerance=tol,
                    block_steps=100, max_steps=args.relax_max_steps, max_wall_s=args.relax_max_wall)
    out["m3dg"] = dict(wall=m["wall_s"], t01=time_within([(t, e) for t, e, _ in m["history"]]), setup=m["setup_s"],
                       steps=m["steps"], status=m["status"], eb=m["E_bending"] / eight_pi_k, v=m["reduced_volume"], fn=m["max_normal_force_density"],
                       route=args.mem3dg_route, dt=dt, tol=tol)
    mm = out["m3dg"]
    print(f"  level {level}: Mem3DG {args.mem3dg_route} {mm['status']} in {mm['steps']} steps, {mm['wall']:.2f} s "
          f"(dt {dt:.3g}, tolerance {tol:.3g}); E_b/8pi kappa_b = {mm['eb']:.5f} ({100 * (mm['eb'] / ref - 1):+.2f}%), "
          f"v = {mm['v']:.4f}, max |f.n|/A = {mm['fn']:.3g}; speed-up {mm['wall'] / out['jax_wall']:.1f}x", flush=True)
    return out


def time_within(history, rel=1e-3):
    """The first wall time of ``history [(t, E)]`` from which E stays within ``rel`` of its last value."""
    e_end = history[-1][1]
    t = history[-1][0]
    for tk, ek in reversed(history):
        if abs(ek - e_end) > rel * abs(e_end):
            break
        t = tk
    return t


HEADER = ["measurement", "level", "V", "jaxvesicle", "Mem3DG", "speed-up (Mem3DG / jaxvesicle)"]


def csv_rows(rows, relax_rows):
    """The table: one row per evaluation / step measurement, two per relaxation."""
    out = []
    names = {"evaluation": "one force evaluation, ms", "step": "one forward-Euler step, ms"}
    for what in ("evaluation", "step"):
        for r in rows:
            if r["what"] == what:
                out.append([names[what], str(r["level"]), f"{r['V']:,}", fmt_ms(r["jax"]), fmt_ms(r["m3dg"]),
                            fmt_ratio(r["ratio"])])
    for r in relax_rows:
        m = r["m3dg"]
        jax_t = f"{r['jax_wall']:.2f} ({RELAX_ROUTE}, {r['jax_status']}, {r['jax_steps']:,} steps)"
        m_t = SKIPPED if m is None else f"{m['wall']:.1f} ({m['route']}, {m['status']}, {m['steps']:,} steps)"
        # a Mem3DG run stopped by a budget took at least that long: the ratio is a lower bound
        bound = "" if m is None or m["status"] == "converged" else ">= "
        ratio = SKIPPED if m is None else f"{bound}{m['wall'] / r['jax_wall']:.1f}x"
        if r["jax_status"] != "converged" and m is not None:  # no bound then: jaxvesicle's time is not its time to it
            ratio = bound = "n/a (jaxvesicle not converged)"
        out.append(["time to equilibrium, s", str(r["level"]), f"{r['V']:,}", jax_t, m_t, ratio])
        out.append(["time to E_total within 0.1% of its final value, s", str(r["level"]), f"{r['V']:,}",
                    f"{r['jax_t01']:.2f}", SKIPPED if m is None else f"{m['t01']:.1f}",
                    SKIPPED if m is None else "n/a (not converged)" if bound else f"{m['t01'] / r['jax_t01']:.1f}x"])

        def shape(eb, v, fn):
            return f"{eb:.4f} ({100 * (eb / r['ref'] - 1):+.2f}%), v = {v:.4f}, max f.n/A {fn:.2g}"
        out.append([f"E_b/8 pi kappa_b at the end of the run (reference {r['ref']:.4f})", str(r["level"]), f"{r['V']:,}",
                    shape(r["jax_eb"], r["jax_v"], r["jax_fn"]),
                    SKIPPED if m is None else shape(m["eb"], m["v"], m["fn"]), ""])
    return out


def markdown(table):
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "|".join(["---"] + ["---:"] * 2 + ["---"] * 2 + ["---:"]) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in table]
    return "\n".join(lines)


def write_csv(path, table, command, note):
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        fh.write(f"# command: {command}\n")
        fh.write(f"# note: {note}\n")
        fh.write("# align: lrrllr\n")
        w = csv.writer(fh)
        w.writerow(HEADER)
        w.writerows(table)


if __name__ == "__main__":
    sys.exit(main())
