"""Metropolis edge flips: the exact energy change of flipping edges of a mesh whose vertices stay put.

The jitted half of the Metropolis flip sweep that a finite-temperature window can use in place of
the host's Delaunay flips between blocks (`engine.metropolis_flip_sweep` is the host half, which
draws the proposals, picks the candidates and applies the accepted flips; docs/thermal.md).

Flipping the edge ``a-b`` of the faces ``(a, b, c)`` and ``(b, a, d)`` replaces them with
``(a, d, c)`` and ``(d, b, c)`` (`remesh.EdgeTopology`). With the positions held, the energy
``E = dynamics.gradient_energy`` (the energy the Brownian dynamics samples) changes in two ways:

* **locally**: the bending energy ``sum_i 0.5 kappa_b |K_i|^2 A_i`` of the four vertices
  ``a, b, c, d``. ``A_i`` and ``L_i = sum_j (cot a_ij + cot b_ij)(x_i - x_j) = 2 A_i K_i`` are sums
  over the corners of a vertex's faces (`geometry.gradient_corner_columns`), so a vertex's new
  sums are its old ones minus the columns of the two removed faces plus those of the two new faces.
  No other vertex has a face that changes. With the edge tether (`dynamics.Terms.tether`,
  `energies.tether`, a sum over edges), the edge a-b goes and c-d comes:
  ``V(|x_c - x_d|) - V(|x_a - x_b|)`` of `energies.tether_potential`.
* **through three collective sums** ``S = (A, V, E_ad,p / U_p)``: the total area, the enclosed
  volume and each particle's unit adhesion, each a sum over faces (the area, the volume and, with
  the ``"quadN"`` rules, `energies.unit_adhesion_faces`) or over vertices (the ``"vertex"`` rule's
  ``morse(d_i) A_i``, which changes with the four vertex areas). The energy of the sums
  ``G(S)`` (area and volume penalties, adhesion ``-chi 4 pi U R_p^2``, the umbrella bias on chi)
  is `dynamics.collective_energies`, the function `dynamics.energy_terms` is built on.
  The excluded volume and the distance bias see only the particles: a flip does not change them,
  nor the Gaussian term ``kappa_G sum_i G_i A_i = 2 pi kappa_G chi_Euler`` (Gauss-Bonnet: the
  total angle defect of a closed mesh is a topological constant).

The spontaneous-curvature part (H0 != 0) needs the sign of ``K_i . n_i`` with the angle-weighted
normals, which this kernel does not carry: the host refuses it (`engine.metropolis_flip_sweep`).

Candidates whose quads share no vertex do not change each other's local sums, so their local
changes are computed side by side; the collective sums couple them, so the Metropolis tests run
in candidate order in a ``lax.scan`` that carries S: candidate c's change is
``dE_c = dLocal_c + G(S + dS_c) - G(S)`` with the S left by the flips accepted before it, and it
is accepted when ``u_c < exp(-dE_c / kT)`` (always when dE_c <= 0; at kT = 0 only then).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import dynamics as D
from . import energies as E
from .geometry import (check_mesh_arrays, curvature_vector_from_sums, face_data, face_volume_terms,
                       gradient_corner_columns, gradient_geometry)

__all__ = ["FlipTest", "flip_energy_changes", "QUAD_COLUMNS"]

QUAD_COLUMNS = ("a", "b", "c", "d", "face_abc", "face_bad")
"""The columns of a candidate row of `flip_energy_changes`: the edge ``a-b``, its opposite corners
c (in the face that runs a -> b) and d, and the indices of the faces ``(a, b, c)`` and
``(b, a, d)`` (`remesh.EdgeTopology`'s ``edges``, ``opposite`` and ``faces``)."""


class FlipTest(NamedTuple):
    """What `flip_energy_changes` returns, one entry per candidate ``(K,)``.

    accepted: bool, the flips the Metropolis tests accepted (in candidate order).
    dE: the energy change of flipping candidate c after the accepted flips before it (energy;
      0 for the padding).
    sound: bool, the flip keeps the two new triangles non-degenerate and facing the way the two
      old ones face (every new normal has a positive dot product with every old one: a symmetric
      test, the same for the flip and for its reverse); a flip that is not sound is refused.
    """

    accepted: jax.Array
    dE: jax.Array
    sound: jax.Array


def _vertex_bending(sums, kappa_b):
    """``0.5 kappa_b |K_i|^2 A_i`` of vertices given their sums ``(..., 4)`` = (A_i, L_i): the
    per-vertex terms of `energies.bending_for_gradient` (H0 = 0)."""
    shape = sums.shape[:-1]
    A = sums.reshape(-1, 4)[:, 0]
    K = curvature_vector_from_sums(sums.reshape(-1, 4)[:, 1:4], A)
    return (0.5 * kappa_b * jnp.sum(K * K, axis=-1) * A).reshape(shape)


def _collective(S, p: D.Params, t: D.Terms):
    """``G(S)``: the energy of the collective sums ``S = (A, V, E_ad,p / U_p ...)``."""
    ea, ev, ead, ebias, _ = D.collective_energies(S[0], S[1], S[2:], p, t)
    return ea + ev + ead + ebias


def flip_energy_changes(x, centers, faces, quads, uniforms, valid, p: D.Params, t: D.Terms) -> FlipTest:
    """Metropolis tests of K candidate edge flips of a mesh with fixed positions (module docstring).

    Args:
      x: ``(V, 3)`` positions; centers: ``(P, 3)`` particle centres; faces: ``(F, 3)`` int, the
        triangulation before the flips.
      quads: ``(K, 6)`` int, one candidate per row (`QUAD_COLUMNS`); the candidates' quads
        ``{a, b, c, d}`` must be vertex-disjoint and each flip combinatorially admissible (the new
        edge c-d not an edge yet, a and b of degree >= 4): the host's job
        (`remesh.disjoint_flip_candidates`).
      uniforms: ``(K,)`` uniform random numbers in [0, 1), one per candidate.
      valid: ``(K,)`` bool, False for the rows that only pad K to a fixed size.
      p: `dynamics.Params` of the window (``p.kT`` the temperature, ``p.H0`` must be 0);
      t: its `dynamics.Terms`.

    Returns:
      a `FlipTest`; ``dE`` is ``gradient_energy(flipped) - gradient_energy(before)`` of each
      candidate's flip with the earlier accepted ones applied (to round-off).
    """
    check_mesh_arrays(x, faces, centers=centers, where="flips.flip_energy_changes")
    K = quads.shape[0]
    # the sums of every vertex and the collective sums before the flips, as gradient_energy has them
    gg = gradient_geometry(x, faces)
    # its per-vertex sums of the corner columns: A_i and L_i = 2 A_i K_i  (V, 4)
    vs = jnp.concatenate([gg.vertex_area[:, None], 2.0 * gg.vertex_area[:, None] * gg.K], axis=1)
    unit0 = D.unit_adhesions(gg, x, centers, faces, p, t) if t.adhesion else jnp.zeros((0,), x.dtype)
    S0 = jnp.concatenate([jnp.stack([gg.area, gg.volume]), unit0])
    # the two old and the two new faces of every candidate: (4K, 3)
    a, b, c, d = (quads[:, i] for i in range(4))
    sub = jnp.concatenate([faces[quads[:, 4]], faces[quads[:, 5]], jnp.stack([a, d, c], axis=1),
                           jnp.stack([d, b, c], axis=1)])
    fc = face_data(x, sub)
    cols = jnp.stack([jnp.stack(col, axis=-1) for col in gradient_corner_columns(fc)], axis=-1)   # (4K, 3, 4)
    cols = jnp.moveaxis(cols.reshape(4, K, 3, 4), 0, 1)                                              # (K, 4, 3, 4)
    vid = jnp.moveaxis(sub.reshape(4, K, 3), 0, 1)                                                   # (K, 4, 3)
    quad = quads[:, :4]
    sign = jnp.asarray([-1.0, -1.0, 1.0, 1.0], x.dtype)
    hit = (vid[:, :, :, None] == quad[:, None, None, :]).astype(x.dtype)                             # (K, 4, 3, 4)
    delta = jnp.einsum("kfcq,f,kfcm->kqm", hit, sign, cols)                                          # (K, 4, 4)
    old = vs[quad]
    new = old + delta
    zero = jnp.zeros((K,), x.dtype)
    d_local = (jnp.sum(_vertex_bending(new, p.kappa_b) - _vertex_bending(old, p.kappa_b), axis=1)
               if t.bending else zero)
    if t.tether:   # the edge a-b goes, c-d comes (energies.tether)
        def v(i, j):
            return E.tether_potential(jnp.sqrt(jnp.sum((x[i] - x[j]) ** 2, axis=-1)), p.k_tether, p.tether_min,
                                      p.tether_max, p.tether_ref)
        d_local = d_local + (v(c, d) - v(a, b))
    # the change of the collective sums
    half = (0.5 * fc.dbl).reshape(4, K)
    vol = face_volume_terms(fc).reshape(4, K)
    parts = [(half[2] + half[3]) - (half[0] + half[1]), ((vol[2] + vol[3]) - (vol[0] + vol[1])) / 6.0]
    if t.adhesion:
        dist = D.surface_distances(x, centers, p.radius)                                            # (P, V)
        if t.adhesion_rule == "vertex":
            m = E.morse(dist[:, quad], 1.0, p.rho[:, None, None])                                   # (P, K, 4)
            unit = jnp.sum(m * delta[None, :, :, 0], axis=-1)                                        # (P, K)
        else:
            per = jax.vmap(lambda dp, rho: E.unit_adhesion_faces(0.5 * fc.dbl, dp, sub, rho, t.adhesion_rule))(
                dist, p.rho).reshape(-1, 4, K)
            unit = (per[:, 2] + per[:, 3]) - (per[:, 0] + per[:, 1])
        parts += list(unit)
    dS = jnp.stack(parts, axis=1)                                                                    # (K, 2 + P)
    # soundness: the new triangles face the way the old ones do (and are not degenerate)
    n = jnp.stack(fc.n, axis=-1).reshape(4, K, 3)
    dots = [jnp.sum(n[i] * n[j], axis=-1) for i in (2, 3) for j in (0, 1)]
    sound = (dots[0] > 0) & (dots[1] > 0) & (dots[2] > 0) & (dots[3] > 0)
    sound = sound & (fc.dbl.reshape(4, K)[2] > 0) & (fc.dbl.reshape(4, K)[3] > 0)
    ok = valid & sound
    kT = jnp.asarray(p.kT, x.dtype)
    hot = kT > 0
    safe_kT = jnp.where(hot, kT, 1.0)

    def test(carry, inp):
        S, G = carry
        ds, dl, ok_c, u = inp
        G_new = _collective(S + ds, p, t)
        dE = dl + (G_new - G)
        acc = ok_c & ((dE <= 0) | (hot & (u < jnp.exp(-dE / safe_kT))))
        return (jnp.where(acc, S + ds, S), jnp.where(acc, G_new, G)), (acc, dE)

    _, (accepted, dE) = jax.lax.scan(test, (S0, _collective(S0, p, t)), (dS, d_local, ok, uniforms.astype(x.dtype)))
    return FlipTest(accepted=accepted, dE=jnp.where(valid, dE, 0.0), sound=sound & valid)
