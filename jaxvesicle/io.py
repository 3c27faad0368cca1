"""HDF5 run files (h5py): parameters, per-block history, resumable checkpoints.

Host side only (numpy + h5py). A run file holds

* attributes: ``meta`` (JSON: the run's parameters and options), the
  package version, the JAX version, ``dtype`` (the run's float dtype), the
  device, the Python version and whether x64 is enabled;
* ``history/<column>``: one row per completed block;
* ``state/<name>``: the arrays needed to resume (positions, faces, FIRE
  velocities, per-window status, ...).

Every write goes to a temporary file that is renamed over the old one, so an
interrupted run always leaves a complete file holding every completed block.
"""

from __future__ import annotations

import json
import os
import platform

import numpy as np

__all__ = ["write_run", "read_run", "write_csv"]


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


def write_run(path, meta: dict, arrays: dict, history: list) -> None:
    """Atomically write a run file.

    Args:
      path: the ``.h5`` file. meta: JSON-serialisable parameters.
      arrays: name -> numpy array (the resumable state).
      history: list of dicts with the same numeric keys (one per block).
    """
    import h5py

    path = os.fspath(path)
    tmp = path + ".partial"
    with h5py.File(tmp, "w") as h:
        h.attrs["meta"] = json.dumps(meta)
        for k, v in _environment().items():
            h.attrs[k] = v
        h.attrs["dtype"] = _dtype_of(meta, arrays)
        st = h.create_group("state")
        for k, a in arrays.items():
            a = np.asarray(a)
            if a.dtype.kind in "UO":  # text: variable-length UTF-8 strings
                st.create_dataset(k, data=a.astype(object), dtype=h5py.string_dtype())
            else:
                st.create_dataset(k, data=a)
        hist = h.create_group("history")
        if history:
            for k in history[0]:
                col = np.asarray([row[k] for row in history])
                if col.dtype.kind in "fiub":
                    hist.create_dataset(k, data=col)
                else:
                    hist.create_dataset(k, data=np.asarray([json.dumps(x) for x in col.tolist()],
                                                           dtype=h5py.string_dtype()))
    os.replace(tmp, path)


def read_run(path):
    """``(meta, arrays, history, attrs)`` from a run file written by `write_run`."""
    import h5py

    with h5py.File(os.fspath(path), "r") as h:
        meta = json.loads(h.attrs["meta"])
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h.attrs.items() if k != "meta"}
        arrays = {}
        for k, v in h["state"].items():
            a = np.asarray(v)
            arrays[k] = a.astype(str) if a.dtype.kind in "OS" else a
        cols = {}
        for k, v in h["history"].items():
            a = np.asarray(v)
            cols[k] = [json.loads(x) for x in a.astype(str)] if a.dtype.kind in "OSU" else a.tolist()
        n = len(next(iter(cols.values()))) if cols else 0
        history = [{k: cols[k][i] for k in cols} for i in range(n)]
    return meta, arrays, history, attrs


def write_csv(path, rows: list, columns: list) -> None:
    """Atomically write ``rows`` (dicts) as CSV with the given column order."""
    import csv

    path = os.fspath(path)
    tmp = path + ".partial"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    os.replace(tmp, path)
