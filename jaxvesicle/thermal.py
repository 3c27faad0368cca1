"""Umbrella sampling at a finite temperature: sampled windows -> F(chi) with error bars (host side).

The pipeline (docs/thermal.md):

1. `sample_windows`: the windows of a `umbrella.WindowBatch` run with thermal noise
   (`integrators.Brownian` at ``params.kT``) through the one host loop `engine.run_loop`
   (remeshing between blocks, checkpoints, per-window statuses); each window records one sample
   row (`integrators.record_names`: step, chi, the energy terms, area, volume) every
   ``record_every`` steps inside the jitted block, and the host keeps the rows after the
   equilibration period.
2. `window_statistics`: per window the statistical inefficiency ``g`` of chi
   (``pymbar.timeseries.statistical_inefficiency``), the autocorrelation time
   ``tau = (g - 1) / 2`` sample intervals and the effective sample size ``N / g``.
3. `check_overlap`: the histograms of neighbouring windows must overlap; a pair that does not
   is named with the spacing or k_chi that would fix it.
4. `free_energy_profile`: each window subsampled to uncorrelated samples, combined by MBAR
   (``pymbar.FES``, histogram on a grid of chi) into ``F(chi)`` with its analytic uncertainty.

pymbar is the ``[thermal]`` extra: it is imported only where it is used.

`double_well_windows` is the validation toy: one coordinate in the double well
``h (x^2 - 1)^2`` with the same harmonic umbrella and the same noise (`integrators.brownian_noise`),
whose exact free energy is the potential itself.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import energies as E
from . import engine
from . import integrators as I
from .geometry import mean_edge_length

__all__ = ["OverlapWarning", "DEFAULT_KT", "DEFAULT_DT", "DEFAULT_REMESH_EVERY", "remesh_blocks", "PHYSICAL_KT_RATIO", "OVERLAP_MIN", "SampleResult", "thermal_terms", "sample_windows",
           "window_statistics", "check_overlap", "free_energy_profile", "FreeEnergy", "equipartition",
           "double_well_windows", "double_well_free_energy", "require_pymbar", "FREE_ENERGY_COLUMNS",
           "WINDOW_COLUMNS", "Tether", "DEFAULT_TETHER_K_KT"]

class OverlapWarning(UserWarning):
    """Two neighbouring umbrella windows whose chi histograms barely overlap (`check_overlap`)."""


DEFAULT_DT = 0.002
"""Time step of the sampling (time): Table 1's 0.01 is too large for the full 3-D forces at the
contact line (`config.LandscapeConfig.sample_dt` gives the measurement)."""

DEFAULT_REMESH_EVERY = 5
"""Blocks between the host remeshes of a sampled window (flips and tangential averaging) at
level 3 and coarser; finer meshes remesh more often (`remesh_blocks`)."""


def remesh_blocks(n_faces: int) -> int:
    """Blocks of 100 steps between the host remeshes of a sampled window with ``n_faces`` faces.

    The vertices diffuse in the surface between remeshes (over a time t by about
    sqrt(2 kT t / gamma)); the remesh is what stops that from folding the mesh, so the interval
    shrinks with the edge length squared, that is with the number of faces:
    ``ceil(DEFAULT_REMESH_EVERY * 1280 / n_faces)`` blocks, at most `DEFAULT_REMESH_EVERY` and at
    least 1: 5 at level 3 (1,280 faces) and coarser, 2 at level 4, 1 from level 5.

    Measured at level 4 (R_p = 0.3 outside, six windows chi* = 0.38 ... 0.48 of k_chi = 5,
    kT = 5e-4, 8,000 steps at dt = 0.002; docs/thermal.md): a remesh every 5 blocks let all six
    fold (an inverted triangle the repair could not mend, blocks 5-120); every 2 blocks all six
    sampled to the end (6 repairs).
    """
    n = int(n_faces)
    if n < 1:
        raise ValueError(f"n_faces must be a positive integer, got {n_faces!r}")
    return max(1, min(DEFAULT_REMESH_EVERY, math.ceil(DEFAULT_REMESH_EVERY * 1280 / n)))

PHYSICAL_KT_RATIO = 20.0
"""kappa_b / kT of a lipid membrane (kappa_b ~ 20 kT)."""

DEFAULT_KT = 0.01 / PHYSICAL_KT_RATIO
"""The physical temperature in the paper's units: kappa_b = 0.01 = 20 kT, so kT = 5e-4 (energy)."""

OVERLAP_MIN = 0.03
"""Smallest overlap of two neighbouring windows' chi histograms (``sum_b min(p_i, p_j)``, 0: none,
1: identical) below which `check_overlap` warns: below a few per cent MBAR's estimate of the
free-energy difference of the pair rests on a handful of samples in the tails."""

FREE_ENERGY_COLUMNS = ["chi", "F", "dF", "F_norm"]
"""Columns of free_energy.csv: the bin centre chi, F (energy, relative to its lowest bin), its
uncertainty dF (one standard error, MBAR's analytic estimate from uncorrelated samples) and
F_norm = F / (8 pi kappa_b)."""

WINDOW_COLUMNS = ["chi_target", "chi_mean", "chi_std", "n_samples", "g", "tau", "ess", "status",
                  "E_area_mean", "E_volume_mean", "repairs"]
"""Columns of thermal_windows.csv: per window its target, the mean and standard deviation of chi
over the samples, their number, the statistical inefficiency g, the autocorrelation time tau (in
time units: ``(g - 1) / 2`` sample intervals of ``record_every * dt``), the effective sample size
ess = n_samples / g, the status, the mean area and volume penalties (energy) and the number of
remeshes that repaired inverted triangles (`sample_windows`' ``repair_inverted``)."""


DEFAULT_TETHER_K_KT = 100.0
"""Default stiffness of the edge tether in units of kT (`Tether`): an edge that overshoots a bound
by 0.1 l_ref costs kT; its walls (``2 k_t / l_ref^2`` per edge, about 1.8e4 energy/length^2 at
level 4 with kT = 5e-4) stay far below the Euler limit ~ 2 gamma / dt of the sampling's
dt = 0.002."""


@dataclasses.dataclass(frozen=True)
class Tether:
    """The edge tether of a sampled window (`energies.tether`, `dynamics.Terms.tether`).

    ``E_t = k_t sum_edges [max(0, l - l_max)^2 + max(0, l_min - l)^2] / l_ref^2``, zero while
    every edge length lies in ``[l_min, l_max]``: a regulariser of the triangulation (the
    tangential positions of the vertices, which the membrane energy does not fix), in ``E_bias``.

    Attributes:
      k_t: stiffness (energy, > 0); None: `DEFAULT_TETHER_K_KT` kT of the run.
      l_min, l_max: the bounds in units of l_ref, ``0 <= l_min < 1 < l_max``. Defaults 0.7 and
        1.3: a ratio 1.86 < 2, so that no triangle within the bounds is flat (its smallest angle
        is at least ``acos(l_max / (2 l_min))`` = 22 degrees), with the edges of the level-4 kT = 0
        starts (0.67 ... 1.25 l_ref) inside or within 0.04 l_ref of them.
      l_ref: the reference length (length); None: each window's mean edge length at the start
        of the sampling (stored in the checkpoint as ``thermal_tether_ref (W,)``, so that a resumed
        run uses the start's).
    """

    k_t: float | None = None
    l_min: float = 0.7
    l_max: float = 1.3
    l_ref: float | None = None

    def __post_init__(self):
        if self.k_t is not None and not (math.isfinite(self.k_t) and self.k_t > 0):
            raise ValueError(f"Tether.k_t must be positive and finite (energy; None: {DEFAULT_TETHER_K_KT:g} kT), "
                             f"got {self.k_t!r}")
        if not (math.isfinite(self.l_min) and math.isfinite(self.l_max) and 0 <= self.l_min < 1 < self.l_max):
            raise ValueError(f"Tether bounds must satisfy 0 <= l_min < 1 < l_max (units of l_ref), got "
                             f"l_min = {self.l_min!r}, l_max = {self.l_max!r}")
        if self.l_ref is not None and not (math.isfinite(self.l_ref) and self.l_ref > 0):
            raise ValueError(f"Tether.l_ref must be positive and finite (length; None: the start's mean edge), "
                             f"got {self.l_ref!r}")

    @classmethod
    def of(cls, spec) -> "Tether | None":
        """None, a `Tether`, True (the defaults) or a dict of its fields -> a `Tether` or None."""
        if spec is None or spec is False:
            return None
        if spec is True:
            return cls()
        if isinstance(spec, cls):
            return spec
        if isinstance(spec, dict):
            bad = set(spec) - {f.name for f in dataclasses.fields(cls)}
            if bad:
                raise ValueError(f"tether: unknown keys {sorted(bad)} (known: k_t, l_min, l_max, l_ref)")
            return cls(**spec)
        raise ValueError(f"tether must be None, True, a dict or a thermal.Tether, got {spec!r}")


def require_pymbar():
    """The ``pymbar`` module, or an ImportError that names the extra to install."""
    import logging

    quiet = logging.getLogger("pymbar.timeseries")
    level = quiet.level
    quiet.setLevel(logging.ERROR)   # its import logs a general disclaimer on every run; later warnings stay
    try:
        import pymbar
    except ImportError as err:  # pragma: no cover - exercised where pymbar is absent
        raise ImportError("free energies need pymbar: pip install 'jaxvesicle[thermal]' (or pip install pymbar)") \
            from err
    finally:
        quiet.setLevel(level)
    return pymbar


def _check_kT(kT) -> float:
    kT = float(kT)
    if not math.isfinite(kT) or kT < 0:
        raise ValueError(f"the temperature kT must be >= 0 and finite (energy; 0: no noise), got {kT!r}")
    return kT


def thermal_terms(terms: D.Terms) -> D.Terms:
    """The model a thermal window samples: ``terms`` with full 3-D forces and the exact gradient
    (``normal_forces=False``, ``force_mode="autodiff"``), the two conditions under which the
    Brownian dynamics samples ``exp(-E/kT)`` of the discrete energy (`integrators.Brownian`)."""
    return dataclasses.replace(terms, normal_forces=False, force_mode="autodiff")


@dataclasses.dataclass
class SampleResult:
    """What `sample_windows` returns.

    Attributes:
      samples: W arrays ``(N_w, K)``, the rows recorded after the equilibration (`names`).
      names: the K column names (`integrators.record_names`).
      status: W `engine.WindowStatus` (``"step budget"``: sampled to the end).
      loop: the `engine.LoopResult` (final states and faces).
      record_every: steps between rows; dt: the time step; kT: the temperature.
      sample_wall_s: wall time of the loop (compilation included); compile_s: its first block.
    """

    samples: list
    names: tuple
    status: list
    loop: engine.LoopResult
    record_every: int
    dt: float
    kT: float
    sample_wall_s: float
    compile_s: float

    def column(self, name: str, w: int) -> np.ndarray:
        """Window ``w``'s samples of column ``name`` ``(N_w,)``."""
        return self.samples[w][:, self.names.index(name)]


def sample_windows(batch, *, kT: float = DEFAULT_KT, dt: float | None = DEFAULT_DT, seed: int = 0, equilibrate_steps: int = 2000,
                   sample_steps: int = 20000, record_every: int = 10, block_steps: int = 100,
                   remesh_every: int | None = None, averaging="default", flips: bool | str = True,
                   flip_sweeps: float = 1.0, repair_inverted: bool = True, devices=None,
                   batching=None, checkpoint: Callable | None = None, resume: dict | None = None,
                   padding=None, callback: Callable | None = None, tether=None) -> SampleResult:
    """Run W umbrella windows at temperature ``kT`` and record their samples.

    Args:
      batch: a `umbrella.WindowBatch` (its state is the start; its terms are made thermal by
        `thermal_terms`); every window runs ``equilibrate_steps + sample_steps`` steps of
        `integrators.Brownian` (Euler–Maruyama at Table 1's dt unless the batch says otherwise).
      kT: temperature (energy, >= 0; `DEFAULT_KT` = kappa_b / 20 with Table 1).
      dt: the time step (time; `DEFAULT_DT`; None: the batch's own).
      seed: window w's noise is keyed by ``fold_in(PRNGKey(seed), w)``.
      equilibrate_steps: steps whose samples are dropped (steps; a multiple of ``block_steps``).
      sample_steps: steps sampled after them (steps; a multiple of ``block_steps``).
      record_every: steps between sample rows (must divide ``block_steps``).
      block_steps, remesh_every, averaging, flips: the host loop's blocks and remesh
        (`engine.LoopOptions`); the remesh moves vertices between blocks (docs/thermal.md says
        what that does to the sampled measure). ``remesh_every`` None (default): `remesh_blocks`
        of the batch's mesh (5 blocks at level 3, 2 at level 4, 1 from level 5). ``flips``:
        True, the Delaunay flips (with the tangential averaging: the default); ``"metropolis"``,
        a Metropolis flip sweep at kT with the positions held (`engine.metropolis_flip_sweep`:
        it leaves exp(-E/kT) invariant), with no averaging unless ``averaging`` asks for one;
        False: no flips. ``averaging``: ``"tangential"``, ``"paper"`` or None; ``"default"``:
        ``"tangential"``, or None with ``flips="metropolis"``.
      flip_sweeps: with ``flips="metropolis"``, proposals per remesh in units of the mesh's
        number of edges; the sweeps' random numbers are keyed by (seed, window, block)
        (`engine.flip_rng`), so a resumed run flips as an uninterrupted one.
      repair_inverted: a block that ends with inverted triangles (finite positions) is remeshed at
        once and the window goes on if that repairs it (`engine.LoopOptions`); the count is
        ``loop.repairs``. On by default: at kT = 1e-3 (kappa_b = 10 kT) all nine level-3 windows
        of R_p = 0.3 outside stopped on one inverted triangle within 7-42 blocks without it
        (docs/thermal.md).
      devices, batching, padding: as `umbrella.run_windows`.
      checkpoint / resume: as `engine.run_loop`; the checkpoint dict also holds the samples kept
        so far (``thermal_samples (W, N, K)`` NaN-padded, ``thermal_counts (W,)``) and the first
        sampled step ``thermal_first (W,)``, so a resumed
        run returns the samples of an uninterrupted one, bit for bit.
      callback: called after every block with ``{"block", "step" (W,), "status", "chi" (W,)}``.
      tether: None (default: off), True, a dict of `Tether`'s fields or a `Tether`: the edge
        tether joins the sampled energy (the Brownian forces and, with ``flips="metropolis"``,
        the flips' energy changes), l_ref each window's mean edge length at the start.

    Raises:
      ValueError: a negative or non-finite kT, step counts that do not fit the blocks,
        ``flips="metropolis"`` with H0 != 0, or a bad tether (`Tether`; its default stiffness
        at kT = 0).
    """
    kT = _check_kT(kT)
    for name, v in (("equilibrate_steps", equilibrate_steps), ("sample_steps", sample_steps),
                    ("record_every", record_every), ("block_steps", block_steps)):
        if int(v) != v or v < (0 if name == "equilibrate_steps" else 1):
            raise ValueError(f"{name} must be a {'non-negative' if name == 'equilibrate_steps' else 'positive'} "
                             f"integer (steps), got {v!r}")
    if block_steps % record_every:
        raise ValueError(f"record_every = {record_every} must divide block_steps = {block_steps}")
    if equilibrate_steps % block_steps or sample_steps % block_steps:
        raise ValueError(f"equilibrate_steps ({equilibrate_steps}) and sample_steps ({sample_steps}) must be "
                         f"multiples of block_steps ({block_steps})")
    if remesh_every is None:
        remesh_every = remesh_blocks(np.asarray(batch.faces).shape[-2])
    metropolis = isinstance(flips, str) and flips == "metropolis"
    if isinstance(averaging, str) and averaging == "default":
        averaging = None if metropolis else "tangential"
    integ = I.Brownian(seed=int(seed), record_every=int(record_every),
                       records_per_block=int(block_steps) // int(record_every))
    tether = Tether.of(tether)
    terms = thermal_terms(batch.terms)
    W = batch.targets.shape[0]
    params = dataclasses.replace(batch.params, kT=jnp.full((W,), kT, batch.params.dt.dtype))
    l_ref = None
    if tether is not None:
        if tether.k_t is None and kT == 0:
            raise ValueError(f"the tether's default stiffness is {DEFAULT_TETHER_K_KT:g} kT, and kT = 0: give "
                             "Tether(k_t=...) in energy units")
        if tether.l_ref is not None:
            l_ref = np.full(W, float(tether.l_ref))
        elif resume is not None and "thermal_tether_ref" in resume:
            l_ref = np.asarray(resume["thermal_tether_ref"], np.float64).reshape(W)
        else:
            xs, fs = np.asarray(batch.state.x), np.asarray(batch.faces)
            l_ref = np.array([float(mean_edge_length(jnp.asarray(xs[w]), jnp.asarray(fs[w]))) for w in range(W)])
        k_t = DEFAULT_TETHER_K_KT * kT if tether.k_t is None else float(tether.k_t)
        dtype = batch.params.dt.dtype
        params = dataclasses.replace(params, k_tether=jnp.full((W,), k_t, dtype), tether_ref=jnp.asarray(l_ref, dtype),
                                     tether_min=jnp.asarray(tether.l_min * l_ref, dtype),
                                     tether_max=jnp.asarray(tether.l_max * l_ref, dtype))
        terms = dataclasses.replace(terms, tether=True)
    if dt is not None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive and finite (time), got {dt!r}")
        params = dataclasses.replace(params, dt=jnp.full((W,), dt, batch.params.dt.dtype))
    # the first sampled step of each window: from the start's step count, or (resume) as stored,
    # since the resumed batch's state is then the checkpoint's, not the start's
    if resume is not None and "thermal_first" in resume:
        first = np.asarray(resume["thermal_first"]).astype(np.int64).reshape(W)
    else:
        first = np.asarray(batch.state.step).astype(np.int64).reshape(W) + int(equilibrate_steps)
    opts = engine.LoopOptions(block_steps=int(block_steps),
                              max_steps=int(first.max()) + int(sample_steps),
                              remesh_every=int(remesh_every), averaging=averaging, flips=flips,
                              flip_sweeps=flip_sweeps, flip_seed=int(seed), repair_inverted=bool(repair_inverted), e_tol=0.0, rate_from_start=False, test="rate")   # e_tol 0: run to the end
    names = I.record_names(terms.n_particles)
    kept: list = [[] for _ in range(W)]
    if resume is not None and "thermal_samples" in resume:
        rows, counts = np.asarray(resume["thermal_samples"]), np.asarray(resume["thermal_counts"])
        kept = [[rows[w, :counts[w]]] for w in range(W)]

    def on_block(rep: engine.BlockReport):
        rec = np.asarray(rep.carry.records)
        for w in np.flatnonzero(rep.active):
            if rep.status[w].failed:
                continue
            r = rec[w]
            kept[w].append(r[r[:, 0] > first[w]])
        if callback is not None:
            callback({"block": rep.block, "step": np.asarray(rep.state.step).copy(),
                      "status": [str(s) for s in rep.status], "chi": rep.chi.mean(axis=1)})

    def stacked():
        out = [np.concatenate(k, axis=0) if k else np.zeros((0, len(names))) for k in kept]
        return out

    def on_checkpoint(arrays):
        rows = stacked()
        n = np.array([len(r) for r in rows])
        pad = np.full((W, max(int(n.max(initial=0)), 1), len(names)), np.nan)
        for w, r in enumerate(rows):
            pad[w, :len(r)] = r
        arrays = dict(arrays, thermal_samples=pad, thermal_counts=n, thermal_first=first)
        if l_ref is not None:
            arrays["thermal_tether_ref"] = l_ref
        checkpoint(arrays)

    res = engine.run_loop(integ, batch.state, np.asarray(batch.faces), params, terms, batch.targets, opts,
                          batching=batching, devices=devices, on_block=on_block,
                          checkpoint=None if checkpoint is None else on_checkpoint, resume=resume, padding=padding)
    return SampleResult(samples=stacked(), names=names, status=res.status, loop=res,
                        record_every=int(record_every), dt=float(np.asarray(params.dt).reshape(-1)[0]), kT=kT,
                        sample_wall_s=res.wall_s, compile_s=res.compile_s)


def window_statistics(series, *, interval: float = 1.0) -> dict:
    """Autocorrelation of one window's time series (``pymbar.timeseries``).

    Args:
      series: ``(N,)`` samples of an observable (chi), equally spaced.
      interval: the time between samples (``record_every * dt``).

    Returns:
      ``{"n": N, "g": statistical inefficiency (>= 1), "tau": (g - 1)/2 * interval (time),
      "ess": N / g, "mean", "std", "indices": the uncorrelated subsample's indices}``. A
      constant or too short series gets g = 1.
    """
    pymbar = require_pymbar()
    a = np.asarray(series, np.float64).reshape(-1)
    n = a.size
    if n < 4 or not np.std(a) > 0:
        g = 1.0
    else:
        g = float(pymbar.timeseries.statistical_inefficiency(a))
    idx = np.asarray(pymbar.timeseries.subsample_correlated_data(a, g=g)) if n >= 4 else np.arange(n)
    return {"n": n, "g": g, "tau": (g - 1.0) / 2.0 * interval, "ess": n / g,
            "mean": float(np.mean(a)) if n else math.nan, "std": float(np.std(a)) if n else math.nan,
            "indices": idx}


def _overlap(a, b, edges) -> float:
    pa, _ = np.histogram(a, edges)
    pb, _ = np.histogram(b, edges)
    if pa.sum() == 0 or pb.sum() == 0:
        return 0.0
    return float(np.minimum(pa / pa.sum(), pb / pb.sum()).sum())


def check_overlap(chis, targets, *, k_chi: float, kT: float, threshold: float = OVERLAP_MIN, bins: int = 60):
    """The overlap of neighbouring windows' chi histograms, and a warning per pair that lacks it.

    Args:
      chis: W arrays of chi samples; targets ``(W,)`` chi* (windows are taken in target order).
      k_chi: umbrella stiffness (energy); kT: temperature (energy).
      threshold: `OVERLAP_MIN`.

    Returns:
      ``(overlaps (W-1,), warnings)``: ``overlaps[i]`` is ``sum_b min(p_i, p_{i+1})`` on a common
      grid; each warning names the pair and the fix: the largest spacing at which windows of
      the measured widths overlap (neighbouring means at most two standard deviations apart) and
      the k_chi at most ``4 kT / spacing^2`` that widens a window to half the present spacing.
    """
    order = np.argsort(np.asarray(targets, np.float64))
    t = np.asarray(targets, np.float64)[order]
    c = [np.asarray(chis[i], np.float64) for i in order]
    allc = np.concatenate([x for x in c if x.size]) if any(x.size for x in c) else np.zeros(1)
    edges = np.linspace(allc.min(), allc.max() + 1e-12, bins + 1)
    ov, warn = [], []
    for i in range(len(c) - 1):
        o = _overlap(c[i], c[i + 1], edges)
        ov.append(o)
        empty = [f"{t[j]:g}" for j in (i, i + 1) if c[j].size < 2]
        if empty:
            warn.append(f"windows chi* = {t[i]:g} and {t[i + 1]:g} cannot be compared: chi* = {' and '.join(empty)} "
                        f"has fewer than 2 samples (did it diverge? see its status)")
        elif o < threshold:
            sd = [float(np.std(x)) if x.size > 1 else 0.0 for x in c[i:i + 2]]
            spacing = t[i + 1] - t[i]
            fix_sp = 2.0 * min(sd)
            fix_k = 4.0 * kT / spacing ** 2
            warn.append(f"windows chi* = {t[i]:g} and {t[i + 1]:g} do not overlap (histogram overlap {o:.3f} < "
                        f"{threshold:g}; their chi spreads are {sd[0]:.3g} and {sd[1]:.3g}): space the targets at "
                        f"most {fix_sp:.3g} apart, or lower k_chi from {k_chi:g} to at most {fix_k:.3g} "
                        f"(4 kT / spacing^2), or sample longer")
    return np.asarray(ov), warn


@dataclasses.dataclass
class FreeEnergy:
    """F(chi) on a grid.

    Attributes:
      chi: ``(B,)`` bin centres.
      F: ``(B,)`` free energy (energy), relative to its lowest bin.
      dF: ``(B,)`` one standard error of F - F_min (MBAR, analytic).
      F_norm: ``(B,)`` F / (8 pi kappa_b).
      counts: ``(B,)`` uncorrelated samples per bin.
      edges: ``(B + 1,)`` bin edges.
      f_k: ``(W,)`` the windows' reduced free energies (MBAR).
      n_uncorrelated: ``(W,)`` uncorrelated samples per window.
    """

    chi: np.ndarray
    F: np.ndarray
    dF: np.ndarray
    F_norm: np.ndarray
    counts: np.ndarray
    edges: np.ndarray
    f_k: np.ndarray
    n_uncorrelated: np.ndarray

    def rows(self) -> list:
        """The rows of free_energy.csv (`FREE_ENERGY_COLUMNS`)."""
        return [{"chi": float(c), "F": float(f), "dF": float(d), "F_norm": float(n)}
                for c, f, d, n in zip(self.chi, self.F, self.dF, self.F_norm)]


def free_energy_profile(chis, targets, *, k_chi: float, kT: float, kappa_b: float = 0.01, bins=None,
                        min_count: int = 5, subsample: bool = True) -> FreeEnergy:
    """MBAR free energy of chi from biased windows (``pymbar.FES``, histogram).

    The reduced energy of sample n in state k is ``u_kn = sum_p k_chi/2 (chi_np - chi*_k)^2 / kT``
    (every particle biased to the window's target; the unbiased part of the energy is common to
    all states and cancels); the target state is the unbiased one (``u_n = 0``), and F is a
    function of the particles' mean chi. Each window is first subsampled to uncorrelated samples
    (`window_statistics`), so that MBAR's analytic uncertainties hold.

    Args:
      chis: W arrays of chi samples (time series): ``(N_w,)``, or ``(N_w, P)`` with P particles;
        targets: ``(W,)`` chi*.
      k_chi: umbrella stiffness (energy); kT: temperature (energy, > 0).
      kappa_b: for F_norm = F / (8 pi kappa_b).
      bins: the number of bins between the smallest and largest sample, or the bin edges; None:
        one bin per 20 uncorrelated samples, between 5 and 40.
      min_count: bins with fewer uncorrelated samples are dropped.
      subsample: False uses every sample (correlated; the uncertainty is then too small).

    Returns:
      a `FreeEnergy`.
    """
    pymbar = require_pymbar()
    kT = _check_kT(kT)
    if kT == 0:
        raise ValueError("a free energy needs kT > 0")
    targets = np.asarray(targets, np.float64).reshape(-1)
    if len(chis) != targets.size:
        raise ValueError(f"{len(chis)} sample series for {targets.size} targets")
    if targets.size == 0:
        raise ValueError("no windows to combine (every window diverged before it was sampled?)")
    keep = []
    for c in chis:
        c = np.asarray(c, np.float64)
        c = c.reshape(-1, 1) if c.ndim <= 1 else c.reshape(c.shape[0], -1)   # (N, P)
        m = c.mean(axis=1)
        keep.append(c[window_statistics(m)["indices"]] if subsample and m.size >= 4 else c)
    N_k = np.array([k.shape[0] for k in keep])
    if (N_k == 0).any():
        raise ValueError(f"windows chi* = {targets[N_k == 0].tolist()} have no samples")
    c_n = np.concatenate(keep, axis=0)                  # (N, P)
    x_n = c_n.mean(axis=1)                              # the coordinate of F: the particles' mean chi
    u_kn = 0.5 * k_chi * np.sum((c_n[None, :, :] - targets[:, None, None]) ** 2, axis=2) / kT
    if bins is None:
        bins = int(np.clip(x_n.size // 20, 5, 40))
    edges = (np.linspace(x_n.min(), x_n.max() + 1e-12, int(bins) + 1) if np.ndim(bins) == 0
             else np.asarray(bins, np.float64))
    centres = 0.5 * (edges[1:] + edges[:-1])
    counts, _ = np.histogram(x_n, edges)
    ok = counts >= min_count
    if not ok.any():
        raise ValueError(f"no bin of chi holds {min_count} uncorrelated samples ({x_n.size} in all, "
                         f"{len(edges) - 1} bins): sample longer or use fewer bins")
    try:
        with jax.numpy_rank_promotion("allow"):   # pymbar's JAX solver relies on implicit rank promotion
            fes = pymbar.FES(u_kn, N_k)
            fes.generate_fes(np.zeros_like(x_n), x_n, fes_type="histogram", histogram_parameters={"bin_edges": edges})
            out = fes.get_fes(centres[ok], reference_point="from-lowest", uncertainty_method="analytical")
    except pymbar.utils.ParameterError as err:
        # e.g. "Should have sum_n W_nk = 1": the MBAR weights did not normalise, which a few
        # samples in windows whose histograms barely overlap give
        raise ValueError(f"MBAR could not combine the {targets.size} windows ({int(N_k.sum())} uncorrelated "
                         f"samples in all; pymbar: {str(err).splitlines()[0]}). The windows' chi histograms "
                         f"probably do not overlap (see the overlap warnings): place the windows closer, lower "
                         f"k_chi, or sample longer") from err
    F = kT * np.asarray(out["f_i"], np.float64)
    dF = kT * np.asarray(out["df_i"], np.float64)
    F = F - np.nanmin(F)
    norm = float(E.energy_norm(kappa_b))
    f_k = np.asarray(fes.mbar.f_k, np.float64)
    return FreeEnergy(chi=centres[ok], F=F, dF=dF, F_norm=F / norm, counts=counts[ok], edges=edges, f_k=f_k,
                      n_uncorrelated=N_k)


def equipartition(series, *, stiffness: float, reference: float, kT: float) -> dict:
    """Equipartition of a quadratic penalty ``k (q - q0)^2 / q0`` in a collective coordinate q.

    If q is one degree of freedom whose density of states is flat over its fluctuations, its
    fluctuation part averages ``kT/2``: ``(k / q0) Var(q) = kT / 2``. (The mean ``<q>`` is shifted
    from q0 by the entropy of the other degrees of freedom, so the average of the penalty itself
    is not kT/2; docs/thermal.md.)

    Args:
      series: ``(N,)`` samples of q (the membrane area, say). stiffness: k (kappa_a);
      reference: q0 (A0); kT: temperature.

    Returns:
      ``{"ratio": (k / q0) Var(q) / (kT / 2), "error": its one-sigma error sqrt(2 / ess) * ratio,
      "ess", "g"}``.
    """
    s = window_statistics(series)
    var = float(np.var(np.asarray(series, np.float64)))
    ratio = stiffness / reference * var / (0.5 * kT)
    return {"ratio": ratio, "error": ratio * math.sqrt(2.0 / max(s["ess"], 1.0)), "ess": s["ess"], "g": s["g"]}


# --------------------------------------------------------------------------
# the validation toy: a particle in a double well


def double_well_free_energy(x, *, barrier: float = 1.0):
    """The exact free energy of the toy: its potential ``barrier (x^2 - 1)^2`` (energy)."""
    x = np.asarray(x, np.float64)
    return barrier * (x * x - 1.0) ** 2


@partial(jax.jit, static_argnames=("n_rec", "every"))
def _double_well_run(x0, targets, keys, barrier, k, kT, dt, *, n_rec: int, every: int):
    def one(x0, target, key):
        def step(c, _):
            x, n = c
            f = -4.0 * barrier * x * (x * x - 1.0) - k * (x - target)
            x = x + dt * f + jnp.sqrt(2.0 * kT * dt) * I.brownian_noise(key, n, (), x.dtype)
            return (x, n + 1), None

        def chunk(c, _):
            c, _ = jax.lax.scan(step, c, None, length=every)
            return c, c[0]

        _, xs = jax.lax.scan(chunk, (x0, jnp.asarray(0, jnp.int64)), None, length=n_rec)
        return xs

    return jax.vmap(one)(x0, targets, keys)


def double_well_windows(targets, *, barrier: float = 1.0, k_chi: float = 20.0, kT: float = 0.5,
                        dt: float = 1e-3, n_steps: int = 200_000, record_every: int = 10, seed: int = 0):
    """Umbrella windows of the toy: overdamped Langevin ``x += dt f + sqrt(2 kT dt) xi`` (mobility 1)
    in ``barrier (x^2 - 1)^2 + k_chi/2 (x - x*)^2``, each window started at its target, the noise of
    `integrators.brownian_noise` keyed by ``fold_in(PRNGKey(seed), w)``.

    Returns ``(W, n_steps / record_every)`` samples of x.
    """
    _check_kT(kT)
    if n_steps % record_every:
        raise ValueError(f"record_every = {record_every} must divide n_steps = {n_steps}")
    targets = np.asarray(targets, np.float64)
    base = jax.random.PRNGKey(int(seed))
    keys = jax.vmap(lambda w: jax.random.fold_in(base, w))(jnp.arange(targets.size))
    t = jnp.asarray(targets)
    return np.asarray(_double_well_run(t, t, keys, barrier, k_chi, kT, dt, n_rec=int(n_steps) // int(record_every),
                                       every=int(record_every)))
