"""Self-describing tables: a JSON sidecar beside each CSV a job writes.

Host side, standard library and numpy only. ``landscape.csv`` gets ``landscape.json`` and
``timeseries.csv`` gets ``timeseries.json`` (`sidecar_path`): the package version, the job, the
run's parameters and, for every column in the CSV's order, its unit and a description, so a
table read years later (or by another program) says what its numbers are::

    {"file": "landscape.csv", "job": "landscape", "jaxvesicle_version": "0.1.0",
     "created": "2026-...Z", "units": "reduced units: ...",
     "columns": [{"name": "chi_target", "unit": "dimensionless", "description": "..."}, ...],
     "parameters": {...}}

Units are `io.unit_of`'s (the run file's), completed by `UNITS` for the columns only the tables
have. A column with no description or no unit is refused (`describe_columns`): a table never
goes out with an undocumented column.
"""

from __future__ import annotations

import datetime
import os
import re

from ._atomic import atomic_path

__all__ = ["DESCRIPTIONS", "UNITS", "UNITS_NOTE", "describe_columns", "sidecar_path", "write_sidecar",
           "read_sidecar"]

UNITS_NOTE = ("reduced units: lengths in the units of the vertices (R_v = 1 in the paper's set-up), energies "
              "in the units of the moduli (kappa_b = 0.01 in Table 1), time in the units of dt (physical for "
              "the euler route, fictitious for fire and precond); *_norm energies are divided by 8 pi kappa_b")
"""What the units of a sidecar mean (its ``units`` entry)."""

UNITS = {"remeshes": "count", "redistributions": "count", "restarted_from": "dimensionless", "chi_vertex": "dimensionless", "status": "text", "task": "text", "radius": "length",
         "side": "text", "u": "dimensionless", "level": "index", "F": "energy", "dF": "energy",
         "F_norm": "dimensionless", "chi_mean": "dimensionless", "chi_std": "dimensionless", "n_samples": "count",
         "g": "dimensionless", "tau": "time", "ess": "count", "E_area_mean": "energy", "E_volume_mean": "energy"}
"""Units of the table columns that the run file's `io.UNITS` does not name."""

DESCRIPTIONS = {
    "F": "free energy F(chi) at the run's kT, relative to its lowest bin (MBAR over the sampled windows)",
    "dF": "one standard error of F (MBAR's analytic estimate from uncorrelated samples)",
    "F_norm": "F / (8 pi kappa_b)",
    "chi_mean": "mean of the window's sampled chi", "chi_std": "standard deviation of the window's sampled chi",
    "n_samples": "samples recorded after the equilibration",
    "g": "statistical inefficiency of chi (pymbar.timeseries): samples per independent sample",
    "tau": "autocorrelation time of chi, (g - 1) / 2 sample intervals",
    "ess": "effective sample size n_samples / g",
    "E_area_mean": "mean of the area penalty over the samples", "E_volume_mean": "mean of the volume penalty "
                                                                                "over the samples",
    "chi_target": "the window's umbrella target chi* of the wrapping fraction",
    "chi": "the reached wrapping fraction chi = -E_adhesion / (4 pi U R_p^2), by the run's adhesion rule "
           "(two particles: their mean)",
    "E_total": "E_bending + E_area + E_volume + E_adhesion (+ E_ev): the total energy without the bias",
    "E_bending": "bending energy, eq. (1)",
    "E_area": "area penalty kappa_a (A - A0)^2 / A0, eq. (2)",
    "E_volume": "volume penalty kappa_v (V - V0)^2 / V0, eq. (3)",
    "E_adhesion": "Morse adhesion energy, by the run's adhesion rule (eq. 14 or triangle quadrature)",
    "E_bias": "umbrella biases k_chi / 2 (chi - chi*)^2 (and the distance bias, the edge tether) (not in E_total)",
    "E_ev": "excluded-volume energy between particles",
    "E_total_norm": "E_total / (8 pi kappa_b)",
    "E_bending_norm": "E_bending / (8 pi kappa_b): 1 for a sphere",
    "steps": "steps the window ran",
    "converged": "True when the window passed its convergence test",
    "status": "converged, step budget, stalled (FIRE's step collapsed), diverged: cause, or stopped: cause",
    "repairs": "inverted-triangle repairs by a remesh (--repair-inverted)",
    "redistributions": "remeshes that let the vertices flow to an even density (--redistribute-above)",
    "restarted_from": "chi* of the converged window whose end state this one restarted from (--neighbour-restarts; "
                      "NaN: not restarted)",
    "area_strain": "A / A0 - 1 of the final mesh",
    "chi_vertex": "chi by the vertex rule of eq. (14) on the same final mesh",
    "E_adhesion_vertex": "E_adhesion by the vertex rule of eq. (14) on the same final mesh",
    "max_normal_force_density": "max_i |f_i . n_i| / A_i of the last block: the normal force per area",
    "remeshes": "remeshes the window had",
    "distance": "distance between the two particles' centres",
    "time": "time at the end of the block (the route's own time)",
    "step": "step count at the end of the block",
    "stage": "the scene's stage (1-based)",
    "block": "block index within the stage's relaxation",
    "reduced_volume": "v = 6 sqrt(pi) V / A^1.5",
    "area": "membrane area A",
    "volume": "enclosed volume V",
    "energy_rate": "|E(t) - E(t - T_block)| / (|E(t)| T_block): the relative energy change per unit time",
    "task": "the sweep's task: the name of its landscape's folder inside the sweep's folder",
    "radius": "particle radius R_p",
    "side": "outside (C_r = +R_p) or inside (C_r = -R_p): where the particle sits",
    "u": "reduced adhesion u; U = u kappa_b / R_p^2",
    "level": "icosphere level of the membrane mesh (20 4^L triangles)",
}
"""Description of every column of landscape.csv, timeseries.csv and sweep.csv (patterns: `_PATTERNS`)."""

_PATTERNS = ((re.compile(r"chi_(\d+)$"), "wrapping fraction of particle {0} (0-based; empty before it enters)"),
             (re.compile(r"center_([xyz])$"), "{0} coordinate of the particle's centre (body frame: fixed)"))


def _description(name: str) -> str | None:
    if name in DESCRIPTIONS:
        return DESCRIPTIONS[name]
    for pattern, text in _PATTERNS:
        m = pattern.match(name)
        if m:
            return text.format(*m.groups())
    return None


def describe_columns(columns) -> list:
    """``[{"name", "unit", "description"}, ...]`` for ``columns`` (in their order).

    Raises:
      ValueError: a column without a description (`DESCRIPTIONS`) or without a known unit.
    """
    from .io import UNKNOWN_UNIT, unit_of

    out, missing = [], []
    for name in columns:
        unit, text = unit_of(name, UNITS), _description(name)
        if text is None or unit == UNKNOWN_UNIT:
            missing.append(name)
        out.append({"name": name, "unit": unit, "description": text})
    if missing:
        raise ValueError(f"columns without a description or unit: {missing}; add them to sidecar.DESCRIPTIONS "
                         f"and sidecar.UNITS (or io.UNITS)")
    return out


def sidecar_path(csv_path) -> str:
    """``landscape.csv`` -> ``landscape.json``: the sidecar's path beside its table."""
    root, _ = os.path.splitext(os.fspath(csv_path))
    return root + ".json"


def write_sidecar(csv_path, *, job: str, columns, parameters: dict, timings: dict | None = None) -> str:
    """Write the sidecar of the table ``csv_path`` (atomically); returns its path.

    Args:
      csv_path: the CSV it describes. job: the job's name (``"landscape"``, ``"scene"``).
      columns: the CSV's columns in order. parameters: the run's options and model parameters
        (JSON-serialisable: numpy scalars and arrays are written as numbers and lists).
      timings: where the run's wall time went (seconds by part), written as ``"timings"``.
    """
    import json

    import numpy as np

    from . import __version__

    doc = {"file": os.path.basename(os.fspath(csv_path)), "job": job, "jaxvesicle_version": __version__,
           "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "units": UNITS_NOTE, "columns": describe_columns(columns), "parameters": parameters}
    if timings is not None:
        doc["timings"] = {k: float(v) for k, v in timings.items()}
    path = sidecar_path(csv_path)
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        json.dump(doc, fh, indent=2, default=lambda o: np.asarray(o).tolist())
    return path


def read_sidecar(csv_path) -> dict:
    """The sidecar of ``csv_path`` as written by `write_sidecar`."""
    import json

    with open(sidecar_path(csv_path)) as fh:
        return json.load(fh)
