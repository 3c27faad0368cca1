"""ParaView output (`jaxvesicle.paraview`): the point data of a membrane file read back with
meshio against independent numbers, the particle spheres, and the .pvd collections."""
import meshio
import numpy as np
import pytest

import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import paraview as PV

R = 1.5


def _sphere(level=3):
    m = jv.icosphere(level, R)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_membrane_file_carries_curvatures_areas_normals_and_the_models_normal_force(tmp_path):
    x, f = _sphere()
    # area penalty only, A0 = 4 pi: on a sphere dA/dx_i = A_i K_i with K_i . n_i = 2 H_i = 2 / R, so
    # f_i . n_i / A_i = 2 kappa_a (A - A0) / A0 * 2 / R (the discrete total area A)
    params = D.make_params(kappa_a=1.0, A0=4 * np.pi)
    terms = D.Terms(bending=False, area=True)
    PV.save_membrane(tmp_path / "m.vtu", x, f, model=(params, terms), field_data={"time": 2.5})
    m = meshio.read(tmp_path / "m.vtu")
    pd = m.point_data
    assert set(PV.POINT_DATA) <= set(pd) and not any(k.startswith("d_") for k in pd)   # no particles
    np.testing.assert_allclose(m.points, x)
    np.testing.assert_array_equal(m.cells_dict["triangle"], f)
    # a sphere of radius R: H = 1/R, G = 1/R^2 (level 3: within 2% per vertex, exact on average for G)
    np.testing.assert_allclose(pd["H"], 1 / R, rtol=0.02)
    np.testing.assert_allclose(pd["G"], 1 / R ** 2, rtol=0.1)
    assert np.sum(pd["G"] * pd["vertex_area"]) == pytest.approx(4 * np.pi, rel=1e-12)   # Gauss-Bonnet
    # the vertex areas sum to the area of the triangles (computed here from the cross products)
    tri = x[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert pd["vertex_area"].sum() == pytest.approx(area, rel=1e-12)
    assert area == pytest.approx(4 * np.pi * R ** 2, rel=0.01)
    # outward unit normals: the radial direction
    np.testing.assert_allclose(np.linalg.norm(pd["normal"], axis=1), 1.0, rtol=1e-12)
    assert np.min(np.sum(pd["normal"] * x, axis=1) / np.linalg.norm(x, axis=1)) > 0.9999   # within 0.8 degrees
    expected = 2 * 1.0 * (area - 4 * np.pi) / (4 * np.pi) * 2 / R
    np.testing.assert_allclose(pd["normal_force_density"], expected, rtol=0.03)
    assert float(m.field_data["time"][0]) == 2.5


def test_distances_and_contact_masks_per_particle(tmp_path):
    x, f = _sphere()
    top = x[np.argmax(x[:, 2])]
    n = top / np.linalg.norm(top)
    Rp, rho = 0.3, 0.01
    c0 = top + (Rp + 0.005) * n                   # 0.005 from the top vertex: in contact (< 2 rho)
    c1 = -top * (1 + (Rp + 0.5) / R)              # 0.5 below the bottom vertex: no contact
    centers = np.array([c0, c1, [np.nan] * 3])    # the third is not placed yet
    params = D.make_params(radius=[Rp, Rp], rho=rho, kappa_a=1.0)
    terms = D.Terms(bending=True, area=True, n_particles=2)
    PV.save_membrane(tmp_path / "m.vtu", x, f, model=(params, terms), centers=centers, radii=[Rp, Rp, 0.2],
                     rho=[rho, rho, rho], active=[0, 1])
    pd = meshio.read(tmp_path / "m.vtu").point_data
    for p in range(2):
        d = np.sqrt(((x - centers[p]) ** 2).sum(axis=1)) - Rp
        np.testing.assert_allclose(pd[f"d_{p}"], d, rtol=1e-12)
        np.testing.assert_array_equal(pd[f"contact_{p}"], (d < 0.02).astype(np.uint8))
    i_top = int(np.argmax(x[:, 2]))
    assert pd["d_0"][i_top] == pytest.approx(0.005, abs=1e-12) and pd["contact_0"][i_top] == 1
    assert 1 <= pd["contact_0"].sum() < 10 and pd["contact_1"].sum() == 0
    assert pd["d_1"].min() == pytest.approx(0.5, abs=1e-12)
    assert np.isnan(pd["d_2"]).all() and pd["contact_2"].sum() == 0     # not placed: NaN, no contact
    # the normal force density is the model's: with the particle in contact it differs from the
    # particle-free model's at the contact, and not where the Morse well has decayed (d > 50 rho)
    free = PV.normal_force_density(x, f, D.make_params(kappa_a=1.0), D.Terms(bending=True, area=True))
    changed = np.abs(pd["normal_force_density"] - free) > 1e-9 * np.abs(free).max()
    assert changed[pd["contact_0"] == 1].all() and not changed[pd["d_0"] > 0.5].any()
    with pytest.raises(ValueError, match="the model has 2 particles, 3 centres were given"):
        PV.normal_force_density(x, f, params, terms, centers)


def test_particle_file_holds_one_sphere_per_placed_particle(tmp_path):
    c = np.array([[0.0, 0.0, 1.3], [np.nan] * 3, [1.0, -2.0, 0.5]])
    r = np.array([0.3, 0.2, 0.1])
    assert PV.save_particles(tmp_path / "p.vtu", c, r)
    m = meshio.read(tmp_path / "p.vtu")
    pd = m.point_data
    assert sorted(set(pd["particle"].tolist())) == [0, 2]      # the unplaced one is left out
    for p in (0, 2):
        pts = m.points[pd["particle"] == p]
        np.testing.assert_allclose(np.linalg.norm(pts - c[p], axis=1), r[p], rtol=1e-12)
        np.testing.assert_allclose(pd["radius"][pd["particle"] == p], r[p])
        np.testing.assert_allclose(pd["center"][pd["particle"] == p], np.broadcast_to(c[p], pts.shape))
    assert m.cells_dict["triangle"].shape == (2 * 20 * 4 ** PV.PARTICLE_LEVEL, 3)
    assert not PV.save_particles(tmp_path / "none.vtu", np.full((1, 3), np.nan), [0.3])
    assert not (tmp_path / "none.vtu").exists()


def test_pvd_collection_round_trips_its_times_and_paths(tmp_path):
    import xml.etree.ElementTree as ET

    entries = [(0.0, "snapshots/snap_0000.vtu"), (1.25, "snapshots/snap_0001.vtu"), (3.0, "a&b.vtu")]
    PV.write_pvd(tmp_path / "s.pvd", entries)
    root = ET.parse(tmp_path / "s.pvd").getroot()
    assert root.get("type") == "Collection"
    assert PV.read_pvd(tmp_path / "s.pvd") == entries
    # one dataset per time: of two at the same time (a stage's end, the next one's start) the later
    PV.write_pvd(tmp_path / "d.pvd", [(0.0, "a.vtu"), (3.0, "end1.vtu"), (3.0, "start2.vtu"), (4.0, "b.vtu")])
    assert PV.read_pvd(tmp_path / "d.pvd") == [(0.0, "a.vtu"), (3.0, "start2.vtu"), (4.0, "b.vtu")]
    with pytest.raises(ValueError, match="timestep must be finite"):
        PV.write_pvd(tmp_path / "bad.pvd", [(float("nan"), "x.vtu")])
