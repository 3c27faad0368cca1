"""Figures: files are written, axes and colorbars are what they claim, bad inputs are named."""
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import driver
from jaxvesicle.plots import plot_mesh, plot_timeseries

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sphere():
    return jv.icosphere(2)


def _is_png(path):
    return path.stat().st_size > 2000 and path.read_bytes()[:8] == PNG_MAGIC


def _polygons(ax):
    """The one Poly3DCollection, projected (its 2D paths exist once the figure is drawn)."""
    import io

    ax.figure.savefig(io.BytesIO(), format="png")
    (coll,) = ax.collections
    return coll


def test_mesh_coloured_by_mean_curvature(sphere, tmp_path):
    out = tmp_path / "sphere.png"
    fig = plot_mesh(sphere.vertices, sphere.faces, path=out, title="unit sphere")
    assert _is_png(out)
    assert not list(tmp_path.glob("*.partial*"))
    ax3d, cbar = fig.axes
    assert ax3d.name == "3d" and ax3d.get_title() == "unit sphere"
    assert "mean curvature" in cbar.get_ylabel()
    # H = +1/R on the unit sphere (SPEC sign convention): the bar spans ~1 (measured 1 - 2e-15 to
    # 1 + 1.4e-4 on the level-2 icosphere; margin 7x)
    lo, hi = cbar.get_ylim()
    assert 1 - 1e-3 < lo <= hi < 1 + 1e-3
    assert len(_polygons(ax3d).get_paths()) == sphere.n_faces
    # equal aspect: a cube of limits
    spans = [np.ptp(lim) for lim in (ax3d.get_xlim(), ax3d.get_ylim(), ax3d.get_zlim())]
    np.testing.assert_allclose(spans, spans[0], rtol=1e-12)


def test_face_colour_is_the_mean_of_its_vertices(sphere):
    from matplotlib import colormaps
    from matplotlib.colors import TwoSlopeNorm

    vals = np.asarray(sphere.vertices)[:, 2]           # z changes sign: the documented diverging map
    fig = plot_mesh(sphere.vertices, sphere.faces, color=vals, shade=False, label="z")
    ax3d, cbar = fig.axes
    assert cbar.get_ylabel() == "z"
    np.testing.assert_allclose(cbar.get_ylim(), (vals.min(), vals.max()))
    norm = TwoSlopeNorm(0.0, vals.min(), vals.max())
    expect = colormaps["coolwarm"](norm(vals[sphere.faces].mean(axis=1)))
    got = _polygons(ax3d).get_facecolor()
    # Poly3DCollection reorders faces by depth: compare the sorted colours
    np.testing.assert_allclose(np.sort(got[:, :3], axis=0), np.sort(expect[:, :3], axis=0), atol=1e-12)


def test_shared_colour_limits_clip_and_colorbar_can_be_left_out(sphere):
    from matplotlib import colormaps

    vals = np.asarray(sphere.vertices)[:, 2]
    fig = plot_mesh(sphere.vertices, sphere.faces, color=vals, clim=(0.0, 0.5), shade=False)
    ax3d, cbar = fig.axes
    np.testing.assert_allclose(cbar.get_ylim(), (0.0, 0.5))      # no sign change: sequential map
    got = _polygons(ax3d).get_facecolor()
    vmax = colormaps["viridis"](1.0)
    top = vals[sphere.faces].mean(axis=1) > 0.5                   # beyond the limit: clipped
    assert np.sum(np.all(np.isclose(got, vmax), axis=1)) == top.sum()
    fig = plot_mesh(sphere.vertices, sphere.faces, color=vals, clim=(-1, 1), colorbar=False)
    assert len(fig.axes) == 1
    # one shared bar for a row of pictures
    from matplotlib.figure import Figure

    fig = Figure()
    row = [fig.add_subplot(1, 3, i + 1, projection="3d") for i in range(3)]
    for i, ax in enumerate(row):
        plot_mesh(sphere.vertices, sphere.faces, color=vals, ax=ax, clim=(-1, 1),
                  colorbar=row if i == 2 else False)
    assert len(fig.axes) == 4 and "mean curvature" not in fig.axes[3].get_ylabel()
    for bad in [(1.0, 0.0), (0.0, np.inf), (1.0,)]:
        with pytest.raises(ValueError, match="clim must be"):
            plot_mesh(sphere.vertices, sphere.faces, clim=bad)


def test_uniform_colour_has_no_colorbar_and_particles_are_drawn(sphere):
    centers = np.array([[0.0, 0.0, 1.3], [1.5, 0.0, 0.0]])
    fig = plot_mesh(sphere.vertices, sphere.faces, color=None, centers=centers, radii=[0.3, 0.5])
    (ax3d,) = fig.axes
    n_sphere = jv.icosphere(2).n_faces
    assert len(_polygons(ax3d).get_paths()) == sphere.n_faces + 2 * n_sphere
    # limits include the particles (x reaches 1.5 + 0.5), still a cube
    assert ax3d.get_xlim()[1] >= 2.0 - 1e-12
    spans = [np.ptp(lim) for lim in (ax3d.get_xlim(), ax3d.get_ylim(), ax3d.get_zlim())]
    np.testing.assert_allclose(spans, spans[0], rtol=1e-12)


def test_mesh_into_given_axes(sphere):
    from matplotlib.figure import Figure

    fig = Figure()
    axes = [fig.add_subplot(1, 2, i + 1, projection="3d") for i in range(2)]
    out = plot_mesh(sphere.vertices, sphere.faces, ax=axes[1], view=(0, 0))
    assert out is fig
    assert len(axes[1].collections) == 1 and not axes[0].collections
    assert axes[1].elev == 0 and axes[1].azim == 0
    with pytest.raises(ValueError, match="3D axes"):
        plot_mesh(sphere.vertices, sphere.faces, ax=fig.add_subplot(2, 2, 4))


def test_mesh_bad_inputs_are_named(sphere):
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    with pytest.raises(ValueError, match=r"vertices must be a \(V, 3\) array.*\(162, 2\)"):
        plot_mesh(v[:, :2], f)
    with pytest.raises(ValueError, match=r"faces must be a \(F, 3\)"):
        plot_mesh(v, f[:, :2])
    with pytest.raises(ValueError, match="only 100 vertices"):
        plot_mesh(v[:100], f)
    with pytest.raises(ValueError, match="integer"):
        plot_mesh(v, f.astype(float))
    bad = v.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        plot_mesh(bad, f)
    with pytest.raises(ValueError, match=r"one value per vertex, shape \(162,\), got shape \(161,\)"):
        plot_mesh(v, f, color=np.ones(161))
    with pytest.raises(ValueError, match="color must be 'H'"):
        plot_mesh(v, f, color="G")
    with pytest.raises(ValueError, match="without radii"):
        plot_mesh(v, f, centers=[[0, 0, 1.3]])
    with pytest.raises(ValueError, match="without centers"):
        plot_mesh(v, f, radii=[0.3])
    with pytest.raises(ValueError, match=r"radii must have shape \(2,\)"):
        plot_mesh(v, f, centers=np.zeros((2, 3)), radii=[0.3, 0.3, 0.3])
    with pytest.raises(ValueError, match=r"centers must be a \(P, 3\)"):
        plot_mesh(v, f, centers=np.zeros((2, 2)), radii=[0.3, 0.3])
    with pytest.raises(ValueError, match="radii positive"):
        plot_mesh(v, f, centers=np.zeros((1, 3)), radii=[-0.3])


def _fake_history(n=12, two=True):
    t = np.arange(n) * 1.0
    rows = []
    for i in range(n):
        r = {"block": i, "time": t[i], "chi_0": 0.05 * i / n + 0.1, "E_total": -1.0}
        if two:
            r["chi_1"] = 0.02 * i / n
            r["distance"] = 1.5 - 0.05 * i
        rows.append(r)
    return rows


def test_timeseries_rows_and_columns_agree(tmp_path):
    rows = _fake_history()
    out = tmp_path / "chi.png"
    fig = plot_timeseries(rows, path=out, contact=0.6)
    assert _is_png(out)
    ax_chi, ax_d = fig.axes
    assert ax_chi.get_ylabel() == r"$\chi_{eff}$" and "distance" in ax_d.get_ylabel()
    chi_lines = ax_chi.get_lines()
    assert [ln.get_label() for ln in chi_lines] == ["particle 1", "particle 2"]
    np.testing.assert_allclose(chi_lines[1].get_ydata(), [r["chi_1"] for r in rows])
    d_lines = ax_d.get_lines()
    np.testing.assert_allclose(d_lines[0].get_ydata(), [r["distance"] for r in rows])
    assert any(np.allclose(ln.get_ydata(), 0.6) for ln in d_lines[1:])     # contact line
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    fig2 = plot_timeseries(cols)
    for a, b in zip(fig.axes[0].get_lines(), fig2.axes[0].get_lines()):
        np.testing.assert_array_equal(a.get_xydata(), b.get_xydata())


def test_timeseries_one_particle_has_one_panel():
    fig = plot_timeseries(_fake_history(two=False))
    (ax,) = fig.axes
    assert len(ax.get_lines()) == 1 and ax.get_xlabel() == r"time $t$"


def test_timeseries_bad_inputs_are_named():
    with pytest.raises(ValueError, match="history is empty"):
        plot_timeseries([])
    with pytest.raises(ValueError, match="no 'time' column"):
        plot_timeseries([{"chi_0": 0.1}])
    with pytest.raises(ValueError, match=r"no chi_<i> column"):
        plot_timeseries([{"time": 0.0, "E_total": 1.0}])
    rows = _fake_history(3)
    del rows[2]["chi_1"]
    with pytest.raises(ValueError, match="row 2 has no 'chi_1'"):
        plot_timeseries(rows)
    with pytest.raises(ValueError, match="equal lengths"):
        plot_timeseries({"time": [0, 1, 2], "chi_0": [0.1, 0.2]})
    with pytest.raises(ValueError, match="list of dict rows"):
        plot_timeseries([(0.0, 0.1)])


@pytest.mark.slow  # ~10 s of compilation; notebook 03 (CI) plots a real one-particle history
def test_timeseries_of_a_real_relax_history(tmp_path):
    # two particles touching a level-1 sphere: the keys relax really writes
    m = jv.icosphere(1)
    state = D.init_state(m.vertices, np.array([[0.0, 0.0, 1.31], [0.0, 0.0, -1.31]]))
    params = D.make_params(radius=[0.3, 0.3], dt=0.002)
    terms = D.Terms(bending=False, area=False, n_particles=2, frame="space")  # cheap to compile
    res = driver.relax(state, m.faces, params, terms, block_steps=5, max_steps=15, remesh_every=0)
    fig = plot_timeseries(res.history, path=tmp_path / "relax.png", contact=0.6)
    assert len(fig.axes) == 2 and _is_png(tmp_path / "relax.png")
    np.testing.assert_allclose(fig.axes[1].get_lines()[0].get_ydata(),
                               [r["distance"] for r in res.history])
    fig = plot_mesh(res.state.x, res.faces, centers=res.state.centers, radii=[0.3, 0.3],
                    path=tmp_path / "mesh.png")
    assert _is_png(tmp_path / "mesh.png") and len(fig.axes) == 2


def test_plot_landscape_keeps_a_backend_already_in_use(tmp_path):
    # a notebook kernel has pyplot on its inline backend: switching it to Agg
    # would stop the notebook's later figures from showing
    import matplotlib
    import matplotlib.pyplot as plt

    from jaxvesicle.plots import plot_landscape

    before = matplotlib.get_backend()
    plt.switch_backend("pdf")
    try:
        rows = [{"chi": 0.1, "E_total_norm": 0.9, "E_bending_norm": 1.0, "converged": True},
                {"chi": 0.5, "E_total_norm": 1.1, "E_bending_norm": 1.5, "converged": False}]
        plot_landscape(rows, tmp_path / "landscape.png")
        assert matplotlib.get_backend() == "pdf"
        assert _is_png(tmp_path / "landscape.png")
    finally:
        plt.switch_backend(before)
