"""Host-side geometry of a closed triangle mesh in plain numpy (never jitted, never imports jax).

The jitted geometry of a step lives in `jaxvesicle.geometry`; this module is its
host companion for the code that runs between blocks, before anything
compiles or while building a start: array validation, total area, enclosed
and reduced volume, winding numbers, point-surface distances and closest points, ray casts and
the placement of a particle at a named site of the membrane. It imports no
other module of the package, so `mesh`, `remesh`, `checks` and `scenes` can
all build on it.

Conventions (SPEC §1): ``vertices`` is ``(V, 3)`` float, ``faces`` ``(F, 3)``
int, counter-clockwise seen from outside (outward normals, positive volume).
Lengths are in the units of the vertices (R_v = 1 in the paper's scenes);
every function returns numpy arrays or Python floats.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "check_vertices", "check_faces", "total_area", "enclosed_volume", "reduced_volume",
    "winding_number", "closest_points_on_triangles", "point_surface_distance", "closest_points_on_mesh",
    "ray_crossings", "nearest_vertex_gap", "cross_rows", "norm_rows",
    "SITES", "site_center",
]

SITES = ("top", "bottom", "waist", "outside", "inside")
"""Named particle sites of `site_center`."""


# --------------------------------------------------------------------------
# row-wise vector algebra


def cross_rows(u, w) -> np.ndarray:
    """``(n, 3)`` row-wise cross products of ``(n, 3)`` arrays ``u`` and ``w``.

    The same products and differences as ``np.cross(u, w)`` (so the same bits), without its
    general-axis machinery: 2x faster on the ``(3 10^4, 3)`` edge arrays of a level-5 remesh.
    """
    u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    out = np.empty(np.broadcast_shapes(u.shape, w.shape), np.result_type(u, w))
    np.subtract(u1 * w2, u2 * w1, out=out[:, 0])
    np.subtract(u2 * w0, u0 * w2, out=out[:, 1])
    np.subtract(u0 * w1, u1 * w0, out=out[:, 2])
    return out


def norm_rows(u) -> np.ndarray:
    """``(n,)`` Euclidean lengths of the rows of an ``(n, 3)`` array (``np.linalg.norm(u, axis=1)``)."""
    return np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2])


# --------------------------------------------------------------------------
# array validation


def check_vertices(vertices) -> np.ndarray:
    """``vertices`` as an array, after checking it is a ``(V, 3)`` float array.

    Raises:
      ValueError: wrong shape or a non-float dtype, with the offending value.
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.floating):
        raise ValueError(f"vertices must be a float array, got dtype {v.dtype}")
    return v


def check_faces(faces, n_vertices: int | None = None) -> np.ndarray:
    """``faces`` as an int64 array, after checking it is an ``(F, 3)`` integer array.

    Args:
      faces: ``(F, 3)`` vertex indices.
      n_vertices: V; indices must lie in ``[0, V - 1]`` (None: only ``>= 0``).

    Raises:
      ValueError: wrong shape, a non-integer dtype or an index out of range,
        with the offending value.
    """
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {f.dtype}")
    if f.size and (f.min() < 0 or (n_vertices is not None and f.max() >= n_vertices)):
        where = "be >= 0" if n_vertices is None else f"lie in [0, {n_vertices - 1}]"
        raise ValueError(f"faces index out of range: indices must {where}, got min {int(f.min())}, "
                         f"max {int(f.max())}")
    return f.astype(np.int64)


# --------------------------------------------------------------------------
# area and volume


def total_area(vertices, faces) -> float:
    """Total area ``sum_t |(x_b - x_a) x (x_c - x_a)| / 2`` (length^2).

    ``vertices (V, 3)`` float, ``faces (F, 3)`` int. The host twin of
    `geometry.total_area`.
    """
    v, f = np.asarray(vertices), np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def enclosed_volume(vertices, faces) -> float:
    """Signed enclosed volume ``sum_t x_a . (x_b x x_c) / 6`` (length^3).

    Positive for outward-oriented faces, negative for inward ones (the sign
    is how `mesh.validate_mesh` detects an inward mesh). The host twin of
    `geometry.enclosed_volume`.
    """
    v, f = np.asarray(vertices), np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def reduced_volume(vertices, faces) -> float:
    """Reduced volume ``v = 6 sqrt(pi) V / A^(3/2)`` (1 for a sphere; dimensionless)."""
    return 6.0 * np.sqrt(np.pi) * enclosed_volume(vertices, faces) / total_area(vertices, faces) ** 1.5


# --------------------------------------------------------------------------
# points against the surface


def winding_number(vertices, faces, point) -> float:
    """Generalised winding number of a closed mesh around ``point`` (float).

    Sum of the signed solid angles of the triangles (van Oosterom and
    Strackee 1983) over 4 pi: ~1 inside an outward-oriented closed mesh,
    ~0 outside.

    Args:
      vertices: ``(V, 3)``; faces: ``(F, 3)`` int; point: ``(3,)``.
    """
    v = np.asarray(vertices, dtype=np.float64) - np.asarray(point, dtype=np.float64)[None, :]
    f = np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    la, lb, lc = (np.linalg.norm(u, axis=1) for u in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
           + np.einsum("ij,ij->i", b, c) * la)
    return float(np.sum(2.0 * np.arctan2(num, den)) / (4.0 * np.pi))


def closest_points_on_triangles(points, a, b, c):
    """The closest point of triangle ``(a[k], b[k], c[k])`` to ``points[k]``, row by row.

    All four arguments are ``(N, 3)`` (``points`` may also be one ``(3,)`` point, compared with
    every triangle). Exact, by the Voronoi regions of the triangle's vertices, edges and face
    (Ericson 2005, Real-Time Collision Detection, §5.1.5). A degenerate (zero-area) triangle gives
    NaN where its face region would be used; `point_surface_distance` falls back to its vertices.

    Returns:
      ``(N, 3)`` float64 closest points.
    """
    p = np.asarray(points, dtype=np.float64)
    a, b, c = (np.asarray(x, dtype=np.float64) for x in (a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    dot = lambda x, y: np.einsum("ij,ij->i", *np.broadcast_arrays(x, y))  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        # interior by default, then the Voronoi regions of edges and vertices
        denom = va + vb + vc
        q = a + ab * (vb / denom)[:, None] + ac * (vc / denom)[:, None]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        q = np.where(on_bc[:, None], b + t_bc[:, None] * (c - b), q)
        t_ac = d2 / (d2 - d6)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        q = np.where(on_ac[:, None], a + t_ac[:, None] * ac, q)
        t_ab = d1 / (d1 - d3)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        q = np.where(on_ab[:, None], a + t_ab[:, None] * ab, q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)
    return np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)


def point_surface_distance(vertices, faces, point) -> float:
    """Euclidean distance from ``point (3,)`` to the closest point of the
    triangles ``(vertices (V, 3), faces (F, 3))``; exact, vectorised over faces
    (`closest_points_on_triangles`). Degenerate (zero-area) triangles fall back to their
    vertices' distance."""
    p = np.asarray(point, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    q = closest_points_on_triangles(p, a, b, c)
    dist = np.linalg.norm(q - p, axis=1)
    corner = np.min(np.stack([np.linalg.norm(x - p, axis=1) for x in (a, b, c)]), axis=0)
    dist = np.where(np.isfinite(dist), np.minimum(dist, corner), corner)
    return float(dist.min())


def closest_points_on_mesh(points, vertices, faces, *, candidates: int = 8):
    """The closest point of the surface ``(vertices (V, 3), faces (F, 3))`` to each of
    ``points (N, 3)``, among the ``candidates`` triangles whose centroids lie nearest the point
    (a k-d tree, `scipy.spatial.cKDTree`). Exact when the closest triangle is among them: for
    points within about an edge length of a mesh of even triangles, 8 candidates are plenty.

    Returns:
      ``(N, 3)`` float64 closest points.
    """
    from scipy.spatial import cKDTree

    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    v = check_vertices(vertices).astype(np.float64)
    f = check_faces(faces, v.shape[0])
    k = int(min(candidates, f.shape[0]))
    if k < 1:
        raise ValueError(f"candidates must be at least 1, got {candidates!r}")
    _, idx = cKDTree(v[f].mean(axis=1)).query(p, k=k)
    idx = idx.reshape(p.shape[0], k)
    best, best_d = np.array(p), np.full(p.shape[0], np.inf)
    for j in range(k):
        t = f[idx[:, j]]
        q = closest_points_on_triangles(p, v[t[:, 0]], v[t[:, 1]], v[t[:, 2]])
        d = np.sum((q - p) ** 2, axis=1)
        better = np.isfinite(d) & (d < best_d)
        best[better], best_d[better] = q[better], d[better]
    return best


def ray_crossings(vertices, faces, origin, direction):
    """Every face the ray ``origin + t direction`` (``t > 0``) crosses (Moller-Trumbore).

    Args:
      vertices: ``(V, 3)`` float; faces: ``(F, 3)`` int.
      origin, direction: ``(3,)`` floats (``direction`` need not be a unit
        vector; ``t`` is in units of its length).

    Returns:
      ``(t, face_ids, bary)``: ``(k,)`` ray parameters of the k crossings,
      ``(k,)`` the crossed faces and ``(k, 3)`` barycentric coordinates of the
      crossing points on them (weights of the face's corners 0, 1, 2). Faces
      parallel to the ray are skipped; crossings on a shared edge count once
      per face.
    """
    x, faces = np.asarray(vertices), np.asarray(faces)
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    e1, e2 = b - a, c - a
    pv = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = origin - a
    u = np.einsum("ij,ij->i", tv, pv) * inv
    qv = np.cross(tv, e1)
    v = np.einsum("j,ij->i", direction, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    hit = ok & (u >= -1e-12) & (v >= -1e-12) & (u + v <= 1 + 1e-12) & (t > 0)
    return t[hit], np.nonzero(hit)[0], np.stack([1.0 - u - v, u, v], axis=1)[hit]


def nearest_vertex_gap(vertices, center, radius) -> float:
    """Distance from a sphere (``center (3,)``, ``radius``) to the nearest vertex
    of ``vertices (V, 3)``: ``min_i |x_i - c| - R`` (negative: a vertex inside)."""
    return float(np.min(np.linalg.norm(vertices - center, axis=1)) - radius)


# --------------------------------------------------------------------------
# particle sites


def site_center(vertices, faces, site: str, radius: float, *, normals, side: str | None = None,
                gap: float = 0.0, azimuth: float = 0.0, direction=None) -> np.ndarray:
    """The centre ``(3,)`` of a particle of ``radius`` placed at a named site of the membrane.

    The contact point is the outermost crossing of the membrane by the ray
    from the vertex centroid along the site's direction: ``top`` / ``bottom``
    (+z / -z), ``waist`` (in the xy plane at ``azimuth`` degrees from +x),
    ``outside`` / ``inside`` (along ``direction``). The centre is moved along
    the normal there (``normals`` interpolated over the crossed face;
    outward, or inward for the inside) until the nearest membrane vertex is
    at ``gap`` from the particle surface (gap 0: the Morse minimum).

    Args:
      vertices: ``(V, 3)`` float membrane positions; faces: ``(F, 3)`` int.
      site: one of `SITES`.
      radius: particle radius R_p (length).
      normals: ``(V, 3)`` unit outward vertex normals of the membrane, e.g.
        ``geometry.vertex_normals(vertices, faces)`` (this module does not
        compute them: the placement uses the jitted geometry's normals).
      side: ``"outside"`` (default) or ``"inside"``: the side of the membrane
        the particle touches from; the ``inside`` site implies the inside.
      gap: distance (length) between the particle surface and the nearest vertex.
      azimuth: degrees, for the ``waist`` site.
      direction: ``(3,)`` direction of the ray for the ``outside`` and
        ``inside`` sites (any length > 0).

    Raises:
      ValueError: an unknown site or side, a missing direction, a ray that
        does not cross the membrane, or no placement touching the membrane.
    """
    if site not in SITES:
        raise ValueError(f"site must be one of {SITES}, got {site!r}")
    if side not in (None, "outside", "inside"):
        raise ValueError(f"side must be 'outside', 'inside' or None, got {side!r}")
    x = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    side = "inside" if site == "inside" else (side or "outside")
    if site == "top":
        d = np.array([0.0, 0.0, 1.0])
    elif site == "bottom":
        d = np.array([0.0, 0.0, -1.0])
    elif site == "waist":
        a = math.radians(azimuth)
        d = np.array([math.cos(a), math.sin(a), 0.0])
    else:
        if direction is None:
            raise ValueError(f"site = {site!r} needs a direction (x, y, z): the ray from the vesicle's "
                             f"centre to the contact point")
        d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    origin = x.mean(axis=0)
    t, ids, bary = ray_crossings(x, faces, origin, d)
    if t.size == 0:
        raise ValueError(f"site = {site!r}: the ray from the vesicle centre along {d.round(3).tolist()} "
                         f"does not cross the membrane")
    k = int(np.argmax(t))
    p = origin + t[k] * d
    # the smooth normal at the contact point: vertex normals interpolated over the hit face
    n = bary[k] @ np.asarray(normals)[faces[ids[k]]]
    n = n / np.linalg.norm(n)
    s = 1.0 if side == "outside" else -1.0
    R = radius

    def g(off):
        return nearest_vertex_gap(x, p + s * off * n, R) - gap

    # g(0) = -R - gap < 0 (the centre on the membrane); find the offset where the
    # nearest vertex first reaches the gap: bracket, then bisect
    lo, hi = 0.0, R + gap
    while g(hi) < 0:  # the membrane curves towards the particle: it must sit farther off
        lo, hi = hi, hi * 1.5
        if hi > 10.0 * (R + 1.0):
            raise ValueError(f"site = {site!r}: no placement touching the membrane from the {side} was found")
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) < 0 else (lo, mid)
    return p + s * hi * n
