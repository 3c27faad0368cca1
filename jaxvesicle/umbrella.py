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
import math
import os
import re
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import energies as E
from . import remesh as R
from .checks import check_particles, check_run_options
from .driver import fire_stalled, push_out_of_particles, ramped_targets
from .geometry import total_area
from .mesh import icosphere

__all__ = ["WindowBatch", "STARTS", "single_particle_windows", "two_particle_windows", "run_windows", "DEFAULT_RAMP"]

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
`mesh.wrapped_vesicle`)."""

def single_particle_windows(targets, *, radius=0.3, side="outside", level=4, u=2.0, rho=0.01,
                            k_chi=D.DEFAULT_K_CHI, force_mode="analytic", dtype=jnp.float64,
                            start="wrapped", fillet=None, **param_kw) -> WindowBatch:
    """One particle and a vesicle of area 4 pi, one window per target.

    Args:
      targets: chi* values, each in (0, 1).
      radius: particle radius R_p (C_r = +R_p outside, -R_p inside).
      side: ``"outside"`` or ``"inside"``. Body frame: the particle is fixed.
      level: icosphere level; other keywords go to `dynamics.make_params`
        (Table 1 defaults, kappa_v = 0).
      start: ``"wrapped"`` (default) or ``"touching"``. ``"touching"``: the unit
        sphere with the particle touching it
        (centre at (0, 0, 1 + R_p) outside, (0, 0, 1 - R_p) inside); the bias
        has to drive the contact line all the way to chi*, and at levels 4
        and 5 the mesh pins it first (README). ``"wrapped"``:
        window w starts from `mesh.wrapped_vesicle` at chi = targets[w] (the
        membrane on the particle over a cap, joined to the vesicle by a rim of
        radius ``fillet``, default R_p (`mesh.wrapped_profile`); the particle
        centre on the z axis), so the bias
        only has to hold it there while the shape relaxes. Raises ValueError
        where the mesh is too coarse for a window's neck (the particle ends
        up on the wrong side, or straddles the membrane).
    """
    from .mesh import wrapped_vesicle

    targets = _check_window_args(targets, side, radius)
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    p1 = D.make_params(radius=[radius], u=u, rho=rho, k_chi=k_chi, dtype=dtype, **param_kw)
    if start == "touching":
        mesh = icosphere(level)
        c = np.array([0.0, 0.0, 1.0 + radius if side == "outside" else 1.0 - radius])[None]
        check = [(mesh, c)]
    else:
        one = {float(t): wrapped_vesicle(level, radius, side, float(t), fillet=fillet, rho=rho,
                                         area=float(np.asarray(p1.A0))) for t in set(targets.tolist())}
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
                    force_mode=force_mode)
    return _window_batch(mesh, c, p1, terms, targets, dtype)


def two_particle_windows(targets, *, radius=0.3, side="outside", level=4, separation_deg=90.0, u=2.0,
                         rho=0.01, k_chi=D.DEFAULT_K_CHI, k_ev=D.DEFAULT_K_EV, mobility=0.01,
                         force_mode="analytic", dtype=jnp.float64, **param_kw) -> WindowBatch:
    """Two particles touching a unit spherical vesicle, both biased to the same chi* (Figs. 4-5).

    Args:
      targets: chi* values, each in (0, 1); both particles of a window share it.
      radius: both particles' radius R_p. side: ``"outside"`` or ``"inside"``.
      separation_deg: angle between the two contact points, seen from the
        vesicle centre, in the xz plane symmetric about +z (default 90:
        "initially distant").
      mobility: particle mobility 1/gamma_p (Table 1: 1/100). Space frame
        (the particles move, paper §2.5) with excluded volume ``k_ev``.
      Other keywords go to `dynamics.make_params`.

    The centres are placed by `scenes.site_center` so that each particle's
    nearest vertex sits at the Morse minimum.
    """
    from .scenes import ParticleSpec, site_center

    targets = _check_window_args(targets, side, radius)
    if not 0.0 < separation_deg <= 180.0:
        raise ValueError(f"separation_deg must lie in (0, 180], got {separation_deg!r}")
    mesh = icosphere(level)
    h = np.radians(separation_deg) / 2.0
    centers = np.stack([site_center(mesh.vertices, mesh.faces,
                                    ParticleSpec(radius=radius, site=side, direction=(sx * np.sin(h), 0.0,
                                                                                      np.cos(h))))
                        for sx in (1.0, -1.0)])
    if np.linalg.norm(centers[0] - centers[1]) < 2 * radius:
        raise ValueError(f"separation_deg = {separation_deg} puts the two particles of radius {radius} into "
                         f"each other: use a larger angle")
    check_particles(mesh.vertices, mesh.faces, centers, [radius, radius], rho,
                    where=f" (two-particle windows, {side})")  # before anything compiles
    p1 = D.make_params(radius=[radius, radius], u=u, rho=rho, k_chi=k_chi, k_ev=k_ev, mobility=mobility,
                       dtype=dtype, **param_kw)
    terms = D.Terms(bending=True, area=True, n_particles=2, bias=True, excluded_volume=k_ev > 0,
                    frame="space", force_mode=force_mode)
    return _window_batch(mesh, centers, p1, terms, targets, dtype)


BATCHINGS = ("map", "vmap")


def default_batching() -> str:
    """``"map"`` on the CPU, ``"vmap"`` on accelerators (see `run_windows`)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


@lru_cache(maxsize=None)
def _batched_block(route: str, n_steps: int, terms: D.Terms, batching: str = "vmap", devices=None):
    """One jitted block for a batch of windows (leading window axis).

    ``batching="vmap"``: one vectorised program over the window axis (with
    ``devices``, the caller shards its inputs and XLA partitions it).
    ``"map"``: ``lax.map``, the windows one after another; with more than one
    device (``devices``: a tuple, the cache key), each device maps over its own
    share (``jax.shard_map``), so the devices run side by side. Each window's
    arithmetic is that of a lone window. Cached: one jitted block per arguments.
    """
    if batching not in BATCHINGS:
        raise ValueError(f"batching must be one of {BATCHINGS}, got {batching!r}")
    if route == "fire":
        fn = lambda fs, f, p: D.run_block_fire(fs, f, p, n_steps=n_steps, terms=terms)  # noqa: E731
    else:
        fn = lambda s, f, p: D.run_block(s, f, p, n_steps=n_steps, terms=terms)  # noqa: E731
    if batching == "vmap":
        return jax.jit(jax.vmap(fn))
    body = lambda c, f, p: jax.lax.map(lambda a: fn(*a), (c, f, p))  # noqa: E731
    devices = list(devices) if devices is not None else []
    if len(devices) <= 1:
        return jax.jit(body)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(devices), ("window",))
    # check_vma=False: the scan carries of the step blocks start as unvarying constants
    return jax.jit(jax.shard_map(body, mesh=mesh, in_specs=PartitionSpec("window"),
                                 out_specs=PartitionSpec("window"), check_vma=False))


def _min_angle_deg(x, faces):
    """Smallest corner angle of a mesh in degrees (the remesher's corner angles)."""
    return float(np.degrees(np.min(R._corner_angles(np.asarray(x, np.float64), np.asarray(faces)))))

def cpu_core_count() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def xla_flags_with_host_devices(flags: str, n: int) -> str:
    """``flags`` (an ``XLA_FLAGS`` string) with ``--xla_force_host_platform_device_count=n``,
    replacing any count already there. It takes effect only in a process whose JAX
    CPU backend has not started yet."""
    rest = re.sub(r"\s*--xla_force_host_platform_device_count=\S*", "", flags or "")
    return (rest + f" --xla_force_host_platform_device_count={int(n)}").strip()


def cpu_core_devices():
    """One XLA CPU device per core (``jaxvesicle landscape --devices cores``).

    Sets ``XLA_FLAGS`` (unless it already asks for host devices) and returns
    ``jax.devices("cpu")``. Raises SystemExit if JAX's CPU backend had already
    started with one device, naming the ``XLA_FLAGS`` to set instead.
    """
    cores = cpu_core_count()
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = xla_flags_with_host_devices(flags, cores)
    devs = jax.devices("cpu")
    if len(devs) < 2 and cores > 1:
        raise SystemExit(f"--devices cores: JAX started with {len(devs)} CPU device before the flag could be "
                         f"set; run with XLA_FLAGS={xla_flags_with_host_devices('', cores)} instead")
    return devs


def _window_placer(devices, W):
    """A function placing a pytree with a leading window axis on the devices."""
    if devices is None:
        return lambda tree: tree
    devices = list(devices)
    if not devices:
        raise ValueError("devices must be a non-empty sequence of JAX devices")
    if W % len(devices):
        raise ValueError(f"{W} windows cannot be split evenly over {len(devices)} devices: use a "
                         f"multiple of {len(devices)} windows")
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.array(devices), ("window",)), PartitionSpec("window"))
    return lambda tree: jax.device_put(tree, sharding)


def _stats_template(W, terms, dtype):
    """A `BlockStats` of the right structure (for rebuilding a checkpoint)."""
    z = jnp.zeros((W,), dtype)
    return D.BlockStats(energies=jnp.zeros((W, 7), dtype), chi=jnp.zeros((W, terms.n_particles), dtype),
                        max_force=z, max_force_density=z, max_normal_force_density=z,
                        first_bad_step=jnp.zeros((W,), jnp.int64), n_inverted=jnp.zeros((W,), jnp.int64),
                        area=z, volume=z)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


_energy_terms_jit = jax.jit(D.energy_terms, static_argnames=("t",))
"""One compiled energy evaluation shared by every run (not one jit per call)."""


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
    idx = [w for w, s in enumerate(status) if s.startswith("diverged")]
    if idx:
        fn = _energy_terms_jit
        for w in idx:
            s_w = _take(final, w)
            p_w = dataclasses.replace(_take(params, w),
                                      chi_target=jnp.asarray(eff[w], params.chi_target.dtype).reshape(-1))
            e_w, c_w = fn(s_w.x, s_w.centers, jnp.asarray(faces[w]), p_w, t=terms)
            en[w], chi[w] = np.asarray(e_w), np.asarray(c_w)
    return en, chi


def run_windows(batch: WindowBatch, *, route="fire", block_steps=100, max_steps=20_000,
                remesh_every=5, remesh_min_angle=DEFAULT_REMESH_MIN_ANGLE, averaging="tangential",
                flips=True, ramp=None, repair_inverted=False,
                f_tol=math.inf, e_tol=1e-4, chi_tol=2e-3, patience=2,
                devices=None, batching=None, callback=None, checkpoint=None, resume=None):
    """Run every window to convergence (or the step budget) in one batch.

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
    counts; over a long run the remesh can amplify that difference (README:
    "The windows are sensitive to round-off").

    ``averaging``/``flips`` configure the host remesh (`remesh.regularize`).
    ``repair_inverted`` (default False: any inverted triangle stops the
    window, frozen at the block's start): with True, a block that ends with
    inverted triangles but finite positions is kept and its window remeshed at
    once; the window diverges only if triangles are still inverted after the
    remesh (`dynamics.count_inverted`). The count of such repairs is returned
    per window. Off by default because the repaired windows went on from
    damaged states (measured, level 4, R_p = 0.3 outside: after 2 repairs the
    chi* = 0.6 window ended at E_b/8 pi kb = 2.00 where the unrepaired run
    stopped at 1.53; after 1 repair the chi* = 0.7 window fell back to chi = 0.30).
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
      (status: ``"converged"``, ``"step budget"``, ``"stalled"`` (FIRE passed the
      convergence test in a block whose fictitious time was below
      `driver.FIRE_STALL_FRACTION` of an Euler block: its step had collapsed; the
      window stops there, not converged) or ``"diverged: ..."``;
      repairs: inverted-triangle repairs, see ``repair_inverted``;
      area_strain: ``A / A0 - 1`` of the final mesh), plus ``x``, ``faces`` and
      ``centers`` of the final state. ``E_total`` excludes the bias; ``*_norm``
      divide by 8 pi kappa_b. With several particles ``chi`` is their mean and
      ``chi_0, chi_1, ...`` each one's; with two, ``distance`` is the distance
      between their centres.
    """
    if route not in D.PARTICLE_ROUTES:
        raise ValueError(f"route must be one of {D.PARTICLE_ROUTES} for umbrella windows, got {route!r}"
                         + (" (the smoothed flow loses the contact: dynamics.PARTICLE_ROUTES)"
                            if route == "precond" else ""))
    ramp = DEFAULT_RAMP[route] if ramp is None else float(ramp)
    if not ramp > 0:
        raise ValueError(f"ramp must be positive, got {ramp!r}")
    check_run_options(block_steps=block_steps, max_steps=max_steps, remesh_every=remesh_every,
                      remesh_min_angle=remesh_min_angle, f_tol=f_tol, e_tol=e_tol, chi_tol=chi_tol,
                      patience=patience)  # before anything compiles
    W = batch.targets.shape[0]
    state, faces, params, terms = batch.state, np.asarray(batch.faces), batch.params, batch.terms
    kb = float(np.asarray(params.kappa_b)[0])
    norm = float(E.energy_norm(kb))
    if route == "fire":
        carry = jax.vmap(D.init_fire)(state, params)
    elif route == "euler":
        carry = state
    else:
        raise ValueError(f"route must be one of {D.ROUTES}, got {route!r}")
    batching = default_batching() if batching is None else batching
    block = _batched_block(route, int(block_steps), terms, batching=batching,
                           devices=None if devices is None else tuple(devices))
    place = _window_placer(devices, W)
    carry = place(carry)
    radii = np.asarray(params.radius)
    dts = np.asarray(params.dt, np.float64)   # (W,): each window's nominal step, for the FIRE stall test
    status = ["running"] * W
    streak = np.zeros(W, int)
    e_prev = np.full(W, np.nan)
    t_prev = np.zeros(W)
    P = batch.targets.shape[1]
    chi = np.zeros((W, P))
    rates = np.full(W, np.inf)
    repairs = np.zeros(W, int)
    if resume is None:
        # the ramp starts from each window's own chi: near 0 for a touching start, near chi* for a
        # wrapped one (ramping a wrapped window from 0 would pull it off the particle at first)
        chi = np.stack([np.asarray(_energy_terms_jit(state.x[w], state.centers[w], jnp.asarray(faces[w]),
                                                     _take(params, w), t=terms)[1], np.float64)
                        for w in range(W)])
    eff = ramped_targets(batch.targets, chi, ramp)  # (W, P)
    stats = None
    n_blocks = 0
    if resume is not None:
        leaves, tdef = jax.tree_util.tree_flatten(carry)
        carry = place(jax.tree_util.tree_unflatten(
            tdef, [jnp.asarray(resume[f"carry_{i}"], a.dtype) for i, a in enumerate(leaves)]))
        sleaves, sdef = jax.tree_util.tree_flatten(_stats_template(W, terms, state.x.dtype))
        stats = jax.tree_util.tree_unflatten(sdef, [jnp.asarray(resume[f"stats_{i}"], a.dtype)
                                                    for i, a in enumerate(sleaves)])
        faces = np.asarray(resume["faces"]).copy()
        status = [str(x) for x in resume["status"]]
        streak, e_prev, t_prev = resume["streak"].copy(), resume["e_prev"].copy(), resume["t_prev"].copy()
        chi, rates, eff = resume["chi"].copy(), resume["rates"].copy(), resume["eff"].copy()
        n_blocks = int(resume["n_blocks"])
        repairs = np.asarray(resume.get("repairs", repairs)).copy()
    while any(s == "running" for s in status):
        p_eff = dataclasses.replace(params, chi_target=jnp.asarray(eff, params.chi_target.dtype))
        new_carry, st = block(carry, place(jnp.asarray(faces)), place(p_eff))
        new_state = new_carry.state if route == "fire" else new_carry
        n_blocks += 1
        bad = np.asarray(st.first_bad_step)
        inv = np.asarray(st.n_inverted)
        en = np.asarray(st.energies)
        tnow = np.asarray(new_state.time)
        chi_new = np.asarray(st.chi)  # (W, P)
        keep_old = np.zeros(W, bool)
        repair = np.zeros(W, bool)
        old_carry, old_stats = carry, stats
        old_faces = faces.copy() if repair_inverted else None  # only a repair can need them
        for w in range(W):
            if status[w] != "running":
                keep_old[w] = True
                continue
            finite = bad[w] < 0 and np.all(np.isfinite(en[w]))
            if finite and inv[w] > 0 and repair_inverted:
                repair[w] = True  # kept; remeshed below, diverges there if flips cannot repair it
            elif not finite or inv[w] > 0:
                why = (f"NaN/inf at step {bad[w]}" if bad[w] >= 0 else
                       f"{inv[w]} triangles inverted" if inv[w] > 0 else "non-finite energy")
                status[w] = f"diverged: {why} (block {n_blocks})"
                keep_old[w] = True
                continue
            etot = en[w, 6] + en[w, 4]
            block_time = tnow[w] - t_prev[w]
            rate = abs(etot - e_prev[w]) / max(abs(etot), 1e-300) / max(block_time, 1e-300)
            dchi = float(np.max(np.abs(chi_new[w] - chi[w])))
            e_prev[w], t_prev[w], chi[w] = etot, tnow[w], chi_new[w]
            rates[w] = rate
            at_target = bool(np.all(eff[w] == batch.targets[w]))
            ok = (at_target and rate < e_tol and dchi < chi_tol and not repair[w]
                  and float(np.asarray(st.max_normal_force_density)[w]) < f_tol)
            streak[w] = streak[w] + 1 if ok else 0
            if streak[w] >= patience:
                # FIRE's step can collapse at a discontinuity of the force field, and the energy
                # then stops changing without the window being at equilibrium (driver.fire_stalled)
                status[w] = ("stalled" if route == "fire" and fire_stalled(block_time, block_steps, dts[w])
                             else "converged")
            elif int(np.asarray(new_state.step)[w]) >= max_steps:
                status[w] = "step budget"
            eff[w] = ramped_targets(batch.targets[w], chi[w], ramp)
        if keep_old.any():
            m = jnp.asarray(keep_old)
            new_carry = jax.tree_util.tree_map(
                lambda a, b: jnp.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), new_carry, carry)
            st = jax.tree_util.tree_map(
                lambda a, b: jnp.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), st, stats) \
                if stats is not None else st
        carry, stats = new_carry, st
        if callback is not None:
            callback({"block": n_blocks, "status": list(status), "chi": chi.mean(axis=1),
                      "chi_particles": chi.copy(),
                      "targets_eff": eff.copy(), "energy_rate": rates.copy(),
                      "max_normal_force_density": np.asarray(st.max_normal_force_density).copy(),
                      "energies": np.asarray(st.energies).copy(),
                      "step": np.asarray(new_state.step).copy()})
        scheduled = bool(remesh_every) and n_blocks % remesh_every == 0
        cur = carry.state if route == "fire" else carry
        need = np.zeros(W, bool)
        if scheduled or remesh_min_angle > 0 or repair.any():  # positions reach the host only for a remesh
            xs = np.asarray(cur.x)
            need = np.array([(status[w] == "running" or repair[w]) and (
                scheduled or repair[w] or (remesh_min_angle > 0 and
                                           _min_angle_deg(xs[w], faces[w]) < remesh_min_angle))
                for w in range(W)])
        if need.any():
            new_x, new_f = xs.copy(), faces.copy()
            for w in range(W):
                if need[w]:
                    new_x[w], new_f[w], _ = R.regularize(xs[w], faces[w], flips=flips,
                                                         averaging=averaging)
                    # averaging at the kinked contact line pushes vertices into the
                    # particle (measured: NaN at step ~2100 at level 4): put any
                    # vertex that ended inside back on the particle surface
                    new_x[w] = push_out_of_particles(new_x[w], np.asarray(cur.centers)[w], radii[w])
                    if repair[w]:
                        left = D.count_inverted(new_x[w], new_f[w])
                        if left:
                            status[w] = (f"diverged: {inv[w]} triangles inverted, {left} left after a "
                                         f"remesh (block {n_blocks})")
                            need[w] = False
                            new_x[w], new_f[w] = np.asarray(old_carry.state.x if route == "fire"
                                                            else old_carry.x)[w], old_faces[w]
                        else:
                            repairs[w] += 1
            faces = new_f
            cur = dataclasses.replace(cur, x=jnp.asarray(new_x, cur.x.dtype))
            if route == "fire":  # a remesh moves vertices: restart FIRE's inertia (remeshed windows)
                mk = jnp.asarray(need)
                carry = dataclasses.replace(
                    carry, state=cur, v=jnp.where(mk[:, None, None], 0.0, carry.v),
                    alpha=jnp.where(mk, D.FIRE_DEFAULTS["alpha0"], carry.alpha))
            else:
                carry = cur
            failed = repair & np.array([s.startswith("diverged") for s in status])
            if failed.any():  # the remesh could not repair them: back to the block's start
                m = jnp.asarray(failed)
                sel = lambda a, b: jnp.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
                carry = jax.tree_util.tree_map(sel, carry, old_carry)
                stats = jax.tree_util.tree_map(sel, stats, old_stats) if old_stats is not None else stats
        if checkpoint is not None:
            arrays = {f"carry_{i}": np.asarray(a) for i, a in enumerate(jax.tree_util.tree_leaves(carry))}
            arrays.update({f"stats_{i}": np.asarray(a) for i, a in enumerate(jax.tree_util.tree_leaves(stats))})
            arrays.update(faces=faces, status=np.asarray(status, dtype=object).astype(str),
                          streak=streak, e_prev=e_prev, t_prev=t_prev, chi=chi, rates=rates, eff=eff,
                          n_blocks=np.asarray(n_blocks), repairs=repairs)
            checkpoint(arrays)
    final = carry.state if route == "fire" else carry
    out = []
    en, chi_all = _frozen_window_numbers(stats, final, faces, params, eff, terms, status)
    for w in range(W):
        e = dict(zip(D.ENERGY_NAMES, map(float, en[w])))
        out.append({
            "chi_target": float(batch.targets[w, 0]), "chi": float(chi_all[w, 0]),
            "E_total": e["E_total"], "E_bending": e["E_bending"], "E_area": e["E_area"],
            "E_volume": e["E_volume"], "E_adhesion": e["E_adhesion"], "E_bias": e["E_bias"],
            "E_total_norm": e["E_total"] / norm, "E_bending_norm": e["E_bending"] / norm,
            "steps": int(np.asarray(final.step)[w]), "converged": status[w] == "converged",
            "status": status[w], "repairs": int(repairs[w]),
            "area_strain": float(total_area(np.asarray(final.x)[w], faces[w])
                                 / float(np.asarray(params.A0)[w]) - 1.0),
            "x": np.asarray(final.x)[w], "faces": faces[w],
            "centers": np.asarray(final.centers)[w],
        })
        if P > 1:
            chis = chi_all[w]
            out[-1]["chi"] = float(np.mean(chis))
            out[-1].update({f"chi_{i}": float(c) for i, c in enumerate(chis)})
            if P == 2:
                c = np.asarray(final.centers)[w]
                out[-1]["distance"] = float(np.linalg.norm(c[0] - c[1]))
    return out
