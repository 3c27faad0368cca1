"""Relaxing one membrane (`relax`), and the vesicles the shape diagram starts from.

`relax` is one window (W = 1) of the host loop of `jaxvesicle.engine`: jitted step blocks of
a route of `jaxvesicle.integrators`, and between them on the host the divergence checks,
a history row (energies by term, forces, mesh quality), the convergence and stall tests
(`engine` module docstring), the remesh and the checkpoint.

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
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import energies as E
from . import engine
from . import integrators as I
from . import remesh as R
from .checks import check_mesh_defects, check_particles
from .engine import push_out_of_particles, ramped_targets
from .mesh import validate_mesh

__all__ = ["DivergenceError", "RelaxResult", "relax", "DEFAULT_F_TOL", "DEFAULT_E_TOL", "FIRE_STALL_FRACTION",
           "reduced_volume_vesicle", "reduced_volume_model", "volume_for_reduced_volume", "push_out_of_particles",
           "ramped_targets", "relax_checkpoint_keys"]

DEFAULT_F_TOL = 0.05
"""Default tolerance on the normal force density (energy / length^3), 5 kappa_b / R_v^3
with Table 1. Measured: a relaxed sphere reaches 1e-5, but on a remeshed
discocyte at level 3 the analytic bending force (its Laplacian of H) keeps a
noise floor of ~0.02-0.04 that flips and averaging re-create every remesh,
so a tighter default would never be met; the energy rate is the sharp test."""

DEFAULT_E_TOL = 1e-5
"""Default tolerance on the relative energy change per unit time."""

FIRE_STALL_FRACTION = I.Fire.stall_fraction
"""The default `integrators.Fire.stall_fraction` (0.1): a FIRE block that advanced less
fictitious time than this fraction of an Euler block (``block_steps * dt``) has stalled, and
its small energy change says nothing about convergence (see `integrators.Fire`; docs/numerics.md:
"FIRE stalls at the contact line")."""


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
      converged: whether the convergence criterion was met (and the route had not stalled).
      reason: ``"converged"``, ``"step budget"`` or ``"stalled"`` (FIRE only: the convergence
        test passed in a block whose fictitious time was below `FIRE_STALL_FRACTION` of an
        Euler block; the run stops there, not converged); ``str`` of `status`.
      status: the `engine.WindowStatus`.
      wall_time_s: host wall time of the whole run; compile_s: of the first block.
    """

    state: D.State
    faces: np.ndarray
    history: list
    converged: bool
    reason: str
    wall_time_s: float
    compile_s: float
    status: engine.WindowStatus | None = None

    @property
    def last(self) -> dict:
        return self.history[-1]


def _row(block, state, stats, rate, quality, n_flipped, wall):
    """A history row of window 0 of a block report (host numpy)."""
    e = np.asarray(stats.energies)
    row = {"block": block, "step": int(state.step), "time": float(state.time)}
    row.update({k: float(v) for k, v in zip(D.ENERGY_NAMES, e)})
    for i, c in enumerate(np.asarray(stats.chi)):
        row[f"chi_{i}"] = float(c)
    centers = np.asarray(state.centers)
    for i, c in enumerate(centers):
        row[f"center_{i}"] = c.tolist()
    if centers.shape[0] == 2:
        row["distance"] = float(np.linalg.norm(centers[0] - centers[1]))
    row["E_biased"] = float(e[6] + e[4])
    row["energy_rate"] = float(rate)
    for k in ("max_force", "max_force_density", "max_normal_force_density", "area", "volume"):
        row[k] = float(getattr(stats, k))
    row["reduced_volume"] = float(E.reduced_volume(stats.area, stats.volume))
    row["min_angle_deg"] = quality["min_angle_deg"]
    row["max_edge_ratio"] = quality["max_edge_ratio"]
    row["n_flipped"] = n_flipped
    row["wall_s"] = wall
    return row


def _check_start(state, faces, params, terms):
    validate_mesh(np.asarray(state.x), np.asarray(faces))  # before anything compiles
    check_mesh_defects(np.asarray(state.x), np.asarray(faces), where=" (relax start)")
    if terms.adhesion:
        check_particles(np.asarray(state.x), np.asarray(faces), np.asarray(state.centers),
                        np.asarray(params.radius), np.asarray(params.rho), where=" (relax start)")


def _divergence(res, history, params, terms, block_steps):
    """The `DivergenceError` of a relax whose one window diverged (at its last good state)."""
    state = engine.window(res.state, 0)
    start = int(state.step)
    advice = (f"Try a smaller dt (now {float(params.dt):g}); with particles the Morse well and "
              f"the contact line set the limit, and a coarser mesh does not raise it (docs/numerics.md: "
              f"Stability limits)." if terms.n_particles else
              f"Try a smaller dt (now {float(params.dt):g}) or a coarser mesh.")
    return DivergenceError(
        f"diverged in block {res.n_blocks - 1} (steps {start}..{start + block_steps}): {res.status[0].cause}. "
        f"The last good state (step {start}) is kept on the error. " + advice,
        state=state, faces=np.asarray(res.faces[0]), block=res.n_blocks - 1, step=int(res.fail_step[0]),
        history=history)


def relax(state: D.State, faces, params: D.Params, terms: D.Terms, *,
          block_steps: int = 100, max_steps: int = 100_000, remesh_every: int = 5,
          remesh_min_angle: float = 0.0,
          averaging: str | None = "tangential", flips: bool = True,
          f_tol: float = DEFAULT_F_TOL, e_tol: float = DEFAULT_E_TOL, patience: int = 2,
          min_steps: int = 0, blowup: float = 100.0, test: str = "rate",
          fixed_point_tol: float = 1e-4, fixed_point_cycles: int = 2,
          route="euler", bias_ramp: float | None = None, repair_inverted: bool = False,
          callback: Callable[[dict], None] | None = None,
          checkpoint: Callable[[dict], None] | None = None,
          resume: dict | None = None) -> RelaxResult:
    """Relax one membrane: blocks of ``route`` with host remeshing until converged or out of steps.

    One window of the host loop (`engine.run_loop`, W = 1): the divergence checks,
    convergence and stall tests, remesh, push-out, repair and checkpoint are the loop's.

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
      test: ``"rate"`` (the energy-rate test above) or ``"equilibrium"``: converged means
        max |f.n|/A_i < ``f_tol`` and the energy just before each remesh unchanged, relative
        ``fixed_point_tol``, over ``fixed_point_cycles`` remesh cycles; ``remesh_every`` is then
        the most blocks between remeshes while not relaxed (`engine.LoopOptions`). Meant for
        the equilibrium mode (``terms.normal_forces`` and a quadrature adhesion rule).
      route: a name of `integrators.ROUTES` or an integrator object:
        ``"euler"`` (the paper's forward Euler, physical time),
        ``"fire"`` (FIRE minimiser: the same forces and equilibria, many
        fewer steps, fictitious time; `integrators.Fire`) or
        ``"precond"`` (smoothed heavy-ball flow ``v = beta v + dt M f``,
        ``x += v``: the same equilibria, stable at a larger ``params.dt``,
        fictitious time; the velocity restarts at every remesh;
        `integrators.SmoothedHeavyBall`). The energy rate of the convergence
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
    integrator = I.route(route)
    integrator.check_terms(terms)   # before anything compiles
    if bias_ramp is not None and not bias_ramp > 0:
        raise ValueError(f"bias_ramp must be positive (or None), got {bias_ramp!r}")
    opts = engine.LoopOptions(block_steps=block_steps, max_steps=max_steps, remesh_every=remesh_every,
                              remesh_min_angle=remesh_min_angle, averaging=averaging, flips=flips,
                              repair_inverted=repair_inverted, f_tol=f_tol, e_tol=e_tol, patience=patience,
                              min_steps=min_steps, blowup=blowup, test=test,
                              fixed_point_tol=fixed_point_tol, fixed_point_cycles=fixed_point_cycles,
                              ramp=bias_ramp if terms.bias else None, rate_from_start=True)
    _check_start(state, faces, params, terms)
    one = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)  # noqa: E731
    history = list(resume["history"]) if resume is not None else []

    def on_block(rep: engine.BlockReport):
        if rep.status[0].failed:
            return  # no row for a block that diverged: the run stops at its start
        s0 = engine.window(rep.state, 0)
        q = R.mesh_quality(np.asarray(s0.x, dtype=np.float64), np.asarray(rep.faces[0]))
        row = _row(len(history), s0, engine.window(rep.stats, 0), rep.energy_rate[0], q,
                   int(rep.n_flipped[0]), rep.wall_s)
        row["repaired"] = int(rep.repaired[0])
        if opts.ramp is not None:
            row["chi_target_eff"] = rep.eff_used[0].tolist()
        history.append(row)
        if callback is not None:
            callback(row)

    def on_checkpoint(arrays):
        checkpoint({**arrays, "history": list(history)})

    res = engine.run_loop(integrator, one(state), np.asarray(faces)[None], one(params), terms,
                          np.asarray(params.chi_target)[None], opts, batching="single", on_block=on_block,
                          checkpoint=None if checkpoint is None else on_checkpoint, resume=resume)
    status = res.status[0]
    if status.failed:
        raise _divergence(res, history, params, terms, block_steps)
    return RelaxResult(state=engine.window(res.state, 0), faces=np.asarray(res.faces[0], np.int32),
                       history=history, converged=status.converged, reason=str(status),
                       wall_time_s=res.wall_s, compile_s=res.compile_s, status=status)


relax_checkpoint_keys = ("x", "centers", "step", "time", "faces", "status", "n_blocks", "integrator",
                         "streak", "e_prev", "t_prev", "chi", "rates", "eff", "repairs", "e0", "scale",
                         "n_flipped", "fail_step", "history")
"""Keys of the dict `relax` hands to ``checkpoint`` (each array with a leading window axis of
length 1): the loop's (`engine.run_loop`), ``stats_<field>`` of `dynamics.BlockStats`, the
route's own (``fire_v, fire_vc, fire_dt, fire_alpha, fire_n_pos`` on the FIRE route,
``precond_v`` on the precond route) and ``history`` (the rows so far)."""


def volume_for_reduced_volume(v, area=4.0 * np.pi):
    """``V0 = v A^(3/2) / (6 sqrt(pi))``: the volume of reduced volume v at area A."""
    return float(v) * float(area) ** 1.5 / (6.0 * np.sqrt(np.pi))


def reduced_volume_model(v: float, *, kappa_b: float = 0.01, kappa_a: float = 1.0, kappa_v: float = 2.0,
                         A0: float = 4.0 * np.pi, force_mode: str = "analytic", dt: float = 0.01,
                         dtype=jnp.float64) -> tuple[D.Params, D.Terms]:
    """``(params, terms)`` of the particle-free vesicle `reduced_volume_vesicle` relaxes: bending,
    the area penalty around ``A0`` and (``kappa_v > 0``) the volume penalty around
    ``V0 = v A0^(3/2) / (6 sqrt pi)`` (`volume_for_reduced_volume`)."""
    terms = D.Terms(bending=True, area=True, volume=kappa_v > 0, force_mode=force_mode)
    params = D.make_params(kappa_b=kappa_b, kappa_a=kappa_a, A0=A0, kappa_v=kappa_v,
                           V0=volume_for_reduced_volume(v, A0), dt=dt, dtype=dtype)
    return params, terms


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
        joined by a resolved neck, `shapes.stomatocyte`; about as many faces as
        the icosphere ``level``), ``"cup"`` (a bent oblate, `shapes.cup`; it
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
    from .mesh import Mesh
    from .shapes import cup, spheroid, spheroid_with_reduced_volume, stomatocyte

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
    params, terms = reduced_volume_model(v, kappa_b=kappa_b, kappa_a=kappa_a, kappa_v=kappa_v, A0=A0,
                                         force_mode=force_mode, dt=dt, dtype=dtype)
    state = D.init_state(np.asarray(mesh.vertices), dtype=dtype)
    return relax(state, mesh.faces, params, terms, route=route, max_steps=max_steps,
                 block_steps=block_steps, **relax_kw)
