"""Host-side checks of a scene before anything compiles (numpy only).

`check_particles` looks at where spherical particles sit relative to a
closed membrane mesh and refuses starts that make no physical sense, with a
message that names the particle, the measured distance and the fix:

* **encloses**: every membrane vertex lies inside the particle;
* **overlap**: a membrane vertex lies deeper than ``overlap_tol`` inside the
  particle (default `OVERLAP_TOL_RHO` rho: the Morse repulsion there is
  ``U (e^4 - 2 e^2) ~ 40 U`` per area, far up the repulsive wall);
* **straddles**: the particle centre lies closer than half a radius to the
  membrane *surface* (the triangles, not only the vertices), i.e. the
  membrane cuts through the particle between vertices; this is what a mesh
  too coarse for a small particle gives;
* **too far** (a `ParticleWarning`, not an error): the nearest membrane
  vertex is farther than ``far_tol`` from the particle surface (default
  `FAR_RHO` rho). The Morse attraction acts on vertices and decays as
  ``exp(-d / rho)``; at 10 rho it is below 5e-5 of its range and no other force
  brings the membrane to the particle, so it will never wrap.

This module never imports jax and is never called from jitted code: the
scene loader, `umbrella.single_particle_windows` and `driver.relax` call it
on concrete arrays before the first block is traced.

The geometry these checks measure with (winding numbers, point-surface
distances, array checks) is `host_geometry`'s; this module holds the
thresholds and the messages. Lengths are in the units of the vertices
(R_v = 1 in the paper's scenes).
"""

from __future__ import annotations

import warnings

import numpy as np

from .host_geometry import check_faces, check_vertices, point_surface_distance, winding_number

__all__ = ["ParticleWarning", "MeshWarning", "check_particles", "check_mesh_defects", "mesh_defects",
           "check_run_options", "check_dt", "dt_limit", "icosphere_mean_edge",
           "EULER_DT_CONSTANT", "FIRE_DT_CONSTANT", "DT_FAR_FACTOR",
           "OVERLAP_TOL_RHO", "FAR_RHO", "STRADDLE_FRACTION", "SLIVER_DEG"]

OVERLAP_TOL_RHO = 2.0
"""Default overlap tolerance in units of rho: membrane vertices may start up
to ``2 rho`` inside a particle (a relaxed contact zone sits within ~rho of
d = 0; anything deeper is an overlapping start)."""

FAR_RHO = 10.0
"""Default distance (in units of rho) between the particle surface and the
nearest membrane vertex beyond which a `ParticleWarning` says the particle
will never wrap (the Morse attraction there is below ``e^-10 ~ 5e-5`` of its
range)."""

STRADDLE_FRACTION = 0.5
"""A particle centre closer than ``STRADDLE_FRACTION * R_p`` to the membrane
surface straddles the membrane (it is neither inside nor outside)."""


SLIVER_DEG = 1.0
"""A triangle whose smallest corner angle is below this many degrees is a sliver."""


class ParticleWarning(UserWarning):
    """A particle placement that runs but cannot give the intended physics
    (e.g. a particle so far from the membrane that it will never wrap)."""


class MeshWarning(UserWarning):
    """A mesh that is valid but so badly shaped that the first step may diverge."""


def _as_particles(centers, radii, rho):
    c = np.asarray(centers, dtype=np.float64)
    if c.size == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    c = c.reshape(-1, 3) if c.ndim == 1 else c
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"particle centres must have shape (P, 3), got {np.shape(centers)}")
    P = c.shape[0]
    r = np.atleast_1d(np.asarray(radii, dtype=np.float64))
    if r.shape != (P,):
        raise ValueError(f"{P} particle centres need {P} radii, got radii of shape {r.shape}; "
                         "give one radius per particle")
    rh = np.broadcast_to(np.asarray(rho, dtype=np.float64), (P,))
    bad = ~np.isfinite(c).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"particle {i}: centre {c[i].tolist()} is not finite; give finite coordinates")
    bad = ~(np.isfinite(r) & (r > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"particle {i}: radius must be positive and finite, got {float(r[i])}")
    bad = ~(np.isfinite(rh) & (rh > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"particle {i}: Morse range rho must be positive and finite, got {float(rh[i])}")
    return c, r, rh


def check_particles(vertices, faces, centers, radii, rho=0.01, *, where: str = "",
                    overlap_tol=None, far_tol=None) -> list:
    """Check particle placements against a closed membrane before compiling.

    Args:
      vertices: ``(V, 3)`` membrane positions; faces: ``(F, 3)`` int
        (closed, outward oriented; see `mesh.validate_mesh`).
      centers: ``(P, 3)`` particle centres; radii: ``(P,)`` radii R_p;
      rho: Morse range, scalar or ``(P,)`` (length).
      where: text put after "particle i" in messages (e.g. ``" in scene
        wrapping.toml"``) so the user knows which input is meant.
      overlap_tol: deepest allowed start penetration of a membrane vertex into
        a particle (length); default ``OVERLAP_TOL_RHO * rho``.
      far_tol: farthest gap (length) between the particle surface and the
        nearest vertex before a `ParticleWarning`; default ``FAR_RHO * rho``.

    Returns:
      one dict per particle: ``index``, ``side`` (``"outside"`` or
      ``"inside"`` the membrane, from the winding number of its centre),
      ``gap`` (nearest vertex distance minus R_p; negative: penetration),
      ``surface_distance`` (centre to the nearest point of the triangles).

    Raises:
      ValueError: bad shapes or values; a particle that encloses the
        membrane, overlaps it (a vertex deeper than ``overlap_tol``) or
        straddles it (centre within ``STRADDLE_FRACTION * R_p`` of the
        surface). Each message names the particle index, the measured
        distance and the fix.

    Warns:
      ParticleWarning: a particle farther than ``far_tol`` from the membrane.
    """
    v = check_vertices(np.asarray(vertices, dtype=np.float64))
    f = check_faces(faces, v.shape[0])
    c, r, rh = _as_particles(centers, radii, rho)
    out = []
    for i in range(c.shape[0]):
        name = f"particle {i}{where}"
        R = r[i]
        dist = np.linalg.norm(v - c[i], axis=1)
        gap = float(dist.min() - R)
        j = int(np.argmin(dist))
        tol = OVERLAP_TOL_RHO * rh[i] if overlap_tol is None else float(overlap_tol)
        far = FAR_RHO * rh[i] if far_tol is None else float(far_tol)
        if np.all(dist < R):
            need = float(dist.max())
            raise ValueError(
                f"{name} (radius {R:g}, centre {c[i].tolist()}) encloses the whole membrane: its "
                f"farthest vertex is {need:.4g} from the centre; a particle must touch the "
                f"membrane from outside or inside: use a radius below {need:.4g} and place it "
                f"against the membrane")
        if -gap > tol:
            raise ValueError(
                f"{name} (radius {R:g}) overlaps the membrane: vertex {j} lies {-gap:.4g} inside "
                f"the particle, deeper than the tolerance {tol:.3g} ({tol / rh[i]:g} rho); move "
                f"the centre {-gap:.4g} farther from the membrane (so that it touches it) or "
                f"use a radius of at most {R + gap:.4g}")
        sd = point_surface_distance(v, f, c[i])
        if sd < STRADDLE_FRACTION * R:
            raise ValueError(
                f"{name} (radius {R:g}) straddles the membrane: its centre is only {sd:.4g} from "
                f"the membrane surface (less than {STRADDLE_FRACTION:g} R_p), so the membrane cuts "
                f"through the particle between vertices (mesh too coarse for this particle?); "
                f"place the centre at least R_p = {R:g} from the surface, on one side, or refine "
                f"the mesh")
        side = "inside" if winding_number(v, f, c[i]) > 0.5 else "outside"
        if gap > far:
            warnings.warn(
                f"{name} (radius {R:g}, {side}) is {gap:.4g} from the nearest membrane vertex "
                f"({gap / rh[i]:.3g} rho > {far / rh[i]:g} rho): the Morse attraction "
                f"(range rho = {rh[i]:g}) is negligible there and it will never wrap; move it "
                f"to within a few rho of the membrane (touching: centre R_p from the surface)",
                ParticleWarning, stacklevel=2)
        out.append({"index": i, "side": side, "gap": gap, "surface_distance": sd})
    return out


# --------------------------------------------------------------------------
# badly shaped meshes


def _unit(a):
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.where(n > 0, n, 1.0)


def mesh_defects(vertices, faces) -> dict:
    """Slivers and folded triangles of a (validated) closed mesh; host numpy.

    A *folded* triangle is one whose normal opposes the summed vertex
    normals of its corners, the same test `dynamics.block_stats` counts as
    ``n_inverted`` (vertex normals angle-weighted, as in `geometry`): a vertex
    pushed across its neighbours' edge folds part of its fan. A *sliver* has
    a corner angle below `SLIVER_DEG`.

    Args:
      vertices: ``(V, 3)``; faces: ``(F, 3)`` int.

    Returns:
      ``{"folded": (k,) face indices, "slivers": (m,) face indices,
      "min_angle_deg": float}``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    p = v[f]                                           # (F, 3, 3)
    e = np.roll(p, -1, axis=1) - p                     # edge from corner k to k+1
    cr = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n_t = _unit(cr)
    a = _unit(e)
    b = _unit(-np.roll(e, 1, axis=1))                  # edge from corner k to k-1
    ang = np.arccos(np.clip(np.einsum("fkj,fkj->fk", a, b), -1.0, 1.0))   # (F, 3)
    n_v = np.zeros_like(v)
    for k in range(3):
        np.add.at(n_v, f[:, k], ang[:, k:k + 1] * n_t)
    n_v = _unit(n_v)
    ref = n_v[f].sum(axis=1)
    folded = np.flatnonzero(np.einsum("fj,fj->f", n_t, ref) <= 0.0)
    min_ang = np.degrees(ang.min(axis=1))
    return {"folded": folded, "slivers": np.flatnonzero(min_ang < SLIVER_DEG),
            "min_angle_deg": float(min_ang.min())}


def check_mesh_defects(vertices, faces, *, where: str = "") -> dict:
    """Refuse folded triangles and warn about slivers before a run compiles.

    `mesh.validate_mesh` checks topology and orientation; this checks shape.
    Folded triangles would stop the first block ("triangles inverted"); a
    sliver's huge cotangents give a huge bending force that a first Euler
    step can blow up. `remesh.regularize` repairs both: its edge flips remove
    slivers, its vertex averaging unfolds a vertex pushed across its
    neighbours (flips alone cannot).

    Returns:
      the `mesh_defects` report.

    Raises:
      ValueError: folded triangles, naming the first face and its corners.

    Warns:
      MeshWarning: slivers (smallest corner angle below `SLIVER_DEG`).
    """
    rep = mesh_defects(vertices, faces)
    f = np.asarray(faces)
    if rep["folded"].size:
        j = int(rep["folded"][0])
        raise ValueError(
            f"mesh{where}: {rep['folded'].size} triangles are folded over (first: face {j}, vertices "
            f"{f[j].tolist()}): a vertex was pushed across its neighbours; repair the mesh with "
            f"remesh.regularize(vertices, faces) (its vertex averaging unfolds it; edge flips alone "
            f"cannot) or fix the input positions")
    if rep["slivers"].size:
        j = int(rep["slivers"][0])
        warnings.warn(
            f"mesh{where}: {rep['slivers'].size} sliver triangles (smallest angle "
            f"{rep['min_angle_deg']:.3g} deg < {SLIVER_DEG:g} deg; first: face {j}, vertices "
            f"{f[j].tolist()}): their bending forces are huge and the first Euler step may diverge; "
            f"run remesh.regularize(vertices, faces) first (edge flips remove slivers)",
            MeshWarning, stacklevel=2)
    return rep


# --------------------------------------------------------------------------
# run options

_POSITIVE_INT = ("block_steps", "max_steps", "patience")
_NON_NEGATIVE_INT = ("remesh_every",)
_NON_NEGATIVE = ("e_tol", "f_tol", "chi_tol", "remesh_min_angle")
_EXAMPLE = {"block_steps": 100, "max_steps": 10000, "patience": 2, "remesh_every": 5}


def check_run_options(*, where: str = "", **options) -> None:
    """Validate the loop options of a run before it compiles (host side).

    Known names: ``block_steps``, ``max_steps``, ``patience`` (positive
    integers), ``remesh_every`` (integer >= 0; 0: never), ``e_tol``, ``f_tol``,
    ``chi_tol``, ``remesh_min_angle`` (>= 0, ``inf`` allowed). Other names
    and None values are ignored.

    Raises:
      ValueError: naming the option, the value and what it must be (e.g. a
        block of 0 steps would never advance the run).
    """
    for name, v in options.items():
        if v is None:
            continue
        if name in _POSITIVE_INT + _NON_NEGATIVE_INT:
            low = 1 if name in _POSITIVE_INT else 0
            ok = isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= low
            if not ok:
                what = "a positive integer" if low else "an integer >= 0 (0: never)"
                raise ValueError(f"{name}{where} must be {what}, got {v!r}; e.g. {name}={_EXAMPLE[name]}")
        elif name in _NON_NEGATIVE:
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{name}{where} must be a number >= 0, got {v!r}") from None
            if not (fv >= 0):  # also refuses NaN
                raise ValueError(f"{name}{where} must be >= 0 (a tolerance), got {v!r}")


# the time step

EULER_DT_CONSTANT = 0.054
"""C of the largest stable forward-Euler dt of a membrane, ``dt_max ~ C gamma h^2 / kappa_b``
(h: the mean edge). The drag acts per vertex and the bending force on a vertex grows as
kappa_b / h^2 times its displacement, hence h^2. Fitted to the measured limits (docs/numerics.md:
Stability limits, Table 1 moduli): C = 0.054 at level 3 (0.124), 0.059 at level 4 (0.034), 0.084
at levels 5 and 6 (0.012, 0.0030); the smallest is taken."""

FIRE_DT_CONSTANT = 0.22
"""C of FIRE's stable step, ``dt_max ~ C h sqrt(gamma / kappa_b)`` (FIRE is damped dynamics with
the drag as mass: the stiffest bending mode of one vertex, stiffness ~ kappa_b / h^2;
`integrators.Fire` caps its grown step at 0.14 of this scale)."""

DT_FAR_FACTOR = 100.0
"""A dt above this many times the route's stable step (`dt_limit`) is refused before anything
compiles (`check_dt`): measured at level 2 (limits 0.47 Euler, 0.65 FIRE), Euler at dt = 5 and
FIRE at dt = 20 gave NaN within 6 steps. Between the limit and this factor a run is started and
a divergence is reported with its block (exit 3): the limit depends on the shape, the penalties
and, with particles, the Morse well (lower there)."""


def icosphere_mean_edge(level: int, radius: float = 1.0) -> float:
    """Mean edge of the icosphere of ``level`` and ``radius``, ``1.21 R / 2^level`` (within 3% of
    the measured 0.295, 0.151, 0.0755, 0.0378, 0.0189 of levels 2-6 at R = 1; 15% above at level 0)."""
    return 1.21 * float(radius) / 2.0 ** int(level)


def dt_limit(route: str, mean_edge: float, kappa_b: float, gamma: float = 1.0) -> float | None:
    """The estimated largest stable step of ``route`` on a membrane of mean edge ``mean_edge``
    (time): ``"euler"``, `EULER_DT_CONSTANT` ``gamma h^2 / kappa_b``; ``"fire"``, `FIRE_DT_CONSTANT`
    ``h sqrt(gamma / kappa_b)``; None for ``"precond"`` (and any other route), which caps every
    vertex move at a fraction of an edge (`integrators.SmoothedHeavyBall.max_move`), so that no
    dt diverges there: measured at level 2, dt = 1000 relaxed a prolate to v = 0.9 in 200 steps."""
    h, kb, g = float(mean_edge), float(kappa_b), float(gamma)
    if route == "euler":
        return EULER_DT_CONSTANT * g * h ** 2 / kb
    if route == "fire":
        return FIRE_DT_CONSTANT * h * (g / kb) ** 0.5
    return None


def check_dt(dt: float, *, route: str, mean_edge: float, kappa_b: float, gamma: float = 1.0,
             name: str = "dt", where: str = "") -> None:
    """Refuse a ``dt`` more than `DT_FAR_FACTOR` times the ``route``'s `dt_limit` (host side,
    before compiling; the precond route is never refused).

    Raises:
      ValueError: naming ``dt``, the estimated limit, what it depends on and the fix.
    """
    lim = dt_limit(route, mean_edge, kappa_b, gamma)
    if lim is not None and float(dt) > DT_FAR_FACTOR * lim:
        law = (f"{EULER_DT_CONSTANT} gamma h^2 / kappa_b" if route == "euler"
               else f"{FIRE_DT_CONSTANT} h sqrt(gamma / kappa_b)")
        raise ValueError(
            f"{name}{where} = {float(dt):g} is {float(dt) / lim:.0f}x the {route} route's stable step, about "
            f"{lim:.2g} here (mean edge h = {float(mean_edge):.3g}, kappa_b = {float(kappa_b):g}, gamma = "
            f"{float(gamma):g}: dt_max ~ {law}; docs/numerics.md: Stability limits), so the run would diverge "
            f"in its first steps. Fix: {name} <= {lim:.2g}")
