"""The user cache: compiled XLA programs and window start meshes kept between runs (host side).

A second run of the same job should not compile again, nor rebuild its starts. Two caches live
in one folder, `cache_dir` (``$JAXVESICLE_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxvesicle``,
else ``~/.cache/jaxvesicle``):

* ``xla/``: JAX's persistent compilation cache (``jax_compilation_cache_dir``). JAX keys each
  entry by the program, its shapes, the compile options, the JAX/jaxlib versions and the
  device, so an entry is never used for another program; a changed package compiles anew.
* ``starts/``: the pre-wrapped window starts of `shapes.wrapped_vesicle` (host numpy, about 1 s
  each at level 4) and the graded windows of `umbrella.grade_windows` (keyed by the window's
  arrays and the grading), one ``.npz`` per start, keyed by every argument and by a hash of the source
  of the modules that build them (`shapes`, `remesh`, `mesh`, `host_geometry`, `geometry`,
  `energies`), so an
  edited package never reads a stale start.

`enable` turns both on (the command line does, unless ``--no-cache``); the library leaves them
off until it is called. Measured effect in docs/performance.md ("Time to a converged
landscape"). `clear` removes the folder's two caches.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import threading
import warnings

import numpy as np

__all__ = ["CacheWarning", "cache_dir", "enable", "disable", "enabled", "clear", "start_mesh",
           "MIN_COMPILE_TIME_S", "MIN_COMPILE_ENV", "min_compile_time"]

MIN_COMPILE_TIME_S = 0.2
"""Programs that compile faster than this (seconds) are not written to the XLA cache (JAX's
default is 1 s; the landscape's small jitted helpers take 0.2-1 s each). ``$JAXVESICLE_CACHE_MIN_COMPILE_S``
overrides it for every `enable` that is not given a value (the test suite sets 0: its processes
share the op-by-op programs of the unit tests too)."""

MIN_COMPILE_ENV = "JAXVESICLE_CACHE_MIN_COMPILE_S"

_STATE = {"dir": None}
_SOURCES = ("shapes.py", "remesh.py", "mesh.py", "host_geometry.py", "geometry.py", "energies.py")


class CacheWarning(UserWarning):
    """The cache folder could not be used: the run goes on without it (slower, same results)."""


def cache_dir() -> pathlib.Path:
    """The cache folder: ``$JAXVESICLE_CACHE_DIR``, ``$XDG_CACHE_HOME/jaxvesicle`` or
    ``~/.cache/jaxvesicle`` (not created here)."""
    env = os.environ.get("JAXVESICLE_CACHE_DIR")
    if env:
        return pathlib.Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = pathlib.Path(xdg).expanduser() if xdg else pathlib.Path.home() / ".cache"
    return base / "jaxvesicle"


def enabled() -> pathlib.Path | None:
    """The folder in use, or None when the cache is off."""
    return _STATE["dir"]


def min_compile_time() -> float:
    """The default ``min_compile_time_s`` of `enable` (seconds): ``$JAXVESICLE_CACHE_MIN_COMPILE_S``
    where set, else `MIN_COMPILE_TIME_S`. Raises ValueError for a value that is not a number >= 0."""
    env = os.environ.get(MIN_COMPILE_ENV)
    if env is None or env.strip() == "":
        return MIN_COMPILE_TIME_S
    try:
        value = float(env)
    except ValueError:
        value = float("nan")
    if not value >= 0:          # also NaN
        raise ValueError(f"${MIN_COMPILE_ENV} must be a number of seconds >= 0, got {env!r}")
    return value


def enable(path=None, *, compilation: bool = True, starts: bool = True,
           min_compile_time_s: float | None = None) -> pathlib.Path | None:
    """Turn on the persistent XLA compilation cache (``compilation``) and the start-mesh cache
    (``starts``) in ``path`` (default `cache_dir`); returns the folder, or None when it cannot be
    created or written (a `CacheWarning` says why, and the run goes on uncached).

    Call it before the first compilation that should be cached (the command line calls it
    before anything compiles): JAX reads its cache folder once per process, so a process that
    has compiled with another folder keeps it. ``min_compile_time_s`` (seconds): programs that
    compile faster are not written; None: `min_compile_time` (`MIN_COMPILE_TIME_S` unless
    ``$JAXVESICLE_CACHE_MIN_COMPILE_S`` says otherwise).
    """
    if min_compile_time_s is None:
        min_compile_time_s = min_compile_time()
    root = pathlib.Path(cache_dir() if path is None else path).expanduser()
    try:
        (root / "xla").mkdir(parents=True, exist_ok=True)
        (root / "starts").mkdir(parents=True, exist_ok=True)
        probe = root / "starts" / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        warnings.warn(f"the cache folder {root} cannot be used ({err.strerror or err}): running without the "
                      f"compilation cache (set JAXVESICLE_CACHE_DIR or pass --no-cache)", CacheWarning,
                      stacklevel=2)
        _STATE["dir"] = None
        return None
    if compilation:
        import jax

        jax.config.update("jax_compilation_cache_dir", str(root / "xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _STATE["dir"] = root if starts else None
    return root


def disable() -> None:
    """Stop reading and writing the start-mesh cache. The XLA cache folder stays set for this
    process (JAX initialises its cache once); a process started without `enable` uses none."""
    _STATE["dir"] = None


def clear(path=None) -> None:
    """Remove the ``xla/`` and ``starts/`` caches of ``path`` (default `cache_dir`)."""
    root = pathlib.Path(cache_dir() if path is None else path).expanduser()
    for sub in ("xla", "starts"):
        shutil.rmtree(root / sub, ignore_errors=True)


def _source_hash() -> str:
    here = pathlib.Path(__file__).parent
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    return h.hexdigest()[:16]


def start_mesh(kind: str, key: dict, build):
    """``build()`` -> ``(vertices (V, 3) float64, faces (F, 3) int32, center (3,) float64)``, read
    from the start cache when it holds this ``kind`` and ``key`` (a dict of the arguments:
    numbers and strings), else built and stored (atomically). Off (`enabled` None): builds."""
    root = _STATE["dir"]
    if root is None:
        return build()
    text = repr((kind, sorted(key.items()), _source_hash(), np.__version__))
    path = root / "starts" / f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:24]}.npz"
    try:
        with np.load(path) as z:
            return np.array(z["vertices"]), np.array(z["faces"]), np.array(z["center"])
    except (OSError, KeyError, ValueError):
        pass   # not there (or unreadable): build it
    v, f, c = build()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")  # threads build side by side
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, vertices=np.asarray(v), faces=np.asarray(f), center=np.asarray(c))
        os.replace(tmp, path)
    except OSError as err:
        warnings.warn(f"could not write the start cache {path} ({err.strerror or err})", CacheWarning,
                      stacklevel=2)
        tmp.unlink(missing_ok=True)
    return v, f, c
