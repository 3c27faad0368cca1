"""Closed triangle meshes on the host: the `Mesh` pytree, icospheres, validation, file I/O.

Conventions (binding, see SPEC §1): ``vertices`` is a ``(V, 3)`` float array,
``faces`` a ``(F, 3)`` int32 array whose corners run counter-clockwise seen
from outside, so face normals point outward and the enclosed volume is
positive. Meshes are closed, oriented, manifold and of genus 0.

Everything in this module runs on the host (numpy and meshio); jax is
imported only to register the `Mesh` container as a pytree that can travel
through ``jax.jit``. Shaped starts (spheroids, stomatocytes, wrapped
vesicles) live in `jaxvesicle.shapes`; numpy areas, volumes and array checks
in `jaxvesicle.host_geometry`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import numpy as np

from ._atomic import atomic_path
from .host_geometry import check_faces, check_vertices, enclosed_volume

__all__ = ["Mesh", "icosphere", "refine", "validate_mesh", "load", "save", "edges_of", "euler_characteristic",
           "MESH_FORMATS", "MAX_MESH_BYTES", "MeshFileError", "check_mesh_file"]


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Mesh:
    """A closed, outward-oriented triangle mesh.

    Attributes:
      vertices: ``(V, 3)`` float array of positions (length unit: the vesicle
        radius R_v = 1 in the paper's scenes).
      faces: ``(F, 3)`` int32 array of vertex indices, counter-clockwise seen
        from outside.

    Constructing a `Mesh` from concrete arrays runs `validate_mesh`; a mesh
    rebuilt inside a JAX transformation (from tracers) is not re-validated.
    """

    vertices: Any
    faces: Any

    def __post_init__(self):
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        validate_mesh(v, f)
        object.__setattr__(self, "faces", np.ascontiguousarray(f, dtype=np.int32))

    @property
    def n_vertices(self) -> int:
        return int(np.shape(self.vertices)[0])

    @property
    def n_faces(self) -> int:
        return int(np.shape(self.faces)[0])

    def tree_flatten(self):
        return (self.vertices, self.faces), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "vertices", children[0])
        object.__setattr__(obj, "faces", children[1])
        return obj

    def replace(self, *, vertices=None, faces=None) -> "Mesh":
        """A new validated mesh with ``vertices`` and/or ``faces`` replaced."""
        return Mesh(self.vertices if vertices is None else vertices,
                    self.faces if faces is None else faces)


# --------------------------------------------------------------------------
# Icosphere


def _icosahedron():
    t = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
         [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
         [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
         [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def _subdivide(v, f):
    """Loop-style 1-to-4 split with midpoints (not yet projected)."""
    nv = v.shape[0]
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e_sorted = np.sort(e, axis=1)
    uniq, inv = np.unique(e_sorted, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mid = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
    nf = f.shape[0]
    m01 = nv + inv[:nf]
    m12 = nv + inv[nf:2 * nf]
    m20 = nv + inv[2 * nf:]
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    new_f = np.concatenate([
        np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
        np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)], axis=0)
    return np.concatenate([v, mid], axis=0), new_f


def icosphere(level: int, radius: float = 1.0, *, dtype=np.float64) -> Mesh:
    """Subdivided icosahedron projected on a sphere.

    Args:
      level: number of 1-to-4 subdivisions (0 = icosahedron). Level 4 has
        2,562 vertices and 5,120 faces; level 5 has 10,242 and 20,480
        (the paper's two meshes).
      radius: sphere radius (> 0).
      dtype: float dtype of the vertices.

    Returns:
      an outward-oriented `Mesh` with ``10 * 4**level + 2`` vertices.
    """
    if int(level) != level or level < 0 or level > 8:
        raise ValueError(f"icosphere level must be an integer in [0, 8], got {level!r}")
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"icosphere radius must be positive and finite, got {radius!r}")
    v, f = _unit_icosphere(int(level))
    return Mesh((radius * v).astype(dtype), f.astype(np.int32))


@functools.lru_cache(maxsize=None)
def _unit_icosphere(level: int):
    """The unit icosphere's ``(vertices, faces)``, built once a level (read-only arrays: the
    wrapped starts build one per window)."""
    v, f = _icosahedron()
    for _ in range(level):
        v, f = _subdivide(v, f)
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
    v.flags.writeable = False
    f.flags.writeable = False
    return v, f


def _vertex_normals(v, f):
    """Unit vertex normals ``(V, 3)`` of an outward-oriented mesh by Max's weights (host numpy).

    Each corner adds ``(e1 x e2) / (|e1|^2 |e2|^2)`` (``e1, e2`` its two edges): exact for
    vertices on a sphere, where area weights err by O(l) at irregular vertices (N. Max,
    J. Graphics Tools 4, 1999). Not the model's normals (`geometry.vertex_normals`, angle
    weights): with those `refine` puts a level-4 icosphere's new vertices 4.8e-5 off the sphere
    (falling as l^2), with these 3.6e-7 (as l^4)."""
    n = np.zeros_like(v)
    for k in range(3):
        e1 = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        e2 = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        w = np.cross(e1, e2) / (np.einsum("ij,ij->i", e1, e1) * np.einsum("ij,ij->i", e2, e2))[:, None]
        np.add.at(n, f[:, k], w)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def refine(vertices, faces, *, curved: bool = True) -> Mesh:
    """One 1-to-4 split of every triangle: the mesh of the next level, on the same surface.

    The old vertices stay where they are; each edge ``(a, b)`` gets one new vertex. With
    ``curved=False`` it is the edge midpoint (on the flat triangles). With ``curved=True``
    (default) the midpoint is moved along the edge's mean normal ``m = (n_a + n_b)/|n_a + n_b|``
    by the sagitta of the edge's normal curvature, ``((n_a - n_b) . (a - b)) / 8``
    (``n`` the vertex normals by Max's weights, exact on a sphere): on a circle of radius R through a and b that is
    ``|a - b|^2 / (8 R)``, the new vertex lands on the circle to second order (on a unit sphere
    the midpoint errs by ``l^2/8``, the curved point by about ``l^4``; tested). Use it to start
    a finer run from a converged coarser state (level 5 from level 4, 6 from 5); the topology
    is that of `icosphere`'s subdivision.

    Args:
      vertices: ``(V, 3)`` float array; faces: ``(F, 3)`` int array, outward-oriented, closed.

    Returns:
      a `Mesh` with ``V + E`` vertices (``E = 3F/2`` edges) and ``4F`` faces, dtype kept.
    """
    v = check_vertices(vertices)
    f = check_faces(faces, v.shape[0])
    v2, f2 = _subdivide(v.astype(np.float64), f.astype(np.int64))
    if curved:
        e = edges_of(f)   # the order of `_subdivide`'s new vertices
        n = _vertex_normals(v.astype(np.float64), f.astype(np.int64))
        a, b = e[:, 0], e[:, 1]
        m = n[a] + n[b]
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        sag = np.einsum("ij,ij->i", n[a] - n[b], v[a] - v[b]) / 8.0
        v2[v.shape[0]:] += sag[:, None] * m
    return Mesh(v2.astype(v.dtype), f2.astype(np.int32))


# --------------------------------------------------------------------------
# Validation (host side, vectorised numpy)


def edges_of(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(E, 2)`` (sorted pairs) of a face array."""
    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    return np.unique(np.sort(e, axis=1), axis=0)


def euler_characteristic(faces: np.ndarray, n_vertices: int) -> int:
    """V - E + F (2 for a closed genus-0 surface)."""
    return int(n_vertices - edges_of(faces).shape[0] + np.asarray(faces).shape[0])


def _vertex_fan_count(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Number of separate face fans (link cycles) around each vertex.

    Requires an edge-manifold, consistently oriented closed mesh. Corners
    around a vertex form cycles of the permutation 'next face around v';
    cycles are labelled by their smallest corner with pointer doubling.
    """
    f = np.asarray(faces, dtype=np.int64)
    nf = f.shape[0]
    corner_v = f.reshape(-1)                        # corner c = 3*face + i
    corner_prev = np.roll(f, 1, axis=1).reshape(-1)  # vertex before v in its face
    # directed edge (a -> b) -> the corner of a in the face holding a->b
    src = f.reshape(-1)
    dst = np.roll(f, -1, axis=1).reshape(-1)
    key = src * n_vertices + dst
    order = np.argsort(key)
    skey = key[order]
    # next corner around v: the face holding v -> prev(v); v's corner there
    want = corner_v * n_vertices + corner_prev
    pos = np.searchsorted(skey, want)
    nxt = order[np.clip(pos, 0, skey.size - 1)]
    label = np.arange(3 * nf)
    jump = nxt.copy()
    for _ in range(int(np.ceil(np.log2(max(3 * nf, 2)))) + 1):
        label = np.minimum(label, label[jump])
        jump = jump[jump]
    is_root = label == np.arange(3 * nf)
    return np.bincount(corner_v[is_root], minlength=n_vertices)


def validate_mesh(vertices, faces) -> None:
    """Check that ``(vertices, faces)`` is a closed, oriented, genus-0 mesh.

    Args:
      vertices: ``(V, 3)`` float array.
      faces: ``(F, 3)`` integer array, counter-clockwise seen from outside.

    Raises:
      ValueError: naming the first problem found and how to fix it: wrong
        shapes, NaN/inf coordinates, out-of-range indices, degenerate or
        duplicate faces, open boundaries, non-manifold edges or vertices,
        inconsistent or inward orientation, genus other than 0, unused vertices.
    """
    v = check_vertices(vertices)
    f = check_faces(faces, v.shape[0])
    nv, nf = v.shape[0], f.shape[0]
    if nf < 4 or nv < 4:
        raise ValueError(f"a closed mesh needs at least 4 vertices and 4 faces, got V={nv}, F={nf}")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise ValueError(
            f"vertices contain NaN or inf coordinates ({int(bad.sum())} vertices, first at index "
            f"{int(np.argmax(bad))}); replace them with finite positions")
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    if rep.any():
        i = int(np.argmax(rep))
        raise ValueError(f"degenerate face {i} {f[i].tolist()} repeats a vertex; remove it")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    dbl = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    scale = np.max(np.abs(v)) if np.max(np.abs(v)) > 0 else 1.0
    zero = dbl <= 1e-14 * scale * scale
    if zero.any():
        i = int(np.argmax(zero))
        raise ValueError(
            f"degenerate face {i} {f[i].tolist()} has zero area (collinear or coincident "
            f"vertices); move the vertices apart or remove the face")
    sf = np.sort(f, axis=1)
    _, idx, cnt = np.unique(sf, axis=0, return_index=True, return_counts=True)
    if (cnt > 1).any():
        i = int(idx[np.argmax(cnt > 1)])
        raise ValueError(f"duplicate face: face {i} {f[i].tolist()} appears {int(cnt.max())} times; "
                         "remove the duplicates")
    und = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    ue, ucnt = np.unique(und, axis=0, return_counts=True)
    if (ucnt == 1).any():
        e = ue[np.argmax(ucnt == 1)]
        raise ValueError(
            f"mesh is open: {int((ucnt == 1).sum())} boundary edges (e.g. {e.tolist()}); a vesicle "
            "must be a closed surface: fill the holes")
    if (ucnt > 2).any():
        e = ue[np.argmax(ucnt > 2)]
        raise ValueError(
            f"non-manifold edge {e.tolist()} is shared by {int(ucnt.max())} faces; every edge "
            "must belong to exactly two faces")
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    de, dcnt = np.unique(directed, axis=0, return_counts=True)
    if (dcnt > 1).any():
        e = de[np.argmax(dcnt > 1)]
        raise ValueError(
            f"inconsistent orientation: directed edge {e.tolist()} appears in two faces; "
            "re-orient the faces so that neighbours traverse shared edges in opposite directions")
    used = np.zeros(nv, dtype=bool)
    used[f.reshape(-1)] = True
    if not used.all():
        raise ValueError(f"{int((~used).sum())} vertices belong to no face (first: "
                         f"{int(np.argmax(~used))}); remove unreferenced vertices")
    fans = _vertex_fan_count(f, nv)
    if (fans > 1).any():
        i = int(np.argmax(fans > 1))
        raise ValueError(f"non-manifold vertex {i}: its faces form {int(fans[i])} separate fans; "
                         "split the vertex or repair the mesh")
    chi = nv - ue.shape[0] + nf
    if chi != 2:
        raise ValueError(f"mesh must be one closed genus-0 surface (Euler characteristic 2), got "
                         f"V - E + F = {chi}")
    vol = enclosed_volume(v.astype(np.float64), f)
    if vol <= 0:
        raise ValueError(
            f"mesh is oriented inward (enclosed volume {vol:.6g} <= 0); reverse the faces, e.g. "
            "faces[:, ::-1], so that they run counter-clockwise seen from outside")


# --------------------------------------------------------------------------
# File I/O through meshio


MESH_FORMATS = {".vtu": "VTK XML", ".vtk": "legacy VTK", ".ply": "PLY", ".obj": "Wavefront OBJ", ".stl": "STL",
                ".off": "OFF", ".msh": "Gmsh", ".mesh": "Medit"}
"""The mesh file formats `load` reads (by extension; meshio does the reading): each is
tested to round-trip a triangle mesh through `save` and `load`."""

MAX_MESH_BYTES = 256 * 2**20
"""The largest mesh file `load` reads (bytes; 256 MiB). A level-7 icosphere (163,842
vertices, the finest mesh the dynamics is practical on) is 8 MB as VTU and 16 MB as OBJ;
a larger file is refused before it is read, so a wrong path cannot fill the memory."""


class MeshFileError(ValueError):
    """A mesh file that cannot be read: missing, too large, of an unknown format, not
    UTF-8 text, or not parsable as its format. The message names the file and the formats
    accepted (`MESH_FORMATS`)."""


def _ext(path: str) -> str | None:
    """The `MESH_FORMATS` extension of ``path`` (any case), or None."""
    return next((e for e in sorted(MESH_FORMATS, key=len, reverse=True) if path.lower().endswith(e)), None)


def _formats() -> str:
    return ", ".join(MESH_FORMATS)


def check_mesh_file(path: str | os.PathLike, *, max_bytes: int = MAX_MESH_BYTES) -> str:
    """``path`` as a string if it names a readable file of a `MESH_FORMATS` extension of at most
    ``max_bytes`` bytes, else `MeshFileError` (before anything is read)."""
    path = os.fspath(path)
    if _ext(path) is None:
        got = os.path.splitext(path)[1] or "no extension"
        raise MeshFileError(f"{path}: unknown mesh format ({got}); the formats read are {_formats()}. "
                            f"Fix: convert the mesh (meshio-convert) to one of them")
    if not os.path.exists(path):
        raise MeshFileError(f"{path}: no such mesh file")
    if not os.path.isfile(path):
        raise MeshFileError(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise MeshFileError(f"{path}: not readable (permission denied). Fix: chmod u+r {path}, or copy it")
    size = os.path.getsize(path)
    if size > max_bytes:
        raise MeshFileError(f"{path}: {size / 2**20:.1f} MiB is larger than the limit of {max_bytes / 2**20:.0f} MiB "
                            f"(mesh.MAX_MESH_BYTES), so it is not read. Fix: coarsen the mesh, or pass "
                            f"max_bytes= to mesh.load")
    if size == 0:
        raise MeshFileError(f"{path}: the file is empty (0 bytes)")
    return path


def load(path: str | os.PathLike, *, max_bytes: int = MAX_MESH_BYTES) -> Mesh:
    """Read a triangle mesh (one of `MESH_FORMATS`, via meshio) and validate it.

    Coincident points (as STL files store them per facet) are merged first.

    Raises:
      MeshFileError: the file is missing, larger than ``max_bytes`` (`MAX_MESH_BYTES`;
        checked before it is read), of another format, not UTF-8 text (the text formats), or
        meshio cannot parse it; the message names the file and the formats accepted.
      ValueError: the file holds no triangles, or they are not a valid closed mesh
        (`validate_mesh`).
    """
    import contextlib
    import io as _io

    import meshio

    path = check_mesh_file(path, max_bytes=max_bytes)
    said = _io.StringIO()  # meshio prints its own errors and may call sys.exit(1): kept for the message
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            m = meshio.read(path)
    except UnicodeDecodeError as err:
        raise MeshFileError(f"{path}: not UTF-8 text (byte 0x{err.object[err.start]:02x} at offset {err.start} of "
                            f"a text part), so it is not a valid {MESH_FORMATS[_ext(path)]} file. Fix: re-export "
                            f"it as UTF-8 text, or convert it to one of {_formats()}") from None
    except (Exception, SystemExit) as err:  # noqa: BLE001  (meshio's readers raise anything on a bad file)
        detail = " ".join((str(err) if not isinstance(err, SystemExit) else said.getvalue()).split())[:200]
        raise MeshFileError(f"{path}: meshio cannot read it as {MESH_FORMATS[_ext(path)]} "
                            f"({type(err).__name__}{': ' + detail if detail else ''}). Fix: check the file, "
                            f"or convert it to one of {_formats()}") from None
    tri = [c.data for c in m.cells if c.type == "triangle"]
    others = [c.type for c in m.cells if c.type not in ("triangle", "vertex", "line")]
    if not tri:
        raise ValueError(f"{path}: no triangle cells found (cell types: {[c.type for c in m.cells]})")
    if others:
        raise ValueError(f"{path}: only triangle meshes are supported, found cells {others}")
    faces = np.concatenate(tri, axis=0).astype(np.int64)
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.shape[1] == 2:
        raise ValueError(f"{path}: points are 2-D; a vesicle needs 3-D coordinates")
    uniq, inv = np.unique(pts, axis=0, return_inverse=True)
    if uniq.shape[0] < pts.shape[0]:
        used = np.unique(faces)
        if used.size == pts.shape[0]:
            pts, faces = uniq, inv.reshape(-1)[faces]
    used = np.unique(faces)
    if used.size < pts.shape[0]:  # drop points no face references
        remap = -np.ones(pts.shape[0], dtype=np.int64)
        remap[used] = np.arange(used.size)
        pts, faces = pts[used], remap[faces]
    try:
        return Mesh(pts, faces.astype(np.int32))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def save(mesh: Mesh, path: str | os.PathLike, *, point_data: dict | None = None,
         cell_data: dict | None = None) -> None:
    """Write a mesh with meshio; the format follows the file extension.

    ``point_data`` maps names to ``(V,)`` or ``(V, k)`` arrays (e.g. mean
    curvature) and ``cell_data`` to ``(F,)`` arrays, for formats that store
    them (VTU). The file is written to a temporary name and renamed, so a
    crash never leaves a half-written file.
    """
    import meshio

    path = os.fspath(path)
    pts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    pd = {k: np.asarray(a) for k, a in (point_data or {}).items()}
    cd = {k: [np.asarray(a)] for k, a in (cell_data or {}).items()}
    out = meshio.Mesh(pts, [("triangle", faces)], point_data=pd, cell_data=cd)
    kw = {"binary": True} if os.path.splitext(path)[1].lower() == ".stl" else {}
    with atomic_path(path) as tmp:
        meshio.write(tmp, out, **kw)
