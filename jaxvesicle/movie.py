"""Movies of a scene's snapshots (the paper's Movies S1 and S2): GIF or MP4, rendered headless.

Host side. Each frame is `plots.plot_mesh` of one snapshot (the membrane coloured by its mean
curvature H, the particles as grey spheres) on one colour scale and one box for the whole movie,
so the colours and the camera do not jump between frames; matplotlib's animation writers encode
them: ``PillowWriter`` for ``.gif`` (Pillow comes with matplotlib: no new dependency) and
``FFMpegWriter`` for ``.mp4`` (it needs the ``ffmpeg`` program on the PATH; without it an MP4 is
refused, naming the fix).

``jaxvesicle run SCENE --movie gif`` writes ``OUT/snapshots.gif`` from the trajectory frames of
``OUT/run.h5`` (`frames_from_run`), the same frames as ``snapshots/snap_NNNN.vtu``.
"""

from __future__ import annotations

import os

import numpy as np

from ._atomic import atomic_path

__all__ = ["MOVIE_FORMATS", "check_movie_path", "frames_from_run", "write_movie"]

MOVIE_FORMATS = ("gif", "mp4")
"""The movie formats `write_movie` writes (by the file's extension)."""


def check_movie_path(path) -> str:
    """The movie format (``"gif"``/``"mp4"``) of ``path``, checked before anything is rendered.

    Raises:
      ValueError: another extension, or ``.mp4`` without the ``ffmpeg`` program on the PATH.
    """
    import shutil

    import matplotlib

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in MOVIE_FORMATS:
        raise ValueError(f"{path}: a movie is .gif or .mp4, got {ext or 'no extension'!r}")
    if ext == "mp4" and shutil.which(matplotlib.rcParams["animation.ffmpeg_path"]) is None:
        raise ValueError(f"{path}: an MP4 needs the ffmpeg program, which is not on the PATH. Fix: install ffmpeg "
                         f"(e.g. apt-get install ffmpeg, conda install ffmpeg), or write a GIF (--movie gif)")
    return ext


def frames_from_run(path) -> dict:
    """The trajectory frames of a scene's ``run.h5`` (`io.read_run`): ``x`` ``(N, V, 3)``, ``faces``
    ``(N, F, 3)``, ``centers`` ``(N, P, 3)`` (NaN rows: particles not placed yet), ``time`` ``(N,)``,
    ``stage`` ``(N,)``, and ``radii`` ``(P,)`` and ``name`` from the stored scene."""
    from . import io

    meta, arrays, _, _ = io.read_run(path)
    if meta.get("job") != "scene" or "traj_x" not in arrays:
        raise ValueError(f"{path}: not the run file of a scene with trajectory frames (job {meta.get('job')!r})")
    scene = meta["scene"]
    return {"x": np.asarray(arrays["traj_x"], np.float64), "faces": np.asarray(arrays["traj_faces"]),
            "centers": np.asarray(arrays["traj_centers"], np.float64).reshape(len(arrays["traj_x"]), -1, 3),
            "time": np.asarray(arrays["traj_time"], np.float64), "stage": np.asarray(arrays["traj_stage"]),
            "radii": np.asarray([p["radius"] for p in scene["particles"]], np.float64), "name": scene["name"]}


def _mean_curvatures(frames) -> list:
    import jax
    import jax.numpy as jnp

    from .geometry import compute_geometry

    fn = jax.jit(lambda x, f: compute_geometry(x, f).H)
    return [np.asarray(fn(jnp.asarray(x), jnp.asarray(f, jnp.int32))) for x, f in zip(frames["x"], frames["faces"])]


def write_movie(frames: dict, path, *, fps: float = 4.0, dpi: int = 80, view=(20.0, -60.0),
                title: str | None = None) -> int:
    """Write the frames as a movie (``path`` ending in ``.gif`` or ``.mp4``, atomically); returns
    the number of frames.

    Args:
      frames: `frames_from_run`'s dict (``x``, ``faces``, ``centers``, ``time``, ``stage``, ``radii``).
      fps: frames per second. dpi: resolution of the 5.6 x 4.6 inch figure.
      view: ``(elev, azim)`` in degrees. title: prefix of each frame's title (default: the scene's name).

    The colour scale of H is the 1st to 99th percentile of all frames' values; the box holds
    every frame's membrane and particles.

    Raises:
      ValueError: no frames, or `check_movie_path`'s.
    """
    from matplotlib import animation

    from .plots import plot_mesh

    path = os.fspath(path)
    ext = check_movie_path(path)
    n = len(frames["time"])
    if n == 0:
        raise ValueError(f"{path}: no frames to write")
    H = _mean_curvatures(frames)
    lo, hi = np.percentile(np.concatenate(H), [1.0, 99.0])
    if not lo < hi:
        lo, hi = lo - 0.5, hi + 0.5   # a sphere: one value
    radii = np.asarray(frames["radii"], np.float64)
    boxes = []
    for x, c in zip(frames["x"], frames["centers"]):
        ok = np.all(np.isfinite(c), axis=1)
        pts = [x] + [c[ok] - radii[ok, None], c[ok] + radii[ok, None]]
        boxes.append(np.concatenate(pts))
    allp = np.concatenate(boxes)
    mid, half = 0.5 * (allp.min(0) + allp.max(0)), 0.5 * float((allp.max(0) - allp.min(0)).max())
    name = title if title is not None else frames.get("name", "")

    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.6))
    writer = (animation.PillowWriter(fps=fps) if ext == "gif" else animation.FFMpegWriter(fps=fps))
    with atomic_path(path) as tmp:  # the temporary name keeps the extension
        with writer.saving(fig, tmp, dpi):
            for j in range(n):
                fig.clear()
                ax = fig.add_subplot(projection="3d")
                c = np.asarray(frames["centers"][j])
                ok = np.all(np.isfinite(c), axis=1) if c.size else np.zeros(0, bool)
                plot_mesh(frames["x"][j], frames["faces"][j], color=H[j], centers=c[ok], radii=radii[ok], ax=ax,
                          view=view, clim=(lo, hi), label="H",
                          title=f"{name}: t = {float(frames['time'][j]):.4g}, stage {int(frames['stage'][j])}")
                ax.set_xlim(mid[0] - half, mid[0] + half)
                ax.set_ylim(mid[1] - half, mid[1] + half)
                ax.set_zlim(mid[2] - half, mid[2] + half)
                writer.grab_frame()
    return n
