"""Typed options of the jobs: frozen dataclasses, validated once when they are made.

`LandscapeConfig` is what `landscape.run_landscape` (``jaxvesicle landscape``)
runs, `RelaxConfig` what ``jaxvesicle relax`` runs. Each checks its values in
``__post_init__`` (`validate`), before anything is built or compiled, and
raises ValueError naming the option, the value and the fix. A config is
stored in run.h5 as ``dataclasses.asdict(config)`` (``meta["options"]``) and
rebuilt from it on resume with ``LandscapeConfig(**meta["options"])``.

Units: lengths in units of the vesicle radius R_v = 1, energies in the units
of the moduli (kappa_b = 0.01 in Table 1), time in the units of dt.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from .checks import check_dt, check_run_options, icosphere_mean_edge
from .dynamics import DEFAULT_K_CHI
from .forces import FORCE_MODES
from .integrators import PARTICLE_ROUTES, ROUTES

__all__ = ["LandscapeConfig", "RelaxConfig", "parse_targets", "SAMPLE_FLIPS", "DTYPES", "RELAX_STARTS", "RELAX_DEFAULT_DT",
           "RELAX_PRESETS", "MAX_WINDOWS", "RELAX_BLOCK_STEPS"]

DTYPES = ("float64", "float32")
"""The float dtypes a job runs in (by name)."""

RELAX_STARTS = ("sphere", "prolate", "oblate")
"""Named start shapes of ``jaxvesicle relax`` (or a mesh file)."""

RELAX_PRESETS = {"stiff": {"kappa_a": 100.0, "kappa_v": 100.0}, "paper": {"kappa_a": 1.0, "kappa_v": 2.0}}
"""The penalty moduli of ``jaxvesicle relax --preset`` (energy). ``"stiff"`` (the default) holds the
target: measured at v = 0.65 from an oblate start, v = 0.65074 at level 4 (+0.11%, precond, 1,300
steps) and 0.65073 at level 3 (+0.11%, 800 steps). ``"paper"`` is Table 1's (kappa_a = 1, kappa_v =
2): soft penalties, not constraints, so the vesicle trades area and volume for bending energy and
v = 0.65 reaches 0.7035 at level 4 (+8.2%; 0.7029 at level 3). ``kappa_v`` is 0 at v = 1 in both
(a sphere needs no volume term)."""

RELAX_BLOCK_STEPS = 100
"""Steps per jitted block of ``jaxvesicle relax`` (`RelaxConfig.block_steps`: fewer when
``max_steps`` is smaller). The run stops only between blocks, so a budget above it must be a
whole number of blocks."""

RELAX_DEFAULT_DT = {"euler": 0.01, "fire": 0.01, "precond": 0.05}
"""``jaxvesicle relax --dt`` when it is not given: Table 1's 0.01, and for the
smoothed flow 0.05 (measured stable on the v = 0.65 vesicle at levels 3 and 4,
where Euler's limit is 0.024 and 0.0048; docs/performance.md: Speed against accuracy)."""


SAMPLE_FLIPS = ("delaunay", "metropolis")
"""`LandscapeConfig.sample_flips`: the thermal sampling's remesh between blocks."""

MAX_WINDOWS = 1000
"""The most umbrella windows a landscape runs (`parse_targets`): each window is a whole membrane
in one batch, and the paper's landscapes have 9-18. A range of millions of windows is refused
before a list of them is made."""


def parse_targets(text) -> list:
    """``"0.1,0.3,0.5"`` or a range ``"start:stop:step"`` (stop included) -> floats in (0, 1).

    The targets must be increasing and distinct (one window each, the table in that order), at
    most `MAX_WINDOWS` of them.

    Raises:
      ValueError: naming the text, the fault and the fix.
    """
    if isinstance(text, (list, tuple)):
        try:
            vals = [float(t) for t in text]
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"--targets must be numbers, got {list(text)!r}") from None
    elif ":" in str(text):
        parts = str(text).split(":")
        if len(parts) != 3:
            raise ValueError(f"--targets range must be start:stop:step, got {text!r}")
        try:
            a, b, s = map(float, parts)
        except ValueError:
            raise ValueError(f"--targets range must be three numbers start:stop:step, got {text!r}") from None
        if not all(math.isfinite(x) for x in (a, b, s)):
            raise ValueError(f"--targets range must be finite numbers, got {text!r}")
        if s <= 0:
            raise ValueError(f"--targets step must be positive, got {s}")
        n = math.floor((b - a) / s + 0.5) + 1  # the windows np.arange below makes (counted first)
        if n > MAX_WINDOWS:
            raise ValueError(f"--targets {text} makes {n:,} windows, more than the {MAX_WINDOWS} a landscape runs "
                             f"(config.MAX_WINDOWS: each window is a whole membrane in one batch). Fix: a "
                             f"coarser step, e.g. {a:g}:{b:g}:{max(s, (b - a) / 20):.3g}")
        vals = list(np.round(np.arange(a, b + 0.5 * s, s), 10)) if n > 0 else []
    else:
        try:
            vals = [float(t) for t in str(text).split(",") if t.strip()]
        except ValueError:
            raise ValueError(f"--targets must be numbers separated by commas or start:stop:step, "
                             f"got {text!r}") from None
    if not vals:
        raise ValueError(f"--targets is empty (got {text!r}). Fix: e.g. --targets 0.1,0.5 or 0.1:0.9:0.1")
    bad = [v for v in vals if not 0.0 < v < 1.0]
    if bad:
        raise ValueError(f"target wrapping fractions chi* must lie in (0, 1), got {bad}")
    if len(vals) > MAX_WINDOWS:
        raise ValueError(f"--targets lists {len(vals):,} windows, more than the {MAX_WINDOWS} a landscape runs "
                         f"(config.MAX_WINDOWS). Fix: fewer targets")
    fix = ",".join(f"{v:g}" for v in sorted(set(vals)))
    dup = sorted({v for v in vals if vals.count(v) > 1})
    if dup:
        raise ValueError(f"--targets lists chi* = {', '.join(f'{v:g}' for v in dup)} more than once; each target "
                         f"is one window. Fix: --targets {fix}")
    if vals != sorted(vals):
        raise ValueError(f"--targets must be increasing (the windows and the table follow them in order), got "
                         f"{','.join(f'{v:g}' for v in vals)}. Fix: --targets {fix}")
    return vals


def _number(cfg, name: str, *, strict: bool = True, example=None) -> None:
    """Refuse a field that is not a finite number > 0 (>= 0 unless strict); store it as float.

    The wording is `dynamics.make_params`'; ``example``: the value the fix
    suggests (default: the field's default)."""
    v = getattr(cfg, name)
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (v <= 0 if strict else v < 0):
        if example is None:
            example = next(f.default for f in dataclasses.fields(cfg) if f.name == name)
        raise ValueError(f"{name} must be {'positive' if strict else 'non-negative'} and finite, got {v!r}. "
                         f"Fix: e.g. {name}={example}")
    object.__setattr__(cfg, name, float(v))


def _choice(cfg, name: str, options) -> None:
    v = getattr(cfg, name)
    if v not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {v!r}. Fix: pick one of them")


def _level(cfg) -> None:
    v = cfg.level
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= 8:
        raise ValueError(f"icosphere level must be an integer in [0, 8], got {v!r}. Fix: e.g. level=4 "
                         f"(the paper: 4 or 5)")
    object.__setattr__(cfg, "level", int(v))


def _given(cfg, *names) -> None:
    """Refuse None for options that have no None meaning (their default is a number)."""
    for name in names:
        if getattr(cfg, name) is None:
            default = next(f.default for f in dataclasses.fields(cfg) if f.name == name)
            raise ValueError(f"{name} must be given, got None. Fix: e.g. {name}={default}")


def _whole_blocks(max_steps: int, block_steps: int, block_option: str | None) -> None:
    """Refuse a step budget that is not a whole number of blocks: the loop runs whole blocks (the
    host checks, remeshes and checkpoints between them), so it would run past ``max_steps``."""
    if max_steps % block_steps:
        lo, hi = max_steps // block_steps * block_steps, (max_steps // block_steps + 1) * block_steps
        other = f", or {block_option} that divides it" if block_option else ""
        raise ValueError(f"--max-steps {max_steps} is not a whole number of blocks of {block_steps} steps (the "
                         f"run stops only between blocks, so it would run {hi} steps). Fix: --max-steps "
                         f"{hi}{f' or {lo}' if lo else ''}{other}")


@dataclasses.dataclass(frozen=True)
class LandscapeConfig:
    """The options of the landscape job (``jaxvesicle landscape``; the CLI flags are these names
    with dashes). The defaults are the embedded default job: R_p = 0.3 outside, level 4,
    chi* = 0.1 .. 0.9, one particle, FIRE in equilibrium mode."""

    radius: float = 0.3
    """Particle radius R_p (length; Table 1: 0.2-0.4)."""
    side: str = "outside"
    """``"outside"`` (C_r = +R_p) or ``"inside"`` (C_r = -R_p): where the particle sits."""
    level: int = 4
    """Icosphere level of the membrane mesh (4: 5,120 triangles, 5: 20,480)."""
    targets: str | tuple = "0.1:0.9:0.1"
    """Umbrella targets chi* (dimensionless, in (0, 1)): ``"0.1,0.5"``, ``"start:stop:step"``
    (stop included) or a sequence of floats; one window each."""
    particles: int = 1
    """1, or 2: two particles 90 degrees apart, both biased to chi*, free to move (space frame,
    excluded volume; Figs. 4-5); the CSV then adds ``chi_0, chi_1, distance``."""
    dtype: str = "float64"
    """Float dtype of the run: ``"float64"`` or ``"float32"``."""
    preset: str = "equilibrium"
    """How the windows are run (`umbrella.PRESETS`): ``"equilibrium"`` (normal forces, the
    triangle-quadrature adhesion, the exact gradient, FIRE, the equilibrium test) or ``"paper"``
    (vertex Morse of eq. 14, full 3-D analytic forces, forward Euler, the energy-rate test). The
    options below left at None take the preset's value."""
    adhesion: str | None = None
    """How the Morse adhesion and chi are integrated: ``"vertex"`` (eq. 14) or ``"quadN"``
    (triangle quadrature, `energies.ADHESION_RULES`). None: the preset's."""
    forces: str | None = None
    """``"normal"`` (membrane forces projected on the vertex normals) or ``"full"`` (3-D). None:
    the preset's."""
    test: str | None = None
    """The convergence test, ``"equilibrium"`` or ``"rate"`` (`engine.LoopOptions`). None: the preset's."""
    f_tol: float | None = None
    """Normal force density max |f.n|/A_i of a converged window (energy / length^3; the
    equilibrium test's; inf: not tested). None: the preset's (1e-3 / inf)."""
    force_mode: str | None = None
    """``"analytic"`` (the paper's force formulas) or ``"autodiff"`` (-grad of the discrete energy).
    None: the preset's."""
    route: str | None = None
    """Integrator route: ``"fire"`` (equilibrium, fictitious time) or ``"euler"`` (the paper's
    dynamics). None: the preset's."""
    max_steps: int | None = None
    """Step budget per window (steps). None: the preset's: in the equilibrium preset ten of the
    longest unrelaxed cycles, 40,000 at levels up to 5 and four times per level above 5 (160,000 at
    level 6), times ``1 + grading / 2`` on a graded mesh (at the default gains 80,000 up to level 4,
    60,000 at level 5 and 240,000 at level 6; `umbrella.Preset.step_budget`); 10,000 in the paper
    preset."""
    block_steps: int = 100
    """Steps per jitted block; the host checks, remeshes and checkpoints between blocks (steps)."""
    remesh_every: int | None = None
    """Blocks between remeshes (rate test; 0: never), or the most blocks a window goes unrelaxed
    between remeshes (equilibrium test). None: the preset's (paper 5; equilibrium 40, times 4 per
    level above 5: `umbrella.Preset.remesh_blocks`)."""
    averaging_relax: float = 1.0
    """How far each remesh's vertex averaging moves a vertex towards its target, in (0, 1]
    (dimensionless; 1: all the way). Measured at level 4 (R_p = 0.2, equilibrium preset): with the
    full averaging the windows outside chi* = 0.7, 0.8 and inside 0.8 never reach a fixed point of
    relax-then-remesh; with 0.5 they converge within 20,000 steps (docs/validation.md)."""
    redistribute_above: float | None = None
    """Remesh a window whose largest vertex area exceeds this many times the median
    (`remesh.vertex_area_spread`) by `remesh.redistribute`, which lets the vertices flow along the
    surface to an even density (dimensionless; 0: never). None: the preset's (equilibrium 4,
    `umbrella.REDISTRIBUTE_ABOVE`: two-particle windows wrapped from the touching sphere stretch
    their membrane over the particles and otherwise never settle; the single-particle windows of
    levels 4 and 5 stay below it; paper 0)."""
    grading: float | None = None
    """The gain of the vertex density round the particles (`remesh.Grading`: ``1 + grading
    exp(-d / grading_length)``, d the distance from the particle surfaces; dimensionless, >= 0;
    0: an even density). The start is graded (`umbrella.grade_windows`) and the remesh keeps it
    so. None: the preset's for one particle at zero temperature (equilibrium 2 up to level 4,
    `umbrella.GRADING_GAIN`, and 1 from level 5, `umbrella.FINE_GRADING_GAIN`, which keeps gain 2's
    accuracy there in about three quarters of the steps; paper 0), else 0: the two-particle
    windows were measured on the even mesh, and the thermal stage's remesh keeps an even density.
    Measured at level 4 (docs/validation.md "A graded mesh"): 2 takes the largest error against the
    continuum from 0.78% to 0.32% (R_p = 0.3), and levels 4 and 5 at matched chi from 0.59% to 0.23%
    apart."""
    grading_length: float = 0.15
    """The length over which the graded density falls off (`remesh.Grading.length`; R_v, > 0)."""
    fire_mass: str | None = None
    """FIRE's fictitious vertex masses (`umbrella.FIRE_MASSES`): ``"area"``, each vertex's mass the
    mean vertex area over its own (`integrators.Fire.local_mass`, a diagonal preconditioner: the
    same equilibria, and the small vertices of a graded mesh no longer set the step of the whole
    mesh), or ``"uniform"``. None: the preset's (equilibrium ``"area"``, paper ``"uniform"``); only
    the ``fire`` route uses it."""
    neighbour_restarts: int | None = None
    """Rounds of restarts (>= 0): after the windows end, each one that did not converge runs
    again, with a fresh step budget, from the end state of the nearest converged window in chi*
    (the lower on a tie) that it has not been started from before: its mesh, triangulation and
    particle centres. A later round can so take a window that converged in an earlier one; the
    rounds end when no window has a converged window left to try. None: the preset's
    (equilibrium 1, paper 0). Measured on the two-particle windows (body frame, level 4;
    docs/landscapes_equilibrium.md). A single-particle landscape whose windows all converge never
    restarts."""
    tangential_drift: float = 0.0
    """The rate (1 / time, >= 0; 0: off) at which the vertices move, within the jitted steps,
    along their tangent planes to the target of the remesher's vertex averaging
    (`dynamics.Terms.tangential_drift`): the mesh reaches the remesher's fixed point while the
    normal forces relax, instead of one averaging per remesh. The normal forces and the
    equilibrium test are unchanged. Needs the normal forces and an even mesh (``grading=0``).
    Measured on the two-particle windows (docs/landscapes_equilibrium.md)."""
    k_chi: float = DEFAULT_K_CHI
    """Umbrella stiffness k_chi of E_bias = k_chi/2 (chi - chi*)^2 (energy)."""
    u: float = 2.0
    """Reduced adhesion u; U = u kappa_b / R_p^2 (dimensionless; Table 1: 2)."""
    rho: float = 0.01
    """Range rho of the Morse adhesion (length; Table 1: 0.01)."""
    e_tol: float = 1e-4
    """Tolerance of the relative energy rate |dE|/(|E| T_block) of the convergence test (1/time)."""
    ramp: float | None = None
    """Largest change of a window's effective target per block (dimensionless; None:
    `umbrella.DEFAULT_RAMP` of the route)."""
    kappa_a: float = 1.0
    """Area modulus kappa_a (energy; Table 1: 1; the windows stretch the membrane by up to
    several per cent with it, see docs/landscapes_paper_discretisation.md)."""
    repair_inverted: bool = False
    """Remesh a window whose block ended with inverted triangles and go on if that repairs them
    (default: the window stops; see `umbrella.run_windows`)."""
    start: str | None = None
    """``"wrapped"`` (each window starts wrapped to its chi*; one particle only) or ``"touching"``
    (the unit sphere touching the particle), see `umbrella.single_particle_windows`. None: wrapped
    for one particle, touching for two."""
    particle_frame: str | None = None
    """Two-particle windows only: ``"space"`` (default: the particles move, paper section 2.5,
    with excluded volume) or ``"body"`` (both centres held where they start, 90 degrees apart:
    each window the membrane's equilibrium at that separation). Neither converges yet, measured
    at level 4 (R_p = 0.3 outside, equilibrium preset, 20,000 steps): space, 0 of 9 (step budget:
    the free particles drift together, distance 0.58-0.64 at chi* >= 0.5, touching at 0.6); body,
    1 of 9 (chi* = 0.1), 4 step budget, 4 diverged on inverted triangles at chi* >= 0.6 (from the
    touching start the contact line stays near chi = 0.71 with max |f.n|/A ~ 9)."""
    k_distance: float | None = None
    """Two-particle windows only: the stiffness k_dist (energy/length^2) of a second umbrella
    coordinate, the distance d between the two centres, ``k_dist/2 (d - d*)^2`` (in E_bias), so
    that the free particles (space frame) hold their separation and each window is a constrained
    equilibrium at (chi*, d*) (`umbrella.two_particle_windows`). None: no distance bias. Measured
    at level 4 (R_p = 0.3 outside, k = 10, 20,000 steps): the distance stays within 0.04 of its
    target, but no window converges from the touching start (docs/landscapes_equilibrium.md)."""
    distance: float | None = None
    """The target d* of the distance bias (length, at least 2 R_p). None: the start's distance
    (1.84 for R_p = 0.3 outside, 90 degrees apart). Needs ``k_distance``."""
    dt: float | None = None
    """Time step (time; None: `dynamics.make_params`' Table 1 default 0.01; FIRE's starting step,
    which it grows up to 10 dt)."""
    temperature: float = 0.0
    """kT (energy, >= 0). 0: the zero-temperature landscape only. > 0: after it, each window is
    sampled from its relaxed state by Brownian dynamics at this kT (`thermal.sample_windows`) and
    the samples are combined by MBAR into F(chi) (free_energy.csv). The physical value with Table
    1's kappa_b = 0.01 is 5e-4 (kappa_b = 20 kT, `thermal.DEFAULT_KT`)."""
    seed: int = 0
    """Base of the windows' random keys (window w: ``fold_in(PRNGKey(seed), w)``; integer >= 0)."""
    equilibrate_steps: int = 2000
    """Thermal steps per window before sampling starts (steps; whole blocks)."""
    sample_steps: int = 20000
    """Thermal steps per window that are sampled (steps; whole blocks)."""
    record_every: int = 10
    """Steps between recorded samples (chi, the energy terms, area, volume); divides block_steps."""
    sample_dt: float = 0.002
    """Time step of the thermal sampling (time). Table 1's 0.01 is too large for the full 3-D
    forces at the contact line: measured at level 3 (R_p = 0.3 outside, kT = 0), the chi* = 0.5
    window detached within 100 steps and inverted triangles at block 17; at 0.002 both windows
    tried (chi* = 0.3, 0.5) held chi within 0.01 of their targets for 2,000 steps, at kT = 0 and
    at 5e-4."""
    sample_remesh_every: int | None = None
    """Blocks between the host remeshes of the thermal sampling (integer >= 1; None:
    `thermal.remesh_blocks` of the mesh, 5 at level 3 and coarser, 2 at level 4, 1 from level 5).
    The remesh sets the mesh-scale fluctuations: docs/thermal.md measures the area's variance and
    F(chi) at level 4 with 1, 2 and 4 blocks."""
    sample_flips: str = "delaunay"
    """The thermal sampling's remesh (`SAMPLE_FLIPS`): ``"delaunay"`` (default), the Delaunay
    flips and the tangential vertex averaging, which are not in detailed balance; ``"metropolis"``,
    Metropolis-accepted edge flips at kT with the positions held and no averaging
    (`engine.metropolis_flip_sweep`: exp(-E/kT) invariant). Measured (docs/thermal.md): the
    level-2 sphere samples alike with both; at level 4 the mesh does not survive without the
    averaging (4 of 7 windows sampled to the end, 99 repairs, the area's variance 10.7 times
    kT/2), hence the default."""
    sample_tether: bool = False
    """Add the edge tether of `thermal.Tether` (its defaults: zero while every edge lies within
    0.7 ... 1.3 times the window's mean edge at the start, 100 kT stiffness; in E_bias) to the
    sampled energy. Measured at level 4 (docs/thermal.md) with ``sample_flips="metropolis"``: all
    7 windows sample to the end with 2 repairs and F within RMS z 1.27 of the default's, but the
    area's variance is 3.3 +- 1.0 times kT/2."""

    def __post_init__(self):
        self.validate()

    def grading_spec(self):
        """The `remesh.Grading` of ``grading`` and ``grading_length``; None where grading is 0."""
        from .remesh import Grading

        return Grading(self.grading, self.grading_length) if self.grading else None

    def _resolve_preset(self) -> None:
        """Fill the options left at None from `umbrella.PRESETS` [preset]; check the model's choices."""
        from .energies import ADHESION_RULES
        from .engine import TESTS
        from .umbrella import FIRE_MASSES, PRESETS

        _choice(self, "preset", tuple(PRESETS))
        pre = PRESETS[self.preset]
        if self.grading is None:      # first, and checked: the step budget follows it
            object.__setattr__(self, "grading", pre.grading_for(self.particles, self.temperature, self.level))
        for name, what, example in (("grading", "number >= 0 (0: an even density)", 2),
                                    ("grading_length", "positive length", 0.15)):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not (
                    math.isfinite(x) and (x >= 0 if name == "grading" else x > 0)):
                raise ValueError(f"{name} must be a {what}, got {x!r}. Fix: e.g. {name}={example}")
            object.__setattr__(self, name, float(x))
        for name, value in (("adhesion", pre.adhesion_rule), ("forces", "normal" if pre.normal_forces else "full"),
                            ("test", pre.test), ("f_tol", pre.f_tol), ("force_mode", pre.force_mode),
                            ("route", pre.route), ("remesh_every", pre.remesh_blocks(20 * 4 ** self.level)),
                            ("max_steps", pre.step_budget(20 * 4 ** self.level, self.grading)),
                            ("redistribute_above", pre.redistribute_above),
                            ("neighbour_restarts", pre.neighbour_restarts), ("fire_mass", pre.fire_mass)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        _choice(self, "adhesion", ADHESION_RULES)
        _choice(self, "forces", ("normal", "full"))
        _choice(self, "fire_mass", FIRE_MASSES)
        _choice(self, "test", TESTS)
        if not (isinstance(self.f_tol, (int, float)) and self.f_tol > 0):
            raise ValueError(f"f_tol must be a positive number (inf: not tested), got {self.f_tol!r}. "
                             f"Fix: e.g. f_tol=1e-3")
        object.__setattr__(self, "f_tol", float(self.f_tol))
        if self.test == "equilibrium" and not math.isfinite(self.f_tol):
            raise ValueError("the equilibrium test needs a finite f_tol. Fix: e.g. f_tol=1e-3")

    def validate(self) -> None:
        """Check every option (run once, by ``__post_init__``); resolve ``start``; store numbers as int/float.

        Raises:
          ValueError: naming the option, its value and the fix.
        """
        _number(self, "radius")
        if not self.radius < 1.0:
            raise ValueError(f"radius must lie in (0, 1) (the vesicle radius is 1), got {self.radius!r}. Fix: e.g. "
                             f"radius=0.3 (Table 1: 0.2-0.4)")
        _choice(self, "side", ("outside", "inside"))
        _level(self)
        chi = parse_targets(self.targets)
        if isinstance(self.targets, (list, tuple)):
            object.__setattr__(self, "targets", tuple(chi))
        if self.particles not in (1, 2) or isinstance(self.particles, bool):
            raise ValueError(f"particles must be 1 or 2, got {self.particles!r}. Fix: particles=1, or 2 for "
                             f"two particles with the same target")
        object.__setattr__(self, "particles", int(self.particles))
        _choice(self, "dtype", DTYPES)
        self._resolve_preset()
        _choice(self, "force_mode", FORCE_MODES)
        _choice(self, "route", PARTICLE_ROUTES)  # a name: run.h5 stores it
        _given(self, "block_steps", "max_steps", "e_tol")  # check_run_options skips None
        check_run_options(block_steps=self.block_steps, max_steps=self.max_steps,
                          remesh_every=self.remesh_every, e_tol=self.e_tol)
        for name in ("block_steps", "max_steps", "remesh_every"):
            object.__setattr__(self, name, int(getattr(self, name)))
        _whole_blocks(self.max_steps, self.block_steps, "--block-steps")
        object.__setattr__(self, "e_tol", float(self.e_tol))
        _number(self, "k_chi", strict=False)
        _number(self, "u", strict=False)
        if self.u == 0.0:
            raise ValueError("u = 0 with a target: every window is biased to its chi*, and the bias acts "
                             "through the adhesion forces, scaled by 1 - k_chi (chi - chi*) / (4 pi U R_p^2), "
                             "which U = u kappa_b / R_p^2 = 0 makes infinite. Fix: u > 0 (Table 1: 2)")
        _number(self, "rho")
        from .engine import check_redistribute_above

        object.__setattr__(self, "redistribute_above", check_redistribute_above(self.redistribute_above))
        n = self.neighbour_restarts
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"neighbour_restarts must be an integer >= 0 (rounds of restarts), got {n!r}. "
                             f"Fix: e.g. neighbour_restarts=1")
        object.__setattr__(self, "neighbour_restarts", int(n))
        d = self.tangential_drift
        if isinstance(d, bool) or not isinstance(d, (int, float, np.integer, np.floating)) or not (
                math.isfinite(d) and d >= 0):
            raise ValueError(f"tangential_drift must be a rate >= 0 (1 / time; 0: off), got {d!r}. Fix: e.g. "
                             f"tangential_drift=0.3")
        object.__setattr__(self, "tangential_drift", float(d))
        if d and self.forces != "normal":
            raise ValueError("tangential_drift needs the normal forces (forces='normal'): the full forces move the "
                             "vertices tangentially themselves. Fix: forces='normal', or tangential_drift=0")
        if d and self.grading:
            raise ValueError(f"tangential_drift is offered on an even mesh only (its target is the even averaging's), "
                             f"got grading={self.grading:g}. Fix: grading=0, or tangential_drift=0")
        _number(self, "averaging_relax")
        if self.averaging_relax > 1.0:
            raise ValueError(f"averaging_relax must lie in (0, 1], got {self.averaging_relax!r}. Fix: e.g. "
                             f"averaging_relax=0.5")
        _number(self, "kappa_a")
        if self.ramp is not None:
            _number(self, "ramp", example=0.1)
        if self.dt is not None:
            _number(self, "dt", example=0.01)
        check_dt(0.01 if self.dt is None else self.dt, route=self.route, mean_edge=icosphere_mean_edge(self.level),
                 kappa_b=0.01, where=f" (level {self.level}, Table 1's kappa_b)")
        if not isinstance(self.repair_inverted, (bool, np.bool_)):
            raise ValueError(f"repair_inverted must be True or False, got {self.repair_inverted!r}")
        object.__setattr__(self, "repair_inverted", bool(self.repair_inverted))
        from .umbrella import STARTS  # the host loop's module: imported when a config is made, not with this one

        if self.start is None:
            object.__setattr__(self, "start", "wrapped" if self.particles == 1 else "touching")
        _choice(self, "start", STARTS)
        if self.particles == 2 and self.start != "touching":
            raise ValueError(f"--start {self.start} is for one particle; two-particle windows start touching. "
                             f"Fix: drop --start")
        if self.particle_frame is None:
            object.__setattr__(self, "particle_frame", "body" if self.particles == 1 else "space")
        _choice(self, "particle_frame", ("body", "space"))
        if self.particles == 1 and self.particle_frame != "body":
            raise ValueError("--particle-frame space is for two particles; a single particle's windows are run in "
                             "the body frame (the particle fixed). Fix: drop --particle-frame")
        if self.k_distance is not None:
            _number(self, "k_distance", example=10.0)
            if self.particles != 2 or self.particle_frame != "space":
                raise ValueError("--k-distance biases the distance between two free particles: it needs "
                                 "--particles 2 in the space frame. Fix: add --particles 2 (and drop "
                                 "--particle-frame body), or drop --k-distance")
        if self.distance is not None:
            if self.k_distance is None:
                raise ValueError("--distance is the target of the distance bias: it needs its stiffness. "
                                 "Fix: add --k-distance 10")
            _number(self, "distance", example=1.5)
            if self.distance < 2.0 * self.radius:
                raise ValueError(f"distance must be at least 2 R_p = {2 * self.radius:g} (the two particles in "
                                 f"contact), got {self.distance!r}. Fix: e.g. distance={max(1.5, 3 * self.radius):g}")
        self._validate_thermal()

    def _validate_thermal(self) -> None:
        _number(self, "temperature", strict=False, example=5e-4)
        _number(self, "sample_dt", example=0.002)
        if not isinstance(self.sample_tether, (bool, np.bool_)):
            raise ValueError(f"sample_tether must be True or False, got {self.sample_tether!r}")
        if self.sample_flips not in SAMPLE_FLIPS:
            raise ValueError(f"sample_flips must be 'delaunay' or 'metropolis', got {self.sample_flips!r}")
        v = self.sample_remesh_every
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise ValueError(f"sample_remesh_every must be an integer >= 1 (blocks) or None (the mesh's default, "
                             f"thermal.remesh_blocks), got {v!r}. Fix: e.g. sample_remesh_every=2")
        for name, lo in (("seed", 0), ("equilibrate_steps", 0), ("sample_steps", 1), ("record_every", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}. Fix: e.g. {name}="
                                 f"{next(f.default for f in dataclasses.fields(self) if f.name == name)}")
            object.__setattr__(self, name, int(v))
        if not self.temperature > 0:
            return   # no sampling: the sampling options are not used (and not checked against the blocks)
        if self.grading:
            raise ValueError("grading is not offered with temperature > 0: the thermal stage's remesh keeps an "
                             "even vertex density and would undo the landscape's graded meshes. Fix: --grading 0 "
                             "for a run with --temperature")
        if self.block_steps % self.record_every:
            divisor = max(d for d in range(1, min(self.record_every, self.block_steps) + 1) if self.block_steps % d == 0)
            raise ValueError(f"--record-every {self.record_every} must divide --block-steps {self.block_steps} "
                             f"(samples are recorded inside the jitted blocks). Fix: e.g. --record-every {divisor}")
        for name in ("sample_steps", "equilibrate_steps"):
            v = getattr(self, name)
            if v % self.block_steps:
                raise ValueError(f"--{name.replace('_', '-')} {v} is not a whole number of blocks of "
                                 f"{self.block_steps} steps. Fix: a multiple of {self.block_steps}")
        if self.sample_steps // self.record_every < 10:
            raise ValueError(f"--sample-steps {self.sample_steps} with --record-every {self.record_every} gives "
                             f"{self.sample_steps // self.record_every} samples per window; MBAR needs more. Fix: "
                             f"at least {10 * self.record_every} sample steps")


@dataclasses.dataclass(frozen=True)
class RelaxConfig:
    """The options of ``jaxvesicle relax``: a particle-free vesicle relaxed at a reduced volume
    (`driver.reduced_volume_vesicle`)."""

    reduced_volume: float
    """Target reduced volume v = 6 sqrt(pi) V / A^1.5 (dimensionless, in (0, 1]; 1: the sphere)."""
    preset: str = "stiff"
    """The penalty moduli when ``kappa_a``/``kappa_v`` are not given (`RELAX_PRESETS`): ``"stiff"``
    (100, 100: the target v is reached within 0.2%) or ``"paper"`` (Table 1's 1, 2: v = 0.65
    reaches 0.703)."""
    level: int = 4
    """Icosphere level of the mesh (4, the landscape's: 2,562 vertices, 5,120 triangles)."""
    start: str = "oblate"
    """Start shape: ``"sphere"``, ``"prolate"``, ``"oblate"`` (the discocyte at v = 0.65) or a mesh file."""
    route: str = "precond"
    """``"precond"`` (default: the smoothed gradient flow, stable at 5x FIRE's dt with the stiff
    penalties: 1,300 steps at level 4 and v = 0.65 against FIRE's 13,000), ``"fire"`` (the same
    equilibrium) or ``"euler"`` (the paper's dynamics)."""
    force_mode: str = "analytic"
    """``"analytic"`` or ``"autodiff"``."""
    dtype: str = "float64"
    """``"float64"`` or ``"float32"``."""
    kappa_b: float = 0.01
    """Bending modulus kappa_b (energy; Table 1: 0.01)."""
    kappa_a: float | None = None
    """Area modulus kappa_a (energy; None: the preset's, 100 or Table 1's 1)."""
    kappa_v: float | None = None
    """Volume modulus kappa_v (energy; None: the preset's, 100 or Table 1's 2, when v < 1, else 0)."""
    dt: float | None = None
    """Time step (time; None: `RELAX_DEFAULT_DT` of the route)."""
    max_steps: int = 20000
    """Step budget (steps): at most `RELAX_BLOCK_STEPS`, or a whole number of such blocks (the run
    stops only between blocks, so it never runs past it)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Check every option (run once, by ``__post_init__``); resolve ``kappa_a``, ``kappa_v`` and ``dt``.

        Raises:
          ValueError: naming the option, its value and the fix.
        """
        v = self.reduced_volume
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0.0 < v <= 1.0:
            raise ValueError(f"--reduced-volume must lie in (0, 1], got {v}")
        object.__setattr__(self, "reduced_volume", float(v))
        _level(self)
        if self.start not in RELAX_STARTS and not os.path.exists(str(self.start)):
            raise ValueError(f"--from {self.start!r}: not 'sphere', 'prolate', 'oblate' or an existing mesh file")
        _choice(self, "route", tuple(ROUTES))
        _choice(self, "force_mode", FORCE_MODES)
        _choice(self, "dtype", DTYPES)
        _number(self, "kappa_b")
        _choice(self, "preset", tuple(RELAX_PRESETS))
        pre = RELAX_PRESETS[self.preset]
        if self.kappa_a is None:
            object.__setattr__(self, "kappa_a", pre["kappa_a"])
        _number(self, "kappa_a", example=pre["kappa_a"])
        if self.kappa_v is None:
            object.__setattr__(self, "kappa_v", pre["kappa_v"] if self.reduced_volume < 1.0 else 0.0)
        _number(self, "kappa_v", strict=False)
        if self.dt is None:
            object.__setattr__(self, "dt", RELAX_DEFAULT_DT[self.route])
        _number(self, "dt", example=RELAX_DEFAULT_DT[self.route])
        _given(self, "max_steps")
        check_run_options(max_steps=self.max_steps)
        object.__setattr__(self, "max_steps", int(self.max_steps))
        _whole_blocks(self.max_steps, self.block_steps, None)
        if self.start in RELAX_STARTS:  # a mesh file's edge is checked once it is read (cli)
            check_dt(self.dt, route=self.route, mean_edge=icosphere_mean_edge(self.level), kappa_b=self.kappa_b,
                     where=f" (level {self.level})")

    @property
    def block_steps(self) -> int:
        """Steps per jitted block: `RELAX_BLOCK_STEPS`, or ``max_steps`` when it is smaller."""
        return min(RELAX_BLOCK_STEPS, self.max_steps)
