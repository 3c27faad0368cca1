"""Shaped starts: spheroids, cups, stomatocytes and vesicles pre-wrapped round a particle (host side).

Every function builds a `Mesh` on the host (numpy) for a run to start from;
none of them is called from jitted code. They sit above `energies` and
`remesh`: the wrapped starts measure their wrapping fraction with the
package's Morse kernel and chi normalisation (`energies.morse`,
`energies.chi_from_unit_adhesion`, one jitted sum) and even out their
triangles with `remesh.regularize`.

Conventions (SPEC §1): the meshes are closed, outward oriented and of genus
0; lengths are in units of the vesicle radius R_v (area 4 pi by default),
angles in radians.
"""

from __future__ import annotations

import jax
import numpy as np

from . import cache
from .energies import chi_from_unit_adhesion, morse
from .host_geometry import enclosed_volume, reduced_volume, total_area
from .mesh import Mesh, icosphere
from .remesh import regularize

__all__ = ["spheroid", "spheroid_with_reduced_volume", "cup", "level_edge_length", "surface_of_revolution",
           "stomatocyte", "wrapped_profile", "wrapped_vesicle"]


# --------------------------------------------------------------------------
# Spheroids and cups


def spheroid(level: int, aspect: float, *, area: float | None = 4.0 * np.pi,
             dtype=np.float64) -> Mesh:
    """Icosphere stretched along z into a spheroid with semi-axes (a, a, aspect * a).

    ``aspect > 1``: prolate, ``< 1``: oblate. If ``area`` is given the mesh is
    scaled so its (discrete) area equals it.
    """
    if not np.isfinite(aspect) or aspect <= 0:
        raise ValueError(f"spheroid aspect must be positive, got {aspect!r}")
    m = icosphere(level, dtype=np.float64)
    v = m.vertices * np.array([1.0, 1.0, aspect])
    if area is not None:
        if area <= 0:
            raise ValueError(f"area must be positive, got {area!r}")
        v = v * np.sqrt(area / total_area(v, m.faces))
    return Mesh(v.astype(dtype), m.faces)


def spheroid_with_reduced_volume(level: int, v: float, kind: str = "oblate", *,
                                 area: float = 4.0 * np.pi) -> Mesh:
    """Prolate or oblate spheroid whose discrete reduced volume equals ``v``.

    ``v = 6 sqrt(pi) V / A^(3/2)`` in (0, 1); the aspect ratio is found by
    bisection on the mesh itself, so the start of a deflation is exact.
    """
    if not 0.0 < v < 1.0:
        raise ValueError(f"reduced volume must lie in (0, 1), got {v!r}")
    if kind not in ("oblate", "prolate"):
        raise ValueError(f"kind must be 'oblate' or 'prolate', got {kind!r}")
    base = icosphere(level)
    lo, hi = (1e-3, 1.0) if kind == "oblate" else (1.0, 1e3)
    for _ in range(100):
        mid = np.sqrt(lo * hi)
        rv = reduced_volume(base.vertices * np.array([1.0, 1.0, mid]), base.faces)
        # reduced volume grows towards aspect 1 on both branches
        if (rv < v) == (kind == "oblate"):
            lo = mid
        else:
            hi = mid
    return spheroid(level, np.sqrt(lo * hi), area=area)


def cup(level: int, v: float, *, bend: float = 0.4, area: float = 4.0 * np.pi) -> Mesh:
    """A cup-shaped start for the stomatocyte branch.

    The oblate spheroid of reduced volume ``v`` bent along z by
    ``z += bend * (x^2 + y^2)`` (up-down symmetry broken), rescaled to ``area``.
    Its reduced volume is no longer exactly ``v``; the volume penalty sets it.
    """
    if bend <= 0:
        raise ValueError(f"bend must be positive, got {bend!r}")
    m = spheroid_with_reduced_volume(level, v, "oblate", area=area)
    x = np.asarray(m.vertices, dtype=np.float64).copy()
    x[:, 2] += bend * (x[:, 0] ** 2 + x[:, 1] ** 2)
    return Mesh(x * np.sqrt(area / total_area(x, m.faces)), m.faces)


# --------------------------------------------------------------------------
# Surfaces of revolution (the stomatocyte start)


def level_edge_length(level: int, area: float = 4.0 * np.pi) -> float:
    """Edge length of equilateral triangles that tile ``area`` with as many faces as
    icosphere level ``level`` (``20 * 4**level``): ``sqrt(4 A / (sqrt(3) F))``."""
    return float(np.sqrt(4.0 * area / (np.sqrt(3.0) * 20 * 4 ** int(level))))


def _strip(a, b, ta, tb):
    """Triangles between two rings of vertex ids ``a`` (lower) and ``b`` with angles
    ``ta``, ``tb`` in [0, 2 pi): one zipper pass, ``len(a) + len(b)`` triangles."""
    na, nb = len(a), len(b)
    ua = np.concatenate([ta, ta[:1] + 2 * np.pi])
    ub = np.concatenate([tb, tb[:1] + 2 * np.pi])
    out, i, j = [], 0, 0
    while i < na or j < nb:
        if i < na and (j == nb or ua[i + 1] <= ub[j + 1]):
            out.append((a[i % na], a[(i + 1) % na], b[j % nb]))
            i += 1
        else:
            out.append((a[i % na], b[(j + 1) % nb], b[j % nb]))
            j += 1
    return out


def surface_of_revolution(r, z, edge: float) -> Mesh:
    """A closed mesh of the surface swept by the generating curve ``(r, z)`` about z.

    Args:
      r, z: ``(n,)`` float arrays, a polyline in the (r, z) half-plane from one
        pole (``r[0] = 0``) to the other (``r[-1] = 0``), ``r > 0`` in between,
        not self-intersecting. Any orientation: the faces are turned outward.
      edge: target edge length. Rings are laid at arclength spacing
        ``edge * sqrt(3) / 2`` with ``round(2 pi r / edge)`` (at least 3)
        vertices each, staggered by half a spacing, so the triangles are close
        to equilateral wherever the curve is resolved.

    Returns:
      a validated `Mesh` (genus 0, outward).
    """
    r = np.asarray(r, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if r.ndim != 1 or r.shape != z.shape or r.size < 3:
        raise ValueError(f"r and z must be 1-d arrays of one length >= 3, got {r.shape} and {z.shape}")
    if abs(r[0]) > 1e-12 or abs(r[-1]) > 1e-12 or (r[1:-1] <= 0).any():
        raise ValueError("the generating curve must start and end on the axis (r = 0) and keep r > 0 between")
    if not edge > 0:
        raise ValueError(f"edge must be positive, got {edge!r}")
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
    n_rings = max(2, int(round(s[-1] / (edge * np.sqrt(3.0) / 2))))
    sk = np.linspace(0.0, s[-1], n_rings + 1)[1:-1]
    rk, zk = np.interp(sk, s, r), np.interp(sk, s, z)
    verts, rings, angles = [np.array([0.0, 0.0, z[0]])], [], []
    nid = 1
    for k, (rr, zz) in enumerate(zip(rk, zk)):
        n = max(3, int(round(2 * np.pi * rr / edge)))
        t = 2 * np.pi * (np.arange(n) + 0.5 * (k % 2)) / n
        verts.append(np.stack([rr * np.cos(t), rr * np.sin(t), np.full(n, zz)], axis=1))
        rings.append(np.arange(nid, nid + n))
        angles.append(t)
        nid += n
    top = nid
    verts.append(np.array([0.0, 0.0, z[-1]]))
    x = np.vstack([np.atleast_2d(p) for p in verts])
    faces = [(0, rings[0][(j + 1) % len(rings[0])], rings[0][j]) for j in range(len(rings[0]))]
    for k in range(len(rings) - 1):
        faces += _strip(rings[k], rings[k + 1], angles[k], angles[k + 1])
    last = rings[-1]
    faces += [(top, last[j], last[(j + 1) % len(last)]) for j in range(len(last))]
    f = np.asarray(faces, dtype=np.int64)
    if enclosed_volume(x, f) < 0:
        f = f[:, ::-1]
    return Mesh(x, f)


def _stomatocyte_profile(q, neck, tube, n=4000):
    """Generating curve of two nested spheres (outer radius 1, inner ``q``) joined at
    the top by a half-torus neck of waist radius ``neck`` and tube radius ``tube``."""
    rc = neck + tube
    a1, a2 = np.arcsin(rc), np.arcsin(rc / q)
    zm = np.cos(a1) - tube
    zc = zm - tube - q * np.cos(a2)
    # arclengths of the three pieces set how many samples each gets
    l1, l2, l3 = (np.pi - a1), np.pi * tube, q * (np.pi - a2)
    m = [max(8, int(n * li / (l1 + l2 + l3))) for li in (l1, l2, l3)]
    th = np.linspace(np.pi, a1, m[0])
    p1 = np.stack([np.sin(th), np.cos(th)], 1)
    ph = np.linspace(np.pi / 2, 1.5 * np.pi, m[1])[1:]
    p2 = np.stack([rc + tube * np.cos(ph), zm + tube * np.sin(ph)], 1)
    th = np.linspace(a2, np.pi, m[2])[1:]
    p3 = np.stack([q * np.sin(th), zc + q * np.cos(th)], 1)
    p = np.concatenate([p1, p2, p3])
    for _ in range(50):  # round the two kinks where the neck meets the spheres
        p[1:-1] = 0.5 * p[1:-1] + 0.25 * (p[:-2] + p[2:])
    p[0, 0] = p[-1, 0] = 0.0
    return p[:, 0], p[:, 1]


def _profile_reduced_volume(r, z):
    ds = np.hypot(np.diff(r), np.diff(z))
    rm = 0.5 * (r[1:] + r[:-1])
    area = np.sum(2 * np.pi * rm * ds)
    vol = np.sum(np.pi * (r[1:] ** 2 + r[1:] * r[:-1] + r[:-1] ** 2) / 3 * np.diff(z))
    return 6.0 * np.sqrt(np.pi) * abs(vol) / area ** 1.5, area


def stomatocyte(level: int, v: float, *, neck: float = 0.15, tube: float = 0.15,
                area: float = 4.0 * np.pi) -> Mesh:
    """A stomatocyte start: a sphere with a smaller sphere inside, hanging from a
    resolved neck at the top (the stomatocyte branch of the shape diagram).

    The continuous stomatocytes of ``shapes_h0.csv`` have nearly closed necks; a
    mesh cannot follow a neck narrower than its edges, so this start opens the
    neck to ``neck`` (waist radius) with a half-torus of tube radius ``tube``
    (both in units of the outer radius) and lets the relaxation narrow it.

    Args:
      level: sets the resolution: the mesh has about as many faces as
        icosphere ``level`` (`level_edge_length`); the vertex count differs.
      v: target reduced volume; the inner radius is found by bisection on the
        generating curve, so the mesh's v matches to O(edge^2).
      neck, tube: neck waist and tube radius over the outer radius.
      area: the area the mesh is scaled to.
    """
    if not 0.0 < v < 1.0:
        raise ValueError(f"reduced volume must lie in (0, 1), got {v!r}")
    if not (neck > 0 and tube > 0 and neck + tube < 0.5):
        raise ValueError(f"need neck > 0, tube > 0 and neck + tube < 0.5, got neck={neck!r}, tube={tube!r}")
    lo, hi = neck + tube + 0.02, 0.98
    if not _profile_reduced_volume(*_stomatocyte_profile(lo, neck, tube))[0] > v > \
            _profile_reduced_volume(*_stomatocyte_profile(hi, neck, tube))[0]:
        raise ValueError(f"no stomatocyte with neck={neck}, tube={tube} has reduced volume {v}")
    for _ in range(60):
        q = 0.5 * (lo + hi)
        if _profile_reduced_volume(*_stomatocyte_profile(q, neck, tube))[0] > v:
            lo = q
        else:
            hi = q
    r, z = _stomatocyte_profile(0.5 * (lo + hi), neck, tube)
    a = _profile_reduced_volume(r, z)[1]
    scale = np.sqrt(area / a)
    m = surface_of_revolution(r * scale, z * scale, level_edge_length(level, area))
    x = np.asarray(m.vertices)
    return Mesh(x * np.sqrt(area / total_area(x, m.faces)), m.faces)


# --------------------------------------------------------------------------
# Pre-wrapped starts (umbrella windows that begin at their target chi*)


def _wrapped_arcs(radius, side, angle, fillet, rv):
    """The generating curve of a vesicle wrapped round a particle, as three circle arcs.

    In the (r, z) half-plane, from the vesicle's south pole to the point of the
    particle on the axis: the vesicle sphere (centre 0, radius ``rv``), a fillet
    of radius ``fillet`` tangent to both spheres, and the particle sphere
    (centre ``(0, zc)``, radius ``radius``) over the wrap ``angle`` (radians,
    from the particle's point nearest the vesicle centre for ``"outside"``,
    farthest for ``"inside"``). Returns ``(arcs, zc)`` with each arc a tuple
    ``(centre (2,), radius, a0, a1)`` traversed from angle a0 to a1, or None
    where the geometry does not exist.
    """
    s, c = np.sin(angle), np.cos(angle)
    rf = radius + fillet
    if side == "outside":
        u = np.array([s, -c])
        q = (rv - fillet) ** 2 - (rf * s) ** 2
        if q <= 0:
            return None
        zc = rf * c + np.sqrt(q)
        P = np.array([0.0, zc])
        C = P + rf * u
        a0, a1 = np.arctan2(C[1], C[0]), np.arctan2(-u[1], -u[0])
        a1 += 2 * np.pi * np.ceil((a0 - a1) / (2 * np.pi))          # counter-clockwise
        b0, b1 = np.arctan2(u[1], u[0]), -np.pi / 2
        b1 -= 2 * np.pi * np.ceil((b1 - b0) / (2 * np.pi))          # clockwise to the bottom
        big = (np.zeros(2), rv, -np.pi / 2, a0)
    else:
        u = np.array([s, c])
        q = (rv + fillet) ** 2 - (rf * s) ** 2
        if q <= 0:
            return None
        zc = np.sqrt(q) - rf * c
        P = np.array([0.0, zc])
        C = P + rf * u
        a0, a1 = np.arctan2(-C[1], -C[0]), np.arctan2(-u[1], -u[0])
        a1 -= 2 * np.pi * np.ceil((a1 - a0) / (2 * np.pi))          # clockwise (a concave neck)
        b0, b1 = np.arctan2(u[1], u[0]), np.pi / 2
        b1 += 2 * np.pi * np.ceil((b0 - b1) / (2 * np.pi))          # counter-clockwise to the top
        big = (np.zeros(2), rv, -np.pi / 2, np.arctan2(C[1], C[0]))
    if not np.isfinite(zc):
        return None
    arcs = [big, (C, fillet, a0, a1), (P, radius, b0, b1)]
    if (_arc_points(arcs, 600)[1:-1, 0] <= 0).any():  # the rim would cross the axis
        return None
    return arcs, zc


def _arc_points(arcs, n=3000):
    """``(m, 2)`` points along the arcs, about ``n`` in all, by arclength."""
    lengths = [rad * abs(a1 - a0) for _, rad, a0, a1 in arcs]
    parts = []
    for k, ((cen, rad, a0, a1), ln) in enumerate(zip(arcs, lengths)):
        t = np.linspace(a0, a1, max(16, int(n * ln / sum(lengths))))
        p = np.stack([cen[0] + rad * np.cos(t), cen[1] + rad * np.sin(t)], 1)
        parts.append(p if k == 0 else p[1:])
    p = np.concatenate(parts)
    p[0, 0] = p[-1, 0] = 0.0
    return p


def _arcs_area(arcs):
    """Area of the surface swept about the z axis by circle arcs of `_wrapped_arcs` (exact: the
    zone of each arc, ``2 pi a |r_c (a1 - a0) + a (sin a1 - sin a0)|`` for centre ``(r_c, z_c)``
    and radius ``a``, the arcs staying at r >= 0)."""
    return float(sum(2.0 * np.pi * rad * abs(cen[0] * (a1 - a0) + rad * (np.sin(a1) - np.sin(a0)))
                     for cen, rad, a0, a1 in arcs))


def _profile_chi(p, zc, radius, rho):
    """Wrapping fraction of the surface swept by the polyline ``p`` under the Morse
    well: the package's Morse kernel and chi normalisation (`energies.morse`,
    `energies.chi_from_unit_adhesion`) integrated over the surface of revolution."""
    mid = 0.5 * (p[1:] + p[:-1])
    ds = np.hypot(*np.diff(p, axis=0).T)
    d = np.hypot(mid[:, 0], mid[:, 1] - zc) - radius
    n = -(-len(d) // 4096) * 4096  # padded to a multiple of 4096: one compilation for every profile
    dp, wp = np.full(n, 1e3 * rho), np.zeros(n)
    dp[:len(d)], wp[:len(d)] = d, 2 * np.pi * mid[:, 0] * ds
    return float(chi_from_unit_adhesion(_unit_morse_integral(dp, wp, rho), radius))


@jax.jit
def _unit_morse_integral(d, w, rho):
    """``sum_k morse(d_k, 1, rho) w_k`` with the package's Morse kernel (`energies.morse`)."""
    return jax.numpy.sum(morse(d, 1.0, rho) * w)


def wrapped_profile(radius: float, side: str, chi: float, *, fillet: float | None = None,
                    rho: float = 0.01, area: float = 4.0 * np.pi):
    """The axisymmetric shape of a vesicle wrapped to ``chi`` round a particle.

    The membrane lies on the particle (the Morse minimum, d = 0) over a
    spherical cap, leaves it through a fillet of radius ``fillet`` and joins a
    sphere whose radius makes the area ``area``. The wrap angle is bisected so
    that the continuum wrapping fraction of the shape (Morse tail included)
    is ``chi``.

    Args:
      radius: particle radius R_p (vesicle radius about 1).
      side: ``"outside"`` (the membrane indents under the particle) or
        ``"inside"`` (the membrane buds over it).
      chi: target wrapping fraction in (0, 1).
      fillet: radius of the rim joining the particle cap to the vesicle.
        None (default): R_p, the contact curvature of adhesion at u = 2 (the
        free membrane's curvature at the contact line differs from the
        particle's by sqrt(2 U / kappa_b) = 2 / R_p), shrunk by factors of
        0.8 where a shape of rim R_p cannot reach ``chi`` (a narrow neck at
        large chi). Measured at level 4, R_p = 0.3 outside, chi* = 0.7: rims
        of 0.05, 0.1, 0.2, 0.3 relaxed to E_total/8 pi kb = 1.365, 1.252, 1.134,
        1.101 (the rim is held by the pinned contact line).
      rho: Morse range. area: total membrane area.

    Returns:
      ``(arcs, zc, angle, rv)``: the arcs of `_wrapped_arcs`, the particle
      centre's height on the z axis, the wrap angle (radians) and the vesicle
      sphere's radius.
    """
    if side not in ("outside", "inside"):
        raise ValueError(f"side must be 'outside' or 'inside', got {side!r}")
    if not 0.0 < chi < 1.0:
        raise ValueError(f"chi must lie in (0, 1), got {chi!r}")
    if not (0.0 < radius < 1.0 and rho > 0.0 and (fillet is None or fillet > 0.0)):
        raise ValueError(f"need 0 < radius < 1, fillet > 0 and rho > 0, got {radius!r}, {fillet!r}, {rho!r}")
    if fillet is None:
        f = radius
        while f > 0.01 * radius:
            try:
                return wrapped_profile(radius, side, chi, fillet=f, rho=rho, area=area)
            except ValueError:
                f *= 0.8
        raise ValueError(f"no wrapped shape with R_p = {radius} reaches chi = {chi}")

    def small(rv, angle):
        g = _wrapped_arcs(radius, side, angle, fillet, rv)
        return g is None or _arcs_area(g[0]) < area

    last = []   # the previous angle's vesicle radius: the next one is near it

    def for_angle(angle):
        lo, hi = 0.3, 3.0
        if last and small(last[0] - 0.02, angle) and not small(last[0] + 0.02, angle):
            lo, hi = last[0] - 0.02, last[0] + 0.02
        while hi - lo > 1e-8:  # the vesicle radius that gives the area (the area to ~3e-8)
            rv = 0.5 * (lo + hi)
            if small(rv, angle):
                lo = rv
            else:
                hi = rv
        g = _wrapped_arcs(radius, side, angle, fillet, hi)
        if g is None or abs(_arcs_area(g[0]) / area - 1.0) > 1e-6:
            return None  # no vesicle radius gives the area with this rim
        last[:] = [hi]
        return g[0], g[1], hi

    def chi_of(angle):
        g = for_angle(angle)
        return np.nan if g is None else _profile_chi(_arc_points(g[0]), g[1], radius, rho)

    lo, hi = 1e-3, np.pi - 0.05
    while hi - lo > 0.05 and not np.isfinite(chi_of(hi)):
        hi -= 0.05
    c_lo, c_hi = chi_of(lo), chi_of(hi)
    if not c_lo < chi < c_hi:
        raise ValueError(f"no wrapped shape with R_p = {radius}, fillet = {fillet} reaches chi = {chi} "
                         f"(range {c_lo:.3f} - {c_hi:.3f}): use a smaller fillet")
    while hi - lo > 1e-7:  # the wrap angle, to 1e-7 rad (chi to ~1e-7)
        angle = 0.5 * (lo + hi)
        c = chi_of(angle)
        if not np.isfinite(c):
            raise ValueError(f"the wrapped shapes with R_p = {radius}, fillet = {fillet} have a gap below "
                             f"chi = {chi}: use a smaller fillet")
        if c < chi:
            lo = angle
        else:
            hi = angle
    arcs, zc, rv = for_angle(hi)
    return arcs, zc, hi, rv


def _project_to_arcs(x, arcs):
    """Closest points on the surface swept by the arcs about z, per vertex ``x (V, 3)``."""
    rho_, ph = np.hypot(x[:, 0], x[:, 1]), np.arctan2(x[:, 1], x[:, 0])
    q = np.stack([rho_, x[:, 2]], 1)
    best, best_d = None, np.full(len(q), np.inf)
    for cen, rad, a0, a1 in arcs:
        span, sgn = abs(a1 - a0), np.sign(a1 - a0)
        t = np.mod(sgn * (np.arctan2(q[:, 1] - cen[1], q[:, 0] - cen[0]) - a0), 2 * np.pi)
        t = np.where(t <= span, t, np.where(t - span < 2 * np.pi - t, span, 0.0))  # clamp to the nearer end
        a = a0 + sgn * t
        p = np.stack([cen[0] + rad * np.cos(a), cen[1] + rad * np.sin(a)], 1)
        d = np.sum((q - p) ** 2, 1)
        take = d < best_d
        best = p if best is None else np.where(take[:, None], p, best)
        best_d = np.minimum(d, best_d)
    r = np.maximum(best[:, 0], 0.0)
    return np.stack([r * np.cos(ph), r * np.sin(ph), best[:, 1]], 1)


def _wrapped_mesh(level, arcs, passes):
    """Icosphere ``level`` moved onto the surface swept by ``arcs`` (see `wrapped_vesicle`)."""
    ico = icosphere(level)
    v, f = np.asarray(ico.vertices, np.float64), np.asarray(ico.faces)
    p = _arc_points(arcs, 8000)
    ds = np.hypot(*np.diff(p, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(2 * np.pi * 0.5 * (p[1:, 0] + p[:-1, 0]) * ds)])
    s = np.concatenate([[0.0], np.cumsum(ds)])
    sv = np.interp(0.5 * (1.0 + v[:, 2]) * cum[-1], cum, s)
    ph = np.arctan2(v[:, 1], v[:, 0])
    r = np.interp(sv, s, p[:, 0])
    x = _project_to_arcs(np.stack([r * np.cos(ph), r * np.sin(ph), np.interp(sv, s, p[:, 1])], 1), arcs)
    for _ in range(passes):
        x, f, _ = regularize(x, f, quality=False)
        x = _project_to_arcs(x, arcs)
    return x, f


def wrapped_vesicle(level: int, radius: float, side: str, chi: float, *, fillet: float | None = None,
                    rho: float = 0.01, area: float = 4.0 * np.pi, passes: int = 20):
    """A vesicle already wrapped to ``chi`` round a particle, with icosphere ``level``'s
    vertex count (so that windows of different chi* batch together).

    The icosphere's vertices are moved, at fixed azimuth, to the equal-area
    points of `wrapped_profile`'s surface of revolution (the fraction of area
    below a vertex is kept), and ``passes`` rounds of `remesh.regularize`
    followed by a projection back onto the surface even the triangles out.
    Vertices on the particle cap end on the Morse minimum (d = 0). The shape is
    built twice: the second time for the area the first mesh fell short of
    (an inscribed mesh has less area than its surface), so the mesh has
    ``area`` to about 1e-4.

    Args:
      level: icosphere level (V = 10 * 4**level + 2).
      radius, side, chi, fillet, rho, area: see `wrapped_profile`.
      passes: regularise-and-project rounds (>= 0).

    Returns:
      ``(mesh, center)``: the `Mesh` (its faces differ from the icosphere's
      after the flips) and the particle centre ``(3,)`` on the z axis. With the user cache on
      (`cache.enable`, the command line's default) a start built before is read from it.
    """
    if int(passes) != passes or passes < 0:
        raise ValueError(f"passes must be a non-negative integer, got {passes!r}")

    def build():
        target = area
        for _ in range(2):  # the second round corrects the area the inscribed mesh loses (0.1% at level 4)
            arcs, zc, _, _ = wrapped_profile(radius, side, chi, fillet=fillet, rho=rho, area=target)
            x, f = _wrapped_mesh(level, arcs, int(passes))
            target *= area / total_area(x, f)
        return x, np.asarray(f, np.int32), np.array([0.0, 0.0, zc])

    key = {"level": int(level), "radius": float(radius), "side": str(side), "chi": float(chi),
           "fillet": None if fillet is None else float(fillet), "rho": float(rho), "area": float(area),
           "passes": int(passes)}
    x, f, c = cache.start_mesh("wrapped_vesicle", key, build)
    return Mesh(x, np.asarray(f, np.int32)), c
