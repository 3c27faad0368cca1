"""Output folders of runs: safe names, refusal to overwrite, one writer at a time.

Host side, standard library only (like `jaxvesicle._atomic`). A job that writes a folder
(`landscape.run_landscape`, `scenes.run_scene`, ``jaxvesicle relax``) opens it with
`run_folder`, which

* refuses an ``out`` that is a file or lies under one (`RunFolderError`);
* refuses a fresh run into a folder that already holds a run (one of `RUN_MARKERS`),
  naming the folder and the two ways on: ``--resume`` (``resume=True``) to continue it,
  ``--overwrite`` (``overwrite=True``) to start over;
* takes the folder's lock (`LOCK_NAME`: the owner's pid, host, start time and command),
  so two runs never write one folder at once (`LockError` names the owner); a lock left
  by a process that died without releasing it (SIGKILL, out of memory, a power cut) is
  reported (`StaleLockWarning`, naming the dead pid) and taken over;
* on a fresh start removes every file an earlier run wrote there (`RUN_OUTPUTS`, with
  their ``.partial`` temporaries), so no file of an earlier run ever sits beside a new
  result (``window_08.vtu`` of a 9-window run beside a 2-window landscape, the 10th
  snapshot of a longer scene). Nothing else in the folder is touched.

A name that becomes part of a path (a scene's ``name``, the default ``runs/<name>``)
goes through `check_folder_name` / `default_out`: it can never leave the output root.
"""

from __future__ import annotations

import contextlib
import datetime
import glob
import json
import os
import re
import socket
import sys
import warnings

__all__ = ["RunFolderError", "LockError", "StaleLockWarning", "RUN_MARKERS", "RUN_OUTPUTS", "LOCK_NAME",
           "MAX_NAME_LENGTH", "check_folder_name", "safe_folder_name", "default_out", "check_out", "check_start",
           "run_files", "run_folder", "folder_lock"]

LOCK_NAME = ".jaxvesicle.lock"
"""The lock file of a folder being written (JSON: ``pid``, ``host``, ``started``, ``command``)."""

RUN_MARKERS = ("run.h5", "landscape.csv", "timeseries.csv", "summary.json")
"""Files whose presence means that a folder holds a run (of any job)."""

RUN_OUTPUTS = RUN_MARKERS + ("landscape.png", "landscape.json", "timeseries.json", "final.vtu", "vesicle.vtu",
                             "equilibrium.vtu", "final_particles.vtu", "vesicle_particles.vtu",
                             "equilibrium_particles.vtu", "window_*.vtu", "windows.pvd", "windows_particles.pvd",
                             "snapshots.pvd", "snapshots_particles.pvd", "snapshots/snap_*.vtu",
                             "snapshots/snap_*.png")
"""Every file (glob pattern, relative to the folder) a job writes; a fresh start removes them
and their ``.partial`` temporaries (`jaxvesicle._atomic.atomic_path`)."""

MAX_NAME_LENGTH = 100
"""The longest name accepted as a folder name (characters)."""

_FORBIDDEN = set('/\\:') | {chr(i) for i in range(32)} | {chr(127)}


class RunFolderError(ValueError):
    """An output folder or a name that would become one is refused; the message names it and the fix."""


class LockError(RunFolderError):
    """Another run holds the folder's lock (or one that cannot be checked: another host)."""


class StaleLockWarning(UserWarning):
    """The folder's lock was left by a process that is gone; it has been taken over."""


def check_folder_name(name, what: str = "name") -> str:
    """``name`` if it is a safe single folder name, else `RunFolderError`.

    Safe: a non-empty string of at most `MAX_NAME_LENGTH` characters without ``/``, ``\\``,
    ``:`` or control characters, not starting with ``.`` (which excludes ``.`` and ``..``)
    and without leading or trailing spaces. Such a name joined to a folder stays inside it,
    on POSIX and on Windows. ``what`` names it in the message (``"scene.toml: name"``).
    """
    bad = None
    if not isinstance(name, str) or not name.strip():
        bad = "it is empty"
    elif len(name) > MAX_NAME_LENGTH:
        bad = f"it is longer than {MAX_NAME_LENGTH} characters"
    elif any(c in _FORBIDDEN for c in name):
        c = next(c for c in name if c in _FORBIDDEN)
        bad = f"it holds {c!r}, " + ("a path separator" if c in "/\\:" else "a control character")
    elif name.startswith("."):
        bad = "it starts with '.'"
    elif name != name.strip():
        bad = "it starts or ends with a space"
    if bad is not None:
        raise RunFolderError(f"{what} = {name!r} cannot name an output folder ({bad}): a name becomes the "
                             f"folder runs/<name> and must not leave it. Fix: use a plain name such as "
                             f"{safe_folder_name(name)!r}, or give the folder with --out")
    return name


def safe_folder_name(name, default: str = "run") -> str:
    """``name`` reduced to a safe folder name (`check_folder_name`): its path parts other than ``.``
    and ``..`` joined by ``-`` (``"../../x"`` -> ``"x"``, ``"/a/b"`` -> ``"a-b"``), control characters
    as ``_``, leading dots and spaces dropped, the length cut to `MAX_NAME_LENGTH`; ``default`` if
    nothing is left."""
    parts = [p for p in re.split(r"[/\\:]+", str(name)) if p.strip() not in ("", ".", "..")]
    text = "-".join(p.strip() for p in parts)
    text = "".join("_" if c in _FORBIDDEN else c for c in text).strip().lstrip(".").strip()
    text = text[:MAX_NAME_LENGTH].strip()
    return text or default


def default_out(name, root: str = "runs") -> str:
    """``root/name``, the default output folder of a named run, after `check_folder_name`."""
    path = os.path.join(root, check_folder_name(name))
    if os.path.commonpath([os.path.abspath(root), os.path.abspath(path)]) != os.path.abspath(root):
        raise RunFolderError(f"name = {name!r} leaves the output root {root}. Fix: give the folder with --out")
    return path


def check_out(out) -> str:
    """``out`` as a string if it is a folder or can be made one, else `RunFolderError` naming why."""
    out = os.fspath(out)
    if out == "":
        raise RunFolderError("--out is empty. Fix: give an output folder")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunFolderError(f"--out {out} is a file, not a folder. Fix: give a folder (it is made if missing)")
    parent = os.path.dirname(os.path.abspath(out))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise RunFolderError(f"--out {out} lies under the file {parent}, so no folder can be made there. "
                             f"Fix: give another --out")
    return out


def check_start(resume: bool, overwrite: bool) -> None:
    """`RunFolderError` when both ``resume`` and ``overwrite`` are asked."""
    if resume and overwrite:
        raise RunFolderError("--resume continues the run in --out and --overwrite starts it over: give one of them")


def run_files(out) -> list:
    """The `RUN_MARKERS` present in ``out`` (empty: it holds no run)."""
    return [m for m in RUN_MARKERS if os.path.exists(os.path.join(os.fspath(out), m))]


def _partial(pattern: str) -> str:
    root, ext = os.path.splitext(pattern)
    return f"{root}.partial{ext}"


def _clear_outputs(out: str) -> None:
    """Remove the files of an earlier run (`RUN_OUTPUTS` and their temporaries) from ``out``."""
    for pattern in RUN_OUTPUTS:
        for p in (pattern, _partial(pattern)):
            for path in sorted(glob.glob(os.path.join(glob.escape(out), p))):
                if os.path.isfile(path) or os.path.islink(path):
                    os.remove(path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, another user's
        return True
    return True


def _read_lock(path: str) -> dict:
    try:
        with open(path) as fh:
            info = json.load(fh)
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def _owner(info: dict) -> str:
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}"
            f"{', ' + repr(info['command']) if info.get('command') else ''}")


class _Lock:
    """The lock of one folder: an ``fcntl.flock`` on `LOCK_NAME` (released by the kernel when the
    process dies, however it dies); without ``fcntl`` (Windows) an exclusively created file."""

    def __init__(self, out: str):
        self.path = os.path.join(out, LOCK_NAME)
        self.fd = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # no advisory locks: the file's existence is the lock
            fcntl = None
        host = socket.gethostname()
        for _ in range(10):  # retried only when the lock file was replaced between open and lock
            if fcntl is None:
                try:
                    fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                except FileExistsError:
                    raise LockError(f"{os.path.dirname(self.path)} is locked by {_owner(_read_lock(self.path))} "
                                    f"({self.path}). Fix: wait for that run, or give another --out; if it has "
                                    f"ended, delete {self.path}") from None
                old = {}
            else:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    os.close(fd)
                    raise LockError(f"another run is writing {os.path.dirname(self.path)}: {_owner(_read_lock(self.path))}"
                                    f" holds its lock {self.path}. Fix: wait for it to end, or give another "
                                    f"--out") from None
                try:
                    same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                except FileNotFoundError:
                    same = False
                if not same:  # the holder removed the file while we waited: lock the new one
                    os.close(fd)
                    continue
                old = _read_lock(self.path)
            if old:
                if old.get("host") != host:
                    os.close(fd)
                    raise LockError(f"{self.path} names a run on another host ({_owner(old)}), which cannot be "
                                    f"checked from here. Fix: if that run has ended, delete {self.path}; else "
                                    f"wait for it or give another --out")
                pid = old.get("pid")
                state = ("that process is gone" if isinstance(pid, int) and not _pid_alive(pid)
                         else "that process no longer holds it")
                warnings.warn(f"stale lock {self.path} of {_owner(old)}: {state} (killed or crashed); taking it "
                              f"over. Every file that run completed is whole (each is written atomically)",
                              StaleLockWarning, stacklevel=4)
            info = {"pid": os.getpid(), "host": host,
                    "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                    "command": " ".join(sys.argv)}
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, json.dumps(info).encode())
            self.fd = fd
            return
        raise LockError(f"{self.path} kept changing while it was being locked. Fix: give another --out")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.remove(self.path)  # before the unlock: a waiting run then locks a new file
        os.close(self.fd)
        self.fd = None


@contextlib.contextmanager
def run_folder(out, *, resume: bool = False, overwrite: bool = False, resumable: bool = True):
    """Open the output folder ``out`` of a run for writing; yields its path (a string).

    Checks ``out`` (`check_out`), makes it, takes its lock for the duration of the block
    and, unless ``resume``, refuses a folder that holds a run (`run_files`) unless
    ``overwrite``, and removes the files of any earlier run (`RUN_OUTPUTS`). ``resumable``:
    whether the job can resume (its refusal then offers ``--resume``).

    Raises:
      RunFolderError: ``out`` is a file or under one, holds a run (fresh start without
        ``overwrite``), or ``resume`` and ``overwrite`` are both given.
      LockError: another live run holds the lock, or the lock names another host.
    Warns:
      StaleLockWarning: the lock was left by a process that is gone (taken over).
    """
    check_start(resume, overwrite)
    out = check_out(out)
    os.makedirs(out, exist_ok=True)
    lock = _Lock(out)
    lock.acquire()
    try:
        if not resume:
            found = run_files(out)
            if found and not overwrite:
                ways = ("continue it with --resume, start it over with --overwrite" if resumable
                        else "replace it with --overwrite")
                raise RunFolderError(f"{out} already holds a run ({', '.join(found)}). Fix: {ways} (its files "
                                     f"are removed), or give another --out")
            _clear_outputs(out)
        yield out
    finally:
        lock.release()


@contextlib.contextmanager
def folder_lock(out):
    """Hold the lock of the folder ``out`` (`LOCK_NAME`, as `run_folder` takes it) for the block;
    yields its path. For a folder that is not itself a run's (``jaxvesicle sweep``'s, whose tasks
    lock their own subfolders): it checks ``out`` (`check_out`) and makes it, and removes nothing.

    Raises:
      RunFolderError: ``out`` is a file or lies under one.
      LockError: another live process holds the lock, or the lock names another host.
    Warns:
      StaleLockWarning: the lock was left by a process that is gone (taken over).
    """
    out = check_out(out)
    os.makedirs(out, exist_ok=True)
    lock = _Lock(out)
    lock.acquire()
    try:
        yield out
    finally:
        lock.release()
