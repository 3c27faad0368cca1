"""The host loop: jitted step blocks, remeshing, convergence and divergence checks.

This is the one place where the jitted side (`dynamics`) and the host side
(`remesh`, I/O) meet::

    repeat:
        state, stats = run_block(state, faces, params)   # jitted lax.scan, no host calls
        check stats: NaN / inverted faces / energy blow-up -> DivergenceError
        record a history row (energies by term, forces, mesh quality)
        every `remesh_every` blocks: flips + vertex averaging (numpy, V and F kept)
        stop when converged or the step budget is spent

Convergence (both must hold, on `patience` consecutive blocks):

* ``max_normal_force_density = max_i |f_i . n_i| / A_i < f_tol`` — the
  largest normal force per unit area (independent of mesh resolution, unlike
  the per-vertex force). Only the normal part changes the shape: tangential
  forces slide vertices within the fluid membrane, where the remesher
  redistributes them, and they do not vanish on a remeshed mesh;
* ``energy_rate = |E(t) - E(t - T_block)| / (|E(t)| T_block) < e_tol`` — the
  relative change of the total energy (bias included) per unit time.

On the FIRE route a run that meets both in a block whose fictitious time is below
`FIRE_STALL_FRACTION` of an Euler block ends ``"stalled"`` instead: its step had
collapsed, so the energy had stopped changing without the state being at rest.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import energies as E
from . import remesh as R
from .checks import check_mesh_defects, check_particles, check_run_options
from .mesh import validate_mesh

__all__ = ["DivergenceError", "RelaxResult", "relax", "DEFAULT_F_TOL", "DEFAULT_E_TOL", "FIRE_STALL_FRACTION",
           "fire_stalled",
           "reduced_volume_vesicle", "volume_for_reduced_volume", "push_out_of_particles", "ramped_targets",
           "relax_checkpoint_keys"]

DEFAULT_F_TOL = 0.05
"""Default tolerance on the normal force density (energy / length^3), 5 kappa_b / R_v^3
with Table 1. Measured: a relaxed sphere reaches 1e-5, but on a remeshed
discocyte at level 3 the analytic bending force (its Laplacian of H) keeps a
noise floor of ~0.02-0.04 that flips and averaging re-create every remesh,
so a tighter default would never be met; the energy rate is the sharp test."""

DEFAULT_E_TOL = 1e-5
"""Default tolerance on the relative energy change per unit time."""

FIRE_STALL_FRACTION = 0.1
"""A FIRE block that advanced less fictitious time than this fraction of an Euler block
(``block_steps * dt``) has stalled, and its small energy change says nothing about convergence.

FIRE halves its step at every uphill step (``F . v <= 0``). Where the force field is
discontinuous the power turns negative at almost every step and the step collapses: measured in
umbrella windows (level 4, R_p = 0.3 outside, wrapped start, default settings) FIRE's step fell to
5e-9-2e-6 in 4 of 9 windows, which the energy-rate test then called converged. The
discontinuity: contact-line vertices whose mean-curvature vector K_i is tangent to n_i, where
H_i = sign(K_i . n_i)|K_i|/2 (SPEC) jumps by |K_i| (README: "FIRE stalls at the contact line").
Membrane relaxations advance 2-10 Euler blocks of time per FIRE block (sphere and v = 0.65
vesicle, levels 3-4), far above the threshold."""


def fire_stalled(block_time, block_steps, dt) -> bool:
    """Whether a FIRE block that advanced ``block_time`` of fictitious time in ``block_steps``
    steps of nominal step ``dt`` has stalled (`FIRE_STALL_FRACTION`)."""
    return bool(block_time < FIRE_STALL_FRACTION * block_steps * dt)


class DivergenceError(RuntimeError):
    """A run diverged. ``.state``/``.faces`` hold the last good state, ``.block``
    and ``.step`` say where, ``.history`` the rows so far."""

    def __init__(self, msg, *, state, faces, block, step, history):
        super().__init__(msg)
        self.state, self.faces, self.block, self.step, self.history = state, faces, block, step, history


@dataclasses.dataclass
class RelaxResult:
    """What `relax` returns.

    Attributes:
      state: final `dynamics.State`; faces: final ``(F, 3)`` int32 (after flips).
      history: one dict per block (see `relax`).
      converged: whether the convergence criterion was met (and, on the FIRE route, FIRE had
        not stalled, `fire_stalled`).
      reason: ``"converged"``, ``"step budget"`` or ``"stalled"`` (FIRE only: the convergence
        test passed in a block whose fictitious time was below `FIRE_STALL_FRACTION` of an
        Euler block; the run stops there, not converged).
      wall_time_s: host wall time of the whole run; compile_s: of the first block.
    """

    state: D.State
    faces: np.ndarray
    history: list
    converged: bool
    reason: str
    wall_time_s: float
    compile_s: float

    @property
    def last(self) -> dict:
        return self.history[-1]


def _row(block, state, stats, dt_block, e_prev, quality, n_flipped, wall):
    e = np.asarray(stats.energies)
    row = {"block": block, "step": int(state.step), "time": float(state.time)}
    row.update({k: float(v) for k, v in zip(D.ENERGY_NAMES, e)})
    chi = np.asarray(stats.chi)
    for i, c in enumerate(chi):
        row[f"chi_{i}"] = float(c)
    centers = np.asarray(state.centers)
    for i, c in enumerate(centers):
        row[f"center_{i}"] = c.tolist()
    if centers.shape[0] == 2:
        row["distance"] = float(np.linalg.norm(centers[0] - centers[1]))
    etot = float(e[6] + e[4])
    row["E_biased"] = etot
    row["energy_rate"] = (abs(etot - e_prev) / (max(abs(etot), 1e-300) * max(dt_block, 1e-300))
                          if e_prev is not None else math.inf)
    row["max_force"] = float(stats.max_force)
    row["max_force_density"] = float(stats.max_force_density)
    row["max_normal_force_density"] = float(stats.max_normal_force_density)
    row["area"] = float(stats.area)
    row["volume"] = float(stats.volume)
    row["reduced_volume"] = float(E.reduced_volume(stats.area, stats.volume))
    row["min_angle_deg"] = quality["min_angle_deg"]
    row["max_edge_ratio"] = quality["max_edge_ratio"]
    row["n_flipped"] = n_flipped
    row["wall_s"] = wall
    return row


def _quality(state, faces):
    q = R.mesh_quality(np.asarray(state.x, dtype=np.float64), np.asarray(faces))
    return q


def relax(state: D.State, faces, params: D.Params, terms: D.Terms, *,
          block_steps: int = 100, max_steps: int = 100_000, remesh_every: int = 5,
          remesh_min_angle: float = 0.0,
          averaging: str | None = "tangential", flips: bool = True,
          f_tol: float = DEFAULT_F_TOL, e_tol: float = DEFAULT_E_TOL, patience: int = 2,
          min_steps: int = 0, blowup: float = 100.0,
          route: str = "euler", bias_ramp: float | None = None, repair_inverted: bool = False,
          callback: Callable[[dict], None] | None = None,
          checkpoint: Callable[[dict], None] | None = None,
          resume: dict | None = None) -> RelaxResult:
    """Run Euler blocks with host remeshing until converged or out of steps.

    Args:
      state: initial `dynamics.State`; faces: ``(F, 3)`` int32.
      params, terms: the model (`dynamics.make_params`, `dynamics.Terms`).
      block_steps: steps per jitted block (static; one compilation).
      max_steps: step budget.
      remesh_every: remesh after every this many blocks (0: never).
      remesh_min_angle: also remesh after any block whose mesh has a corner
        angle below this many degrees (0, the default: only on schedule).
        The mesh quality is computed every block anyway, so this costs only
        the extra remeshes.
      averaging: ``"tangential"`` (default: moves vertices within the tangent
        plane, changing area/volume ~20x less than the paper's), ``"paper"``
        or None; flips: run equiangulation.
      f_tol, e_tol, patience: the convergence criterion (module docstring).
      min_steps: do not stop before this many steps.
      blowup: a total energy above ``E0 + blowup * max(|E0|, 8 pi kappa_b)``
        is a divergence.
      route: ``"euler"`` (the paper's forward Euler, physical time),
        ``"fire"`` (FIRE minimiser: the same forces and equilibria, many
        fewer steps, fictitious time; see `dynamics.run_block_fire`) or
        ``"precond"`` (smoothed heavy-ball flow ``v = beta v + dt M f``,
        ``x += v``: the same equilibria, stable at a larger ``params.dt``,
        fictitious time; the velocity restarts at every remesh; see
        `dynamics.run_block_precond`). The energy rate of the convergence
        test is per unit of each route's own time; a FIRE run that passes it
        while its step has collapsed ends ``"stalled"``, not converged.
      bias_ramp: with a bias (``terms.bias``), move each particle's
        *effective* target towards ``params.chi_target`` by at most this much
        per block (``clip(chi*, chi - ramp, chi + ramp)``), as the umbrella
        windows do: far from its target the harmonic bias makes the Morse
        well too stiff for dt = 0.01. The run converges only once every
        effective target equals its chi*. None: no ramp.
      repair_inverted: with True, a block that ends with inverted triangles
        but finite positions is remeshed at once; the run goes on if that
        leaves no inverted triangle (`dynamics.count_inverted`; the row then has
        ``repaired = 1``) and diverges otherwise. False (default): any
        inverted triangle is a divergence. Off by default because a repair can
        hide a failure: a level-3 cup start at v = 0.6 whose stomatocyte neck
        closes below the mesh resolution stops on inverted triangles without
        it, and with it runs on (3 repairs) to the step budget with a shape the
        mesh cannot represent.
      callback: called with each history row (progress bars).
      checkpoint: called after every block (after any remesh) with a dict
        of numpy arrays and scalars holding the whole loop state (see
        `relax_checkpoint_keys`); ``resume=`` that dict continues the run
        with the same arguments and gives the same result as an
        uninterrupted run (bit-identical on the same machine).

    Returns:
      a `RelaxResult`. Each history row holds ``block, step, time``, the
      energies ``E_bending, E_area, E_volume, E_adhesion, E_bias, E_ev,
      E_total`` (E_total excludes the bias), ``chi_i``, ``center_i``,
      ``distance`` (two particles), ``energy_rate``, ``max_force``,
      ``max_force_density``, ``max_normal_force_density``, ``area``, ``volume``, ``reduced_volume``,
      ``min_angle_deg``, ``max_edge_ratio``, ``n_flipped``, ``wall_s``.

    Raises:
      DivergenceError: non-finite positions (with the step), inverted
        triangles or an energy blow-up (with the block); holds the last
        good state.
    """
    if block_steps < 1 or int(block_steps) != block_steps:
        raise ValueError(f"block_steps must be a positive integer, got {block_steps!r}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be positive, got {max_steps!r}")
    if route not in D.ROUTES:
        raise ValueError(f"route must be one of {D.ROUTES}, got {route!r}")
    if route == "precond":
        D._check_precond_terms(terms)   # before anything compiles
    check_run_options(remesh_every=remesh_every, remesh_min_angle=remesh_min_angle)
    if bias_ramp is not None and not bias_ramp > 0:
        raise ValueError(f"bias_ramp must be positive (or None), got {bias_ramp!r}")
    validate_mesh(np.asarray(state.x), np.asarray(faces))  # before anything compiles
    check_mesh_defects(np.asarray(state.x), np.asarray(faces), where=" (relax start)")
    if terms.adhesion:
        check_particles(np.asarray(state.x), np.asarray(faces), np.asarray(state.centers),
                        np.asarray(params.radius), np.asarray(params.rho), where=" (relax start)")
    faces = jnp.asarray(faces, jnp.int32)
    fire = D.init_fire(state, params) if route == "fire" else None
    pv = jnp.zeros_like(state.x) if route == "precond" else None   # the heavy-ball velocity
    t_start = _time.perf_counter()
    history: list = []
    e0_stats = jax.jit(D.block_stats, static_argnames=("t",))(state, faces, params, terms)
    e0 = float(e0_stats.energies[6] + e0_stats.energies[4])
    scale = max(abs(e0), float(E.energy_norm(params.kappa_b)))
    e_prev = e0
    good_streak = 0
    compile_s = 0.0
    block = 0
    n_flipped = 0
    target = np.asarray(params.chi_target, np.float64)
    ramped = bool(terms.bias and bias_ramp is not None)
    eff = ramped_targets(target, e0_stats.chi, bias_ramp) if ramped else target.copy()
    if resume is not None:
        state, fire, faces = _restore(resume, state, fire)
        if pv is not None:
            if "precond_v" not in resume:
                raise ValueError("resume: the checkpoint has no precond velocity; resume with the route "
                                 "it was run with")
            pv = jnp.asarray(resume["precond_v"], state.x.dtype)
        block, e_prev, good_streak = int(resume["block"]), float(resume["e_prev"]), int(resume["good_streak"])
        n_flipped, e0, scale = int(resume["n_flipped"]), float(resume["e0"]), float(resume["scale"])
        eff = np.asarray(resume["eff"], np.float64).copy()
        history = list(resume["history"])
    converged, reason = False, "step budget"
    while int(state.step) < max_steps:
        t0 = _time.perf_counter()
        p_blk = (dataclasses.replace(params, chi_target=jnp.asarray(eff, params.chi_target.dtype))
                 if ramped else params)
        new_fire = new_pv = None
        if route == "precond":
            new_pc, stats = D.run_block_precond(D.PrecondState(state=state, v=pv), faces, p_blk,
                                                n_steps=block_steps, terms=terms)
            new_state, new_pv = new_pc.state, new_pc.v
        elif fire is None:
            new_state, stats = D.run_block(state, faces, p_blk, n_steps=block_steps, terms=terms)
        else:
            new_fire, stats = D.run_block_fire(fire, faces, p_blk, n_steps=block_steps, terms=terms)
            new_state = new_fire.state
        jax.block_until_ready(new_state.x)
        dt_block = float(new_state.time) - float(state.time)
        if block == 0:
            compile_s = _time.perf_counter() - t0
        bad = int(stats.first_bad_step)
        etot = float(stats.energies[6] + stats.energies[4])
        problem = None
        repaired = 0
        if bad >= 0:
            problem = f"positions became NaN/inf at step {bad}"
        elif int(stats.n_inverted) > 0:
            problem = f"{int(stats.n_inverted)} triangles inverted"
            if repair_inverted and math.isfinite(etot):
                x, f, info = R.regularize(np.asarray(new_state.x), np.asarray(faces), flips=flips,
                                          averaging=averaging)
                if terms.adhesion:
                    x = push_out_of_particles(x, np.asarray(new_state.centers), np.asarray(params.radius))
                left = D.count_inverted(x, f)
                if left:
                    problem += f", {left} left after a remesh"
                else:  # repaired: go on from the remeshed state
                    problem, repaired = None, 1
                    n_flipped += info["n_flipped"]
                    new_state = dataclasses.replace(new_state, x=jnp.asarray(x, new_state.x.dtype))
                    faces = jnp.asarray(f, jnp.int32)
                    new_fire, new_pv = _restart_inertia(new_fire, new_pv, new_state)
        elif not math.isfinite(etot) or etot > e0 + blowup * scale:
            problem = f"energy blew up ({etot:.4g}, started at {e0:.4g})"
        if problem is not None:
            last_step = bad - 1 if bad >= 0 else int(new_state.step)
            advice = (f"Try a smaller dt (now {float(params.dt):g}); with particles the Morse well and "
                      f"the contact line set the limit, and a coarser mesh does not raise it (README: "
                      f"largest stable dt)." if terms.n_particles else
                      f"Try a smaller dt (now {float(params.dt):g}) or a coarser mesh.")
            raise DivergenceError(
                f"diverged in block {block} (steps {int(state.step)}..{int(state.step) + block_steps}):"
                f" {problem}. The last good state (step {int(state.step)}) is kept on the error. " + advice,
                state=state, faces=np.asarray(faces), block=block, step=last_step, history=history)
        state = new_state
        if fire is not None:
            fire = new_fire
        if pv is not None:
            pv = new_pv
        q = _quality(state, faces)
        row = _row(block, state, stats, dt_block, e_prev, q, n_flipped, _time.perf_counter() - t_start)
        row["repaired"] = repaired
        e_prev = etot
        history.append(row)
        if callback is not None:
            callback(row)
        at_target = bool(np.all(eff == target))
        if ramped:
            row["chi_target_eff"] = eff.tolist()
        ok = row["max_normal_force_density"] < f_tol and row["energy_rate"] < e_tol and at_target
        good_streak = good_streak + 1 if ok else 0
        block += 1
        if ramped:
            eff = ramped_targets(target, stats.chi, bias_ramp)
        if good_streak >= patience and int(state.step) >= min_steps:
            if fire is not None and fire_stalled(dt_block, block_steps, float(params.dt)):
                converged, reason = False, "stalled"
            else:
                converged, reason = True, "converged"
            break
        scheduled = bool(remesh_every) and block % remesh_every == 0
        slivers = remesh_min_angle > 0 and q["min_angle_deg"] < remesh_min_angle
        if (scheduled or slivers) and int(state.step) < max_steps:
            x, f, info = R.regularize(np.asarray(state.x), np.asarray(faces), flips=flips,
                                      averaging=averaging)
            n_flipped += info["n_flipped"]
            if terms.adhesion:  # averaging at a contact line can push vertices into a particle
                x = push_out_of_particles(x, np.asarray(state.centers), np.asarray(params.radius))
            state = dataclasses.replace(state, x=jnp.asarray(x, state.x.dtype))
            fire, pv = _restart_inertia(fire, pv, state)
            faces = jnp.asarray(f, jnp.int32)
        if checkpoint is not None:
            checkpoint(_pack(state, fire, faces, pv=pv, block=block, e_prev=e_prev, good_streak=good_streak,
                             n_flipped=n_flipped, e0=e0, scale=scale, eff=eff, history=history))
    return RelaxResult(state=state, faces=np.asarray(faces), history=history, converged=converged,
                       reason=reason, wall_time_s=_time.perf_counter() - t_start, compile_s=compile_s)


def _restart_inertia(fire, pv, state):
    """After a remesh (it moves vertices): FIRE and the heavy ball start again at rest.

    ``fire``: the `dynamics.FireState` or None; ``pv``: the precond velocity or
    None; ``state``: the remeshed `dynamics.State`. Returns ``(fire, pv)``.
    """
    if fire is not None:
        fire = dataclasses.replace(fire, state=state, v=jnp.zeros_like(fire.v),
                                   alpha=jnp.full_like(fire.alpha, D.FIRE_DEFAULTS["alpha0"]))
    if pv is not None:
        pv = jnp.zeros_like(pv)
    return fire, pv


def ramped_targets(target, chi, ramp):
    """Effective umbrella targets: ``clip(chi*, chi - ramp, chi + ramp)`` (host numpy).

    Far from its target the harmonic bias makes the Morse well too stiff for
    the time step, so the target the dynamics sees moves towards chi* by at
    most ``ramp`` per block. Shared by `relax` (``bias_ramp``) and the
    umbrella windows.
    """
    chi = np.asarray(chi, np.float64)
    return np.clip(np.asarray(target, np.float64), chi - ramp, chi + ramp)


def push_out_of_particles(x, centers, radii):
    """Project membrane vertices that lie inside a particle radially onto its surface.

    Host side (numpy). ``x (V, 3)``, ``centers (P, 3)``, ``radii (P,)``; returns a copy.
    Vertex averaging at the kinked contact line can move vertices inside a
    particle, where the Morse repulsion is huge; this puts them back.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    for c, r in zip(np.asarray(centers, np.float64), np.asarray(radii, np.float64)):
        v = x - c
        n = np.linalg.norm(v, axis=1)
        inside = n < r
        x[inside] = c + v[inside] * (r / n[inside])[:, None]
    return x


relax_checkpoint_keys = ("state_x", "state_centers", "state_step", "state_time", "faces", "block",
                         "e_prev", "good_streak", "n_flipped", "e0", "scale", "eff", "history",
                         "fire_v", "fire_vc", "fire_dt", "fire_alpha", "fire_n_pos", "precond_v")
"""Keys of the dict `relax` hands to ``checkpoint`` (the fire_* ones only on the FIRE route,
``precond_v`` only on the precond route)."""


def _pack(state, fire, faces, pv=None, **scalars):
    out = {"state_x": np.asarray(state.x), "state_centers": np.asarray(state.centers),
           "state_step": np.asarray(state.step), "state_time": np.asarray(state.time),
           "faces": np.asarray(faces)}
    if fire is not None:
        out.update(fire_v=np.asarray(fire.v), fire_vc=np.asarray(fire.vc), fire_dt=np.asarray(fire.dt),
                   fire_alpha=np.asarray(fire.alpha), fire_n_pos=np.asarray(fire.n_pos))
    if pv is not None:
        out["precond_v"] = np.asarray(pv)
    scalars["history"] = list(scalars["history"])
    out.update(scalars)
    return out


def _restore(d, state, fire):
    dt = state.x.dtype
    st = D.State(x=jnp.asarray(d["state_x"], dt), centers=jnp.asarray(d["state_centers"], dt),
                 step=jnp.asarray(d["state_step"], state.step.dtype), time=jnp.asarray(d["state_time"], dt))
    if fire is not None:
        if "fire_v" not in d:
            raise ValueError("resume: the checkpoint has no FIRE state; resume with the route it was run with")
        fire = D.FireState(state=st, v=jnp.asarray(d["fire_v"], dt), vc=jnp.asarray(d["fire_vc"], dt),
                           dt=jnp.asarray(d["fire_dt"], dt), alpha=jnp.asarray(d["fire_alpha"], dt),
                           n_pos=jnp.asarray(d["fire_n_pos"], jnp.int32))
    return st, fire, jnp.asarray(d["faces"], jnp.int32)


def volume_for_reduced_volume(v, area=4.0 * np.pi):
    """``V0 = v A^(3/2) / (6 sqrt(pi))``: the volume of reduced volume v at area A."""
    return float(v) * float(area) ** 1.5 / (6.0 * np.sqrt(np.pi))


def reduced_volume_vesicle(v: float, *, level: int = 3, start="oblate", kappa_b: float = 0.01,
                           kappa_a: float = 1.0, kappa_v: float = 2.0, A0: float = 4.0 * np.pi,
                           route: str = "fire", force_mode: str = "analytic", dt: float = 0.01,
                           max_steps: int = 20_000, block_steps: int = 100, dtype=jnp.float64,
                           **relax_kw) -> RelaxResult:
    """Relax a particle-free vesicle at reduced volume ``v`` (paper §3.3, ESI §2).

    Args:
      v: target reduced volume in (0, 1]; sets ``V0 = v A0^(3/2) / (6 sqrt pi)``.
      level: icosphere level of the mesh.
      start: ``"oblate"`` (gives the discocyte / biconcave shape at v = 0.65),
        ``"prolate"``, ``"sphere"``, ``"stomatocyte"`` (two nested spheres
        joined by a resolved neck, `mesh.stomatocyte`; about as many faces as
        the icosphere ``level``), ``"cup"`` (a bent oblate, `mesh.cup`; it
        relaxes to a cup-shaped discocyte, not a stomatocyte), or a `Mesh` to
        start from. Spheroid and stomatocyte starts already have the target
        reduced volume.
      kappa_a, kappa_v: area and volume penalty moduli. Table 1's (1, 2) are
        the defaults; they are penalties, not constraints, so the reached v
        differs from the target (measured at level 3, v = 0.65 from an
        oblate start: v = 0.703, area -2.7%, volume +3.8%); stiff penalties
        (100, 100) reach v within 0.1%.
      route: ``"fire"`` (default: an equilibrium fast), ``"precond"`` (the
        same equilibrium, stable at a larger dt: 0.05 at levels 3-4) or
        ``"euler"`` (the paper's dynamics); other keywords go to `relax`.

    Returns:
      the `RelaxResult` of the relaxation (``.state.x``, ``.faces``).
    """
    from .mesh import Mesh, cup, spheroid, spheroid_with_reduced_volume, stomatocyte

    if not 0.0 < v <= 1.0:
        raise ValueError(f"reduced volume must lie in (0, 1], got {v!r}")
    if isinstance(start, Mesh):
        mesh = start
    elif start == "sphere" or v >= 0.999:
        mesh = spheroid(level, 1.0, area=A0)  # a sphere scaled to the area A0
    elif start in ("oblate", "prolate"):
        mesh = spheroid_with_reduced_volume(level, v, start, area=A0)
    elif start == "cup":
        mesh = cup(level, v, area=A0)
    elif start == "stomatocyte":
        mesh = stomatocyte(level, v, area=A0)
    else:
        raise ValueError("start must be 'sphere', 'oblate', 'prolate', 'stomatocyte', 'cup' or a Mesh, "
                         f"got {start!r}")
    V0 = volume_for_reduced_volume(v, A0)
    terms = D.Terms(bending=True, area=True, volume=kappa_v > 0, force_mode=force_mode)
    params = D.make_params(kappa_b=kappa_b, kappa_a=kappa_a, A0=A0, kappa_v=kappa_v, V0=V0, dt=dt,
                           dtype=dtype)
    state = D.init_state(np.asarray(mesh.vertices), dtype=dtype)
    return relax(state, mesh.faces, params, terms, route=route, max_steps=max_steps,
                 block_steps=block_steps, **relax_kw)
