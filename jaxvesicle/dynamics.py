"""Overdamped dynamics (paper eq. 18) as pure functions and jitted step blocks.

The model is split the way jit wants it:

* `Terms` — *static* configuration: which energy terms a scene uses, the
  force mode and the frame. Changing it recompiles; a scene compiles only
  the terms it uses ("model only what a scene requires").
* `Params` — *traced* parameters (moduli, targets, dt, drag, particle
  radii and adhesion): sweeping them never recompiles.
* `State` — the evolving pytree: membrane positions, particle centres, step
  count and time.

`euler_step` is one step of the paper's dynamics; the routes in time (Euler,
FIRE, the smoothed heavy ball) are objects in `jaxvesicle.integrators`, whose
`integrators.run_block` advances any of them by ``n_steps`` in one ``lax.scan``
(`frozen_scan`) and returns end-of-block diagnostics (`block_stats`). Nothing
here calls the host. Remeshing happens between blocks (the host loop of
`jaxvesicle.engine`).

Euler (eq. 18): ``x += dt f / gamma``; particles, in the space frame,
``c += dt mu_p (f_p + f_ev)`` (mobility ``mu_p = 1 / gamma_p``, per particle;
``mu_p = 0`` holds a particle fixed) with the Morse-only reaction ``f_p``
(paper §2.5); in the body frame they stay fixed.

Umbrella bias on chi: ``E_bias = k_chi/2 (chi - chi*)^2``. Its membrane force
is ``-k_chi (chi - chi*) dchi/dx = s f_ad`` with the scalar
``s = -k_chi (chi - chi*) / (4 pi U R_p^2)``, so the biased adhesion force is
``(1 + s) f_ad`` and, for momentum balance, the particle reaction is
``(1 + s) f_p``.
"""

from __future__ import annotations

import dataclasses
import math
import jax
import jax.numpy as jnp
import numpy as np

from . import energies as E
from . import forces as Fo
from .geometry import (Geometry, check_mesh_arrays, compute_geometry, corner_coordinates, face_areas,
                       gradient_geometry, scatter_face_columns)

__all__ = ["Terms", "Params", "State", "BlockStats", "make_params", "init_state",
           "energy_terms", "total_energy", "gradient_energy", "compute_forces", "euler_step", "block_stats", "count_inverted", "inverted_faces",
           "frozen_scan", "pytree", "ENERGY_NAMES", "DEFAULT_K_CHI", "DEFAULT_K_EV", "surface_distances",
           "unit_adhesions", "collective_energies", "state_from_arrays", "averaging_drift"]

DEFAULT_K_CHI = 10.0
"""Default umbrella stiffness k_chi (energy). 8 pi kappa_b = 0.25 with Table 1,
so chi stays within ~0.05 of its target against dE/dchi ~ 0.5 while the rank-one
bias stiffness keeps Euler stable at dt = 0.01 on the level-4 mesh."""

DEFAULT_K_EV = 10.0
"""Default particle–particle excluded-volume stiffness k_ev (energy / length^2)."""


def pytree(cls):
    """Register a frozen dataclass whose fields are all pytree children (a class decorator)."""
    names = [f.name for f in dataclasses.fields(cls)]

    def flatten(obj):
        return tuple(getattr(obj, n) for n in names), None

    def unflatten(aux, children):
        return cls(*children)

    jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    return cls


@dataclasses.dataclass(frozen=True)
class Terms:
    """Static model configuration (hashable; part of the compiled program).

    Attributes:
      bending, area, volume: membrane terms (eqs. 1–3).
      n_particles: number of particles P (0: no adhesion at all).
      bias: umbrella bias on each particle's chi.
      distance_bias: umbrella bias on the distance between two particles' centres
        (`energies.distance_bias` with ``Params.k_dist`` and ``Params.dist_target``; needs
        P = 2; part of ``E_bias``): with the chi bias, a two-dimensional umbrella window.
      excluded_volume: particle–particle repulsion (needs P >= 2).
      tether: the flat-bottomed tether on every edge length (`energies.tether` with
        ``Params.k_tether``, ``tether_min``, ``tether_max``, ``tether_ref``; part of ``E_bias``,
        not of ``E_total``: a regulariser of the mesh, not membrane physics, zero while every
        edge lies inside the bounds). What keeps a finite-temperature mesh whole without the
        tangential averaging (`thermal.Tether`).
      frame: ``"body"`` (particles fixed) or ``"space"`` (particles move).
      force_mode: ``"analytic"`` (paper) or ``"autodiff"`` (exact gradient).
      adhesion_rule: how the Morse adhesion and chi are integrated (`energies.ADHESION_RULES`):
        ``"vertex"`` (eq. 14, the paper's) or ``"quadN"`` (each triangle by an N-point rule of
        the interpolated distance; the equilibrium mode's).
      normal_forces: project every membrane force on its vertex normal,
        ``f_i -> (f_i . n_i) n_i`` (the equilibrium mode: tangential placement is left to the
        remesher, as in continuum membrane codes). The fixed points are the states where
        every normal force vanishes; the particle forces are not projected.
      tangential_drift: a rate ``k`` (1 / time, >= 0; 0: off) at which each vertex is moved,
        within the jitted steps, along its tangent plane towards the target of the remesher's
        vertex averaging (`averaging_drift`): the membrane force gains
        ``gamma k P_t (c_i - x_i)``. Not an energy and not physics: tangential placement is a
        gauge of a fluid membrane, so this moves the mesh to the remesher's fixed point while
        the normal forces relax, instead of once per remesh; the normal forces, and with them
        the equilibrium test, are unchanged (the drift is projected on the tangent plane of
        the vertex normal the test uses). Needs ``normal_forces``.
    """

    bending: bool = True
    area: bool = True
    volume: bool = False
    n_particles: int = 0
    bias: bool = False
    distance_bias: bool = False
    excluded_volume: bool = False
    frame: str = "body"
    force_mode: str = "analytic"
    adhesion_rule: str = "vertex"
    normal_forces: bool = False
    tether: bool = False
    tangential_drift: float = 0.0

    def __post_init__(self):
        if not (isinstance(self.tangential_drift, (int, float)) and not isinstance(self.tangential_drift, bool)
                and math.isfinite(self.tangential_drift) and self.tangential_drift >= 0):
            raise ValueError(f"tangential_drift must be a finite rate >= 0 (1 / time; 0: off), got "
                             f"{self.tangential_drift!r}")
        if self.tangential_drift and not self.normal_forces:
            raise ValueError("tangential_drift needs normal_forces=True (it replaces the tangential forces, "
                             "which the normal projection removes)")
        if self.adhesion_rule not in E.ADHESION_RULES:
            raise ValueError(f"adhesion_rule must be one of {E.ADHESION_RULES}, got {self.adhesion_rule!r}")
        if self.frame not in ("body", "space"):
            raise ValueError(f"frame must be 'body' or 'space', got {self.frame!r}")
        if self.force_mode not in Fo.FORCE_MODES:
            raise ValueError(f"force_mode must be one of {Fo.FORCE_MODES}, got {self.force_mode!r}")
        if self.n_particles < 0:
            raise ValueError(f"n_particles must be >= 0, got {self.n_particles}")
        if self.bias and self.n_particles == 0:
            raise ValueError("a bias on chi needs at least one particle")
        if self.distance_bias and self.n_particles != 2:
            raise ValueError(f"a bias on the distance between particles needs exactly two, got n_particles = "
                             f"{self.n_particles}")
        if self.excluded_volume and self.n_particles < 2:
            raise ValueError("excluded volume needs at least two particles")

    @property
    def adhesion(self) -> bool:
        return self.n_particles > 0

    def names(self) -> tuple[str, ...]:
        """The energy terms this configuration compiles."""
        out = [n for n in ("bending", "area", "volume") if getattr(self, n)]
        if self.adhesion:
            out.append("adhesion")
        if self.bias:
            out.append("bias")
        if self.distance_bias:
            out.append("distance_bias")
        if self.excluded_volume:
            out.append("excluded_volume")
        if self.tether:
            out.append("tether")
        return tuple(out)


@pytree
@dataclasses.dataclass(frozen=True)
class Params:
    """Traced parameters (scalars are 0-d arrays; per-particle arrays are (P,)).

    Units: lengths in R_v, energies absolute (Table 1: kappa_b = 0.01).
    """

    kappa_b: jax.Array
    H0: jax.Array
    kappa_G: jax.Array
    kappa_a: jax.Array
    A0: jax.Array
    kappa_v: jax.Array
    V0: jax.Array
    gamma: jax.Array
    dt: jax.Array
    mobility: jax.Array    # (P,) particle mobility 1/gamma_p (0: held fixed)
    radius: jax.Array      # (P,)
    U: jax.Array           # (P,) adhesion energy density
    rho: jax.Array         # (P,)
    chi_target: jax.Array  # (P,)
    k_chi: jax.Array
    k_ev: jax.Array
    kT: jax.Array          # thermal energy of the Brownian route (0: deterministic)
    k_dist: jax.Array      # stiffness of the distance bias (Terms.distance_bias)
    dist_target: jax.Array  # its target distance between the two particles' centres
    k_tether: jax.Array    # stiffness of the edge tether (Terms.tether), energy
    tether_min: jax.Array  # its bounds l_min < l_max (length): zero between them
    tether_max: jax.Array
    tether_ref: jax.Array  # its reference length l_ref (length): walls of stiffness 2 k_tether / l_ref^2


def make_params(*, kappa_b=0.01, H0=0.0, kappa_G=0.0, kappa_a=1.0, A0=4.0 * jnp.pi,
                kappa_v=0.0, V0=4.0 / 3.0 * jnp.pi, gamma=1.0, dt=0.01, gamma_p=100.0,
                mobility=None, radius=(), u=2.0, rho=0.01, chi_target=None, k_chi=DEFAULT_K_CHI,
                k_ev=DEFAULT_K_EV, kT=0.0, k_dist=0.0, dist_target=1.0, k_tether=0.0, tether_min=0.0,
                tether_max=float("inf"), tether_ref=1.0, dtype=jnp.float64) -> Params:
    """`Params` with the paper's Table 1 defaults; validates before tracing.

    ``radius`` is a sequence of particle radii (P,); ``u`` (reduced adhesion,
    ``U = u kappa_b / R_p^2``), ``rho``, ``chi_target``, ``gamma_p`` (particle
    drag, Table 1: 100) and ``mobility`` are scalars or (P,). ``mobility``
    (= 1/gamma_p; 0 holds a particle fixed in the space frame) overrides
    ``gamma_p`` when given. ``kT`` (energy, >= 0) is the temperature of the Brownian route
    (`integrators.Brownian`); the other routes ignore it, and kT = 0 is the deterministic
    dynamics. A traced value: a sweep over kT does not recompile. ``k_dist`` (energy/length^2,
    >= 0) and ``dist_target`` (length, > 0): the distance bias of two particles
    (`Terms.distance_bias`; ignored without it). ``k_tether`` (energy, >= 0), ``tether_min``,
    ``tether_max`` (length, ``0 <= tether_min < tether_max``; the defaults 0 and inf are no wall)
    and ``tether_ref`` (length, > 0): the edge tether (`Terms.tether`, `energies.tether`;
    ignored without it).

    Raises:
      ValueError: non-positive moduli, radii, rho, dt, gamma or gamma_p, a negative or
        non-finite kT, a target chi outside (0, 1), or tether bounds out of order.
    """
    import numpy as np

    radius = np.atleast_1d(np.asarray(radius, dtype=np.float64)) if np.size(radius) else np.zeros(0)
    P = radius.shape[0]

    def per_particle(name, val):
        a = np.broadcast_to(np.asarray(val, dtype=np.float64), (P,)).copy()
        return a

    for name, val in (("kappa_b", kappa_b), ("kappa_a", kappa_a), ("A0", A0), ("V0", V0),
                      ("gamma", gamma), ("dt", dt)):
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"{name} must be positive and finite, got {val!r}")
    for name, val in (("kappa_v", kappa_v), ("k_chi", k_chi), ("k_ev", k_ev), ("kT", kT), ("k_dist", k_dist),
                      ("k_tether", k_tether), ("tether_min", tether_min)):
        if not np.isfinite(val) or val < 0:
            raise ValueError(f"{name} must be non-negative and finite, got {val!r}")
    if not np.isfinite(dist_target) or dist_target <= 0:
        raise ValueError(f"dist_target must be positive and finite, got {dist_target!r}")
    if not np.isfinite(tether_ref) or tether_ref <= 0:
        raise ValueError(f"tether_ref must be positive and finite, got {tether_ref!r}")
    if not tether_max > tether_min:
        raise ValueError(f"tether_max must exceed tether_min (the tether is zero between them), got "
                         f"tether_min = {tether_min!r}, tether_max = {tether_max!r}")
    if (radius <= 0).any() or not np.isfinite(radius).all():
        raise ValueError(f"particle radius must be positive, got {radius.tolist()}")
    u = per_particle("u", u)
    rho = per_particle("rho", rho)
    if (rho <= 0).any():
        raise ValueError(f"Morse range rho must be positive, got {rho.tolist()}")
    if (u < 0).any():
        raise ValueError(f"reduced adhesion u must be non-negative, got {u.tolist()}")
    if mobility is None:
        gp = per_particle("gamma_p", gamma_p)
        if (gp <= 0).any() or not np.isfinite(gp).all():
            raise ValueError(f"particle drag gamma_p must be positive and finite, got {gp.tolist()}")
        mobility = 1.0 / gp
    mobility = per_particle("mobility", mobility)
    if (mobility < 0).any() or not np.isfinite(mobility).all():
        raise ValueError(f"particle mobility must be >= 0 and finite (0 holds a particle fixed), "
                         f"got {mobility.tolist()}")
    if chi_target is None:
        chi_target = np.full((P,), 0.5)
    chi_target = per_particle("chi_target", chi_target)
    if ((chi_target <= 0) | (chi_target >= 1)).any():
        raise ValueError(f"target wrapping fraction chi* must lie in (0, 1), got {chi_target.tolist()}")
    U = u * kappa_b / np.where(radius > 0, radius, 1.0) ** 2
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return Params(kappa_b=c(kappa_b), H0=c(H0), kappa_G=c(kappa_G), kappa_a=c(kappa_a), A0=c(A0),
                  kappa_v=c(kappa_v), V0=c(V0), gamma=c(gamma), dt=c(dt), mobility=c(mobility),
                  radius=c(radius), U=c(U), rho=c(rho), chi_target=c(chi_target),
                  k_chi=c(k_chi), k_ev=c(k_ev), kT=c(kT), k_dist=c(k_dist), dist_target=c(dist_target),
                  k_tether=c(k_tether), tether_min=c(tether_min), tether_max=c(tether_max),
                  tether_ref=c(tether_ref))


@pytree
@dataclasses.dataclass(frozen=True)
class State:
    """Evolving state: ``x (V, 3)``, ``centers (P, 3)``, ``step ()`` int, ``time ()``."""

    x: jax.Array
    centers: jax.Array
    step: jax.Array
    time: jax.Array


def init_state(vertices, centers=None, *, dtype=None) -> State:
    """A `State` at step 0 and time 0; ``centers`` is ``(P, 3)`` or None."""
    x = jnp.asarray(vertices, dtype)
    dtype = x.dtype
    c = jnp.zeros((0, 3), dtype) if centers is None else jnp.asarray(centers, dtype).reshape(-1, 3)
    return State(x=x, centers=c, step=jnp.asarray(0, jnp.int64 if jax.config.jax_enable_x64 else jnp.int32),
                 time=jnp.asarray(0.0, dtype))


def state_from_arrays(arrays, like: State) -> State:
    """The `State` stored in a checkpoint's arrays (``x``, ``centers``, ``step``, ``time``, with any
    leading window axis), in the dtypes of ``like`` (`init_state`'s or a batch's state)."""
    return State(x=jnp.asarray(arrays["x"], like.x.dtype), centers=jnp.asarray(arrays["centers"], like.x.dtype),
                 step=jnp.asarray(arrays["step"], like.step.dtype), time=jnp.asarray(arrays["time"], like.x.dtype))


@pytree
@dataclasses.dataclass(frozen=True)
class BlockStats:
    """End-of-block diagnostics (all traced; per window under vmap).

    Attributes:
      energies ``(7,)``: bending, area, volume, adhesion, bias, excluded
        volume, total (total excludes the bias), in that order (`ENERGY_NAMES`). The bias
        holds the umbrella biases and the edge tether (`Terms.tether`).
      chi ``(P,)``: wrapping fraction of each particle.
      max_force: max_i |f_i| (force per vertex).
      max_force_density: max_i |f_i| / A_i (force per area; mesh independent).
      max_normal_force_density: max_i |f_i . n_i| / A_i, the part that changes
        the shape (tangential forces only slide vertices within the fluid
        membrane; remeshing redistributes them).
      first_bad_step: global step at which positions first became non-finite
        (-1 if none); the block stops updating from there.
      n_inverted: faces whose normal opposes their corners' vertex normals.
      area, volume: of the membrane.
    """

    energies: jax.Array
    chi: jax.Array
    max_force: jax.Array
    max_force_density: jax.Array
    max_normal_force_density: jax.Array
    first_bad_step: jax.Array
    n_inverted: jax.Array
    area: jax.Array
    volume: jax.Array


ENERGY_NAMES = ("E_bending", "E_area", "E_volume", "E_adhesion", "E_bias", "E_ev", "E_total")


# --------------------------------------------------------------------------
# energies and forces of the whole model


def _distances(x, centers, radius):
    """``(P, V)`` unit vectors' parts: r_hat ``(P, V, 3)`` and d ``(P, V)``."""
    rhat, dist = jax.vmap(Fo.unit_vectors, in_axes=(None, 0))(x, centers)
    return rhat, dist - radius[:, None]


def surface_distances(x, centers, radius):
    """``(P, V)`` distance of every vertex to every particle's surface, ``|x_i - c_p| - R_p``
    (length; negative inside). ``x (V, 3)``, ``centers (P, 3)``, ``radius (P,)``."""
    return _distances(x, centers, radius)[1]


def unit_adhesions(geom, x, centers, faces, p: Params, t: Terms):
    """``E_ad,p / U_p`` of every particle ``(P,)`` (area) by the rule of ``t.adhesion_rule``: the
    per-vertex sum ``sum_i morse(d_i, 1, rho) A_i`` (``"vertex"``) or the per-triangle sum of
    `energies.unit_adhesion_faces` (``"quadN"``). ``geom``: the `Geometry` or
    `geometry.GradientGeometry` of ``x, faces``."""
    d = surface_distances(x, centers, p.radius)
    if t.adhesion_rule == "vertex":
        return jnp.sum(E.morse(d, 1.0, p.rho[:, None]) * geom.vertex_area[None, :], axis=1)
    return jax.vmap(lambda dp, rho: E.unit_adhesion_quadrature(geom.face_area, dp, faces, rho, t.adhesion_rule))(
        d, p.rho)


def _chis(geom, x, centers, faces, p: Params, t: Terms):
    return E.chi_from_unit_adhesion(unit_adhesions(geom, x, centers, faces, p, t), p.radius)


def collective_energies(area, volume, unit_adhesion, p: Params, t: Terms):
    """The energy terms that see the membrane only through three collective sums: the total area
    A, the enclosed volume V and the particles' unit adhesions ``E_ad,p / U_p`` ``(P,)``
    (`unit_adhesions`).

    Returns ``(E_area, E_volume, E_adhesion, E_bias, chi)``: the penalties of eqs. (2)-(3), the
    adhesion ``-sum_p chi_p 4 pi U_p R_p^2``, the umbrella bias on chi (without the distance
    bias, a function of the particles alone) and chi ``(P,)``; a term ``t`` leaves out is 0.
    `energy_terms` is built on it, and so is `flips.flip_energy_changes`, which moves the sums
    by each flip's change: the one place these terms are written as functions of the sums.
    """
    zero = jnp.zeros((), jnp.result_type(area))
    ea = E.area_penalty(area, p.kappa_a, p.A0) if t.area else zero
    ev = E.volume_penalty(volume, p.kappa_v, p.V0) if t.volume else zero
    if t.adhesion:
        chi = E.chi_from_unit_adhesion(unit_adhesion, p.radius)
        ead = -jnp.sum(chi * 4.0 * jnp.pi * p.U * p.radius ** 2)
    else:
        chi = jnp.zeros((0,), jnp.result_type(area))
        ead = zero
    ebias = jnp.sum(E.umbrella_bias(chi, p.chi_target, p.k_chi)) if t.bias else zero
    return ea, ev, ead, ebias, chi


def energy_terms(x, centers, faces, p: Params, t: Terms, geom: Geometry | None = None):
    """Energies by term ``(7,)`` (see `ENERGY_NAMES`) and chi ``(P,)``. ``x (V, 3)`` floating,
    ``centers (P, 3)`` floating, ``faces (F, 3)`` integer (checked at trace time)."""
    check_mesh_arrays(x, faces, centers=centers, where="dynamics.energy_terms")
    g = compute_geometry(x, faces) if geom is None else geom
    zero = jnp.zeros((), x.dtype)
    eb = E.bending_from_geometry(g, p.kappa_b, p.H0, p.kappa_G) if t.bending else zero
    unit = unit_adhesions(g, x, centers, faces, p, t) if t.adhesion else jnp.zeros((0,), x.dtype)
    ea, ev, ead, ebias, chi = collective_energies(g.area, g.volume, unit, p, t)
    if t.distance_bias:
        ebias = ebias + E.distance_bias(centers, p.dist_target, p.k_dist)
    if t.tether:
        ebias = ebias + E.tether(x, faces, p.k_tether, p.tether_min, p.tether_max, p.tether_ref)
    eev = E.excluded_volume(centers, p.radius, p.k_ev) if t.excluded_volume else zero
    total = eb + ea + ev + ead + eev
    return jnp.stack([eb, ea, ev, ead, ebias, eev, total]), chi


def total_energy(x, centers, faces, p: Params, t: Terms):
    """Total energy including the bias: ``E_total + E_bias`` of `energy_terms`."""
    e, _ = energy_terms(x, centers, faces, p, t)
    return e[6] + e[4]


def gradient_energy(x, centers, faces, p: Params, t: Terms):
    """`total_energy` (``E_total + E_bias``, a scalar) with the bending term of
    `energies.bending_for_gradient`: the same value, written so that its derivatives (the
    ``"autodiff"`` force mode's gradient, `equilibrium`'s Hessian-vector products) are those of
    the sign-free discrete energy. ``x (V, 3)``, ``centers (P, 3)``, ``faces (F, 3)``."""
    g = gradient_geometry(x, faces)
    eb = E.bending_for_gradient(g, x, faces, p.kappa_b, p.H0, p.kappa_G) if t.bending else jnp.zeros((), x.dtype)
    e, _ = energy_terms(x, centers, faces, p, dataclasses.replace(t, bending=False), g)
    return eb + e[6] + e[4]


def _bias_scale(g, x, centers, faces, p: Params, t: Terms):
    """``(P,)`` factor ``1 - k_chi (chi - chi*) / (4 pi U R_p^2)`` of the biased adhesion forces."""
    if not t.bias:
        return jnp.ones((t.n_particles,), x.dtype)
    chi = _chis(g, x, centers, faces, p, t)
    return 1.0 - p.k_chi * (chi - p.chi_target) / (4.0 * jnp.pi * p.U * p.radius ** 2)


def _quadrature_adhesion_forces(x, centers, faces, p: Params, t: Terms, scale):
    """Membrane ``(V, 3)`` and particle ``(P, 3)`` forces of the triangle-quadrature adhesion
    (times the bias factor ``scale``): minus its exact gradient."""
    def energy(xx, cc):
        area = face_areas(xx, faces)
        d = jax.vmap(lambda c: Fo.unit_vectors(xx, c)[1])(cc) - p.radius[:, None]        # (P, V)
        e = jax.vmap(lambda dp, rho: E.unit_adhesion_quadrature(area, dp, faces, rho, t.adhesion_rule))(d, p.rho)
        return jnp.sum(jax.lax.stop_gradient(scale) * p.U * e)

    gx, gc = jax.grad(energy, argnums=(0, 1))(x, centers)
    return -gx, -gc


def compute_forces(x, centers, faces, p: Params, t: Terms, geom: Geometry | None = None):
    """Membrane forces ``(V, 3)`` and particle forces ``(P, 3)``.

    Particle forces are the Morse-only reaction (times the bias factor) plus
    excluded volume and the distance bias; they are returned in both frames (the integrator ignores
    them in the body frame). With ``t.adhesion_rule`` a quadrature rule, the adhesion
    forces are minus the exact gradient of the quadrature energy in both force modes; with
    ``t.normal_forces`` the membrane forces are projected on the vertex normals at the end.
    ``x (V, 3)`` floating, ``centers (P, 3)`` floating, ``faces (F, 3)`` integer (checked at
    trace time).
    """
    check_mesh_arrays(x, faces, centers=centers, where="dynamics.compute_forces")
    g = compute_geometry(x, faces) if geom is None else geom
    vertex_rule = t.adhesion_rule == "vertex"
    fx_ad = None
    if t.adhesion:
        scale = _bias_scale(g, x, centers, faces, p, t)
        if vertex_rule:
            rhat, d = _distances(x, centers, p.radius)
            dm = E.morse_derivative(d, p.U[:, None], p.rho[:, None]) * scale[:, None]   # (P, V)
            direct = jnp.einsum("pv,pvk->pvk", dm * g.vertex_area[None, :], rhat)        # (P, V, 3)
            f_particles = jnp.sum(direct, axis=1)
        else:
            fx_ad, f_particles = _quadrature_adhesion_forces(x, centers, faces, p, t, scale)
    else:
        f_particles = jnp.zeros((0, 3), x.dtype)
    if t.excluded_volume:
        f_particles = f_particles - jax.grad(E.excluded_volume)(centers, p.radius, p.k_ev)
    if t.distance_bias:
        f_particles = f_particles - jax.grad(E.distance_bias)(centers, p.dist_target, p.k_dist)

    if t.force_mode == "autodiff":
        fx = -jax.grad(gradient_energy)(x, centers, faces, p, t)
    else:
        # all membrane terms in one fused evaluation (one scatter for every per-corner term)
        w = (jnp.sum(E.morse(d, p.U[:, None], p.rho[:, None]) * scale[:, None], axis=0)   # (V,)
             if t.adhesion and vertex_rule else None)
        fx = Fo.membrane_from_geometry(
            g, x, faces,
            kappa_b=p.kappa_b if t.bending else None, H0=p.H0,
            kappa_a=p.kappa_a if t.area else None, A0=p.A0,
            kappa_v=p.kappa_v if t.volume else None, V0=p.V0, area_weights=w)
        if t.adhesion:
            fx = fx - jnp.sum(direct, axis=0) if vertex_rule else fx + fx_ad
        if t.tether:
            fx = fx - jax.grad(E.tether)(x, faces, p.k_tether, p.tether_min, p.tether_max, p.tether_ref)
    if t.normal_forces:
        n = g.vertex_normal
        fx = jnp.sum(fx * n, axis=-1, keepdims=True) * n
        if t.tangential_drift:
            fx = fx + (p.gamma * t.tangential_drift) * averaging_drift(x, faces, n, face_area=g.face_area)
    return fx, f_particles


def averaging_drift(x, faces, normal, face_area=None):
    """``(V, 3)``: the part along the tangent plane of ``normal`` of the move
    `remesh.vertex_averaging` gives each vertex (``relax=1``, no face weights).

    The target of vertex i is ``c_i = sum_t A_t g_t / sum_t A_t`` over its faces t (area
    ``A_t``, centroid ``g_t``); returns ``d_i - (d_i . n_i) n_i`` with ``d_i = c_i - x_i``.
    ``x (V, 3)`` length, ``faces (F, 3)`` int, ``normal (V, 3)`` unit vertex normals,
    ``face_area (F,)`` the faces' areas where the caller has them (`Geometry.face_area`; None:
    computed); length. Where it vanishes the remesher's tangential averaging (whose normal is
    the area-weighted one) moves a vertex by ``|d_i|`` times the angle between the two normals only.
    """
    a = face_areas(x, faces) if face_area is None else face_area            # (F,)
    P = corner_coordinates(x, faces)                                       # P[k][c] (F,)
    w = [a * (P[0][c] + P[1][c] + P[2][c]) / 3.0 for c in range(3)]         # A_t g_t, by coordinate
    sums = scatter_face_columns([(wc,) * 3 for wc in w] + [(a,) * 3], faces, x.shape[0])  # (V, 4)
    d = sums[:, :3] / sums[:, 3:] - x
    return d - jnp.sum(d * normal, axis=-1, keepdims=True) * normal


def euler_step(state: State, faces, p: Params, t: Terms) -> State:
    """One forward-Euler step of eq. (18)."""
    fx, fc = compute_forces(state.x, state.centers, faces, p, t)
    x = state.x + p.dt * fx / p.gamma
    c = state.centers + p.dt * p.mobility[:, None] * fc if t.frame == "space" else state.centers
    return State(x=x, centers=c, step=state.step + 1, time=state.time + p.dt)


def _inverted_mask(g: Geometry, faces):
    ref = jnp.sum(g.vertex_normal[faces], axis=1)
    return jnp.sum(g.face_normal * ref, axis=-1) <= 0.0


def _n_inverted(g: Geometry, faces):
    return jnp.sum(_inverted_mask(g, faces))


@jax.jit
def _inverted_jit(x, faces):
    return _inverted_mask(compute_geometry(x, faces), faces)


def inverted_faces(x, faces) -> np.ndarray:
    """``(F,)`` bool: which faces are inverted (the criterion of `count_inverted`). ``x (V, 3)``,
    ``faces (F, 3)``; host numpy out, for the host loop's repair of a fold."""
    return np.asarray(_inverted_jit(jnp.asarray(x), jnp.asarray(faces, jnp.int32)))


def count_inverted(x, faces) -> int:
    """Number of inverted faces of a mesh (the divergence check's criterion).

    Face t is inverted when ``n_t . (n_a + n_b + n_c) <= 0`` for its corners'
    angle-weighted unit vertex normals: the same test as
    `BlockStats.n_inverted`, for the host loop between blocks (a remesh that
    is meant to repair a fold). ``x (V, 3)``, ``faces (F, 3)``; returns an int.
    """
    return int(inverted_faces(x, faces).sum())


def block_stats(state: State, faces, p: Params, t: Terms, first_bad=None) -> BlockStats:
    """Diagnostics of a state (energies, chi, forces, mesh sanity)."""
    g = compute_geometry(state.x, faces)
    e, chi = energy_terms(state.x, state.centers, faces, p, t, g)
    fx, _ = compute_forces(state.x, state.centers, faces, p, t, g)
    fn = jnp.sqrt(jnp.sum(fx * fx, axis=-1))
    bad = jnp.asarray(-1, state.step.dtype) if first_bad is None else first_bad
    return BlockStats(energies=e, chi=chi, max_force=jnp.max(fn),
                      max_force_density=jnp.max(fn / g.vertex_area),
                      max_normal_force_density=jnp.max(
                          jnp.abs(jnp.sum(fx * g.vertex_normal, axis=-1)) / g.vertex_area),
                      first_bad_step=bad,
                      n_inverted=_n_inverted(g, faces), area=g.area, volume=g.volume)


def frozen_scan(step, carry, state_of, n_steps):
    """``n_steps`` of ``carry = step(carry)`` in a ``lax.scan`` that freezes at the first non-finite state.

    ``state_of(carry)`` is its `State`. Returns ``(carry, first_bad_step)``
    with ``first_bad_step = -1`` when every step stayed finite.
    """
    def body(c, _):
        cur, bad = c
        new = step(cur)
        s_new, s_old = state_of(new), state_of(cur)
        ok = jnp.all(jnp.isfinite(s_new.x)) & jnp.all(jnp.isfinite(s_new.centers)) & (bad < 0)
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, cur)
        bad = jnp.where((bad < 0) & ~ok, s_old.step + 1, bad)
        return (out, bad), None

    bad0 = jnp.asarray(-1, state_of(carry).step.dtype)
    (carry, bad), _ = jax.lax.scan(body, (carry, bad0), None, length=n_steps)
    return carry, bad
