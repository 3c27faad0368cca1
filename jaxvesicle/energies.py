"""Energy terms of the vesicle–particle model (paper eqs. 1–3, 14–15).

Two tiers, as in jax-md: small scalar kernels (`morse`, `morse_derivative`)
and system terms. Every system term exists twice with the same physics:

* ``bending(vertices, faces, ...)`` — the public form, a pure function of
  positions (differentiable with ``jax.grad``);
* ``bending_from_geometry(geom, ...)`` — the same from a precomputed
  `Geometry`, so a step evaluates the geometry once for all terms.

All energies are in the units of kappa_b * (length)^0: with Table 1 values
(kappa_b = 0.01, R_v = 1) the unperturbed sphere has E_b = 8 pi kappa_b.

Physics constants and conventions live here once: the Morse kernel, the
normalisation ``ENERGY_NORM = 8 pi`` (times kappa_b), the wrapping fraction.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import (Geometry, GradientGeometry, check_mesh_arrays, compute_geometry, dot_last, face_data,
                       safe_norm)

__all__ = [
    "morse", "morse_derivative", "MORSE_LINEAR_BELOW", "adhesion_strength",
    "energy_norm", "bending", "area", "volume", "adhesion", "wrapping_fraction",
    "umbrella_bias", "distance_bias", "excluded_volume", "reduced_volume", "chi_from_unit_adhesion",
    "bending_from_geometry", "bending_for_gradient", "area_from_geometry", "volume_from_geometry",
    "adhesion_from_geometry", "wrapping_fraction_from_geometry",
    "ADHESION_RULES", "triangle_rule", "unit_adhesion_quadrature", "unit_adhesion_faces", "adhesion_quadrature",
    "area_penalty", "volume_penalty", "tether_potential", "tether",
]

#: Below ``d = MORSE_LINEAR_BELOW * rho`` (deep penetration into the particle)
#: the Morse kernel continues linearly with its slope at that point, so
#: ``exp(-2 d / rho)`` never exceeds ``exp(2 * 10)`` ~ 5e8 and float32 cannot
#: overflow. The kernel is C1 there. In any physical configuration d stays
#: within a few rho of 0, where the kernel is the exact Morse form (eq. 15).
MORSE_LINEAR_BELOW = -10.0


def adhesion_strength(u, kappa_b, radius):
    """Adhesion energy density ``U = u kappa_b / R_p^2`` from the reduced adhesion u."""
    return u * kappa_b / radius ** 2


def energy_norm(kappa_b):
    """The paper's energy unit ``8 pi kappa_b`` (bending energy of any sphere, H0 = 0)."""
    return 8.0 * jnp.pi * kappa_b


def _morse_parts(d, rho):
    # where, not maximum: at the switch point itself maximum's gradient is 1/2
    # and autodiff would see half the slope (measured; tests/test_extremes.py)
    x = d / rho
    s = jnp.where(x < MORSE_LINEAR_BELOW, MORSE_LINEAR_BELOW, x)
    e1 = jnp.exp(-s)
    return s, e1


def morse(d, U, rho):
    """Morse energy per unit area ``U (exp(-2d/rho) - 2 exp(-d/rho))`` (eq. 15).

    Args:
      d: distance to the particle surface (any shape); negative inside.
      U: well depth (energy / area), the minimum ``-U`` is at ``d = 0``.
      rho: range (length).

    Linear continuation below ``MORSE_LINEAR_BELOW * rho`` (see there).
    """
    s, e1 = _morse_parts(d, rho)
    val = U * (e1 * e1 - 2.0 * e1)
    slope = U * (-2.0 * e1 * e1 + 2.0 * e1) / rho
    x = d / rho
    return jnp.where(x < MORSE_LINEAR_BELOW, val + slope * (d - s * rho), val)


def morse_derivative(d, U, rho):
    """``d morse / d d`` = ``(2U/rho)(exp(-d/rho) - exp(-2d/rho))``; zero at ``d = 0``."""
    s, e1 = _morse_parts(d, rho)
    return U * (-2.0 * e1 * e1 + 2.0 * e1) / rho


# --------------------------------------------------------------------------
# from a Geometry


def bending_from_geometry(geom: Geometry, kappa_b, H0=0.0, kappa_G=0.0):
    """``E_b = sum_i 2 kappa_b (H_i - H0)^2 A_i + kappa_G sum_i G_i A_i`` (eq. 1)."""
    check_mesh_arrays(geom=geom, where="energies.bending_from_geometry")
    eb = 2.0 * kappa_b * jnp.sum((geom.H - H0) ** 2 * geom.vertex_area)
    return eb + kappa_G * jnp.sum(geom.angle_defect)


def bending_for_gradient(gg: GradientGeometry, vertices, faces, kappa_b, H0=0.0, kappa_G=0.0):
    """`bending` (eq. 1), the same value, written for ``jax.grad`` (the autodiff forces).

    ``2 kappa_b sum_i (H_i - H0)^2 A_i = 2 kappa_b sum_i (|K_i|^2 / 4 - 2 H0 H_i + H0^2) A_i``
    with ``K_i = 2 H_i n_i``: the first part needs only the mixed areas and the cotangent
    Laplacian (``gg``: `geometry.gradient_geometry` of ``vertices, faces``), not the normals
    that give H_i its sign.
    The ``H0`` and ``kappa_G`` parts are evaluated only where they are nonzero (``lax.cond``),
    the sign of H_i and the total angle defect with the positions held (their derivatives are
    zero: sign is piecewise constant, and the total angle defect of a closed mesh is
    2 pi times its Euler characteristic). Measured at level 4 (H0 = 0): the gradient takes
    2.0 ms against 5.8 ms through `compute_geometry`, equal to 6e-17.
    """
    check_mesh_arrays(vertices, faces, geom=gg, where="energies.bending_for_gradient")
    A, K = gg.vertex_area, gg.K
    eb = 0.5 * kappa_b * jnp.sum(dot_last(K, K) * A)

    def extra():
        g = compute_geometry(jax.lax.stop_gradient(vertices), faces)
        H = 0.5 * jnp.sign(dot_last(K, g.vertex_normal)) * safe_norm(K)
        return (2.0 * kappa_b * jnp.sum((H0 * H0 - 2.0 * H0 * H) * A)
                + kappa_G * jnp.sum(g.angle_defect))

    return eb + jax.lax.cond(jnp.all(jnp.asarray(H0) == 0) & jnp.all(jnp.asarray(kappa_G) == 0),
                             lambda: jnp.zeros((), eb.dtype), extra)


def area_penalty(total_area, kappa_a, A0):
    """``E_a = kappa_a (A - A0)^2 / A0`` (eq. 2) of the total area A (length^2)."""
    return kappa_a * (total_area - A0) ** 2 / A0


def volume_penalty(volume, kappa_v, V0):
    """``E_v = kappa_v (V - V0)^2 / V0`` (eq. 3) of the enclosed volume V (length^3)."""
    return kappa_v * (volume - V0) ** 2 / V0


def area_from_geometry(geom: Geometry, kappa_a, A0):
    """``E_a = kappa_a (A - A0)^2 / A0`` (eq. 2)."""
    check_mesh_arrays(geom=geom, where="energies.area_from_geometry")
    return area_penalty(geom.area, kappa_a, A0)


def volume_from_geometry(geom: Geometry, kappa_v, V0):
    """``E_v = kappa_v (V - V0)^2 / V0`` (eq. 3)."""
    check_mesh_arrays(geom=geom, where="energies.volume_from_geometry")
    return volume_penalty(geom.volume, kappa_v, V0)


def _distance(vertices, center, radius):
    r = vertices - jnp.reshape(center, (1, 3))
    return jnp.sqrt(jnp.sum(r * r, axis=-1)) - radius


def adhesion_from_geometry(geom: Geometry, vertices, center, radius, U, rho):
    """``E_ad = sum_i morse(d_i) A_i`` with ``d_i = |x_i - c| - R_p`` (eq. 14)."""
    check_mesh_arrays(vertices, center=center, geom=geom, where="energies.adhesion_from_geometry")
    d = _distance(vertices, center, radius)
    return jnp.sum(morse(d, U, rho) * geom.vertex_area)


def chi_from_unit_adhesion(e_unit, radius):
    """``chi = -E_ad / (4 pi U R_p^2)`` from ``e_unit = E_ad / U`` (the one place
    the normalisation of the wrapping fraction is written)."""
    return -e_unit / (4.0 * jnp.pi * radius ** 2)


def wrapping_fraction_from_geometry(geom: Geometry, vertices, center, radius, rho):
    """``chi = -E_ad / (4 pi U R_p^2)``; independent of U (0 free, 1 fully wrapped)."""
    check_mesh_arrays(vertices, center=center, geom=geom, where="energies.wrapping_fraction_from_geometry")
    d = _distance(vertices, center, radius)
    return chi_from_unit_adhesion(jnp.sum(morse(d, 1.0, rho) * geom.vertex_area), radius)


# --------------------------------------------------------------------------
# the adhesion integrated over each triangle (equilibrium mode)

ADHESION_RULES = ("vertex", "quad1", "quad4", "quad9", "quad16", "quad64")
"""How the Morse adhesion (and chi) is integrated over the membrane:

* ``"vertex"``: eq. (14), ``sum_i morse(d_i) A_i`` with the mixed vertex areas (the paper's);
* ``"quadN"``: over each triangle by an N-point rule (`triangle_rule`) of the *linearly
  interpolated distance* ``d(p) = sum_j lambda_j(p) d_j``: ``sum_t A_t sum_q w_q morse(d_q)``.
  Interpolating d, not the positions, keeps the quadrature points on the membrane's own
  distance field: the positions of a flat level-3 triangle lying on the particle would put
  interior points 1.3 rho inside it (measured outside the package).

Both are the same integral of the same potential in the continuum; they differ at the scale
of one edge, where the Morse range rho = 0.01 sits (the level-4 edge is 0.05)."""


def triangle_rule(n_points: int):
    """The composite midpoint rule with ``n_points = n^2`` points on a triangle (host numpy).

    The triangle is cut into n^2 congruent sub-triangles (n per edge); each point is a
    sub-triangle's centroid, with weight ``1 / n^2``. Returns ``(bary (Q, 3), weights (Q,))``,
    barycentric coordinates summing to 1. Exact for linear integrands; second order in the
    sub-triangle size for smooth ones. ``n_points = 1``: the centroid.
    """
    n = int(round(math.sqrt(n_points)))
    if n < 1 or n * n != n_points:
        raise ValueError(f"a triangle rule has n^2 points (1, 4, 9, 16, ...), got {n_points!r}")
    pts = []
    for i in range(n):
        for j in range(n - i):      # upward sub-triangles: corners (i, j), (i+1, j), (i, j+1) in steps 1/n
            pts.append(((i + 1.0 / 3.0) / n, (j + 1.0 / 3.0) / n))
            if i + j < n - 1:       # the downward one beside it: (i+1, j), (i, j+1), (i+1, j+1)
                pts.append(((i + 2.0 / 3.0) / n, (j + 2.0 / 3.0) / n))
    a = np.asarray(pts, np.float64)
    bary = np.stack([1.0 - a[:, 0] - a[:, 1], a[:, 0], a[:, 1]], axis=1)
    return bary, np.full(len(bary), 1.0 / len(bary))


def _rule_points(rule: str) -> int:
    if rule not in ADHESION_RULES or rule == "vertex":
        raise ValueError(f"a quadrature rule must be one of {ADHESION_RULES[1:]}, got {rule!r}")
    return int(rule[4:])


def unit_adhesion_quadrature(face_area, d, faces, rho, rule: str = "quad4"):
    """``E_ad / U`` by triangle quadrature of the interpolated distance; scalar.

    Args:
      face_area: ``(F,)`` triangle areas A_t; d: ``(V,)`` distance of each vertex to the
        particle surface, ``|x_i - c| - R_p`` (length); faces: ``(F, 3)`` int; rho: range;
      rule: ``"quadN"`` of `ADHESION_RULES`.

    Returns ``sum_t A_t sum_q w_q morse(sum_j lambda_qj d_tj, 1, rho)`` (area): the sum of
    `unit_adhesion_faces`.
    """
    return jnp.sum(unit_adhesion_faces(face_area, d, faces, rho, rule))


def unit_adhesion_faces(face_area, d, faces, rho, rule: str = "quad4"):
    """``(F,)`` each triangle's part of `unit_adhesion_quadrature`:
    ``A_t sum_q w_q morse(sum_j lambda_qj d_tj, 1, rho)`` (area). Arguments as there; ``faces``
    may be any list of triangles of the mesh (``face_area`` of the same length)."""
    bary, w = triangle_rule(_rule_points(rule))
    dq = d[faces] @ jnp.asarray(bary.T, d.dtype)                # (F, Q)
    return face_area * (morse(dq, 1.0, rho) @ jnp.asarray(w, d.dtype))


def adhesion_quadrature(vertices, faces, center, radius, U, rho, rule: str = "quad4"):
    """Morse adhesion of the membrane with one particle, integrated over each triangle
    (`ADHESION_RULES`); scalar. Arguments as `adhesion`; ``chi = -E / (4 pi U R_p^2)``."""
    check_mesh_arrays(vertices, faces, center=center, where="energies.adhesion_quadrature")
    g = compute_geometry(vertices, faces)
    return U * unit_adhesion_quadrature(g.face_area, _distance(vertices, center, radius), faces, rho, rule)


# --------------------------------------------------------------------------
# public: pure functions of positions


def bending(vertices, faces, kappa_b, H0=0.0, kappa_G=0.0):
    """Helfrich bending energy (eq. 1) of the mesh; scalar.

    Args:
      vertices: ``(V, 3)``; faces: ``(F, 3)`` int32.
      kappa_b: bending modulus (energy). H0: spontaneous mean curvature (1/length).
      kappa_G: Gaussian modulus; its term is ``kappa_G * 2 pi chi_Euler``,
        a constant for a closed genus-0 mesh (Gauss–Bonnet), with zero force.
    """
    check_mesh_arrays(vertices, faces, where="energies.bending")
    return bending_from_geometry(compute_geometry(vertices, faces), kappa_b, H0, kappa_G)


def area(vertices, faces, kappa_a, A0):
    """Area penalty ``kappa_a (A - A0)^2 / A0`` (eq. 2); scalar."""
    check_mesh_arrays(vertices, faces, where="energies.area")
    return area_from_geometry(compute_geometry(vertices, faces), kappa_a, A0)


def volume(vertices, faces, kappa_v, V0):
    """Volume penalty ``kappa_v (V - V0)^2 / V0`` (eq. 3); scalar."""
    check_mesh_arrays(vertices, faces, where="energies.volume")
    return volume_from_geometry(compute_geometry(vertices, faces), kappa_v, V0)


def adhesion(vertices, faces, center, radius, U, rho):
    """Morse adhesion energy of the membrane with one particle (eqs. 14–15); scalar.

    Args:
      center: ``(3,)`` particle centre; radius: R_p; U: well depth per area
        (use `adhesion_strength` for ``u kappa_b / R_p^2``); rho: range.
    """
    check_mesh_arrays(vertices, faces, center=center, where="energies.adhesion")
    return adhesion_from_geometry(compute_geometry(vertices, faces), vertices, center,
                                  radius, U, rho)


def wrapping_fraction(vertices, faces, center, radius, rho):
    """Effective wrapping fraction ``chi = -E_ad / (4 pi U R_p^2)`` (paper §3.1); scalar."""
    check_mesh_arrays(vertices, faces, center=center, where="energies.wrapping_fraction")
    return wrapping_fraction_from_geometry(compute_geometry(vertices, faces), vertices,
                                           center, radius, rho)


def umbrella_bias(chi, target, k_chi):
    """Harmonic umbrella bias ``k_chi / 2 (chi - target)^2`` on the wrapping fraction."""
    return 0.5 * k_chi * (chi - target) ** 2


def distance_bias(centers, target, k_dist):
    """Harmonic umbrella bias ``k_dist / 2 (|c_0 - c_1| - target)^2`` on the distance between the
    centres of two particles (the second coordinate of a two-particle window).

    Args:
      centers: ``(2, 3)`` [length]; target: the distance d* [length]; k_dist: stiffness
        [energy/length^2]. Returns a scalar energy.
    """
    check_mesh_arrays(centers=centers, where="energies.distance_bias")
    if centers.shape[0] != 2:
        raise ValueError(f"energies.distance_bias: needs two particles' centres (2, 3), got {centers.shape}")
    d = jnp.sqrt(jnp.sum((centers[0] - centers[1]) ** 2))
    return 0.5 * k_dist * (d - target) ** 2


def tether_potential(length, k_t, l_min, l_max, l_ref):
    """Flat-bottomed tether on an edge length: ``k_t [max(0, l - l_max)^2 + max(0, l_min - l)^2] / l_ref^2``.

    Zero for ``l_min <= l <= l_max``; outside, a harmonic wall of stiffness ``2 k_t / l_ref^2``
    (energy/length^2). The potential is C1 (value and first derivative continuous, the second
    jumps at the bounds): all that the Brownian dynamics' gradient and a Metropolis energy change
    need. The regulariser of dynamically triangulated (Monte Carlo) membranes, in soft form.

    Args:
      length: edge lengths, any shape [length]; k_t: stiffness [energy]; l_min, l_max: the bounds
        [length], ``0 <= l_min < l_max``; l_ref: the reference length of the stiffness [length].
    Returns the energy of each edge (the shape of ``length``).
    """
    over = jnp.maximum(length - l_max, 0.0)
    under = jnp.maximum(l_min - length, 0.0)
    return k_t * (over * over + under * under) / (l_ref * l_ref)


def tether(vertices, faces, k_t, l_min, l_max, l_ref):
    """Tether energy of a closed mesh: `tether_potential` summed over its edges (a scalar, energy).

    Every edge of a closed manifold mesh is the side of two faces, so the sum over the ``3F``
    face sides counts it twice: the energy is half that sum (no edge list is needed, and a flip
    of a-b into c-d changes it by ``V(|x_c - x_d|) - V(|x_a - x_b|)``: `flips.flip_energy_changes`).

    Args:
      vertices: ``(V, 3)`` [length]; faces: ``(F, 3)`` int (closed, oriented); k_t, l_min, l_max,
        l_ref: as `tether_potential`.
    """
    check_mesh_arrays(vertices, faces, where="energies.tether")
    length = jnp.sqrt(jnp.stack(face_data(vertices, faces).l2))     # (3, F): the sides of every face
    return 0.5 * jnp.sum(tether_potential(length, k_t, l_min, l_max, l_ref))


def excluded_volume(centers, radii, k_ev):
    """Particle–particle excluded volume ``sum_{p<q} k_ev/2 overlap_pq^2``.

    Args:
      centers: ``(P, 3)``; radii: ``(P,)``; k_ev: stiffness (energy/length^2).
    ``overlap_pq = max(0, R_p + R_q - |c_p - c_q|)``; the force is linear in it.
    """
    check_mesh_arrays(centers=centers, where="energies.excluded_volume")
    diff = centers[:, None, :] - centers[None, :, :]
    P = centers.shape[0]
    eye = jnp.eye(P, dtype=bool)
    dist = jnp.sqrt(jnp.where(eye, 1.0, jnp.sum(diff * diff, axis=-1)))
    ov = jnp.where(eye, 0.0, jnp.maximum(0.0, radii[:, None] + radii[None, :] - dist))
    return 0.25 * k_ev * jnp.sum(ov * ov)  # each pair counted twice


def reduced_volume(area_, volume_):
    """``v = 6 sqrt(pi) V / A^(3/2)`` (1 for a sphere)."""
    return 6.0 * jnp.sqrt(jnp.pi) * volume_ / area_ ** 1.5
