"""Atomic file writes: write to a temporary name beside the target, then rename.

Standard library only, so that every host module (`mesh`, `io`, `plots`)
can use it without importing JAX or each other; `io.atomic_path` re-exports it.
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["atomic_path"]


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it over ``path`` when the block ends.

    The temporary name keeps the extension (``run.h5`` -> ``run.partial.h5``),
    so writers that pick the format from it (meshio, matplotlib) still do.
    ``os.replace`` is atomic on POSIX and Windows: a reader sees the old file
    or the new one, never half of one. When the block raises (a crash, an
    interrupt), the temporary file is removed and ``path`` is left as it was.
    """
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.partial{ext}"
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    os.replace(tmp, path)
