"""The window batch and the default landscape on whatever device JAX has (issue #24, item 4).

Run:  python benchmarks/gpu.py                      # the full setting, < 5 minutes on a GPU
      python benchmarks/gpu.py --small --csv X.csv  # seconds, on the CPU too (the suite runs it)

On the default JAX device (``jax.default_backend()``: gpu, tpu or cpu) it times

* ``lone``: one window, unbatched (`integrators.run_block`, what a single relaxation runs), at
  each level of ``--levels``;
* ``batch``: W windows in one jitted block (`engine.batched_block` with
  `engine.default_batching`: ``vmap`` on an accelerator, ``map`` on the CPU), W in ``--batches``,
  on that one device;
* ``landscape``: the default landscape (`config.LandscapeConfig()`: level 4, chi* = 0.1 .. 0.9,
  9 windows) run to completion by `landscape.run_landscape` with ``--devices auto``.

The windows are the default landscape's (R_p = 0.3 outside, the equilibrium preset: normal
forces, quad4 adhesion, the exact gradient, FIRE), started touching the particle (the wrapped
start builds every window on the host, which at level 6 and W = 64 takes longer than the timing).
The blocks of a level are compiled ahead of time first (``jit(...).lower(...).compile()``, in
``--compile-threads`` threads at once: XLA compiles outside the GIL, and a dozen sequential
compiles would take most of the 5 minutes; ``compile_s`` is each block's own compile, apart from
its run), then each is run once untimed and ``--blocks`` times timed, every call ended by
``block_until_ready``; ``ms_per_window_step`` is the median block over ``W x --steps``.
Every batch row is compared with the lone window of its level on the same device
(``vs_lone``) and with the lone window-step of this project's CPU (``vs_cpu_lone``), read from
``--baseline`` (a CSV this script wrote on the CPU: docs/data/gpu_cpu_baseline.csv). The goal of
issue #24: a window-step in a batch of 64 at level 5 at most 0.05x the lone CPU window-step
(``goal`` column).

Time: the full setting compiles 12 blocks and runs the landscape; ``--budget-s`` (default 240 s)
skips what is left once it is spent (rows ``skipped: budget``), levels 4 and 5 first, then the
landscape, then level 6; a level is skipped too when 1.5 times the previous level's time would
overrun the budget. So the command ends within 5 minutes unless the landscape or a level alone
takes over a minute more than expected (estimate, not measured on a GPU: about 30 s per level,
compiling four blocks at once, and 1-2 minutes for the landscape).
``--small`` is level 2, W = 2, 5 steps, and a one-window landscape of 50 steps, with the analytic
forces and the vertex adhesion (the exact gradient compiles slower): what the suite runs.
It prints a Markdown table and writes the CSV in the docs' format (``# command:`` lines, then a
header; `docs/gen_tables.py`).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import tempfile
import time

COLUMNS = ["part", "device", "level", "W", "batching", "steps", "compile_s", "ms_per_block",
           "ms_per_window_step", "vs_lone", "vs_cpu_lone", "goal", "wall_s", "note"]
"""The CSV's columns: ``part`` (lone, batch, landscape), the device's kind, level, W (windows),
batching, ``steps`` (per block; landscape: the furthest window's), ``compile_s`` (ahead-of-time
compile of the block), ``ms_per_block`` (median timed block), ``ms_per_window_step``,
``vs_lone`` / ``vs_cpu_lone`` (ratios to the lone window-step of this device / of the CPU
baseline; landscape: its wall time over the baseline's), ``goal`` (the W = 64, level 5 row: met
or missed against 0.05), ``wall_s`` (the untimed and the timed runs of the block, compile
excluded; landscape: the whole run, compiles included), ``note``."""

GOAL = 0.05
"""Issue #24: a window-step in a batch of 64 at level 5 costs at most 0.05x the lone CPU window-step."""

DEFAULT_BASELINE = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "data",
                                "gpu_cpu_baseline.csv"))


def read_baseline(path) -> dict:
    """``{"lone": {level: ms per window-step}, "landscape": wall s or None}`` from a CSV of this
    script (comment lines skipped); empty entries when ``path`` is None or missing."""
    out = {"lone": {}, "landscape": None, "path": path}
    if path is None or not os.path.exists(path):
        return out
    with open(path) as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    for r in rows:
        if r["part"] == "lone" and r["ms_per_window_step"]:
            out["lone"][int(r["level"])] = float(r["ms_per_window_step"])
        elif r["part"] == "landscape" and r["wall_s"]:
            out["landscape"] = float(r["wall_s"])
    return out


def _windows(W, level, *, small):
    from jaxvesicle import umbrella as U

    targets = [0.1 + 0.8 * i / max(W - 1, 1) for i in range(W)]
    kw = (dict(force_mode="analytic", adhesion_rule="vertex", normal_forces=True) if small else
          dict(force_mode="autodiff", adhesion_rule="quad4", normal_forces=True))
    return U.single_particle_windows(targets, radius=0.3, side="outside", level=level, start="touching", **kw)


def prepare_block(W, level, *, steps, small, batching) -> dict:
    """The lowered (not yet compiled) FIRE block of ``steps`` steps over W windows and its inputs."""
    import jax
    import jax.numpy as jnp

    from jaxvesicle import engine
    from jaxvesicle import integrators as I

    b = _windows(W, level, small=small)
    integ = I.route("fire")
    block = engine.batched_block(integ, steps, b.terms, batching=batching)
    carry = jax.vmap(integ.init)(b.state, b.params)
    args = (carry, jnp.asarray(b.faces), b.params)
    return {"W": W, "lowered": block.lower(*args), "args": args}


def compile_blocks(items, threads: int) -> float:
    """Compile every ``prepare_block`` item (``item["compiled"]``, its own ``item["compile_s"]``), in
    ``threads`` threads (XLA compiles outside the GIL); returns the wall time of them all (s). A
    compile that raises leaves ``item["error"]``."""
    from concurrent.futures import ThreadPoolExecutor

    def one(item):
        t0 = time.perf_counter()
        try:
            item["compiled"] = item["lowered"].compile()
        except Exception as err:  # noqa: BLE001  (reported in its row)
            item["error"] = err
        item["compile_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max(1, threads)) as ex:
        list(ex.map(one, items))
    return time.perf_counter() - t0


def time_compiled(item, blocks: int) -> tuple:
    """``(median, total)``: the median wall time (s) of ``blocks`` calls of a compiled block, after
    one untimed call, each call ended by ``block_until_ready``; and the time of all those calls (s)."""
    import jax

    t_all = time.perf_counter()
    carry, faces, params = item["args"]
    fn = item["compiled"]
    carry, st = fn(carry, faces, params)   # untimed: the first run (allocation, transfers)
    jax.block_until_ready(st.energies)
    ts = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        carry, st = fn(carry, faces, params)
        jax.block_until_ready(st.energies)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), time.perf_counter() - t_all


def goal_verdict(W: int, level: int, vs_cpu_lone) -> str:
    """The ``goal`` cell: for the W = 64, level 5 row with a CPU figure, ``met`` or ``missed``
    against `GOAL`; else empty."""
    if W != 64 or level != 5 or vs_cpu_lone is None:
        return ""
    return f"{'met' if vs_cpu_lone <= GOAL else 'missed'} (<= {GOAL})"


def run_landscape(small):
    """``(wall_s, windows, converged, steps of the furthest window)`` of the default landscape (or
the small one), compiles included."""
    from jaxvesicle import landscape, umbrella
    from jaxvesicle.config import LandscapeConfig

    cfg = (LandscapeConfig(level=2, targets="0.5", max_steps=50, block_steps=50, force_mode="analytic",
                           adhesion="vertex") if small else LandscapeConfig())
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = landscape.run_landscape(os.path.join(tmp, "landscape"), cfg, devices=umbrella.auto_devices())
        wall = time.perf_counter() - t0
    return wall, len(rows), sum(bool(r["converged"]) for r in rows), max(int(r["steps"]) for r in rows)


def _f(x, fmt):
    return "" if x is None else format(x, fmt)


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", help="icosphere levels (default 4 5 6; --small: 2)")
    ap.add_argument("--batches", type=int, nargs="+", help="batch sizes W (default 8 32 64; --small: 2)")
    ap.add_argument("--steps", type=int, help="FIRE steps per block (default 20; --small: 5)")
    ap.add_argument("--blocks", type=int, default=3, help="timed blocks per row (median)")
    ap.add_argument("--no-landscape", action="store_true", help="skip the default landscape")
    ap.add_argument("--small", action="store_true",
                    help="level 2, W = 2, 5 steps, analytic forces, a 1-window landscape of 50 steps: seconds on a CPU")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE,
                    help="the CPU's CSV of this script to compare with (default docs/data/gpu_cpu_baseline.csv)")
    ap.add_argument("--csv", default=os.path.join(os.path.dirname(DEFAULT_BASELINE), "gpu_benchmark.csv"),
                    help="where to write the CSV (default docs/data/gpu_benchmark.csv)")
    ap.add_argument("--compile-threads", type=int, default=min(8, os.cpu_count() or 1),
                    help="compile a level's blocks in this many threads (default min(8, cores))")
    ap.add_argument("--budget-s", type=float, default=240.0,
                    help="skip the rows left once this much time is spent, or a level expected to overrun it "
                         "(default 240 s)")
    a = ap.parse_args(argv)
    levels = a.levels or ([2] if a.small else [4, 5, 6])
    batches = a.batches or ([2] if a.small else [8, 32, 64])
    steps = a.steps or (5 if a.small else 20)
    if min(levels) < 0 or min(batches) < 1 or steps < 1 or a.blocks < 1:
        raise SystemExit("--levels >= 0, --batches >= 1, --steps >= 1 and --blocks >= 1")
    t_start = time.perf_counter()
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    import jax

    from jaxvesicle import engine

    backend = jax.default_backend()
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", str(dev))
    batching = engine.default_batching()
    base = read_baseline(a.baseline)
    print(f"jax {jax.__version__}, backend {backend}, device {kind} (of {len(jax.devices())}), batching "
          f"{batching}, levels {levels}, W {batches}, {steps} steps x {a.blocks} timed blocks; CPU baseline "
          f"{a.baseline if base['lone'] else 'none'}", flush=True)
    # levels up to 5 first, then the landscape, then the finer levels: the budget cuts the last
    order = [("level", lv) for lv in levels if lv <= 5]
    if not a.no_landscape:
        order.append(("landscape", None))
    order += [("level", lv) for lv in levels if lv > 5]
    rows = []

    cost = {"level": 0.0}   # the last level's wall time: a finer level is expected to cost more

    def spent(next_cost=0.0):
        return time.perf_counter() - t_start + next_cost > a.budget_s

    def row(**kw):
        r = dict.fromkeys(COLUMNS, "")
        r.update(device=kind, **{k: v for k, v in kw.items() if v is not None})
        rows.append(r)
        print("| " + " | ".join(str(r[c]) for c in COLUMNS) + " |", flush=True)

    print("| " + " | ".join(COLUMNS) + " |\n" + "|---" * len(COLUMNS) + "|", flush=True)
    for what, lv in order:
        if what == "landscape":
            if spent():
                row(part="landscape", level=4, W=9, note="skipped: budget")
                continue
            wall, n, conv, mx = run_landscape(a.small)
            ratio = base["landscape"] and wall / base["landscape"]
            row(part="landscape", level=2 if a.small else 4, W=n, batching=batching, steps=mx, wall_s=f"{wall:.1f}",
                vs_cpu_lone=_f(ratio, ".3f"), note=f"{conv}/{n} converged" +
                (f"; vs_cpu_lone: against the CPU's {base['landscape']:.1f} s" if ratio else ""))
            continue
        lone = None
        sizes = [1] + list(batches)
        how = {W: "single" if W == 1 else batching for W in sizes}
        part = {W: "lone" if W == 1 else "batch" for W in sizes}
        if spent(1.5 * cost["level"]):
            for W in sizes:
                row(part=part[W], level=lv, W=W, batching=how[W], note="skipped: budget")
            continue
        t0 = time_level = time.perf_counter()
        items = []
        for W in sizes:
            try:
                items.append(prepare_block(W, lv, steps=steps, small=a.small, batching=how[W]))
            except Exception as err:  # noqa: BLE001  (out of memory on a small device: its row says so)
                items.append({"W": W, "error": err, "compile_s": 0.0})
        comp_wall = compile_blocks([it for it in items if "error" not in it], a.compile_threads)
        print(f"level {lv}: {len(items)} blocks lowered and compiled in {time.perf_counter() - t0:.1f} s "
              f"({comp_wall:.1f} s compiling, {a.compile_threads} threads)", flush=True)
        for it in items:
            W = it["W"]
            if "error" not in it:
                try:
                    med, run_s = time_compiled(it, a.blocks)
                except Exception as err:  # noqa: BLE001
                    it["error"] = err
            if "error" in it:
                err = it["error"]
                row(part=part[W], level=lv, W=W, batching=how[W],
                    note=f"failed: {type(err).__name__}: {str(err).splitlines()[0][:120]}")
                continue
            per = 1e3 * med / (W * steps)
            lone = per if W == 1 else lone
            cpu = base["lone"].get(lv)
            vs_cpu = per / cpu if cpu else None
            row(part=part[W], level=lv, W=W, batching=how[W], steps=steps, compile_s=f"{it['compile_s']:.2f}",
                ms_per_block=f"{1e3 * med:.2f}", ms_per_window_step=f"{per:.4f}",
                vs_lone=_f(lone and per / lone, ".3f"), vs_cpu_lone=_f(vs_cpu, ".4f"),
                goal=goal_verdict(W, lv, vs_cpu), wall_s=f"{run_s:.2f}")
        del items
        cost["level"] = time.perf_counter() - time_level
    total = time.perf_counter() - t_start
    print(f"total {total:.0f} s (budget {a.budget_s:.0f} s)", flush=True)
    if a.csv:
        os.makedirs(os.path.dirname(os.path.abspath(a.csv)), exist_ok=True)
        with open(a.csv, "w", newline="") as fh:
            fh.write(f"# command: python benchmarks/gpu.py {' '.join(argv if argv is not None else sys.argv[1:])}\n")
            fh.write(f"# note: jax {jax.__version__}, backend {backend}, {kind}; batching {batching}; total "
                     f"{total:.0f} s; float64; {os.cpu_count()} cores, 1-min load average {_f(load0, '.1f')} at the "
                     f"start, {_f(os.getloadavg()[0] if load0 is not None else None, '.1f')} at the end; "
                     f"vs_cpu_lone against {os.path.basename(a.baseline)}"
                     f"{'' if base['lone'] else ' (not found: empty)'}\n")
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {a.csv}")
    return rows


if __name__ == "__main__":
    main()
