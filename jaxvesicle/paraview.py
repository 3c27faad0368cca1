"""ParaView-ready output: VTU meshes with their point data, particle files and ``.pvd`` collections.

Host side: every VTU the command line writes goes through `save_membrane` (the membrane with
the point data below) and, where the run has particles, `save_particles` (each particle a
sphere mesh of its radius); `write_pvd` lists a series of them with their times, so ParaView
opens a trajectory (a scene's snapshots) or the windows of a landscape as one time series.

Point data of a membrane file (``V`` vertices; units: the model's reduced units, lengths in
R_v = 1, energies in the units of the moduli):

* ``H`` ``(V,)`` signed mean curvature (1/length; +1/R on a sphere of radius R,
  `geometry.Geometry.H`);
* ``G`` ``(V,)`` Gaussian curvature, the angle defect over the vertex area (1/length^2;
  1/R^2 on a sphere);
* ``vertex_area`` ``(V,)`` the mixed (Meyer) vertex area A_i (length^2; they sum to the
  membrane's area);
* ``normal`` ``(V, 3)`` the angle-weighted outward unit normal n_i;
* ``normal_force_density`` ``(V,)`` ``|f_i . n_i| / A_i`` (energy/length^3) with ``f_i`` the
  membrane force of the run's own model (`dynamics.compute_forces`: its terms, moduli,
  adhesion rule, force mode and, with a bias, the bias at the target chi*): the quantity whose
  maximum the convergence tests bound (``max_normal_force_density``);
* per particle ``p`` of the run (file order, 0-based): ``d_p`` ``(V,)`` the distance
  ``|x_i - c_p| - R_p`` of each vertex to the particle's surface (length; negative inside it)
  and ``contact_p`` ``(V,)`` uint8, 1 where ``d_p < 2 rho_p`` (the Morse well's reach: the
  membrane in contact). A particle that is not yet in a scene at that time has ``d_p`` NaN and
  ``contact_p`` 0, so every file of a series carries the same arrays.

A particle file holds one sphere mesh (`mesh.icosphere` of level `PARTICLE_LEVEL`) per
particle placed, with point data ``radius`` (length), ``particle`` (its 0-based index) and
``center`` ``(3,)`` (length), so ParaView shows the particles without a glyph filter (colour
by ``particle`` to tell them apart). A `.pvd` collection lists files with a ``timestep``
each; its paths are relative to the ``.pvd``'s folder, as ParaView reads them.
"""

from __future__ import annotations

import functools
import os
from xml.sax.saxutils import quoteattr

import numpy as np

from ._atomic import atomic_path

__all__ = ["membrane_point_data", "normal_force_density", "save_membrane", "save_particles", "save_windows",
           "write_pvd", "read_pvd", "PARTICLE_LEVEL", "POINT_DATA"]

PARTICLE_LEVEL = 2
"""Icosphere level of each particle's sphere in a particle file (162 vertices, 320 triangles)."""

POINT_DATA = ("H", "G", "vertex_area", "normal", "normal_force_density")
"""The point arrays of every membrane file, before the per-particle ``d_p`` and ``contact_p``."""


def _fields(x, centers, faces, params, terms):
    """The point arrays of the module docstring but the distances, from one geometry (jitted)."""
    import jax.numpy as jnp

    from .dynamics import compute_forces
    from .geometry import compute_geometry

    g = compute_geometry(x, faces)
    fx, _ = compute_forces(x, centers, faces, params, terms, g)
    return {"H": g.H, "G": g.G, "vertex_area": g.vertex_area, "normal": g.vertex_normal,
            "normal_force_density": jnp.abs(jnp.sum(fx * g.vertex_normal, axis=-1)) / g.vertex_area}


@functools.lru_cache(maxsize=None)
def _fields_fn():
    import jax

    return jax.jit(_fields, static_argnums=(4,))


def _model_fields(x, faces, params, terms, centers) -> dict:
    import jax.numpy as jnp

    dtype = np.asarray(params.kappa_b).dtype
    c = np.zeros((0, 3)) if centers is None else np.asarray(centers, np.float64).reshape(-1, 3)
    if c.shape[0] != terms.n_particles:
        raise ValueError(f"the model has {terms.n_particles} particles, {c.shape[0]} centres were given")
    out = _fields_fn()(jnp.asarray(np.asarray(x), dtype), jnp.asarray(c, dtype),
                       jnp.asarray(np.asarray(faces), jnp.int32), params, terms)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def normal_force_density(x, faces, params, terms, centers=None) -> np.ndarray:
    """``|f_i . n_i| / A_i`` ``(V,)`` (energy/length^3) of the model ``(params, terms)``.

    Args:
      x: ``(V, 3)`` vertex positions; faces: ``(F, 3)`` int.
      params: a `dynamics.Params` of one system (no window axis); terms: its `dynamics.Terms`.
      centers: ``(P, 3)`` the centres of the model's ``terms.n_particles`` particles (None: none).

    The force is `dynamics.compute_forces` (its membrane part), the normal and the area those
    of `geometry.compute_geometry`, all in the dtype of ``params``.
    """
    return _model_fields(x, faces, params, terms, centers)["normal_force_density"]


def membrane_point_data(x, faces, *, centers=None, radii=None, rho=None, model=None, active=None) -> dict:
    """The point arrays of a membrane file (module docstring), float64.

    Args:
      x: ``(V, 3)`` positions; faces: ``(F, 3)``.
      centers: ``(P, 3)`` every particle's centre (a NaN row: not placed yet); radii, rho: ``(P,)``.
      model: ``(params, terms)`` of the run (`normal_force_density`); its particles are the rows
        ``active`` of ``centers`` (None: all of them).

    Returns:
      ``{"H", "G", "vertex_area", "normal", "normal_force_density", "d_0", "contact_0", ...}``.
    """
    if model is None:
        raise ValueError("membrane_point_data needs model=(params, terms): the normal force density is the "
                         "run's own")
    params, terms = model
    x = np.asarray(x, np.float64)
    c = np.zeros((0, 3)) if centers is None else np.asarray(centers, np.float64).reshape(-1, 3)
    r = np.zeros(0) if radii is None else np.asarray(radii, np.float64).reshape(-1)
    rh = np.zeros(0) if rho is None else np.asarray(rho, np.float64).reshape(-1)
    if not (len(c) == len(r) == len(rh)):
        raise ValueError(f"centers, radii and rho must have one entry per particle, got {len(c)}, {len(r)}, "
                         f"{len(rh)}")
    idx = list(range(len(c))) if active is None else list(active)
    out = _model_fields(x, faces, params, terms, c[idx])   # in the model's dtype, returned as float64
    for p in range(len(c)):
        d = np.linalg.norm(x - c[p], axis=1) - r[p]  # NaN for a particle not placed
        out[f"d_{p}"] = d
        out[f"contact_{p}"] = (d < 2.0 * rh[p]).astype(np.uint8)
    return out


def _field_data_xml(field_data: dict) -> str:
    """A VTK ``<FieldData>`` element of scalars (meshio's VTU writer leaves field data out)."""
    arrays = []
    for k, v in field_data.items():
        v = float(v)
        arrays.append(f'<DataArray type="Float64" Name={quoteattr(str(k))} NumberOfTuples="1" '
                      f'format="ascii">{v!r}</DataArray>')
    return "<FieldData>" + "".join(arrays) + "</FieldData>"


def _write_vtu(path, points, faces, point_data, field_data) -> None:
    import meshio

    m = meshio.Mesh(np.asarray(points, np.float64), [("triangle", np.asarray(faces, np.int32))],
                    point_data=point_data)
    with atomic_path(os.fspath(path)) as tmp:
        meshio.write(tmp, m, file_format="vtu")
        if field_data:
            with open(tmp) as fh:
                text = fh.read()
            head, sep, tail = text.partition("<UnstructuredGrid>")
            if not sep:
                raise RuntimeError(f"{path}: meshio wrote no <UnstructuredGrid> element; cannot add field data")
            with open(tmp, "w") as fh:
                fh.write(head + sep + _field_data_xml(field_data) + tail)


def save_membrane(path, x, faces, *, model, centers=None, radii=None, rho=None, active=None,
                  field_data: dict | None = None) -> None:
    """Write the membrane ``(x, faces)`` as VTU with `membrane_point_data` (atomically).

    ``field_data``: name -> number, stored as the file's VTK field data (one Float64 tuple each:
    e.g. ``time``, ``chi_target``; ParaView's spreadsheet view shows them).
    The other arguments are `membrane_point_data`'s.
    """
    pd = membrane_point_data(x, faces, centers=centers, radii=radii, rho=rho, model=model, active=active)
    _write_vtu(path, x, faces, pd, field_data)


@functools.lru_cache(maxsize=None)
def _unit_sphere():
    from .mesh import icosphere

    m = icosphere(PARTICLE_LEVEL, 1.0)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)


def save_particles(path, centers, radii, *, field_data: dict | None = None) -> bool:
    """Write every placed particle as a sphere mesh (VTU, atomically); False (nothing written)
    when no particle is placed.

    Args:
      centers: ``(P, 3)`` (a row with NaN: not placed, left out); radii: ``(P,)`` (length).

    Point data: ``radius`` (length), ``particle`` (int32: the particle's index in ``centers``),
    ``center`` ``(3,)`` (length).
    """
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    r = np.asarray(radii, np.float64).reshape(-1)
    if len(r) != len(c):
        raise ValueError(f"centers and radii must have one entry per particle, got {len(c)} and {len(r)}")
    placed = [p for p in range(len(c)) if np.all(np.isfinite(c[p]))]
    if not placed:
        return False
    v, f = _unit_sphere()
    nv = len(v)
    pts = np.concatenate([c[p] + r[p] * v for p in placed])
    faces = np.concatenate([f + k * nv for k in range(len(placed))])
    pd = {"radius": np.repeat(r[placed], nv), "particle": np.repeat(np.asarray(placed, np.int32), nv),
          "center": np.repeat(c[placed], nv, axis=0)}
    _write_vtu(path, pts, faces, pd, field_data)
    return True


def write_pvd(path, entries) -> None:
    """Write a ParaView collection (``.pvd``, atomically) of ``entries``: ``(time, file)`` pairs,
    ``file`` relative to the folder of ``path``, in their order.

    ParaView shows one dataset per time, so of entries with the same time only the last is listed
    (a scene's stage ends and the next one starts at the same time: the later snapshot, with the
    particles of the new stage, is the one listed; both files are written)."""
    last = {}
    for k, (t, f) in enumerate(entries):
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"a .pvd timestep must be finite, got {t!r} for {f}")
        last[t] = k
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for k, (t, f) in enumerate(entries):
        t = float(t)
        if last[t] != k:
            continue
        rel = os.fspath(f).replace(os.sep, "/")
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(rel)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    with atomic_path(os.fspath(path)) as tmp, open(tmp, "w") as fh:
        fh.write("\n".join(lines))


def read_pvd(path) -> list:
    """The ``(time, file)`` entries of a ``.pvd`` (`write_pvd`), ``file`` as written (relative)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(os.fspath(path)).getroot()
    return [(float(d.get("timestep")), d.get("file")) for d in root.iter("DataSet")]


def save_windows(out, rows: list, params, terms, *, slots) -> None:
    """The landscape's windows: ``window_NN.vtu`` (`save_membrane`, each with its own window's
    model: its chi* in the bias), ``window_NN_particles.vtu`` (`save_particles`) and the
    collections ``windows.pvd`` and ``windows_particles.pvd``, whose time is the window index NN
    (the files' order; ``chi_target`` and ``chi`` are each file's field data and in landscape.csv).

    Args:
      out: the job's folder. rows: the windows' results in target order (`umbrella.run_windows`:
        ``x``, ``faces``, ``centers``, ``chi_target``, ``chi``).
      params: `dynamics.Params` with a leading window axis, in batch order; terms: `dynamics.Terms`.
      slots: ``(len(rows),)`` the batch slot of each row (`landscape.device_slots`).
    """
    import jax

    meshes, particles = [], []
    for i, r in enumerate(rows):
        p = jax.tree_util.tree_map(lambda a, s=int(slots[i]): a[s], params)
        c = np.asarray(r["centers"], np.float64).reshape(-1, 3)
        radii, rho = np.asarray(p.radius, np.float64), np.asarray(p.rho, np.float64)
        fd = {"window": i, "chi_target": float(r["chi_target"]), "chi": float(r["chi"])}
        name = f"window_{i:02d}"
        save_membrane(os.path.join(out, name + ".vtu"), r["x"], r["faces"], model=(p, terms), centers=c,
                      radii=radii, rho=rho, field_data=fd)
        meshes.append((i, name + ".vtu"))
        if save_particles(os.path.join(out, name + "_particles.vtu"), c, radii, field_data=fd):
            particles.append((i, name + "_particles.vtu"))
    write_pvd(os.path.join(out, "windows.pvd"), meshes)
    if particles:
        write_pvd(os.path.join(out, "windows_particles.pvd"), particles)
