"""The Mem3DG side of `benchmarks/peers.py`: run by Mem3DG's own python, never imported by jaxvesicle.

Mem3DG (pymem3dg 0.0.7, built from its source distribution: ``../shared/peers/mem3dg.md``)
lives in its own virtual environment, so `peers.py` starts this script with that
environment's python and talks to it over pipes: one JSON object a line on stdin (a
command), one JSON object a line on stdout (its answer). Meshes and positions arrive as
``.npz`` files (``vertices (V, 3)`` float64, ``faces (F, 3)`` int). Only numpy and
``pymem3dg`` are imported here.

The model is jaxvesicle's particle-free vesicle written in Mem3DG's terms:

* bending ``Kb = 0, Kbc = kappa_b, H0c = 0``: Mem3DG's modulus is ``Kb + Kbc phi`` with the
  protein density ``phi = 1``, and its energy ``2 Kb sum_i H_i^2 A_i`` (H the mean curvature,
  A_i the dual area) is Helfrich's ``kappa/2 (2H)^2``;
* area ``E_a = kappa_a (A - A0)^2 / A0`` through ``p.tension.form(A) -> (tension, E_a)`` with
  ``tension = dE_a/dA = 2 kappa_a (A - A0) / A0``: Mem3DG's capillary force is
  ``-tension dA/dx`` (src/solver/force.cpp);
* volume ``E_v = kappa_v (V - V0)^2 / V0`` through ``p.osmotic.form(V) -> (pressure, E_v)``
  with ``pressure = -dE_v/dV = -2 kappa_v (V - V0) / V0``: its osmotic force is
  ``+pressure dV/dx``.

Commands (``cmd``): ``hello``; ``setup`` (build one level's system on a mesh file; returns its
energies and writes its forces to ``forces_out``); ``eval`` (time ``n`` full evaluations);
``step`` (time ``n`` single steps of Mem3DG's forward Euler, from the setup positions);
``relax`` (run an integrator in blocks until its error norm is below the tolerance; returns the wall
time, the steps and the energies); ``quit``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time

import numpy as np

try:
    import pymem3dg as dg
except Exception as exc:  # noqa: BLE001 - any failure means "no Mem3DG here"
    print(json.dumps({"ok": False, "error": f"cannot import pymem3dg: {exc!r}"}), flush=True)
    sys.exit(3)

SYSTEMS = {}   # key -> (geometry, system, parameters, x0); the system holds a reference to its geometry
OUTDIR = tempfile.mkdtemp(prefix="m3dg-peers-")


def _model(kappa_b, kappa_a, A0, kappa_v, V0):
    p = dg.Parameters()
    p.bending.Kb = 0.0
    p.bending.Kbc = float(kappa_b)
    p.bending.H0c = 0.0
    p.variation.isShapeVariation = True
    p.variation.isProteinVariation = False

    def tension(area):
        return 2.0 * kappa_a * (area - A0) / A0, kappa_a * (area - A0) ** 2 / A0

    def pressure(volume):
        if kappa_v == 0.0:
            return 0.0, 0.0
        return -2.0 * kappa_v * (volume - V0) / V0, kappa_v * (volume - V0) ** 2 / V0

    p.tension.form = tension
    p.osmotic.form = pressure
    return p


def _load(path):
    d = np.load(path)
    return np.ascontiguousarray(d["vertices"], np.float64), np.ascontiguousarray(d["faces"], np.int64)


def _energies(s):
    e = s.getEnergy()
    return {"E_bending": e.spontaneousCurvatureEnergy, "E_area": e.surfaceEnergy,
            "E_volume": e.pressureEnergy, "E_total": e.potentialEnergy}


def _evaluate(geo, s, x):
    """One full evaluation: positions in, forces and energy out."""
    geo.setInputVertexPositions(x)
    s.updateConfigurations()
    s.computeConservativeForcing()
    s.computeTotalEnergy()
    e = s.getEnergy().potentialEnergy
    f = s.getForces().getMechanicalForceVec()
    return e, f


def _normal_force_density(geo, s):
    """max_i |f_i . n_i| / A_i of Mem3DG's own forces, normals and dual areas (jaxvesicle's test quantity)."""
    f = np.asarray(s.getForces().getMechanicalForceVec())
    n = np.asarray(geo.getVertexNormals())
    a = np.asarray(geo.getVertexDualAreas())
    return float(np.max(np.abs(np.sum(f * n, axis=1)) / a))


def cmd_hello(msg):
    return {"ok": True, "pymem3dg": getattr(dg, "__version__", "unknown"), "numpy": np.__version__,
            "python": sys.version.split()[0]}


def cmd_setup(msg):
    x, faces = _load(msg["mesh"])
    geo = dg.Geometry(faces, x)
    p = _model(msg["kappa_b"], msg["kappa_a"], msg["A0"], msg["kappa_v"], msg["V0"])
    s = dg.System(geometry=geo, parameters=p)
    s.initialize(ifMutateMesh=False)
    SYSTEMS[msg["key"]] = (geo, s, p, x)
    e, f = _evaluate(geo, s, x)
    if msg.get("forces_out"):
        np.save(msg["forces_out"], np.asarray(f))
    return {"ok": True, "V": int(x.shape[0]), **_energies(s), "area": geo.getSurfaceArea(),
            "volume": geo.getVolume()}


def cmd_eval(msg):
    geo, s, _, x = SYSTEMS[msg["key"]]
    times = []
    for _ in range(int(msg["n"])):
        t0 = time.perf_counter()
        _evaluate(geo, s, x)
        times.append(time.perf_counter() - t0)
    return {"ok": True, "times": times}


def cmd_step(msg):
    """``n`` single forward-Euler steps (status + march: forces, energy, the move, the new
    geometry), each timed; plain Euler at ``dt`` (no backtracking line search), from the
    setup positions."""
    geo, s, _, x = SYSTEMS[msg["key"]]
    geo.setInputVertexPositions(x)
    s.updateConfigurations()
    integ = dg.Euler(s, float(msg["dt"]), 1e30, 1e30, 0.0, OUTDIR)
    integ.isBacktrack = False
    integ.ifPrintToConsole = False
    times = []
    for _ in range(int(msg["n"])):
        t0 = time.perf_counter()
        integ.step(1)
        times.append(time.perf_counter() - t0)
    geo.setInputVertexPositions(x)
    s.updateConfigurations()
    return {"ok": True, "times": times}


def cmd_relax(msg):
    """Relax from the mesh file with Mem3DG's integrator ``route`` (``"cg"``: its conjugate
    gradient with backtracking line search, ``"euler"``: forward Euler with backtracking) in
    blocks of ``block_steps`` until its error norm ``|f|^2`` is below ``tolerance`` (tested after
    every block), ``max_steps`` or ``max_wall_s`` seconds. Setup (the system, the integrator) is timed apart."""
    t_setup = time.perf_counter()
    x, faces = _load(msg["mesh"])
    geo = dg.Geometry(faces, x)
    p = _model(msg["kappa_b"], msg["kappa_a"], msg["A0"], msg["kappa_v"], msg["V0"])
    s = dg.System(geometry=geo, parameters=p)
    s.initialize(ifMutateMesh=False)
    route = msg.get("route", "cg")
    args = (s, float(msg["dt"]), 1e30, 1e30, float(msg["tolerance"]), OUTDIR)
    integ = dg.ConjugateGradient(*args) if route == "cg" else dg.Euler(*args)
    integ.isBacktrack = True
    integ.ifPrintToConsole = False
    setup_s = time.perf_counter() - t_setup
    block, max_steps, tolerance = int(msg["block_steps"]), int(msg["max_steps"]), float(msg["tolerance"])
    steps, history, status = 0, [], "step budget"
    t0 = time.perf_counter()
    max_wall = float(msg.get("max_wall_s") or np.inf)
    while steps < max_steps:
        if time.perf_counter() - t0 > max_wall:
            status = "wall budget"
            break
        integ.step(block)
        steps += block
        e = s.getEnergy()
        history.append((time.perf_counter() - t0, e.potentialEnergy, e.spontaneousCurvatureEnergy))
        # Its error norm: v . f with the step direction v (src/solver/integrator/*.cpp), which is f
        # itself for Euler; the conjugate gradient's binding does not expose its EXIT flag, so the
        # test is made here on the forces of the block's last step, |f|^2 < tolerance.
        f = np.asarray(s.getForces().getMechanicalForceVec())
        if float(np.sum(f * f)) < tolerance:
            status = "converged"
            break
        if not np.isfinite(e.potentialEnergy):
            status = "diverged"
            break
    wall = time.perf_counter() - t0
    s.computeConservativeForcing()
    s.computeTotalEnergy()
    area, volume = geo.getSurfaceArea(), geo.getVolume()
    np.savez(msg["out"], vertices=np.asarray(geo.getVertexMatrix()), faces=faces)
    return {"ok": True, "status": status, "steps": steps, "wall_s": wall, "setup_s": setup_s,
            **_energies(s), "area": area, "volume": volume,
            "reduced_volume": 6.0 * np.sqrt(np.pi) * volume / area ** 1.5,
            "max_normal_force_density": _normal_force_density(geo, s), "history": history}


COMMANDS = {"hello": cmd_hello, "setup": cmd_setup, "eval": cmd_eval, "step": cmd_step, "relax": cmd_relax}


def main():
    for line in sys.stdin:
        if not line.strip():
            continue
        msg = json.loads(line)
        if msg.get("cmd") == "quit":
            break
        try:
            out = COMMANDS[msg["cmd"]](msg)
        except Exception as exc:  # noqa: BLE001 - reported to the caller, which decides
            out = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
