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

Optional (the `Brownian` route has them): ``init_batch(state, params) -> carry`` for a batch
with a leading window axis (where windows need something of their own, e.g. a random key;
`engine.run_loop` uses it when present, else ``vmap(init)``), and sampling: an integrator with
``record_every > 0`` is advanced by `run_block` in chunks of ``record_every`` steps, after each
of which ``record(carry, faces, params, terms)`` gives one sample row; the block's
``(n_steps / record_every, K)`` rows go into the carry by ``with_records(carry, rows)``.

The constants are fields, so a variant is a value: ``Fire(f_dec=0.2)``. Integrators are
hashable and are static arguments of the jitted `run_block` (a new value compiles once).
`ROUTES` maps the command line's ``--route NAME`` to an object; `route` looks one up.

Routes: `Euler` (the paper's forward Euler, eq. 18: physical time), `Brownian` (the same
dynamics at a temperature ``params.kT``: overdamped Langevin, physical time), `Fire` (the FIRE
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
from .geometry import compute_geometry, dot_last, edge_lengths, mean_edge_length, vertex_areas

__all__ = ["Euler", "Brownian", "BrownianState", "brownian_noise", "record_names", "Fire", "FireState", "SmoothedHeavyBall", "PrecondState", "ROUTES", "PARTICLE_ROUTES",
           "route", "run_block", "graph_smoother", "EULER", "FIRE", "PRECOND"]


def _masked(mask, new, old):
    """``where(mask, new, old)`` with ``mask`` ``(W,)`` (or scalar) broadcast over a leading axis."""
    mask = jnp.asarray(mask)
    return jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - mask.ndim)), new, old)


def _state_arrays(s: D.State) -> dict:
    return {"x": np.asarray(s.x), "centers": np.asarray(s.centers), "step": np.asarray(s.step),
            "time": np.asarray(s.time)}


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
        return D.state_from_arrays(arrays, like)


# --------------------------------------------------------------------------
# Brownian: the paper's dynamics at a temperature kT


def brownian_noise(key, step, shape, dtype=jnp.float64):
    """Standard normal numbers ``(shape)`` of global step ``step`` (counter-based).

    ``jax.random.normal(fold_in(key, step))``: the numbers of a step depend only on the
    window's key and the step count, never on how the steps were cut into blocks, so a run
    resumed from a checkpoint (key and step stored) draws exactly the numbers of an
    uninterrupted one. ``key``: a raw ``uint32[2]`` key; ``step``: integer scalar (traced).
    """
    return jax.random.normal(jax.random.fold_in(key, step), shape, dtype)


def record_names(n_particles: int) -> tuple:
    """The columns of a `Brownian` sample row: ``step``, ``chi_0 .. chi_{P-1}``, the seven
    energies of `dynamics.ENERGY_NAMES` (``E_total`` without the bias), ``area``, ``volume``."""
    return ("step",) + tuple(f"chi_{i}" for i in range(n_particles)) + D.ENERGY_NAMES + ("area", "volume")


@D.pytree
@dataclasses.dataclass(frozen=True)
class BrownianState:
    """Carry of the Brownian route.

    Attributes:
      state: the `dynamics.State` (physical time).
      key: ``uint32[2]`` the window's random key (fixed; the step count is the counter).
      records: ``(R, K)`` the sample rows of the last block (`record_names`; R =
        ``records_per_block``, 0 when not recording).
    """

    state: D.State
    key: jax.Array
    records: jax.Array


@dataclasses.dataclass(frozen=True)
class Brownian:
    """Overdamped Langevin dynamics (Euler–Maruyama) at the temperature ``params.kT``:

        x += dt f / gamma + sqrt(2 kT dt / gamma) xi,      xi ~ N(0, 1) per vertex and axis,

    and, in the space frame, each particle ``c += dt mu_p (f_p + f_ev) + sqrt(2 kT dt mu_p) xi_p``
    with its own noise (``mu_p = 1/gamma_p``; a particle with ``mu_p = 0`` stays put). With
    ``kT = 0`` a step is `Euler`'s, bit for bit (the noise is multiplied by 0).

    Mobility convention: every vertex has the same scalar mobility ``1/gamma`` (the paper's
    eq. 18; no hydrodynamics, no area weighting), so the Fokker–Planck equation of the vertex
    coordinates ``X`` (3V numbers) is ``dP/dt = div[(1/gamma)(grad E P + kT grad P)]``, whose
    stationary solution is ``P ~ exp(-E(X)/kT)`` when the force is ``-grad E``: the constant
    mobility makes the drift and the noise satisfy the fluctuation–dissipation relation with no
    spurious drift (no Itô correction is needed). That holds for ``force_mode = "autodiff"``
    (the exact gradient of the discrete energy); the analytic bending force of eq. (8) is not
    exactly ``-grad E_b`` (docs/validation.md) and samples a nearby measure. Projecting the
    forces on the vertex normals would make the mobility a position-dependent projector, for
    which isotropic noise is wrong: `check_terms` refuses ``normal_forces``. The sampled measure
    is the one of the vertex coordinates; Euler–Maruyama biases it by O(dt).

    Attributes:
      seed: the base of the windows' keys: window w gets ``fold_in(PRNGKey(seed), w)``
        (`init_batch`). Not part of the compiled program (``compare=False``): another seed does
        not recompile.
      record_every: record one sample row (`record_names`) every this many steps (0: none).
      records_per_block: rows per block (``block_steps / record_every``; fixes the shape of
        ``BrownianState.records``).
    """

    seed: int = dataclasses.field(default=0, compare=False)
    record_every: int = 0
    records_per_block: int = 0
    name = "brownian"
    takes_particles = True
    adaptive = False

    def __post_init__(self):
        for f in ("record_every", "records_per_block"):
            v = getattr(self, f)
            if int(v) != v or v < 0:
                raise ValueError(f"{f} must be an integer >= 0, got {v!r}")
        if (self.record_every > 0) != (self.records_per_block > 0):
            raise ValueError("record_every and records_per_block must both be positive (recording) or both 0, "
                             f"got {self.record_every!r} and {self.records_per_block!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    def _empty_records(self, state: D.State):
        k = len(record_names(state.centers.shape[-2]))
        return jnp.zeros(state.x.shape[:-2] + (self.records_per_block, k), state.x.dtype)

    def init(self, state: D.State, params: D.Params) -> BrownianState:
        """One window's carry, with the key of window 0."""
        return BrownianState(state=state, key=jax.random.fold_in(jax.random.PRNGKey(int(self.seed)), 0),
                             records=self._empty_records(state))

    def init_batch(self, state: D.State, params: D.Params) -> BrownianState:
        """The carry of W windows (leading axis): window w's key is ``fold_in(PRNGKey(seed), w)``."""
        W = state.x.shape[0]
        base = jax.random.PRNGKey(int(self.seed))
        keys = jax.vmap(lambda w: jax.random.fold_in(base, w))(jnp.arange(W))
        return BrownianState(state=state, key=keys, records=self._empty_records(state))

    def prepare(self, carry, faces, params):
        return None

    def step(self, carry: BrownianState, faces, p: D.Params, t: D.Terms, aux=None) -> BrownianState:
        s = carry.state
        fx, fc = D.compute_forces(s.x, s.centers, faces, p, t)
        k = jax.random.fold_in(carry.key, s.step)
        xi = brownian_noise(k, 0, s.x.shape, s.x.dtype)
        x = s.x + p.dt * fx / p.gamma + jnp.sqrt(2.0 * p.kT * p.dt / p.gamma) * xi
        if t.frame == "space":
            xc = brownian_noise(k, 1, s.centers.shape, s.x.dtype)
            mu = p.mobility[:, None]
            c = s.centers + p.dt * mu * fc + jnp.sqrt(2.0 * p.kT * p.dt * mu) * xc
        else:
            c = s.centers
        new = D.State(x=x, centers=c, step=s.step + 1, time=s.time + p.dt)
        return dataclasses.replace(carry, state=new)

    def record(self, carry: BrownianState, faces, p: D.Params, t: D.Terms):
        """One sample row ``(K,)`` of the carry's state (`record_names`)."""
        s = carry.state
        g = compute_geometry(s.x, faces)
        e, chi = D.energy_terms(s.x, s.centers, faces, p, t, g)
        return jnp.concatenate([s.step.astype(s.x.dtype)[None], chi, e, g.area[None], g.volume[None]])

    def with_records(self, carry: BrownianState, rows) -> BrownianState:
        return dataclasses.replace(carry, records=rows)

    def state_of(self, carry: BrownianState) -> D.State:
        return carry.state

    def with_state(self, carry: BrownianState, state: D.State) -> BrownianState:
        return dataclasses.replace(carry, state=state)

    def restart(self, carry, mask):
        return carry

    def stalled(self, block_time, block_steps, dt) -> bool:
        return False

    def check_terms(self, terms: D.Terms) -> None:
        if terms.normal_forces:
            raise ValueError("route 'brownian' needs the full 3-D forces (forces='full'): with the forces projected "
                             "on the vertex normals, isotropic noise does not sample exp(-E/kT) "
                             "(integrators.Brownian)")

    def to_arrays(self, carry: BrownianState) -> dict:
        out = _state_arrays(carry.state)
        out.update(brownian_key=np.asarray(carry.key), brownian_records=np.asarray(carry.records))
        return out

    def from_arrays(self, arrays, like: BrownianState) -> BrownianState:
        _need(arrays, ("brownian_key", "brownian_records"), self.name)
        return BrownianState(state=D.state_from_arrays(arrays, like.state),
                             key=jnp.asarray(arrays["brownian_key"], like.key.dtype),
                             records=jnp.asarray(arrays["brownian_records"], like.records.dtype))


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
      edge_quantile: the ``l`` of the ``cfl`` cap: None (default), the mean edge length; a
        number in (0, 1), that quantile of the edge lengths. On a graded mesh
        (`remesh.Grading`) the small edges near the particles set the stable step, and the mean
        does not see them: measured (level 4, R_p = 0.3 outside, chi* = 0.8, ``Grading(4,
        0.15)``) the window converged in 27,600 steps under the mean's cap and in 8,000 under
        the 0.1 quantile's, to the same energy within 1.1e-4.
      local_mass: give each vertex a fictitious mass ``A_mean / A_i`` (``A_i`` its mixed vertex
        area at the block's start, `geometry.vertex_areas`, ``A_mean`` their mean): its force is scaled by ``A_i / A_mean``
        before it drives the velocity, a diagonal preconditioner that leaves the equilibria
        (zero force) unchanged. A vertex's stable step grows as ``l_i sqrt(m_i)``, so on a graded
        mesh the small vertices near the particles no longer set the step of the whole mesh and
        the ``cfl`` cap uses the mean edge length (``edge_quantile`` is then ignored). The
        uphill test uses the unscaled power ``f . v`` (the energy's rate).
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
    edge_quantile: float | None = None
    local_mass: bool = False
    stall_fraction: float = 0.1
    name = "fire"
    takes_particles = True
    adaptive = True

    def __post_init__(self):
        q = self.edge_quantile
        if q is not None and (isinstance(q, bool) or not isinstance(q, (int, float, np.integer, np.floating))
                              or not 0.0 < q < 1.0):
            raise ValueError(f"Fire.edge_quantile must be None (the mean edge length) or a number in (0, 1), got {q!r}")

    def init(self, state: D.State, params: D.Params) -> FireState:
        """A `FireState` at rest, starting with ``dt = params.dt``."""
        return FireState(state=state, v=jnp.zeros_like(state.x), vc=jnp.zeros_like(state.centers),
                         dt=jnp.asarray(params.dt, state.x.dtype),
                         alpha=jnp.asarray(self.alpha0, state.x.dtype), n_pos=jnp.asarray(0, jnp.int32))

    def prepare(self, carry: FireState, faces, params):
        """The block's largest step (``dt_max_factor * dt``, capped by ``cfl``) and, with
        ``local_mass``, the ``(V, 1)`` force scale ``A_i / A_mean`` (else None)."""
        dt_max = self.dt_max_factor * params.dt
        x = carry.state.x
        if self.cfl is not None:
            if self.edge_quantile is None or self.local_mass:
                length = mean_edge_length(x, faces)
            else:
                length = jnp.quantile(edge_lengths(x, faces), self.edge_quantile)
            dt_max = jnp.minimum(dt_max, self.cfl * length * jnp.sqrt(params.gamma / params.kappa_b))
        scale = None
        if self.local_mass:
            a = vertex_areas(x, faces)      # the mesh's own A_i, as in the convergence test's f.n / A_i
            scale = (a / jnp.mean(a))[:, None]
        return dt_max, scale

    def step(self, fs: FireState, faces, p: D.Params, t: D.Terms, aux=None) -> FireState:
        """One FIRE step; ``aux`` is `prepare`'s ``(largest step, force scale or None)``."""
        s = fs.state
        fx, fc = D.compute_forces(s.x, s.centers, faces, p, t)
        fx = fx / p.gamma
        move_c = t.frame == "space" and t.n_particles > 0
        fc = p.mobility[:, None] * fc if move_c else jnp.zeros_like(fc)
        power = jnp.sum(fx * fs.v) + jnp.sum(fc * fs.vc)
        up = power > 0
        n_pos = jnp.where(up, fs.n_pos + 1, 0)
        grow = up & (n_pos > self.n_min)
        dt_max, scale = self.prepare(fs, faces, p) if aux is None else aux
        if scale is not None:
            fx = fx * scale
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
        return FireState(state=D.state_from_arrays(arrays, like.state), v=jnp.asarray(arrays["fire_v"], dt),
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
        return PrecondState(state=D.state_from_arrays(arrays, like.state), v=jnp.asarray(arrays["precond_v"], like.v.dtype))


EULER, FIRE, PRECOND = Euler(), Fire(), SmoothedHeavyBall()

ROUTES = {"euler": EULER, "fire": FIRE, "precond": PRECOND}
"""``--route NAME`` -> integrator: ``"euler"`` is the paper's forward Euler (eq. 18, physical
time); ``"fire"`` the FIRE minimiser and ``"precond"`` the smoothed heavy-ball flow (same
forces, same equilibria, fictitious time). `Brownian` is not a route name: it is an object
with its own seed and sampling stride (`thermal`, ``jaxvesicle landscape --temperature``)."""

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
    step = lambda c: integrator.step(c, faces, params, terms, aux)  # noqa: E731
    every = int(getattr(integrator, "record_every", 0))
    if every:   # sampling: chunks of record_every steps, one sample row after each
        n_rec = int(integrator.records_per_block)
        if n_rec * every != n_steps:
            raise ValueError(f"a sampling block of {n_steps} steps needs records_per_block * record_every = "
                             f"{n_steps}, got {n_rec} * {every}")

        def chunk(c, _):
            c, bad = D.frozen_scan(step, c, integrator.state_of, every)
            return c, (bad, integrator.record(c, faces, params, terms))

        carry, (bads, rows) = jax.lax.scan(chunk, carry, None, length=n_rec)
        hit = bads >= 0   # a frozen chunk stays frozen (same step, same numbers): the first one counts
        bad = jnp.where(jnp.any(hit), bads[jnp.argmax(hit)], jnp.asarray(-1, bads.dtype))
        carry = integrator.with_records(carry, rows)
    else:
        carry, bad = D.frozen_scan(step, carry, integrator.state_of, n_steps)
    return carry, D.block_stats(integrator.state_of(carry), faces, params, terms, bad)
