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
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "Geometry", "compute_geometry", "face_areas", "face_normals", "cotangents",
    "corner_angles", "vertex_areas", "vertex_normals", "mean_curvature_vector",
    "mean_curvature", "gaussian_curvature", "laplace_beltrami", "total_area",
    "enclosed_volume", "cot_laplacian_apply", "area_gradient", "volume_gradient",
    "safe_norm", "weighted_area_gradient", "dot_last", "atan2_nonnegative",
    "FaceData", "face_data", "scatter_face_columns", "cot_edge_terms", "GradientGeometry", "gradient_geometry", "edge_lengths",
    "mean_edge_length",
    "weighted_area_gradient_from_face_data", "check_mesh_arrays", "gradient_corner_columns",
    "face_volume_terms", "curvature_vector_from_sums", "corner_coordinates",
]


def dot_last(a, b):
    """``sum(a * b, axis=-1)``; for a last axis of 3 written out as two additions.

    XLA on CPU hands a reduction over a size-3 minor axis to a library kernel
    that took 90-200 us for a ``(10242, 3)`` array (icosphere level 5), more than
    the elementwise work around it; the written-out sum fuses with it.
    """
    if a.shape[-1] == 3:
        return _dot3(tuple(a[..., c] for c in range(3)), tuple(b[..., c] for c in range(3)))
    return jnp.sum(a * b, axis=-1)


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is finite (zero) at ``x = 0``."""
    if axis in (-1, x.ndim - 1) and x.shape[-1] == 3:
        sq = dot_last(x, x)
        sq = sq[..., None] if keepdims else sq
    else:
        sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _edge_vectors(p):
    """Edge vector opposite each corner, ``e_k = x_{k+2} - x_{k+1}`` (F, 3, 3).

    With corners (0, 1, 2) counter-clockwise, e_0 = x2 - x1, e_1 = x0 - x2,
    e_2 = x1 - x0, and the three sum to zero.
    """
    return jnp.roll(p, -2, axis=1) - jnp.roll(p, -1, axis=1)


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# atan(r) = sum_n (-1)^n r^(2n+1) / (2n+1) for |r| <= tan(pi/8): 22 terms leave a
# truncation error below 0.1716^22 / 45 ~ 3e-19 relative, far under round-off
_ATAN_TERMS = tuple((-1.0) ** k / (2 * k + 1) for k in range(22))
_TAN_PI_8 = 0.41421356237309503   # tan(pi/8); only the switch point, not a constant of the result


def atan2_nonnegative(y, x):
    """``atan2(y, x)`` for ``y >= 0``: an angle in [0, pi] (radians), jit-able.

    ``y``, ``x``: float arrays of one shape (``y = |u x v|``, ``x = u . v``
    for the angle between u and v); the result has that shape.

    The same value as ``jnp.arctan2`` to round-off (measured: at most 2 ulp,
    4.4e-16 rad, from libm's ``atan2`` over 61,440 random (y, x) spanning
    eight decades; tests/test_geometry.py checks 4 ulp), at about 1/5 of the
    cost of XLA's ``atan2`` on CPU, which was the largest single cost of
    `compute_geometry` (1.1 of 4.3 ms at icosphere level 5, jax 0.10).

    Exact reductions to ``t = min(|x|, y) / max(|x|, y)`` in [0, 1], then
    ``atan t = pi/4 + atan((t - 1)/(t + 1))`` above tan(pi/8), then the
    alternating Taylor series of atan on [-tan(pi/8), tan(pi/8)] (Horner).
    """
    ax = jnp.abs(x)
    small = (ax <= y) & (y > 0)                       # |cot| <= 1 (y = x = 0: atan2 gives 0)
    t = jnp.where(small, ax / jnp.where(small, y, 1.0), y / jnp.where(small | (ax == 0), 1.0, ax))
    big = t > _TAN_PI_8
    r = jnp.where(big, (t - 1.0) / (t + 1.0), t)
    z = r * r
    poly = _ATAN_TERMS[-1]
    for ck in _ATAN_TERMS[-2::-1]:
        poly = poly * z + ck
    a = r * poly + jnp.where(big, jnp.pi / 4, 0.0)    # atan(t), t in [0, 1]
    # |x| <= y: pi/2 - atan(x/y); x > y: atan(y/x); -x > y: pi - atan(y/|x|)
    return jnp.where(small, jnp.pi / 2 - jnp.where(x < 0, -a, a), jnp.where(x < 0, jnp.pi - a, a))


@dataclasses.dataclass(frozen=True)
class FaceData:
    """Per-face primitives of a mesh in structure-of-arrays form (`face_data`).

    Every leaf is an ``(F,)`` array; k indexes the three corners of a face
    (counter-clockwise from outside), c the three coordinates. Lengths are in
    the units of the vertices, angles in radians.

    Attributes:
      P: ``P[k][c]``, coordinate c of corner k (3 x 3 tuples of ``(F,)``).
      E: ``E[k][c]``, edge vector opposite corner k, ``e_k = x_{k+2} - x_{k+1}``
        (3 x 3 tuples of ``(F,)``).
      n: ``n[c]``, the unnormalised outward normal ``(x1 - x0) x (x2 - x0)``
        (3-tuple of ``(F,)``; |n| = 2 A_t).
      dbl: ``(F,)`` doubled face area ``|n| = 2 A_t`` (0 for a degenerate face).
      dots: ``dots[k] = u_k . v_k`` with ``u_k = x_{k+1} - x_k``,
        ``v_k = x_{k+2} - x_k`` (3-tuple of ``(F,)``).
      cot: ``cot[k]``, cotangent of the corner angle at k (3-tuple of ``(F,)``).
      ang: ``ang[k]``, corner angle at k in (0, pi) (3-tuple of ``(F,)``).
      l2: ``l2[k] = |e_k|^2``, squared length of the edge opposite k
        (3-tuple of ``(F,)``).

    Tuples of ``(F,)`` arrays instead of ``(F, 3, 3)`` blocks: XLA on CPU then
    works on contiguous per-face arrays, with no ``roll`` copies and no
    strided size-3 axes (with `atan2_nonnegative`, `compute_geometry` went from
    5.5 to 3.9 ms at icosphere level 5 on the shared 2-core CPU, paired).
    """

    P: tuple
    E: tuple
    n: tuple
    dbl: jax.Array
    dots: tuple
    cot: tuple
    ang: tuple
    l2: tuple


@jax.custom_jvp
def corner_coordinates(vertices, faces):
    """The coordinates of every face corner: ``P[k][c]`` ``(F,)`` is ``vertices[faces[:, k], c]``.

    Gathered as whole rows, ``vertices[faces]`` (the fused forces 0.89-0.98x at level 5 and
    0.86-1.00x at levels 4-6 against one gather per coordinate, paired; the same bits), with a
    tangent gathered coordinate by coordinate: its transpose (the reverse-mode gradient) is then
    one ``segment_sum`` per coordinate and corner, where the transpose of the row gather, a
    scatter of ``(F, 3, 3)`` rows, made the autodiff forces 1.7-2.1x slower on XLA's CPU
    (docs/performance.md). ``vertices (V, 3)``, ``faces (F, 3)`` int; jit-able.
    """
    g = vertices[faces]
    return tuple(tuple(g[:, k, c] for c in range(3)) for k in range(3))


@corner_coordinates.defjvp
def _corner_coordinates_jvp(primals, tangents):
    vertices, faces = primals
    dt = tangents[0].T
    return (corner_coordinates(vertices, faces),
            tuple(tuple(dt[c][faces[:, k]] for c in range(3)) for k in range(3)))


def face_data(vertices, faces) -> FaceData:
    """The per-face primitives `FaceData` of a mesh (jit-able).

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` int, counter-clockwise seen from outside.
    """
    check_mesh_arrays(vertices, faces, where="geometry.face_data")
    P = corner_coordinates(vertices, faces)                # P[k][c] (F,): coordinate c of corner k

    def sub(a, b):
        return tuple(a[c] - b[c] for c in range(3))

    E = tuple(sub(P[(k + 2) % 3], P[(k + 1) % 3]) for k in range(3))
    n = _cross3(sub(P[1], P[0]), sub(P[2], P[0]))
    sq = _dot3(n, n)
    pos = sq > 0
    dbl = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)   # safe_norm: 2 A_t
    # u_k . v_k with u_k = x_{k+1} - x_k, v_k = x_{k+2} - x_k (|u x v| = 2 A_t at every corner)
    dots = tuple(_dot3(sub(P[(k + 1) % 3], P[k]), sub(P[(k + 2) % 3], P[k])) for k in range(3))
    cot = tuple(d / dbl for d in dots)
    # corner angle in (0, pi): atan2(|u x v|, u.v)
    ang = tuple(atan2_nonnegative(dbl, d) for d in dots)
    l2 = tuple(_dot3(e, e) for e in E)
    # XLA on CPU fuses cheap producers (the angle series is only multiplies and
    # adds) into every consumer and recomputes them there: 4x per corner in the
    # scatter operand, 2 of 4.3 ms at level 5. A division is never duplicated,
    # so dividing by one = dbl/dbl (exactly 1.0 for every finite dbl > 0, so the
    # values are unchanged) makes XLA compute each angle once. (An
    # optimization_barrier does not survive XLA's CPU pipeline; measured.)
    one = jnp.where(pos, dbl / jnp.where(pos, dbl, 1.0), 1.0)
    ang = tuple(a / one for a in ang)
    return FaceData(P=P, E=E, n=n, dbl=dbl, dots=dots, cot=cot, ang=ang, l2=l2)


def face_volume_terms(fc: FaceData):
    """``(F,)`` six times the signed volume of the tetrahedron (origin, face): ``x_a . n_t`` with
    the unnormalised normal n_t of `FaceData` (volume; their sum over a closed mesh, divided by
    6, is `enclosed_volume`, whatever the origin)."""
    return _dot3(fc.P[0], fc.n)


def _volume_soa(fc: FaceData):
    """Enclosed volume ``sum_t x_a . n_t / 6`` with the unnormalised normal n_t.

    Equal to ``sum_t x_a . (x_b x x_c) / 6`` (the other terms of
    ``x_a . (x_b - x_a) x (x_c - x_a)`` vanish), but from the already
    computed normals: 5 flops a face inside the reduction instead of 14
    (the fused reduction was 170 us of 2.7 ms at icosphere level 5).
    """
    return jnp.sum(face_volume_terms(fc)) / 6.0


def _mixed_corner_soa(fc: FaceData):
    """Meyer et al. (2003) mixed area of each face corner, a 3-tuple of ``(F,)``.

    Non-obtuse face: Voronoi share ``(|e_j|^2 cot_j + |e_k|^2 cot_k) / 8`` for
    corner i with the other corners j, k (e_j is the edge opposite j). Obtuse
    face: half the face area to the obtuse corner, a quarter to the others.
    The three shares of any face sum to its area, so the A_i tile the surface.
    """
    area = 0.5 * fc.dbl
    w = tuple(fc.l2[k] * fc.cot[k] for k in range(3))
    obtuse_face = (fc.cot[0] < 0.0) | (fc.cot[1] < 0.0) | (fc.cot[2] < 0.0)
    out = []
    for k in range(3):
        vor = (w[(k + 1) % 3] + w[(k + 2) % 3]) / 8.0
        obt = jnp.where(fc.cot[k] < 0.0, 0.5, 0.25) * area
        out.append(jnp.where(obtuse_face, obt, vor))
    return tuple(out)


def scatter_face_columns(cols, faces, n_vertices):
    """Sum per-corner columns onto vertices: ``cols[j][k]`` is ``(F,)`` (column j, corner k).

    Args:
      cols: a sequence of columns, each a 3-tuple (one per corner) of ``(F,)``
        arrays, as `FaceData` holds them.
      faces: ``(F, 3)`` int; n_vertices: V.

    Returns ``(V, len(cols))``: one ``segment_sum`` per column over its three
    corners laid end to end, a contiguous ``(3F,)`` array. (One scatter of an
    interleaved ``(F, 3, ncol)`` stack was 1.4x slower for the whole force
    evaluation at icosphere level 5: XLA's CPU loop that builds the stack
    recomputes every fused producer for each of the ``3 ncol`` interleaved
    values of a face, and runs on one thread; measured with the XLA trace.)
    """
    idx = jnp.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    return jnp.stack([jax.ops.segment_sum(jnp.concatenate(col), idx, num_segments=n_vertices)
                      for col in cols], axis=-1)


def _face_parts(vertices, faces):
    """Per-face primitives shared by every quantity (stacked form of `face_data`)."""
    fc = face_data(vertices, faces)
    stk = lambda t: jnp.stack(t, axis=-1)  # noqa: E731
    p = jnp.stack([stk(pk) for pk in fc.P], axis=1)
    e = jnp.stack([stk(ek) for ek in fc.E], axis=1)
    return p, e, stk(fc.n), fc.dbl, stk(fc.cot), stk(fc.ang)


def face_areas(vertices, faces):
    """Face areas ``(F,)``. ``vertices (V, 3)``, ``faces (F, 3)`` int."""
    check_mesh_arrays(vertices, faces, where="geometry.face_areas")
    return 0.5 * _face_parts(vertices, faces)[3]


def face_normals(vertices, faces):
    """Unit outward face normals ``(F, 3)``."""
    check_mesh_arrays(vertices, faces, where="geometry.face_normals")
    _, _, n_raw, dbl, _, _ = _face_parts(vertices, faces)
    return n_raw / dbl[:, None]


def cotangents(vertices, faces):
    """Cotangent of the corner angle at each face corner, ``(F, 3)``."""
    check_mesh_arrays(vertices, faces, where="geometry.cotangents")
    return _face_parts(vertices, faces)[4]


def corner_angles(vertices, faces):
    """Corner angles in radians, ``(F, 3)`` (``atan2`` form: accurate near 0 and pi)."""
    check_mesh_arrays(vertices, faces, where="geometry.corner_angles")
    return _face_parts(vertices, faces)[5]


def _scatter(values, faces, n_vertices):
    """Sum per-corner values ``(F, 3, ...)`` onto vertices ``(V, ...)``."""
    flat = values.reshape((-1,) + values.shape[2:])
    return jax.ops.segment_sum(flat, faces.reshape(-1), num_segments=n_vertices)


def cot_edge_terms(cot, g):
    """Per-corner terms of ``sum_j (cot a_ij + cot b_ij)(g_i - g_j)`` (jit-able).

    ``cot``: 3-tuple of ``(F,)`` corner cotangents; ``g``: 3-tuple of the
    corner values ``(F,)`` or ``(F, k)``. The edge from corner k to k+1 is
    opposite corner k+2 (weight cot_{k+2}), the edge to k+2 is opposite k+1.
    Summing the result onto the corners' vertices (`scatter_face_columns`)
    gives the cotangent sum; returns a 3-tuple shaped like ``g``.
    """
    def w(c, ref):
        return c.reshape(c.shape + (1,) * (ref.ndim - 1))
    return tuple(w(cot[(k + 2) % 3], g[k]) * (g[k] - g[(k + 1) % 3])
                 + w(cot[(k + 1) % 3], g[k]) * (g[k] - g[(k + 2) % 3]) for k in range(3))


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


def _laplacian_columns(fc: FaceData):
    """Per-corner columns of ``sum_j (cot a + cot b)(x_i - x_j)``, one 3-tuple per coordinate:
    the edge to corner k+1 is opposite corner k+2 (weight cot_{k+2}), the edge to k+2 opposite k+1."""
    return [cot_edge_terms(fc.cot, tuple(fc.P[k][c] for k in range(3))) for c in range(3)]


def curvature_vector_from_sums(lap_sum, A_i):
    """``K_i = sum_j (cot a + cot b)(x_i - x_j) / (2 A_i)`` from the scattered Laplacian ``(n, 3)``
    and the mixed areas ``(n,)`` (the columns of `gradient_corner_columns`, summed per vertex)."""
    return lap_sum / (2.0 * A_i[:, None])


def gradient_corner_columns(fc: FaceData) -> list:
    """The per-corner columns whose sums over each vertex's corners give its mixed area and its
    cotangent-Laplacian sum: ``[A, L_x, L_y, L_z]``, each a 3-tuple (one per corner) of ``(F,)``.

    Scattered onto the vertices (`scatter_face_columns`) column 0 is the Meyer mixed area A_i and
    columns 1-3 are ``sum_j (cot a_ij + cot b_ij)(x_i - x_j)``, from which
    ``K_i = L_i / (2 A_i)`` (`curvature_vector_from_sums`): what `gradient_geometry` (and so
    the bending energy of the autodiff forces) is built on. A corner's values depend on its face
    alone, so the sums of a vertex change only where its faces change (`flips`: an edge flip)."""
    return [_mixed_corner_soa(fc), *_laplacian_columns(fc)]


def compute_geometry(vertices, faces) -> Geometry:
    """Every per-step geometric quantity, computed once (see `Geometry`).

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` int32, counter-clockwise seen from outside.
    """
    check_mesh_arrays(vertices, faces, where="geometry.compute_geometry")
    nv = vertices.shape[0]
    fc = face_data(vertices, faces)
    cot, ang = fc.cot, fc.ang
    corner_area = _mixed_corner_soa(fc)
    n_t = tuple(fc.n[c] / fc.dbl for c in range(3))
    lap = _laplacian_columns(fc)
    # one scatter for every per-corner scalar and vector we need
    cols = [corner_area,                                          # 0: A_i
            ang,                                                  # 1: sum of angles
            *[[ang[k] * n_t[c] for k in range(3)] for c in range(3)],   # 2:5 angle-weighted normal
            *lap]                                                 # 5:8 cot-Laplacian of x
    vs = scatter_face_columns(cols, faces, nv)
    A_i = vs[:, 0]
    angle_sum = vs[:, 1]
    n_i = vs[:, 2:5]
    n_i = n_i / safe_norm(n_i, keepdims=True)
    K = curvature_vector_from_sums(vs[:, 5:8], A_i)
    kn = dot_last(K, n_i)
    H = 0.5 * jnp.sign(kn) * safe_norm(K)
    defect = 2.0 * jnp.pi - angle_sum
    G = defect / A_i
    area_t = 0.5 * fc.dbl
    volume = _volume_soa(fc)
    stk = lambda t: jnp.stack(t, axis=-1)  # noqa: E731
    return Geometry(face_area=area_t, face_normal=stk(n_t), cot=stk(cot), angle=stk(ang),
                    corner_area=stk(corner_area), vertex_area=A_i, vertex_normal=n_i,
                    K=K, H=H, G=G, angle_defect=defect, area=jnp.sum(area_t),
                    volume=volume)


class GradientGeometry(NamedTuple):
    """The part of `Geometry` the energies need, and nothing else (`gradient_geometry`).

    face_area ``(F,)``, vertex_area ``(V,)`` (mixed), K ``(V, 3)`` (``2 H_i n_i``), area and
    volume (scalars): the `Geometry` values of the same names, bit for bit.
    """

    face_area: jax.Array
    vertex_area: jax.Array
    K: jax.Array
    area: jax.Array
    volume: jax.Array


def gradient_geometry(vertices, faces) -> GradientGeometry:
    """`GradientGeometry` of a mesh: no normals, angles or signs, so that the reverse-mode
    gradient of an energy built on it is about three times cheaper than through
    `compute_geometry` (`energies.bending_for_gradient`, the ``"autodiff"`` forces)."""
    check_mesh_arrays(vertices, faces, where="geometry.gradient_geometry")
    fc = face_data(vertices, faces)
    vs = scatter_face_columns(gradient_corner_columns(fc), faces, vertices.shape[0])
    A_i = vs[:, 0]
    area_t = 0.5 * fc.dbl
    return GradientGeometry(face_area=area_t, vertex_area=A_i, K=curvature_vector_from_sums(vs[:, 1:4], A_i),
                            area=jnp.sum(area_t), volume=_volume_soa(fc))


def edge_lengths(vertices, faces):
    """``(3, F)`` the lengths of the face edges (each interior edge twice: once in each face)."""
    check_mesh_arrays(vertices, faces, where="geometry.edge_lengths")
    return jnp.sqrt(jnp.stack(face_data(vertices, faces).l2))


def mean_edge_length(vertices, faces):
    """Mean length of the ``3F`` face edges (each interior edge counted twice: the same mean)."""
    check_mesh_arrays(vertices, faces, where="geometry.mean_edge_length")
    return jnp.mean(edge_lengths(vertices, faces))


def vertex_areas(vertices, faces):
    """Meyer mixed vertex areas ``(V,)``; ``sum(A_i) == total_area`` exactly."""
    check_mesh_arrays(vertices, faces, where="geometry.vertex_areas")
    return scatter_face_columns([_mixed_corner_soa(face_data(vertices, faces))], faces, vertices.shape[0])[:, 0]


def vertex_normals(vertices, faces):
    """Angle-weighted unit vertex normals ``(V, 3)`` (outward)."""
    check_mesh_arrays(vertices, faces, where="geometry.vertex_normals")
    return compute_geometry(vertices, faces).vertex_normal


def mean_curvature_vector(vertices, faces):
    """``K_i = 1/(2 A_i) sum_j (cot a_ij + cot b_ij)(x_i - x_j)``, ``(V, 3)``; |K| = 2|H|."""
    check_mesh_arrays(vertices, faces, where="geometry.mean_curvature_vector")
    return compute_geometry(vertices, faces).K


def mean_curvature(vertices, faces):
    """Signed mean curvature ``H_i = sign(K_i . n_i)|K_i|/2``, ``(V,)``; +1/R on a sphere."""
    check_mesh_arrays(vertices, faces, where="geometry.mean_curvature")
    return compute_geometry(vertices, faces).H


def gaussian_curvature(vertices, faces):
    """Angle-defect Gaussian curvature ``G_i = (2 pi - sum theta)/A_i``, ``(V,)`` (eq. 7)."""
    check_mesh_arrays(vertices, faces, where="geometry.gaussian_curvature")
    return compute_geometry(vertices, faces).G


def total_area(vertices, faces):
    """Total surface area (scalar)."""
    check_mesh_arrays(vertices, faces, where="geometry.total_area")
    return jnp.sum(face_areas(vertices, faces))


def enclosed_volume(vertices, faces):
    """Enclosed volume ``sum_t x_a . (x_b x x_c) / 6`` (positive for outward faces)."""
    check_mesh_arrays(vertices, faces, where="geometry.enclosed_volume")
    return _volume_soa(face_data(vertices, faces))


def cot_laplacian_apply(field, faces, cot):
    """``sum_j (cot a_ij + cot b_ij)(f_j - f_i)`` for a vertex field ``(V, ...)``.

    Unnormalised cotangent Laplacian (no division by the vertex area), with
    ``cot (F, 3)`` from the `Geometry`.
    """
    terms = cot_edge_terms(tuple(cot[:, k] for k in range(3)), tuple(field[faces[:, k]] for k in range(3)))
    return -_scatter(jnp.stack(terms, axis=1), faces, field.shape[0])


def laplace_beltrami(field, vertices, faces, geom: Geometry | None = None):
    """Laplace–Beltrami ``(Lap f)_i = 1/(2A_i) sum_j (cot a+cot b)(f_j - f_i)``.

    Args:
      field: ``(V,)`` or ``(V, k)`` vertex values.
      vertices, faces: the mesh.
      geom: an already computed `Geometry` of the same mesh (optional).

    Constants are annihilated exactly (each edge term is f_j - f_i).
    """
    check_mesh_arrays(vertices, faces, where="geometry.laplace_beltrami")
    g = compute_geometry(vertices, faces) if geom is None else geom
    lap = cot_laplacian_apply(field, faces, g.cot)
    a = g.vertex_area.reshape((-1,) + (1,) * (lap.ndim - 1))
    return lap / (2.0 * a)


def area_gradient(vertices, faces, geom: Geometry | None = None):
    """``dA/dx_i = 1/2 sum_j (cot a_ij + cot b_ij)(x_i - x_j)`` (eq. 11), ``(V, 3)``.

    Exact gradient of the total area of the triangle mesh.
    """
    check_mesh_arrays(vertices, faces, where="geometry.area_gradient")
    g = compute_geometry(vertices, faces) if geom is None else geom
    return g.K * g.vertex_area[:, None]


def volume_gradient(vertices, faces, geom: Geometry | None = None):
    """``dV/dx_i = 1/3 sum_t A_t n_t`` over faces t around i (eq. 13), ``(V, 3)``.

    Exact gradient of `enclosed_volume`.
    """
    check_mesh_arrays(vertices, faces, where="geometry.volume_gradient")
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
    check_mesh_arrays(vertices, faces, where="geometry.weighted_area_gradient")
    del geom  # everything it would give is recomputed (and shared under jit by XLA's CSE)
    fc = face_data(vertices, faces)
    wc = tuple(weights[faces[:, k]] for k in range(3))
    return scatter_face_columns(weighted_area_gradient_from_face_data(fc, wc), faces, vertices.shape[0])


def weighted_area_gradient_from_face_data(fc: FaceData, w):
    """Per-corner terms of `weighted_area_gradient`: ``out[c][k]`` ``(F,)`` (jit-able).

    Args:
      fc: the mesh's `face_data`.
      w: the weights at the three corners, a 3-tuple of ``(F,)``.

    Returns:
      3 columns (coordinate c) of 3 corners (k) of ``(F,)`` arrays; summing
      them onto the corners' vertices (`scatter_face_columns`) gives
      ``d/dx sum_i w_i A_i``, ``(V, 3)``.
    """
    E, cot, dbl = fc.E, fc.cot, fc.dbl
    # Non-obtuse face: the face term S = 1/8 sum_k cot_k |e_k|^2 W_k
    # (W_k = w_{k+1} + w_{k+2}) has, with d cot_k from cot = u.v / |u x v|
    # and d(2A)/dx_j = n x e_j,
    #   dS/dx_j = sum_m a_jm e_m - B n x e_j,  a_jj = alpha_{j+1} - alpha_{j+2},
    #   a_j,j+1 = alpha_j + gamma_{j+1},  a_j,j+2 = -(alpha_j + gamma_{j+2}),
    # alpha_k = W_k |e_k|^2 / (8 * 2A), gamma_k = W_k cot_k / 4,
    # B = sum_k alpha_k cot_k. Obtuse face: S = A sum_c s_c w_c (s = 1/2 at the
    # obtuse corner, 1/4 elsewhere), dS/dx_j = (sum_c s_c w_c / 2) n x e_j.
    W = tuple(w[(k + 1) % 3] + w[(k + 2) % 3] for k in range(3))
    t1 = tuple(W[k] * fc.l2[k] / 8.0 for k in range(3))
    alpha = tuple(t1[k] / dbl for k in range(3))
    gamma = tuple(2.0 * (W[k] * cot[k] / 8.0) for k in range(3))
    obtuse = tuple(cot[k] < 0.0 for k in range(3))
    obtuse_face = obtuse[0] | obtuse[1] | obtuse[2]
    ws = sum(jnp.where(obtuse[k], 0.5, 0.25) * w[k] for k in range(3))
    B = (t1[0] * cot[0] + t1[1] * cot[1] + t1[2] * cot[2]) / dbl
    # coefficient of the unnormalised n_raw x e_j (n = n_raw / dbl)
    D = jnp.where(obtuse_face, 0.5 * ws, -B) / dbl
    out = [[None] * 3 for _ in range(3)]
    for j in range(3):
        j1, j2 = (j + 1) % 3, (j + 2) % 3
        a = {j: alpha[j1] - alpha[j2], j1: alpha[j] + gamma[j1], j2: -(alpha[j] + gamma[j2])}
        a = {m: jnp.where(obtuse_face, 0.0, v) for m, v in a.items()}
        nxe = _cross3(fc.n, E[j])
        for c in range(3):
            out[c][j] = a[0] * E[0][c] + a[1] * E[1][c] + a[2] * E[2][c] + D * nxe[c]
    return out


# --------------------------------------------------------------------------
# argument checks (trace time: shapes and dtypes only)

_FORMS = {"vertices": ((None, 3), "floating", "(V, 3)"), "faces": ((None, 3), "integer", "(F, 3)"),
          "center": ((3,), "floating", "(3,)"), "centers": ((None, 3), "floating", "(P, 3)")}


def _check_array(a, name: str, where: str) -> None:
    shape_form, kind, text = _FORMS[name]
    pre = f"{where}: " if where else ""
    if not (hasattr(a, "shape") and hasattr(a, "dtype")):
        raise ValueError(f"{pre}{name} must be a {text} {kind} array, got a {type(a).__name__} (no shape or dtype). "
                         f"Fix: pass jnp.asarray({name}{', jnp.int32' if kind == 'integer' else ''})")
    shape = tuple(a.shape)
    if len(shape) != len(shape_form) or any(f is not None and n != f for n, f in zip(shape, shape_form)):
        transposed = len(shape) == 2 == len(shape_form) and shape[0] == 3
        fix = f"; if it is transposed, pass {name}.T" if transposed else f". Fix: pass {name} as {text}"
        raise ValueError(f"{pre}{name} must have shape {text}, got shape {shape}{fix}")
    if not jnp.issubdtype(a.dtype, jnp.floating if kind == "floating" else jnp.integer):
        fix = f"{name}.astype(jnp.int32)" if kind == "integer" else f"jnp.asarray({name}, float)"
        raise ValueError(f"{pre}{name} must be {'an integer' if kind == 'integer' else 'a floating'} array, got dtype "
                         f"{a.dtype}. Fix: pass {fix}")


def check_mesh_arrays(vertices=None, faces=None, *, center=None, centers=None, geom=None, where: str = "") -> None:
    """Refuse mesh arguments of the wrong shape or dtype, before they reach the numerics.

    Only ``.shape``, ``.dtype`` and types are looked at, so under ``jit`` the check runs once,
    at trace time, and costs nothing in the compiled kernel (a traced array has a static
    shape and dtype). Arguments left None are not checked.

    Args:
      vertices: ``(V, 3)`` floating positions.
      faces: ``(F, 3)`` integer vertex indices (their range is not checked: values are not
        known at trace time).
      center: a particle centre ``(3,)``, floating; centers: ``(P, 3)``, floating.
      geom: a `Geometry` or `GradientGeometry`.
      where: the function's name, for the message.

    Raises:
      ValueError: naming the argument, what it must be, what it is and the fix (a ``(V, 2)``
        array, float faces, a Python list).
    """
    for name, a in (("vertices", vertices), ("faces", faces), ("center", center), ("centers", centers)):
        if a is not None:
            _check_array(a, name, where)
    if geom is not None and not isinstance(geom, (Geometry, GradientGeometry)):
        pre = f"{where}: " if where else ""
        raise ValueError(f"{pre}geom must be the Geometry of the mesh, got an object of type {type(geom).__name__}. "
                         f"Fix: pass compute_geometry(vertices, faces)")
