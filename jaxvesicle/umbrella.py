"""Umbrella windows over the wrapping fraction as one vmapped batch (paper §3.1).

Each window is one vesicle with its own positions, its own faces (after
flips the connectivity differs per window) and its own target chi*. A
block advances every window at once: ``jax.vmap`` of the jitted FIRE or
Euler block over the window axis. Between blocks the host remeshes each
window and updates each window's status; a window that diverges is frozen at
its last good state and flagged, and does not stop the others.

Target ramp: the harmonic bias ``k_chi/2 (chi - chi*)^2`` multiplies the
adhesion force by ``1 - k_chi (chi - chi*) / (4 pi U R^2)``; far from the
target this makes the Morse well so stiff that a step of dt = 0.01 diverges.
The host therefore moves each window's *effective* target towards chi* by at
most `ramp` per block (``chi*_eff = clip(chi*, chi - ramp, chi + ramp)``, with chi
that of the window's start before the first block);
the energy is always the harmonic bias of SPEC §1, and a window only counts
as converged once its effective target equals chi*.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import cache
from . import dynamics as D
from . import energies as E
from . import engine
from . import integrators as I
from . import remesh as R
from .checks import check_particles
from .engine import BATCHINGS, default_batching
from .geometry import total_area
from .mesh import icosphere

__all__ = ["WindowBatch", "STARTS", "single_particle_windows", "two_particle_windows", "grade_windows", "run_windows",
           "DEFAULT_RAMP", "GRADED_EDGE_QUANTILE",
           "Preset", "PRESETS", "BATCHINGS", "default_batching"]


@dataclasses.dataclass(frozen=True)
class Preset:
    """How umbrella windows are run: the model's discretisation and the loop's test.

    Attributes:
      name: the preset's name (`PRESETS`).
      adhesion_rule: `energies.ADHESION_RULES` (``"vertex"``: eq. 14; ``"quadN"``: triangle quadrature).
      normal_forces: project the membrane forces on the vertex normals (`dynamics.Terms`).
      force_mode: ``"analytic"`` (eqs. 8-16) or ``"autodiff"`` (-grad of the discrete energy).
      route: a name of `integrators.ROUTES`.
      test: the loop's convergence test (`engine.LoopOptions.test`).
      f_tol: the normal force density a converged window is below (energy / length^3).
      remesh_every: blocks between remeshes (``"rate"``), or the most blocks between remeshes
        while a window is not relaxed (``"equilibrium"``) on a mesh of at most
        `UNRELAXED_REFERENCE_FACES` triangles; finer meshes get more (`remesh_blocks`).
      max_steps: the step budget per window on a mesh of at most `UNRELAXED_REFERENCE_FACES`
        triangles; with the equilibrium test finer meshes get more (`step_budget`).
      redistribute_above: the vertex area spread above which a remesh evens out the vertex
        density (`engine.LoopOptions.redistribute_above`; 0: never).
      neighbour_restarts: rounds in which the landscape job restarts each window that did not
        converge from its nearest converged neighbour's end state (`LandscapeConfig`).
      grading: the gain of a `remesh.Grading` the landscape job grades its single-particle windows'
        meshes to at zero temperature up to level 4 (0: an even density; `LandscapeConfig.grading`:
        two-particle and thermal runs keep an even density unless told otherwise).
      fine_grading: the same gain from level `FINE_GRADING_LEVEL` up (None: ``grading``).
      fire_mass: FIRE's fictitious vertex masses, a name of `FIRE_MASSES` (`run_windows`).
    """

    name: str
    adhesion_rule: str
    normal_forces: bool
    force_mode: str
    route: str
    test: str
    f_tol: float
    remesh_every: int
    max_steps: int = 10_000
    redistribute_above: float = 0.0
    neighbour_restarts: int = 0
    grading: float = 0.0
    fine_grading: float | None = None
    fire_mass: str = "uniform"

    def step_budget(self, n_faces: int, grading: float = 0.0) -> int:
        """The preset's step budget per window for a mesh of ``n_faces`` triangles graded with
        the gain ``grading`` (`remesh.Grading`; 0: an even mesh).

        With the rate test, ``max_steps`` as it is. With the equilibrium test it grows as the
        longest unrelaxed cycle does (`remesh_blocks`: ``max_steps * ceil(F / F_ref)``, ``F_ref`` =
        `UNRELAXED_REFERENCE_FACES`): ten such cycles of 40 blocks up to level 5 (40,000 steps),
        of 160 at level 6 (160,000). A window needs at least three relaxed remeshes to pass the
        fixed-point test, and a slow one more unrelaxed cycles before them. Measured (both sides):
        at most 6,700 steps a window at level 4 for R_p = 0.3 and 14,900 at level 5 (outside
        chi* = 0.9); R_p = 0.4 outside chi* = 0.8 at level 5 took 23,800 steps and 7 remeshes, and
        R_p = 0.2 outside chi* = 0.7 at level 4 23,400-32,000 (the earlier 10,000 and 20,000 cut them
        off). A graded mesh gets ``1 + grading / 2`` times that (twice at gain 2, 1.5 times at the
        gain 1 of level 5): with gain 2 its level-5 windows took 1.5-2x the even mesh's steps
        (9,700-31,200 a window), and R_p = 0.4 outside chi* = 0.8 converged at 41,500 steps, past
        the even mesh's 40,000 (2026-12-25); with gain 1, 6,900-36,600.
        """
        if self.test != "equilibrium":
            return int(self.max_steps)
        if not (isinstance(grading, (int, float)) and grading >= 0):
            raise ValueError(f"grading must be a number >= 0, got {grading!r}")
        return int(self.max_steps * _mesh_scale(n_faces) * (1.0 + 0.5 * float(grading)))

    def grading_for(self, particles: int, temperature: float, level: int) -> float:
        """The preset's gain for a landscape of ``particles`` particles at ``temperature`` on an
        icosphere of ``level``: for one particle at zero temperature ``grading`` below level
        `FINE_GRADING_LEVEL` and ``fine_grading`` (None: ``grading``) from it up; else 0 (the
        two-particle windows gain nothing from it, docs/landscapes_equilibrium.md; the thermal
        stage's remesh keeps an even density)."""
        if particles != 1 or temperature != 0:
            return 0.0
        if level >= FINE_GRADING_LEVEL and self.fine_grading is not None:
            return float(self.fine_grading)
        return float(self.grading)

    def remesh_blocks(self, n_faces: int) -> int:
        """The preset's ``remesh_every`` for a mesh of ``n_faces`` triangles.

        With the rate test, ``remesh_every`` as it is. With the equilibrium test, the longest
        unrelaxed cycle grows with the number of triangles, ``remesh_every * max(1, F / F_ref)``
        (rounded up; ``F_ref`` = `UNRELAXED_REFERENCE_FACES`, the level-5 icosphere): FIRE's
        steps to relax the mesh-scale bending modes grow as ``1 / l^2`` (``l`` the edge length,
        ``l^2 ~ 1 / F``). Measured at level 5 (R_p = 0.3, 20,000-step budget): with 10 blocks
        (1,000 steps) every cycle was cut before max |f.n|/A_i fell below 1e-3 (it takes
        3,000-4,000 steps there without remeshing) and the windows used their whole budget
        (outside chi* = 0.3, inside 0.5); with 40 they converged in 6,000 and 8,700 steps. Coarser
        meshes keep 40: at level 4 the slow modes are the particle's, not the mesh's. With 10
        blocks there, R_p = 0.2 outside chi* = 0.7 and 0.8 and inside 0.8 were remeshed before
        they relaxed and ended on the budget; with 40, all 54 level-4 windows (R_p = 0.2, 0.3,
        0.4, both sides) converge, and the windows that converged before move by at most 0.05%
        (R_p = 0.3, 0.2 inside, 0.4 inside) or 0.15-0.20% (two windows of R_p = 0.2 and 0.4
        outside; docs/validation.md).
        """
        if self.test != "equilibrium" or not self.remesh_every:
            return int(self.remesh_every)
        return int(self.remesh_every * _mesh_scale(n_faces))


UNRELAXED_REFERENCE_FACES = 20480
"""Triangles of the level-5 icosphere: meshes up to this size get the equilibrium preset's
``remesh_every`` and ``max_steps`` as they are (`Preset.remesh_blocks`, `Preset.step_budget`)."""


def _mesh_scale(n_faces: int) -> int:
    """``ceil(F / F_ref)``, at least 1: the factor by which the equilibrium preset's longest
    unrelaxed cycle and, with it, its step budget grow on a mesh of ``n_faces`` triangles."""
    return max(1, math.ceil(int(n_faces) / UNRELAXED_REFERENCE_FACES))


REDISTRIBUTE_ABOVE = 4.0
"""The equilibrium preset's ``redistribute_above``: above the largest vertex area spread (1.75-3.2)
of the 108 converged single-particle windows of levels 4 and 5, which therefore never trigger it,
and below the 11-13 of two-particle windows wrapped from the touching sphere
(docs/landscapes_equilibrium.md)."""


GRADING_GAIN = 2.0
"""The equilibrium preset's ``grading`` (`remesh.Grading(2, 0.15)`: the vertex density three times
the far field's on the particle). Measured (docs/validation.md "A graded mesh"): R_p = 0.3 at level 4,
the largest error against the continuum 0.78% -> 0.32%, levels 4 and 5 at matched chi 0.59% ->
0.23%; R_p = 0.2 and 0.4 at level 4 1.95% -> 0.79% and 0.72% -> 0.38% at worst; gains 4 and 8
coarsen the far field so much that chi* = 0.5 gets worse."""


FIRE_MASSES = ("area", "uniform")
"""FIRE's fictitious vertex masses in `run_windows`: ``"area"`` (`integrators.Fire.local_mass`:
the mean vertex area over the vertex's own, so that the small vertices of a graded mesh do not set
the step of all) or ``"uniform"`` (one mass, FIRE as published)."""


FINE_GRADING_GAIN = 1.0
"""The equilibrium preset's ``fine_grading``: the gain from level `FINE_GRADING_LEVEL` up, where the
even mesh already puts 2x level 4's vertices round the particle. Measured at level 5 (29 windows of
R_p = 0.2 inside, 0.3 and 0.4 both sides, docs/landscapes_equilibrium.md "The graded step budget,
and a lower gain at level 5"): all converged with gain 1 as with gain 2, in about three quarters of
the steps, within 0.04 points of gain 2's error against the continuum, levels 4 (gain 2) and 5
within 0.50% at matched chi. At level 6 six windows of R_p = 0.3 started from
level 5 converge with it within 0.03% of the continuum (docs/validation.md)."""

FINE_GRADING_LEVEL = 5
"""The level from which the equilibrium preset grades with `FINE_GRADING_GAIN`."""


PRESETS = {
    "equilibrium": Preset("equilibrium", adhesion_rule="quad4", normal_forces=True, force_mode="autodiff",
                          route="fire", test="equilibrium", f_tol=1e-3, remesh_every=40,
                          max_steps=40_000, redistribute_above=REDISTRIBUTE_ABOVE, neighbour_restarts=1,
                          grading=GRADING_GAIN, fine_grading=FINE_GRADING_GAIN, fire_mass="area"),
    "paper": Preset("paper", adhesion_rule="vertex", normal_forces=False, force_mode="analytic", route="euler",
                    test="rate", f_tol=math.inf, remesh_every=5),
}
"""The two ways to run the windows (SPEC: "Two ways to run the model").

``"equilibrium"`` (the default): forces projected on the vertex normals (tangential placement
is left to the remesher), the Morse adhesion and chi integrated over each triangle (4-point
rule of the interpolated distance), the exact gradient of the discrete energy, FIRE, and the
equilibrium test: max |f.n|/A_i < 1e-3 (0.1 kappa_b / R_v^3 with Table 1) and the energy just
before each remesh flat to 1e-4 over two remesh cycles. Measured (level 4, R_p = 0.3 outside,
wrapped start): the analytic bending force of eq. (8), whose H_i = sign(K_i . n_i)|K_i|/2 jumps
at the contact line, stalls FIRE at chi* = 0.8 (|f.n|/A stays near 1 for 8,000 steps), where
the exact gradient of the (H0 = 0, sign-free) discrete energy converges in 2,200 steps.

``"paper"``: the paper's set-up as written (vertex Morse of eq. 14, full 3-D forces, the
analytic forces, forward Euler at Table 1's dt = 0.01) with the energy-rate test: the paper's
dynamics, not an equilibrium solver."""

DEFAULT_REMESH_MIN_ANGLE = 0.0
"""Off by default: remesh a window between its scheduled remeshes as soon as a
corner angle falls below this many degrees (see `run_windows`). Measured at
level 4 (FIRE): 5 degrees helped the inside particle at chi* = 0.5 (chi 0.39
against 0.25 in 8,000 steps) but made the default outside landscape worse
(four windows of chi* >= 0.6 stopped on inverted triangles instead of two, and
the barrier blurred), so it is an option, not the default."""

DEFAULT_RAMP = {"fire": 0.1, "euler": 0.02}
"""Largest change of a window's effective target per block, per route (module
docstring). Euler needs the smaller one: the ramp multiplies the Morse
stiffness by up to ``1 + k_chi ramp / (4 pi u kappa_b)`` (5 for 0.1 with the
defaults), and two-particle Euler windows at level 4 diverged within 200 steps
with 0.1; they run stably with 0.02."""


@dataclasses.dataclass
class WindowBatch:
    """Host-side description of W windows.

    Attributes:
      state: `dynamics.State` with a leading window axis (x ``(W, V, 3)``,
        centers ``(W, P, 3)``).
      faces: ``(W, F, 3)`` int32. params: `dynamics.Params` with leaf shapes
        ``(W, ...)``. terms: the shared static `dynamics.Terms`.
      targets: ``(W, P)`` the chi* of each window.
    """

    state: D.State
    faces: np.ndarray
    params: D.Params
    terms: D.Terms
    targets: np.ndarray


def _check_window_args(targets, side, radius) -> np.ndarray:
    """Validate the common window arguments; returns the targets as ``(W,)`` floats."""
    targets = np.atleast_1d(np.asarray(targets, dtype=np.float64))
    if targets.ndim != 1 or targets.size == 0:
        raise ValueError(f"targets must be a non-empty list of chi* values, got {targets!r}")
    if side not in ("outside", "inside"):
        raise ValueError(f"side must be 'outside' or 'inside', got {side!r}")
    if not (0 < radius < 1):
        raise ValueError(f"particle radius must lie in (0, 1) (the vesicle radius is 1), got {radius!r}")
    for t in targets:
        D.make_params(radius=[1.0], chi_target=t)  # validates each target before any start is built
    return targets


def _window_batch(mesh, centers, p1: D.Params, terms: D.Terms, targets, dtype) -> WindowBatch:
    """W windows from one start or one start per window, window w biased to ``targets[w]``
    for every particle.

    ``mesh``: one `Mesh` shared by every window, or a list of W meshes with one
    vertex count. ``centers``: ``(P, 3)`` shared, or ``(W, P, 3)``.
    """
    W = targets.size
    for t in targets:
        D.make_params(radius=[1.0], chi_target=t)  # validates each target
    meshes = list(mesh) if isinstance(mesh, (list, tuple)) else [mesh] * W
    centers = np.asarray(centers, np.float64)
    centers = np.broadcast_to(centers, (W,) + centers.shape) if centers.ndim == 2 else centers
    P = centers.shape[1]
    params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), p1)
    tg = np.repeat(targets[:, None], P, axis=1)
    params = dataclasses.replace(params, chi_target=jnp.asarray(tg, dtype))
    x = np.stack([np.asarray(m.vertices, np.float64) for m in meshes])
    state = D.State(x=jnp.asarray(x, dtype), centers=jnp.asarray(centers, dtype),
                    step=jnp.zeros((W,), jnp.int64), time=jnp.zeros((W,), dtype))
    faces = np.stack([np.asarray(m.faces, np.int32) for m in meshes])
    return WindowBatch(state=state, faces=faces, params=params, terms=terms, targets=tg)


STARTS = ("touching", "wrapped")
"""Window starts: ``"touching"`` (the unit sphere touching the particle, every
window the same) or ``"wrapped"`` (each window already wrapped to its chi*,
`shapes.wrapped_vesicle`)."""

def single_particle_windows(targets, *, radius=0.3, side="outside", level=4, u=2.0, rho=0.01,
                            k_chi=D.DEFAULT_K_CHI, force_mode="analytic", dtype=jnp.float64,
                            start="wrapped", fillet=None, adhesion_rule="vertex", normal_forces=False,
                            tangential_drift=0.0, **param_kw) -> WindowBatch:
    """One particle and a vesicle of area 4 pi, one window per target.

    Args:
      targets: chi* values, each in (0, 1).
      radius: particle radius R_p (C_r = +R_p outside, -R_p inside).
      side: ``"outside"`` or ``"inside"``. Body frame: the particle is fixed.
      level: icosphere level; other keywords go to `dynamics.make_params`
        (Table 1 defaults, kappa_v = 0).
      force_mode, adhesion_rule, normal_forces, tangential_drift: the model's `dynamics.Terms`
        (a `Preset` names a consistent set).
      start: ``"wrapped"`` (default) or ``"touching"``. ``"touching"``: the unit
        sphere with the particle touching it
        (centre at (0, 0, 1 + R_p) outside, (0, 0, 1 - R_p) inside); the bias
        has to drive the contact line all the way to chi*, and at levels 4
        and 5 the mesh pins it first (docs/landscapes_paper_discretisation.md). ``"wrapped"``:
        window w starts from `shapes.wrapped_vesicle` at chi = targets[w] (the
        membrane on the particle over a cap, joined to the vesicle by a rim of
        radius ``fillet``, default R_p (`shapes.wrapped_profile`); the particle
        centre on the z axis), so the bias
        only has to hold it there while the shape relaxes. Raises ValueError
        where the mesh is too coarse for a window's neck (the particle ends
        up on the wrong side, or straddles the membrane).
    """
    from .shapes import wrapped_vesicle

    targets = _check_window_args(targets, side, radius)
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    p1 = D.make_params(radius=[radius], u=u, rho=rho, k_chi=k_chi, dtype=dtype, **param_kw)
    if start == "touching":
        mesh = icosphere(level)
        c = np.array([0.0, 0.0, 1.0 + radius if side == "outside" else 1.0 - radius])[None]
        check = [(mesh, c)]
    else:
        from concurrent.futures import ThreadPoolExecutor

        distinct, area = sorted(set(targets.tolist())), float(np.asarray(p1.A0))
        build = lambda t: wrapped_vesicle(level, radius, side, float(t), fillet=fillet, rho=rho, area=area)  # noqa: E731
        # numpy's kernels release the GIL, so the starts build side by side on the cores (as `grade_windows`)
        with ThreadPoolExecutor(max_workers=max(1, min(cpu_core_count(), len(distinct)))) as pool:
            one = dict(zip(distinct, pool.map(build, distinct)))
        built = [one[float(t)] for t in targets]  # a repeated target (padding) is built once
        mesh = [m for m, _ in built]
        c = np.stack([cw[None] for _, cw in built])
        check = [(m, cw[None]) for m, cw in built]
    for (m, cw), t in zip(check, targets):
        where = f" (umbrella window chi* = {t:g}, {side}, {start} start)" if start == "wrapped" else \
            f" (umbrella windows, {side})"
        got = check_particles(m.vertices, m.faces, cw, [radius], rho, where=where)  # before anything compiles
        if got[0]["side"] != side:
            raise ValueError(f"the wrapped start at chi* = {t:g} puts the particle {got[0]['side']} the mesh, "
                             f"not {side}: level {level} is too coarse for its neck; use a higher level, a "
                             f"smaller chi* or start='touching'")
    terms = D.Terms(bending=True, area=True, n_particles=1, bias=True, frame="body",
                    force_mode=force_mode, adhesion_rule=adhesion_rule, normal_forces=normal_forces,
                    tangential_drift=tangential_drift)
    return _window_batch(mesh, c, p1, terms, targets, dtype)


def two_particle_windows(targets, *, radius=0.3, side="outside", level=4, separation_deg=90.0, u=2.0,
                         rho=0.01, k_chi=D.DEFAULT_K_CHI, k_ev=D.DEFAULT_K_EV, mobility=0.01,
                         force_mode="analytic", dtype=jnp.float64, adhesion_rule="vertex", normal_forces=False,
                         frame="space", k_dist=None, distance=None, tangential_drift=0.0, **param_kw) -> WindowBatch:
    """Two particles touching a unit spherical vesicle, both biased to the same chi* (Figs. 4-5).

    Args:
      targets: chi* values, each in (0, 1); both particles of a window share it.
      radius: both particles' radius R_p. side: ``"outside"`` or ``"inside"``.
      separation_deg: angle between the two contact points, seen from the
        vesicle centre, in the xz plane symmetric about +z (default 90:
        "initially distant").
      mobility: particle mobility 1/gamma_p (Table 1: 1/100), with excluded volume ``k_ev``.
      frame: ``"space"`` (default: the particles move, paper §2.5) or ``"body"`` (both
        centres held at their start: the window is a constrained equilibrium at that
        separation, which free particles do not have: they drift together).
      k_dist: with a value (energy/length^2, > 0), a second umbrella coordinate: the distance
        between the two centres is biased by ``k_dist / 2 (d - distance)^2``
        (`dynamics.Terms.distance_bias`; in ``E_bias``), so that particles free to move (space
        frame) hold their separation and each window is a constrained equilibrium at
        (chi*, d*). None (default): no distance bias.
      distance: its target d* (length): a number, or one per window (a sequence as long as
        ``targets``: a two-dimensional grid of windows); None: the start's distance.
        Needs ``k_dist``; each value must be at least 2 R_p (the particles in contact).
      **param_kw: other keywords, passed to `dynamics.make_params`.

    The centres are placed by `host_geometry.site_center` so that each particle's
    nearest vertex sits at the Morse minimum.
    """
    from .geometry import vertex_normals
    from .host_geometry import site_center

    targets = _check_window_args(targets, side, radius)
    if frame not in ("space", "body"):
        raise ValueError(f"frame must be 'space' or 'body', got {frame!r}")
    if not 0.0 < separation_deg <= 180.0:
        raise ValueError(f"separation_deg must lie in (0, 180], got {separation_deg!r}")
    mesh = icosphere(level)
    h = np.radians(separation_deg) / 2.0
    normals = np.asarray(vertex_normals(mesh.vertices, mesh.faces))
    centers = np.stack([site_center(mesh.vertices, mesh.faces, side, radius, normals=normals,
                                    direction=(sx * np.sin(h), 0.0, np.cos(h)))
                        for sx in (1.0, -1.0)])
    if np.linalg.norm(centers[0] - centers[1]) < 2 * radius:
        raise ValueError(f"separation_deg = {separation_deg} puts the two particles of radius {radius} into "
                         f"each other: use a larger angle")
    check_particles(mesh.vertices, mesh.faces, centers, [radius, radius], rho,
                    where=f" (two-particle windows, {side})")  # before anything compiles
    d_start = float(np.linalg.norm(centers[0] - centers[1]))
    if k_dist is None:
        if distance is not None:
            raise ValueError("distance (the target of the distance bias) needs k_dist, its stiffness")
        d_targets = None
    else:
        if not (np.isfinite(k_dist) and k_dist > 0):
            raise ValueError(f"k_dist must be positive and finite, got {k_dist!r}")
        d = np.asarray(d_start if distance is None else distance, np.float64)
        d_targets = np.full(targets.shape, float(d)) if d.ndim == 0 else d
        if d_targets.shape != targets.shape:
            raise ValueError(f"distance: one target distance, or one per window ({targets.size}), got "
                             f"{np.shape(distance)}")
        if not (np.isfinite(d_targets).all() and (d_targets >= 2.0 * radius).all()):
            raise ValueError(f"each target distance must be finite and at least 2 R_p = {2 * radius:g} (the two "
                             f"particles in contact), got {d_targets.tolist()}")
    p1 = D.make_params(radius=[radius, radius], u=u, rho=rho, k_chi=k_chi, k_ev=k_ev, mobility=mobility,
                       dtype=dtype, **({} if k_dist is None else {"k_dist": k_dist, "dist_target": d_start}),
                       **param_kw)
    terms = D.Terms(bending=True, area=True, n_particles=2, bias=True, excluded_volume=k_ev > 0,
                    distance_bias=k_dist is not None, frame=frame, force_mode=force_mode,
                    adhesion_rule=adhesion_rule, normal_forces=normal_forces, tangential_drift=tangential_drift)
    batch = _window_batch(mesh, centers, p1, terms, targets, dtype)
    if d_targets is None:
        return batch
    return dataclasses.replace(batch, params=dataclasses.replace(batch.params,
                                                                 dist_target=jnp.asarray(d_targets, dtype)))


def cpu_core_count() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def xla_flags_with_host_devices(flags: str, n: int) -> str:
    """``flags`` (an ``XLA_FLAGS`` string) with ``--xla_force_host_platform_device_count=n``,
    replacing any count already there. It takes effect only in a process whose JAX
    CPU backend has not started yet."""
    rest = re.sub(r"\s*--xla_force_host_platform_device_count=\S*", "", flags or "")
    return (rest + f" --xla_force_host_platform_device_count={int(n)}").strip()


def auto_devices():
    """The devices of ``jaxvesicle landscape --devices auto`` (the default): one XLA CPU device
    per core when JAX runs on the CPU (``"cores"``), None (the one default device) on an
    accelerator or where JAX's CPU backend had already started with one device.

    Measured (the default job, level 4, 9 windows, idle 2-core CPU): 154 s on one device,
    100 s on two.
    """
    cores = cpu_core_count()
    flags = os.environ.get("XLA_FLAGS", "")
    if cores > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = xla_flags_with_host_devices(flags, cores)
    if jax.default_backend() != "cpu":
        return None
    devs = jax.devices("cpu")
    return devs if len(devs) > 1 else None


def cpu_core_devices():
    """One XLA CPU device per core (``jaxvesicle landscape --devices cores``).

    Sets ``XLA_FLAGS`` (unless it already asks for host devices) and returns
    ``jax.devices("cpu")``. Raises ValueError (the CLI's exit 2) if JAX's CPU backend had
    already started with one device, naming the ``XLA_FLAGS`` to set instead.
    """
    cores = cpu_core_count()
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = xla_flags_with_host_devices(flags, cores)
    devs = jax.devices("cpu")
    if len(devs) < 2 and cores > 1:
        raise ValueError(f"--devices cores: JAX started with {len(devs)} CPU device before the flag could be "
                         f"set; run with XLA_FLAGS={xla_flags_with_host_devices('', cores)} instead")
    return devs


def _frozen_window_numbers(stats, final, faces, params, eff, terms, status):
    """Energies ``(W, 7)`` and chi ``(W, P)`` describing each window's returned mesh.

    A diverged window is frozen at the state its failing block started from;
    when a remesh came between its last good block and the failing one, its
    last stats describe the mesh before that remesh (measured at level 4,
    R_p = 0.2 outside, chi* = 0.95: reported chi 0.945, returned mesh 0.727),
    and a window that diverges in its first block has no good stats at all
    (it reported chi = NaN). Such windows are evaluated again on the returned mesh (with the effective
    target of the failing block), so that every reported number belongs to the
    reported mesh.
    """
    en = np.array(stats.energies)
    chi = np.array(stats.chi)
    for w in [w for w, s in enumerate(status) if s.failed]:
        s_w = engine.window(final, w)
        p_w = dataclasses.replace(engine.window(params, w),
                                  chi_target=jnp.asarray(eff[w], params.chi_target.dtype).reshape(-1))
        e_w, c_w = engine.energy_terms_jit(s_w.x, s_w.centers, jnp.asarray(faces[w]), p_w, t=terms)
        en[w], chi[w] = np.asarray(e_w), np.asarray(c_w)
    return en, chi


GRADED_EDGE_QUANTILE = 0.1
"""With ``grading``, `run_windows` caps FIRE's step by this quantile of the edge lengths instead of
their mean (`integrators.Fire.edge_quantile`): the small edges near the particles set the stable
step of a graded mesh."""


def grade_windows(batch: WindowBatch, grading: R.Grading, *, stages: int = 10) -> WindowBatch:
    """The batch with every window's mesh taken to ``grading``'s vertex density round its particles
    (`remesh.grade`, then the vertices that the chords put inside a particle pushed out onto it).

    The surface, the particles and everything else stay; the start of a run with
    ``run_windows(grading=...)``, whose remesh keeps the density. 1-2 s a window at level 4 on the 2-core CPU;
    with the user cache on (`cache.enable`, the command line's default) a window graded before is read
    from it (keyed by its arrays and the grading).
    Raises ValueError where a window cannot be graded (`remesh.grade`'s ``stopped``).
    """
    if not isinstance(grading, R.Grading):
        raise ValueError(f"grading must be a remesh.Grading, got {grading!r}")
    from concurrent.futures import ThreadPoolExecutor

    xs, faces = np.asarray(batch.state.x), np.asarray(batch.faces)
    centers, radii = np.asarray(batch.state.centers), np.asarray(batch.params.radius)
    first = {}                   # repeated windows (padding) are graded once
    for w in range(xs.shape[0]):
        first.setdefault((xs[w].tobytes(), faces[w].tobytes(), centers[w].tobytes(), radii[w].tobytes()), w)

    def one(w):
        def build():
            x, f, info = R.grade(xs[w], faces[w], lambda p: grading.density(p, centers[w], radii[w]), stages=stages)
            if info["stopped"] is not None:
                raise ValueError(f"window {w}: the mesh could not be graded ({info['stopped']}); try a smaller "
                                 f"Grading.gain or a finer level")
            return x, f, centers[w]

        # the user cache (`cache.enable`) keeps graded starts as it keeps the wrapped ones: keyed by the
        # window's arrays and the grading, so a second run of the same job does not grade again
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in
                                         (xs[w], faces[w], centers[w], radii[w]))).hexdigest()
        key = {"window": digest, "dtype": str(xs.dtype), "shapes": f"{xs[w].shape} {faces[w].shape} {centers[w].shape}",
               "gain": float(grading.gain),
               "length": float(grading.length), "stages": int(stages)}
        x, f, _ = cache.start_mesh("graded_window", key, build)
        return engine.push_out_of_particles(x, centers[w], radii[w]), np.asarray(f, faces.dtype)

    # numpy and scipy release the GIL in their kernels: 1.5x on 2 cores (9 level-4 windows: 9.6 -> 6.4 s)
    with ThreadPoolExecutor(max_workers=max(1, min(cpu_core_count(), len(first)))) as pool:
        graded = dict(zip(first, pool.map(one, first.values())))
    new_x, new_f = xs.copy(), faces.copy()
    for w in range(xs.shape[0]):
        new_x[w], new_f[w] = graded[(xs[w].tobytes(), faces[w].tobytes(), centers[w].tobytes(), radii[w].tobytes())]
    state = dataclasses.replace(batch.state, x=jnp.asarray(new_x, batch.state.x.dtype))
    return dataclasses.replace(batch, state=state, faces=jnp.asarray(new_f, batch.faces.dtype))


def run_windows(batch: WindowBatch, *, route="fire", block_steps=100, max_steps=20_000,
                remesh_every=5, remesh_min_angle=DEFAULT_REMESH_MIN_ANGLE, averaging="tangential",
                averaging_relax=1.0, flips=True, ramp=None, repair_inverted=False,
                f_tol=math.inf, e_tol=1e-4, chi_tol=2e-3, patience=2, test="rate", fixed_point_tol=1e-4,
                fixed_point_cycles=2, redistribute_above=0.0, grading=None, fire_mass="uniform",
                push_out="surface", devices=None, batching=None, callback=None, checkpoint=None, resume=None, padding=None,
                timings=None):
    """Run every window to convergence (or the step budget) in one batch.

    ``timings``: a dict that receives where the wall time went, in seconds: the host loop's
    parts (`engine.LOOP_TIMINGS`) and ``final_s`` (the final numbers of every window, the vertex
    rule of eq. (14) beside the run's rule included).

    ``padding``: ``(W,)`` bool, windows that only fill the devices' batch: never run, their
    rows are those of their start (`engine.run_loop`).

    ``devices``: None (default device) or a sequence of JAX devices (e.g.
    ``jax.devices()``); the window axis is then sharded over a
    ``jax.sharding.Mesh(devices, ("window",))`` and each device advances its
    share of the windows. W must be a multiple of the number of devices.
    Results equal the single-device run to round-off. For several GPUs or
    hosts, call ``jax.distributed.initialize()`` first and pass
    ``jax.devices()`` (all processes' devices).

    ``batching``: ``"vmap"`` (one vectorised program over the windows: the
    choice on a GPU) or ``"map"`` (``lax.map``: each device advances its
    windows one after another, with a lone window's arithmetic); None
    (default): `default_batching`, ``"map"`` on the CPU. Measured at level 4,
    W = 8 on the 2-core CPU: a vmapped window-step costs 1.3x a lone one (its
    scatters and gathers carry a batch dimension) and a mapped one 1.0x; with
    the CPU split into one XLA device per core
    (``XLA_FLAGS=--xla_force_host_platform_device_count=2``, or
    ``jaxvesicle landscape --devices cores``) and ``devices=jax.devices()``,
    the mapped batch runs at 0.5x a lone window-step, the vmapped one at 1.0x.
    A block's results agree to round-off between the batchings and device
    counts; over a long run the remesh can amplify that difference (docs/numerics.md:
    "Wrapping targets chi* = 0.05 and 0.95").

    ``averaging``/``flips`` configure the host remesh (`remesh.regularize`); ``averaging_relax``
    (in (0, 1], default 1) is how far each averaging moves a vertex towards its target. Measured
    at level 4, R_p = 0.2 outside chi* = 0.7 (a window the full averaging keeps from a fixed point of
    relax-then-remesh, `benchmarks/remesh_variants.py`): with 0.5 it converges in 17,100 steps.
    ``repair_inverted`` (default False: any inverted triangle stops the
    window, frozen at the block's start): with True, a block that ends with
    inverted triangles but finite positions is kept and its window remeshed at
    once; the window diverges only if triangles are still inverted after the
    remesh (`dynamics.count_inverted`). The count of such repairs is returned
    per window. Off by default because the repaired windows went on from
    damaged states (measured, level 4, R_p = 0.3 outside: after 2 repairs the
    chi* = 0.6 window ended at E_b/8 pi kb = 2.00 where the unrepaired run
    stopped at 1.53; after 1 repair the chi* = 0.7 window fell back to chi = 0.30).
    ``redistribute_above`` (0: off; the equilibrium preset's is `REDISTRIBUTE_ABOVE`): a window
    whose vertex area spread exceeds it after a block is remeshed at once by `remesh.redistribute`
    (`engine.LoopOptions`); the count is returned per window (``redistributions``).
    ``fire_mass``: a name of `FIRE_MASSES`, FIRE's fictitious vertex masses (``"area"``:
    `integrators.Fire.local_mass`, each vertex's force scaled by its area over the mean; the
    equilibrium preset's; ``"uniform"``: one mass); other routes ignore it.
    ``push_out``: a name of `engine.PUSH_OUTS`, how a remesh puts back vertices it left inside a
    particle (`engine.LoopOptions.push_out`; ``"surface"``: onto the surface, the default;
    ``"no-deeper"``: no deeper than before the remesh).
    ``grading`` (None: off): a `remesh.Grading` the remesh keeps the windows' meshes at
    (`engine.LoopOptions.grading`; start from `grade_windows`); with ``fire_mass="uniform"`` FIRE's
    step is then capped by the `GRADED_EDGE_QUANTILE` of the edge lengths (by area: the mean edge).
    A window is remeshed every ``remesh_every`` blocks and, with
    ``remesh_min_angle > 0``, also after any block that left a triangle
    corner below that many degrees (slivers form at a moving contact line
    within a few hundred steps and can stall it; see
    `DEFAULT_REMESH_MIN_ANGLE` for what it does to the landscapes).

    Convergence of a window: its effective target has reached chi*, and the
    relative change of its biased energy per unit time stays below
    ``e_tol`` and chi changes by less than ``chi_tol`` per block, for
    ``patience`` blocks (the energy rate alone let a window that was still
    wrapping stop early: FIRE's fictitious time grows fast). The normal force density is reported
    but not required below ``f_tol`` for windows: at the contact line it
    carries the stiff Morse well and every remesh re-perturbs it (measured
    0.2-300 at level 4 while the energy had settled); pass ``f_tol`` to use it.

    ``checkpoint(arrays)`` is called after every block with a dict of numpy
    arrays holding the whole loop state; ``resume=arrays`` continues from such
    a dict (same batch and options) and gives the same result as an
    uninterrupted run.

    Returns:
      a list of W dicts, one per window: ``chi_target, chi, E_total,
      E_bending, E_area, E_volume, E_adhesion, E_bias, E_total_norm,
      E_bending_norm, steps, converged, status, repairs, area_strain``
      (status: ``"converged"``, ``"step budget"``, ``"stalled"`` (the route's step had
      collapsed: with the rate test FIRE passed it in a block whose fictitious time was below
      `integrators.Fire.stall_fraction` of an Euler block, and the window stops there, not
      converged; with the equilibrium test the budget ran out with FIRE's step collapsed) or
      ``"diverged: ..."``; `engine.WindowStatus`);
      repairs: inverted-triangle repairs, see ``repair_inverted``; redistributions: remeshes by
        `remesh.redistribute`, see ``redistribute_above``;
      area_strain: ``A / A0 - 1`` of the final mesh; remeshes: how many;
      max_normal_force_density: of the last block; pre_remesh_energies: the equilibrium
      test's last recorded energies (E_total + E_bias before each remesh); chi_vertex,
      E_adhesion_vertex: by eq. (14) on the final mesh, whatever the run's adhesion rule),
      plus ``x``, ``faces`` and ``centers`` of the final state. ``E_total`` excludes the bias; ``*_norm``
      divide by 8 pi kappa_b. With several particles ``chi`` is their mean and
      ``chi_0, chi_1, ...`` each one's; with two, ``distance`` is the distance
      between their centres.
    """
    integrator = I.route(route, particles=True, where="for umbrella windows")
    if grading is not None and batch.terms.tangential_drift:
        raise ValueError("tangential_drift moves the vertices to the target of the even-density averaging; it is "
                         "not offered with a graded mesh. Fix: grading=None (an even mesh), or tangential_drift=0")
    if fire_mass not in FIRE_MASSES:
        raise ValueError(f"fire_mass must be one of {FIRE_MASSES}, got {fire_mass!r}")
    if fire_mass == "area" and isinstance(integrator, I.Fire):
        integrator = dataclasses.replace(integrator, local_mass=True)
    if (grading is not None and isinstance(integrator, I.Fire) and integrator.edge_quantile is None
            and not integrator.local_mass):
        integrator = dataclasses.replace(integrator, edge_quantile=GRADED_EDGE_QUANTILE)
    ramp = DEFAULT_RAMP.get(integrator.name, DEFAULT_RAMP["euler"]) if ramp is None else float(ramp)
    if not ramp > 0:
        raise ValueError(f"ramp must be positive, got {ramp!r}")
    opts = engine.LoopOptions(block_steps=block_steps, max_steps=max_steps, remesh_every=remesh_every,
                              remesh_min_angle=remesh_min_angle, averaging=averaging,
                              averaging_relax=averaging_relax, flips=flips,
                              repair_inverted=repair_inverted, f_tol=f_tol, e_tol=e_tol, chi_tol=chi_tol,
                              patience=patience, ramp=ramp, rate_from_start=False, test=test,
                              fixed_point_tol=fixed_point_tol,
                              fixed_point_cycles=fixed_point_cycles,
                              redistribute_above=redistribute_above, grading=grading,
                              push_out=push_out)  # before anything compiles
    terms, params = batch.terms, batch.params
    norm = float(E.energy_norm(float(np.asarray(params.kappa_b).reshape(-1)[0])))

    def on_block(rep: engine.BlockReport):
        callback({"block": rep.block, "status": [str(s) for s in rep.status], "chi": rep.chi.mean(axis=1),
                  "chi_particles": rep.chi.copy(), "targets_eff": rep.eff.copy(),
                  "energy_rate": rep.energy_rate.copy(),
                  "max_normal_force_density": np.asarray(rep.stats.max_normal_force_density).copy(),
                  "energies": np.asarray(rep.stats.energies).copy(), "step": np.asarray(rep.state.step).copy()})

    res = engine.run_loop(integrator, batch.state, np.asarray(batch.faces), params, terms, batch.targets, opts,
                          batching=batching, devices=devices, on_block=None if callback is None else on_block,
                          checkpoint=checkpoint, resume=resume, padding=padding)
    t_final = time.perf_counter()
    # the final state on the host: the energies below then compile once, as for the start (not
    # again for arrays sharded over the devices: 0.9 s of the default job's final numbers)
    final, faces, status = jax.device_get(res.state), res.faces, res.status
    P = batch.targets.shape[1]
    out = []
    en, chi_all = _frozen_window_numbers(res.stats, final, faces, params, res.eff, terms, status)
    x_all, c_all, steps = np.asarray(final.x), np.asarray(final.centers), np.asarray(final.step)
    vterms = dataclasses.replace(terms, adhesion_rule="vertex")
    vert = [engine.energy_terms_jit(final.x[w], final.centers[w], jnp.asarray(faces[w]),
                                    dataclasses.replace(engine.window(params, w),
                                                        chi_target=jnp.asarray(res.eff[w], params.chi_target.dtype)),
                                    t=vterms) if terms.adhesion_rule != "vertex" else (en[w], chi_all[w])
            for w in range(batch.targets.shape[0])]   # eq. (14) on the same meshes, beside the run's rule
    for w in range(batch.targets.shape[0]):
        e = dict(zip(D.ENERGY_NAMES, map(float, en[w])))
        out.append({
            "chi_target": float(batch.targets[w, 0]), "chi": float(chi_all[w, 0]),
            "E_total": e["E_total"], "E_bending": e["E_bending"], "E_area": e["E_area"],
            "E_volume": e["E_volume"], "E_adhesion": e["E_adhesion"], "E_bias": e["E_bias"],
            "E_total_norm": e["E_total"] / norm, "E_bending_norm": e["E_bending"] / norm,
            "steps": int(steps[w]), "converged": status[w].converged,
            "status": str(status[w]), "repairs": int(res.repairs[w]), "remeshes": int(res.n_cycles[w]),
            "redistributions": int(res.redistributions[w]),
            "max_normal_force_density": float(res.stats.max_normal_force_density[w]),
            "pre_remesh_energies": [float(e) for e in res.e_pre[w] if np.isfinite(e)],
            "chi_vertex": float(np.mean(np.asarray(vert[w][1]))),
            "E_adhesion_vertex": float(np.asarray(vert[w][0])[3]),
            "area_strain": float(total_area(x_all[w], faces[w]) / float(np.asarray(params.A0)[w]) - 1.0),
            "x": x_all[w], "faces": faces[w], "centers": c_all[w],
        })
        if P > 1:
            chis = chi_all[w]
            out[-1]["chi"] = float(np.mean(chis))
            out[-1].update({f"chi_{i}": float(c) for i, c in enumerate(chis)})
            if P == 2:
                out[-1]["distance"] = float(np.linalg.norm(c_all[w][0] - c_all[w][1]))
    if timings is not None:
        timings.update(res.timings, final_s=time.perf_counter() - t_final)
    return out
