"""Scenes as files: a TOML description of a vesicle, its particles and a protocol.

Host side. A scene file (parsed with the standard library's `tomllib`)
describes one experiment of the paper (§3.2–3.3) or a new one::

    name = "biconcave-sequential"
    description = "a particle in the top dimple, then a second one below (Figs. 6, 8a)"

    [vesicle]            # the membrane before any particle
    level = 4            # icosphere level, or: mesh = "my_vesicle.vtu" (relative to the file)
    reduced_volume = 0.65  # relax to this v first (1: the sphere, the default)
    start = "oblate"     # start shape of that relaxation: oblate, prolate, cup

    [membrane]           # moduli (Table 1 defaults)
    kappa_b = 0.01
    kappa_a = 1.0
    kappa_v = 2.0        # 0: no volume term is compiled

    [dynamics]
    frame = "space"      # particles move (space) or stay fixed (body)
    route = "euler"      # the paper's forward Euler (physical time), or "fire"
    dt = 0.01

    [[particles]]
    radius = 0.3
    site = "top"         # or position = [x, y, z]
    stage = 1            # the stage at which it appears (1-based)

    [[particles]]
    radius = 0.3
    site = "bottom"
    stage = 2

    [[stages]]
    name = "first particle settles"
    max_time = 300.0     # budget in time units (or max_steps); a stage ends when converged

    [[stages]]
    name = "second particle"
    max_time = 300.0

Sites are computed from the current shape when the particle appears, along a
ray from the membrane's centroid: ``top``/``bottom`` (along +z/-z: the
dimple of a biconcave vesicle, the pole of a sphere), ``waist`` (in the
xy plane at ``azimuth`` degrees), ``outside``/``inside`` (along
``direction``). The particle touches the membrane from its ``side``
(``outside`` by default; the ``inside`` site implies the inside): its centre
is moved along the normal until the nearest membrane vertex sits at the
Morse minimum (d = ``gap``, default 0).

Every mistake (an unknown key, a missing radius, a particle inside the
membrane, an unknown site) raises `SceneError` naming the file, the key and
the fix, before anything compiles. A scene compiles only the energy terms it
uses (`stage_terms`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import pathlib
import time as _time
import tomllib
from typing import Any, Callable

import numpy as np

from . import dynamics as D
from .engine import Status, WindowStatus
from . import energies as E
from .geometry import total_area, vertex_normals
from .checks import icosphere_mean_edge
from .host_geometry import SITES, enclosed_volume
from .host_geometry import site_center as host_site_center
from .runfolder import RunFolderError, check_folder_name, run_folder, safe_folder_name

__all__ = ["SceneError", "Scene", "ParticleSpec", "StageSpec", "load_scene", "parse_scene",
           "shipped_scenes", "scene_path", "site_center", "stage_terms", "run_scene",
           "TIMESERIES_BASE_COLUMNS", "SITES", "touching_pair", "equilibrium_check", "equilibrium_check_applies",
           "equilibrium_terms", "EQUILIBRIUM_KEYS", "MAX_SCENE_BYTES", "MAX_STAGE_STEPS"]

SCENE_DIR = pathlib.Path(__file__).resolve().parent / "scene_files"

TIMESERIES_BASE_COLUMNS = ["time", "step", "stage", "block"]
"""First columns of timeseries.csv; then ``chi_0 .. chi_{P-1}`` (empty before a
particle appears), ``distance`` (two particles), the energies by term, their
normalised forms, ``reduced_volume``, ``area``, ``volume``, ``max_normal_force_density``."""

_ENERGY_COLUMNS = ["E_bending", "E_area", "E_volume", "E_adhesion", "E_bias", "E_ev", "E_total",
                   "E_bending_norm", "E_total_norm"]
_TAIL_COLUMNS = ["reduced_volume", "area", "volume", "max_normal_force_density", "energy_rate"]


class SceneError(ValueError):
    """A mistake in a scene file: the message names the file, the key and the fix."""


# --------------------------------------------------------------------------
# schema


@dataclasses.dataclass(frozen=True)
class ParticleSpec:
    """One particle of a scene (lengths in R_v; see the module docstring)."""

    radius: float
    u: float = 2.0
    rho: float = 0.01
    mobility: float = 0.01
    target: float | None = None
    stage: int = 1
    site: str | None = None
    position: tuple | None = None
    side: str | None = None
    azimuth: float = 0.0
    direction: tuple | None = None
    gap: float = 0.0
    name: str = ""


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """One stage of the protocol: runs until converged or its budget is spent."""

    name: str
    max_steps: int
    route: str | None = None


@dataclasses.dataclass(frozen=True)
class Scene:
    """A parsed, validated scene (`load_scene`)."""

    name: str
    description: str
    source: str
    vesicle: dict
    membrane: dict
    dynamics: dict
    particles: tuple
    stages: tuple
    output: dict

    def with_level(self, level: int) -> "Scene":
        """The same scene at another icosphere level (``--level``)."""
        if self.vesicle.get("mesh") is not None:
            raise SceneError(f"{self.source}: [vesicle] uses mesh = {self.vesicle['mesh']!r}, so a level "
                             f"cannot be imposed. Fix: drop --level or use level = N in the file.")
        _check_level(level, self.source, "--level")
        return dataclasses.replace(self, vesicle={**self.vesicle, "level": int(level)})

    def with_max_time(self, max_time: float) -> "Scene":
        """The same scene with every stage's budget set to ``max_time`` (time units)."""
        if isinstance(max_time, bool) or not isinstance(max_time, (int, float)) or not max_time > 0:
            raise SceneError(f"--max-time must be a positive number of time units, got {max_time!r}")
        steps = _stage_steps(float(max_time), self.dynamics["dt"], f"--max-time {max_time:g}")
        return dataclasses.replace(self, stages=tuple(dataclasses.replace(s, max_steps=steps)
                                                      for s in self.stages))

    def to_dict(self) -> dict:
        """A JSON-serialisable form (stored in run.h5)."""
        return {"name": self.name, "description": self.description, "source": self.source,
                "vesicle": self.vesicle, "membrane": self.membrane, "dynamics": self.dynamics,
                "particles": [dataclasses.asdict(p) for p in self.particles],
                "stages": [dataclasses.asdict(s) for s in self.stages], "output": self.output}

    @classmethod
    def from_dict(cls, d: dict) -> "Scene":
        return cls(name=d["name"], description=d["description"], source=d["source"],
                   vesicle=d["vesicle"], membrane=d["membrane"], dynamics=d["dynamics"],
                   particles=tuple(ParticleSpec(**{k: (tuple(v) if isinstance(v, list) else v)
                                                   for k, v in p.items()}) for p in d["particles"]),
                   stages=tuple(StageSpec(**s) for s in d["stages"]), output=d["output"])


_TOP_KEYS = {"name": str, "description": str, "vesicle": dict, "membrane": dict, "dynamics": dict,
             "particles": list, "stages": list, "output": dict}
_VESICLE = {"level": 4, "mesh": None, "radius": 1.0, "reduced_volume": 1.0, "start": "oblate",
            "prepare_route": "fire", "prepare_max_steps": 20000}
_MEMBRANE = {"kappa_b": 0.01, "kappa_a": 1.0, "kappa_v": 0.0, "H0": 0.0, "kappa_G": 0.0,
             "A0": None, "V0": None}
_DYNAMICS = {"frame": "space", "route": "euler", "dt": 0.01, "gamma": 1.0, "force_mode": "analytic",
             "dtype": "float64", "block_steps": 50, "remesh_every": 1, "k_chi": D.DEFAULT_K_CHI,
             "k_ev": D.DEFAULT_K_EV, "bias_ramp": 0.02, "f_tol": None, "e_tol": 1e-5}
"""Defaults of [dynamics]. A remesh every 50 steps and a bias ramp of 0.02 per
block keep forward Euler at dt = 0.01 stable at level 4 (measured on the
shipped scenes: with 100-step blocks, a remesh every 5 blocks and a ramp of
0.1, six of seven diverged within 400-74,000 steps — vertices crowd at the
contact line, and their small areas lower the bending force's stability
limit; a ramp of 0.1 multiplies the Morse stiffness by 1 + k_chi 0.1 /
(4 pi u kappa_b) = 5)."""
_PARTICLE_KEYS = {f.name for f in dataclasses.fields(ParticleSpec)}
_STAGE_KEYS = {"name", "max_time", "max_steps", "route"}
_OUTPUT = {"snapshot_every": None, "snapshot_times": [], "png": True, "equilibrium": True,
           "equilibrium_max_steps": 20_000}


def _unknown(keys, allowed, where, source):
    for k in keys:
        if k not in allowed:
            close = difflib.get_close_matches(k, sorted(allowed), n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"allowed keys: {', '.join(sorted(allowed))}"
            raise SceneError(f"{source}: {where} has an unknown key {k!r}. Fix: {hint}")


def _number(val, where, key, source, *, positive=False, nonneg=False, lo=None, hi=None, integer=False):
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise SceneError(f"{source}: {where} {key} = {val!r} is not a number. Fix: write a number, "
                         f"e.g. {key} = 1.0")
    try:
        fv = float(val)
    except OverflowError:  # an integer beyond float range
        raise SceneError(f"{source}: {where} {key} = {val} is too large.") from None
    if not math.isfinite(fv):
        raise SceneError(f"{source}: {where} {key} = {val!r} must be finite.")
    if integer and not (isinstance(val, int) or fv.is_integer()):
        raise SceneError(f"{source}: {where} {key} = {val!r} must be an integer.")
    if positive and fv <= 0:
        raise SceneError(f"{source}: {where} {key} = {val!r} must be positive. Fix: use a value > 0.")
    if nonneg and fv < 0:
        raise SceneError(f"{source}: {where} {key} = {val!r} must be >= 0.")
    if lo is not None and not (lo < fv < hi):
        raise SceneError(f"{source}: {where} {key} = {val!r} must lie in ({lo}, {hi}).")
    return int(val) if integer else fv


def _choice(val, options, where, key, source):
    if val not in options:
        raise SceneError(f"{source}: {where} {key} = {val!r} is not one of {', '.join(map(repr, options))}. "
                         f"Fix: pick one of them.")
    return val


def _check_level(level, source, key="[vesicle] level"):
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 7:
        raise SceneError(f"{source}: {key} = {level!r} must be an icosphere level 0..7 (the paper: 4 or 5).")


def _vec3(val, where, key, source):
    if (not isinstance(val, (list, tuple)) or len(val) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in val)):
        raise SceneError(f"{source}: {where} {key} = {val!r} must be three numbers, e.g. {key} = [0.0, 0.0, 1.3]")
    try:
        v = tuple(float(c) for c in val)
    except OverflowError:
        raise SceneError(f"{source}: {where} {key} = {val!r} is too large.") from None
    if not all(math.isfinite(c) for c in v):
        raise SceneError(f"{source}: {where} {key} = {val!r} must be finite.")
    return v


def _table(data, key, defaults, source):
    """``defaults`` updated with the table ``[key]`` of ``data``, its keys checked."""
    raw = data.get(key, {})
    _unknown(raw, defaults, f"[{key}]", source)
    return {**defaults, **raw}, raw


def _parse_vesicle(data, source) -> dict:
    """The ``[vesicle]`` table: a level or a mesh file, the radius, a reduced volume to relax to first."""
    from .integrators import ROUTES

    ves, raw = _table(data, "vesicle", _VESICLE, source)
    if "mesh" in raw and "level" in raw:
        raise SceneError(f"{source}: [vesicle] has both level and mesh. Fix: keep one of them.")
    if ves["mesh"] is not None:
        if not isinstance(ves["mesh"], str):
            raise SceneError(f"{source}: [vesicle] mesh must be a file name (string).")
        path = pathlib.Path(ves["mesh"])
        if not path.is_absolute() and source not in ("<scene>",):
            path = pathlib.Path(source).resolve().parent / path
        if not path.exists():
            raise SceneError(f"{source}: [vesicle] mesh = {ves['mesh']!r}: no such file ({path}). "
                             f"Fix: give a path relative to the scene file.")
        from .mesh import MeshFileError, check_mesh_file

        try:
            check_mesh_file(path)  # format, size and permission, before anything is read
        except MeshFileError as err:
            raise SceneError(f"{source}: [vesicle] mesh: {err}") from None
        ves["mesh"] = str(path)
        ves["level"] = None
    else:
        _check_level(ves["level"], source)
    ves["radius"] = _number(ves["radius"], "[vesicle]", "radius", source, positive=True)
    v = _number(ves["reduced_volume"], "[vesicle]", "reduced_volume", source, positive=True)
    if v > 1.0:
        raise SceneError(f"{source}: [vesicle] reduced_volume = {v} must lie in (0, 1] (1: the sphere).")
    ves["reduced_volume"] = v
    _choice(ves["start"], ("oblate", "prolate", "cup", "sphere"), "[vesicle]", "start", source)
    _choice(ves["prepare_route"], tuple(ROUTES), "[vesicle]", "prepare_route", source)
    ves["prepare_max_steps"] = _number(ves["prepare_max_steps"], "[vesicle]", "prepare_max_steps", source,
                                       positive=True, integer=True)
    return ves


def _parse_membrane(data, v, source) -> dict:
    """The ``[membrane]`` table (moduli); a reduced volume ``v < 1`` needs a volume term."""
    mem, _ = _table(data, "membrane", _MEMBRANE, source)
    for k in ("kappa_b", "kappa_a"):
        mem[k] = _number(mem[k], "[membrane]", k, source, positive=True)
    mem["kappa_v"] = _number(mem["kappa_v"], "[membrane]", "kappa_v", source, nonneg=True)
    for k in ("H0", "kappa_G"):
        mem[k] = _number(mem[k], "[membrane]", k, source)
    for k in ("A0", "V0"):
        if mem[k] is not None:
            mem[k] = _number(mem[k], "[membrane]", k, source, positive=True)
    if v < 1.0 and mem["kappa_v"] == 0.0:
        raise SceneError(f"{source}: [vesicle] reduced_volume = {v} needs a volume term, but [membrane] "
                         f"kappa_v = 0. Fix: set kappa_v (the paper: 2.0).")
    return mem


def _parse_dynamics(data, source) -> dict:
    """The ``[dynamics]`` table: frame, route, dt and the loop options."""
    from .forces import FORCE_MODES
    from .integrators import PARTICLE_ROUTES

    dyn, _ = _table(data, "dynamics", _DYNAMICS, source)
    _choice(dyn["frame"], ("space", "body"), "[dynamics]", "frame", source)
    _choice(dyn["route"], PARTICLE_ROUTES, "[dynamics]", "route", source)
    _choice(dyn["force_mode"], FORCE_MODES, "[dynamics]", "force_mode", source)
    _choice(dyn["dtype"], ("float64", "float32"), "[dynamics]", "dtype", source)
    for k in ("dt", "gamma", "bias_ramp"):
        dyn[k] = _number(dyn[k], "[dynamics]", k, source, positive=True)
    for k in ("k_chi", "k_ev"):
        dyn[k] = _number(dyn[k], "[dynamics]", k, source, nonneg=True)
    dyn["block_steps"] = _number(dyn["block_steps"], "[dynamics]", "block_steps", source, positive=True,
                                 integer=True)
    dyn["remesh_every"] = _number(dyn["remesh_every"], "[dynamics]", "remesh_every", source, nonneg=True,
                                  integer=True)
    dyn["e_tol"] = _number(dyn["e_tol"], "[dynamics]", "e_tol", source, positive=True)
    if dyn["f_tol"] is not None:
        dyn["f_tol"] = _number(dyn["f_tol"], "[dynamics]", "f_tol", source, positive=True)
    return dyn


MAX_STAGE_STEPS = 10 ** 9
"""The largest step budget of a stage (1e9 steps: months of a level-4 run on a CPU); a larger
``max_steps`` or ``max_time / dt`` is refused when the scene is read."""


def _stage_steps(max_time: float, dt: float, what: str) -> int:
    """The steps of a budget of ``max_time`` time units at ``dt`` (rounded up), at most `MAX_STAGE_STEPS`."""
    n = max_time / dt
    if not n <= MAX_STAGE_STEPS:
        raise SceneError(f"{what} at dt = {dt:g} is {n:.3g} steps, more than {MAX_STAGE_STEPS:.0e} "
                         f"(scenes.MAX_STAGE_STEPS). Fix: a shorter max_time or a larger dt")
    return max(int(math.ceil(n - 1e-9)), 1)


def _parse_stages(data, dt, source) -> list:
    """The ``[[stages]]`` as `StageSpec` (a budget in time is converted to steps of ``dt``)."""
    from .integrators import PARTICLE_ROUTES

    raw_stages = data.get("stages", [{"name": "run", "max_time": 100.0}])
    if not raw_stages:
        raise SceneError(f"{source}: [[stages]] is empty. Fix: add at least one [[stages]] with max_time.")
    stages = []
    for i, st in enumerate(raw_stages, 1):
        where = f"[[stages]] #{i}"
        if not isinstance(st, dict):
            raise SceneError(f"{source}: {where} must be a table.")
        _unknown(st, _STAGE_KEYS, where, source)
        if ("max_time" in st) == ("max_steps" in st):
            raise SceneError(f"{source}: {where} needs exactly one of max_time (time units) or max_steps. "
                             f"Fix: e.g. max_time = 100.0")
        if "max_time" in st:
            mt = _number(st["max_time"], where, "max_time", source, positive=True)
            steps = _stage_steps(mt, dt, f"{source}: {where} max_time = {mt:g}")
        else:
            steps = _number(st["max_steps"], where, "max_steps", source, positive=True, integer=True)
            if steps > MAX_STAGE_STEPS:
                raise SceneError(f"{source}: {where} max_steps = {steps} is more than {MAX_STAGE_STEPS:.0e} steps "
                                 f"(scenes.MAX_STAGE_STEPS). Fix: a smaller budget")
        route = st.get("route")
        if route is not None:
            _choice(route, PARTICLE_ROUTES, where, "route", source)
        stages.append(StageSpec(name=str(st.get("name", f"stage {i}")), max_steps=steps, route=route))
    return stages


def _parse_particle(pt, i, n_stages, source) -> ParticleSpec:
    """One ``[[particles]]`` table (``i``: 0-based) as a `ParticleSpec`."""
    where = f"[[particles]] #{i + 1}"
    if not isinstance(pt, dict):
        raise SceneError(f"{source}: {where} must be a table.")
    _unknown(pt, _PARTICLE_KEYS, where, source)
    if "radius" not in pt:
        raise SceneError(f"{source}: {where} has no radius. Fix: add radius = 0.3 (in units of R_v).")
    kw: dict[str, Any] = {"radius": _number(pt["radius"], where, "radius", source, positive=True)}
    for k in ("u", "mobility", "gap"):
        if k in pt:
            kw[k] = _number(pt[k], where, k, source, nonneg=True)
    if "rho" in pt:
        kw["rho"] = _number(pt["rho"], where, "rho", source, positive=True)
    if "target" in pt:
        kw["target"] = _number(pt["target"], where, "target", source, lo=0.0, hi=1.0)
        if kw.get("u", 2.0) == 0.0:
            raise SceneError(f"{source}: {where} u = 0 with a target: the bias acts through the adhesion forces, "
                             f"scaled by 1 - k_chi (chi - chi*) / (4 pi U R_p^2), which U = u kappa_b / R_p^2 = 0 "
                             f"makes infinite. Fix: u > 0 (Table 1: 2), or drop target")
    kw["stage"] = _number(pt.get("stage", 1), where, "stage", source, positive=True, integer=True)
    if kw["stage"] > n_stages:
        raise SceneError(f"{source}: {where} stage = {kw['stage']} but there are {n_stages} stages. "
                         f"Fix: add a [[stages]] table or lower stage.")
    if ("site" in pt) == ("position" in pt):
        raise SceneError(f"{source}: {where} needs exactly one of site (one of {', '.join(SITES)}) or "
                         f"position = [x, y, z].")
    if "site" in pt:
        kw["site"] = _choice(pt["site"], SITES, where, "site", source)
    else:
        kw["position"] = _vec3(pt["position"], where, "position", source)
    if "side" in pt:
        kw["side"] = _choice(pt["side"], ("outside", "inside"), where, "side", source)
        if kw.get("site") in ("outside", "inside") and kw["side"] != kw["site"]:
            raise SceneError(f"{source}: {where} site = {kw['site']!r} contradicts side = {kw['side']!r}. "
                             f"Fix: drop side.")
    if "azimuth" in pt:
        kw["azimuth"] = _number(pt["azimuth"], where, "azimuth", source)
    if "direction" in pt:
        d = _vec3(pt["direction"], where, "direction", source)
        if np.linalg.norm(d) == 0:
            raise SceneError(f"{source}: {where} direction = [0, 0, 0] has no direction.")
        kw["direction"] = d
    if kw.get("site") in ("outside", "inside") and "direction" not in kw:
        raise SceneError(f"{source}: {where} site = {kw['site']!r} needs direction = [x, y, z] "
                         f"(the ray from the vesicle's centre to the contact point).")
    kw["name"] = str(pt.get("name", f"particle {i + 1}"))
    return ParticleSpec(**kw)


def _check_protocol(particles, raw_particles, frame, n_stages, source) -> None:
    """The particles against the frame and the stages: no mobility in the body frame, and in
    each stage a bias target on every active particle or on none."""
    if frame == "body" and any(p.mobility > 0 and "mobility" in pt for p, pt in zip(particles, raw_particles)):
        raise SceneError(f"{source}: [dynamics] frame = 'body' holds every particle fixed, but a particle "
                         f"sets a mobility. Fix: use frame = 'space' or drop mobility.")
    for k in range(1, n_stages + 1):
        has = [p.target is not None for p in particles if p.stage <= k]
        if any(has) and not all(has):
            raise SceneError(f"{source}: in stage {k} some particles have a bias target and some not. "
                             f"Fix: give every particle of the scene a target, or none.")


def _check_sizes(particles, vesicle_radius: float, source, what: str) -> None:
    """Every particle smaller than the vesicle (as ``jaxvesicle landscape`` asks R_p < 1)."""
    for i, p in enumerate(particles):
        if p.radius >= vesicle_radius:
            raise SceneError(f"{source}: [[particles]] #{i + 1} radius = {p.radius:g} is not smaller than the vesicle "
                             f"({what} {vesicle_radius:.4g}): a vesicle of area 4 pi R_v^2 can wrap at most "
                             f"(R_v / R_p)^2 of it. Fix: radius < {vesicle_radius:.4g} (Table 1: 0.2-0.4 R_v)")


def _check_scene_dt(ves, mem, dyn, stages, mean_edge: float, source) -> None:
    """`checks.check_dt` of every route the scene runs with its dt: the stages' and, when the
    vesicle is first relaxed to a reduced volume, its prepare_route's."""
    from .checks import check_dt

    routes = {st.route or dyn["route"]: "[dynamics] dt" for st in stages}
    if ves["reduced_volume"] < 1.0:
        routes.setdefault(ves["prepare_route"], "[dynamics] dt (the [vesicle] prepare_route's)")
    for route, name in routes.items():
        try:
            check_dt(dyn["dt"], route=route, mean_edge=mean_edge, kappa_b=mem["kappa_b"], gamma=dyn["gamma"],
                     name=name)
        except ValueError as err:
            raise SceneError(f"{source}: {err}") from None


def _parse_output(data, source) -> dict:
    """The ``[output]`` table: snapshot times and PNG renderings."""
    out, _ = _table(data, "output", _OUTPUT, source)
    if out["snapshot_every"] is not None:
        out["snapshot_every"] = _number(out["snapshot_every"], "[output]", "snapshot_every", source,
                                        positive=True)
    if not isinstance(out["snapshot_times"], list):
        raise SceneError(f"{source}: [output] snapshot_times must be a list of times, e.g. [0.0, 50.0].")
    out["snapshot_times"] = [_number(t, "[output]", "snapshot_times", source, nonneg=True)
                             for t in out["snapshot_times"]]
    for key in ("png", "equilibrium"):
        if not isinstance(out[key], bool):
            raise SceneError(f"{source}: [output] {key} must be true or false.")
    out["equilibrium_max_steps"] = _number(out["equilibrium_max_steps"], "[output]", "equilibrium_max_steps",
                                           source, positive=True, integer=True)
    return out


def parse_scene(data: dict, source: str = "<scene>") -> Scene:
    """Validate a scene dict (the parsed TOML) into a `Scene`, one table at a time.

    Raises:
      SceneError: naming ``source``, the offending key and the fix.
    """
    if not data:
        raise SceneError(f"{source}: the scene is empty (no keys, no tables). Fix: start from a shipped scene: "
                         f"`jaxvesicle scenes` lists them, e.g. copy {SCENE_DIR / 'biconcave-sequential.toml'}")
    _unknown(data, _TOP_KEYS, "the top level", source)
    for k, typ in _TOP_KEYS.items():
        if k in data and not isinstance(data[k], typ):
            form = {dict: f"a table [{k}]", list: f"an array of tables [[{k}]]", str: "a string"}[typ]
            raise SceneError(f"{source}: {k!r} must be {form}.")
    ves = _parse_vesicle(data, source)
    mem = _parse_membrane(data, ves["reduced_volume"], source)
    dyn = _parse_dynamics(data, source)
    stages = _parse_stages(data, dyn["dt"], source)
    raw_particles = data.get("particles", [])
    particles = [_parse_particle(pt, i, len(stages), source) for i, pt in enumerate(raw_particles)]
    _check_protocol(particles, raw_particles, dyn["frame"], len(stages), source)
    if ves["mesh"] is None:  # a mesh vesicle's size and edge are checked once it is read
        _check_sizes(particles, ves["radius"], source, "[vesicle] radius")
        _check_scene_dt(ves, mem, dyn, stages, icosphere_mean_edge(ves["level"], ves["radius"]), source)
    out = _parse_output(data, source)
    if "name" in data:  # it becomes the default output folder runs/<name>: never a path
        try:
            name = check_folder_name(data["name"], f"{source}: name")
        except RunFolderError as err:
            raise SceneError(str(err)) from None
    else:
        name = safe_folder_name(pathlib.Path(source).stem, default="scene")
    return Scene(name=name, description=str(data.get("description", "")),
                 source=str(source), vesicle=ves, membrane=mem, dynamics=dyn, particles=tuple(particles),
                 stages=tuple(stages), output=out)


def shipped_scenes() -> dict:
    """``{name: description}`` of the scene files shipped with the package."""
    out = {}
    for p in sorted(SCENE_DIR.glob("*.toml")):
        with open(p, "rb") as fh:
            out[p.stem] = tomllib.load(fh).get("description", "")
    return out


MAX_SCENE_BYTES = 1 << 20
"""The largest scene file read (1 MiB; the shipped ones are about 1-2 kB): a larger file, or one
that is not a regular file (a folder, a device), is refused before it is read."""


def scene_path(name_or_path) -> pathlib.Path:
    """A scene file: an existing path, or the name of a shipped scene."""
    try:
        p = pathlib.Path(name_or_path)
        found = p if p.exists() else SCENE_DIR / f"{name_or_path}.toml"
        exists = found.exists()
    except (ValueError, OSError) as err:  # a NUL byte, a name too long
        raise SceneError(f"{name_or_path!r} is not a usable file name ({err}).") from None
    if exists:
        if found.is_dir():
            raise SceneError(f"{found}: a folder, not a scene file. Fix: name the .toml file in it")
        if not found.is_file():
            raise SceneError(f"{found}: not a regular file, so it is not read as a scene")
        return found
    names = list(shipped_scenes())
    close = difflib.get_close_matches(str(name_or_path), names, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise SceneError(f"{name_or_path!r} is neither a scene file nor a shipped scene.{hint} "
                     f"Shipped scenes: {', '.join(names)} (`jaxvesicle scenes` lists them).")


def load_scene(name_or_path) -> Scene:
    """Read and validate a scene file (or a shipped scene by name).

    Raises:
      SceneError: no such file or shipped scene, a folder, a file above `MAX_SCENE_BYTES`, not
        UTF-8, not TOML, or a scene that `parse_scene` refuses; naming the file and the fix.
    """
    path = scene_path(name_or_path)
    size = path.stat().st_size
    if size > MAX_SCENE_BYTES:
        raise SceneError(f"{path}: {size:,} bytes is larger than a scene file can be ({MAX_SCENE_BYTES:,}: "
                         f"scenes.MAX_SCENE_BYTES), so it is not read. Fix: name the scene's .toml file")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SceneError(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}), so not a "
                         f"TOML scene. Fix: save it as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{path}: not valid TOML: {err}. Fix the syntax at that line.") from None
    except RecursionError:
        raise SceneError(f"{path}: its arrays or tables are nested too deeply to be a scene") from None
    return parse_scene(data, str(path))


# --------------------------------------------------------------------------
# sites


def site_center(x, faces, spec: ParticleSpec, *, source="<scene>", where="") -> np.ndarray:
    """The centre ``(3,)`` of the particle ``spec`` placed at its site on the membrane ``x (V, 3)``.

    `host_geometry.site_center` with the spec's radius, side, gap, azimuth and
    direction, and the membrane's `geometry.vertex_normals`.

    Raises:
      SceneError: the ray does not cross the membrane, or no such placement exists.
    """
    x = np.asarray(x, np.float64)
    faces = np.asarray(faces)
    try:
        return host_site_center(x, faces, spec.site, spec.radius, normals=np.asarray(vertex_normals(x, faces)),
                                side=spec.side, gap=spec.gap, azimuth=spec.azimuth, direction=spec.direction)
    except ValueError as err:
        raise SceneError(f"{source}: {where} {err}. Fix: use position = [x, y, z].") from None


def _check_particle(x, faces, center, spec: ParticleSpec, source, where):
    """`checks.check_particles` of one placed particle, its errors naming the scene file."""
    import warnings

    from .checks import ParticleWarning, check_particles

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ParticleWarning)
        try:
            check_particles(x, faces, np.asarray(center)[None], [spec.radius], spec.rho, where="")
        except ValueError as err:
            raise SceneError(f"{source}: {where}: {err}. Fix the particle's site/position or radius.") from None
    for w in caught:
        warnings.warn(f"{source}: {where}: {w.message}", ParticleWarning, stacklevel=3)


# --------------------------------------------------------------------------
# the model of one stage


def stage_terms(scene: Scene, stage: int) -> D.Terms:
    """The static `dynamics.Terms` a stage compiles: only the terms it uses.

    No volume term when kappa_v = 0, no adhesion without particles, no
    excluded volume with fewer than two particles, no bias without targets.
    """
    active = [p for p in scene.particles if p.stage <= stage]
    P = len(active)
    return D.Terms(bending=True, area=True, volume=scene.membrane["kappa_v"] > 0, n_particles=P,
                   bias=P > 0 and all(p.target is not None for p in active),
                   excluded_volume=P >= 2 and scene.dynamics["k_ev"] > 0,
                   frame=scene.dynamics["frame"], force_mode=scene.dynamics["force_mode"])


def _stage_params(scene: Scene, stage: int, A0: float, V0: float, dtype) -> D.Params:
    active = [p for p in scene.particles if p.stage <= stage]
    m, dyn = scene.membrane, scene.dynamics
    kw = {}
    if active:
        kw = dict(radius=[p.radius for p in active], u=[p.u for p in active], rho=[p.rho for p in active],
                  mobility=[p.mobility for p in active],
                  chi_target=[p.target if p.target is not None else 0.5 for p in active])
    return D.make_params(kappa_b=m["kappa_b"], H0=m["H0"], kappa_G=m["kappa_G"], kappa_a=m["kappa_a"],
                         A0=A0, kappa_v=m["kappa_v"], V0=V0, gamma=dyn["gamma"], dt=dyn["dt"],
                         k_chi=dyn["k_chi"], k_ev=dyn["k_ev"], dtype=dtype, **kw)


def _prepare_vesicle(scene: Scene, dtype, progress=None):
    """The membrane before any particle: ``(x, faces, A0, V0, info)``."""
    from . import driver
    from .mesh import icosphere, load

    ves, mem = scene.vesicle, scene.membrane
    if ves["mesh"] is not None:
        m = load(ves["mesh"])
        x0, f0 = np.asarray(m.vertices, np.float64), np.asarray(m.faces)
    else:
        m = icosphere(ves["level"], ves["radius"])
        x0, f0 = np.asarray(m.vertices, np.float64), np.asarray(m.faces)
    area = float(total_area(x0, f0))
    if ves["mesh"] is not None:  # an icosphere's were checked when the scene was read
        from .mesh import edges_of

        e = edges_of(f0)
        _check_sizes(scene.particles, math.sqrt(area / (4.0 * math.pi)), scene.source,
                     f"[vesicle] mesh, of area {area:.4g}: R_v")
        _check_scene_dt(ves, mem, scene.dynamics, scene.stages,
                        float(np.mean(np.linalg.norm(x0[e[:, 0]] - x0[e[:, 1]], axis=1))), scene.source)
    A0 = mem["A0"] if mem["A0"] is not None else (4.0 * np.pi * ves["radius"] ** 2 if ves["mesh"] is None
                                                  else area)
    v = ves["reduced_volume"]
    info = {"prepared": False}
    if v < 1.0:
        start = ves["start"] if ves["mesh"] is None else m
        res = driver.reduced_volume_vesicle(
            v, level=ves["level"] if ves["level"] is not None else 3, start=start, kappa_b=mem["kappa_b"],
            kappa_a=mem["kappa_a"], kappa_v=mem["kappa_v"], A0=A0, route=ves["prepare_route"],
            force_mode=scene.dynamics["force_mode"], dt=scene.dynamics["dt"],
            max_steps=ves["prepare_max_steps"], dtype=dtype, callback=progress)
        x0, f0 = np.asarray(res.state.x, np.float64), np.asarray(res.faces)
        info = {"prepared": True, "converged": res.converged, "steps": res.last["step"],
                "reduced_volume": res.last["reduced_volume"], "E_bending_norm":
                res.last["E_bending"] / float(E.energy_norm(mem["kappa_b"]))}
        V0 = mem["V0"] if mem["V0"] is not None else driver.volume_for_reduced_volume(v, A0)
    else:
        V0 = mem["V0"] if mem["V0"] is not None else float(enclosed_volume(x0, f0))
    return x0, f0, float(A0), float(V0), info


# --------------------------------------------------------------------------
# running a scene


def _timeseries_columns(P):
    cols = TIMESERIES_BASE_COLUMNS + [f"chi_{i}" for i in range(P)]
    if P == 2:
        cols.append("distance")
    return cols + _ENERGY_COLUMNS + _TAIL_COLUMNS


def _ts_row(row, stage, active_idx, P_total, norm):
    out = {"time": row["time"], "step": row["step"], "stage": stage, "block": row["block"]}
    for i in range(P_total):
        out[f"chi_{i}"] = math.nan  # not yet in the scene (an empty cell in the CSV)
    for j, i in enumerate(active_idx):
        out[f"chi_{i}"] = row[f"chi_{j}"]
    if P_total == 2:
        out["distance"] = row.get("distance", math.nan)
    for k in _ENERGY_COLUMNS[:7]:
        out[k] = row[k]
    out["E_bending_norm"] = row["E_bending"] / norm
    out["E_total_norm"] = row["E_total"] / norm
    for k in _TAIL_COLUMNS:
        out[k] = row[k]
    return out


class _SceneRun:
    """One scene run's host record: the trajectory frames, the snapshot schedule, the time series,
    the particles placed so far and ``run.h5`` (every write through `io.write_run`)."""

    FRAME_KEYS = ("x", "faces", "centers", "time", "step", "stage")

    def __init__(self, scene: Scene, out: str, ck: dict | None, ts_rows: list):
        self.scene, self.out, self.ts_rows = scene, out, ts_rows
        self.h5 = os.path.join(out, "run.h5")
        self.meta = {"job": "scene", "scene": scene.to_dict(), "dtype": scene.dynamics["dtype"]}
        self.frames: dict = {k: [] for k in self.FRAME_KEYS}
        self.snap_times = sorted(scene.output["snapshot_times"])
        self.every = scene.output["snapshot_every"]
        P = len(scene.particles)
        if ck:
            self.x0, self.f0 = ck["vesicle_x"], ck["vesicle_faces"]
            self.A0, self.V0 = float(ck["A0"]), float(ck["V0"])
            self.prep = json.loads(str(ck["prep_info"]))
            self.centers = np.asarray(ck["centers_all"], np.float64).copy()
            self.placed = np.asarray(ck["placed"], bool).copy()
            self.stage_status = [str(s) for s in json.loads(str(ck["stage_status"]))]
            for k in self.FRAME_KEYS:
                if f"traj_{k}" in ck:
                    self.frames[k] = list(np.asarray(ck[f"traj_{k}"]))
            self.next_snap = float(ck["next_snap"])
        else:
            self.centers, self.placed = np.full((P, 3), np.nan), np.zeros(P, bool)
            self.stage_status, self.next_snap = [], 0.0

    def want_snapshot(self, t_now, t_prev) -> bool:
        hit = any(t_prev < t <= t_now for t in self.snap_times)
        if self.every is not None and t_now >= self.next_snap + self.every - 1e-9:
            self.next_snap = self.every * math.floor((t_now + 1e-9) / self.every)
            hit = True
        return hit

    def add_frame(self, x, faces, centers, t, step, stage):
        for k, v in zip(self.FRAME_KEYS, (np.array(x, np.float64), np.array(faces, np.int32),
                                          np.array(centers, np.float64), float(t), int(step), int(stage))):
            self.frames[k].append(v)  # copies: the live arrays change later

    def save(self, extra: dict):
        from . import io

        arrays = {"vesicle_x": self.x0, "vesicle_faces": self.f0, "A0": np.asarray(self.A0),
                  "V0": np.asarray(self.V0), "prep_info": np.asarray(json.dumps(self.prep)),
                  "centers_all": self.centers, "placed": self.placed,
                  "stage_status": np.asarray(json.dumps(self.stage_status)), "next_snap": np.asarray(self.next_snap)}
        for k, v in self.frames.items():
            if v:
                arrays[f"traj_{k}"] = np.stack([np.asarray(a) for a in v])
        arrays.update(extra)
        io.write_run(self.h5, self.meta, arrays, self.ts_rows)

    def place_particles(self, k, active_idx, x, faces):
        """Put the particles that enter at stage ``k`` on their sites (checked against the others)."""
        scene = self.scene
        for i in [i for i in active_idx if not self.placed[i]]:
            p = scene.particles[i]
            where = f"[[particles]] #{i + 1} ({p.name})"
            c = (np.asarray(p.position, np.float64) if p.position is not None
                 else site_center(x, faces, p, source=scene.source, where=where))
            _check_particle(x, faces, c, p, scene.source, where)
            for j in active_idx:
                if self.placed[j]:
                    dd = np.linalg.norm(c - self.centers[j])
                    if dd < 0.999 * (p.radius + scene.particles[j].radius):
                        raise SceneError(f"{scene.source}: {where} overlaps particle #{j + 1} (centre distance "
                                         f"{dd:.3g} < sum of radii). Fix: place them apart.")
            self.centers[i], self.placed[i] = c, True

    def stage_checkpoint(self, d, k, active_idx, budget, last_t):
        """Record the loop's checkpoint ``d`` (`driver.relax`, W = 1) of stage ``k``."""
        t_now = float(d["time"][0])
        cen_now = self.centers.copy()
        cen_now[active_idx] = np.asarray(d["centers"][0])
        if self.want_snapshot(t_now, last_t[0]):
            self.add_frame(d["x"][0], d["faces"][0], cen_now, t_now, int(d["step"][0]), k)
        last_t[0] = t_now
        extra = {f"relax_{kk}": np.asarray(v) for kk, v in d.items() if kk != "history"}
        extra["relax_history"] = np.asarray(json.dumps(d["history"]))
        extra.update(stage=np.asarray(k), stage_done=np.asarray(False), stage_budget=np.asarray(budget),
                     x=np.asarray(d["x"][0]), faces=np.asarray(d["faces"][0]), step=np.asarray(d["step"][0]),
                     time=np.asarray(d["time"][0]))
        self.save(extra)


def _stage_status(err, scene, active_idx) -> WindowStatus:
    """The status of a stage that raised `driver.DivergenceError`: diverged, or stopped when two
    particles squeezed the membrane between them to nothing."""
    touching = touching_pair(np.asarray(err.state.centers), [scene.particles[i] for i in active_idx])
    if touching is None:
        return WindowStatus(Status.DIVERGED, str(err))
    (a, b), dist, lim = touching
    return WindowStatus(Status.STOPPED, f"particles {active_idx[a] + 1} and {active_idx[b] + 1} in contact through "
                                        f"the membrane (distance {dist:.4f} < {lim:.4f}): the membrane between "
                                        f"them is squeezed to nothing, where the paper expects fusion; the model "
                                        f"cannot go on ({err})")


def _run_stage(rec: _SceneRun, k, x, faces, step0, time0, dtype, relax_ck, stage_budget, progress):
    """Stage ``k`` of the scene's protocol through `driver.relax`; returns ``(WindowStatus, state, faces)``."""
    import jax.numpy as jnp

    from . import driver

    scene, dyn = rec.scene, rec.scene.dynamics
    spec = scene.stages[k - 1]
    active_idx = [i for i, p in enumerate(scene.particles) if p.stage <= k]
    rec.place_particles(k, active_idx, x, faces)
    terms = stage_terms(scene, k)
    params = _stage_params(scene, k, rec.A0, rec.V0, dtype)
    cen = rec.centers[active_idx] if active_idx else np.zeros((0, 3))
    state = D.State(x=jnp.asarray(x, dtype), centers=jnp.asarray(cen, dtype),
                    step=jnp.asarray(step0, jnp.int64), time=jnp.asarray(time0, dtype))
    if relax_ck is None:
        rec.add_frame(x, faces, rec.centers, time0, step0, k)
    budget = step0 + spec.max_steps if relax_ck is None else stage_budget
    norm = float(E.energy_norm(scene.membrane["kappa_b"]))
    last_t = [time0]

    def callback(row):
        rec.ts_rows.append(_ts_row(row, k, active_idx, len(scene.particles), norm))
        if progress is not None:
            progress({**row, "stage": k, "stage_name": spec.name, "E_bending_norm": row["E_bending"] / norm})

    try:
        res = driver.relax(state, faces, params, terms, block_steps=dyn["block_steps"], max_steps=budget,
                           remesh_every=dyn["remesh_every"],
                           f_tol=dyn["f_tol"] if dyn["f_tol"] is not None else driver.DEFAULT_F_TOL,
                           e_tol=dyn["e_tol"], route=spec.route or dyn["route"],
                           bias_ramp=dyn["bias_ramp"] if terms.bias else None, callback=callback,
                           checkpoint=lambda d: rec.stage_checkpoint(d, k, active_idx, budget, last_t),
                           resume=relax_ck)
        status, st, faces_new = res.status, res.state, res.faces
    except driver.DivergenceError as err:
        status, st, faces_new = _stage_status(err, scene, active_idx), err.state, err.faces
    rec.centers[active_idx] = np.asarray(st.centers)
    return status, st, faces_new


def _save_vtu(rec: _SceneRun, name: str, x, faces, centers, stage: int, dtype, *, terms=None,
              field_data=None) -> bool:
    """``name.vtu`` (`paraview.save_membrane` with stage ``stage``'s model, or ``terms`` in its
    place; stage 0: the membrane alone) and ``name_particles.vtu``; True if the latter was written."""
    from . import paraview

    scene = rec.scene
    active = [i for i, p in enumerate(scene.particles) if p.stage <= stage]
    model = (_stage_params(scene, stage, rec.A0, rec.V0, dtype), terms or stage_terms(scene, stage))
    radii, rho = [p.radius for p in scene.particles], [p.rho for p in scene.particles]
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    base = os.path.join(rec.out, name)
    paraview.save_membrane(base + ".vtu", x, faces, model=model, centers=c, radii=radii, rho=rho, active=active,
                           field_data=field_data)
    return paraview.save_particles(base + "_particles.vtu", c, radii, field_data=field_data)


def _write_outputs(rec: _SceneRun, x, faces, dtype):
    """timeseries.csv (+ timeseries.json), final.vtu and the snapshots (VTU, and PNG when ``[output]
    png``) with their particle files and the collections ``snapshots.pvd`` / ``snapshots_particles.pvd``
    (time: each snapshot's time)."""
    from . import io, paraview, sidecar

    blank = lambda v: "" if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    columns = _timeseries_columns(len(rec.scene.particles))
    csv_path = os.path.join(rec.out, "timeseries.csv")
    io.write_csv(csv_path, [{kk: blank(v) for kk, v in r.items()} for r in rec.ts_rows], columns)
    sidecar.write_sidecar(csv_path, job="scene", columns=columns,
                          parameters={"scene": rec.scene.to_dict(), "A0": rec.A0, "V0": rec.V0,
                                      "prepared_vesicle": rec.prep})
    fr = rec.frames
    end = {"time": fr["time"][-1], "step": fr["step"][-1]} if fr["time"] else None  # the last frame: the end
    _save_vtu(rec, "final", x, faces, rec.centers, max(len(rec.stage_status), 1), dtype, field_data=end)
    meshes, particles = [], []
    for j in range(len(fr["time"])):
        name = f"snapshots/snap_{j:04d}"
        fd = {"time": fr["time"][j], "step": fr["step"][j], "stage": fr["stage"][j]}
        if _save_vtu(rec, name, fr["x"][j], fr["faces"][j], fr["centers"][j], int(fr["stage"][j]), dtype,
                     field_data=fd):
            particles.append((fr["time"][j], name + "_particles.vtu"))
        meshes.append((fr["time"][j], name + ".vtu"))
    paraview.write_pvd(os.path.join(rec.out, "snapshots.pvd"), meshes)
    if particles:
        paraview.write_pvd(os.path.join(rec.out, "snapshots_particles.pvd"), particles)
    if rec.scene.output["png"]:
        _render_pngs(rec.scene, rec.frames, os.path.join(rec.out, "snapshots"))


def _summary(rec: _SceneRun, step0, time0, wall) -> dict:
    scene, P_total = rec.scene, len(rec.scene.particles)
    last = rec.ts_rows[-1] if rec.ts_rows else None
    chi = [None] * P_total
    if last is not None:
        for i in range(P_total):
            c = float(last.get(f"chi_{i}", math.nan))
            chi[i] = None if math.isnan(c) else c
    distance = (float(np.linalg.norm(rec.centers[0] - rec.centers[1]))
                if P_total == 2 and rec.placed.all() else None)
    ss = rec.stage_status
    return {
        "scene": scene.name, "chi": chi, "distance": distance,
        "E_bending_norm": last["E_bending_norm"] if last else None,
        "E_total_norm": last["E_total_norm"] if last else None,
        "reduced_volume": last["reduced_volume"] if last else None,
        "converged": len(ss) == len(scene.stages) and all(WindowStatus.parse(s).converged for s in ss),
        "stages": [{"name": s.name, "status": ss[i] if i < len(ss) else "not run"}
                   for i, s in enumerate(scene.stages)],
        "steps": step0, "time": time0, "centers": rec.centers.tolist(),
        "energies": {kk: last[kk] for kk in _ENERGY_COLUMNS} if last else None,
        "level": scene.vesicle["level"], "dtype": scene.dynamics["dtype"], "route": scene.dynamics["route"],
        "prepared_vesicle": rec.prep, "snapshots": len(rec.frames["time"]), "wall_time_s": wall,
    }


EQUILIBRIUM_KEYS = ("status", "steps", "chi", "distance", "E_total_norm", "E_bending_norm",
                    "max_normal_force_density", "wall_s")
"""Keys of ``summary["equilibrium"]`` (`equilibrium_check`)."""


def equilibrium_terms(scene: Scene) -> D.Terms:
    """The `dynamics.Terms` of `equilibrium_check`: the last stage's terms in the body frame with the
    equilibrium preset's discretisation (`umbrella.PRESETS` ``"equilibrium"``)."""
    from .umbrella import PRESETS

    pr = PRESETS["equilibrium"]
    return dataclasses.replace(stage_terms(scene, len(scene.stages)), frame="body", adhesion_rule=pr.adhesion_rule,
                               normal_forces=pr.normal_forces, force_mode=pr.force_mode)


def equilibrium_check(scene: Scene, x, faces, centers, A0: float, V0: float, *, dtype=None,
                      max_steps: int = 20_000, progress: Callable[[dict], None] | None = None):
    """The scene's end state relaxed in the equilibrium mode, with the particles held where they are.

    The last stage's model (its terms, moduli, particles and bias) with the equilibrium
    preset's discretisation (`umbrella.PRESETS` ``"equilibrium"``: forces projected on the
    vertex normals, the Morse adhesion and chi by the 4-point triangle rule, the exact
    gradient, FIRE and the equilibrium test: max |f.n|/A_i < 1e-3 and the energy before each
    remesh flat to 1e-4 over two remesh cycles), in the body frame: the particles stay at the
    scene's final positions, so the result is the membrane's equilibrium around them, the
    state the scene's time series was heading to if the particles had stopped.

    Args:
      x ``(V, 3)``, faces ``(F, 3)``: the final membrane; centers ``(P, 3)``: every particle's
        centre (all stages have run); A0, V0: the scene's reference area and volume.
      max_steps: the step budget of the relaxation.

    Returns:
      ``(summary, x, faces)``: ``summary`` has `EQUILIBRIUM_KEYS` (``status`` a
      `engine.WindowStatus` string: ``converged`` only when the test passed; ``chi`` and the
      energies by the quadrature rule; ``distance`` between two particles, else None),
      ``x, faces`` the relaxed membrane (the last good state if it diverged).
    """
    import jax.numpy as jnp

    from . import driver
    from .umbrella import PRESETS

    pr, k = PRESETS["equilibrium"], len(scene.stages)
    dtype = jnp.float64 if dtype is None else dtype
    terms = equilibrium_terms(scene)
    params = _stage_params(scene, k, A0, V0, dtype)
    state = D.State(x=jnp.asarray(x, dtype), centers=jnp.asarray(np.asarray(centers).reshape(-1, 3), dtype),
                    step=jnp.asarray(0, jnp.int64), time=jnp.asarray(0.0, dtype))
    norm = float(E.energy_norm(scene.membrane["kappa_b"]))
    t0 = _time.perf_counter()
    cb = None if progress is None else (lambda row: progress({**row, "stage": k + 1, "stage_name": "equilibrium",
                                                              "E_bending_norm": row["E_bending"] / norm}))
    try:
        res = driver.relax(state, faces, params, terms, block_steps=scene.dynamics["block_steps"],
                           max_steps=max_steps, remesh_every=pr.remesh_blocks(len(faces)), f_tol=pr.f_tol, test=pr.test,
                           route=pr.route, callback=cb)
        status, st, faces_new, last = res.status, res.state, res.faces, res.last
    except driver.DivergenceError as err:
        status, st, faces_new = WindowStatus(Status.DIVERGED, str(err)), err.state, err.faces
        last = err.history[-1] if err.history else None
    c = np.asarray(st.centers)
    summary = {
        "status": str(status), "steps": int(st.step),
        "chi": [float(last[f"chi_{i}"]) for i in range(len(c))] if last else None,
        "distance": float(np.linalg.norm(c[0] - c[1])) if len(c) == 2 else None,
        "E_total_norm": float(last["E_total"]) / norm if last else None,
        "E_bending_norm": float(last["E_bending"]) / norm if last else None,
        "max_normal_force_density": float(last["max_normal_force_density"]) if last else None,
        "wall_s": _time.perf_counter() - t0,
    }
    return summary, np.asarray(st.x, np.float64), np.asarray(faces_new)


RESUME_KEYS = ("vesicle_x", "vesicle_faces", "A0", "V0", "prep_info", "centers_all", "placed", "stage_status",
               "next_snap", "stage", "stage_done", "stage_budget", "x", "faces", "step", "time")
"""The state datasets of run.h5 a scene resumes from (`io.check_resume` ``required``)."""


def run_scene(scene: Scene | str, out: str, *, resume: bool = False, level: int | None = None,
              progress: Callable[[dict], None] | None = None, equilibrium: bool | None = None,
              overwrite: bool = False) -> dict:
    """Run a scene into the folder ``out``; returns the summary (also ``summary.json``).

    Writes ``timeseries.csv`` (one row per block: see `TIMESERIES_BASE_COLUMNS`),
    ``snapshots/snap_NNNN.vtu`` (and ``.png`` when ``[output] png``) at the
    start of each stage, at the snapshot times and at the end,
    ``vesicle.vtu`` (the membrane before any particle), ``final.vtu``,
    ``run.h5`` (parameters, history, trajectory frames and a checkpoint after
    every block) and ``summary.json``. Each stage is one `driver.relax` (the host loop of
    `engine`) with the stage's terms, particles and budget.

    Args:
      scene: a `Scene`, a scene file or a shipped scene's name.
      resume: continue from ``out/run.h5`` (the scene stored there is used);
        gives the same result as an uninterrupted run.
      level: override the icosphere level of the scene (with ``resume``: must be the stored one).
      progress: called with each history row (plus ``stage`` and ``stage_name``).
      equilibrium: relax the end state in the equilibrium mode (`equilibrium_check`, written
        to ``equilibrium.vtu`` and ``summary["equilibrium"]``) when no stage diverged and every
        stage ran, or the run stopped with two particles in contact (its end state, the
        particles held in contact, is checked); None: the scene's ``[output] equilibrium``
        (default true). Not checkpointed:
        a resumed run that had finished its stages runs it again from the same end state.

    Summary keys: ``chi`` (one per particle, file order), ``distance`` (two
    particles, else null), ``E_bending_norm``, ``E_total_norm``,
    ``reduced_volume``, ``converged`` (every stage converged), ``stages``
    (per stage: name, status, steps, time), energies, ``centers``, ``level``,
    ``equilibrium`` (`EQUILIBRIUM_KEYS`, or None when not run).

    The folder is opened with `runfolder.run_folder`: a fresh run into a folder that holds a
    run is refused unless ``overwrite`` (the earlier run's files are then removed), and the
    folder is locked while the scene runs. On resume, run.h5 is verified (`io.check_resume`:
    checksums, schema, job, the datasets of `RESUME_KEYS`, shapes that fit together); a
    ``scene`` given with ``resume`` must name the stored one. Else `io.RunFileError`.
    """
    with run_folder(out, resume=resume, overwrite=overwrite) as out:
        return _run_scene(scene, out, resume, level, progress, equilibrium)


def _check_stored_scene(h5, ck: dict, scene: Scene, given) -> None:
    """Refuse a resume whose stored arrays do not fit together or the scene stored beside them,
    or whose call names another scene."""
    from . import io

    if given is not None:
        name = given.name if isinstance(given, Scene) else load_scene(given).name
        if name != scene.name:
            raise io.RunFileError(f"--resume: {h5} holds the scene {scene.name!r}, this call names {name!r}. Fix: "
                                  f"give the --out folder of a {name!r} run, or resume with the scene it holds")
    P = len(scene.particles)
    x, faces = np.asarray(ck["x"]), np.asarray(ck["faces"])
    problems = []
    if x.ndim != 2 or x.shape[1] != 3:
        problems.append(f"state/x has shape {x.shape}, not (V, 3)")
    elif faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu" or (
            faces.size and not 0 <= faces.min() <= faces.max() < x.shape[0]):
        problems.append(f"state/faces (shape {faces.shape}) does not index the {x.shape[0]} vertices of state/x")
    if np.shape(ck["centers_all"]) != (P, 3):
        problems.append(f"state/centers_all has shape {np.shape(ck['centers_all'])}, the scene has {P} particles")
    if not 1 <= int(ck["stage"]) <= len(scene.stages):
        problems.append(f"state/stage = {int(ck['stage'])} is not a stage of the scene's {len(scene.stages)}")
    if problems:
        raise io.RunFileError(f"--resume: {h5}: {problems[0]}: the file does not fit the scene stored in it. "
                              f"{io.RESUME_FIX}")


def _run_scene(scene, out, resume, level, progress, equilibrium) -> dict:
    import jax.numpy as jnp

    from . import io

    os.makedirs(os.path.join(out, "snapshots"), exist_ok=True)
    h5 = os.path.join(out, "run.h5")
    ck, ts_rows = {}, []
    if resume:
        meta = io.check_resume(h5, "scene", required=RESUME_KEYS)
        _, ck, ts_rows, _ = io.read_run(h5)
        given = scene
        scene = Scene.from_dict(meta["scene"])
        _check_stored_scene(h5, ck, scene, given)
        if level is not None and level != scene.vesicle["level"]:
            raise SceneError(f"--resume: run.h5 was written with level={scene.vesicle['level']}, this call asks "
                             f"level={level}. Fix: drop --level (a resumed run continues with the stored one)")
    else:
        scene = load_scene(scene) if not isinstance(scene, Scene) else scene
        scene = scene.with_level(level) if level is not None else scene
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[scene.dynamics["dtype"]]
    rec = _SceneRun(scene, out, ck, ts_rows)
    if resume:
        x, faces = np.asarray(ck["x"], np.float64), np.asarray(ck["faces"])
        step0, time0, start_stage = int(ck["step"]), float(ck["time"]), int(ck["stage"])
        relax_ck = {k[6:]: ck[k] for k in ck if k.startswith("relax_")} or None
        if relax_ck is not None:
            relax_ck["history"] = json.loads(str(ck["relax_history"]))
        if bool(ck["stage_done"]):
            start_stage, relax_ck = start_stage + 1, None
    else:
        rec.x0, rec.f0, rec.A0, rec.V0, rec.prep = _prepare_vesicle(scene, dtype)
        _save_vtu(rec, "vesicle", rec.x0, rec.f0, np.full((len(scene.particles), 3), np.nan), 0, dtype)
        x, faces, step0, time0, start_stage, relax_ck = rec.x0, rec.f0, 0, 0.0, 1, None
    t_wall = _time.perf_counter()
    for k in range(start_stage, len(scene.stages) + 1):
        status, st, faces = _run_stage(rec, k, x, faces, step0, time0, dtype, relax_ck,
                                       int(ck["stage_budget"]) if relax_ck is not None else None, progress)
        relax_ck = None
        x, faces = np.asarray(st.x, np.float64), np.asarray(faces)
        step0, time0 = int(st.step), float(st.time)
        rec.stage_status.append(str(status))
        rec.add_frame(x, faces, rec.centers, time0, step0, k)
        rec.save({"stage": np.asarray(k), "stage_done": np.asarray(True), "stage_budget": np.asarray(step0),
                  "x": x, "faces": faces, "step": np.asarray(step0), "time": np.asarray(time0)})
        if status.failed:
            break
    _write_outputs(rec, x, faces, dtype)
    summary = _summary(rec, step0, time0, _time.perf_counter() - t_wall)
    want = scene.output["equilibrium"] if equilibrium is None else bool(equilibrium)
    ran_all = equilibrium_check_applies(rec.stage_status, len(scene.stages))
    summary["equilibrium"] = None
    if want and ran_all and rec.placed.all():
        summary["equilibrium"], xe, fe = equilibrium_check(
            scene, x, faces, rec.centers, rec.A0, rec.V0, dtype=dtype,
            max_steps=scene.output["equilibrium_max_steps"], progress=progress)
        _save_vtu(rec, "equilibrium", xe, fe, rec.centers, len(scene.stages), dtype, terms=equilibrium_terms(scene))
    io.write_json(os.path.join(out, "summary.json"), summary)
    return summary


def equilibrium_check_applies(stage_statuses, n_stages: int) -> bool:
    """Whether a scene's end state gets its `equilibrium_check`: no stage diverged, and every one of
    the ``n_stages`` stages ran or the run stopped with two particles in contact (a stage's
    ``stopped`` status, `touching_pair`: the paper's aggregate; its end state, the last one before
    the membrane between them was squeezed to nothing, is checked with the particles held there).

    ``stage_statuses``: the status strings of the stages that ran, in order.
    """
    kinds = [WindowStatus.parse(str(s)).kind for s in stage_statuses]
    return Status.DIVERGED not in kinds and bool(kinds) and (
        len(kinds) == n_stages or kinds[-1] is Status.STOPPED)


def touching_pair(centers, specs):
    """``((i, j), distance, limit)`` of the closest pair of particles closer than the sum
    of their radii plus 4 rho (the membrane sandwiched between them), or None."""
    best = None
    for i in range(len(specs)):
        for j in range(i + 1, len(specs)):
            dist = float(np.linalg.norm(centers[i] - centers[j]))
            lim = specs[i].radius + specs[j].radius + 2.0 * (specs[i].rho + specs[j].rho)
            if dist < lim and (best is None or dist < best[1]):
                best = ((i, j), dist, lim)
    return best


def _render_pngs(scene, frames, snapdir):
    """PNG renderings of the trajectory frames (mean curvature, particles drawn)."""
    from . import plots

    if not hasattr(plots, "plot_mesh"):
        raise RuntimeError("jaxvesicle.plots.plot_mesh is missing: cannot render PNG snapshots "
                           "(set [output] png = false)")
    radii = np.array([p.radius for p in scene.particles])
    for j, t in enumerate(frames["time"]):
        c = np.asarray(frames["centers"][j])
        ok = np.all(np.isfinite(c), axis=1) if c.size else np.zeros(0, bool)
        plots.plot_mesh(frames["x"][j], frames["faces"][j], centers=c[ok], radii=radii[ok],
                        path=os.path.join(snapdir, f"snap_{j:04d}.png"),
                        title=f"{scene.name}: t = {t:.4g}, stage {frames['stage'][j]}")
