"""Build the tour notebooks from this script (so they are reviewed as code).

    python notebooks/build.py          # (re)write notebooks/*.ipynb, without outputs
    python notebooks/build.py --check  # exit 1 if a committed notebook differs from this script

Each notebook's first code cell holds the small settings that the test suite
runs (tests/test_notebooks.py, a few tens of seconds each on a 2-core CPU);
the markdown cell after it says what to raise for paper quality.
"""

from __future__ import annotations

import pathlib
import sys
import textwrap

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = pathlib.Path(__file__).resolve().parent


def _cells(name, spec):
    cells = []
    for i, (kind, text) in enumerate(spec):
        text = textwrap.dedent(text).strip("\n")
        cell = new_markdown_cell(text) if kind == "md" else new_code_cell(text)
        cell["id"] = f"{name}-{i:02d}"  # deterministic ids: rebuilding gives the same file
        cells.append(cell)
    return cells


def _notebook(name, spec):
    nb = new_notebook(cells=_cells(name, spec))
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


# --------------------------------------------------------------------------
# (a) the geometry tour

GEOMETRY = [
    ("md", """
        # Geometry tour: curvature, areas and forces

        The discrete geometry of `jaxvesicle.geometry` (paper §2.2) on a sphere and on an
        ellipsoid with semi-axes (1, 1, `ASPECT`), against the exact values, and the paper's
        analytic bending force (eqs. 8-9) against `jax.grad` of the discrete bending energy.
        Conventions (SPEC §1): outward normals, H = +1/R on a sphere of radius R.
    """),
    ("code", """
        # Small settings (the test suite runs these; about 20 s on a 2-core CPU)
        LEVEL = 3                 # icosphere level of the meshes (paper: 4-5)
        ASPECT = 1.5              # the ellipsoid's polar semi-axis (equatorial: 1)
        STUDY_LEVELS = [2, 3]     # levels of the analytic-vs-autodiff convergence study
        KAPPA_B = 0.01            # bending modulus (Table 1)
    """),
    ("md", """
        **For paper quality** set `LEVEL = 4` or `5` (2,562 / 10,242 vertices) and
        `STUDY_LEVELS = [1, 2, 3, 4, 5, 6]` (level 6 has 40,962 vertices and costs a minute or two).
        Most of the small setting's time is compilation (once per mesh size), not computing.
    """),
    ("code", """
        %matplotlib inline
        import time

        import jax
        import jax.numpy as jnp
        import matplotlib.pyplot as plt
        import numpy as np

        import jaxvesicle as jv
        from jaxvesicle import energies, forces
        from jaxvesicle.geometry import compute_geometry
        from jaxvesicle.plots import plot_mesh

        T0 = time.perf_counter()
        geometry = jax.jit(compute_geometry)  # compiled once per mesh size
    """),
    ("md", """
        ## The unit sphere

        Area and volume of the inscribed polyhedron approach 4π and 4π/3 from below;
        the mean curvature is +1 everywhere up to discretisation; the angle defects sum to
        4π exactly (Gauss-Bonnet); the bending energy is 8π κ_b.
    """),
    ("code", """
        sphere = jv.icosphere(LEVEL)
        xs, fs = jnp.asarray(sphere.vertices), jnp.asarray(sphere.faces)
        gs = geometry(xs, fs)
        print(f"level {LEVEL}: {sphere.n_vertices} vertices, {sphere.n_faces} faces")
        print(f"area            {float(gs.area):.6f}   exact 4 pi   = {4 * np.pi:.6f}")
        print(f"volume          {float(gs.volume):.6f}   exact 4 pi/3 = {4 * np.pi / 3:.6f}")
        print(f"sum of A_i      {float(gs.vertex_area.sum()):.6f}   (the mixed areas tile the surface)")
        print(f"H               {float(gs.H.min()):.6f} .. {float(gs.H.max()):.6f}   exact 1")
        print(f"G               {float(gs.G.min()):.6f} .. {float(gs.G.max()):.6f}   exact 1")
        print(f"Gauss-Bonnet    sum(2 pi - angles) / 4 pi = {float(gs.angle_defect.sum() / (4 * np.pi)):.12f}")
        eb = energies.bending_from_geometry(gs, KAPPA_B) / energies.energy_norm(KAPPA_B)
        print(f"E_b / 8 pi kb   {float(eb):.6f}   exact 1")
        assert abs(float(gs.angle_defect.sum()) - 4 * np.pi) < 1e-9
        plot_mesh(sphere.vertices, sphere.faces, title=f"unit sphere, level {LEVEL}")
    """),
    ("md", """
        ## The ellipsoid: discrete vs exact curvature

        The icosphere's vertices scaled by (1, 1, `ASPECT`) lie exactly on the spheroid
        x²+y²+(z/c)² = 1, whose mean and Gaussian curvature are known in closed form:
        H = (2a² + c² − |x|²) / (2 a⁴c² q^{3/2}), G = 1 / (a⁴c² q²), with q = (x²+y²)/a⁴ + z²/c⁴.
    """),
    ("code", """
        A, C = 1.0, ASPECT
        xe = np.asarray(sphere.vertices) * np.array([A, A, C])
        fe = np.asarray(sphere.faces)
        ge = geometry(jnp.asarray(xe), jnp.asarray(fe))


        def spheroid_curvatures(x, a=A, c=C):
            \"\"\"Exact H, G ((V,) each) of x²/a² + y²/a² + z²/c² = 1 at points x (V, 3) on it.\"\"\"
            q = (x[:, 0] ** 2 + x[:, 1] ** 2) / a ** 4 + x[:, 2] ** 2 / c ** 4
            H = (2 * a ** 2 + c ** 2 - (x ** 2).sum(1)) / (2 * a ** 4 * c ** 2 * q ** 1.5)
            G = 1.0 / (a ** 4 * c ** 2 * q ** 2)
            return H, G


        def spheroid_area(a=A, c=C):
            if np.isclose(a, c):
                return 4 * np.pi * a ** 2
            if c > a:  # prolate
                e = np.sqrt(1 - a ** 2 / c ** 2)
                return 2 * np.pi * a ** 2 * (1 + c / (a * e) * np.arcsin(e))
            e = np.sqrt(1 - c ** 2 / a ** 2)  # oblate
            return 2 * np.pi * a ** 2 * (1 + (1 - e ** 2) / e * np.arctanh(e))


        H_exact, G_exact = spheroid_curvatures(xe)
        H = np.asarray(ge.H)
        print(f"area   {float(ge.area):.5f}  exact {spheroid_area():.5f}")
        print(f"volume {float(ge.volume):.5f}  exact {4 / 3 * np.pi * A * A * C:.5f}")
        print(f"H: max |H - H_exact| = {np.abs(H - H_exact).max():.4f}, "
              f"relative L2 error {np.linalg.norm(H - H_exact) / np.linalg.norm(H_exact):.4f}")
        print(f"G: relative L2 error {np.linalg.norm(np.asarray(ge.G) - G_exact) / np.linalg.norm(G_exact):.4f}")
    """),
    ("code", """
        fig = plt.figure(figsize=(15, 4.2))
        for k, (vals, title) in enumerate([(H, "discrete H"), (H_exact, "exact H"),
                                           (H - H_exact, "H - H_exact")]):
            plot_mesh(xe, fe, color=vals, ax=fig.add_subplot(1, 3, k + 1, projection="3d"), title=title,
                      label=title)
        plt.show()

        order = np.argsort(xe[:, 2])
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(xe[:, 2], H, ".", ms=3, label="discrete (vertices)")
        ax.plot(xe[order, 2], H_exact[order], "-", color="k", lw=1, label="exact")
        ax.set_xlabel("z")
        ax.set_ylabel("H")
        ax.legend()
        plt.show()
    """),
    ("md", """
        Vertex areas: the Meyer mixed areas A_i sum to the total area. Stretching along z
        enlarges them away from the poles, and the icosahedron's pattern around its twelve
        valence-5 vertices shows through.
    """),
    ("code", """
        plot_mesh(xe, fe, color=np.asarray(ge.vertex_area), label=r"vertex area $A_i$",
                  title="mixed vertex areas")
    """),
    ("md", """
        ## Forces: analytic (eqs. 8-13) vs autodiff

        `forces.bending` is the paper's eq. (8), a discretised *continuum* variation;
        `forces.autodiff(energies.bending)` is the exact gradient of the discrete energy.
        They differ by a discretisation error that shrinks under refinement. The area and
        volume forces are exact gradients: they agree to round-off.
    """),
    ("code", """
        xj, fj = jnp.asarray(xe), jnp.asarray(fe)
        A0, V0 = 4 * np.pi, 4 * np.pi / 3  # the ellipsoid is stretched: both penalties pull
        pairs = {
            "bending": (forces.bending, forces.autodiff(energies.bending), (KAPPA_B,)),
            "area": (forces.area, forces.autodiff(energies.area), (1.0, A0)),
            "volume": (forces.volume, forces.autodiff(energies.volume), (2.0, V0)),
        }


        @jax.jit
        def all_forces(x, f):
            # {term: (analytic (V, 3), autodiff (V, 3))}: one compilation for all six
            return {name: (analytic(x, f, *args), auto(x, f, *args))
                    for name, (analytic, auto, args) in pairs.items()}


        F = {name: tuple(map(np.asarray, fs_)) for name, fs_ in all_forces(xj, fj).items()}
        for name, (fa, fd) in F.items():
            rel = np.linalg.norm(fa - fd) / np.linalg.norm(fd)
            cos = np.sum(fa * fd) / (np.linalg.norm(fa) * np.linalg.norm(fd))
            print(f"{name:8s} |f_analytic - f_autodiff| / |f_autodiff| = {rel:.3e}   cosine {cos:.6f}")
        assert np.linalg.norm(F["area"][0] - F["area"][1]) < 1e-10 * np.linalg.norm(F["area"][1])
    """),
    ("code", """
        fa, fd = F["bending"]
        n_i, A_i = np.asarray(ge.vertex_normal), np.asarray(ge.vertex_area)
        panels = [((fa * n_i).sum(1) / A_i, r"analytic $f\\cdot n / A_i$"),
                  ((fd * n_i).sum(1) / A_i, r"autodiff $f\\cdot n / A_i$"),
                  (np.linalg.norm(fa - fd, axis=1) / A_i, r"$|f_{an} - f_{ad}| / A_i$")]
        fig = plt.figure(figsize=(15, 4.2))
        for k, (vals, title) in enumerate(panels):
            plot_mesh(xe, fe, color=vals, ax=fig.add_subplot(1, 3, k + 1, projection="3d"), title=title,
                      label=title)
        plt.show()

        # the same forces as arrows on a thin slab around y = 0
        slab = np.abs(xe[:, 1]) < 0.06
        fig, ax = plt.subplots(figsize=(4.5, 6))
        ax.plot(xe[slab, 0], xe[slab, 2], ".", color="0.5", ms=3)
        s = 0.5 / np.abs(fd[slab]).max()
        ax.quiver(xe[slab, 0], xe[slab, 2], fd[slab, 0], fd[slab, 2], color="tab:blue", angles="xy",
                  scale_units="xy", scale=1 / s, width=0.009, label="autodiff")
        ax.quiver(xe[slab, 0], xe[slab, 2], fa[slab, 0], fa[slab, 2], color="tab:red", angles="xy",
                  scale_units="xy", scale=1 / s, width=0.003, label="analytic (eq. 8)")
        ax.set_xlim(-A - 0.6, A + 0.6)
        ax.set_ylim(-C - 0.6, C + 0.6)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title("bending force, slab |y| < 0.06")
        plt.show()
    """),
    ("md", """
        ### Convergence of eq. (8) towards the exact gradient

        The relative L2 distance between the analytic and the autodiff bending force on the
        ellipsoid falls with the level (docs/numerics.md: 0.134 / 0.0553 / 0.0259 / 0.0110 / 0.0043 at
        levels 2-6 for 1:1:1.5).
    """),
    ("code", """
        rels, edges = [], []
        for lv in STUDY_LEVELS:
            m = jv.icosphere(lv)
            x = jnp.asarray(np.asarray(m.vertices) * np.array([A, A, C]))
            f = jnp.asarray(m.faces)
            fa, fd = all_forces(x, f)["bending"]  # compiled once per mesh size
            rels.append(float(jnp.linalg.norm(fa - fd) / jnp.linalg.norm(fd)))
            e = np.asarray(x)[np.asarray(m.faces)[:, [0, 1]]]
            edges.append(float(np.linalg.norm(e[:, 0] - e[:, 1], axis=1).mean()))
            print(f"level {lv}: {m.n_vertices:6d} vertices, mean edge {edges[-1]:.4f}, "
                  f"relative difference {rels[-1]:.4f}")
        assert all(b < a for a, b in zip(rels, rels[1:])), "the difference must fall with the level"
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.loglog(edges, rels, "o-", label="analytic vs autodiff")
        ax.loglog(edges, rels[-1] * (np.array(edges) / edges[-1]) ** 2, ":", color="0.5", label="slope 2")
        ax.set_xlabel("mean edge length")
        ax.set_ylabel("relative L2 difference")
        ax.legend()
        plt.show()
        print(f"notebook ran in {time.perf_counter() - T0:.1f} s")
    """),
]


# --------------------------------------------------------------------------
# (b) an energy landscape

LANDSCAPE = [
    ("md", """
        # An energy landscape (paper Fig. 3)

        Umbrella windows over the wrapping fraction χ: each window holds one particle of
        radius `RADIUS` against a vesicle of area 4π (R_v = 1) with a harmonic bias
        k_χ/2 (χ − χ*)² towards its target χ*, and relaxes to equilibrium (FIRE). Each window
        starts already wrapped to its χ* (the job's default `start="wrapped"`: the membrane
        lies on the particle over a cap and joins the vesicle through a rim), so the bias only
        holds it there. The landscape is the equilibrium energy against the χ each window
        reached. This is the
        `jaxvesicle landscape` job (`jaxvesicle.landscape.run_landscape`); it writes
        `landscape.csv`, `landscape.png`, one `window_NN.vtu` per window and `run.h5` into a
        folder (here a temporary one).
    """),
    ("code", """
        # Small settings (the test suite runs these; about 20 s on a 2-core CPU)
        LEVEL = 3                   # icosphere level (paper: 4, the job's default, or 5)
        N_WINDOWS = 3               # windows with targets chi* evenly from 0.1 to 0.9 (paper: 9 or more)
        MAX_STEPS = 1000            # step budget per window (paper quality: 10000, the job's default)
        BLOCK_STEPS = 50            # steps between host checks / remeshes (job default: 100)
        RHO = 0.01                  # Morse range (Table 1)
        RADIUS = 0.3                # particle radius R_p (Table 1: 0.2-0.4)
        SIDE = "outside"            # or "inside"
    """),
    ("md", """
        **For paper quality** set `LEVEL = 4`, `N_WINDOWS = 9` (χ* = 0.1, 0.2, ..., 0.9),
        `MAX_STEPS = 10000` and `BLOCK_STEPS = 100` (the defaults of `jaxvesicle landscape`,
        about 2 minutes on 2 cores; see docs/validation.md for its table: the outside landscape has its
        maximum near χ = 0.6–0.7).

        Windows that start from the sphere merely touching the particle
        (`start="touching"`) have to be wrapped by the bias, and on these meshes the Morse
        well (ρ = 0.01, a fraction of an edge) pins the contact line first: at level 3 χ
        stayed at 0.06 for every target. The wrapped start avoids that; docs/landscapes_paper_discretisation.md
        compares the two.
    """),
    ("code", """
        %matplotlib inline
        import os
        import tempfile
        import time

        import matplotlib.pyplot as plt
        import numpy as np
        from IPython.display import Image, display

        import jaxvesicle as jv
        from jaxvesicle.landscape import LandscapeConfig, run_landscape
        from jaxvesicle.plots import plot_mesh

        T0 = time.perf_counter()
        TARGETS = np.round(np.linspace(0.1, 0.9, N_WINDOWS), 6).tolist()
        out_dir = tempfile.mkdtemp(prefix="jaxvesicle_landscape_")  # the job's output folder
        print("targets chi*:", TARGETS, " output folder:", out_dir)
    """),
    ("code", """
        def progress(info):
            if info["block"] % 5 == 0:
                print(f"block {info['block']:3d}  chi {np.round(info['chi'], 3)}  {info['status']}")


        config = LandscapeConfig(level=LEVEL, targets=TARGETS, max_steps=MAX_STEPS, block_steps=BLOCK_STEPS,
                                 rho=RHO, radius=RADIUS, side=SIDE)  # checked here, before anything runs
        rows = run_landscape(out_dir, config, progress=progress)
        print(f"\\n{'chi*':>5} {'chi':>6} {'E_total/8pi kb':>15} {'E_b/8pi kb':>11}  status")
        for r in rows:
            print(f"{r['chi_target']:5.2f} {r['chi']:6.3f} {r['E_total_norm']:15.3f} "
                  f"{r['E_bending_norm']:11.3f}  {r['status']}")
        print("files:", sorted(os.listdir(out_dir)))
    """),
    ("md", """
        The landscape as the job plots it (filled markers: converged windows; open: step budget,
        stalled or diverged; a `stalled` window passed the energy test only because FIRE's step
        had collapsed at the contact line, see docs/numerics.md). E_b/8πκ_b starts at 1 (the free sphere) and grows as the membrane bends
        around the particle.
    """),
    ("code", """
        display(Image(filename=os.path.join(out_dir, "landscape.png")))
        chis = [r["chi"] for r in rows]
        assert all(b > a for a, b in zip(chis, chis[1:])), "chi should grow with the target"
    """),
    ("md", """
        ## The shapes

        Each window's final mesh, read back from its `window_NN.vtu`, coloured by mean
        curvature, with the particle (fixed: the body frame), and the cross-sections through the
        y = 0 plane.
    """),
    ("code", """
        # each window has its own particle centre (the wrapped start): the CSV columns center_*
        centers = [np.array([r["center_x"], r["center_y"], r["center_z"]]) for r in rows]
        meshes = [jv.load(os.path.join(out_dir, f"window_{i:02d}.vtu")) for i in range(len(rows))]
        CLIM = (-3.0, 3.0)  # one colour scale for every window (H beyond it is clipped)
        fig = plt.figure(figsize=(4.2 * len(rows) + 1.0, 4.2))
        axes = [fig.add_subplot(1, len(rows), i + 1, projection="3d") for i in range(len(rows))]
        for i, (m, r, ax) in enumerate(zip(meshes, rows, axes)):
            plot_mesh(m.vertices, m.faces, centers=centers[i], radii=RADIUS, ax=ax, view=(10, -60), clim=CLIM,
                      colorbar=axes if i == len(rows) - 1 else False,  # one bar for the row
                      title=f"chi* = {r['chi_target']:.2f}: chi = {r['chi']:.2f}")
        plt.show()

        fig, ax = plt.subplots(figsize=(5, 5))
        t = np.linspace(0, 2 * np.pi, 200)
        for m, r, c in zip(meshes, rows, centers):
            x = np.asarray(m.vertices)
            band = np.abs(x[:, 1]) < 0.05
            (line,) = ax.plot(x[band, 0], x[band, 2], ".", ms=4, label=f"chi = {r['chi']:.2f}")
            ax.plot(c[0] + RADIUS * np.cos(t), c[2] + RADIUS * np.sin(t), "-", lw=1, color=line.get_color())
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.legend(fontsize=8)
        plt.show()
        print(f"notebook ran in {time.perf_counter() - T0:.1f} s")
    """),
]


# --------------------------------------------------------------------------
# (c) the biconcave vesicle

BICONCAVE = [
    ("md", """
        # A particle in the dimple of a biconcave vesicle (paper §3.3, Figs. 6 and 8)

        A vesicle of reduced volume v = 0.65 with the volume penalty κ_v = 2 relaxes to a
        discocyte (a red-blood-cell shape). One particle of radius R_p = 0.3 (the paper's: its
        two particles come into contact at 2R_p = 0.6) is placed just outside the top dimple,
        without any bias, and both the membrane and the particle move by the paper's
        overdamped dynamics (eq. 18, forward Euler, space frame). We watch χ and the shape
        over time.
    """),
    ("code", """
        # Small settings (the test suite runs these; about 20 s on a 2-core CPU)
        LEVEL = 3              # icosphere level of the vesicle (paper: 4-5)
        MAX_STEPS = 4000       # Euler steps (dt = 0.01: time 40)
        N_SNAPSHOTS = 4        # shapes kept during the run (besides the start)
        BLOCK_STEPS = 100      # steps per jitted block (one history row; a remesh every 5 blocks)
        R_P = 0.3              # particle radius (paper Figs. 6-8)
        DT = 0.01              # time step (Table 1)
        FIRE_STEPS = 20000     # step budget of the particle-free relaxation
    """),
    ("md", """
        **For paper quality** set `LEVEL = 4` or `5` and a much longer run, e.g.
        `MAX_STEPS = 100000`, `N_SNAPSHOTS = 8` (level 4: about 1.5 minutes per 10,000 steps on
        2 cores), and `FIRE_STEPS = 60000` (at level 4 the particle-free relaxation does not
        converge within 20,000 FIRE steps). The small setting only shows the start of the
        wrapping: at level 3 χ rises to about 0.35 by t = 40.
    """),
    ("code", """
        %matplotlib inline
        import time

        import jax
        import jax.numpy as jnp
        import matplotlib.pyplot as plt
        import numpy as np

        from jaxvesicle import driver
        from jaxvesicle import dynamics as D
        from jaxvesicle.geometry import compute_geometry
        from jaxvesicle.plots import plot_mesh, plot_timeseries

        T0 = time.perf_counter()
    """),
    ("md", """
        ## The discocyte

        Built with FIRE (the equilibrium fast, not the dynamics) from an oblate spheroid with
        v = 0.65. Table 1's moduli (κ_a = 1, κ_v = 2) are penalties, not constraints: the
        reached reduced volume is about 0.70, not 0.65 (docs/numerics.md, "Penalties are not constraints").
    """),
    ("code", """
        V_TARGET = 0.65
        res0 = driver.reduced_volume_vesicle(V_TARGET, level=LEVEL, start="oblate", route="fire",
                                             max_steps=FIRE_STEPS)
        x0, faces0 = np.asarray(res0.state.x), np.asarray(res0.faces)
        kb = 0.01
        print(f"{res0.reason} after {res0.last['step']} FIRE steps; reduced volume "
              f"{res0.last['reduced_volume']:.3f}; E_b / 8 pi kb = {res0.last['E_bending'] / (8 * np.pi * kb):.3f}")
        plot_mesh(x0, faces0, view=(25, -60), title=f"discocyte, v = {V_TARGET}, level {LEVEL}")
    """),
    ("md", """
        ## Placing the particle in the top dimple

        The dimple is the lowest point of the upper surface near the axis: the minimum of z over
        the vertices with z > 0 close to the axis. The particle's centre goes along the outward
        normal there, at R_p + ρ from the membrane (inside the range of the Morse well), and is
        raised further if any other vertex would be closer than ρ to the particle surface.
    """),
    ("code", """
        RHO = 0.01  # Morse range (Table 1)
        g0 = jax.jit(compute_geometry)(jnp.asarray(x0), jnp.asarray(faces0))  # jitted: op by op is slow
        r = np.hypot(x0[:, 0], x0[:, 1])
        near_axis = np.flatnonzero((r < 0.25 * r.max()) & (x0[:, 2] > 0))
        i = near_axis[np.argmin(x0[near_axis, 2])]
        p, n = x0[i], np.asarray(g0.vertex_normal)[i]
        rim = x0[(x0[:, 2] > 0) & (r > 0.5 * r.max()), 2].max()
        print(f"dimple at {np.round(p, 3)} (r = {r[i]:.3f}), normal {np.round(n, 3)}; "
              f"rim {rim:.3f}: depth {rim - p[2]:.3f}")
        assert rim > p[2] + 0.05, "the upper surface must be concave at the axis (a discocyte)"
        center = p + (R_P + RHO) * n
        gap = np.linalg.norm(x0 - center, axis=1).min() - R_P
        if gap < RHO - 1e-9:
            center = center + (RHO - gap) * n
            print(f"raised the particle by {RHO - gap:.4f} so that no vertex is closer than rho")
        print(f"particle centre {np.round(center, 4)}; nearest vertex "
              f"{np.linalg.norm(x0 - center, axis=1).min() - R_P:.4f} from its surface")

        fig = plt.figure(figsize=(12, 4.2))
        plot_mesh(x0, faces0, centers=center, radii=R_P, view=(20, -60), ax=fig.add_subplot(1, 2, 1, projection="3d"),
                  title="initial configuration (Fig. 6a)")
        ax = fig.add_subplot(1, 2, 2)
        band = np.abs(x0[:, 1]) < 0.06
        ax.plot(x0[band, 0], x0[band, 2], ".", ms=4, label="membrane, |y| < 0.06")
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(center[0] + R_P * np.cos(t), center[2] + R_P * np.sin(t), "k-", lw=1, label="particle")
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.legend(fontsize=8)
        plt.show()
    """),
    ("md", """
        ## The dynamics

        Bending, area, volume (κ_v = 2, V0 of v = 0.65) and adhesion (u = 2, ρ = 0.01), no bias;
        the particle moves too (`frame="space"`, drag γ_p = 100). `driver.relax` runs jitted
        Euler blocks with remeshing in between. Its `callback` collects one history row per
        block; its `checkpoint` hook, which receives the whole loop state after every block, keeps
        the shapes. (One `relax` call, not several short ones: `relax` does not remesh after
        its last block, so chained calls would remesh at other times than one run does.)
    """),
    ("code", """
        terms = D.Terms(bending=True, area=True, volume=True, n_particles=1, frame="space")
        params = D.make_params(kappa_v=2.0, V0=driver.volume_for_reduced_volume(V_TARGET), radius=[R_P],
                               u=2.0, rho=RHO, dt=DT)
        every = max(1, MAX_STEPS // (BLOCK_STEPS * N_SNAPSHOTS))  # blocks between snapshots
        history = []
        snapshots = [(0.0, x0, faces0, center)]


        def report(row):
            history.append(row)
            if row["block"] % 10 == 9:
                print(f"t = {row['time']:7.1f}  chi = {row['chi_0']:.3f}  "
                      f"E_b / 8 pi kb = {row['E_bending'] / (8 * np.pi * kb):.3f}  "
                      f"v = {row['reduced_volume']:.3f}  centre z = {row['center_0'][2]:.3f}")


        def keep_shape(loop):
            # the loop's checkpoint: named arrays with a leading window axis (one window here)
            if int(loop["n_blocks"]) % every == 0:
                snapshots.append((float(loop["time"][0]), np.asarray(loop["x"][0]),
                                  np.asarray(loop["faces"][0]), np.asarray(loop["centers"][0])[0]))


        res = driver.relax(D.init_state(x0, center[None]), faces0, params, terms, route="euler",
                           block_steps=BLOCK_STEPS, max_steps=MAX_STEPS, callback=report, checkpoint=keep_shape)
        print(f"{res.reason} after {res.last['step']} steps, t = {res.last['time']:.1f}, "
              f"{res.wall_time_s:.1f} s (compile {res.compile_s:.1f} s)")
        assert history[-1]["chi_0"] > history[0]["chi_0"] + 0.1, "the membrane should wrap the particle"
    """),
    ("md", """
        ## χ over time (Fig. 8 style) and the energies
    """),
    ("code", """
        plot_timeseries(history, title=f"particle in the dimple, level {LEVEL}")
    """),
    ("code", """
        t = np.array([h["time"] for h in history])
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
        axes[0].plot(t, [h["E_bending"] / (8 * np.pi * kb) for h in history], "-", label=r"$E_b$")
        axes[0].plot(t, [h["E_total"] / (8 * np.pi * kb) for h in history], "-", label=r"$E_{total}$")
        axes[0].set_xlabel("time")
        axes[0].set_ylabel(r"energy / $8\\pi\\kappa_b$")
        axes[0].legend()
        axes[1].plot(t, [h["center_0"][2] for h in history], "-", color="tab:red")
        axes[1].set_xlabel("time")
        axes[1].set_ylabel("particle centre z")
        fig.tight_layout()
        plt.show()
    """),
    ("md", """
        ## The shape over time

        Views coloured by mean curvature on one scale (clipped at ±2: the contact line is
        sharper) and cross-sections through y = 0.
    """),
    ("code", """
        fig = plt.figure(figsize=(3.6 * len(snapshots) + 1.0, 3.8))
        axes = [fig.add_subplot(1, len(snapshots), k + 1, projection="3d") for k in range(len(snapshots))]
        for k, ((tk, xk, fk, ck), ax) in enumerate(zip(snapshots, axes)):
            plot_mesh(xk, fk, centers=ck, radii=R_P, ax=ax, view=(25, -60), clim=(-2.0, 2.0),
                      colorbar=axes if k == len(snapshots) - 1 else False, title=f"t = {tk:.0f}")
        plt.show()

        fig, ax = plt.subplots(figsize=(7, 3.5))
        for tk, xk, fk, ck in snapshots:
            band = np.abs(xk[:, 1]) < 0.06
            (line,) = ax.plot(xk[band, 0], xk[band, 2], ".", ms=3, label=f"t = {tk:.0f}")
            ang = np.linspace(0, 2 * np.pi, 100)
            ax.plot(ck[0] + R_P * np.cos(ang), ck[2] + R_P * np.sin(ang), "-", lw=0.8, color=line.get_color())
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.legend(fontsize=7, ncol=2)
        plt.show()
        print(f"notebook ran in {time.perf_counter() - T0:.1f} s")
    """),
]

# --------------------------------------------------------------------------
# (d) differentiable equilibria

DIFFERENTIABLE = [
    ("md", """
        # Differentiable equilibria: sensitivities of a landscape and an inverse problem

        `jaxvesicle.equilibrium.solve` relaxes a membrane to its equilibrium and is
        differentiable by implicit differentiation (docs/differentiable.md): the derivative of
        an equilibrium observable costs one conjugate-gradient solve, whatever the number of
        relaxation steps. Here: the umbrella windows of a particle of radius `RADIUS` inside a
        vesicle, the sensitivities dE_total/du and dχ/du of each window to the reduced adhesion
        u, the landscape at u + `DU` predicted from them against a rerun, the shift of the
        landscape's minimum (where an unbiased particle sits), and the inverse problem: the u
        that puts the minimum at χ = `CHI_GOAL`, by Newton steps on u through the equilibria,
        confirmed by a forward run.
    """),
    ("code", """
        # Small settings (the test suite runs these; a few minutes on a 2-core CPU, most of it compiling)
        LEVEL = 3                        # icosphere level (paper quality: 4)
        RADIUS = 0.3                     # particle radius R_p, inside the vesicle
        TARGETS = [0.5, 0.6, 0.7]        # window targets chi* around the minimum
        U0 = 2.0                         # reduced adhesion u (Table 1)
        DU = 0.05                        # the step of the prediction check
        CHI_GOAL = 0.65                  # where the inverse problem puts the landscape's minimum
        NEWTON = 3                       # Newton steps of the inverse problem
    """),
    ("md", """
        **For paper quality** set `LEVEL = 4` and `TARGETS = [0.4, 0.5, 0.6, 0.7, 0.8, 0.9]`,
        and start each window from its converged state of the landscape job
        (`umbrella.run_windows`, which remeshes) instead of its wrapped start: `solve` keeps the
        connectivity it is given, and at level 3 the contact line of a wrapped start is held by
        the coarse mesh (the χ* = 0.6 window sits at χ = 0.56; from the χ* = 0.8 start the
        relaxation does not reach its tolerance in 50,000 steps, and its derivatives come back
        NaN with an `EquilibriumWarning`, as they should).
    """),
    ("code", """
        %matplotlib inline
        import dataclasses
        import time

        import jax
        import jax.numpy as jnp
        import matplotlib.pyplot as plt
        import numpy as np

        from jaxvesicle import dynamics as D
        from jaxvesicle import engine, umbrella
        from jaxvesicle import equilibrium as Q

        T0 = time.perf_counter()
        batch = umbrella.single_particle_windows(TARGETS, radius=RADIUS, side="inside", level=LEVEL,
                                                 force_mode="autodiff", adhesion_rule="quad4", normal_forces=True)
        NORM = 8 * np.pi * float(np.asarray(batch.params.kappa_b)[0])

        def observe(u, x0, faces, centers, params, terms):
            \"\"\"(E_total / 8 pi kappa_b, chi) of the window's equilibrium at reduced adhesion u.\"\"\"
            p = dataclasses.replace(params, U=jnp.reshape(u * params.kappa_b / params.radius[0] ** 2, (1,)))
            xs = Q.solve(x0, faces, p, terms, centers=centers)
            e, chi = D.energy_terms(xs, centers, faces, p, terms)
            return jnp.stack([e[6] / NORM, chi[0]])

        # one compiled program for every window (same shapes; u is traced): values and d/du by forward mode
        value_and_slope = jax.jit(lambda u, *w: jax.jvp(lambda v: observe(v, *w), (u,), (1.0,)), static_argnums=5)
        windows = [(batch.state.x[w], jnp.asarray(batch.faces[w]), batch.state.centers[w], engine.window(batch.params, w),
                    batch.terms) for w in range(len(TARGETS))]

        def landscape(u):
            \"\"\"(E, chi) of every window and their derivatives in u, arrays (W, 2).\"\"\"
            out = [value_and_slope(jnp.asarray(u), *w) for w in windows]
            return np.array([np.asarray(v) for v, _ in out]), np.array([np.asarray(d) for _, d in out])

        val, slope = landscape(U0)
        rerun, _ = landscape(U0 + DU)
        predicted = val + DU * slope
        for t, v, d, pr, rr in zip(TARGETS, val, slope, predicted, rerun):
            print(f"chi* = {t}: E = {v[0]:.5f} chi = {v[1]:.4f}  dE/du = {d[0]:+.4f} dchi/du = {d[1]:+.5f}  "
                  f"at u + du predicted E = {pr[0]:.5f}, rerun {rr[0]:.5f}")
        print(f"{time.perf_counter() - T0:.0f} s so far")
    """),
    ("code", """
        fig, a1 = plt.subplots(figsize=(5, 3.8))
        a1.plot(val[:, 1], val[:, 0], "o-", label=f"u = {U0}")
        a1.plot(predicted[:, 1], predicted[:, 0], "s", mfc="none", ms=9, label=f"u = {U0 + DU}: predicted")
        a1.plot(rerun[:, 1], rerun[:, 0], "x", ms=7, label=f"u = {U0 + DU}: rerun")
        a1.set_xlabel("chi"); a1.set_ylabel("E_total / 8 pi kappa_b"); a1.legend(fontsize=8)
        a1.set_title("the inside landscape")
        plt.tight_layout(); plt.show()
        fig, a2 = plt.subplots(figsize=(5, 3.8))
        a2.plot(val[:, 1], slope[:, 0], "o-", label="dE_total/du")
        a2.plot(val[:, 1], 10 * slope[:, 1], "s-", label="10 dchi/du")
        a2.axhline(0, color="0.7", lw=0.8)
        a2.set_xlabel("chi"); a2.legend(fontsize=8); a2.set_title("sensitivities of the windows")
        plt.tight_layout(); plt.show()
    """),
    ("md", """
        **The landscape's minimum.** A parabola through the windows' (χ, E) gives the minimum
        χ_min (where an unbiased particle settles). Its derivative in u follows from the windows'
        sensitivities by the chain rule (`jax.jacfwd` of the fit), so the shift of the minimum
        under u → u + du is predicted without a rerun; the rerun above checks it.
    """),
    ("code", """
        def chi_min(points):
            \"\"\"The minimum of the least-squares parabola E(chi) through points (W, 2) = (E, chi).\"\"\"
            e, c = points[:, 0], points[:, 1]
            a, b, _ = jnp.linalg.lstsq(jnp.stack([c ** 2, c, jnp.ones_like(c)], 1), e)[0]
            return -b / (2 * a)

        dmin = jax.jacfwd(chi_min)

        def minimum_and_slope(v, d):
            return float(chi_min(jnp.asarray(v))), float(jnp.sum(dmin(jnp.asarray(v)) * jnp.asarray(d)))

        m0, dm = minimum_and_slope(val, slope)
        m1 = float(chi_min(jnp.asarray(rerun)))
        print(f"u = {U0}: chi_min = {m0:.4f}, dchi_min/du = {dm:+.4f}")
        print(f"u = {U0 + DU}: chi_min predicted {m0 + DU * dm:.4f}, from the rerun {m1:.4f}")
    """),
    ("md", """
        **The inverse problem.** Newton steps on u, each with the derivative through the
        equilibria: u ← u − (χ_min(u) − `CHI_GOAL`) / (dχ_min/du). A forward run at the final u
        confirms it.
    """),
    ("code", """
        u, path = U0, []
        for k in range(NEWTON):
            v, d = (val, slope) if k == 0 else landscape(u)     # step 0 is the landscape at U0 above
            m, dm = minimum_and_slope(v, d)
            path.append((u, m))
            print(f"step {k}: u = {u:.4f}  chi_min = {m:.4f}  dchi_min/du = {dm:+.4f}")
            u = u - (m - CHI_GOAL) / dm
        check, _ = landscape(u)
        final = float(chi_min(jnp.asarray(check)))
        path.append((u, final))
        print(f"u = {u:.4f}: the forward run puts the minimum at chi = {final:.4f} (goal {CHI_GOAL})")
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([p[0] for p in path], [p[1] for p in path], "o-")
        ax.axhline(CHI_GOAL, color="0.6", ls="--", lw=0.8)
        ax.set_xlabel("u"); ax.set_ylabel("chi_min"); ax.set_title("Newton steps through the equilibria")
        plt.tight_layout(); plt.show()
        print(f"notebook ran in {time.perf_counter() - T0:.1f} s")
    """),
]


# --------------------------------------------------------------------------
# (e) finite temperature: umbrella sampling and MBAR

THERMAL = [
    ("md", """
        # Finite temperature: F(χ) with error bars

        Umbrella sampling at a temperature kT (`jaxvesicle.thermal`, docs/thermal.md): each
        window runs overdamped Langevin dynamics (`integrators.Brownian`,
        `x += dt f/γ + sqrt(2 kT dt/γ) ξ`), records χ every few steps inside the jitted block, and
        MBAR (pymbar) combines the windows into F(χ) with its uncertainty. First the pipeline on a
        toy with a known answer (a particle in a double well), then the membrane.
    """),
    ("code", """
        # Small settings (the test suite runs these; about 40 s on a 2-core CPU)
        TOY_STEPS = 20_000          # steps per toy window
        LEVEL = 3                   # icosphere level of the membrane (paper: 4-5)
        TARGETS = [0.40, 0.43, 0.46]   # membrane windows chi*
        K_CHI = 5.0                 # umbrella stiffness (energy); windows of width sqrt(kT/k_chi)
        KT = 5e-4                   # kappa_b = 20 kT with Table 1's kappa_b = 0.01
        SAMPLE_STEPS = 1_500        # thermal steps sampled per membrane window
    """),
    ("md", """
        **For paper quality** set `LEVEL = 4`, `TARGETS` every 0.02 over the range of interest
        (at kT = 5e-4 and k_chi = 5 a window is about 0.01 wide in χ, so windows 0.1 apart do not
        overlap: `check_overlap` says so), and `SAMPLE_STEPS = 20_000` or more; or run
        `jaxvesicle landscape --temperature 5e-4 --k-chi 5 --targets 0.36:0.52:0.02`, which
        samples from each window's converged zero-temperature state.
    """),
    ("code", """
        %matplotlib inline
        import time

        import matplotlib.pyplot as plt
        import numpy as np

        from jaxvesicle import thermal as T
        from jaxvesicle import umbrella

        T0 = time.perf_counter()
        barrier, kT_toy, k_toy = 2.0, 0.5, 30.0
        toy_targets = np.linspace(-1.5, 1.5, 13)
        xs = T.double_well_windows(toy_targets, barrier=barrier, k_chi=k_toy, kT=kT_toy, n_steps=TOY_STEPS)
        edges = np.linspace(-1.3, 1.3, 21)
        toy = T.free_energy_profile(list(xs), toy_targets, k_chi=k_toy, kT=kT_toy, bins=edges)
        exact = T.double_well_free_energy(toy.chi, barrier=barrier)
        exact = exact - exact[np.argmin(toy.F)]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for w in range(len(toy_targets)):
            ax.hist(xs[w], bins=60, histtype="step", density=True, alpha=0.5)
        ax.set_xlabel("x"); ax.set_title("the toy's umbrella windows: histograms overlap")
        plt.tight_layout(); plt.show()
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.errorbar(toy.chi, toy.F / kT_toy, yerr=toy.dF / kT_toy, fmt="o", ms=3, capsize=2, label="MBAR")
        ax.plot(toy.chi, exact / kT_toy, "-", label="exact potential")
        ax.set_xlabel("x"); ax.set_ylabel("F / kT"); ax.legend(); ax.set_title("double well: F recovered")
        plt.tight_layout(); plt.show()
        z = (toy.F - exact) / np.where(toy.dF > 0, toy.dF, np.inf)
        print(f"toy: max |F - exact| / dF = {np.max(np.abs(z)):.2f} over {toy.chi.size} bins "
              f"({time.perf_counter() - T0:.0f} s)")
    """),
    ("md", """
        **The membrane.** Windows of a R_p = 0.3 particle outside the vesicle, started wrapped to
        their χ*, sampled at kT by `thermal.sample_windows` (the full 3-D forces, the exact
        gradient and the triangle-quadrature adhesion: the conditions under which the dynamics
        samples exp(−E/kT); the host remeshes between blocks). Per window: the statistical
        inefficiency g, the effective sample size, and whether neighbours overlap.
    """),
    ("code", """
        batch = umbrella.single_particle_windows(TARGETS, level=LEVEL, k_chi=K_CHI, adhesion_rule="quad4",
                                                 force_mode="autodiff")
        res = T.sample_windows(batch, kT=KT, equilibrate_steps=500, sample_steps=SAMPLE_STEPS, record_every=10)
        chis = [res.column("chi_0", w) for w in range(len(TARGETS))]
        for t, c, s in zip(TARGETS, chis, res.status):
            st = T.window_statistics(c, interval=10 * res.dt)
            print(f"chi* = {t:.2f}: <chi> = {st['mean']:.4f} +- {st['std']:.4f}  g = {st['g']:.1f}  "
                  f"ess = {st['ess']:.0f}  tau = {st['tau']:.3f}  ({s})")
        overlaps, warnings = T.check_overlap(chis, TARGETS, k_chi=K_CHI, kT=KT)
        print("neighbour overlaps:", np.round(overlaps, 3))
        for w in warnings:
            print("warning:", w)
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for t, c in zip(TARGETS, chis):
            ax.plot(np.arange(c.size) * 10 * res.dt, c, lw=0.8, label=f"chi* = {t}")
        ax.set_xlabel("time"); ax.set_ylabel("chi"); ax.legend(fontsize=7); ax.set_title("sampled chi")
        plt.tight_layout(); plt.show()
    """),
    ("code", """
        fe = T.free_energy_profile(chis, TARGETS, k_chi=K_CHI, kT=KT, kappa_b=0.01)
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.errorbar(fe.chi, fe.F_norm, yerr=fe.dF / (8 * np.pi * 0.01), fmt="o-", ms=3, capsize=2)
        ax.set_xlabel("chi"); ax.set_ylabel("F / 8 pi kappa_b"); ax.set_title(f"membrane F(chi) at kT = {KT}")
        plt.tight_layout(); plt.show()
        area = [res.column("area", w) for w in range(len(TARGETS))]
        eq = T.equipartition(area[0], stiffness=float(batch.params.kappa_a[0]), reference=float(batch.params.A0[0]),
                             kT=KT)
        print(f"area equipartition (kappa_a/A0) Var(A) / (kT/2) = {eq['ratio']:.2f} from ess = {eq['ess']:.0f} "
              "(the area mode of Table 1's kappa_a = 1 relaxes in ~3,000 steps: far more steps are needed)")
        print(f"notebook ran in {time.perf_counter() - T0:.1f} s")
    """),
]


NOTEBOOKS = {
    "01_geometry.ipynb": GEOMETRY,
    "02_landscape.ipynb": LANDSCAPE,
    "03_biconcave.ipynb": BICONCAVE,
    "04_differentiable.ipynb": DIFFERENTIABLE,
    "05_thermal.ipynb": THERMAL,
}


def build() -> dict:
    """``{file name: notebook}`` for every tour notebook (no outputs)."""
    return {name: _notebook(name.split(".")[0], spec) for name, spec in NOTEBOOKS.items()}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    check = "--check" in argv
    stale = []
    for name, nb in build().items():
        nbformat.validate(nb)
        text = nbformat.writes(nb) + "\n"
        path = HERE / name
        if check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
        else:
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(f"out of date with notebooks/build.py: {stale}; run `python notebooks/build.py`",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
