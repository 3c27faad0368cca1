"""Forces on the membrane vertices: the paper's analytic formulas and autodiff.

Each function mirrors the energy of the same name in `jaxvesicle.energies`
(same arguments) and returns a ``(V, 3)`` force array (energy / length).

Analytic mode (the paper's, §2.3–2.5):

* `bending` — eqs. (8)–(9): ``f_i = 2 kappa_b [2(H_i - H0)(H_i^2 + H0 H_i - G_i)
  + (Lap H)_i] n_i A_i`` with the angle-weighted outward normal n_i and the
  signed H of SPEC §1 (sphere: H = +1/R). **Sign convention**: with these
  conventions eq. (8) as printed points along ``-grad E_b`` (a bump of
  high H has Lap H < 0 and is pushed back inward); this was decided by the
  tests against ``jax.grad`` (tests/test_forces.py), which measure the
  remaining difference: (8) is a discretised *continuum* variation, not the
  gradient of the discrete energy, so it differs from ``-grad E_b`` by a
  discretisation error that shrinks under refinement on smooth shapes.
* `area` — eqs. (10)–(11), exact: the cotangent formula is the gradient of
  the mesh area.
* `volume` — eqs. (12)–(13), exact.
* `adhesion` — eq. (16), the full membrane force ``-grad E_ad`` including the
  variation of the mixed vertex areas, hand-derived (see
  `geometry.weighted_area_gradient`); exact to round-off.
* `adhesion_on_particle` — the reaction on the particle, Morse part only
  (paper §2.5): ``F_p = sum_i morse'(d_i) A_i r_i``; with the areas held
  fixed, this is ``-dE_ad/dc``.

Autodiff mode: `autodiff` turns any energy into ``-jax.grad`` of it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import energies as _E
from .geometry import (Geometry, check_mesh_arrays, compute_geometry, cot_edge_terms, dot_last, face_data,
                       laplace_beltrami, scatter_face_columns, volume_gradient, weighted_area_gradient,
                       weighted_area_gradient_from_face_data)

__all__ = [
    "FORCE_MODES", "bending", "area", "volume", "adhesion", "adhesion_on_particle",
    "autodiff", "bending_from_geometry", "area_from_geometry", "volume_from_geometry",
    "adhesion_from_geometry", "adhesion_on_particle_from_geometry", "unit_vectors",
    "membrane_from_geometry", "total",
]

#: the two ways a force can be computed
FORCE_MODES = ("analytic", "autodiff")


def autodiff(energy_fn):
    """``-grad`` of ``energy_fn(vertices, *args)`` with respect to the vertices.

    Example: ``forces.autodiff(energies.bending)(x, faces, kappa_b)`` is the
    exact force of the discrete bending energy.
    """
    g = jax.grad(energy_fn)

    def force(vertices, *args, **kwargs):
        return -g(vertices, *args, **kwargs)

    force.__name__ = f"autodiff_{getattr(energy_fn, '__name__', 'energy')}"
    force.__doc__ = f"-grad of {getattr(energy_fn, '__name__', 'energy')} (autodiff mode)."
    return force


def unit_vectors(vertices, center):
    """Unit vectors ``r_i = (x_i - c)/|x_i - c|`` ``(V, 3)`` and distances ``(V,)``."""
    check_mesh_arrays(vertices, center=center, where="forces.unit_vectors")
    r = vertices - jnp.reshape(center, (1, 3))
    dist = jnp.sqrt(dot_last(r, r))
    return r / dist[:, None], dist


# --------------------------------------------------------------------------
# from a Geometry


def bending_from_geometry(geom: Geometry, faces, kappa_b, H0=0.0):
    """Eqs. (8)–(9) from a `Geometry`; ``(V, 3)``. (kappa_G gives no force.)"""
    check_mesh_arrays(faces=faces, geom=geom, where="forces.bending_from_geometry")
    H, G = geom.H, geom.G
    lapH = laplace_beltrami(H, None, faces, geom)
    dens = 2.0 * kappa_b * (2.0 * (H - H0) * (H * H + H0 * H - G) + lapH)
    return (dens * geom.vertex_area)[:, None] * geom.vertex_normal


def area_from_geometry(geom: Geometry, kappa_a, A0):
    """Eqs. (10)–(11): ``-kappa_a 2(A - A0)/A0 dA/dx_i``; ``(V, 3)``."""
    check_mesh_arrays(geom=geom, where="forces.area_from_geometry")
    return -(2.0 * kappa_a * (geom.area - A0) / A0) * (geom.K * geom.vertex_area[:, None])


def volume_from_geometry(geom: Geometry, faces, kappa_v, V0):
    """Eqs. (12)–(13): ``-kappa_v 2(V - V0)/V0 dV/dx_i``; ``(V, 3)``."""
    check_mesh_arrays(faces=faces, geom=geom, where="forces.volume_from_geometry")
    return -(2.0 * kappa_v * (geom.volume - V0) / V0) * volume_gradient(None, faces, geom)


def adhesion_from_geometry(geom: Geometry, vertices, faces, center, radius, U, rho,
                           scale=1.0):
    """Eq. (16), ``-grad E_ad`` with the area variation; ``(V, 3)``.

    ``scale`` multiplies the whole force; the umbrella bias on chi uses it
    (``grad E_bias = -k (chi - chi*) / (4 pi U R^2) grad E_ad``).
    """
    check_mesh_arrays(vertices, faces, center=center, geom=geom, where="forces.adhesion_from_geometry")
    rhat, dist = unit_vectors(vertices, center)
    d = dist - radius
    direct = (_E.morse_derivative(d, U, rho) * geom.vertex_area)[:, None] * rhat
    via_area = weighted_area_gradient(_E.morse(d, U, rho), vertices, faces, geom)
    return -scale * (direct + via_area)


def adhesion_on_particle_from_geometry(geom: Geometry, vertices, center, radius, U, rho):
    """Reaction force on the particle, Morse part only (paper §2.5); ``(3,)``."""
    check_mesh_arrays(vertices, center=center, geom=geom, where="forces.adhesion_on_particle_from_geometry")
    rhat, dist = unit_vectors(vertices, center)
    d = dist - radius
    return jnp.sum((_E.morse_derivative(d, U, rho) * geom.vertex_area)[:, None] * rhat, axis=0)


def membrane_from_geometry(geom: Geometry, vertices, faces, *, kappa_b=None, H0=0.0,
                           kappa_a=None, A0=None, kappa_v=None, V0=None, area_weights=None):
    """Sum of the analytic membrane forces of the enabled terms, ``(V, 3)``, fused.

    Equal to round-off to
    ``bending_from_geometry(geom, faces, kappa_b, H0)``
    ``+ area_from_geometry(geom, kappa_a, A0)``
    ``+ volume_from_geometry(geom, faces, kappa_v, V0)``
    ``- weighted_area_gradient(area_weights, vertices, faces)``,
    each term included only when its modulus (or ``area_weights``) is given
    (None leaves it out; the choice is static). With ``area_weights`` the
    Morse energy density ``morse(d_i)`` at each vertex, the last term is the
    area-variation part of the adhesion force (eq. 16); its direct part
    ``-sum_i morse'(d_i) A_i r_i`` is a vertex field the caller adds.

    Args:
      geom: `compute_geometry(vertices, faces)`.
      vertices: ``(V, 3)``; faces: ``(F, 3)`` int32.
      kappa_b, H0: bending modulus and spontaneous curvature (eqs. 8-9).
      kappa_a, A0 / kappa_v, V0: area / volume penalty moduli and targets.
      area_weights: ``(V,)`` weights w_i of ``sum_i w_i A_i`` (energy / area).

    Every per-corner contribution (the cotangent Laplacian of H, the volume
    gradient and the mixed-area variation) is summed per corner first and
    reaches the vertices in one scatter, instead of one scatter per term.
    """
    check_mesh_arrays(vertices, faces, geom=geom, where="forces.membrane_from_geometry")
    nv = vertices.shape[0]
    fc = face_data(vertices, faces)
    cot = fc.cot
    cols = []
    if kappa_b is not None:
        Hc = tuple(geom.H[faces[:, k]] for k in range(3))
        cols.append(list(cot_edge_terms(cot, Hc)))   # sum_j (cot a+cot b)(H_i - H_j) per corner
    corner = None
    if kappa_v is not None:
        coef = -(2.0 * kappa_v * (geom.volume - V0) / V0)
        an = [(0.5 * fc.dbl) * (fc.n[c] / fc.dbl) / 3.0 for c in range(3)]   # A_t n_t / 3
        corner = [[coef * an[c]] * 3 for c in range(3)]
    if area_weights is not None:
        wc = tuple(area_weights[faces[:, k]] for k in range(3))
        wag = weighted_area_gradient_from_face_data(fc, wc)
        corner = ([[-g for g in col] for col in wag] if corner is None
                  else [[corner[c][k] - wag[c][k] for k in range(3)] for c in range(3)])
    if corner is not None:
        cols.extend(corner)
    vs = scatter_face_columns(cols, faces, nv) if cols else None
    fx = jnp.zeros_like(vertices)
    if kappa_b is not None:
        H, G, A = geom.H, geom.G, geom.vertex_area
        lapH = -vs[:, 0] / (2.0 * A)
        dens = 2.0 * kappa_b * (2.0 * (H - H0) * (H * H + H0 * H - G) + lapH)
        fx = fx + (dens * A)[:, None] * geom.vertex_normal
    if kappa_a is not None:
        fx = fx + area_from_geometry(geom, kappa_a, A0)
    if corner is not None:
        fx = fx + vs[:, len(cols) - 3:]
    return fx


# --------------------------------------------------------------------------
# public: same signatures as the energies


def bending(vertices, faces, kappa_b, H0=0.0, kappa_G=0.0):
    """Analytic bending force, eqs. (8)–(9); ``(V, 3)``. kappa_G adds no force."""
    check_mesh_arrays(vertices, faces, where="forces.bending")
    del kappa_G  # Gauss–Bonnet: its energy is constant on a closed mesh
    return bending_from_geometry(compute_geometry(vertices, faces), faces, kappa_b, H0)


def area(vertices, faces, kappa_a, A0):
    """Analytic area force, eqs. (10)–(11); ``(V, 3)``."""
    check_mesh_arrays(vertices, faces, where="forces.area")
    return area_from_geometry(compute_geometry(vertices, faces), kappa_a, A0)


def volume(vertices, faces, kappa_v, V0):
    """Analytic volume force, eqs. (12)–(13); ``(V, 3)``."""
    check_mesh_arrays(vertices, faces, where="forces.volume")
    return volume_from_geometry(compute_geometry(vertices, faces), faces, kappa_v, V0)


def adhesion(vertices, faces, center, radius, U, rho):
    """Analytic adhesion force on the membrane, eq. (16); ``(V, 3)``."""
    check_mesh_arrays(vertices, faces, center=center, where="forces.adhesion")
    return adhesion_from_geometry(compute_geometry(vertices, faces), vertices, faces, center,
                                  radius, U, rho)


def adhesion_on_particle(vertices, faces, center, radius, U, rho):
    """Morse reaction force on the particle centre; ``(3,)``."""
    check_mesh_arrays(vertices, faces, center=center, where="forces.adhesion_on_particle")
    return adhesion_on_particle_from_geometry(compute_geometry(vertices, faces), vertices,
                                              center, radius, U, rho)


def total(vertices, faces, *, kappa_b=None, H0=0.0, kappa_a=None, A0=None, kappa_v=None, V0=None,
          center=None, radius=None, U=None, rho=None):
    """The sum of the analytic forces of the given terms in one fused evaluation; ``(V, 3)``.

    Equal to round-off to ``bending(vertices, faces, kappa_b, H0) + area(vertices, faces,
    kappa_a, A0) + volume(vertices, faces, kappa_v, V0) + adhesion(vertices, faces, center,
    radius, U, rho)`` (a term is left out when its modulus is None; the adhesion needs all of
    ``center (3,)``, ``radius``, ``U``, ``rho``), from one `compute_geometry` and one scatter
    for every per-corner term (`membrane_from_geometry`): what the integrators use
    (`dynamics.compute_forces`). Summing the four public functions in one ``jax.jit`` costs
    more (docs/performance.md, "The fused force and the per-term sum").

    Args:
      vertices: ``(V, 3)`` [length]; faces: ``(F, 3)`` int32.
      kappa_b, H0: bending modulus [energy] and spontaneous curvature [1/length].
      kappa_a, A0 / kappa_v, V0: area / volume penalty moduli [energy] and targets.
      center, radius, U, rho: one particle's centre, radius, adhesion strength [energy/area]
        and Morse range [length] (eq. 14, the vertex rule).
    """
    check_mesh_arrays(vertices, faces, where="forces.total")
    parts = (center, radius, U, rho)
    if any(v is not None for v in parts) and any(v is None for v in parts):
        raise ValueError("forces.total: the adhesion needs center, radius, U and rho together")
    geom = compute_geometry(vertices, faces)
    w = direct = None
    if center is not None:
        check_mesh_arrays(vertices, center=center, where="forces.total")
        rhat, dist = unit_vectors(vertices, center)
        d = dist - radius
        w = _E.morse(d, U, rho)
        direct = (_E.morse_derivative(d, U, rho) * geom.vertex_area)[:, None] * rhat
    fx = membrane_from_geometry(geom, vertices, faces, kappa_b=kappa_b, H0=H0, kappa_a=kappa_a, A0=A0,
                                kappa_v=kappa_v, V0=V0, area_weights=w)
    return fx if direct is None else fx - direct
