"""The vesicle shape diagram without particles (the paper's ESI §2).

Relaxes particle-free vesicles (H0 = 0, kappa_b = 0.01) at reduced volumes
v on three branches — prolate (prolate spheroid start), oblate/discocyte
(oblate spheroid start) and stomatocyte (two nested spheres joined by a resolved
neck, `jaxvesicle.shapes.stomatocyte`; ``--stomatocyte-start cup`` gives the bent
oblate of `jaxvesicle.shapes.cup` instead, which relaxes to a cup-shaped discocyte) —
with FIRE (or ``--route precond``, the smoothed heavy-ball flow, or Euler), and compares
E_b/(8 pi kappa_b) with the axisymmetric reference
minimisers of ``shared/reference/shapes_h0.csv``.

Penalties: eqs. (2)-(3) are penalties, not constraints. Table 1's
kappa_a = 1, kappa_v = 2 let the bending energy move v by several per cent
(see ``--stiffness-study``), so the diagram uses kappa_a = kappa_v = 100
(``--kappa``) and reports the reached v beside the target.

Run:
  python benchmarks/shape_diagram.py --levels 3 4 --out runs/shape_diagram
  python benchmarks/shape_diagram.py --stiffness-study
  python benchmarks/shape_diagram.py --levels 5 --route precond --branches prolate oblate

Writes ``OUT/shape_diagram.csv``, ``OUT/shape_diagram.png`` and
``OUT/shape_diagram.md`` (the table, errors per level, branch crossings).
"""

from __future__ import annotations

import argparse
import csv
import os
import pathlib
import time

import numpy as np

from jaxvesicle import driver

BRANCH_START = {"prolate": "prolate", "oblate": "oblate", "stomatocyte": "stomatocyte"}
HERE = pathlib.Path(__file__).resolve().parent
# beyond the reference rows: where the branches cross, both must be computed
EXTRA_V = {"prolate": [], "oblate": [0.57, 0.56, 0.55], "stomatocyte": [0.59, 0.57, 0.56]}


def find_reference() -> pathlib.Path:
    """The reference table: ``$JAXVESICLE_REFERENCE`` or ``../shared/reference``."""
    env = os.environ.get("JAXVESICLE_REFERENCE")
    cands = [pathlib.Path(env)] if env else []
    cands += [HERE.parent.parent / "shared" / "reference" / "shapes_h0.csv",
              HERE.parent / "tests" / "data" / "shapes_h0.csv"]  # a verbatim copy
    for c in cands:
        if c.is_file():
            return c
    raise FileNotFoundError("shapes_h0.csv not found: set JAXVESICLE_REFERENCE to its path")


def load_reference(path=None) -> dict:
    """``{branch: {v: E_b/(8 pi kappa_b)}}`` from shapes_h0.csv (empty cells skipped)."""
    path = find_reference() if path is None else path
    ref = {b: {} for b in BRANCH_START}
    with open(path) as fh:
        rows = [ln for ln in fh if not ln.startswith("#")]
    for row in csv.DictReader(rows):
        v = float(row["v"])
        for b in BRANCH_START:
            if row.get(b):
                ref[b][v] = float(row[b])
    return ref


def asymmetry(x) -> float:
    """Up-down asymmetry of the shape along z, 0 for a mirror-symmetric one."""
    z = x[:, 2] - x[:, 2].mean()
    return float(abs(z.max() + z.min()) / (z.max() - z.min()))


def centre_to_rim(x) -> float:
    """Thickness at the axis over the full thickness (< 1: biconcave)."""
    r = np.hypot(x[:, 0], x[:, 1])
    near = r < 0.25 * r.max()
    return float(np.ptp(x[near, 2]) / np.ptp(x[:, 2])) if near.sum() > 1 else float("nan")


PRECOND_DT = {3: 0.05, 4: 0.05, 5: 0.02}
"""dt of ``--route precond`` by level when ``--dt`` is not given (measured stable on the
v = 0.65 vesicle; docs/performance.md: Speed against accuracy)."""


def default_dt(route, level, start=None):
    """Table 1's 0.01 for FIRE and Euler; for the smoothed flow `PRECOND_DT`, or
    `STOMA_DT` from the stomatocyte start."""
    if route != "precond":
        return 0.01
    table = STOMA_DT if start == "stomatocyte" else PRECOND_DT
    if level not in table:
        raise SystemExit(f"no measured precond dt for level {level}{' from this start' if start else ''}: "
                         "pass --dt")
    return table[level]


SLIVER_DEG = 5.0
"""A cup run that ends on its step budget with a corner below this many degrees
is reported as stopped by a neck below mesh resolution: measured at level 3,
v = 0.6, the remesh restores 23 degrees but within five blocks slivers form
again (22 -> 0.5 degrees, every cycle) and the run never settles."""


STOMA_DT = {3: 0.02, 4: 0.02, 5: 0.02}
"""dt of the precond route from the stomatocyte start (measured: 0.05 inverts the neck
at level 4 within 300 steps)."""

STOMA_STEPS = {3: 5000, 4: 5000, 5: 30000}
"""Step budget from the stomatocyte start by level: at levels 3-4 its neck closes within
~500 steps, then the run folds or wanders (the remesh perturbs the pinched neck) instead
of converging; at level 5 the neck narrows slowly (v = 0.6, dt = 0.02: 1.8 mean edges
wide after 30,000 steps, the lowest E_total at step 29,800)."""


def inner_mask(start):
    """Vertices of a `shapes.stomatocyte` start beyond its neck waist (the inner sphere).

    Its vertex ids run along the generating curve ring by ring, so the waist is
    the first ring after the outer equator whose radius is a local minimum.
    """
    x = np.asarray(start.vertices)
    z, ids = np.unique(x[:, 2], return_index=True)
    order = np.argsort(ids)                 # rings in id order
    rz = np.array([np.hypot(x[x[:, 2] == zz, 0], x[x[:, 2] == zz, 1]).mean() for zz in z[order]])
    k0 = int(np.argmax(rz))
    k = next(k for k in range(k0 + 1, len(rz) - 1) if rz[k] <= rz[k - 1] and rz[k] <= rz[k + 1])
    return np.arange(len(x)) >= ids[order][k]


def neck_radius(x, faces, inner):
    """Radius of the loop of edge midpoints between outer and inner vertices (the neck)."""
    from jaxvesicle.mesh import edges_of

    e = edges_of(faces)
    e = e[inner[e[:, 0]] != inner[e[:, 1]]]
    mid = 0.5 * (x[e[:, 0]] + x[e[:, 1]])
    return float(np.sqrt(((mid - mid.mean(axis=0)) ** 2).sum(axis=1).mean()))


def run_stomatocyte(v, level, kappa, max_steps, route, dt):
    """Relax a `shapes.stomatocyte` start and report its lowest-E_total state.

    The continuous minimisers' necks are nearly closed; on the mesh the neck
    pinches to a loop of about one edge within ~500 steps, then the remesh keeps
    perturbing it and the run does not converge. The row reports the state of
    lowest E_total seen (an upper bound: a narrower neck is below the mesh
    resolution) with the neck radius in mean edge lengths, and how the run ended.
    """
    from jaxvesicle import shapes
    from jaxvesicle.remesh import mesh_quality

    start = shapes.stomatocyte(level, v)
    inner = inner_mask(start)
    best = {}

    def keep_best(d):
        h = d["history"][-1]
        if not best or h["E_total"] < best["row"]["E_total"]:
            best.update(row=dict(h), x=np.asarray(d["x"][0]), faces=np.asarray(d["faces"][0]))  # one window

    try:
        res = driver.reduced_volume_vesicle(v, level=level, start=start, kappa_a=kappa, kappa_v=kappa,
                                            max_steps=max_steps, route=route, dt=dt, checkpoint=keep_best)
        ended, steps = res.reason, res.last["step"]
    except driver.DivergenceError as err:
        ended, steps = f"diverged at step {err.step}", err.step
    if not best:
        return dict(v_reached=float("nan"), E_b_norm=float("nan"), steps=steps, converged=False,
                    status=f"stopped: {ended} before the first block ended", asymmetry=float("nan"),
                    centre_to_rim=float("nan"), min_angle_deg=float("nan"), neck_edges=float("nan"))
    x, f, h = best["x"], best["faces"], best["row"]
    neck = neck_radius(x, f, inner) / mesh_quality(x, f)["mean_edge"]
    closed = neck < 1.5
    status = (f"{'stopped: neck below mesh resolution' if closed else 'open neck'} (radius {neck:.2f} mean "
              f"edges at the lowest E_total, step {h['step']}); run: {ended}")
    return dict(v_reached=h["reduced_volume"], E_b_norm=h["E_bending"] / (8 * np.pi * 0.01), steps=steps,
                converged=False, status=status, asymmetry=asymmetry(x), centre_to_rim=centre_to_rim(x),
                min_angle_deg=h["min_angle_deg"], neck_edges=neck)


def run_point(v, branch, level, kappa, max_steps, route="fire", dt=None, start=None):
    """One point of the diagram: a dict with the `CSV_KEYS` except the reference columns.

    ``start`` overrides the branch's start (`BRANCH_START`), e.g. ``"cup"``.
    """
    t0 = time.perf_counter()
    start = BRANCH_START[branch] if start is None else start
    dt = default_dt(route, level, start) if dt is None else dt
    row = {"level": level, "branch": branch, "v_target": v, "route": route, "dt": dt,
           "neck_edges": float("nan")}
    if start == "stomatocyte":
        row.update(run_stomatocyte(v, level, kappa, min(max_steps, STOMA_STEPS.get(level, 20000)), route, dt))
        row["wall_s"] = time.perf_counter() - t0
        return row
    try:
        res = driver.reduced_volume_vesicle(v, level=level, start=start, kappa_a=kappa,
                                            kappa_v=kappa, max_steps=max_steps, route=route, dt=dt)
        x = np.asarray(res.state.x)
        status = res.reason
        if branch == "stomatocyte" and asymmetry(x) <= 0.02:
            status += "; the cup opened into a symmetric discocyte"
        elif branch == "stomatocyte" and not res.converged and res.last["min_angle_deg"] < SLIVER_DEG:
            status = (f"stopped: neck below mesh resolution (slivers re-form between remeshes, smallest "
                      f"angle {res.last['min_angle_deg']:.1f} deg at the end)")
        row.update(v_reached=res.last["reduced_volume"],
                   E_b_norm=res.last["E_bending"] / (8 * np.pi * 0.01),
                   steps=res.last["step"], converged=res.converged, status=status,
                   asymmetry=asymmetry(x), centre_to_rim=centre_to_rim(x),
                   min_angle_deg=res.last["min_angle_deg"])
    except driver.DivergenceError as err:
        why = str(err).split(": ", 1)[1].split(".", 1)[0]
        status = (f"stopped: neck below mesh resolution ({why})" if branch == "stomatocyte"
                  else f"stopped: {why}")
        row.update(v_reached=float("nan"), E_b_norm=float("nan"), steps=err.step, converged=False,
                   status=status, asymmetry=float("nan"), centre_to_rim=float("nan"),
                   min_angle_deg=float("nan"))
    row["wall_s"] = time.perf_counter() - t0
    return row


CSV_KEYS = ["level", "branch", "v_target", "v_reached", "E_b_norm", "E_b_ref", "rel_error", "steps",
            "converged", "status", "asymmetry", "centre_to_rim", "min_angle_deg", "route", "dt", "wall_s", "neck_edges"]


def merge_csv(paths):
    """Rows of earlier ``shape_diagram.csv`` files, numbers parsed; later files win per point."""
    by_key = {}
    for path in paths:
        with open(path, newline="") as fh:
            for r in csv.DictReader(fh):
                row = {k: r.get(k, "") for k in CSV_KEYS}
                row["route"] = row["route"] or "fire"          # files from before --route
                row["dt"] = float(row["dt"]) if row["dt"] else 0.01
                row["level"] = int(row["level"])
                for k in ("v_target", "v_reached", "E_b_norm", "E_b_ref", "rel_error", "asymmetry",
                          "centre_to_rim", "min_angle_deg", "wall_s", "neck_edges"):
                    row[k] = float(row[k]) if row[k] not in ("", None) else float("nan")
                row["steps"] = int(float(row["steps"]))
                row["converged"] = row["converged"] == "True"
                by_key[(row["level"], row["branch"], round(row["v_target"], 6))] = row
    return [by_key[k] for k in sorted(by_key, key=lambda k: (k[0], list(BRANCH_START).index(k[1]), -k[2]))]


def write_csv(rows, path):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_KEYS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in CSV_KEYS})


def crossings(rows, ref, level):
    """v where two branches' computed energies cross (linear interpolation)."""
    out = {}
    for a, b in (("prolate", "oblate"), ("oblate", "stomatocyte")):
        ea = {r["v_target"]: r["E_b_norm"] for r in rows if r["level"] == level and r["branch"] == a}
        eb = {r["v_target"]: r["E_b_norm"] for r in rows if r["level"] == level and r["branch"] == b}
        vs = sorted(v for v in ea if v in eb and np.isfinite(ea[v]) and np.isfinite(eb[v]))
        found = None
        for v1, v2 in zip(vs, vs[1:]):
            d1, d2 = ea[v1] - eb[v1], ea[v2] - eb[v2]
            if d1 == 0 or d1 * d2 < 0:
                found = v1 + (v2 - v1) * d1 / (d1 - d2) if d1 != d2 else v1
        out[f"{a}/{b}"] = found
    return out


def plot(rows, ref, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    colors = {"prolate": "tab:blue", "oblate": "tab:orange", "stomatocyte": "tab:green"}
    marks = {3: "o", 4: "s", 5: "^", 6: "D"}
    for b, c in colors.items():
        vs = sorted(ref[b])
        ax.plot(vs, [ref[b][v] for v in vs], "-", color=c, lw=1.5, label=f"{b} (reference)")
        for level in sorted({r["level"] for r in rows}):
            pts = [(r["v_reached"], r["E_b_norm"]) for r in rows
                   if r["branch"] == b and r["level"] == level and np.isfinite(r["E_b_norm"])]
            if pts:
                px, py = zip(*pts)
                ax.plot(px, py, marks.get(level, "x"), color=c, mfc="none", ms=5,
                        label=f"{b}, level {level}")
    ax.set_xlabel("reduced volume v (reached)")
    ax.set_ylabel(r"$E_b / 8\pi\kappa_b$")
    ax.set_title("Shape diagram, H0 = 0")
    ax.legend(fontsize=6, ncol=2, loc="upper right")
    # the oblate/stomatocyte crossing, magnified
    ins = ax.inset_axes([0.08, 0.08, 0.38, 0.38])
    for b, c in colors.items():
        vs = sorted(v for v in ref[b] if v <= 0.62)
        ins.plot(vs, [ref[b][v] for v in vs], "-", color=c, lw=1.2)
        for level in sorted({r["level"] for r in rows}):
            pts = [(r["v_reached"], r["E_b_norm"]) for r in rows if r["branch"] == b and r["level"] == level
                   and np.isfinite(r["E_b_norm"]) and r["v_reached"] <= 0.62]
            if pts:
                px, py = zip(*pts)
                ins.plot(px, py, marks.get(level, "x"), color=c, mfc="none", ms=4)
    ins.set_xlim(0.545, 0.615)
    ins.set_ylim(1.93, 2.1)
    ins.tick_params(labelsize=5)
    ins.set_title("v = 0.55-0.61", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def stiffness_study(level=3, v=0.65):
    print(f"penalty stiffness vs reached v (level {level}, oblate start, target v = {v})")
    print("| kappa_a | kappa_v | v reached | rel. error | E_b/(8 pi kappa_b) | steps |")
    print("|---:|---:|---:|---:|---:|---:|")
    for ka, kv in ((1.0, 2.0), (10.0, 10.0), (100.0, 100.0), (1000.0, 1000.0)):
        res = driver.reduced_volume_vesicle(v, level=level, kappa_a=ka, kappa_v=kv, max_steps=40000)
        vr = res.last["reduced_volume"]
        print(f"| {ka:g} | {kv:g} | {vr:.4f} | {(vr - v) / v:+.2%} | "
              f"{res.last['E_bending'] / (8 * np.pi * 0.01):.4f} | {res.last['step']} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--branches", nargs="+", default=list(BRANCH_START), choices=list(BRANCH_START))
    ap.add_argument("--vs", type=float, nargs="+", default=None,
                    help="reduced volumes (default: every v of the reference for that branch)")
    ap.add_argument("--kappa", type=float, default=100.0, help="kappa_a = kappa_v (default 100)")
    ap.add_argument("--max-steps", type=int, default=40000)
    ap.add_argument("--route", choices=["fire", "precond", "euler"], default="fire",
                    help="route to equilibrium (default fire; precond is faster at level 4 and up)")
    ap.add_argument("--dt", type=float, default=None,
                    help="time step (default 0.01; precond: 0.05 at levels 3-4, 0.02 at level 5)")
    ap.add_argument("--stomatocyte-start", choices=["stomatocyte", "cup"], default="stomatocyte",
                    help="start of the stomatocyte branch (default: nested spheres with a neck)")
    ap.add_argument("--out", default="runs/shape_diagram")
    ap.add_argument("--stiffness-study", action="store_true", help="only the penalty-stiffness table")
    ap.add_argument("--from-csv", nargs="+", metavar="CSV",
                    help="run nothing: merge earlier shape_diagram.csv files (a later file's point replaces "
                         "an earlier one's at the same level, branch and v) into OUT's table and plot")
    a = ap.parse_args(argv)
    if a.stiffness_study:
        stiffness_study()
        return
    ref = load_reference()
    os.makedirs(a.out, exist_ok=True)
    rows = []
    if a.from_csv:
        rows = merge_csv(a.from_csv)
        a.levels = sorted({r["level"] for r in rows})
    for level in (a.levels if not a.from_csv else []):
        for b in a.branches:
            vs = a.vs if a.vs is not None else sorted(set(ref[b]) | set(EXTRA_V[b]), reverse=True)
            for v in vs:
                r = run_point(v, b, level, a.kappa, a.max_steps, a.route, a.dt,
                              start=a.stomatocyte_start if b == "stomatocyte" else None)
                rv = ref[b].get(v)
                r["E_b_ref"] = rv if rv is not None else float("nan")
                r["rel_error"] = (r["E_b_norm"] - rv) / rv if rv is not None else float("nan")
                rows.append(r)
                print(f"level {level} {b:11s} v={v:.2f}: v_reached={r['v_reached']:.4f} "
                      f"E_b={r['E_b_norm']:.4f} ref={r['E_b_ref']:.4f} err={r['rel_error']:+.2%} "
                      f"{r['status']} ({r['steps']} steps, {r['wall_s']:.1f} s)", flush=True)
                write_csv(rows, os.path.join(a.out, "shape_diagram.csv"))  # after every point
    write_csv(rows, os.path.join(a.out, "shape_diagram.csv"))
    plot(rows, ref, os.path.join(a.out, "shape_diagram.png"))
    lines = ["| level | branch | v target | v reached | E_b/(8 pi kb) | reference | error | route | steps | status |",
             "|---:|---|---:|---:|---:|---:|---:|---|---:|---|"]
    for r in rows:
        lines.append(f"| {r['level']} | {r['branch']} | {r['v_target']:.2f} | {r['v_reached']:.4f} | "
                     f"{r['E_b_norm']:.4f} | {r['E_b_ref']:.4f} | {r['rel_error']:+.2%} | {r['route']} | "
                     f"{r['steps']} | {r['status']} |")
    lines += ["", "| level | prolate: mean / max abs. error | oblate | stomatocyte | prolate/oblate crossing "
                  "| oblate/stomatocyte crossing |", "|---:|---:|---:|---:|---:|---:|"]
    for level in a.levels:
        cells = []
        for b in BRANCH_START:
            errs = [abs(r["rel_error"]) for r in rows if r["level"] == level and r["branch"] == b
                    and np.isfinite(r["rel_error"])]
            cells.append(f"{np.mean(errs):.2%} / {np.max(errs):.2%} ({len(errs)})" if errs else "n/a")
        cr = crossings(rows, ref, level)
        fmt = lambda c: "none found" if c is None else f"{c:.3f}"  # noqa: E731
        lines.append(f"| {level} | " + " | ".join(cells) + f" | {fmt(cr['prolate/oblate'])} | "
                     f"{fmt(cr['oblate/stomatocyte'])} |")
    text = "\n".join(lines)
    with open(os.path.join(a.out, "shape_diagram.md"), "w") as fh:
        fh.write(text + "\n")
    print()
    print(text)


if __name__ == "__main__":
    main()
