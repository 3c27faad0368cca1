"""The job recorder: HDF5 run files (h5py), CSV tables, JSON summaries, all written atomically.

Host side only (numpy + h5py; JAX is imported only to record its version).
A run file (schema `RUN_SCHEMA`) holds

* attributes: ``meta`` (JSON: the job, its options and parameters),
  ``schema``, the package version, the JAX version, ``dtype`` (the run's float
  dtype), the device, the Python version and whether x64 is enabled;
* ``state/<name>``: the named arrays needed to resume (positions, faces, FIRE
  velocities, per-window status, ...; a leading window axis W in the
  landscape job), each with a ``units`` attribute (`UNITS`) and, for tables
  such as ``stats_energies``, a ``columns`` attribute naming its columns;
* ``history/<column>``: one row per completed block, with ``units`` where known;
* ``table/<column>`` (when the job gives one): the final results table, the
  same columns as its CSV (attribute ``columns``: their order).

Units are the model's reduced units: lengths in the units of the vertices
(R_v = 1 in the paper's scenes), energies in the units of the moduli
(kappa_b = 0.01 in Table 1), time in the units of dt (physical for Euler,
fictitious for FIRE and the smoothed flow). A name that is neither in `UNITS`
nor matched by its patterns (``chi_<i>``, ``center_*``, ``E_*``, ``E_*_norm``)
nor given by the job (``write_run(..., units=)``) is written with the unit
`UNKNOWN_UNIT`.

Every file goes through `atomic_path`: it is written under a temporary name
and renamed over the old one, so an interrupted run always leaves a complete
file holding every completed block.
"""

from __future__ import annotations

import json
import os
import platform
import re

import numpy as np

from ._atomic import atomic_path as atomic_path

__all__ = ["atomic_path", "write_json", "write_run", "read_run", "read_table", "read_units", "check_resume",
           "write_csv", "unit_of", "RUN_SCHEMA", "UNITS", "UNKNOWN_UNIT"]

RUN_SCHEMA = 2
"""Layout version of run files, stored as the attribute ``schema``. 1 (no
attribute): the loop state as anonymous ``carry_<i>``/``stats_<i>`` arrays;
2: named arrays with units, the ``table`` group. `check_resume` refuses other
versions."""

UNKNOWN_UNIT = "unknown"
"""The ``units`` attribute of an array a job adds that `UNITS` does not know."""

_LENGTH3 = "length^3"
UNITS = {
    # the loop state (carry): leading window axis W
    "x": "length", "centers": "length", "step": "steps", "time": "time",
    "fire_v": "length/time", "fire_vc": "length/time", "fire_dt": "time", "fire_alpha": "dimensionless",
    "fire_n_pos": "steps", "precond_v": "length", "faces": "index",
    # the statistics of the last block
    "stats_energies": "energy", "stats_chi": "dimensionless", "stats_max_force": "energy/length",
    "stats_max_force_density": f"energy/{_LENGTH3}", "stats_max_normal_force_density": f"energy/{_LENGTH3}",
    "stats_first_bad_step": "steps", "stats_n_inverted": "count", "stats_area": "length^2",
    "stats_volume": _LENGTH3,
    # the host loop
    "status": "text", "streak": "blocks", "e_prev": "energy", "t_prev": "time", "chi": "dimensionless",
    "rates": "1/time", "eff": "dimensionless", "n_blocks": "blocks", "repairs": "count", "e0": "energy",
    "scale": "energy", "n_flipped": "count", "integrator": "text",
    # history and table columns
    "block": "blocks", "energy_rate": "1/time", "wall_s": "s", "chi_target": "dimensionless",
    "chi_target_eff": "dimensionless", "steps": "steps", "converged": "flag", "area_strain": "dimensionless",
    "distance": "length", "area": "length^2", "volume": _LENGTH3, "reduced_volume": "dimensionless",
    "max_force": "energy/length", "max_force_density": f"energy/{_LENGTH3}",
    "max_normal_force_density": f"energy/{_LENGTH3}", "min_angle_deg": "degree",
    "max_edge_ratio": "dimensionless", "stage": "index",
}
"""Unit of each named array and column of a run file (module docstring: the reduced units)."""

_UNIT_PATTERNS = ((re.compile(r"chi_\d+$"), "dimensionless"), (re.compile(r"center_(\d+|[xyz])$"), "length"),
                  (re.compile(r"E_\w+_norm$"), "dimensionless"), (re.compile(r"E_\w+$"), "energy"))


def unit_of(name: str, units: dict | None = None) -> str:
    """The unit of an array or column: ``units`` (the job's own), `UNITS`, the name patterns, else `UNKNOWN_UNIT`."""
    for table in (units or {}, UNITS):
        if name in table:
            return table[name]
    for pattern, unit in _UNIT_PATTERNS:
        if pattern.match(name):
            return unit
    return UNKNOWN_UNIT


def write_json(path, obj, *, indent: int = 2) -> None:
    """Atomically write ``obj`` as JSON (a summary file)."""
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        json.dump(obj, fh, indent=indent)


def _environment():
    import jax

    from . import __version__

    dev = jax.devices()[0]
    return {"jaxvesicle_version": __version__, "jax_version": jax.__version__,
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
            "n_devices": len(jax.devices()), "python": platform.python_version(),
            "jax_enable_x64": bool(jax.config.jax_enable_x64)}


def _dtype_of(meta, arrays) -> str:
    """The run's float dtype: ``meta["dtype"]``, ``meta["options"]["dtype"]``, else the first float array's."""
    d = meta.get("dtype") or (meta.get("options") or {}).get("dtype")
    if d:
        return str(d)
    for a in arrays.values():
        a = np.asarray(a)
        if a.dtype.kind == "f":
            return str(a.dtype)
    return "unknown"


def _write_columns(group, rows: list, units: dict | None) -> None:
    """Columns of ``rows`` (dicts with the same keys) as datasets named after the keys.

    Numbers and flags are stored as they are, text as strings (``encoding``
    ``text``), anything else (lists of unequal length, None) as JSON strings
    (``encoding`` ``json``).
    """
    import h5py

    if not rows:
        return
    group.attrs["columns"] = list(rows[0])
    for k in rows[0]:
        vals = [row[k] for row in rows]
        try:
            kind = np.asarray(vals).dtype.kind
        except ValueError:  # ragged (lists of unequal length)
            kind = "O"
        if kind in "fiub":
            ds = group.create_dataset(k, data=np.asarray(vals))
        elif kind == "U":
            ds = group.create_dataset(k, data=np.asarray(vals, dtype=object), dtype=h5py.string_dtype())
            ds.attrs["encoding"] = "text"
        else:
            enc = [json.dumps(x, default=lambda o: np.asarray(o).tolist()) for x in vals]
            ds = group.create_dataset(k, data=np.asarray(enc, dtype=object), dtype=h5py.string_dtype())
            ds.attrs["encoding"] = "json"
        ds.attrs["units"] = unit_of(k, units)


def _read_columns(group) -> list:
    cols = {}
    order = [str(c) for c in group.attrs.get("columns", list(group))]
    for k in order:
        v = group[k]
        a = np.asarray(v)
        if a.dtype.kind in "OSU":
            text = a.astype(str)
            cols[k] = text.tolist() if v.attrs.get("encoding") == "text" else [json.loads(x) for x in text]
        else:
            cols[k] = a.tolist()
    n = len(next(iter(cols.values()))) if cols else 0
    return [{k: cols[k][i] for k in cols} for i in range(n)]


def write_run(path, meta: dict, arrays: dict, history: list, *, table: list | None = None,
              units: dict | None = None, columns: dict | None = None) -> None:
    """Atomically write a run file (schema `RUN_SCHEMA`).

    Args:
      path: the ``.h5`` file. meta: JSON-serialisable parameters (``meta["job"]``:
        the job's name, checked by `check_resume`).
      arrays: name -> numpy array (the resumable state; names as in `UNITS`).
      history: list of dicts with the same keys (one per block).
      table: the job's final results, a list of row dicts (the CSV's columns), or None.
      units: name -> unit of the arrays and columns the job adds itself.
      columns: array name -> the names of its last axis (e.g. ``stats_energies``:
        `dynamics.ENERGY_NAMES`), stored as the attribute ``columns``.
    """
    import h5py

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h:
        h.attrs["meta"] = json.dumps(meta)
        h.attrs["schema"] = RUN_SCHEMA
        for k, v in _environment().items():
            h.attrs[k] = v
        h.attrs["dtype"] = _dtype_of(meta, arrays)
        st = h.create_group("state")
        for k, a in arrays.items():
            a = np.asarray(a)
            if a.dtype.kind in "UO":  # text: variable-length UTF-8 strings
                ds = st.create_dataset(k, data=a.astype(object), dtype=h5py.string_dtype())
            else:
                ds = st.create_dataset(k, data=a)
            ds.attrs["units"] = unit_of(k, units)
            if columns and k in columns:
                ds.attrs["columns"] = list(columns[k])
        _write_columns(h.create_group("history"), history, units)
        if table is not None:
            _write_columns(h.create_group("table"), table, units)


def read_run(path):
    """``(meta, arrays, history, attrs)`` from a run file written by `write_run`.

    ``attrs`` holds the file's attributes (versions, device, dtype) and
    ``schema`` (1 for files written before it was recorded).
    """
    import h5py

    with h5py.File(os.fspath(path), "r") as h:
        meta = json.loads(h.attrs["meta"])
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h.attrs.items() if k != "meta"}
        attrs["schema"] = int(attrs.get("schema", 1))
        arrays = {}
        for k, v in h["state"].items():
            a = np.asarray(v)
            arrays[k] = a.astype(str) if a.dtype.kind in "OS" else a
        history = _read_columns(h["history"])
    return meta, arrays, history, attrs


def read_table(path) -> list | None:
    """The final results table of a run file (list of row dicts), or None if the job has not written it."""
    import h5py

    with h5py.File(os.fspath(path), "r") as h:
        return _read_columns(h["table"]) if "table" in h else None


def read_units(path) -> dict:
    """``{"state/x": "length", "history/chi": "dimensionless", ...}``: the ``units`` attribute of every dataset."""
    import h5py

    out = {}
    with h5py.File(os.fspath(path), "r") as h:
        for g in ("state", "history", "table"):
            if g in h:
                out.update({f"{g}/{k}": str(v.attrs.get("units", UNKNOWN_UNIT)) for k, v in h[g].items()})
    return out


def _same(a, b) -> bool:
    norm = lambda v: json.loads(json.dumps(v))  # noqa: E731  (tuples and lists alike, as stored)
    return norm(a) == norm(b)


def check_resume(path, job: str, options: dict | None = None) -> dict:
    """Refuse to resume from ``path`` unless it holds a ``job`` run of this schema with these options.

    ``options``: the options of the resuming call, compared with
    ``meta["options"]`` of the file (only the names given; None: not compared).
    Returns the file's ``meta``.

    Raises:
      ValueError: the file is missing, has another schema version, holds
        another job, or was written with other options; the message names
        the difference and the fix.
    """
    import h5py

    path = os.fspath(path)
    name = os.path.basename(path)
    if not os.path.exists(path):
        raise ValueError(f"--resume: {path} does not exist; start the run without --resume")
    with h5py.File(path, "r") as h:
        meta = json.loads(h.attrs["meta"])
        schema = int(h.attrs.get("schema", 1))
    if schema != RUN_SCHEMA:
        old = " (schema 1 stores the loop state as anonymous carry_<i>/stats_<i> arrays)" if schema == 1 else ""
        raise ValueError(f"--resume: {path} is a run file of schema {schema}{old}; this jaxvesicle reads "
                         f"schema {RUN_SCHEMA}. Fix: start the run again without --resume (or in another "
                         f"--out), or resume it with the jaxvesicle version that wrote it")
    if meta.get("job") != job:
        raise ValueError(f"--resume: {path} holds a {meta.get('job')!r} run, this call is a {job!r} run. "
                         f"Fix: give the --out folder of a {job!r} run")
    stored = meta.get("options") or {}
    missing = object()
    diff = [k for k in (options or {}) if stored.get(k, missing) is missing or not _same(stored[k], options[k])]
    if diff:
        was = ", ".join(f"{k}={stored[k]!r}" if k in stored else f"no {k}" for k in diff)
        asks = ", ".join(f"{k}={options[k]!r}" for k in diff)
        raise ValueError(f"--resume: {name} was written with {was}, this call asks {asks}. Fix: drop "
                         f"{'that option' if len(diff) == 1 else 'those options'} (a resumed run continues "
                         f"with the stored ones) or start a new run in another --out")
    return meta


def write_csv(path, rows: list, columns: list) -> None:
    """Atomically write ``rows`` (dicts) as CSV with the given column order."""
    import csv

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
