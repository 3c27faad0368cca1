"""Host-side mesh regularisation: equiangulation (edge flips) and vertex averaging.

Between jitted blocks of overdamped dynamics (SPEC §1, paper eq. 18) the host
keeps the triangulation healthy, as the paper does:

* **equiangulation** (a.k.a. T2 bond flipping): an edge ``a-b`` shared by the
  triangles ``(a, b, c)`` and ``(b, a, d)`` is replaced by ``c-d`` when the
  two corner angles opposite it sum to more than pi (the Delaunay criterion);
* **vertex averaging**: each vertex moves towards the area-weighted mean of the
  centroids of its incident faces;
* **redistribution** (`redistribute`): where the membrane has been stretched over a particle
  faster than the averaging, one ring at a time, can even it out, the vertices flow along the
  surface to an even density in a few global (Poisson) steps;
* **grading** (`Grading`, `grade`): a vertex density that is higher near the particles, kept by
  the averaging and the redistribution when they are given it.

Neither operation changes the number of vertices or faces, so the batched
arrays of an umbrella run keep their shapes (only the contents of ``faces``
change, window by window).

Everything here is plain numpy, vectorised over edges and vertices (the only
Python loops run over flip passes and over windows). This module never
imports jax: the jitted side must not depend on the host side (STYLE.md).

Conventions (SPEC §1): ``vertices`` is ``(V, 3)`` float, ``faces`` ``(F, 3)``
int32, counter-clockwise seen from outside (outward normals). Lengths are in
the units of ``vertices`` (R_v = 1 in the paper's scenes); angles in radians
unless a name ends in ``_deg``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .host_geometry import (check_faces, check_vertices, closest_points_on_mesh, cross_rows, enclosed_volume, norm_rows,
                            total_area)

__all__ = [
    "EdgeTopology",
    "edge_topology",
    "flip_edges",
    "disjoint_flip_candidates",
    "corner_angles",
    "opposite_angle_sums",
    "non_delaunay_edges",
    "equiangulate",
    "vertex_averaging",
    "vertex_area_spread",
    "cotan_laplacian",
    "redistribute",
    "Grading",
    "grade",
    "fold_region",
    "mesh_quality",
    "regularize",
    "regularize_batch",
]

#: Default slack on the Delaunay test ``alpha + beta > pi + DELAUNAY_TOL``: an
#: edge of a (nearly) cocircular quad is left alone instead of flip-flopping.
DELAUNAY_TOL = 1e-9

#: A triangle whose doubled area is below this fraction of its squared longest
#: edge (~ the sine of its smallest angle) counts as degenerate for a flip.
DEGENERATE_TOL = 1e-10


# --------------------------------------------------------------------------
# Connectivity


@dataclasses.dataclass(frozen=True)
class EdgeTopology:
    """Per-edge connectivity of a closed, oriented, edge-manifold mesh.

    For edge ``e`` with endpoints ``(a, b) = edges[e]`` (always ``a < b``) and
    opposite vertices ``(c, d) = opposite[e]``, the incident faces are

    * ``faces[e, 0]``: the face that traverses ``a -> b``; its corners are
      ``(a, b, c)`` up to rotation (counter-clockwise from outside);
    * ``faces[e, 1]``: the face that traverses ``b -> a``, i.e. ``(b, a, d)``.

    Flipping ``e`` replaces those two faces with ``(a, d, c)`` and ``(d, b, c)``,
    which keeps the outward orientation (the quad boundary is a->d->b->c->a).

    Attributes:
      edges: ``(E, 2)`` int64 endpoints ``(a, b)``, ``a < b``; rows sorted
        lexicographically (the same order as `jaxvesicle.mesh.edges_of`).
      opposite: ``(E, 2)`` int64 opposite vertices ``(c, d)``.
      faces: ``(E, 2)`` int64 incident face indices as described above.
      face_edges: ``(F, 3)`` int64, the edge id of the side ``(f[i], f[i+1])``
        of each face.
      n_vertices: V.
    """

    edges: np.ndarray
    opposite: np.ndarray
    faces: np.ndarray
    face_edges: np.ndarray
    n_vertices: int

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def degrees(self) -> np.ndarray:
        """``(V,)`` number of edges at each vertex."""
        return np.bincount(self.edges.reshape(-1), minlength=self.n_vertices)


def edge_topology(faces, n_vertices: int | None = None) -> EdgeTopology:
    """Edges of a closed oriented mesh with their opposite vertices and faces.

    Args:
      faces: ``(F, 3)`` integer array, counter-clockwise seen from outside.
      n_vertices: V (default ``faces.max() + 1``).

    Returns:
      an `EdgeTopology` with ``E = 3F/2`` edges.

    Raises:
      ValueError: if some directed edge has no opposite twin (an open mesh) or
        appears twice (non-manifold or inconsistently oriented); run
        `jaxvesicle.mesh.validate_mesh` for a full diagnosis.
    """
    f = check_faces(faces, n_vertices)
    nv = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    nf = f.shape[0]
    src = f.reshape(-1)                       # half-edge h = 3*face + i: f[i] -> f[i+1]
    dst = f[:, [1, 2, 0]].reshape(-1)
    opp = f[:, [2, 0, 1]].reshape(-1)         # the corner opposite that side
    # One sort of the undirected keys: on a closed oriented mesh they come in pairs, a half-edge
    # a -> b (a < b) beside its twin b -> a, and the pairs are then in the (a, b) order of the edges.
    # Anything else (an odd count, a key three times, a pair of one direction) is a defect that
    # `_edge_topology_defect` names.
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    ukey = lo * nv + hi
    order = np.argsort(ukey)
    h0, h1 = order[0::2], order[1::2]
    if (order.size % 2 or (src == dst).any() or (ukey[h0] != ukey[h1]).any()
            or (ukey[h1[:-1]] == ukey[h0[1:]]).any() or ((src[h0] < dst[h0]) == (src[h1] < dst[h1])).any()):
        _edge_topology_defect(src, dst, nv)
    first_fwd = src[h0] < dst[h0]
    fwd, twin = np.where(first_fwd, h0, h1), np.where(first_fwd, h1, h0)
    edges = np.stack([src[fwd], dst[fwd]], axis=1)
    opposite = np.stack([opp[fwd], opp[twin]], axis=1)
    efaces = np.stack([fwd // 3, twin // 3], axis=1)
    half_edge_id = np.empty(3 * nf, dtype=np.int64)
    half_edge_id[fwd] = np.arange(fwd.size)
    half_edge_id[twin] = np.arange(fwd.size)
    return EdgeTopology(edges, opposite, efaces, half_edge_id.reshape(nf, 3), nv)


def _edge_topology_defect(src, dst, nv):
    """Raise the ValueError that names why the half-edges ``src -> dst`` are not a closed oriented mesh."""
    key = src * nv + dst
    order = np.argsort(key, kind="stable")
    skey = key[order]
    if skey.size > 1 and (skey[1:] == skey[:-1]).any():
        k = int(skey[1:][skey[1:] == skey[:-1]][0])
        raise ValueError(f"directed edge {[k // nv, k % nv]} appears in two faces: the mesh is "
                         "non-manifold or inconsistently oriented")
    fwd = np.flatnonzero(src < dst)
    twin_key = dst[fwd] * nv + src[fwd]
    pos = np.clip(np.searchsorted(skey, twin_key), 0, skey.size - 1)
    found = skey[pos] == twin_key
    if not found.all():
        i = fwd[np.argmax(~found)]
        raise ValueError(f"edge {[int(src[i]), int(dst[i])]} has no opposite face: the mesh is "
                         "open (or inconsistently oriented); close it before remeshing")
    if (src == dst).any():
        i = int(np.argmax(src == dst))
        raise ValueError(f"face {i // 3} repeats vertex {int(src[i])}: a degenerate face")
    raise ValueError("mesh is not closed: every edge must belong to exactly two faces")


def flip_edges(faces, edges, *, topology: EdgeTopology | None = None, strict: bool = True):
    """Flip a set of edges (purely combinatorial: no geometric test).

    Edges are taken in the given order of priority. A flip is admissible when
    (i) no higher-priority flip in the set shares one of its two faces,
    (ii) the new edge ``c-d`` does not exist yet and is not created by a
    higher-priority flip, and (iii) the endpoints ``a, b`` have degree >= 4,
    so that they keep degree >= 3 (also after several flips in one call, see
    `_admissible`). These keep the mesh closed, manifold, oriented and free of
    duplicate edges.

    Args:
      faces: ``(F, 3)`` integer array (counter-clockwise from outside).
      edges: ``(k,)`` edge ids into ``topology`` (default
        ``edge_topology(faces)``), highest priority first.
      topology: the `EdgeTopology` of ``faces``, if already computed.
      strict: if True, raise ValueError when any given edge is inadmissible;
        if False, flip the admissible ones and skip the rest.

    Returns:
      ``(new_faces, flipped)``: ``(F, 3)`` int32 faces and the ids of the
      edges that were flipped (ids refer to the old ``topology``).
    """
    f = check_faces(faces)
    topo = edge_topology(f) if topology is None else topology
    ids = np.asarray(edges, dtype=np.int64).reshape(-1)
    if ids.size and (ids.min() < 0 or ids.max() >= topo.n_edges):
        raise ValueError(f"edge ids must lie in [0, {topo.n_edges}), got min {int(ids.min())}, "
                         f"max {int(ids.max())}")
    accept = _admissible(topo, ids)
    if strict and not accept.all():
        bad = ids[~accept]
        raise ValueError(f"{bad.size} of {ids.size} edges cannot be flipped together (shared "
                         f"face, duplicate edge or a vertex left with degree < 3), e.g. edge "
                         f"{int(bad[0])} {topo.edges[bad[0]].tolist()}; pass strict=False to skip them")
    sel = ids[accept]
    new = f.copy()
    a, b = topo.edges[sel, 0], topo.edges[sel, 1]
    c, d = topo.opposite[sel, 0], topo.opposite[sel, 1]
    new[topo.faces[sel, 0]] = np.stack([a, d, c], axis=1)
    new[topo.faces[sel, 1]] = np.stack([d, b, c], axis=1)
    return new.astype(np.int32), sel


def _admissible(topo: EdgeTopology, ids: np.ndarray) -> np.ndarray:
    """Boolean mask over ``ids`` (priority order) of flips that can be done together."""
    k = ids.size
    if k == 0:
        return np.zeros(0, dtype=bool)
    nv = topo.n_vertices
    nf = topo.face_edges.shape[0]
    rank = np.arange(k)
    # A repeated id keeps only its first (highest-priority) occurrence.
    _, first = np.unique(ids, return_index=True)
    ok = np.zeros(k, dtype=bool)
    ok[first] = True
    a, b = topo.edges[ids, 0], topo.edges[ids, 1]
    c, d = topo.opposite[ids, 0], topo.opposite[ids, 1]
    ok &= c != d
    # (ii) the new edge must not exist already.
    lo, hi = np.minimum(c, d), np.maximum(c, d)
    new_key = lo * nv + hi
    old_key = topo.edges[:, 0] * nv + topo.edges[:, 1]   # sorted (edges are lexsorted)
    pos = np.clip(np.searchsorted(old_key, new_key), 0, old_key.size - 1)
    ok &= old_key[pos] != new_key
    # (iii) endpoints must start with degree >= 4. (Implied by (ii): the link
    # of a degree-3 vertex is a triangle, so its flips would duplicate an
    # edge; kept as the explicit statement of the rule.)
    deg = topo.degrees()
    ok &= (deg[a] >= 4) & (deg[b] >= 4)
    # (i) independence: an edge wins a face if it has the best rank on it.
    f0, f1 = topo.faces[ids, 0], topo.faces[ids, 1]
    best = np.full(nf, k, dtype=np.int64)
    np.minimum.at(best, f0[ok], rank[ok])
    np.minimum.at(best, f1[ok], rank[ok])
    ok &= (best[f0] == rank) & (best[f1] == rank)
    # (ii') two flips must not create the same edge: keep the best-ranked one.
    idx = np.flatnonzero(ok)
    _, first = np.unique(new_key[idx], return_index=True)
    keep = np.zeros(k, dtype=bool)
    keep[idx[first]] = True
    ok &= keep
    # Degrees need no joint check: the flips removing edges at a vertex of
    # degree n use disjoint pairs of its n faces, so at most n // 2 of them
    # are taken, leaving ceil(n / 2) >= 3 edges for n >= 5; at a degree-4
    # vertex two such flips would create the same edge, refused above.
    return ok


def disjoint_flip_candidates(topology: EdgeTopology, proposals):
    """The candidates of one Metropolis flip sub-sweep: proposals whose quads share no vertex.

    Walks the proposed edge ids in order and *selects* an edge when its quad, the vertex set
    ``{a, b, c, d}`` of its two faces, shares no vertex with the quad of an edge selected before
    it; then keeps the selected edges whose flip is combinatorially admissible (`flip_edges`'
    rules: a and b of degree >= 4, the new edge c-d not an edge yet). A selected edge that is not
    admissible still blocks the later ones: the selection depends on the quads' vertex sets alone,
    which is what makes it the same before and after any of the kept flips
    (`engine.metropolis_flip_sweep` gives the argument).

    Args:
      topology: the `EdgeTopology` of the mesh.
      proposals: ``(m,)`` int edge ids into ``topology``, in proposal order (repeats allowed).

    Returns:
      ``(kept, n_selected)``: ``(k,)`` int64, the ids of the kept edges in proposal order
      (their quads vertex-disjoint, so their flips can be made together in any subset), and the
      number of selected edges (kept or not).
    """
    props = np.asarray(proposals, dtype=np.int64).reshape(-1)
    if props.size and (props.min() < 0 or props.max() >= topology.n_edges):
        raise ValueError(f"edge ids must lie in [0, {topology.n_edges}), got min {int(props.min())}, "
                         f"max {int(props.max())}")
    quads = np.concatenate([topology.edges[props], topology.opposite[props]], axis=1).tolist()
    used = bytearray(topology.n_vertices)
    sel = []
    for j, (a, b, c, d) in enumerate(quads):
        if used[a] or used[b] or used[c] or used[d]:
            continue
        used[a] = used[b] = used[c] = used[d] = 1
        sel.append(j)
    ids = props[np.asarray(sel, dtype=np.int64)]
    # flip_edges' test; on vertex-disjoint quads its joint conditions (one flip a face, distinct
    # new edges) hold, and what it checks is each flip alone
    ok = _admissible(topology, ids)
    return ids[ok], len(sel)


# --------------------------------------------------------------------------
# Geometry helpers (float64 numpy)


def _angle(u, w):
    """Angle between row vectors ``u`` and ``w`` (robust atan2 form)."""
    return np.arctan2(norm_rows(cross_rows(u, w)), np.einsum("ij,ij->i", u, w))


def corner_angles(vertices, faces) -> np.ndarray:
    """``(F, 3)`` interior angle at each corner of each face, radians (float64 numpy).

    ``vertices (V, 3)`` float, ``faces (F, 3)`` int; the host twin of
    `geometry.corner_angles` (``atan2`` form, accurate near 0 and pi).
    """
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.stack([_angle(p1 - p0, p2 - p0), _angle(p2 - p1, p0 - p1),
                     _angle(p0 - p2, p1 - p2)], axis=1)


def opposite_angle_sums(vertices, faces, *, topology: EdgeTopology | None = None) -> np.ndarray:
    """``(E,)`` sum of the two corner angles opposite each edge (radians).

    An edge is locally Delaunay when this sum is <= pi. Edge order is that of
    ``topology`` (default ``edge_topology(faces)``).
    """
    v = np.asarray(check_vertices(vertices), dtype=np.float64)
    topo = edge_topology(faces, v.shape[0]) if topology is None else topology
    a, b = v[topo.edges[:, 0]], v[topo.edges[:, 1]]
    c, d = v[topo.opposite[:, 0]], v[topo.opposite[:, 1]]
    return _angle(a - c, b - c) + _angle(a - d, b - d)


def non_delaunay_edges(vertices, faces, *, tol: float = DELAUNAY_TOL,
                       topology: EdgeTopology | None = None) -> np.ndarray:
    """``(E,)`` bool: edges whose opposite angles sum to more than ``pi + tol``."""
    return opposite_angle_sums(vertices, faces, topology=topology) > np.pi + tol


def _flip_is_sound(v, topo, ids, degenerate_tol):
    """``(k,)`` bool: geometric admissibility of flipping the edges ``ids``.

    A flip is refused if either new triangle is degenerate, or if either new
    normal points against either old normal (a fold).
    """
    a, b = v[topo.edges[ids, 0]], v[topo.edges[ids, 1]]
    c, d = v[topo.opposite[ids, 0]], v[topo.opposite[ids, 1]]
    n_old0 = cross_rows(b - a, c - a)          # (a, b, c)
    n_old1 = cross_rows(a - b, d - b)          # (b, a, d)
    n_new0 = cross_rows(d - a, c - a)          # (a, d, c)
    n_new1 = cross_rows(b - d, c - d)          # (d, b, c)
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    ok = ((dot(n_new0, n_old0) > 0) & (dot(n_new0, n_old1) > 0)
          & (dot(n_new1, n_old0) > 0) & (dot(n_new1, n_old1) > 0))
    l2 = lambda x: dot(x, x)  # noqa: E731
    cd2 = l2(c - d)
    longest0 = np.maximum(np.maximum(l2(d - a), l2(c - a)), cd2)
    longest1 = np.maximum(np.maximum(l2(b - d), l2(c - b)), cd2)
    # (A Delaunay-violating flip cannot produce a degenerate triangle: if a
    # lay on c-d, the quad's angle at a would be pi and the angles at c and d
    # would sum to less than pi. The test guards against round-off.)
    ok &= norm_rows(n_new0) > degenerate_tol * longest0
    ok &= norm_rows(n_new1) > degenerate_tol * longest1
    return ok


# --------------------------------------------------------------------------
# Equiangulation


def equiangulate(vertices, faces, *, max_passes: int = 50, tol: float = DELAUNAY_TOL,
                 degenerate_tol: float = DEGENERATE_TOL, return_info: bool = False):
    """Delaunay edge flips ("equiangulation", T2 bond flips) until none is left.

    Each pass computes, for every edge ``a-b`` with opposite corners ``c`` and
    ``d``, the violation ``(angle at c) + (angle at d) - pi``. Candidates are
    edges with violation > ``tol`` whose flip is geometrically sound (neither
    new triangle degenerate; no new normal pointing against an old one, i.e.
    no fold). The new edge is then always Delaunay, so no edge flips back and
    forth: the four corner angles of the quad ``a, d, b, c`` sum to at most
    2 pi (equality for a planar quad), hence the angles at ``a`` and ``b``
    opposite ``c-d`` sum to less than pi. Among the candidates an
    independent set is flipped: an edge is flipped when its violation is the
    largest (ties: lowest edge id) of all candidates touching either of its
    faces, and when the combinatorial rules of `flip_edges` hold (no duplicate
    edge, no vertex below degree 3). Passes repeat until no flip is possible or
    ``max_passes`` is reached.

    The vertices never move and V, F never change, so batched arrays keep
    their shapes. Flipping changes the enclosed volume and area slightly on a
    curved surface (the quad is not planar).

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` integer array, counter-clockwise seen from outside.
      max_passes: upper bound on the number of flip passes (>= 0).
      tol: slack in the Delaunay test, radians (cocircular quads are left).
      degenerate_tol: minimum doubled area / squared longest edge of a new
        triangle.
      return_info: if True, also return a dict with ``n_passes``,
        ``n_refused`` (edges still violating the Delaunay test: their flip was
        refused by the rules above) and ``converged`` (False if stopped by
        ``max_passes`` while flips were still possible).

    Returns:
      ``(new_faces, n_flipped)`` — ``(F, 3)`` int32 and the total number of
      flips — plus the info dict if ``return_info``.
    """
    v = np.asarray(check_vertices(vertices), dtype=np.float64)
    f = check_faces(faces, v.shape[0])
    if int(max_passes) != max_passes or max_passes < 0:
        raise ValueError(f"max_passes must be a non-negative integer, got {max_passes!r}")
    n_flipped = 0
    n_passes = 0
    converged = False
    n_refused = 0
    for _ in range(int(max_passes) + 1):
        topo = edge_topology(f, v.shape[0])
        viol = opposite_angle_sums(v, f, topology=topo) - np.pi
        cand = np.flatnonzero(viol > tol)
        if cand.size:
            cand = cand[_flip_is_sound(v, topo, cand, degenerate_tol)]
        n_refused = int((viol > tol).sum()) - cand.size
        if cand.size == 0:
            converged = True
            break
        if n_passes == max_passes:
            break
        order = cand[np.lexsort((cand, -viol[cand]))]   # worst violation first
        f, flipped = flip_edges(f, order, topology=topo, strict=False)
        f = f.astype(np.int64)
        n_passes += 1
        n_flipped += flipped.size
        if flipped.size == 0:   # every candidate blocked by the combinatorial rules
            n_refused += cand.size
            converged = True
            break
    out = f.astype(np.int32)
    if return_info:
        return out, n_flipped, {"n_passes": n_passes, "n_refused": n_refused,
                                "converged": converged}
    return out, n_flipped


# --------------------------------------------------------------------------
# Vertex averaging


def _scatter_add(index, values, n):
    """Sum rows of ``values`` (k, m) into ``n`` bins by ``index`` (bincount, vectorised)."""
    return np.stack([np.bincount(index, weights=values[:, j], minlength=n)
                     for j in range(values.shape[1])], axis=1)


def _face_frame(v, f):
    """``(2 A_t n_t (F, 3), A_t (F,))``: each face's doubled vector area and its area."""
    cr = cross_rows(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return cr, 0.5 * norm_rows(cr)


def _area_weighted_vertex_normals(f, cr, nv):
    """``(nv, 3)`` unit vertex normals, the sum of the vector areas ``cr`` of the faces round each."""
    n = _scatter_add(f.reshape(-1), np.repeat(cr, 3, axis=0), nv)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def vertex_averaging(vertices, faces, *, mode: str = "tangential", relax: float = 1.0, only=None,
                     face_weights=None, density=None):
    """Move each vertex towards the area-weighted mean of its faces' centroids.

    The target of vertex i is ``sum_t A_t c_t / sum_t A_t`` over the faces t
    that contain i (``A_t`` area, ``c_t`` centroid): the paper's vertex
    averaging, which evens out triangle sizes and angles. On a curved surface
    that target lies inside the surface (a sphere shrinks by O(h^2)), so:

    * ``mode="paper"``: move by the full displacement ``delta`` (the paper);
    * ``mode="tangential"``: move by ``delta - (delta . n_i) n_i``, with
      ``n_i`` the unit area-weighted vertex normal ``sum_t A_t n_t``. The
      regularising (tangential) part is kept and the shrinking (normal) part
      dropped, so area and volume change much less.

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` integer array (counter-clockwise from outside).
      mode: ``"tangential"`` or ``"paper"``.
      relax: fraction of the displacement applied, in (0, 1].
      only: ``(V,)`` bool, the vertices to move (the others stay); None: all.
      face_weights: ``(F,)`` positive factors on the areas A_t in the target (a density: cells
        shrink where it is large); None: 1.
      density: None, or a callable, ``(n, 3)`` points -> ``(n,)`` positive numbers (`Grading.density`):
        the face weights are then the density at the faces' centroids (not with ``face_weights``).

    Returns:
      ``(V, 3)`` new positions, same dtype as ``vertices``.
    """
    v_in = check_vertices(vertices)
    if mode not in ("tangential", "paper"):
        raise ValueError(f"vertex averaging mode must be 'tangential' or 'paper', got {mode!r}")
    if not (np.isfinite(relax) and 0.0 < relax <= 1.0):
        raise ValueError(f"relax must lie in (0, 1], got {relax!r}")
    v = np.asarray(v_in, dtype=np.float64)
    f = check_faces(faces, v.shape[0])
    nv = v.shape[0]
    cr, area = _face_frame(v, f)                    # 2 A_t n_t, A_t
    centroid = (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0
    if density is not None:
        if face_weights is not None:
            raise ValueError("give face_weights or density, not both")
        face_weights = _check_density(density, centroid)
    if face_weights is not None:
        fw = np.asarray(face_weights, np.float64)
        if fw.shape != (f.shape[0],) or not (np.isfinite(fw).all() and (fw > 0).all()):
            raise ValueError(f"face_weights must be ({f.shape[0]},) positive finite numbers, got shape {fw.shape}")
        area = area * fw
    idx = f.reshape(-1)
    rep = lambda x: np.repeat(x, 3, axis=0)  # noqa: E731  (face value -> its 3 corners)
    num = _scatter_add(idx, rep(area[:, None] * centroid), nv)
    den = np.bincount(idx, weights=rep(area), minlength=nv)
    delta = num / den[:, None] - v
    if mode == "tangential":
        n = _area_weighted_vertex_normals(f, cr, nv)
        delta -= np.einsum("ij,ij->i", delta, n)[:, None] * n
    if only is not None:
        only = np.asarray(only)
        if only.shape != (nv,) or only.dtype != bool:
            raise ValueError(f"only must be a ({nv},) bool array (the vertices to move), got "
                             f"{only.dtype} {only.shape}")
        delta[~only] = 0.0
    return (v + relax * delta).astype(v_in.dtype)


def _barycentric_vertex_areas(v, f):
    """``(A_i (V,), 2 A_t n_t (F, 3), A_t (F,))``: a third of the areas of the faces round each vertex."""
    cr, area = _face_frame(v, f)
    return np.bincount(f.reshape(-1), weights=np.repeat(area / 3.0, 3), minlength=v.shape[0]), cr, area


def vertex_area_spread(vertices, faces, *, density=None) -> float:
    """``max_i A_i / median_i A_i``, with ``A_i`` a third of the areas of the faces round vertex i.

    With ``density`` (a callable, ``(n, 3)`` points -> ``(n,)`` positive numbers: the vertex
    density the mesh should have, e.g. `Grading.density`) the spread of ``A_i density(x_i)``
    instead: how far the mesh is from that density.

    How unevenly the vertices cover the surface. Measured on the end states of the 108
    converged single-particle windows of levels 4 and 5 (``runs/eq``, 2026-12-18): 1.75-3.2; a
    two-particle window wrapped from the touching sphere, where the membrane is stretched over
    the particles, reaches 11-13 (docs/landscapes_equilibrium.md). Dimensionless, >= 1.
    """
    v = check_vertices(vertices).astype(np.float64)
    f = check_faces(faces, v.shape[0])
    a = _barycentric_vertex_areas(v, f)[0]
    if density is not None:
        a = a * _check_density(density, v)
    return float(a.max() / np.median(a))


def cotan_laplacian(vertices, faces):
    """The cotangent Laplacian as a ``(V, V)`` `scipy.sparse.csr_matrix` L, symmetric positive
    semi-definite: ``(L phi)_i = sum_j (cot alpha_ij + cot beta_ij) / 2 (phi_i - phi_j)`` over
    the edges ij (alpha, beta the corners opposite the edge), so that ``-L phi`` is the integral
    of the Laplace-Beltrami operator of the piecewise-linear phi over vertex i's cell."""
    import scipy.sparse as sp

    v = check_vertices(vertices).astype(np.float64)
    f = check_faces(faces, v.shape[0])
    rows, cols, w = [], [], []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        u, t = v[i] - v[o], v[j] - v[o]
        cot = np.einsum("ij,ij->i", u, t) / norm_rows(cross_rows(u, t))
        rows += [i, j]
        cols += [j, i]
        w += [0.5 * cot, 0.5 * cot]
    off = sp.coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(v.shape[0],) * 2).tocsr()
    return (sp.diags(np.asarray(off.sum(axis=1)).ravel()) - off).tocsr()


def redistribute(vertices, faces, *, iterations: int = 8, candidates: int = 8, max_passes: int = 50,
                 density=None, surface=None):
    """Even out the vertex density over the surface without changing the surface.

    The tangential vertex averaging of `regularize` moves each vertex within its one ring, so it
    evens out a density that varies over many rings only by diffusion: measured on a level-4
    two-particle window whose membrane had been stretched over both particles (vertex area spread
    13.5, `vertex_area_spread`), 400 averaging passes left a spread of 2.8. Here each iteration
    solves for the displacement that would give every vertex the mean area to first order: with
    A_i the vertex areas and Abar their mean, the divergence of the displacement field u should be
    ``s_i = Abar / A_i - 1``; with ``u = grad phi`` that is the Poisson equation ``L phi = -M s``
    (L = `cotan_laplacian`, M = diag(A_i), the mean of s over the surface removed), solved
    sparse. Each vertex moves by the tangential part of its cell's mean gradient, then by one
    tangential vertex averaging (which smooths what the linearisation leaves), is put back on the
    input surface (its closest point on the input triangles, `closest_points_on_mesh`), and the
    triangulation is equiangulated. On the same window 8 iterations took the spread to 1.5 in
    0.3 s, and the window then converged in 6,500 FIRE steps (it had ended 40,000 on its budget).

    The surface is the input's piecewise-linear one, so vertices that were on a curved particle
    end on its chords, up to ``h^2 / 8 R`` inside it: callers with particles push them out again
    (`engine`). Vertices and faces keep their number; the positions change, so the inertia of a
    dynamics must restart.

    With ``density`` the target is not the mean area but areas proportional to
    ``1 / density(x_i)`` (same total), and the averaging weighs the faces by the density at their
    centroids (`vertex_averaging`'s ``density``). The step is first order in the density
    change: a mesh far from the target density is better taken there in stages (`grade`).

    Args:
      vertices: ``(V, 3)`` float positions; faces: ``(F, 3)`` int (counter-clockwise from outside).
      iterations: Poisson steps (>= 1).
      candidates: triangles tried per vertex by the projection (`closest_points_on_mesh`).
      max_passes: flip passes per `equiangulate` call.
      density: None (an even density), or a callable, ``(n, 3)`` points -> ``(n,)`` positive
        numbers (e.g. `Grading.density`), evaluated at the moving vertices each iteration.
      surface: ``(vertices, faces)`` of the surface the vertices are put back on; None: the
        input's (repeated calls on their own output would otherwise each move onto the chords
        of the last: measured, 20 calls took a level-3 sphere's vertices 2% inside).

    Returns:
      ``(new_vertices (V, 3) (input dtype), new_faces (F, 3) int32, info)``, info a dict with
      ``spread_before``, ``spread_after`` (`vertex_area_spread`), ``n_flipped`` and ``stopped``:
      None, or why the iterations stopped early (a degenerate triangle, or a step that is not
      finite), the mesh then being the last good one (the input if that was the first step).
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    v_in = check_vertices(vertices)
    v = np.asarray(v_in, np.float64).copy()
    f = check_faces(faces, v.shape[0]).copy()
    if surface is None:
        ref, ref_f = v.copy(), f.copy()
    else:
        ref = check_vertices(surface[0]).astype(np.float64)
        ref_f = check_faces(surface[1], ref.shape[0])
    nv = v.shape[0]
    spread0 = vertex_area_spread(v, f)
    n_flipped, stopped = 0, None
    for it in range(int(iterations)):
        a_v, cr, area = _barycentric_vertex_areas(v, f)
        longest = np.max(np.stack([np.sum((v[f[:, k]] - v[f[:, (k + 1) % 3]]) ** 2, axis=1) for k in range(3)]),
                         axis=0)
        if np.any(2.0 * area <= DEGENERATE_TOL * longest):
            stopped = f"iteration {it + 1}: a degenerate (zero-area) triangle; the mesh is returned as it was then"
            break
        if density is None:
            s = a_v.mean() / a_v - 1.0
        else:                                        # target areas proportional to 1 / density
            inv = 1.0 / _check_density(density, v)
            s = a_v.sum() * inv / inv.sum() / a_v - 1.0
        s -= np.sum(a_v * s) / np.sum(a_v)          # the solvability condition: mean div u = 0
        lap = cotan_laplacian(v, f)
        # a tiny mass term removes the constant null space; phi's constant does not matter
        phi = spla.spsolve((lap + 1e-10 * sp.diags(a_v)).tocsc(), -a_v * s)
        n_t = cr / (2.0 * area)[:, None]
        grad = np.zeros_like(cr)                     # the gradient of phi on each face
        for k in range(3):
            opposite = v[f[:, (k + 2) % 3]] - v[f[:, (k + 1) % 3]]
            grad += phi[f[:, k]][:, None] * cross_rows(n_t, opposite) / (2.0 * area)[:, None]
        rep = lambda x: np.repeat(x, 3, axis=0)  # noqa: E731  (face value -> its 3 corners)
        idx = f.reshape(-1)
        g_v = _scatter_add(idx, rep(area[:, None] * grad), nv) / np.bincount(idx, weights=rep(area),
                                                                              minlength=nv)[:, None]
        n_v = _area_weighted_vertex_normals(f, cr, nv)
        step = g_v - np.einsum("ij,ij->i", g_v, n_v)[:, None] * n_v
        if not np.isfinite(step).all():
            stopped = f"iteration {it + 1}: the Poisson step is not finite; the mesh is returned as it was then"
            break
        # the averaging's face weights: the density at the face centroids before this step
        fw = None if density is None else _check_density(density, v[f].mean(axis=1))
        v = vertex_averaging(v + step, f, face_weights=fw)
        v = closest_points_on_mesh(v, ref, ref_f, candidates=candidates)
        f, n, _ = equiangulate(v, f, max_passes=max_passes, return_info=True)
        n_flipped += n
    info = {"spread_before": spread0, "spread_after": vertex_area_spread(v, f), "n_flipped": n_flipped,
            "stopped": stopped}
    return v.astype(v_in.dtype), np.asarray(f, np.int32), info


@dataclasses.dataclass(frozen=True)
class Grading:
    """A vertex density that is higher near the particles: ``1 + gain exp(-d / length)``, with d
    the distance from the particles' surfaces, ``min_p abs(|x - c_p| - R_p)``.

    The bending energy's discretisation error grows with the curvature, which is largest on
    and round the wrapped particle; at a fixed number of vertices a graded mesh puts more of them
    there and fewer on the gently curved rest of the vesicle. Measured at level 4, R_p = 0.3
    (the default landscape, docs/validation.md): ``Grading(2, 0.15)`` takes the error against the
    continuum at chi* = 0.8 and 0.9 from -0.70% and -0.78% to -0.32% and -0.28% outside, and from
    +0.73% and +0.70% to +0.20% and +0.32% inside.

    Attributes:
      gain: the extra density at the particle surface (> 0; the density there is 1 + gain times
        that far from the particles).
      length: the distance over which it falls off (> 0; the units of the vertices, R_v).
    """

    gain: float
    length: float

    def __post_init__(self):
        for name in ("gain", "length"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not (
                    np.isfinite(x) and x > 0):
                raise ValueError(f"Grading.{name} must be a positive number, got {x!r}")

    def density(self, points, centers, radii) -> np.ndarray:
        """``(n,)`` the density at ``points (n, 3)`` round particles ``centers (P, 3)``,
        ``radii (P,)`` (float64 numpy)."""
        p = np.asarray(points, np.float64)
        c = np.asarray(centers, np.float64).reshape(-1, 3)
        r = np.asarray(radii, np.float64).reshape(-1)
        d = np.min(np.abs(np.linalg.norm(p[:, None, :] - c[None], axis=-1) - r[None]), axis=1)
        return 1.0 + self.gain * np.exp(-d / self.length)


def grade(vertices, faces, density, *, stages: int = 10, iterations: int = 2, candidates: int = 8,
          max_passes: int = 50):
    """Take a mesh to the vertex density ``density`` in stages, without changing its surface.

    `redistribute` towards ``density ** (k / stages)`` for k = 1 ... stages, ``iterations``
    Poisson steps each: its step is first order in the density change, and a whole factor of
    3-5 at once inverts triangles (measured: a level-4 window taken to ``Grading(4, 0.15)`` in one
    go stopped at a degenerate triangle in its second step). Every stage puts the vertices back on
    the input's triangles (`redistribute`'s ``surface``), so vertices on a particle end on its
    chords: callers with particles push them out again (`umbrella.grade_windows`).

    Args:
      vertices: ``(V, 3)`` float; faces: ``(F, 3)`` int.
      density: a callable, ``(n, 3)`` points -> ``(n,)`` positive numbers (`Grading.density`).
      stages, iterations: as above (positive integers); candidates, max_passes: `redistribute`'s.

    Returns:
      ``(new_vertices (V, 3), new_faces (F, 3) int32, info)``: info has ``spread_before`` and
      ``spread_after`` (`vertex_area_spread` against ``density``), ``n_flipped`` and ``stopped``
      (None, or the stage and `redistribute`'s reason; the mesh is then the last good one).
    """
    for name, x in (("stages", stages), ("iterations", iterations)):
        if isinstance(x, bool) or int(x) != x or x < 1:
            raise ValueError(f"{name} must be a positive integer, got {x!r}")
    v, f = check_vertices(vertices), check_faces(faces, np.asarray(vertices).shape[0])
    surface = (np.asarray(v, np.float64).copy(), f.copy())   # every stage puts the vertices back on the input
    spread0 = vertex_area_spread(v, f, density=density)
    n_flipped, stopped = 0, None
    for k in range(1, int(stages) + 1):
        e = k / int(stages)
        v_new, f_new, info = redistribute(v, f, iterations=iterations, candidates=candidates, max_passes=max_passes,
                                          density=lambda x, e=e: _check_density(density, x) ** e, surface=surface)
        n_flipped += info["n_flipped"]
        if info["stopped"] is not None:
            stopped = f"stage {k}: {info['stopped']}"
            break
        v, f = v_new, f_new
    return v, np.asarray(f, np.int32), {"spread_before": spread0, "spread_after": vertex_area_spread(
        v, f, density=density), "n_flipped": n_flipped, "stopped": stopped}


def _check_density(density, points):
    """``density(points)`` as a ``(n,)`` float64 array, checked positive and finite."""
    d = np.asarray(density(points), np.float64)
    if d.shape != (points.shape[0],) or not (np.isfinite(d).all() and (d > 0).all()):
        raise ValueError(f"density must return ({points.shape[0]},) positive finite numbers, got shape {d.shape}")
    return d


def fold_region(faces, bad_faces, *, rings: int = 1) -> np.ndarray:
    """``(V,)`` bool: the corners of the faces ``bad_faces`` (``(F,)`` bool) and ``rings`` rings
    of their neighbours (the vertices a local unfold moves)."""
    f = check_faces(faces)
    bad = np.asarray(bad_faces, bool)
    if bad.shape != (f.shape[0],):
        raise ValueError(f"bad_faces must be ({f.shape[0]},) bool, got {bad.shape}")
    if int(rings) != rings or rings < 0:
        raise ValueError(f"rings must be a non-negative integer, got {rings!r}")
    nv = int(f.max()) + 1
    mark = np.zeros(nv, bool)
    mark[f[bad].reshape(-1)] = True
    for _ in range(int(rings)):
        mark[f[mark[f].any(axis=1)].reshape(-1)] = True
    return mark


# --------------------------------------------------------------------------
# Quality report


def mesh_quality(vertices, faces) -> dict:
    """Summary numbers of triangle quality (host side, for logs and tests).

    Returns a dict of Python scalars:
      ``min_angle_deg``, ``max_angle_deg``: extreme corner angles (degrees);
      ``max_edge_ratio``: longest / shortest edge over the whole mesh;
      ``min_edge``, ``max_edge``, ``mean_edge``: edge lengths;
      ``min_degree``, ``max_degree``: vertex valences;
      ``n_obtuse``: faces with an angle > 90 degrees;
      ``n_non_delaunay``: edges failing the Delaunay test (tol `DELAUNAY_TOL`);
      ``area``, ``volume``: total area and enclosed volume (positive outward).
    """
    v = np.asarray(check_vertices(vertices), dtype=np.float64)
    f = check_faces(faces, v.shape[0])
    topo = edge_topology(f, v.shape[0])
    ang = np.degrees(corner_angles(v, f))
    length = norm_rows(v[topo.edges[:, 0]] - v[topo.edges[:, 1]])
    deg = topo.degrees()
    return {
        "min_angle_deg": float(ang.min()),
        "max_angle_deg": float(ang.max()),
        "max_edge_ratio": float(length.max() / length.min()),
        "min_edge": float(length.min()),
        "max_edge": float(length.max()),
        "mean_edge": float(length.mean()),
        "min_degree": int(deg.min()),
        "max_degree": int(deg.max()),
        "n_obtuse": int((ang.max(axis=1) > 90.0).sum()),
        "n_non_delaunay": int(non_delaunay_edges(v, f, topology=topo).sum()),
        "area": total_area(v, f),
        "volume": enclosed_volume(v, f),
    }


# --------------------------------------------------------------------------
# The host step between jitted blocks


def regularize(vertices, faces, *, flips: bool = True, averaging: str | None = "tangential",
               averaging_passes: int = 1, relax: float = 1.0, max_passes: int = 50, quality: bool = True,
               density=None):
    """One host regularisation step: flips, vertex averaging, flips again.

    Args:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` integer array (counter-clockwise from outside).
      flips: run `equiangulate` before and after the averaging.
      averaging: ``"tangential"``, ``"paper"`` or None (no averaging); see
        `vertex_averaging`.
      averaging_passes: number of averaging sweeps (>= 0).
      relax: averaging step fraction in (0, 1].
      max_passes: flip passes per `equiangulate` call.
      quality: report the mesh quality and the shape change (False: those entries of ``info``
        are None, and the two `mesh_quality` evaluations, half the time of a level-4 call,
        are skipped).
      density: None, or a callable, ``(n, 3)`` points -> ``(n,)`` positive numbers (`Grading.density`):
        the averaging weighs each face by it at the face's centroid (`vertex_averaging`'s
        ``density``), which keeps a graded mesh graded.

    Returns:
      ``(new_vertices, new_faces, info)``: ``(V, 3)`` (input dtype), ``(F, 3)``
      int32, and a dict with ``n_flipped`` (total), ``n_refused`` (edges still
      non-Delaunay at the end), ``flips_converged``, ``quality_before``,
      ``quality_after`` (`mesh_quality` dicts), ``rel_area_change`` and
      ``rel_volume_change`` (the shape change the step caused).
    """
    if averaging not in ("tangential", "paper", None, "none"):
        raise ValueError(f"averaging must be 'tangential', 'paper' or None, got {averaging!r}")
    if int(averaging_passes) != averaging_passes or averaging_passes < 0:
        raise ValueError(f"averaging_passes must be a non-negative integer, got {averaging_passes!r}")
    v = check_vertices(vertices)
    f = check_faces(faces, v.shape[0])
    q0 = mesh_quality(v, f) if quality else None
    n_flipped, n_refused, converged = 0, 0, True

    def flip(v, f):
        nonlocal n_flipped, n_refused, converged
        f, n, inf = equiangulate(v, f, max_passes=max_passes, return_info=True)
        n_flipped += n
        n_refused = inf["n_refused"]
        converged = inf["converged"]
        return f

    if flips:
        f = flip(v, f)
    if averaging not in (None, "none") and averaging_passes > 0:
        for _ in range(int(averaging_passes)):
            v = vertex_averaging(v, f, mode=averaging, relax=relax, density=density)
        if flips:
            f = flip(v, f)
    q1 = mesh_quality(v, f) if quality else None
    info = {
        "n_flipped": n_flipped,
        "n_refused": n_refused,
        "flips_converged": converged,
        "quality_before": q0,
        "quality_after": q1,
        "rel_area_change": (q1["area"] - q0["area"]) / q0["area"] if quality else None,
        "rel_volume_change": (q1["volume"] - q0["volume"]) / q0["volume"] if quality else None,
    }
    return v, np.asarray(f, dtype=np.int32), info


def regularize_batch(vertices, faces, **kw):
    """`regularize` applied window by window to a batch.

    Args:
      vertices: ``(W, V, 3)`` float positions of W windows (umbrella batch).
      faces: ``(W, F, 3)`` integer faces, one triangulation per window (after
        the first flips the windows' connectivities differ); a single
        ``(F, 3)`` array is broadcast to all windows.
      **kw: passed to `regularize`.

    Returns:
      ``(new_vertices (W, V, 3), new_faces (W, F, 3) int32, infos)`` with a
      list of W info dicts. Shapes are unchanged, so the batch can go straight
      back to the jitted block.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"batched vertices must have shape (W, V, 3), got {v.shape}")
    if f.ndim == 2:
        f = np.broadcast_to(f, (v.shape[0],) + f.shape)
    if f.ndim != 3 or f.shape[2] != 3 or f.shape[0] != v.shape[0]:
        raise ValueError(f"batched faces must have shape (W, F, 3) with W = {v.shape[0]}, "
                         f"got {f.shape}")
    out_v, out_f, infos = [], [], []
    for w in range(v.shape[0]):
        vw, fw, info = regularize(v[w], f[w], **kw)
        out_v.append(vw)
        out_f.append(fw)
        infos.append(info)
    return np.stack(out_v), np.stack(out_f), infos
