"""Discrete differential geometry of a closed triangle mesh (paper §2.2).

One pure, jit-able function per quantity, each of ``(vertices, faces)``:

==========================  ===========  =========================================
function                    shape        definition (SPEC §1)
==========================  ===========  =========================================
``face_areas``              (F,)         A_t = |(x_b - x_a) x (x_c - x_a)| / 2
``face_normals``            (F, 3)       unit outward normal n_t
``cotangents``              (F, 3)       cot of the corner angle at each corner
``corner_angles``           (F, 3)       corner angle at each corner (radians)
``vertex_areas``            (V,)         Meyer mixed area A_i (tiles the surface)
``vertex_normals``          (V, 3)       angle-weighted unit normal n_i
``mean_curvature_vector``   (V, 3)       K_i = 1/(2A_i) sum_j (cot a+cot b)(x_i-x_j)
``mean_curvature``          (V,)         H_i = sign(K_i . n_i) |K_i| / 2
``gaussian_curvature``      (V,)         G_i = (2 pi - sum of angles at i) / A_i
``laplace_beltrami``        (V, ...)     1/(2A_i) sum_j (cot a+cot b)(f_j - f_i)
``total_area``              ()           sum_t A_t
``enclosed_volume``         ()           sum_t x_a . (x_b x x_c) / 6
==========================  ===========  =========================================

Sign conventions: faces run counter-clockwise seen from outside, so n_t and
n_i point outward; K_i points outward on a convex surface, so a sphere of
radius R has H = +1/R and G = 1/R^2 (paper eq. 6). Note the cot-Laplacian
of the position is ``laplace_beltrami(x) = -K``: Delta_s x = -2 H n here,
because H is counted positive on spheres with the outward normal.

`compute_geometry` evaluates everything once into a `Geometry` pytree; the
energies and forces take that pytree, so cotangents and areas are computed
once per step and shared by every term.

Vertex quantities are assembled from per-face quantities with one scatter
(``jax.ops.segment_sum``) of a stacked array per quantity group.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = [
    "Geometry", "compute_geometry", "face_areas", "face_normals", "cotangents",
    "corner_angles", "vertex_areas", "vertex_normals", "mean_curvature_vector",
    "mean_curvature", "gaussian_curvature", "laplace_beltrami", "total_area",
    "enclosed_volume", "cot_laplacian_apply", "area_gradient", "volume_gradient",
    "safe_norm", "weighted_area_gradient",
]


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is finite (zero) at ``x = 0``."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _corners(vertices, faces):
    """Corner positions ``(F, 3, 3)``: [face, corner, xyz]."""
    return vertices[faces]


def _edge_vectors(p):
    """Edge vector opposite each corner, ``e_k = x_{k+2} - x_{k+1}`` (F, 3, 3).

    With corners (0, 1, 2) counter-clockwise, e_0 = x2 - x1, e_1 = x0 - x2,
    e_2 = x1 - x0, and the three sum to zero.
    """
    return jnp.roll(p, -2, axis=1) - jnp.roll(p, -1, axis=1)


def _face_parts(vertices, faces):
    """Per-face primitives shared by every quantity."""
    p = _corners(vertices, faces)
    e = _edge_vectors(p)
    # face normal (unnormalised) = e_2 x (-e_1) = (x1 - x0) x (x2 - x0)
    n_raw = jnp.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    dbl = safe_norm(n_raw)                     # 2 A_t
    # corner k is spanned by u = x_{k+1} - x_k = -e_{k+2}... use the edges
    # leaving the corner: u_k = x_{k+1} - x_k, v_k = x_{k+2} - x_k
    u = jnp.roll(p, -1, axis=1) - p
    v = jnp.roll(p, -2, axis=1) - p
    dots = jnp.sum(u * v, axis=-1)             # (F, 3)
    cot = dots / dbl[:, None]                  # |u x v| = 2 A_t at every corner
    ang = jnp.arctan2(dbl[:, None], dots)      # corner angle in (0, pi)
    return p, e, n_raw, dbl, cot, ang


def face_areas(vertices, faces):
    """Face areas ``(F,)``. ``vertices (V, 3)``, ``faces (F, 3)`` int."""
    return 0.5 * _face_parts(vertices, faces)[3]


def face_normals(vertices, faces):
    """Unit outward face normals ``(F, 3)``."""
    _, _, n_raw, dbl, _, _ = _face_parts(vertices, faces)
    return n_raw / dbl[:, None]


def cotangents(vertices, faces):
    """Cotangent of the corner angle at each face corner, ``(F, 3)``."""
    return _face_parts(vertices, faces)[4]


def corner_angles(vertices, faces):
    """Corner angles in radians, ``(F, 3)`` (``atan2`` form: accurate near 0 and pi)."""
    return _face_parts(vertices, faces)[5]


def _mixed_corner_areas(e, dbl, cot):
    """Meyer et al. (2003) mixed area of each face corner, ``(F, 3)``.

    Non-obtuse face: Voronoi share ``(|e_j|^2 cot_j + |e_k|^2 cot_k) / 8`` for
    corner i with the other corners j, k (e_j is the edge opposite j). Obtuse
    face: half the face area to the obtuse corner, a quarter to the others.
    The three shares of any face sum to its area, so the A_i tile the surface.
    """
    area = 0.5 * dbl
    l2 = jnp.sum(e * e, axis=-1)                        # |e_k|^2, (F, 3)
    w = l2 * cot                                        # |e_k|^2 cot_k
    vor = (jnp.roll(w, -1, axis=1) + jnp.roll(w, -2, axis=1)) / 8.0
    obtuse_corner = cot < 0.0                           # angle > pi/2
    obtuse_face = jnp.any(obtuse_corner, axis=1, keepdims=True)
    obt = jnp.where(obtuse_corner, 0.5, 0.25) * area[:, None]
    return jnp.where(obtuse_face, obt, vor)


def _scatter(values, faces, n_vertices):
    """Sum per-corner values ``(F, 3, ...)`` onto vertices ``(V, ...)``."""
    flat = values.reshape((-1,) + values.shape[2:])
    return jax.ops.segment_sum(flat, faces.reshape(-1), num_segments=n_vertices)


def _cot_edge_sum(p, cot, faces, n_vertices, f_corner=None):
    """``sum_j (cot a_ij + cot b_ij)(g_i - g_j)`` for corner values g.

    ``g`` defaults to the positions ``p (F, 3, 3)``; pass ``f_corner (F, 3, ...)``
    for a scalar or vector field sampled at the corners. The edge opposite
    corner k joins corners k+1 and k+2 with weight cot_k.
    """
    g = p if f_corner is None else f_corner
    c = cot.reshape(cot.shape + (1,) * (g.ndim - 2))
    g1 = jnp.roll(g, -1, axis=1)   # corner k+1
    g2 = jnp.roll(g, -2, axis=1)   # corner k+2
    # contribution to corner i from its two edges: the edge to i+1 is opposite
    # corner i+2 (weight cot_{i+2}); the edge to i+2 is opposite i+1.
    c1 = jnp.roll(c, -2, axis=1)   # cot_{i+2}
    c2 = jnp.roll(c, -1, axis=1)   # cot_{i+1}
    per_corner = c1 * (g - g1) + c2 * (g - g2)
    return _scatter(per_corner, faces, n_vertices)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Geometry:
    """All per-step geometric quantities of one mesh configuration.

    Attributes (V vertices, F faces):
      face_area ``(F,)``, face_normal ``(F, 3)`` unit outward,
      cot ``(F, 3)`` corner cotangents, angle ``(F, 3)`` corner angles,
      corner_area ``(F, 3)`` mixed area share of each corner,
      vertex_area ``(V,)`` mixed area A_i, vertex_normal ``(V, 3)``
      angle-weighted unit normal, K ``(V, 3)`` mean-curvature vector,
      H ``(V,)`` signed mean curvature, G ``(V,)`` Gaussian curvature,
      angle_defect ``(V,)`` 2 pi - sum of angles (= G_i A_i),
      area ``()`` total area, volume ``()`` enclosed volume.
    """

    face_area: jax.Array
    face_normal: jax.Array
    cot: jax.Array
    angle: jax.Array
    corner_area: jax.Array
    vertex_area: jax.Array
    vertex_normal: jax.Array
    K: jax.Array
    H: jax.Array
    G: jax.Array
    angle_defect: jax.Array
    area: jax.Array
    volume: jax.Array

    def tree_flatten(self):
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self)), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)


def compute_geometry(vertices, faces) -> Geometry:
    """Every per-step geometric quantity, computed once (see `Geometry`).

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` int32, counter-clockwise seen from outside.
    """
    nv = vertices.shape[0]
    p, e, n_raw, dbl, cot, ang = _face_parts(vertices, faces)
    area_t = 0.5 * dbl
    n_t = n_raw / dbl[:, None]
    corner_area = _mixed_corner_areas(e, dbl, cot)
    # one scatter for every per-corner scalar and vector we need
    stacked = jnp.concatenate([
        corner_area[..., None],                       # 0: A_i
        ang[..., None],                               # 1: sum of angles
        ang[..., None] * n_t[:, None, :],             # 2:5 angle-weighted normal
    ], axis=-1)
    vs = _scatter(stacked, faces, nv)
    A_i = vs[:, 0]
    angle_sum = vs[:, 1]
    n_i = vs[:, 2:5]
    n_i = n_i / safe_norm(n_i, keepdims=True)
    lap = _cot_edge_sum(p, cot, faces, nv)            # sum (cot a+cot b)(x_i-x_j)
    K = lap / (2.0 * A_i[:, None])
    kn = jnp.sum(K * n_i, axis=-1)
    H = 0.5 * jnp.sign(kn) * safe_norm(K)
    defect = 2.0 * jnp.pi - angle_sum
    G = defect / A_i
    volume = jnp.sum(p[:, 0] * jnp.cross(p[:, 1], p[:, 2])) / 6.0
    return Geometry(face_area=area_t, face_normal=n_t, cot=cot, angle=ang,
                    corner_area=corner_area, vertex_area=A_i, vertex_normal=n_i,
                    K=K, H=H, G=G, angle_defect=defect, area=jnp.sum(area_t),
                    volume=volume)


def vertex_areas(vertices, faces):
    """Meyer mixed vertex areas ``(V,)``; ``sum(A_i) == total_area`` exactly."""
    p, e, n_raw, dbl, cot, ang = _face_parts(vertices, faces)
    return _scatter(_mixed_corner_areas(e, dbl, cot), faces, vertices.shape[0])


def vertex_normals(vertices, faces):
    """Angle-weighted unit vertex normals ``(V, 3)`` (outward)."""
    return compute_geometry(vertices, faces).vertex_normal


def mean_curvature_vector(vertices, faces):
    """``K_i = 1/(2 A_i) sum_j (cot a_ij + cot b_ij)(x_i - x_j)``, ``(V, 3)``; |K| = 2|H|."""
    return compute_geometry(vertices, faces).K


def mean_curvature(vertices, faces):
    """Signed mean curvature ``H_i = sign(K_i . n_i)|K_i|/2``, ``(V,)``; +1/R on a sphere."""
    return compute_geometry(vertices, faces).H


def gaussian_curvature(vertices, faces):
    """Angle-defect Gaussian curvature ``G_i = (2 pi - sum theta)/A_i``, ``(V,)`` (eq. 7)."""
    return compute_geometry(vertices, faces).G


def total_area(vertices, faces):
    """Total surface area (scalar)."""
    return jnp.sum(face_areas(vertices, faces))


def enclosed_volume(vertices, faces):
    """Enclosed volume ``sum_t x_a . (x_b x x_c) / 6`` (positive for outward faces)."""
    p = _corners(vertices, faces)
    return jnp.sum(p[:, 0] * jnp.cross(p[:, 1], p[:, 2])) / 6.0


def cot_laplacian_apply(field, faces, cot):
    """``sum_j (cot a_ij + cot b_ij)(f_j - f_i)`` for a vertex field ``(V, ...)``.

    Unnormalised cotangent Laplacian (no division by the vertex area), with
    ``cot (F, 3)`` from the `Geometry`.
    """
    fc = field[faces]
    return -_cot_edge_sum(None, cot, faces, field.shape[0], f_corner=fc)


def laplace_beltrami(field, vertices, faces, geom: Geometry | None = None):
    """Laplace–Beltrami ``(Lap f)_i = 1/(2A_i) sum_j (cot a+cot b)(f_j - f_i)``.

    Args:
      field: ``(V,)`` or ``(V, k)`` vertex values.
      vertices, faces: the mesh.
      geom: an already computed `Geometry` of the same mesh (optional).

    Constants are annihilated exactly (each edge term is f_j - f_i).
    """
    g = compute_geometry(vertices, faces) if geom is None else geom
    lap = cot_laplacian_apply(field, faces, g.cot)
    a = g.vertex_area.reshape((-1,) + (1,) * (lap.ndim - 1))
    return lap / (2.0 * a)


def area_gradient(vertices, faces, geom: Geometry | None = None):
    """``dA/dx_i = 1/2 sum_j (cot a_ij + cot b_ij)(x_i - x_j)`` (eq. 11), ``(V, 3)``.

    Exact gradient of the total area of the triangle mesh.
    """
    g = compute_geometry(vertices, faces) if geom is None else geom
    return g.K * g.vertex_area[:, None]


def volume_gradient(vertices, faces, geom: Geometry | None = None):
    """``dV/dx_i = 1/3 sum_t A_t n_t`` over faces t around i (eq. 13), ``(V, 3)``.

    Exact gradient of `enclosed_volume`.
    """
    g = compute_geometry(vertices, faces) if geom is None else geom
    an = (g.face_area[:, None] * g.face_normal) / 3.0
    return _scatter(jnp.broadcast_to(an[:, None, :], (an.shape[0], 3, 3)), faces,
                    g.vertex_area.shape[0])


def weighted_area_gradient(weights, vertices, faces, geom: Geometry | None = None):
    """Gradient ``d/dx_m sum_i w_i A_i`` of mixed vertex areas with fixed weights.

    Args:
      weights: ``(V,)`` vertex weights w_i (held constant).
      vertices, faces: the mesh; geom: its `Geometry` (optional).

    Returns:
      ``(V, 3)``. Derived by hand from the Meyer mixed area: a non-obtuse face
      holds ``1/8 sum_k cot_k |e_k|^2 (w_{k+1} + w_{k+2})`` with
      ``d cot_k`` from ``cot = u.v / |u x v|``; an obtuse face holds
      ``A_t sum_c s_c w_c`` (s = 1/2 at the obtuse corner, 1/4 elsewhere) with
      ``dA_t/dx_j = n_t x e_j / 2``. This is what makes the adhesion force
      (eq. 16) equal ``-grad E_ad`` to round-off.
    """
    g = compute_geometry(vertices, faces) if geom is None else geom
    p = vertices[faces]
    e = _edge_vectors(p)                                  # e_k opposite corner k
    u = jnp.roll(p, -1, axis=1) - p                       # x_{k+1} - x_k
    v = jnp.roll(p, -2, axis=1) - p                       # x_{k+2} - x_k
    dbl = 2.0 * g.face_area[:, None, None]                # 2 A_t
    n = g.face_normal[:, None, :]
    d2A = jnp.cross(jnp.broadcast_to(n, e.shape), e)      # d(2A)/dx_k, (F, 3, 3)
    c = g.cot[..., None]
    w = weights[faces]                                    # (F, 3)
    W = (jnp.roll(w, -1, axis=1) + jnp.roll(w, -2, axis=1))[..., None]
    L2 = jnp.sum(e * e, axis=-1, keepdims=True)
    t1 = W * L2 / 8.0
    t2 = W * c / 8.0
    to_self = t1 * (-(u + v) - c * d2A) / dbl
    to_next = t1 * (v - c * jnp.roll(d2A, -1, axis=1)) / dbl - 2.0 * t2 * e
    to_next2 = t1 * (u - c * jnp.roll(d2A, -2, axis=1)) / dbl + 2.0 * t2 * e
    vor = to_self + jnp.roll(to_next, 1, axis=1) + jnp.roll(to_next2, 2, axis=1)
    obtuse_corner = g.cot < 0.0
    share = jnp.where(obtuse_corner, 0.5, 0.25)
    ws = jnp.sum(share * w, axis=1)[:, None, None]
    obt = ws * 0.5 * d2A
    obtuse_face = jnp.any(obtuse_corner, axis=1)[:, None, None]
    per_corner = jnp.where(obtuse_face, obt, vor)
    return _scatter(per_corner, faces, vertices.shape[0])
