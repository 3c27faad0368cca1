"""Figures (matplotlib, headless Agg backend)."""

from __future__ import annotations

import functools
import os

import numpy as np

from ._atomic import atomic_path

__all__ = ["plot_landscape", "plot_sweep", "plot_free_energy", "plot_mesh", "plot_timeseries"]


def _plt():
    import sys

    import matplotlib

    # headless (Agg) by default, but never switch away from a backend already in
    # use (pyplot imported) or chosen (MPLBACKEND, which notebook kernels set):
    # switching to Agg there stops a notebook's later figures from showing
    if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_landscape(rows: list, path, *, title: str = "") -> None:
    """Fig. 3 style: normalised total and bending energy against the reached chi.

    ``rows``: dicts with ``chi, E_total_norm, E_bending_norm, converged``.
    Converged windows are filled markers, the others open (flagged).
    """
    plt = _plt()
    rows = sorted(rows, key=lambda r: r["chi"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, key, lab in ((axes[0], "E_total_norm", r"$E_{total}/8\pi\kappa_b$"),
                         (axes[1], "E_bending_norm", r"$E_b/8\pi\kappa_b$")):
        chi = np.array([r["chi"] for r in rows])
        e = np.array([r[key] for r in rows])
        ok = np.array([bool(r["converged"]) for r in rows])
        ax.plot(chi, e, "-", color="0.6", lw=1)
        ax.plot(chi[ok], e[ok], "o", color="tab:blue", label="converged")
        ax.plot(chi[~ok], e[~ok], "o", mfc="none", color="tab:red", label="not converged")
        ax.set_xlabel(r"$\chi_{eff}$")
        ax.set_ylabel(lab)
        ax.set_xlim(0, 1)
    axes[1].axhline(1.0, ls=":", color="0.5")
    axes[1].axhline(2.0, ls=":", color="0.5")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        _save(fig, path)
    finally:
        plt.close(fig)


def plot_sweep(rows: list, path, *, title: str = "") -> None:
    """A sweep's landscapes on one figure: normalised total and bending energy against the
    reached chi, one line per task (`sweep.run_sweep`'s sweep.png).

    ``rows``: sweep.csv's rows (dicts with ``task, chi, E_total_norm, E_bending_norm,
    converged``), any order; converged windows are filled markers, the others open. No rows:
    the axes alone, titled "no finished task".
    """
    plt = _plt()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    colors = plt.get_cmap("tab10" if len(tasks) <= 10 else "viridis")
    for k, task in enumerate(tasks):
        mine = sorted((r for r in rows if r["task"] == task), key=lambda r: float(r["chi"]))
        chi = np.array([float(r["chi"]) for r in mine])
        ok = np.array([str(r["converged"]) == "True" for r in mine])
        color = colors(k if len(tasks) <= 10 else k / max(len(tasks) - 1, 1))
        for ax, key in ((axes[0], "E_total_norm"), (axes[1], "E_bending_norm")):
            e = np.array([float(r[key]) for r in mine])
            ax.plot(chi, e, "-", color=color, lw=1, label=task)
            ax.plot(chi[ok], e[ok], "o", color=color, ms=4)
            ax.plot(chi[~ok], e[~ok], "o", mfc="none", color=color, ms=4)
    for ax, lab in ((axes[0], r"$E_{total}/8\pi\kappa_b$"), (axes[1], r"$E_b/8\pi\kappa_b$")):
        ax.set_xlabel(r"$\chi_{eff}$")
        ax.set_ylabel(lab)
        ax.set_xlim(0, 1)
    if tasks:
        axes[0].legend(fontsize=7, title="open: not converged", title_fontsize=7)
    fig.suptitle(title if tasks else (title + ": no finished task" if title else "no finished task"))
    fig.tight_layout()
    try:
        _save(fig, path)
    finally:
        plt.close(fig)


def plot_free_energy(free_energy: list, landscape: list, path, *, norm: float, title: str = "") -> None:
    """The finite-temperature F(chi) beside the zero-temperature landscape E(chi).

    ``free_energy``: rows ``chi, F_norm, dF`` (free_energy.csv; dF in energy units, divided by
    ``norm`` = 8 pi kappa_b for the plot);
    ``landscape``: rows ``chi, E_total_norm, converged`` (landscape.csv). Left: the
    zero-temperature landscape; right: F / 8 pi kappa_b with one-sigma error bars and the
    zero-temperature E_total / 8 pi kappa_b shifted to F's minimum over the chi range they share.
    """
    plt = _plt()
    fe = sorted(free_energy, key=lambda r: r["chi"])
    ls = sorted(landscape, key=lambda r: r["chi"])
    chi = np.array([r["chi"] for r in fe])
    F = np.array([r["F_norm"] for r in fe])
    dF = np.array([r["dF"] for r in fe]) / norm
    c0 = np.array([r["chi"] for r in ls])
    e0 = np.array([r["E_total_norm"] for r in ls])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    ok = np.array([str(r.get("converged", "")).lower() in ("true", "1") for r in ls], bool)
    axes[0].plot(c0, e0, "-", color="0.6", lw=1)
    axes[0].plot(c0[ok], e0[ok], "o", color="tab:blue", label="kT = 0, converged")
    axes[0].plot(c0[~ok], e0[~ok], "o", mfc="none", color="tab:red", label="kT = 0, not converged")
    axes[0].set_ylabel(r"$E_{total}/8\pi\kappa_b$")
    axes[0].set_title("zero temperature", fontsize=9)
    axes[1].errorbar(chi, F, yerr=dF, fmt=".-", color="tab:orange", capsize=2, label="F (MBAR)")
    if c0.size and chi.size:
        inside = (c0 >= chi.min()) & (c0 <= chi.max())
        if inside.any():
            shift = np.interp(c0[inside], chi, F) - e0[inside]
            axes[1].plot(c0, e0 + np.mean(shift), "o--", color="tab:blue", mfc="none", label="E (kT = 0), shifted")
    axes[1].set_ylabel(r"$F/8\pi\kappa_b$")
    axes[1].set_title("finite temperature", fontsize=9)
    for ax in axes:
        ax.set_xlabel(r"$\chi$")
        ax.set_xlim(0, 1)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        _save(fig, path)
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------
# meshes and time series (object-oriented Figures: no pyplot state, no backend
# switch, so they work headless and display inline in notebooks alike)


def _new_figure(**kw):
    from matplotlib.figure import Figure

    return Figure(**kw)


def _save(fig, path) -> None:
    """Write ``fig`` to ``path`` atomically (`io.atomic_path`)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)


def _check_mesh_arrays(vertices, faces):
    x = np.asarray(vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"vertices must be a (V, 3) array with V >= 3, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"vertices hold {int((~np.isfinite(x)).sum())} non-finite values (NaN/inf): "
                         "plot the last good state of the run")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"faces must be a (F, 3) integer array, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= x.shape[0]:
        raise ValueError(f"faces index vertices {int(f.min())}..{int(f.max())}, but there are only "
                         f"{x.shape[0]} vertices")
    return x, f.astype(np.int64)


def _check_particles(centers, radii):
    if centers is None:
        if radii is not None:
            raise ValueError("radii given without centers: pass centers=(P, 3) as well")
        return np.zeros((0, 3)), np.zeros(0)
    c = np.asarray(centers, dtype=np.float64)
    if c.ndim == 1 and c.shape == (3,):
        c = c[None]
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"centers must be a (P, 3) array (or one (3,) centre), got shape {c.shape}")
    if radii is None:
        raise ValueError(f"centers given without radii: pass radii=(P,) (or one radius) for the "
                         f"{c.shape[0]} particle(s)")
    r = np.asarray(radii, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(c.shape[0], float(r))
    if r.shape != (c.shape[0],):
        raise ValueError(f"radii must have shape ({c.shape[0]},) to match centers {c.shape}, "
                         f"got shape {r.shape}")
    if not (np.isfinite(c).all() and np.isfinite(r).all()) or (r <= 0).any():
        raise ValueError(f"particle centres must be finite and radii positive, got radii {r.tolist()}")
    return c, r


@functools.lru_cache(maxsize=1)
def _mean_curvature_fn():
    """Jitted ``(x, faces) -> H (V,)``: compiled once per mesh size (op-by-op
    evaluation of the whole geometry costs seconds per picture)."""
    import jax

    from .geometry import compute_geometry

    return jax.jit(lambda x, f: compute_geometry(x, f).H)


def _vertex_values(color, x, f):
    """Per-vertex values ``(V,)`` and the colorbar label, or (None, None)."""
    if color is None:
        return None, None
    if isinstance(color, str):
        if color != "H":
            raise ValueError(f"color must be 'H' (mean curvature), a (V,) array or None, got {color!r}")
        import jax.numpy as jnp

        h = np.asarray(_mean_curvature_fn()(jnp.asarray(x), jnp.asarray(f, jnp.int32)))
        return h, r"mean curvature $H$ ($1/R_v$)"
    vals = np.asarray(color, dtype=np.float64)
    if vals.shape != (x.shape[0],):
        raise ValueError(f"color array must have one value per vertex, shape ({x.shape[0]},), "
                         f"got shape {vals.shape}")
    if not np.isfinite(vals).all():
        raise ValueError(f"color array holds {int((~np.isfinite(vals)).sum())} non-finite values")
    return vals, None


def _norm_and_cmap(vals, cmap, clim=None):
    """Diverging map with white at 0 when the range changes sign (each side
    stretched to its own extreme, so a shallow negative dimple still shows),
    sequential otherwise. The range is ``clim`` or the values' min and max."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize, TwoSlopeNorm

    lo, hi = (float(vals.min()), float(vals.max())) if clim is None else map(float, clim)
    if lo < 0.0 < hi:
        return TwoSlopeNorm(0.0, lo, hi), colormaps[cmap or "coolwarm"]
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):  # constant field: widen a little
        pad = 0.05 * max(abs(hi), 1e-12)
        lo, hi = lo - pad, hi + pad
    return Normalize(lo, hi), colormaps[cmap or "viridis"]


def _shade(rgba, normals, view, strength):
    """Lambert shading towards the viewer: rgb * (1 - strength + strength |n . l|)."""
    elev, azim = np.deg2rad(view[0]), np.deg2rad(view[1])
    light = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    k = 1.0 - strength + strength * np.abs(normals @ light)
    out = rgba.copy()
    out[:, :3] *= k[:, None]
    return out


def plot_mesh(vertices, faces, *, color="H", centers=None, radii=None, ax=None, view=(20.0, -60.0),
              path=None, title=None, cmap=None, label=None, clim=None, colorbar=True, shade=True):
    """Render a triangulated membrane (and spherical particles) in 3D.

    Args:
      vertices: ``(V, 3)`` positions (units of R_v); faces: ``(F, 3)`` int.
      color: ``"H"`` (the signed mean curvature of `geometry.compute_geometry`,
        1/R_v, +1 on the unit sphere), a ``(V,)`` array of vertex values, or
        None (uniform grey, no colorbar). A face takes the mean of its three
        vertices' values; values that change sign get a diverging map centred
        on 0 (``coolwarm``), others ``viridis``, unless ``cmap`` is given.
      centers: ``(P, 3)`` (or one ``(3,)``) particle centres; radii: ``(P,)``
        or a scalar. Particles are drawn as grey spheres.
      ax: a 3D axes (``projection="3d"``) to draw into; by default a new figure.
      view: ``(elev, azim)`` in degrees.
      path: if given, the figure is also written there (PNG, atomic).
      title: axes title; label: colorbar label (default for ``"H"``).
      clim: ``(low, high)`` colour limits (values beyond are clipped), to give
        several pictures one scale; default: the values' range.
      colorbar: draw the colorbar (with ``color`` not None): True (beside
        ``ax``), False, or a list of axes to take its room from (one shared
        colorbar for a row of pictures drawn with the same ``clim``).
      shade: darken faces turned away from the viewer by up to 25% (membrane)
        and 50% (particles); the colours then match the bar to that factor.

    Returns:
      the matplotlib ``Figure`` (``fig.axes``: the 3D axes, then the colorbar).
      Membrane and particle triangles share one ``Poly3DCollection`` so they
      are depth-sorted together.

    Raises:
      ValueError: wrong shapes (vertices not (V, 3), face indices out of
        range, a color array not (V,), centers/radii that do not match), an
        unknown ``color`` string, ``clim`` not an increasing pair, or an ``ax``
        that is not 3D.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .mesh import icosphere

    x, f = _check_mesh_arrays(vertices, faces)
    c, r = _check_particles(centers, radii)
    vals, default_label = _vertex_values(color, x, f)
    if len(view) != 2:
        raise ValueError(f"view must be (elev, azim) in degrees, got {view!r}")
    if clim is not None and (np.shape(clim) != (2,) or not np.all(np.isfinite(clim))
                             or not float(clim[0]) < float(clim[1])):
        raise ValueError(f"clim must be (low, high) with low < high, got {clim!r}")
    if ax is None:
        fig = _new_figure(figsize=(5.6, 4.6))
        ax = fig.add_subplot(projection="3d")
    else:
        if getattr(ax, "name", None) != "3d":
            raise ValueError("ax must be a 3D axes: create it with fig.add_subplot(projection='3d')")
        fig = ax.figure

    tri = x[f]                                           # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    mappable = None
    if vals is None:
        rgba = np.tile(np.array([0.75, 0.78, 0.85, 1.0]), (f.shape[0], 1))
    else:
        from matplotlib.cm import ScalarMappable

        norm, cm = _norm_and_cmap(vals, cmap, clim)
        rgba = cm(np.clip(norm(vals[f].mean(axis=1)), 0.0, 1.0))
        mappable = ScalarMappable(norm=norm, cmap=cm)
        mappable.set_array(vals)
    if shade:
        rgba = _shade(rgba, n, view, 0.25)
    polys, colours = [tri], [rgba]
    if c.shape[0]:
        s = icosphere(2)
        sv, sf = np.asarray(s.vertices), np.asarray(s.faces)
        s_tri = sv[sf]
        s_n = np.cross(s_tri[:, 1] - s_tri[:, 0], s_tri[:, 2] - s_tri[:, 0])
        s_n /= np.linalg.norm(s_n, axis=1, keepdims=True)
        s_rgba = np.tile(np.array([0.45, 0.45, 0.48, 1.0]), (sf.shape[0], 1))
        if shade:
            s_rgba = _shade(s_rgba, s_n, view, 0.5)
        for ci, ri in zip(c, r):
            polys.append(ci + ri * s_tri)
            colours.append(s_rgba)
    polys = np.concatenate(polys)
    colours = np.concatenate(colours)
    coll = Poly3DCollection(polys, facecolors=colours, edgecolors=colours, linewidths=0.2)
    ax.add_collection3d(coll)

    lo = np.minimum(x.min(0), (c - r[:, None]).min(0) if c.shape[0] else np.inf)
    hi = np.maximum(x.max(0), (c + r[:, None]).max(0) if c.shape[0] else -np.inf)
    mid, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(elev=float(view[0]), azim=float(view[1]))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    for axis in ("x", "y", "z"):
        ax.locator_params(axis=axis, nbins=4)
    if title:
        ax.set_title(title)
    if mappable is not None and colorbar is not False:
        room = ax if colorbar is True else list(colorbar)
        fig.colorbar(mappable, ax=room, shrink=0.6, pad=0.12 if colorbar is True else 0.04,
                     label=label or default_label or "")
    if path is not None:
        _save(fig, path)
    return fig


def _history_columns(history):
    """Columns (dict of 1-D arrays) from history rows or a dict of columns."""
    if isinstance(history, dict):
        cols = {k: np.asarray(v) for k, v in history.items()}
        lengths = {k: len(v) for k, v in cols.items() if k == "time" or k == "distance"
                   or k.startswith("chi_")}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"columns must have equal lengths, got {lengths}")
        return cols
    rows = list(history)
    if not rows:
        raise ValueError("history is empty: pass the rows of driver.relax (RelaxResult.history)")
    if not all(isinstance(r, dict) for r in rows):
        raise ValueError("history must be a list of dict rows (RelaxResult.history) or a dict of columns")
    keys = [k for k in rows[0] if k == "time" or k == "distance" or k.startswith("chi_")]
    cols = {}
    for k in keys:
        missing = [i for i, r in enumerate(rows) if k not in r]
        if missing:
            raise ValueError(f"history row {missing[0]} has no {k!r} (every row needs the keys of row 0)")
        cols[k] = np.array([r[k] for r in rows], dtype=np.float64)
    return cols


def plot_timeseries(history, *, path=None, contact=None, title=None):
    """Fig. 8 style: chi of each particle against time, and the distance.

    Args:
      history: the rows of `driver.relax` (``RelaxResult.history``: dicts with
        ``time``, ``chi_0``, ``chi_1``, ..., and ``distance`` for two
        particles) or a dict of equal-length columns with those keys.
      path: if given, the figure is also written there (PNG, atomic).
      contact: with a distance panel, a dashed line at this distance (the
        contact distance 2 R_p).
      title: figure title.

    Returns:
      the matplotlib ``Figure``: one axes (chi against time, black markers,
      one marker shape per particle) or two, sharing time, when ``distance``
      is present (the second: the inter-particle distance, red line).

    Raises:
      ValueError: empty history, no ``time`` or no ``chi_<i>`` key, or
        columns of unequal length.
    """
    cols = _history_columns(history)
    if "time" not in cols:
        raise ValueError(f"history has no 'time' column (keys: {sorted(cols)})")
    chis = sorted((k for k in cols if k.startswith("chi_") and k[4:].isdigit()), key=lambda k: int(k[4:]))
    if not chis:
        raise ValueError(f"history has no chi_<i> column (keys: {sorted(cols)}): it needs a scene "
                         "with particles")
    t = np.asarray(cols["time"], dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"'time' must be a non-empty 1-D column, got shape {t.shape}")
    has_d = "distance" in cols
    fig = _new_figure(figsize=(6.0, 5.2 if has_d else 3.4))
    axes = fig.subplots(2 if has_d else 1, 1, sharex=True, squeeze=False)[:, 0]
    markers = "os^vD<>ph"
    every = max(1, t.size // 150)  # long runs: at most ~150 markers per particle
    for i, k in enumerate(chis):
        axes[0].plot(t, np.asarray(cols[k], dtype=np.float64), markers[i % len(markers)], color="k",
                     mfc="k" if i == 0 else "none", ms=3.5, markevery=every, label=f"particle {i + 1}")
    axes[0].set_ylabel(r"$\chi_{eff}$")
    axes[0].set_ylim(0.0, 1.0)
    axes[0].legend(fontsize=8, loc="best")
    if has_d:
        axes[1].plot(t, np.asarray(cols["distance"], dtype=np.float64), "-", color="tab:red")
        if contact is not None:
            axes[1].axhline(float(contact), ls="--", color="0.4", label="contact")
            axes[1].legend(fontsize=8, loc="best")
        axes[1].set_ylabel(r"distance $d_p$ ($R_v$)")
    axes[-1].set_xlabel(r"time $t$")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig
