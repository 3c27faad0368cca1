"""Differentiable equilibria: relaxed states and their derivatives with respect to the model's parameters.

`solve` relaxes a membrane at fixed connectivity, with the particle centres held (the body
frame), and is differentiable with respect to its array arguments in forward and reverse mode
(`jax.jvp`, `jax.vjp`, `jax.grad`, `jax.jacfwd`, `jax.jacrev`): the derivatives are those of the
fixed point, by implicit differentiation (a `jax.custom_jvp` whose tangent solves the linearised
stationarity condition by a `jax.lax.custom_linear_solve`; reverse mode transposes it, solving
the same symmetric system), not of the iterations that reached it.

**The problem solved.** The equilibrium mode moves vertices along their normals only; the
tangential placement of a fluid membrane is a gauge, fixed by the remesher between blocks. Here
the gauge is fixed by the start ``x0``: the state is

    x(s) = x0 + s n0,       n0 = the unit vertex normals of x0 (V, 3),  s (V,)

and the equilibrium is the stationary point of ``E(s) = E_total + E_bias`` (`dynamics.gradient_energy`,
particles held) in the normal coordinates ``s``:

    g(s, theta) = n0 . grad_x E(x(s), theta) = 0      (V equations, V unknowns)

(``theta``: the `Params` pytree, the particle centres and ``x0`` itself). Its Jacobian
``H = dg/ds = N0^T (d^2 E / dx^2) N0`` is symmetric (a Hessian in the coordinates s), positive
definite at a minimum, so the adjoint system is solved by conjugate gradients with matrix-free
Hessian-vector products (forward-over-reverse, `jax.jvp` of the gradient):

    H lam = N0^T xbar,     thetabar = -lam^T dg/dtheta  (+ the explicit part of x0)

**Zero modes.** In full coordinates the energy is invariant under the rigid motions that keep
every particle where it is: all six (three translations, three rotations about the centroid) for a
vesicle without particles, the three rotations about the centre of one particle, the rotation about
the axis through two. In the normal coordinates those motions are not exact (their tangential part
is not representable), so ``H`` is not singular, but its eigenvalues along the motions' normal
components ``m_i = (omega x (x_i - c)) . n0_i`` are small and the derivative of a quantity that
the motions leave unchanged (energies, chi, reduced volume, distances to the particle) must not
depend on them. With ``symmetry="project"`` (default) the adjoint is solved in the complement of
those modes (the projector ``P = I - Q Q^T`` of their orthonormalised normal components on both
sides of ``H``); ``symmetry="none"`` solves the full system. Where no particle is present, or with
three or more, the modes are as listed (none for three or more).

**Flags, never silent numbers.** The forward relaxation stops when ``max_i |g_i| / A_i`` (the
normal force density, energy / length^3, as the landscape's test) is below ``tol``; one that
stops above it (the step budget, or a Newton step that would raise the force density, which is
refused) returns its last iterate with an `EquilibriumWarning`; the adjoint
reports its relative residual ``|P H P lam - P b| / |P b|``. A derivative taken through a forward
solve that did not reach ``tol``, or whose adjoint residual is above ``linear_tol`` (times
`RESIDUAL_SLACK`), is returned as NaN, with a warning naming the cause (`EquilibriumWarning`);
`solve` with ``return_info=True`` returns the forward numbers, `adjoint` the adjoint's.

Jitted side: no host module is imported; `solve` runs whole under `jax.jit`.
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from .integrators import Fire
from .geometry import mean_edge_length, vertex_areas, vertex_normals

__all__ = ["SolveOptions", "solve", "adjoint", "stationarity", "hessian_vector_product", "symmetry_modes",
           "EquilibriumWarning", "RESIDUAL_SLACK", "SYMMETRIES"]

SYMMETRIES = ("project", "none")
RESIDUAL_SLACK = 10.0
"""An adjoint solve counts as converged while its relative residual is below
``RESIDUAL_SLACK * linear_tol`` (CG stops at ``linear_tol`` on its own recursively updated
residual; the true residual recomputed afterwards differs from it by round-off)."""


class EquilibriumWarning(UserWarning):
    """A derivative through `solve` was returned as NaN: its forward or adjoint solve failed."""


@dataclasses.dataclass(frozen=True)
class SolveOptions:
    """How `solve` relaxes and differentiates (hashable: a static argument).

    Attributes:
      tol: the forward solve stops when ``max_i |g_i| / A_i < tol`` (energy / length^3;
        the landscape's equilibrium test uses 1e-3; derivatives want a tight one).
      max_steps: FIRE steps at most (the relaxation to ``newton_from``).
      check_every: FIRE steps between convergence checks.
      newton_from: below this normal force density the forward solve switches from FIRE to
        Newton steps (each a projected CG solve of ``H ds = -g``), which converge to round-off
        in a few iterations; ``0`` keeps FIRE to ``tol``.
      newton_steps: Newton iterations at most.
      linear_tol, linear_maxiter: the CG solves' relative tolerance and iteration cap.
      symmetry: ``"project"`` or ``"none"`` (module docstring: zero modes).
      fire_cfl: FIRE's largest step is ``min(10 dt, fire_cfl * l * sqrt(gamma / kappa_b))``
        (`integrators.Fire`'s rule).
    """

    tol: float = 1e-7
    max_steps: int = 50_000
    check_every: int = 100
    newton_from: float = 1e-3
    newton_steps: int = 20
    linear_tol: float = 1e-9
    linear_maxiter: int = 3000
    symmetry: str = "project"
    fire_cfl: float = 0.14

    def __post_init__(self):
        if self.symmetry not in SYMMETRIES:
            raise ValueError(f"symmetry must be one of {SYMMETRIES}, got {self.symmetry!r}")
        for name in ("tol", "linear_tol", "fire_cfl"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("max_steps", "check_every", "newton_steps", "linear_maxiter"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if self.check_every < 1:
            raise ValueError(f"check_every must be >= 1, got {self.check_every!r}")


# --------------------------------------------------------------------------
# the problem in normal coordinates


@partial(jax.jit, static_argnames=("terms",))
def stationarity(s, x0, centers, faces, params: D.Params, terms: D.Terms):
    """``g (V,)``: the gradient of ``E_total + E_bias`` along the start's normals at ``x0 + s n0``.

    ``s (V,)`` normal displacements (length), ``x0 (V, 3)``, ``centers (P, 3)``, ``faces (F, 3)``;
    ``g_i = n0_i . dE/dx_i`` (energy / length).
    """
    n0 = vertex_normals(x0, faces)
    x = x0 + s[:, None] * n0
    grad = jax.grad(D.gradient_energy)(x, centers, faces, params, terms)
    return jnp.sum(grad * n0, axis=-1)


@partial(jax.jit, static_argnames=("terms",))
def hessian_vector_product(s, v, x0, centers, faces, params: D.Params, terms: D.Terms):
    """``H v`` with ``H = dg/ds`` (`stationarity`): one forward-over-reverse product, ``(V,)``."""
    return jax.jvp(lambda ss: stationarity(ss, x0, centers, faces, params, terms), (s,), (v,))[1]


def symmetry_modes(x, n0, centers):
    """Orthonormal ``(V, k)`` normal components of the rigid motions that keep every particle in place.

    ``x (V, 3)`` the state, ``n0 (V, 3)`` the normals of the coordinates, ``centers (P, 3)``:
    P = 0: three translations and three rotations about the centroid (k = 6); P = 1: the
    rotations about the particle's centre (k = 3); P = 2: the rotation about the axis through
    both (k = 1); P >= 3: none (k = 0).
    """
    P = centers.shape[0]
    eye = jnp.eye(3, dtype=x.dtype)
    turn = lambda axis, r: jnp.cross(jnp.broadcast_to(axis[None, :], r.shape), r)  # noqa: E731
    if P == 0:
        r = x - jnp.mean(x, axis=0)[None, :]
        gens = [jnp.broadcast_to(e[None, :], x.shape) for e in eye] + [turn(e, r) for e in eye]
    elif P == 1:
        r = x - centers[0][None, :]
        gens = [turn(e, r) for e in eye]
    elif P == 2:
        a = centers[1] - centers[0]
        gens = [turn(a / jnp.linalg.norm(a), x - centers[0][None, :])]
    else:
        return jnp.zeros((x.shape[0], 0), x.dtype)
    m = jnp.stack([jnp.sum(gv * n0, axis=-1) for gv in gens], axis=1)     # (V, k)
    q, _ = jnp.linalg.qr(m)
    return q


def _projected_cg(matvec, b, q, opts: SolveOptions):
    """Solve ``P A P y = P b`` (``P = I - q q^T``, ``A`` symmetric) by conjugate gradients.

    Returns ``(y, relative residual)`` (``(0, 0)`` where ``b`` lies in the modes, to round-off,
    ``|P b| <= 1e-12 |b|``): the residual is CG's recursively updated one,
    ``|P b - P A P y| / |P b|`` up to round-off; a direction of non-positive curvature
    (``A`` not positive definite on the complement of the modes) stops the iteration and
    leaves the residual where it was (so the solve reads as failed).
    """
    proj = (lambda v: v - q @ (q.T @ v)) if q.shape[1] else (lambda v: v)
    pb = proj(b)
    nb = jnp.linalg.norm(pb)
    stop = opts.linear_tol * nb
    trivial = nb <= 1e-12 * jnp.linalg.norm(b)   # b lies in the modes: the solution is 0

    def cond(c):
        _, r, _, rs, k, ok = c
        return (k < opts.linear_maxiter) & (jnp.sqrt(rs) > stop) & ok & ~trivial

    def body(c):
        y, r, d, rs, k, _ = c
        ad = proj(matvec(d))
        curv = jnp.vdot(d, ad)
        ok = curv > 0
        a = jnp.where(ok, rs / jnp.where(ok, curv, 1.0), 0.0)
        y = y + a * d
        r = r - a * ad
        rs_new = jnp.vdot(r, r)
        d = r + (rs_new / rs) * d
        return y, r, d, jnp.where(ok, rs_new, rs), k + 1, ok

    zero = jnp.zeros_like(pb)
    y, r, _, rs, _, _ = jax.lax.while_loop(
        cond, body, (zero, pb, pb, jnp.vdot(pb, pb), jnp.asarray(0), jnp.asarray(True)))
    return jnp.where(trivial, 0.0, y), jnp.where(trivial, 0.0, jnp.sqrt(rs) / jnp.where(nb > 0, nb, 1.0))


def _modes(s, x0, centers, faces, opts):
    n0 = vertex_normals(x0, faces)
    if opts.symmetry == "none":
        return jnp.zeros((x0.shape[0], 0), x0.dtype)
    return symmetry_modes(x0 + s[:, None] * n0, n0, centers)


# --------------------------------------------------------------------------
# the forward solve: FIRE in the normal coordinates, then Newton


@partial(jax.jit, static_argnames=("terms",))
def _density(s, x0, centers, faces, params, terms):
    """``(g, max_i |g_i| / A_i)`` at ``x0 + s n0``."""
    x = x0 + s[:, None] * vertex_normals(x0, faces)
    g = stationarity(s, x0, centers, faces, params, terms)
    return g, jnp.max(jnp.abs(g) / vertex_areas(x, faces))


def _forward(x0, centers, faces, params, terms, opts: SolveOptions):
    """``(s, info)``: FIRE on ``-g / gamma`` to ``newton_from`` (or ``tol``), then Newton."""
    V = x0.shape[0]
    dtype = x0.dtype
    fire = Fire(cfl=opts.fire_cfl)     # the integrators' FIRE constants and step cap, on the coordinates s
    dt_max = jnp.minimum(fire.dt_max_factor * params.dt, opts.fire_cfl * mean_edge_length(x0, faces)
                         * jnp.sqrt(params.gamma / params.kappa_b))
    fire_to = max(opts.tol, opts.newton_from) if opts.newton_steps else opts.tol

    n0 = vertex_normals(x0, faces)
    # the force at the current point is carried (computed once per step, at the step's end): the
    # loops hold one copy of the gradient each, which keeps the compiled program small
    dens_of = lambda s, g: jnp.max(jnp.abs(g) / vertex_areas(x0 + s[:, None] * n0, faces))  # noqa: E731

    def fire_step(c, _):
        s, v, dt, alpha, n_pos, g = c
        f = -(g / params.gamma)
        up = jnp.sum(f * v) > 0
        n_pos = jnp.where(up, n_pos + 1, 0)
        grow = up & (n_pos > fire.n_min)
        dt_new = jnp.where(grow, jnp.minimum(dt * fire.f_inc, dt_max), jnp.where(up, dt, dt * fire.f_dec))
        alpha = jnp.where(grow, alpha * fire.f_alpha, jnp.where(up, alpha, fire.alpha0))
        s = jnp.where(up, s, s - 0.5 * dt * v)
        v = jnp.where(up, v, 0.0) + dt_new * f
        mix = jnp.linalg.norm(v) / jnp.maximum(jnp.linalg.norm(f), 1e-300)
        v = (1.0 - alpha) * v + alpha * mix * f
        s = s + dt_new * v
        return (s, v, dt_new, alpha, n_pos, stationarity(s, x0, centers, faces, params, terms)), None

    def fire_cond(c):
        _, step, dens = c
        return (step < opts.max_steps) & (dens >= fire_to)

    def fire_body(c):
        inner, step, _ = c
        inner, _ = jax.lax.scan(fire_step, inner, None, length=opts.check_every)
        return inner, step + opts.check_every, dens_of(inner[0], inner[5])

    s0 = jnp.zeros((V,), dtype)
    g0 = stationarity(s0, x0, centers, faces, params, terms)
    dens0 = dens_of(s0, g0)
    inner0 = (s0, jnp.zeros((V,), dtype), params.dt.astype(dtype), jnp.asarray(fire.alpha0, dtype), jnp.asarray(0),
              g0)
    if opts.max_steps:
        inner, steps, dens = jax.lax.while_loop(fire_cond, fire_body, (inner0, jnp.asarray(0), dens0))
    else:                                 # no FIRE stage (a start that is already close)
        inner, steps, dens = inner0, jnp.asarray(0), dens0
    s = inner[0]

    near = dens < fire_to             # Newton only from where FIRE got close

    def newton_cond(c):
        _, _, it, dens, _ = c
        return near & (it < opts.newton_steps) & (dens >= opts.tol)

    def newton_body(c):
        s, g, it, dens, _ = c
        q = _modes(s, x0, centers, faces, opts)
        ds, res = _projected_cg(lambda v: hessian_vector_product(s, v, x0, centers, faces, params, terms), -g, q,
                                opts)
        s_new = s + ds
        g_new, dens_new = _density(s_new, x0, centers, faces, params, terms)
        better = dens_new < dens          # a step that does not lower the force density is refused, and Newton stops
        pick = lambda a, b: jnp.where(better, a, b)  # noqa: E731
        return (pick(s_new, s), pick(g_new, g), jnp.where(better, it + 1, opts.newton_steps), pick(dens_new, dens),
                res)

    if opts.newton_steps:
        g = inner[5]                      # the gradient where FIRE stopped
        s, _, n_newton, dens, res = jax.lax.while_loop(
            newton_cond, newton_body, (s, g, jnp.asarray(0), dens, jnp.asarray(0.0, dtype)))
    else:
        n_newton, res = jnp.asarray(0), jnp.asarray(0.0, dtype)
    info = {"fire_steps": steps, "newton_steps": n_newton, "max_normal_force_density": dens,
            "converged": dens < opts.tol, "newton_residual": res}
    return s, info


# --------------------------------------------------------------------------
# solve and its reverse rule


def _state(s, x0, faces):
    return x0 + s[:, None] * vertex_normals(x0, faces)


def _warn_forward(bad):
    if bad:
        warnings.warn("equilibrium.solve: the forward relaxation did not reach tol; its derivative is NaN "
                      "(raise max_steps or newton_steps)", EquilibriumWarning, stacklevel=2)


def _warn_linear(bad, res):
    if bad:
        warnings.warn(f"equilibrium.solve: a CG solve of the derivative ended at relative residual {float(res):.2e}; "
                      f"the derivative is NaN (raise linear_maxiter, or symmetry='project')", EquilibriumWarning,
                      stacklevel=2)


def _linear_solve(s, x0, centers, faces, params, terms, opts, rhs):
    """``y`` with ``P H P y = P rhs`` (the derivative's linear system), as a `jax.lax.custom_linear_solve`
    (symmetric: reverse mode solves the same system); NaN where CG did not converge."""
    q = jax.lax.stop_gradient(_modes(s, x0, centers, faces, opts))
    proj = (lambda v: v - q @ (q.T @ v)) if q.shape[1] else (lambda v: v)

    def op(v):
        pv = proj(v)
        return proj(hessian_vector_product(s, pv, x0, centers, faces, params, terms)) + (v - pv)

    def cg(matvec, b):
        y, res = _projected_cg(lambda v: hessian_vector_product(s, v, x0, centers, faces, params, terms), b, q, opts)
        bad = ~(res <= RESIDUAL_SLACK * opts.linear_tol)
        jax.debug.callback(_warn_linear, bad, res)
        return y * jnp.where(bad, jnp.nan, 1.0)

    return proj(jax.lax.custom_linear_solve(op, proj(rhs), solve=cg, symmetric=True))


def _warn_unconverged(bad, dens):
    if bad:
        warnings.warn(f"equilibrium.solve: the relaxation stopped at max |g|/A = {float(dens):.2e}, above tol: x_star "
                      f"is its last iterate, not an equilibrium (raise max_steps, or start closer)",
                      EquilibriumWarning, stacklevel=2)


@partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _solve(x0, centers, faces, params, terms, opts):
    s, info = _forward(x0, centers, faces, params, terms, opts)
    jax.debug.callback(_warn_unconverged, ~info["converged"], info["max_normal_force_density"])
    return _state(s, x0, faces), info


def _zero_tangent(a):
    a = jnp.asarray(a)
    if jnp.issubdtype(a.dtype, jnp.inexact):
        return jnp.zeros_like(a)
    return np.zeros(a.shape, dtype=jax.dtypes.float0)


@_solve.defjvp
def _solve_jvp(terms, opts, primals, tangents):
    """Implicit differentiation: ``H ds = -dg/dtheta . dtheta``, ``dx* = dx0 + ds n0 + s dn0``."""
    x0, centers, faces, params = primals
    dx0, dc, _, dp = tangents
    s, info = _forward(x0, centers, faces, params, terms, opts)
    s = jax.lax.stop_gradient(s)
    jax.debug.callback(_warn_unconverged, ~info["converged"], info["max_normal_force_density"])
    jax.debug.callback(_warn_forward, ~info["converged"])
    _, dg = jax.jvp(lambda a, c, p: stationarity(s, a, c, faces, p, terms), (x0, centers, params), (dx0, dc, dp))
    ds = _linear_solve(s, x0, centers, faces, params, terms, opts, -dg)
    x_star, dx_explicit = jax.jvp(lambda a: _state(s, a, faces), (x0,), (dx0,))
    dx = (dx_explicit + ds[:, None] * vertex_normals(x0, faces)) * jnp.where(info["converged"], 1.0, jnp.nan)
    return (x_star, info), (dx, jax.tree_util.tree_map(_zero_tangent, info))


def _adjoint_core(s, x0, centers, faces, params, terms, opts, xbar):
    n0 = vertex_normals(x0, faces)
    sbar = jnp.sum(xbar * n0, axis=-1)
    q = _modes(s, x0, centers, faces, opts)
    lam, res = _projected_cg(lambda v: hessian_vector_product(s, v, x0, centers, faces, params, terms), sbar, q,
                             opts)
    _, vjp_g = jax.vjp(lambda a, c, p: stationarity(s, a, c, faces, p, terms), x0, centers, params)
    x0b, cb, pb = vjp_g(-lam)
    _, vjp_x = jax.vjp(lambda a: _state(s, a, faces), x0)          # x* = x0 + s n0(x0) at fixed s
    (x0e,) = vjp_x(xbar)
    return (x0b + x0e, cb, pb), res


def _check(x0, faces, centers, params, terms):
    if x0.ndim != 2 or x0.shape[-1] != 3 or not jnp.issubdtype(x0.dtype, jnp.floating):
        raise ValueError(f"x0 must be a (V, 3) floating array, got shape {x0.shape} dtype {x0.dtype}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or not jnp.issubdtype(faces.dtype, jnp.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got shape {faces.shape} dtype {faces.dtype}")
    if centers.ndim != 2 or centers.shape[-1] != 3 or centers.shape[0] != terms.n_particles:
        raise ValueError(f"centers must be ({terms.n_particles}, 3) for terms.n_particles = {terms.n_particles}, "
                         f"got shape {centers.shape}")
    if terms.frame != "body":
        raise ValueError("equilibrium.solve holds the particles where they are (the body frame): pass terms with "
                         "frame='body'")
    if not isinstance(params, D.Params):
        raise ValueError(f"params must be a dynamics.Params, got {type(params).__name__}")


def solve(x0, faces, params: D.Params, terms: D.Terms, *, centers=None, return_info: bool = False,
          **how):
    """The equilibrium ``x_star (V, 3)`` reached from ``x0``, differentiable in ``params``, ``x0``, ``centers``.

    Args:
      x0: ``(V, 3)`` start (length); it also fixes the tangential gauge (module docstring).
      faces: ``(F, 3)`` int connectivity (kept: no remeshing; start from a remeshed, relaxed
        state such as a converged umbrella window for a result that the remesher would keep).
      params: the `dynamics.Params` pytree (every leaf traced: U, kappa_b, kappa_a, kappa_v,
        V0, A0, H0, radius, rho, chi_target, k_chi, ...).
      terms: the static `dynamics.Terms` (``frame="body"``; ``force_mode``,
        ``normal_forces`` are not used: the gradient is exact and the motion normal).
      centers: ``(P, 3)`` particle centres, held (default: none, ``P = 0``).
      return_info: also return the forward solve's numbers (not differentiated): ``fire_steps``,
        ``newton_steps``, ``max_normal_force_density``, ``converged``, ``newton_residual``.
      **how: `SolveOptions` fields (``tol``, ``max_steps``, ``symmetry``, ...).

    Returns:
      ``x_star``, or ``(x_star, info)``. ``jax.grad`` of any function of ``x_star`` gives the
      derivative of the equilibrium (NaN, with an `EquilibriumWarning`, where a solve failed).
    """
    opts = SolveOptions(**how)
    x0 = jnp.asarray(x0)
    faces = jnp.asarray(faces)
    centers = jnp.zeros((0, 3), x0.dtype) if centers is None else jnp.asarray(centers, x0.dtype)
    _check(x0, faces, centers, params, terms)
    x_star, info = _solve(x0, centers, faces, params, terms, opts)
    return (x_star, info) if return_info else x_star


def adjoint(x_star, x0, faces, params: D.Params, terms: D.Terms, xbar, *, centers=None, **how):
    """The reverse rule of `solve` as a function, with its residual reported.

    ``x_star (V, 3)`` must be `solve`'s result from ``x0`` (same ``faces``, ``params``,
    ``terms``, ``centers``); ``xbar (V, 3)`` the cotangent of ``x_star`` (e.g. ``jax.grad`` of an
    observable at ``x_star``). Returns ``((x0bar, centersbar, paramsbar), residual)`` without the
    NaN flagging of `solve` (the caller judges ``residual``).
    """
    opts = SolveOptions(**how)
    x0 = jnp.asarray(x0)
    faces = jnp.asarray(faces)
    centers = jnp.zeros((0, 3), x0.dtype) if centers is None else jnp.asarray(centers, x0.dtype)
    _check(x0, faces, centers, params, terms)
    n0 = vertex_normals(x0, faces)
    s = jnp.sum((jnp.asarray(x_star) - x0) * n0, axis=-1)
    return _adjoint_core(s, x0, centers, faces, params, terms, opts, jnp.asarray(xbar))
