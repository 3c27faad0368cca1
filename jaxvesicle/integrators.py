"""Integrators as values: each route in time is one frozen dataclass of pure functions (jitted side).

An integrator (the jax-md ``init_fn``/``apply_fn`` pair, with diffrax's habit of
putting a solver's constants on the solver object) has

* ``init(state, params) -> carry``: the route's loop state around a `dynamics.State`;
* ``prepare(carry, faces, params) -> aux``: what is fixed for one block (the
  faces do not change inside a block), computed once per block;
* ``step(carry, faces, params, terms, aux) -> carry``: one step, jitted inside the
  block's ``lax.scan``;
* ``state_of(carry) -> State`` and ``with_state(carry, state) -> carry``;
* ``restart(carry, mask) -> carry``: after a remesh moved the vertices, the inertia
  of the windows where ``mask`` (``(W,)`` bool, or a scalar for one unbatched
  carry) is True starts again at rest;
* ``stalled(block_time, block_steps, dt) -> bool`` (host): whether a block that
  passed the convergence test only did so because the route's step collapsed;
* ``check_terms(terms)``: refuse a model the route cannot run, before tracing;
* ``to_arrays(carry)`` / ``from_arrays(arrays, like)``: the carry as named numpy
  arrays (checkpoints: `io`), and back.

The constants are fields, so a variant is a value: ``Fire(f_dec=0.2)``. Integrators are
hashable and are static arguments of the jitted `run_block` (a new value compiles once).
`ROUTES` maps the command line's ``--route NAME`` to an object; `route` looks one up.

Routes: `Euler` (the paper's forward Euler, eq. 18: physical time), `Fire` (the FIRE
minimiser: same forces and equilibria, fictitious time) and `SmoothedHeavyBall`
(``"precond"``: a smoothed heavy-ball flow for particle-free membranes, stable at a larger
dt, fictitious time).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from .geometry import dot_last, mean_edge_length

__all__ = ["Euler", "Fire", "FireState", "SmoothedHeavyBall", "PrecondState", "ROUTES", "PARTICLE_ROUTES",
           "route", "run_block", "graph_smoother", "EULER", "FIRE", "PRECOND"]


def _masked(mask, new, old):
    """``where(mask, new, old)`` with ``mask`` ``(W,)`` (or scalar) broadcast over a leading axis."""
    mask = jnp.asarray(mask)
    return jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - mask.ndim)), new, old)


def _state_arrays(s: D.State) -> dict:
    return {"x": np.asarray(s.x), "centers": np.asarray(s.centers), "step": np.asarray(s.step),
            "time": np.asarray(s.time)}


def _state_from(arrays, like: D.State) -> D.State:
    return D.State(x=jnp.asarray(arrays["x"], like.x.dtype), centers=jnp.asarray(arrays["centers"], like.x.dtype),
                   step=jnp.asarray(arrays["step"], like.step.dtype), time=jnp.asarray(arrays["time"], like.x.dtype))


def _need(arrays, keys, name):
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"resume: the checkpoint has no {', '.join(missing)} (it was not run with route "
                         f"{name!r}); resume with the route it was run with")


# --------------------------------------------------------------------------
# Euler: the paper's dynamics


@dataclasses.dataclass(frozen=True)
class Euler:
    """Forward Euler of eq. (18): ``x += dt f / gamma``; particles ``c += dt mu_p (f_p + f_ev)``
    in the space frame. The carry is the `dynamics.State`; its time is physical."""

    name = "euler"
    takes_particles = True
    adaptive = False

    def init(self, state: D.State, params: D.Params) -> D.State:
        return state

    def prepare(self, carry, faces, params):
        return None

    def step(self, carry: D.State, faces, params: D.Params, terms: D.Terms, aux=None) -> D.State:
        return D.euler_step(carry, faces, params, terms)

    def state_of(self, carry) -> D.State:
        return carry

    def with_state(self, carry, state: D.State) -> D.State:
        return state

    def restart(self, carry, mask):
        return carry

    def stalled(self, block_time, block_steps, dt) -> bool:
        return False

    def check_terms(self, terms: D.Terms) -> None:
        return None

    def to_arrays(self, carry) -> dict:
        return _state_arrays(carry)

    def from_arrays(self, arrays, like):
        _need(arrays, ("x", "centers", "step", "time"), self.name)
        return _state_from(arrays, like)


# --------------------------------------------------------------------------
# FIRE: a fast route to equilibrium (not the paper's dynamics)


@D.pytree
@dataclasses.dataclass(frozen=True)
class FireState:
    """State of the FIRE minimiser (Bitzek et al. 2006, with the FIRE 2.0 backtracking of
    Guénolé et al. 2020).

    Attributes:
      state: the `dynamics.State` (its ``time`` accumulates the fictitious FIRE time).
      v ``(V, 3)``, vc ``(P, 3)``: fictitious velocities (length / time) of vertices and particles.
      dt, alpha: the adaptive step (time) and mixing; n_pos: steps since the last uphill
        (F . v <= 0) event.
    """

    state: D.State
    v: jax.Array
    vc: jax.Array
    dt: jax.Array
    alpha: jax.Array
    n_pos: jax.Array


@dataclasses.dataclass(frozen=True)
class Fire:
    """FIRE on the same forces as `Euler`, drag as mass.

    Attributes:
      dt_max_factor: the largest step is ``dt_max_factor * params.dt``.
      n_min: uphill-free steps before the step may grow.
      f_inc, f_dec: step growth and cut (at every uphill step, ``F . v <= 0``).
      alpha0, f_alpha: the velocity mixing and its decay.
      cfl: the largest step is also at most ``cfl * l * sqrt(gamma / kappa_b)``, with ``l`` the
        mean edge length at the block's start (None: no such cap). Forward steps of the bending
        forces are stable below about ``0.22 l sqrt(gamma / kappa_b)`` (the stiffest bending
        mode of one vertex: its stiffness ~ kappa_b / l^2), so a fixed ``dt_max`` that is safe
        at one level is not at the next. Measured (R_p = 0.3 outside, chi* = 0.5, level 5,
        equilibrium preset, l = 0.038): FIRE's step grew to 0.08-0.09, the mesh-scale modes
        blew up (max |f.n|/A 5-11), every uphill event zeroed the velocity and the energy fell
        by 1.8e-3 in 2,000 steps; capped at 0.05 the step never went uphill and the energy
        fell by 1.65e-2 in the same 2,000 steps. 0.14 leaves levels 3 and 4 (l >= 0.075 on the
        unit-area-4 pi sphere, cap >= 0.105) at ``dt_max_factor * dt = 0.1``.
      stall_fraction: a block that passes the convergence test with less fictitious time
        than this fraction of an Euler block (``block_steps * dt``) has *stalled* (`stalled`).
        FIRE halves its step at every uphill step; where the force field is discontinuous
        the power turns negative at almost every step and the step collapses: measured in
        umbrella windows (level 4, R_p = 0.3 outside, wrapped start) FIRE's step fell to
        5e-9-2e-6 in 4 of 9 windows, which the energy-rate test then called converged.
        Membrane relaxations advance 2-10 Euler blocks of time per FIRE block (sphere and
        v = 0.65 vesicle, levels 3-4), far above the threshold.
    """

    dt_max_factor: float = 10.0
    n_min: int = 5
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha0: float = 0.1
    f_alpha: float = 0.99
    cfl: float | None = 0.14
    stall_fraction: float = 0.1
    name = "fire"
    takes_particles = True
    adaptive = True

    def init(self, state: D.State, params: D.Params) -> FireState:
        """A `FireState` at rest, starting with ``dt = params.dt``."""
        return FireState(state=state, v=jnp.zeros_like(state.x), vc=jnp.zeros_like(state.centers),
                         dt=jnp.asarray(params.dt, state.x.dtype),
                         alpha=jnp.asarray(self.alpha0, state.x.dtype), n_pos=jnp.asarray(0, jnp.int32))

    def prepare(self, carry: FireState, faces, params):
        """The block's largest step (``dt_max_factor * dt``, capped by ``cfl``)."""
        dt_max = self.dt_max_factor * params.dt
        if self.cfl is not None:
            dt_max = jnp.minimum(dt_max, self.cfl * mean_edge_length(carry.state.x, faces)
                                 * jnp.sqrt(params.gamma / params.kappa_b))
        return dt_max

    def step(self, fs: FireState, faces, p: D.Params, t: D.Terms, aux=None) -> FireState:
        """One FIRE step; ``aux`` is `prepare`'s largest step."""
        s = fs.state
        fx, fc = D.compute_forces(s.x, s.centers, faces, p, t)
        fx = fx / p.gamma
        move_c = t.frame == "space" and t.n_particles > 0
        fc = p.mobility[:, None] * fc if move_c else jnp.zeros_like(fc)
        power = jnp.sum(fx * fs.v) + jnp.sum(fc * fs.vc)
        up = power > 0
        n_pos = jnp.where(up, fs.n_pos + 1, 0)
        grow = up & (n_pos > self.n_min)
        dt_max = self.prepare(fs, faces, p) if aux is None else aux
        dt = jnp.where(grow, jnp.minimum(fs.dt * self.f_inc, dt_max),
                       jnp.where(up, fs.dt, fs.dt * self.f_dec))
        alpha = jnp.where(grow, fs.alpha * self.f_alpha, jnp.where(up, fs.alpha, self.alpha0))
        # uphill: step half back and stop
        x = jnp.where(up, s.x, s.x - 0.5 * fs.dt * fs.v)
        xc = jnp.where(up, s.centers, s.centers - 0.5 * fs.dt * fs.vc)
        v = jnp.where(up, fs.v, 0.0) + dt * fx
        vc = jnp.where(up, fs.vc, 0.0) + dt * fc
        vnorm = jnp.sqrt(jnp.sum(v * v) + jnp.sum(vc * vc))
        fnorm = jnp.sqrt(jnp.sum(fx * fx) + jnp.sum(fc * fc))
        mix = vnorm / jnp.maximum(fnorm, 1e-300)
        v = (1.0 - alpha) * v + alpha * mix * fx
        vc = (1.0 - alpha) * vc + alpha * mix * fc
        x = x + dt * v
        xc = xc + dt * vc
        new = D.State(x=x, centers=xc, step=s.step + 1, time=s.time + dt)
        return FireState(state=new, v=v, vc=vc, dt=dt, alpha=alpha, n_pos=n_pos)

    def state_of(self, carry: FireState) -> D.State:
        return carry.state

    def with_state(self, carry: FireState, state: D.State) -> FireState:
        return dataclasses.replace(carry, state=state)

    def restart(self, carry: FireState, mask) -> FireState:
        """The vertex velocity to rest and the mixing to ``alpha0`` where ``mask``; the step
        ``dt`` and the particle velocity are kept (as the runs measured in docs/numerics.md)."""
        return dataclasses.replace(carry, v=_masked(mask, jnp.zeros_like(carry.v), carry.v),
                                   alpha=_masked(mask, jnp.full_like(carry.alpha, self.alpha0), carry.alpha))

    def stalled(self, block_time, block_steps, dt) -> bool:
        return bool(block_time < self.stall_fraction * block_steps * dt)

    def check_terms(self, terms: D.Terms) -> None:
        return None

    def to_arrays(self, carry: FireState) -> dict:
        out = _state_arrays(carry.state)
        out.update(fire_v=np.asarray(carry.v), fire_vc=np.asarray(carry.vc), fire_dt=np.asarray(carry.dt),
                   fire_alpha=np.asarray(carry.alpha), fire_n_pos=np.asarray(carry.n_pos))
        return out

    def from_arrays(self, arrays, like: FireState) -> FireState:
        _need(arrays, ("fire_v", "fire_vc", "fire_dt", "fire_alpha", "fire_n_pos"), self.name)
        dt = like.v.dtype
        return FireState(state=_state_from(arrays, like.state), v=jnp.asarray(arrays["fire_v"], dt),
                         vc=jnp.asarray(arrays["fire_vc"], dt), dt=jnp.asarray(arrays["fire_dt"], dt),
                         alpha=jnp.asarray(arrays["fire_alpha"], dt),
                         n_pos=jnp.asarray(arrays["fire_n_pos"], like.n_pos.dtype))


# --------------------------------------------------------------------------
# smoothed (preconditioned) heavy-ball flow: a fast route to the same equilibria


def graph_smoother(faces, n_vertices: int, *, sweeps: int = 4, omega: float = 0.4, dtype=jnp.float64):
    """The linear smoother ``M = (I - omega S)^sweeps`` of a mesh, as a function.

    ``S = D^-1/2 (D - A) D^-1/2`` is the normalised graph Laplacian of the
    edges of ``faces`` (D: vertex degrees, A: adjacency); it depends on the
    connectivity only, so it is fixed within a step block. Its eigenvalues lie
    in [0, 2), so for ``0 < omega < 1/2`` M is symmetric positive definite with
    eigenvalues in ``((1 - 2 omega)^sweeps, 1]``: ``M f = 0`` only where
    ``f = 0``, and the flow ``x += dt M f`` has exactly the equilibria of the
    forces f. Smooth (long-wave) fields pass almost unchanged; the mesh-scale
    modes, whose bending stiffness limits the Euler dt, are damped.

    Args:
      faces: ``(F, 3)`` int32 (closed mesh: every edge is in two faces).
      n_vertices: V (static).
      sweeps, omega: the smoother (static Python numbers).

    Returns:
      ``apply(z)`` mapping ``(V, k)`` to ``(V, k)``, one graph-Laplacian
      product (a gather and a ``segment_sum``) per sweep.
    """
    if not 0.0 < omega < 0.5:
        raise ValueError(f"omega must lie in (0, 1/2) for a positive definite smoother, got {omega!r}")
    if int(sweeps) != sweeps or sweeps < 1:
        raise ValueError(f"sweeps must be a positive integer, got {sweeps!r}")
    # each directed edge (a -> b) of a face appears once; its reverse is in the neighbour face
    src = jnp.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    dst = jnp.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    deg = jax.ops.segment_sum(jnp.ones(src.shape, dtype), src, num_segments=n_vertices)
    isd = (1.0 / jnp.sqrt(deg))[:, None]

    def apply(z):
        for _ in range(int(sweeps)):
            y = z * isd
            ly = deg[:, None] * y - jax.ops.segment_sum(y[dst], src, num_segments=n_vertices)
            z = z - omega * (ly * isd)
        return z

    return apply


@D.pytree
@dataclasses.dataclass(frozen=True)
class PrecondState:
    """State of the smoothed flow: the `dynamics.State` and the heavy-ball velocity ``v (V, 3)``
    (length per step)."""

    state: D.State
    v: jax.Array


@dataclasses.dataclass(frozen=True)
class SmoothedHeavyBall:
    """The ``"precond"`` route: ``v = beta v + h M f / gamma``, ``x += v`` with the SPD smoother
    ``M = (I - omega S)^sweeps`` of `graph_smoother` (built once per block).

    Its fixed points are those of Euler (f = 0), but the mesh-scale bending modes are damped,
    so a much larger dt is stable. Measured on the biconcave vesicle (v = 0.65,
    kappa_a = kappa_v = 100, level 4): with the defaults the flow is stable at dt = 0.05, ten
    times the largest stable Euler dt (0.00475), and reaches Euler's equilibrium (docs/performance.md:
    Speed against accuracy). Particle-free membranes only: with particles it lost the contact
    again and again (R_p = 0.3 outside, chi* = 0.5, level 4, dt = 0.05 / 0.02 / 0.01).

    Attributes:
      sweeps, omega: the smoother. max_move: the step ``h = dt`` is shortened so that
        ``h M f / gamma`` moves no vertex more than ``max_move`` mean edge lengths of the
        block's start (None: no limit; far from equilibrium, e.g. a long prolate start at
        v = 0.6, dt = 0.05 without the limit diverged within 20 steps at level 4).
      beta: Polyak's heavy-ball momentum, ``0 <= beta < 1`` (0: plain smoothed gradient flow).
    """

    sweeps: int = 4
    omega: float = 0.4
    max_move: float | None = 0.1
    beta: float = 0.8
    name = "precond"
    takes_particles = False
    adaptive = False

    def __post_init__(self):
        if not 0.0 <= self.beta < 1.0:
            raise ValueError(f"beta (momentum) must lie in [0, 1), got {self.beta!r}")
        if not 0.0 < self.omega < 0.5:
            raise ValueError(f"omega must lie in (0, 1/2) for a positive definite smoother, got {self.omega!r}")
        if int(self.sweeps) != self.sweeps or self.sweeps < 1:
            raise ValueError(f"sweeps must be a positive integer, got {self.sweeps!r}")

    def init(self, state: D.State, params: D.Params) -> PrecondState:
        return PrecondState(state=state, v=jnp.zeros_like(state.x))

    def prepare(self, carry: PrecondState, faces, params):
        x0 = carry.state.x
        smooth = graph_smoother(faces, x0.shape[0], sweeps=self.sweeps, omega=self.omega, dtype=x0.dtype)
        max_len = None
        if self.max_move is not None:   # the mean edge length, from the kernel's squared edge lengths
            max_len = self.max_move * mean_edge_length(x0, faces)
        return smooth, max_len

    def step(self, ps: PrecondState, faces, p: D.Params, t: D.Terms, aux=None) -> PrecondState:
        """One step; ``aux`` is `prepare`'s ``(smooth, max_len)``."""
        self.check_terms(t)
        smooth, max_len = aux if aux is not None else self.prepare(ps, faces, p)
        s = ps.state
        fx, _ = D.compute_forces(s.x, s.centers, faces, p, t)
        z = smooth(fx) / p.gamma
        h = p.dt
        if max_len is not None:
            zmax = jnp.sqrt(jnp.max(dot_last(z, z)))
            h = jnp.minimum(p.dt, max_len / jnp.maximum(zmax, 1e-300))
        v = self.beta * ps.v + h * z
        return PrecondState(state=D.State(x=s.x + v, centers=s.centers, step=s.step + 1, time=s.time + h), v=v)

    def state_of(self, carry: PrecondState) -> D.State:
        return carry.state

    def with_state(self, carry: PrecondState, state: D.State) -> PrecondState:
        return dataclasses.replace(carry, state=state)

    def restart(self, carry: PrecondState, mask) -> PrecondState:
        return dataclasses.replace(carry, v=_masked(mask, jnp.zeros_like(carry.v), carry.v))

    def stalled(self, block_time, block_steps, dt) -> bool:
        return False

    def check_terms(self, terms: D.Terms) -> None:
        if terms.adhesion:
            raise ValueError("route 'precond' (the smoothed gradient flow) is for particle-free membranes: "
                             "with particles it loses the contact (measured; see integrators.SmoothedHeavyBall). "
                             f"Use one of {PARTICLE_ROUTES}.")

    def to_arrays(self, carry: PrecondState) -> dict:
        out = _state_arrays(carry.state)
        out["precond_v"] = np.asarray(carry.v)
        return out

    def from_arrays(self, arrays, like: PrecondState) -> PrecondState:
        _need(arrays, ("precond_v",), self.name)
        return PrecondState(state=_state_from(arrays, like.state), v=jnp.asarray(arrays["precond_v"], like.v.dtype))


EULER, FIRE, PRECOND = Euler(), Fire(), SmoothedHeavyBall()

ROUTES = {"euler": EULER, "fire": FIRE, "precond": PRECOND}
"""``--route NAME`` -> integrator: ``"euler"`` is the paper's forward Euler (eq. 18, physical
time); ``"fire"`` the FIRE minimiser and ``"precond"`` the smoothed heavy-ball flow (same
forces, same equilibria, fictitious time)."""

PARTICLE_ROUTES = tuple(k for k, v in ROUTES.items() if v.takes_particles)
"""The route names that take particles (``"euler"``, ``"fire"``)."""


def route(name_or_integrator, *, particles: bool = False, where: str = ""):
    """The integrator for a route name of `ROUTES` (an integrator object is returned as it is).

    Raises ValueError naming the choices; with ``particles=True`` also for a route that
    does not take particles. ``where`` ("for umbrella windows") goes into the message.
    """
    if isinstance(name_or_integrator, str):
        if name_or_integrator not in ROUTES:
            raise ValueError(f"route must be one of {tuple(ROUTES)}, got {name_or_integrator!r}")
        integ = ROUTES[name_or_integrator]
    else:
        integ = name_or_integrator
        for attr in ("init", "step", "state_of", "restart", "name"):
            if not hasattr(integ, attr):
                raise ValueError(f"route must be a name of {tuple(ROUTES)} or an integrator object; "
                                 f"{integ!r} has no {attr!r}")
    if particles and not integ.takes_particles:
        raise ValueError(f"route must be one of {PARTICLE_ROUTES}{' ' + where if where else ''}, got "
                         f"{integ.name!r}: it does not take particles"
                         + (" (the smoothed flow loses the contact: integrators.SmoothedHeavyBall)"
                            if integ.name == "precond" else ""))
    return integ


@partial(jax.jit, static_argnames=("integrator", "n_steps", "terms"))
def run_block(carry, faces, params: D.Params, *, integrator, n_steps: int, terms: D.Terms):
    """Advance ``n_steps`` steps of ``integrator`` in one ``lax.scan``; no host calls.

    Args:
      carry: the integrator's carry (``integrator.init``); faces: ``(F, 3)`` int32 (traced: a
        remesh does not recompile); params: traced `dynamics.Params`; integrator, n_steps,
        terms: static.

    Returns:
      ``(carry, dynamics.BlockStats)``. If positions become non-finite, the carry stops at
      the last finite step of the block and ``stats.first_bad_step`` names the failing
      global step.
    """
    aux = integrator.prepare(carry, faces, params)
    carry, bad = D.frozen_scan(lambda c: integrator.step(c, faces, params, terms, aux), carry,
                               integrator.state_of, n_steps)
    return carry, D.block_stats(integrator.state_of(carry), faces, params, terms, bad)
