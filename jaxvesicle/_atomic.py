"""Atomic file writes: write to a temporary name beside the target, then rename.

Standard library only, so that every host module (`mesh`, `io`, `plots`)
can use it without importing JAX or each other; `io.atomic_path` and
`io.WriteError` re-export it.
"""

from __future__ import annotations

import contextlib
import errno as _errno
import os
import re

__all__ = ["atomic_path", "WriteError"]


class WriteError(OSError):
    """A file could not be written (full disk, read-only file system, no permission, I/O error).

    ``filename`` is the file that was being written; it is unchanged (`atomic_path`): the
    earlier version, the last good checkpoint of a run, is still there whole. ``errno``
    is the operating system's error number where it is known.
    """

    def __init__(self, path, err: BaseException):
        code = getattr(err, "errno", None)
        first = str(err).splitlines()[0] if str(err) else ""
        if code is None:  # h5py reports the OS error inside its message: "errno = 28"
            m = re.search(r"errno = (\d+)", first)
            code = int(m.group(1)) if m else None
        if code:  # the operating system's words (h5py's message around them is long and internal)
            reason = os.strerror(code)
        else:
            reason = first or type(err).__name__
        super().__init__(code, reason, os.fspath(path))
        self.reason = reason
        self.kept = os.path.exists(self.filename)

    def __str__(self):
        name = _errno.errorcode.get(self.errno, "") if self.errno else ""
        kept = (f"the earlier {os.path.basename(self.filename)} is unchanged" if self.kept
                else "nothing was written there")
        return f"cannot write {self.filename}: {self.reason}{' [' + name + ']' if name else ''}; {kept}"


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it over ``path`` when the block ends.

    The temporary name keeps the extension (``run.h5`` -> ``run.partial.h5``),
    so writers that pick the format from it (meshio, matplotlib) still do.
    The temporary file is flushed to the disk (``fsync``) before the rename, and
    ``os.replace`` is atomic on POSIX and Windows: a reader sees the old file
    or the new one, never half of one, even after a power cut. When the block raises (a crash, an
    interrupt), the temporary file is removed and ``path`` is left as it was; an
    ``OSError`` (a full disk, a read-only file system) is raised as `WriteError`,
    which names ``path``.
    """
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.partial{ext}"
    try:
        yield tmp
        if os.path.isfile(tmp):
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise WriteError(path, err) from err
        raise
