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
  same columns as its CSV (attribute ``columns``: their order);
* ``manifest`` (attribute, JSON): for every dataset its shape, dtype and the SHA-256
  digest of its values and attributes, the digest of ``meta`` and the column order of
  each group. Numeric arrays are also stored with HDF5's Fletcher-32 filter, and the
  file's own structure (superblock, object headers) is checksummed (HDF5 1.8 format).
  `read_run` verifies all of it: a truncated, zeroed or garbled file, a missing, added
  or reshaped dataset is refused with `RunFileError`, never read as wrong numbers.

Units are the model's reduced units: lengths in the units of the vertices
(R_v = 1 in the paper's scenes), energies in the units of the moduli
(kappa_b = 0.01 in Table 1), time in the units of dt (physical for Euler,
fictitious for FIRE and the smoothed flow). A name that is neither in `UNITS`
nor matched by its patterns (``chi_<i>``, ``center_*``, ``E_*``, ``E_*_norm``)
nor given by the job (``write_run(..., units=)``) is written with the unit
`UNKNOWN_UNIT`.

Every file goes through `atomic_path`: it is written under a temporary name,
flushed to the disk and renamed over the old one, so an interrupted run always
leaves a complete file holding every completed block; a write that fails (a
full disk) raises `WriteError` and leaves the old file as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re

import numpy as np

from ._atomic import WriteError as WriteError
from ._atomic import atomic_path as atomic_path

__all__ = ["atomic_path", "write_json", "write_run", "read_run", "read_table", "read_units", "check_resume",
           "write_csv", "unit_of", "RUN_SCHEMA", "UNITS", "UNKNOWN_UNIT", "RunFileError", "WriteError"]

RUN_SCHEMA = 3
"""Layout version of run files, stored as the attribute ``schema``. 1 (no
attribute): the loop state as anonymous ``carry_<i>``/``stats_<i>`` arrays;
2: named arrays with units, the ``table`` group; 3: checksums (the ``manifest``
attribute, Fletcher-32 on numeric arrays, the HDF5 1.8 format's checksummed
structure). `check_resume` refuses other versions."""

_GROUPS = ("state", "history", "table")
_LIBVER = "v108"  # the oldest format with checksummed superblock and object headers
_SEAL_BYTES = 512  # the HDF5 user block: HDF5 ignores it; it holds the seal (`_seal`)
_SEAL_MAGIC = b"jaxvesicle run file\n"


def _hash_file(path: str, start: int) -> tuple:
    """``(size of the file, sha256 hex of its bytes from ``start`` on)`` (read in 1 MiB pieces)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        fh.seek(start)
        for piece in iter(lambda: fh.read(2**20), b""):
            h.update(piece)
        return os.fstat(fh.fileno()).st_size, h.hexdigest()


def _seal(path: str) -> None:
    """Write the seal into the user block of a closed run file: the magic line, then JSON with
    the file's size in bytes and the SHA-256 of everything after the user block."""
    size, digest = _hash_file(path, _SEAL_BYTES)
    text = _SEAL_MAGIC + json.dumps({"schema": RUN_SCHEMA, "bytes": size, "sha256": digest}).encode()
    with open(path, "r+b") as fh:
        fh.write(text.ljust(_SEAL_BYTES, b" "))


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _seal_problem(path: str) -> tuple:
    """``(sealed, problem)``: the seal of a run file checked before HDF5 parses it (HDF5 can
    hang on a damaged file: measured, 512 zeroed bytes inside an attribute heap hung h5py 3.16
    with HDF5 2.0 in ``attrs[...]``).

    ``sealed`` False with no problem: a file without a user block, written before schema 3
    (HDF5's signature at byte 0). ``problem``: why the file does not match its seal (or why
    a file with a user block has no seal), else None."""
    with open(path, "rb") as fh:
        head = fh.read(_SEAL_BYTES)
    if not head.startswith(_SEAL_MAGIC):
        if head.startswith(_HDF5_SIGNATURE):
            return False, None
        return False, (f"its first {_SEAL_BYTES} bytes (the seal: size and SHA-256 of the file) are overwritten "
                       f"or it is not a run file")
    try:
        seal = json.loads(head[len(_SEAL_MAGIC):].decode().strip())
        want, digest = int(seal["bytes"]), str(seal["sha256"])
    except (ValueError, KeyError, TypeError):
        return True, f"its seal (size and SHA-256, in the first {_SEAL_BYTES} bytes) is garbled"
    size, got = _hash_file(path, _SEAL_BYTES)
    if size < want:
        return True, f"the file is truncated: {size:,} of its {want:,} bytes are there"
    if size > want:
        return True, f"the file has {size:,} bytes, {want:,} when it was written"
    if got != digest:
        return True, ("its SHA-256 does not match the one written with it: bytes of the file were overwritten "
                      "(garbled, zeroed) or it was changed after it was written")
    return True, None


class RunFileError(ValueError):
    """A run file that cannot be trusted or does not fit the call: unreadable, truncated,
    corrupted (a checksum fails), a dataset missing or reshaped, another schema, job or
    options. The message is one line naming the file, what is wrong and how to go on."""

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
    "scale": "energy", "n_flipped": "count", "flip_counts": "count", "redistributions": "count", "integrator": "text",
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


def _digest(a, attrs: dict | None = None) -> str:
    """SHA-256 of an array's dtype, shape and values (text: its strings) and of ``attrs``."""
    a = np.asarray(a)
    h = hashlib.sha256()
    if a.dtype.kind in "OSU":
        h.update(b"text" + repr(a.shape).encode())
        h.update(json.dumps([str(x) for x in a.ravel().tolist()]).encode())
    else:
        h.update(a.dtype.str.encode() + repr(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(json.dumps(attrs or {}, sort_keys=True, default=lambda o: np.asarray(o).tolist()).encode())
    return h.hexdigest()


def _attrs_of(ds) -> dict:
    return {k: (v.decode() if isinstance(v, bytes) else np.asarray(v).tolist()) for k, v in ds.attrs.items()}


def _put(group, name, a, manifest: dict, attrs: dict) -> None:
    """Create the dataset ``group/name`` (numeric: Fletcher-32; text: UTF-8 strings) with ``attrs``
    and record its shape, dtype and digest in ``manifest``."""
    import h5py

    a = np.asarray(a)
    if a.dtype.kind in "UO":  # text: variable-length UTF-8 strings
        data = np.asarray([str(x) for x in a.ravel().tolist()], dtype=object).reshape(a.shape)
        ds = group.create_dataset(name, data=data, dtype=h5py.string_dtype())
        dtype = "text"
    else:
        ds = group.create_dataset(name, data=a, **({"fletcher32": True} if a.ndim and a.size else {}))
        dtype = a.dtype.str
    for k, v in attrs.items():
        ds.attrs[k] = v
    manifest[f"{group.name.strip('/')}/{name}"] = {"shape": list(a.shape), "dtype": dtype,
                                                   "sha256": _digest(a, _attrs_of(ds))}


def _write_columns(group, rows: list, units: dict | None, manifest: dict) -> None:
    """Columns of ``rows`` (dicts with the same keys) as datasets named after the keys (in ``manifest``).

    Numbers and flags are stored as they are, text as strings (``encoding``
    ``text``), anything else (lists of unequal length, None) as JSON strings
    (``encoding`` ``json``).
    """
    if not rows:
        return
    group.attrs["columns"] = list(rows[0])
    manifest["columns"][group.name.strip("/")] = list(rows[0])
    datasets = manifest["datasets"]
    for k in rows[0]:
        vals = [row[k] for row in rows]
        try:
            kind = np.asarray(vals).dtype.kind
        except ValueError:  # ragged (lists of unequal length)
            kind = "O"
        if kind in "fiub":
            _put(group, k, np.asarray(vals), datasets, {"units": unit_of(k, units)})
        elif kind == "U":
            _put(group, k, np.asarray(vals, dtype=object), datasets, {"encoding": "text", "units": unit_of(k, units)})
        else:
            enc = [json.dumps(x, default=lambda o: np.asarray(o).tolist()) for x in vals]
            _put(group, k, np.asarray(enc, dtype=object), datasets, {"encoding": "json", "units": unit_of(k, units)})


def _read_columns(group: str, data: dict, columns: dict) -> list:
    """The rows of a column group from the verified datasets ``data`` (`_load`)."""
    cols = {}
    for k in columns.get(group, []):
        a, attrs = data[f"{group}/{k}"]
        if a.dtype.kind in "OSU":
            text = a.astype(str)
            cols[k] = text.tolist() if attrs.get("encoding") == "text" else [json.loads(x) for x in text]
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

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER, userblock_size=_SEAL_BYTES) as h:
            _write_file(h, meta, arrays, history, table, units, columns)
        _seal(tmp)


def _write_file(h, meta, arrays, history, table, units, columns) -> None:
    """The contents of a run file (`write_run`) into the open h5py file ``h``."""
    meta_text = json.dumps(meta)
    h.attrs["meta"] = meta_text
    h.attrs["schema"] = RUN_SCHEMA
    for k, v in _environment().items():
        h.attrs[k] = v
    h.attrs["dtype"] = _dtype_of(meta, arrays)
    manifest = {"meta": hashlib.sha256(meta_text.encode()).hexdigest(), "datasets": {}, "columns": {}}
    st = h.create_group("state")
    for k, a in arrays.items():
        attrs = {"units": unit_of(k, units)}
        if columns and k in columns:
            attrs["columns"] = list(columns[k])
        _put(st, k, a, manifest["datasets"], attrs)
    _write_columns(h.create_group("history"), history, units, manifest)
    if table is not None:
        _write_columns(h.create_group("table"), table, units, manifest)
    h.attrs["manifest"] = json.dumps(manifest)


_FIX = "Fix: start the run again (--overwrite), or resume from a copy of the file"


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return (text.splitlines()[0] if text else type(err).__name__)[:200]


def _read_dataset(ds):
    import h5py

    if h5py.check_string_dtype(ds.dtype) is not None:
        a = ds.asstr()[()]
        return np.asarray(a, dtype=object).astype(str) if not isinstance(a, str) else np.asarray(a)
    return np.asarray(ds[()])


def _load(path, *, verify: bool = True, groups=_GROUPS, fix: str = _FIX):
    """``(meta, attrs, data, columns)`` of a run file, checked against its manifest.

    ``data``: ``"group/name" -> (array, dataset attributes)`` for the datasets of ``groups``;
    ``columns``: the column order of each column group. With ``verify`` every dataset is
    compared with the manifest (present, nothing added, shape, dtype, SHA-256; Fletcher-32 on
    read); a file without a manifest (schema < 3) is refused.

    Raises:
      RunFileError: one line naming the file, what is wrong and ``fix``.
    """
    import h5py

    path = os.fspath(path)

    def bad(what, err=None):
        return RunFileError(f"{path}: {what}{' (' + _first_line(err) + ')' if err is not None else ''}. {fix}")

    if not os.path.isfile(path):
        raise bad("no such file" if not os.path.exists(path) else "not a file")
    if os.path.getsize(path) == 0:
        raise bad("the file is empty (0 bytes)")
    try:
        sealed, problem = _seal_problem(path)
    except OSError as err:
        raise bad("it cannot be read", err) from err
    if problem is not None:
        raise bad(problem)
    try:
        h = h5py.File(path, "r")
    except Exception as err:  # noqa: BLE001  (h5py raises OSError, KeyError, ... on a damaged file)
        raise bad("not a readable HDF5 run file: truncated, zeroed or garbled", err) from err
    with h:
        try:
            raw = {k: h.attrs[k] for k in h.attrs}
        except Exception as err:  # noqa: BLE001
            raise bad("its attributes cannot be read: the file is damaged", err) from err
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in raw.items() if k not in ("meta", "manifest")}
        try:
            meta_text = raw["meta"].decode() if isinstance(raw["meta"], bytes) else str(raw["meta"])
            meta = json.loads(meta_text)
        except KeyError:
            raise bad("it has no 'meta' attribute: not a jaxvesicle run file") from None
        except Exception as err:  # noqa: BLE001
            raise bad("its 'meta' attribute is not valid JSON: the file is damaged", err) from err
        try:
            attrs["schema"] = int(attrs.get("schema", 1))
        except (TypeError, ValueError) as err:
            raise bad(f"its 'schema' attribute {attrs.get('schema')!r} is not a number", err) from err
        manifest = None
        if "manifest" in raw:
            try:
                text = raw["manifest"].decode() if isinstance(raw["manifest"], bytes) else str(raw["manifest"])
                manifest = json.loads(text)
                entries, columns = dict(manifest["datasets"]), dict(manifest["columns"])
            except Exception as err:  # noqa: BLE001
                raise bad("its checksum manifest is damaged", err) from err
        if verify and not sealed:
            raise bad(f"it has no seal (schema {attrs['schema']}, written before schema 3), so it cannot be "
                      f"verified; read it with read_run(path, verify=False)")
        if verify and manifest is None:
            raise bad(f"it has no checksums (schema {attrs['schema']}, written before schema 3), so it cannot be "
                      f"verified; read it with read_run(path, verify=False)")
        if verify and hashlib.sha256(meta_text.encode()).hexdigest() != manifest["meta"]:
            raise bad("its 'meta' attribute (the job and its options) fails its SHA-256 checksum: the file is "
                      "corrupted")
        data = {}
        try:
            present = {f"{g}/{k}" for g in groups if g in h for k in h[g]}
        except Exception as err:  # noqa: BLE001
            raise bad("its groups cannot be listed: the file is damaged", err) from err
        if verify:
            wanted = {k for k in entries if k.split("/", 1)[0] in groups}
            missing, extra = sorted(wanted - present), sorted(present - wanted)
            if missing:
                raise bad(f"dataset {missing[0]} is missing{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}"
                          f" though the file's manifest lists it")
            if extra:
                raise bad(f"dataset {extra[0]} is not in the file's manifest: the file was changed after it was "
                          f"written")
        else:
            columns = {g: [str(c) for c in h[g].attrs.get("columns", list(h[g]))] for g in groups
                       if g in h and g != "state"}
        for key in sorted(present):
            try:
                ds = h[key]
                if verify:
                    e = entries[key]
                    if list(ds.shape) != list(e["shape"]):
                        raise bad(f"dataset {key} has shape {tuple(ds.shape)}, its manifest says {tuple(e['shape'])}: "
                                  f"it was reshaped or overwritten")
                a, a_attrs = _read_dataset(ds), _attrs_of(ds)
            except RunFileError:
                raise
            except Exception as err:  # noqa: BLE001  (a Fletcher-32 failure is an OSError)
                kind = "fails its Fletcher-32 checksum" if "letcher" in str(err) else "cannot be read"
                raise bad(f"dataset {key} {kind}: the file is corrupted", err) from err
            if verify and _digest(a, a_attrs) != entries[key]["sha256"]:
                raise bad(f"dataset {key} fails its SHA-256 checksum: the file is corrupted")
            data[key] = (a, a_attrs)
    return meta, attrs, data, columns


def read_run(path, *, verify: bool = True):
    """``(meta, arrays, history, attrs)`` from a run file written by `write_run`.

    ``attrs`` holds the file's attributes (versions, device, dtype) and
    ``schema`` (1 for files written before it was recorded). With ``verify`` (the
    default) every dataset is checked against the file's checksums first;
    ``verify=False`` reads a file of an older schema, unchecked.

    Raises:
      RunFileError: the file is missing, unreadable, truncated or corrupted, or (with
        ``verify``) it has no checksums; one line naming the file and what is wrong.
    """
    meta, attrs, data, columns = _load(path, verify=verify, groups=("state", "history"))
    arrays = {k.split("/", 1)[1]: a for k, (a, _) in data.items() if k.startswith("state/")}
    return meta, arrays, _read_columns("history", data, columns), attrs


def read_table(path, *, verify: bool = True) -> list | None:
    """The final results table of a run file (list of row dicts), or None if the job has not written it.

    Checked as in `read_run`."""
    _, _, data, columns = _load(path, verify=verify, groups=("table",))
    return _read_columns("table", data, columns) if "table" in columns else None


def read_units(path) -> dict:
    """``{"state/x": "length", "history/chi": "dimensionless", ...}``: the ``units`` attribute of every dataset."""
    import h5py

    path = os.fspath(path)
    problem = _seal_problem(path)[1]
    if problem is not None:
        raise RunFileError(f"{path}: {problem}. {_FIX}")
    out = {}
    with h5py.File(path, "r") as h:
        for g in ("state", "history", "table"):
            if g in h:
                out.update({f"{g}/{k}": str(v.attrs.get("units", UNKNOWN_UNIT)) for k, v in h[g].items()})
    return out


def _same(a, b) -> bool:
    norm = lambda v: json.loads(json.dumps(v))  # noqa: E731  (tuples and lists alike, as stored)
    return norm(a) == norm(b)


RESUME_FIX = ("Fix: start the run again with --overwrite (or in another --out), or resume from a copy of the "
              "file")
"""How to go on from a run file that `check_resume` refuses as damaged."""


def check_resume(path, job: str, options: dict | None = None, *, required=(), predates: dict | None = None) -> dict:
    """Refuse to resume from ``path`` unless it is a whole ``job`` run file of this schema with these options.

    Checks, in order: the file exists and opens as HDF5; its schema is `RUN_SCHEMA`;
    every dataset and ``meta`` pass their checksums and the manifest (`read_run`: nothing
    missing, added or reshaped); it holds a ``job`` run; ``options`` (the options of the
    resuming call, compared with ``meta["options"]`` of the file; only the names given;
    None: not compared) are the stored ones; the ``required`` state datasets are there.
    ``predates``: for options added after a file may have been written, the value each stood for
    before it existed (e.g. ``{"tangential_drift": 0.0}``); an option the file lacks is compared as
    that value. Returns the file's ``meta``.

    Raises:
      RunFileError (a ValueError): one line naming the file, what is wrong and the fix.
    """
    path = os.fspath(path)
    name = os.path.basename(path)
    if not os.path.exists(path):
        raise RunFileError(f"--resume: {path} does not exist; start the run without --resume")
    meta, attrs, _, _ = _load(path, verify=False, groups=(), fix=RESUME_FIX)
    schema = attrs["schema"]
    if schema != RUN_SCHEMA:
        old = {1: " (schema 1 stores the loop state as anonymous carry_<i>/stats_<i> arrays)",
               2: " (schema 2 has no checksums)"}.get(schema, "")
        raise RunFileError(f"--resume: {path} is a run file of schema {schema}{old}; this jaxvesicle reads "
                           f"schema {RUN_SCHEMA}. Fix: start the run again without --resume (or in another "
                           f"--out), or resume it with the jaxvesicle version that wrote it")
    _, _, data, _ = _load(path, verify=True, fix=RESUME_FIX)
    if meta.get("job") != job:
        raise RunFileError(f"--resume: {path} holds a {meta.get('job')!r} run, this call is a {job!r} run. "
                           f"Fix: give the --out folder of a {job!r} run")
    stored = {**(predates or {}), **(meta.get("options") or {})}
    missing = object()
    diff = [k for k in (options or {}) if stored.get(k, missing) is missing or not _same(stored[k], options[k])]
    if diff:
        was = ", ".join(f"{k}={stored[k]!r}" if k in stored else f"no {k}" for k in diff)
        asks = ", ".join(f"{k}={options[k]!r}" for k in diff)
        raise RunFileError(f"--resume: {name} was written with {was}, this call asks {asks}. Fix: drop "
                           f"{'that option' if len(diff) == 1 else 'those options'} (a resumed run continues "
                           f"with the stored ones) or start a new run in another --out")
    lacking = [k for k in required if f"state/{k}" not in data]
    if lacking:
        raise RunFileError(f"--resume: {path} lacks the state dataset{'s' if len(lacking) > 1 else ''} "
                           f"{', '.join(lacking)} that a {job!r} run resumes from. {RESUME_FIX}")
    return meta


def write_csv(path, rows: list, columns: list) -> None:
    """Atomically write ``rows`` (dicts) as CSV with the given column order."""
    import csv

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
