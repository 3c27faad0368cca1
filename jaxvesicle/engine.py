"""The one host loop: jitted step blocks for a batch of W windows, and the host steps between them.

Every job runs through `run_loop` — `driver.relax` (W = 1), `umbrella.run_windows` and the
scene stages (through `relax`) — with what is its own (the umbrella target ramp, a stage's
budget, its recorder); none of them repeats a step of the loop::

    repeat while a window is running:
        carry, stats = block(carry, faces, params)     # jitted lax.scan of W windows, no host calls
        per window on the host:
            divergence (NaN/inf positions, non-finite energy, inverted triangles, blow-up)
              -> DIVERGED with its cause, frozen at the block's start (the others go on)
            energy rate, change of chi, normal force density -> convergence streak
              -> CONVERGED (or STALLED: the route's step had collapsed) / STEP_BUDGET
            the umbrella ramp: the next block's effective targets
        on_block(report)                               # history rows, progress
        remesh (scheduled, on slivers, or to repair inverted triangles), push-out,
        the route's inertia restarted where the mesh moved
        checkpoint(named arrays)                       # resumable, bit-identical

Two convergence tests (`LoopOptions.test`), both with the effective umbrella target equal to chi*:

``"rate"`` (the paper preset's), on ``patience`` consecutive blocks:

* ``energy_rate = |E(t) - E(t - T_block)| / (|E(t)| T_block) < e_tol`` (E with the bias);
* ``max_i |f_i . n_i| / A_i < f_tol`` (the normal force density);
* ``max_p |chi_p(t) - chi_p(t - T_block)| < chi_tol``.

A window that passes with less fictitious time than the route allows
(``integrator.stalled``: FIRE's step collapsed at a discontinuity of the force field) is
``STALLED``, not converged. The rate test can pass while the energy still falls steadily
(measured under Euler in the umbrella windows), so it does not mean equilibrium.

``"equilibrium"`` (the equilibrium mode's): relax, then remesh, until the remesh no longer
moves the state. A window is *relaxed* after a block whose normal force density
``max_i |f_i . n_i| / A_i < f_tol``; it is then remeshed at once, and its energy just before
that remesh is recorded. It is ``CONVERGED`` when it is relaxed and the last
``fixed_point_cycles + 1`` recorded energies (consecutive relaxed remeshes) differ from one to
the next by at most ``fixed_point_tol`` relative: a fixed point of relax-then-remesh, which is
an equilibrium of the forces on a mesh that the remesher no longer changes. A window not
relaxed ``remesh_every`` blocks after its last remesh is remeshed anyway, and the record starts
again. At the step budget a window whose route's step had collapsed is ``STALLED``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import time as _time
from functools import lru_cache, partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import energies as E
from . import flips as FL
from . import remesh as R
from .checks import check_run_options

__all__ = ["Status", "WindowStatus", "LoopOptions", "check_redistribute_above", "BlockReport", "LoopResult", "run_loop", "batched_block",
           "window_placer", "window", "default_batching", "BATCHINGS", "push_out_of_particles", "PUSH_OUTS",
           "ramped_targets", "energy_terms_jit", "STATS_NAMES", "balanced_slots", "LOOP_TIMINGS", "FLIP_MODES",
           "metropolis_flip_sweep", "flip_rng", "FLIP_SUBSWEEP", "check_metropolis_params"]


class Status(enum.Enum):
    """What became of a window. The value is the text written to CSV and JSON."""

    RUNNING = "running"
    CONVERGED = "converged"
    STALLED = "stalled"
    STEP_BUDGET = "step budget"
    DIVERGED = "diverged"
    STOPPED = "stopped"


@dataclasses.dataclass(frozen=True)
class WindowStatus:
    """A `Status` and, for ``DIVERGED`` and ``STOPPED``, its cause and the block it happened in.

    ``str(status)`` is the text of the files: ``"converged"``, ``"stalled"``, ``"step budget"``,
    ``"diverged: <cause> (block <n>)"``, ``"stopped: <cause>"``; `parse` reads it back.
    """

    kind: Status
    cause: str = ""
    block: int | None = None

    def __str__(self) -> str:
        text = f"{self.kind.value}: {self.cause}" if self.cause else self.kind.value
        return text if self.block is None else f"{text} (block {self.block})"

    @classmethod
    def parse(cls, text: str) -> "WindowStatus":
        head, sep, cause = str(text).partition(": ")
        m = re.fullmatch(r"(.*) \(block (\d+)\)", cause, flags=re.S) if sep else None
        block = int(m.group(2)) if m else None
        cause = m.group(1) if m else cause
        try:
            return cls(Status(head), cause if sep else "", block)
        except ValueError:
            raise ValueError(f"not a window status: {text!r} (one of {[s.value for s in Status]}, "
                             "with ': cause' after diverged/stopped)") from None

    @property
    def running(self) -> bool:
        return self.kind is Status.RUNNING

    @property
    def converged(self) -> bool:
        return self.kind is Status.CONVERGED

    @property
    def failed(self) -> bool:
        """Diverged or stopped."""
        return self.kind in (Status.DIVERGED, Status.STOPPED)


RUNNING = WindowStatus(Status.RUNNING)
PADDING = WindowStatus(Status.STOPPED, "padding: a copy of another window that fills the devices' batch; not run")


TESTS = ("rate", "equilibrium")
"""The convergence tests of `LoopOptions.test` (module docstring)."""

FLIP_MODES = (True, False, "metropolis")
"""`LoopOptions.flips`: True, the Delaunay flips of `remesh.regularize`; False, none;
``"metropolis"``, the Metropolis flip sweep of `metropolis_flip_sweep`."""


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """The loop's settings (validated once, before anything compiles).

    Attributes:
      block_steps: steps per jitted block (static: one compilation).
      max_steps: the step budget of each window (its global step count).
      remesh_every: remesh after every this many blocks (0: never).
      remesh_min_angle: also remesh a window after a block that left a corner angle below this
        many degrees (0: only on schedule).
      averaging, flips: the host remesh (`remesh.regularize`); averaging_relax: the fraction of
        the way to its target each averaging moves a vertex (``relax`` of `remesh.regularize`,
        in (0, 1]; 1: all the way). ``flips="metropolis"``: the remesh is a Metropolis flip
        sweep at each window's ``params.kT`` (`metropolis_flip_sweep`, exp(-E/kT) invariant) in
        place of the Delaunay flips, followed by the averaging only if ``averaging`` is not None
        (and then the push-out of vertices that entered a particle; without averaging the
        positions do not move). A repair of inverted triangles still unfolds with the averaging
        and the Delaunay flips.
      flip_sweeps: with ``flips="metropolis"``, proposals per remesh in units of the number of
        edges (> 0); flip_seed: the base of the sweeps' random numbers (`flip_rng`).
      repair_inverted: a block that ends with inverted triangles but finite positions is
        remeshed at once; where folds are left, their vertices and one ring around them are
        averaged in full and flipped again, up to `UNFOLD_PASSES` times. The window goes on if
        that repairs it, and diverges otherwise (False: any inverted triangle is a divergence).
      f_tol, e_tol, chi_tol, patience: the convergence test (module docstring); ``min_steps``:
        no window stops converged before this many steps.
      blowup: an energy above ``E0 + blowup * max(|E0|, 8 pi kappa_b)`` is a divergence.
      ramp: with a bias, the effective target moves towards chi* by at most this much per block
        (`ramped_targets`); None: the bias sees chi* from the start.
      rate_from_start: the first block's energy rate is measured against the start's energy
        (`driver.relax`); False: the first block has no rate and cannot count towards the
        streak (the umbrella windows).
      test: ``"rate"`` or ``"equilibrium"`` (module docstring). With ``"equilibrium"``,
        ``remesh_every`` is the most blocks a window goes between remeshes while not relaxed
        (0: no limit), and e_tol, chi_tol and patience are not used.
      fixed_point_tol, fixed_point_cycles: the equilibrium test's relative change of the
        energy just before consecutive remeshes, and over how many remesh cycles.
      rebalance: with the ``"map"`` batching over several devices, re-deal the windows to the
        devices before every block so that each advances as many running windows
        (`balanced_slots`; the results do not change). False: each window keeps its slot.
      redistribute_above: a window whose mesh has a vertex area above this many times the median
        (`remesh.vertex_area_spread`, checked after every block) is remeshed at once, by
        `remesh.redistribute` (the vertices flow along the surface to an even density) instead of
        `remesh.regularize`; 0 (default): never. The count is `LoopResult.redistributions`; a mesh
        the redistribution stops on (a degenerate triangle: its ``info["stopped"]``) gets
        `remesh.regularize` instead and is not counted. Not with ``flips="metropolis"``. Where the membrane is stretched over a particle faster than
        the one-ring averaging evens it out (two particles wrapped from the touching sphere:
        spread 11-13), the windows otherwise never settle (docs/landscapes_equilibrium.md).
      grading: None (default: an even vertex density), or a `remesh.Grading`: the remesh keeps
        each window's mesh at that density round its particles (the averaging weighs the faces
        by it; ``redistribute_above`` then measures the spread against it, and the redistribution
        goes to it). The start must be graded already (`umbrella.grade_windows`). Not with
        ``flips="metropolis"``.
      push_out: after a remesh (`PUSH_OUTS`), ``"surface"`` (default) puts every vertex inside a
        particle on its surface; ``"no-deeper"`` moves a vertex out only where the remesh left it
        deeper inside than before (`push_out_of_particles` with ``before``). A repair's unfolding
        always uses ``"surface"``.
    """

    block_steps: int = 100
    max_steps: int = 20_000
    remesh_every: int = 5
    remesh_min_angle: float = 0.0
    averaging: str | None = "tangential"
    averaging_relax: float = 1.0
    flips: bool | str = True
    flip_sweeps: float = 1.0
    flip_seed: int = 0
    repair_inverted: bool = False
    f_tol: float = math.inf
    e_tol: float = 1e-4
    chi_tol: float = math.inf
    patience: int = 2
    min_steps: int = 0
    blowup: float = 100.0
    ramp: float | None = None
    rate_from_start: bool = True
    test: str = "rate"
    fixed_point_tol: float = 1e-4
    fixed_point_cycles: int = 2
    rebalance: bool = True
    redistribute_above: float = 0.0
    grading: R.Grading | None = None
    push_out: str = "surface"

    def __post_init__(self):
        if self.push_out not in PUSH_OUTS:
            raise ValueError(f"push_out must be one of {PUSH_OUTS}, got {self.push_out!r}")
        if self.test not in TESTS:
            raise ValueError(f"test must be one of {TESTS}, got {self.test!r}")
        if not self.fixed_point_tol >= 0:
            raise ValueError(f"fixed_point_tol must be >= 0, got {self.fixed_point_tol!r}")
        if int(self.fixed_point_cycles) != self.fixed_point_cycles or self.fixed_point_cycles < 1:
            raise ValueError(f"fixed_point_cycles must be a positive integer, got {self.fixed_point_cycles!r}")
        if self.test == "equilibrium" and not math.isfinite(self.f_tol):
            raise ValueError("the equilibrium test needs a finite f_tol (the normal force density of a relaxed "
                             "window), e.g. f_tol=1e-3")
        check_run_options(block_steps=self.block_steps, max_steps=self.max_steps, remesh_every=self.remesh_every,
                          remesh_min_angle=self.remesh_min_angle, f_tol=self.f_tol, e_tol=self.e_tol,
                          chi_tol=self.chi_tol, patience=self.patience)
        if self.ramp is not None and not self.ramp > 0:
            raise ValueError(f"ramp must be positive (or None), got {self.ramp!r}")
        if not self.blowup > 0:
            raise ValueError(f"blowup must be positive, got {self.blowup!r}")
        if not (isinstance(self.averaging_relax, (int, float, np.integer, np.floating))
                and not isinstance(self.averaging_relax, bool) and 0.0 < self.averaging_relax <= 1.0):
            raise ValueError(f"averaging_relax must lie in (0, 1], got {self.averaging_relax!r}")
        if int(self.min_steps) != self.min_steps or self.min_steps < 0:
            raise ValueError(f"min_steps must be an integer >= 0, got {self.min_steps!r}")
        if not (isinstance(self.flips, (bool, np.bool_)) or (isinstance(self.flips, str) and self.flips == "metropolis")):
            raise ValueError(f"flips must be True (Delaunay), False or 'metropolis', got {self.flips!r}")
        if isinstance(self.flip_sweeps, bool) or not (isinstance(self.flip_sweeps, (int, float, np.integer, np.floating))
                                                        and math.isfinite(self.flip_sweeps) and self.flip_sweeps > 0):
            raise ValueError(f"flip_sweeps must be a positive number (proposals per edge), got {self.flip_sweeps!r}")
        if isinstance(self.flip_seed, bool) or int(self.flip_seed) != self.flip_seed or self.flip_seed < 0:
            raise ValueError(f"flip_seed must be an integer >= 0, got {self.flip_seed!r}")
        r = check_redistribute_above(self.redistribute_above)
        if r and isinstance(self.flips, str):
            raise ValueError("redistribute_above needs the Delaunay remesh: it is not offered with "
                             "flips='metropolis' (set redistribute_above=0)")
        if self.grading is not None and not isinstance(self.grading, R.Grading):
            raise ValueError(f"grading must be None or a remesh.Grading, got {self.grading!r}")
        if self.grading is not None and isinstance(self.flips, str):
            raise ValueError("grading needs the Delaunay remesh: it is not offered with flips='metropolis' "
                             "(set grading=None)")


def check_redistribute_above(r) -> float:
    """``redistribute_above`` (`LoopOptions`, `config.LandscapeConfig`) as a float: 0 (never) or a
    vertex area spread above 1; else ValueError."""
    if isinstance(r, bool) or not (isinstance(r, (int, float, np.integer, np.floating)) and math.isfinite(r)
                                   and (r == 0 or r > 1)):
        raise ValueError(f"redistribute_above must be 0 (never) or a vertex area spread > 1, got {r!r}. "
                         f"Fix: e.g. redistribute_above=4")
    return float(r)


# --------------------------------------------------------------------------
# the jitted block of a batch


BATCHINGS = ("map", "vmap", "single")


def default_batching() -> str:
    """``"map"`` on the CPU, ``"vmap"`` on accelerators (see `batched_block`)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


@lru_cache(maxsize=None)
def batched_block(integrator, n_steps: int, terms: D.Terms, batching: str = "vmap", devices=None,
                  skip_inactive: bool = False):
    """One jitted block ``(carry, faces, params) -> (carry, stats)`` for a batch with a leading window axis.

    ``batching="vmap"``: one vectorised program over the window axis (with ``devices``, the
    caller shards its inputs and XLA partitions it). ``"map"``: ``lax.map``, the windows one
    after another; with more than one device (``devices``: a tuple, the cache key), each device
    maps over its own share (``jax.shard_map``), so the devices run side by side. Each window's
    arithmetic is that of a lone window. ``"single"``: one window (W = 1), run as the unbatched
    `integrators.run_block` (what `driver.relax` uses). Cached: one jitted block per arguments.

    ``skip_inactive`` (``"map"`` only): the block takes a fourth argument ``active (W,)`` bool,
    and a window that is not active is not advanced (``lax.cond``: it costs nothing; its carry
    comes back unchanged with zero stats). `run_loop` uses it, so windows that have converged
    stop costing time while the others run on.
    """
    from .integrators import run_block

    if batching not in BATCHINGS:
        raise ValueError(f"batching must be one of {BATCHINGS}, got {batching!r}")

    def fn(c, f, p):
        return run_block(c, f, p, integrator=integrator, n_steps=n_steps, terms=terms)

    if batching == "single":
        if devices is not None and len(devices) > 1:
            raise ValueError("batching 'single' runs one window on one device")
        first = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
        again = lambda tree: jax.tree_util.tree_map(lambda a: a[None], tree)  # noqa: E731
        return jax.jit(lambda c, f, p: again(fn(first(c), first(f), first(p))))
    if batching == "vmap":
        return jax.jit(jax.vmap(fn))
    if skip_inactive:
        def one(c, f, p, a):   # a window that has stopped costs nothing (its results are dropped)
            def skip(c, f, p):
                stats = jax.eval_shape(fn, c, f, p)[1]
                return c, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), stats)
            return jax.lax.cond(a, fn, skip, c, f, p)

        body = lambda c, f, p, a: jax.lax.map(lambda x: one(*x), (c, f, p, a))  # noqa: E731
    else:
        body = lambda c, f, p: jax.lax.map(lambda a: fn(*a), (c, f, p))  # noqa: E731
    devices = list(devices) if devices is not None else []
    if len(devices) <= 1:
        return jax.jit(body)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(devices), ("window",))
    # check_vma=False: the scan carries of the step blocks start as unvarying constants
    return jax.jit(jax.shard_map(body, mesh=mesh, in_specs=PartitionSpec("window"),
                                 out_specs=PartitionSpec("window"), check_vma=False))


def window_placer(devices, W: int):
    """A function placing a pytree with a leading window axis of length W on ``devices``
    (sharded over ``jax.sharding.Mesh(devices, ("window",))``; None: left where it is)."""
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


def balanced_slots(active, n_devices: int) -> np.ndarray:
    """``(W,)`` int: the window in each batch slot, so that every device's contiguous share of the
    slots holds as many of the ``active`` windows (``(W,)`` bool) as the others, give or take one.

    With the ``"map"`` batching a device advances its active windows one after another and
    skips the others, so a block lasts as long as the device with the most active windows;
    `run_loop` re-deals the windows to the slots before every block (each window's arithmetic is
    that of a lone window whatever its slot, so the results do not change). Counted on the
    default job's steps per window: 135 window-blocks on the busier of two devices against 142
    with the static round robin. The active windows
    are dealt round robin over the devices in window order and the inactive ones fill the rest:
    the deal depends on ``active`` alone (a resumed run deals as the uninterrupted one).
    """
    active = np.asarray(active, bool)
    W = active.size
    n = max(int(n_devices), 1)
    if W % n:
        raise ValueError(f"{W} windows do not split over {n} devices")
    per = W // n
    shares = [[] for _ in range(n)]
    for k, w in enumerate(np.flatnonzero(active)):
        shares[k % n].append(int(w))
    rest = iter(np.flatnonzero(~active).tolist())
    for sh in shares:
        while len(sh) < per:
            sh.append(next(rest))
    return np.array([w for sh in shares for w in sh], int)


def window(tree, i: int):
    """Window ``i`` of a pytree with a leading window axis."""
    return jax.tree_util.tree_map(lambda a: a[i], tree)


energy_terms_jit = jax.jit(D.energy_terms, static_argnames=("t",))
"""One compiled `dynamics.energy_terms` shared by every run (not one jit per call)."""


# --------------------------------------------------------------------------
# host helpers shared by the jobs


def ramped_targets(target, chi, ramp):
    """Effective umbrella targets: ``clip(chi*, chi - ramp, chi + ramp)`` (host numpy).

    Far from its target the harmonic bias makes the Morse well too stiff for the time step,
    so the target the dynamics sees moves towards chi* by at most ``ramp`` per block.
    """
    chi = np.asarray(chi, np.float64)
    return np.clip(np.asarray(target, np.float64), chi - ramp, chi + ramp)


def push_out_of_particles(x, centers, radii, before=None):
    """Move membrane vertices that lie inside a particle radially outwards.

    Host side (numpy). ``x (V, 3)``, ``centers (P, 3)``, ``radii (P,)``; returns a copy.
    Vertex averaging at the kinked contact line can move vertices inside a particle, where
    the Morse repulsion is huge (measured: NaN at step ~2100 at level 4 without it); this
    puts them back.

    ``before`` (None: every vertex inside goes onto the surface): the ``(V, 3)`` positions the
    remesh started from, same vertex order. A vertex is then moved out only as far as its depth
    before the remesh: to the distance ``min(R_p, |before_i - c|)`` from the centre, where it is
    closer than that (`PUSH_OUTS` ``"no-deeper"``). A relaxed membrane pressed into the Morse
    wall (vertices up to 0.43 rho inside in a two-particle window at level 4) then keeps its
    depth, and the remesh alone is undone where it drove a vertex deeper.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    b = None if before is None else np.asarray(before, np.float64)
    if b is not None and b.shape != x.shape:
        raise ValueError(f"before must have the shape of x {x.shape}, got {b.shape}")
    for c, r in zip(np.asarray(centers, np.float64), np.asarray(radii, np.float64)):
        v = x - c
        n = np.linalg.norm(v, axis=1)
        floor = np.full(n.shape, r) if b is None else np.minimum(r, np.linalg.norm(b - c, axis=1))
        inside = n < floor
        x[inside] = c + v[inside] * (floor[inside] / n[inside])[:, None]
    return x


PUSH_OUTS = ("surface", "no-deeper")
"""`LoopOptions.push_out`: after a remesh, ``"surface"`` puts every vertex inside a particle on
its surface; ``"no-deeper"`` lets no vertex end deeper inside a particle than before the remesh
(`push_out_of_particles` with ``before``)."""


STATS_NAMES = tuple(f.name for f in dataclasses.fields(D.BlockStats))
"""The `dynamics.BlockStats` fields; a checkpoint stores them as ``stats_<name>``."""


def _select(mask, new, old):
    """Per window: ``old`` where ``mask`` (``(W,)`` bool), else ``new`` (pytrees alike)."""
    m = jnp.asarray(mask)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(m.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), new, old)


@dataclasses.dataclass
class BlockReport:
    """What `run_loop` hands to ``on_block`` after each block (before its remesh).

    Attributes:
      block: blocks run so far (1 for the first). state: the batched `dynamics.State` after the
        block (a window that failed in it is back at the block's start). stats: the batched
        `dynamics.BlockStats` as numpy arrays. status: W `WindowStatus`. chi ``(W, P)``,
        energy_rate ``(W,)``, block_time ``(W,)``. eff_used / eff ``(W, P)``: the effective
        targets of this block and of the next. repaired ``(W,)``: windows remeshed after this
        block to repair inverted triangles. active ``(W,)``: the windows this block advanced.
        faces ``(W, F, 3)``: the connectivity the block ran on. n_flipped ``(W,)``: edge flips
        of all remeshes so far. wall_s: seconds since the loop started. request ``(W,)``: the
        windows the equilibrium test remeshes after this block; e_pre ``(W, cycles + 1)``:
        their recorded pre-remesh energies (NaN: not yet). carry: the integrator's carry after
        the block (a route that records samples, `integrators.Brownian`, holds them there).
    """

    block: int
    state: D.State
    stats: D.BlockStats
    status: list
    chi: np.ndarray
    energy_rate: np.ndarray
    block_time: np.ndarray
    eff_used: np.ndarray
    eff: np.ndarray
    repaired: np.ndarray
    active: np.ndarray
    faces: np.ndarray
    n_flipped: np.ndarray
    wall_s: float
    request: np.ndarray
    e_pre: np.ndarray
    carry: object = None


@dataclasses.dataclass
class LoopResult:
    """What `run_loop` returns (host numpy, leading window axis W).

    Attributes:
      carry: the integrator's final carry (a failed window at its last good state); state: its
        `dynamics.State`.
      stats: the last `dynamics.BlockStats` of each window (numpy; None if no block ran).
      faces ``(W, F, 3)``; status: W `WindowStatus`; eff ``(W, P)``; chi ``(W, P)``;
      rates ``(W,)``; repairs, n_flipped ``(W,)``; fail_step ``(W,)``: the last good step of a
      diverged window (-1 otherwise); n_cycles ``(W,)``: remeshes; e_pre ``(W, cycles + 1)``:
      the last pre-remesh energies of the equilibrium test; last_nfd ``(W,)``: the normal
      force density of the last block; n_blocks; compile_s: wall time of the first block
      (compilation included); wall_s: of the whole loop.
      timings: where the wall time went, in seconds, by the keys of `LOOP_TIMINGS` (the start
        energies, the first block, the other jitted blocks up to their statistics on the host,
        the convergence tests, the ``on_block`` calls, the host remeshing, the ``checkpoint``
        calls).
      flip_counts: ``(W, 3)`` the Metropolis flips (``flips="metropolis"``) proposed, kept and
        accepted in each window, all remeshes together (zeros otherwise); flip_s: the wall time of
        those sweeps (seconds, part of the remeshing's).
      redistributions: ``(W,)`` remeshes by `remesh.redistribute` (``redistribute_above``).
    """

    carry: object
    state: D.State
    stats: D.BlockStats | None
    faces: np.ndarray
    status: list
    eff: np.ndarray
    chi: np.ndarray
    rates: np.ndarray
    repairs: np.ndarray
    n_flipped: np.ndarray
    fail_step: np.ndarray
    n_cycles: np.ndarray
    e_pre: np.ndarray
    n_blocks: int
    compile_s: float
    wall_s: float
    timings: dict = dataclasses.field(default_factory=dict)
    flip_counts: np.ndarray | None = None
    flip_s: float = 0.0
    redistributions: np.ndarray | None = None


LOOP_TIMINGS = ("start_s", "compile_s", "blocks_s", "judge_s", "callback_s", "remesh_s", "checkpoint_s")
"""The keys of `LoopResult.timings` (seconds of wall time; their sum is about ``wall_s``)."""


_LOOP_KEYS = ("streak", "e_prev", "t_prev", "chi", "rates", "eff", "repairs", "e0", "scale", "n_flipped",
              "fail_step", "since_remesh", "e_pre", "n_cycles")


def _start(state, faces, params, terms, W):
    """Each window's start energy (bias included) and chi: ``(W,)``, ``(W, P)``."""
    e0, chi0 = np.zeros(W), np.zeros((W, terms.n_particles))
    for w in range(W):
        e, c = energy_terms_jit(state.x[w], state.centers[w], jnp.asarray(faces[w]), window(params, w), t=terms)
        e0[w], chi0[w] = float(e[6] + e[4]), np.asarray(c, np.float64)
    return e0, chi0


def _checkpoint_arrays(integrator, carry, stats, faces, status, n_blocks, loop) -> dict:
    out = integrator.to_arrays(carry)
    if stats is not None:
        out.update({f"stats_{k}": np.asarray(getattr(stats, k)) for k in STATS_NAMES})
    out.update(faces=np.asarray(faces), status=np.asarray([str(s) for s in status], dtype=object).astype(str),
               n_blocks=np.asarray(n_blocks), integrator=np.asarray(integrator.name))
    out.update({k: np.asarray(loop[k]).copy() for k in _LOOP_KEYS})
    return out


def _restore(integrator, carry, resume, W):
    if "integrator" in resume and str(resume["integrator"]) != integrator.name:
        raise ValueError(f"resume: the checkpoint was run with route {str(resume['integrator'])!r}, this call "
                         f"asks {integrator.name!r}; resume with the route it was run with")
    carry = integrator.from_arrays(resume, carry)
    stats = None
    if "stats_energies" in resume:
        stats = D.BlockStats(**{k: np.asarray(resume[f"stats_{k}"]) for k in STATS_NAMES})
    loop = {k: np.asarray(resume[k]).copy() for k in _LOOP_KEYS}
    status = [WindowStatus.parse(s) for s in np.asarray(resume["status"]).astype(str).reshape(-1)]
    if len(status) != W:
        raise ValueError(f"resume: the checkpoint has {len(status)} windows, this run {W}")
    return carry, stats, np.asarray(resume["faces"]).copy(), status, int(resume["n_blocks"]), loop


def _judge(w, st, new_state, loop, status, opts, integrator, targets, dts, n_blocks):
    """The host's verdict on window ``w`` after a block: updates ``loop`` and ``status`` in place.

    Returns ``(keep_old, repair, request)``: whether the window falls back to the block's
    start, whether it is to be remeshed now to repair inverted triangles, and whether the
    equilibrium test asks for its remesh now.
    """
    bad, inv = int(st.first_bad_step[w]), int(st.n_inverted[w])
    en = np.asarray(st.energies[w])
    finite = bad < 0 and bool(np.all(np.isfinite(en)))
    etot = float(en[6] + en[4])
    repair, cause = False, None
    if finite and inv > 0 and opts.repair_inverted:
        repair = True  # kept; remeshed below, diverges there if the remesh cannot repair it
    elif not finite or inv > 0:
        cause = (f"NaN/inf at step {bad}" if bad >= 0 else f"{inv} triangles inverted" if inv > 0
                 else "non-finite energy")
    elif etot > loop["e0"][w] + opts.blowup * loop["scale"][w]:
        cause = f"energy blew up ({etot:.4g}, started at {loop['e0'][w]:.4g})"
    if cause is not None:
        status[w] = WindowStatus(Status.DIVERGED, cause, n_blocks)
        loop["fail_step"][w] = bad - 1 if bad >= 0 else int(np.asarray(new_state.step)[w])
        return True, False, False
    tnow = float(np.asarray(new_state.time)[w])
    block_time = tnow - loop["t_prev"][w]
    e_prev = loop["e_prev"][w]
    rate = abs(etot - e_prev) / max(abs(etot), 1e-300) / max(block_time, 1e-300)
    chi_new = np.asarray(st.chi[w], np.float64)
    dchi = float(np.max(np.abs(chi_new - loop["chi"][w]), initial=0.0))
    loop["e_prev"][w], loop["t_prev"][w], loop["chi"][w], loop["rates"][w] = etot, tnow, chi_new, rate
    at_target = bool(np.all(loop["eff"][w] == targets[w]))
    step = int(np.asarray(new_state.step)[w])
    nfd = float(st.max_normal_force_density[w])
    request = False
    if opts.test == "rate":
        ok = at_target and rate < opts.e_tol and dchi < opts.chi_tol and not repair and nfd < opts.f_tol
        loop["streak"][w] = loop["streak"][w] + 1 if ok else 0
        if loop["streak"][w] >= opts.patience and step >= opts.min_steps:
            stalled = integrator.stalled(block_time, opts.block_steps, dts[w])
            status[w] = WindowStatus(Status.STALLED if stalled else Status.CONVERGED)
        elif step >= opts.max_steps:
            status[w] = WindowStatus(Status.STEP_BUDGET)
    else:
        request = _equilibrium_verdict(w, etot, nfd, at_target and not repair, step, block_time, loop, status,
                                       opts, integrator, dts)
    if opts.ramp is not None:
        loop["eff"][w] = ramped_targets(targets[w], chi_new, opts.ramp)
    return False, repair, request


def _equilibrium_verdict(w, etot, nfd, eligible, step, block_time, loop, status, opts, integrator, dts) -> bool:
    """The equilibrium test of window ``w`` (module docstring); returns whether to remesh it now."""
    loop["since_remesh"][w] += 1
    request = False
    if eligible and nfd < opts.f_tol:          # relaxed: record the energy before this remesh
        ep = loop["e_pre"][w]
        ep[:-1], ep[-1] = ep[1:].copy(), etot
        steps_ok = np.abs(np.diff(ep)) <= opts.fixed_point_tol * np.abs(ep[1:])
        if bool(np.all(np.isfinite(ep))) and bool(np.all(steps_ok)) and step >= opts.min_steps:
            status[w] = WindowStatus(Status.CONVERGED)
            return False
        request = True
    elif opts.remesh_every and loop["since_remesh"][w] >= opts.remesh_every:
        loop["e_pre"][w][:] = np.nan           # an unrelaxed cycle: the fixed-point record starts again
        request = True
    if step >= opts.max_steps:
        stalled = integrator.stalled(block_time, opts.block_steps, dts[w])
        status[w] = WindowStatus(Status.STALLED if stalled else Status.STEP_BUDGET)
        request = False
    return request


UNFOLD_PASSES = 3
"""A repair remesh that leaves inverted triangles tries this many local unfolds (`_remesh`)
before the window is called diverged."""


# --------------------------------------------------------------------------
# the Metropolis flip sweep (host half; the jitted half is flips.flip_energy_changes)

FLIP_SUBSWEEP = 0.1
"""Proposals per sub-sweep of `metropolis_flip_sweep`, as a fraction of the number of edges."""

_FLIP_SALT = 0xF11B

_flip_test = jax.jit(FL.flip_energy_changes, static_argnames=("t",))


def flip_rng(seed: int, window: int, block: int) -> np.random.Generator:
    """The random numbers of the flip sweep of window ``window`` after block ``block``: a
    generator keyed on ``(seed, window, block)`` alone, so that a resumed run flips as an
    uninterrupted one (nothing is stored)."""
    return np.random.default_rng([int(seed), int(window), int(block), _FLIP_SALT])


def check_metropolis_params(params, terms: D.Terms) -> None:
    """Refuse what `metropolis_flip_sweep` cannot weigh exactly: a spontaneous curvature H0 != 0
    with the bending term (its energy change needs the sign of ``K_i . n_i``, which
    `flips.flip_energy_changes` does not carry)."""
    h0 = np.asarray(params.H0, np.float64)
    if terms.bending and np.any(h0 != 0):
        raise ValueError(f"Metropolis flips need H0 = 0 (got H0 = {np.unique(h0).tolist()}): the energy change of a "
                         "flip with a spontaneous curvature is not implemented. Fix: use flips=True (Delaunay)")


def metropolis_flip_sweep(x, centers, faces, params: D.Params, terms: D.Terms, *, rng: np.random.Generator,
                          sweeps: float = 1.0):
    """Metropolis edge flips of one window's mesh with its positions held, at ``params.kT``.

    ``ceil(sweeps * E)`` edges are proposed (E edges), uniformly with replacement, in sub-sweeps
    of ``ceil(FLIP_SUBSWEEP * E)`` proposals. In each sub-sweep the host walks the proposals in
    order and keeps an edge when its quad ``{a, b, c, d}`` shares no vertex with the quad of an
    edge selected before it and its flip is admissible (`remesh.disjoint_flip_candidates`);
    `flips.flip_energy_changes` weighs the kept flips one after another with
    ``E = dynamics.gradient_energy`` (the energy the Brownian dynamics samples; the Metropolis
    test ``u < exp(-dE/kT)``); the accepted ones are made (`remesh.flip_edges`).

    Why exp(-E/kT) is invariant. (1) The selection is the same before and after any subset of
    the kept flips: a flip of a-b changes only the quads of the edges of its faces (a, b, c) and
    (b, a, d), which all meet {a, b, c, d} before and after it; the flipped edge c-d has the same
    quad; an edge proposed before a kept one and not selected was blocked by an earlier selected
    quad, which the flip does not touch, through a vertex outside {a, b, c, d} that its new quad
    still holds. Vertex-disjoint quads also leave each other's admissibility (degrees, existing
    edges) and energy terms alone. (2) So, given the proposals, the states reachable by the
    sub-sweep form a class on which the candidate list is fixed, and the sub-sweep is a
    composition of single-flip Metropolis kernels, each a symmetric proposal (the reverse of a
    kept flip is kept in the flipped mesh, with the same soundness test: `flips.FlipTest`) in
    detailed balance with exp(-E/kT) on that class. A composition in a fixed order is not itself
    reversible (as a sequential Monte Carlo sweep), but it leaves the measure invariant, and so
    does the average over the proposals. (3) The proposals are edge ids into the lexsorted edges
    of the current mesh; the kernel depends only on their law, uniform i.i.d. edges, which is the
    same under any labelling (the bijection of the edges before and after a flip maps one uniform
    law to the other).

    Args:
      x: ``(V, 3)``; centers: ``(P, 3)``; faces: ``(F, 3)`` int; params: the window's
        `dynamics.Params` (``kT`` the temperature; H0 = 0, `check_metropolis_params`); terms: its
        `dynamics.Terms` (the sampled model: `thermal.thermal_terms`).
      rng: a numpy generator (`flip_rng`); sweeps: proposals per edge (> 0).

    Returns:
      ``(faces (F, 3) int32, counts (3,) int)``: the new triangulation and the numbers of flips
      proposed, kept (the candidates weighed) and accepted.
    """
    check_metropolis_params(params, terms)
    xs = jnp.asarray(x)
    cs = jnp.asarray(centers, xs.dtype)
    f = np.asarray(faces, np.int64)
    nv = int(np.asarray(x).shape[0])
    n_pad = max(nv // 4, 1)           # at most V/4 vertex-disjoint quads
    counts = np.zeros(3, np.int64)
    n_edges = 3 * f.shape[0] // 2
    total = int(math.ceil(float(sweeps) * n_edges))
    per = max(int(math.ceil(FLIP_SUBSWEEP * n_edges)), 1)
    topo = None                       # the topology of f, rebuilt only after f changes
    while counts[0] < total:
        m = min(per, total - int(counts[0]))
        if topo is None:
            topo = R.edge_topology(f, nv)
        props = rng.integers(0, topo.n_edges, size=m)
        kept, _ = R.disjoint_flip_candidates(topo, props)
        u = rng.random(kept.size)
        counts[0] += m
        counts[1] += kept.size
        if kept.size == 0:
            continue
        quads = np.zeros((n_pad, 6), np.int32)
        quads[:kept.size] = np.concatenate([topo.edges[kept], topo.opposite[kept], topo.faces[kept]], axis=1)
        uu = np.zeros(n_pad)
        uu[:kept.size] = u
        valid = np.arange(n_pad) < kept.size
        # host arrays of the final dtypes straight into the jitted test (no eager conversion ops)
        res = _flip_test(xs, cs, f.astype(np.int32), quads, uu.astype(xs.dtype), valid, params, t=terms)
        acc = np.asarray(res.accepted)[:kept.size]
        if acc.any():
            f, _ = R.flip_edges(f, kept[acc], topology=topo, strict=True)
            f = f.astype(np.int64)
            topo = None
            counts[2] += int(acc.sum())
    return f.astype(np.int32), counts


def _remesh(carry, faces, status, repair, request, n_inverted, integrator, params, opts, n_blocks, loop,
            old_carry, terms):
    """Remesh the windows that need it (schedule or the equilibrium test's request, slivers,
    repair); returns ``(carry, faces, failed)``."""
    W = len(status)
    scheduled = opts.test == "rate" and bool(opts.remesh_every) and n_blocks % opts.remesh_every == 0
    if not (scheduled or request.any() or opts.remesh_min_angle > 0 or repair.any() or opts.redistribute_above):
        return carry, faces, np.zeros(W, bool)  # positions reach the host only for a remesh
    cur = integrator.state_of(carry)
    xs, centers, radii = np.asarray(cur.x), np.asarray(cur.centers), np.asarray(params.radius)
    dens = [None if opts.grading is None else partial(opts.grading.density, centers=centers[w], radii=radii[w])
            for w in range(W)]
    stretched = np.array([bool(opts.redistribute_above) and status[w].running
                          and R.vertex_area_spread(xs[w], faces[w], density=dens[w]) > opts.redistribute_above
                          for w in range(W)])
    need = np.array([(status[w].running or repair[w]) and (
        scheduled or request[w] or repair[w] or stretched[w] or (opts.remesh_min_angle > 0 and np.degrees(
            np.min(R.corner_angles(xs[w], faces[w]))) < opts.remesh_min_angle)) for w in range(W)])
    failed = np.zeros(W, bool)
    if not need.any():
        return carry, faces, failed
    new_x, new_f = xs.copy(), faces.copy()
    metropolis = isinstance(opts.flips, str) and opts.flips == "metropolis"
    before = (lambda w: xs[w]) if opts.push_out == "no-deeper" else (lambda w: None)  # noqa: E731
    if metropolis:   # the energy the next block samples (its umbrella targets)
        p_next = (dataclasses.replace(params, chi_target=jnp.asarray(loop["eff"], params.chi_target.dtype))
                  if terms.bias else params)
    for w in np.flatnonzero(need):
        if metropolis:
            t0 = _time.perf_counter()
            new_f[w], cnt = metropolis_flip_sweep(xs[w], centers[w], faces[w], window(p_next, w), terms,
                                                  rng=flip_rng(opts.flip_seed, w, n_blocks), sweeps=opts.flip_sweeps)
            loop["flip_s"] += _time.perf_counter() - t0
            loop["flip_counts"][w] += cnt
            loop["n_flipped"][w] += int(cnt[2])
            if opts.averaging not in (None, "none"):
                new_x[w] = R.vertex_averaging(new_x[w], new_f[w], mode=opts.averaging, relax=opts.averaging_relax)
                new_x[w] = push_out_of_particles(new_x[w], centers[w], radii[w], before=before(w))
        elif stretched[w] and (red := R.redistribute(xs[w], faces[w], density=dens[w]))[2]["stopped"] is None:
            # an uneven vertex density: the vertices flowed to an even one (a mesh the redistribution
            # cannot take, with a degenerate triangle, gets the regular remesh below and is not counted)
            new_x[w], new_f[w], info = red
            loop["n_flipped"][w] += info["n_flipped"]
            loop["redistributions"][w] += 1
            new_x[w] = push_out_of_particles(new_x[w], centers[w], radii[w], before=before(w))
        else:
            new_x[w], new_f[w], info = R.regularize(xs[w], faces[w], flips=opts.flips, averaging=opts.averaging,
                                                    relax=opts.averaging_relax, density=dens[w])
            loop["n_flipped"][w] += info["n_flipped"]
            # averaging at the kinked contact line can push vertices into a particle
            new_x[w] = push_out_of_particles(new_x[w], centers[w], radii[w], before=before(w))
        loop["since_remesh"][w], loop["n_cycles"][w] = 0, loop["n_cycles"][w] + 1
        if repair[w]:
            left = D.count_inverted(new_x[w], new_f[w])
            for _ in range(UNFOLD_PASSES if left else 0):
                # a fold the remesh left: the fold's corners and one ring around them move to
                # their neighbours' centroid in full (the normal part too, which is what flattens a
                # fold; `remesh.vertex_averaging` "paper"), then the flips again
                region = R.fold_region(new_f[w], D.inverted_faces(new_x[w], new_f[w]), rings=1)
                new_x[w] = R.vertex_averaging(new_x[w], new_f[w], mode="paper", only=region)
                if opts.flips:
                    new_x[w], new_f[w], _ = R.regularize(new_x[w], new_f[w], averaging=None, quality=False)
                new_x[w] = push_out_of_particles(new_x[w], centers[w], radii[w])
                left = D.count_inverted(new_x[w], new_f[w])
                if not left:
                    break
            if left:
                status[w] = WindowStatus(Status.DIVERGED, f"{n_inverted[w]} triangles inverted, {left} left "
                                                          "after a remesh", n_blocks)
                loop["fail_step"][w] = int(np.asarray(integrator.state_of(old_carry).step)[w])
                failed[w], need[w] = True, False
                new_x[w], new_f[w] = np.asarray(integrator.state_of(old_carry).x)[w], faces[w]
            else:
                loop["repairs"][w] += 1
    carry = integrator.with_state(carry, dataclasses.replace(cur, x=jnp.asarray(new_x, cur.x.dtype)))
    carry = integrator.restart(carry, jnp.asarray(need))  # a remesh moves vertices: restart the inertia
    return carry, new_f, failed


def run_loop(integrator, state: D.State, faces, params: D.Params, terms: D.Terms, targets, opts: LoopOptions, *,
             batching: str | None = None, devices=None, on_block: Callable[[BlockReport], None] | None = None,
             checkpoint: Callable[[dict], None] | None = None, resume: dict | None = None,
             padding=None) -> LoopResult:
    """Run W windows to convergence, divergence or the step budget (module docstring).

    Args:
      integrator: a route of `integrators` (``integrators.route(name)``), or an integrator object
        such as `integrators.Brownian` (whose ``init_batch`` gives each window its own key).
      state: `dynamics.State` with a leading window axis (x ``(W, V, 3)``, centers ``(W, P, 3)``,
        step and time ``(W,)``); faces: ``(W, F, 3)`` int (host); params: `dynamics.Params` with
        leaf shapes ``(W, ...)``; terms: the shared static `dynamics.Terms`.
      targets: ``(W, P)`` chi* of each window (ignored without a bias; may be empty).
      opts: the `LoopOptions`.
      batching: ``"map"``, ``"vmap"`` or ``"single"`` (W = 1) of `batched_block`; None:
        `default_batching`. devices: shard the window axis over these JAX devices.
      on_block: called with a `BlockReport` after every block.
      checkpoint: called after every block (after its remesh) with a dict of named numpy arrays
        holding the whole loop state (the integrator's ``to_arrays``, ``faces``,
        ``stats_<field>``, ``status``, ``n_blocks``, ``integrator`` and the per-window loop
        numbers ``streak, e_prev, t_prev, chi, rates, eff, repairs, e0, scale, n_flipped,
        fail_step``); ``resume=`` such a dict continues the run and gives the same result as an
        uninterrupted one (bit-identical on the same machine).
      padding: ``(W,)`` bool, the windows that only fill the devices' batch (a copy of another
        window): they start ``stopped`` and are never advanced (with the ``"map"`` batching
        they cost nothing). None: no padding.

    Returns:
      a `LoopResult`.
    """
    integrator.check_terms(terms)   # before anything compiles
    metropolis = isinstance(opts.flips, str) and opts.flips == "metropolis"
    if metropolis:
        check_metropolis_params(params, terms)
    faces = np.asarray(faces)
    W = faces.shape[0]
    targets = np.asarray(targets, np.float64).reshape(W, -1) if terms.bias else np.zeros((W, terms.n_particles))
    batching = default_batching() if batching is None else batching
    skip = batching == "map"
    block = batched_block(integrator, int(opts.block_steps), terms, batching=batching,
                          devices=None if devices is None else tuple(devices), skip_inactive=skip)
    place = window_placer(devices, W)
    n_dev = 1 if devices is None else len(list(devices))
    rebalance = skip and n_dev > 1 and opts.rebalance
    t_start = _time.perf_counter()
    tm = dict.fromkeys(LOOP_TIMINGS, 0.0)
    init_batch = getattr(integrator, "init_batch", None)  # windows with their own keys (Brownian)
    carry = init_batch(state, params) if init_batch is not None else jax.vmap(integrator.init)(state, params)
    dts = np.asarray(params.dt, np.float64).reshape(W)  # each window's nominal step (stall test)
    if resume is not None:
        carry, stats, faces, status, n_blocks, loop = _restore(integrator, carry, resume, W)
        loop["flip_counts"] = (np.asarray(resume["flip_counts"], np.int64).reshape(W, 3).copy()
                               if "flip_counts" in resume else np.zeros((W, 3), np.int64))
        loop["redistributions"] = (np.asarray(resume["redistributions"], np.int64).reshape(W).copy()
                                   if "redistributions" in resume else np.zeros(W, np.int64))
    else:
        e0, chi0 = _start(state, faces, params, terms, W)
        kb = np.asarray(params.kappa_b, np.float64).reshape(W)
        loop = {"streak": np.zeros(W, int), "e_prev": e0.copy() if opts.rate_from_start else np.full(W, np.nan),
                "t_prev": np.asarray(state.time, np.float64).reshape(W).copy(), "chi": chi0,
                "rates": np.full(W, np.inf), "repairs": np.zeros(W, int), "e0": e0,
                "scale": np.maximum(np.abs(e0), np.asarray(E.energy_norm(kb), np.float64)),
                "n_flipped": np.zeros(W, int), "fail_step": np.full(W, -1), "since_remesh": np.zeros(W, int),
                "e_pre": np.full((W, opts.fixed_point_cycles + 1), np.nan), "n_cycles": np.zeros(W, int),
                "eff": (ramped_targets(targets, chi0, opts.ramp) if terms.bias and opts.ramp is not None
                        else targets.copy())}
        loop["flip_counts"] = np.zeros((W, 3), np.int64)
        loop["redistributions"] = np.zeros(W, np.int64)
        pad = np.zeros(W, bool) if padding is None else np.asarray(padding, bool).reshape(W)
        stats, n_blocks = None, 0
        status = [PADDING if pad[w] else RUNNING for w in range(W)]
    loop["flip_s"] = 0.0
    carry = place(carry)
    compile_s = 0.0
    tm["start_s"] = _time.perf_counter() - t_start
    while any(s.running for s in status):
        t0 = _time.perf_counter()
        eff_used = loop["eff"].copy()
        p_eff = (dataclasses.replace(params, chi_target=jnp.asarray(eff_used, params.chi_target.dtype))
                 if terms.bias else params)
        active = np.array([s.running for s in status])
        perm = balanced_slots(active, n_dev) if rebalance else None
        if perm is None or (perm == np.arange(W)).all():
            args = (carry, place(jnp.asarray(faces)), place(p_eff)) + ((place(jnp.asarray(active)),) if skip else ())
            new_carry, st = block(*args)
            st = jax.tree_util.tree_map(np.asarray, st)
        else:   # each device gets its share of the windows still running (balanced_slots)
            take = lambda tree, idx: jax.tree_util.tree_map(lambda a: a[idx], tree)  # noqa: E731
            new_carry, st = block(place(take(carry, perm)), place(jnp.asarray(faces[perm])), place(take(p_eff, perm)),
                                  place(jnp.asarray(active[perm])))
            back = np.argsort(perm)
            new_carry = place(take(new_carry, back))
            st = jax.tree_util.tree_map(lambda a: np.asarray(a)[back], st)
        t1 = _time.perf_counter()
        if n_blocks == 0:
            compile_s = t1 - t0
            tm["compile_s"] += t1 - t0
        else:
            tm["blocks_s"] += t1 - t0
        n_blocks += 1
        new_state = integrator.state_of(new_carry)
        block_time = np.asarray(new_state.time, np.float64).reshape(W) - loop["t_prev"]
        keep_old, repair, request = ~active, np.zeros(W, bool), np.zeros(W, bool)
        for w in np.flatnonzero(active):
            keep_old[w], repair[w], request[w] = _judge(w, st, new_state, loop, status, opts, integrator, targets,
                                                        dts, n_blocks)
        t2 = _time.perf_counter()
        old_carry, old_stats = carry, stats
        if keep_old.any():
            new_carry = _select(keep_old, new_carry, carry)
            st = jax.tree_util.tree_map(np.asarray, _select(keep_old, st, stats)) if stats is not None else st
        carry, stats = new_carry, st
        t3 = _time.perf_counter()
        tm["judge_s"] += t3 - t2
        if on_block is not None:
            on_block(BlockReport(block=n_blocks, state=integrator.state_of(carry), stats=stats, status=list(status),
                                 chi=loop["chi"].copy(), energy_rate=loop["rates"].copy(),
                                 block_time=block_time, eff_used=eff_used,
                                 eff=loop["eff"].copy(), repaired=repair.copy(), active=active, faces=faces,
                                 n_flipped=loop["n_flipped"].copy(), wall_s=_time.perf_counter() - t_start,
                                 request=request.copy(), e_pre=loop["e_pre"].copy(), carry=carry))
        t4 = _time.perf_counter()
        tm["callback_s"] += t4 - t3
        carry, faces, failed = _remesh(carry, faces, status, repair, request, st.n_inverted, integrator, params,
                                       opts, n_blocks, loop, old_carry, terms)
        if failed.any():  # the remesh could not repair them: back to the block's start
            carry = _select(failed, carry, old_carry)
            stats = jax.tree_util.tree_map(np.asarray, _select(failed, stats, old_stats)) \
                if old_stats is not None else stats
        t5 = _time.perf_counter()
        tm["remesh_s"] += t5 - t4
        if checkpoint is not None:
            arrays = _checkpoint_arrays(integrator, carry, stats, faces, status, n_blocks, loop)
            if metropolis:
                arrays["flip_counts"] = loop["flip_counts"].copy()
            if opts.redistribute_above:
                arrays["redistributions"] = loop["redistributions"].copy()
            checkpoint(arrays)
        tm["checkpoint_s"] += _time.perf_counter() - t5
    return LoopResult(carry=carry, state=integrator.state_of(carry), stats=stats, faces=faces, status=status, eff=loop["eff"], chi=loop["chi"],
                      rates=loop["rates"], repairs=loop["repairs"], n_flipped=loop["n_flipped"],
                      fail_step=loop["fail_step"], n_cycles=loop["n_cycles"], e_pre=loop["e_pre"],
                      n_blocks=n_blocks, compile_s=compile_s,
                      wall_s=_time.perf_counter() - t_start, timings=tm,
                      flip_counts=loop["flip_counts"].copy(), flip_s=loop["flip_s"],
                      redistributions=loop["redistributions"].copy())
