"""The public kernels check what they are given (issue 21, item 6): `geometry.check_mesh_arrays`
at the top of the geometry, energy and force functions and of `dynamics.energy_terms` /
`compute_forces` refuses a ``(V, 2)`` array, float faces, a list or a misshapen centre with a
ValueError naming the argument, at trace time only (the compiled program is unchanged)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import dynamics as D
from jaxvesicle import energies as E
from jaxvesicle import forces as Fo
from jaxvesicle import geometry as G
from jaxvesicle.mesh import icosphere

M = icosphere(1)
X = jnp.asarray(M.vertices)
F = jnp.asarray(M.faces)
C = jnp.asarray([0.0, 0.0, 1.3])

# every public function of (vertices, faces[, center]) and its extra arguments
MESH_FUNCTIONS = [
    (G.compute_geometry, ()), (G.gradient_geometry, ()), (G.face_data, ()), (G.face_areas, ()),
    (G.face_normals, ()), (G.cotangents, ()), (G.corner_angles, ()), (G.vertex_areas, ()),
    (G.vertex_normals, ()), (G.mean_curvature_vector, ()), (G.mean_curvature, ()),
    (G.gaussian_curvature, ()), (G.total_area, ()), (G.enclosed_volume, ()), (G.mean_edge_length, ()),
    (G.area_gradient, ()), (G.volume_gradient, ()),
    (E.bending, (0.01,)), (E.area, (1.0, 12.0)), (E.volume, (2.0, 4.0)), (E.tether, (0.05, 0.1, 0.3, 0.2)),
    (Fo.bending, (0.01,)), (Fo.area, (1.0, 12.0)), (Fo.volume, (2.0, 4.0)),
]
CENTER_FUNCTIONS = [
    (E.adhesion, (0.3, 0.2, 0.01)), (E.wrapping_fraction, (0.3, 0.01)), (E.adhesion_quadrature, (0.3, 0.2, 0.01)),
    (Fo.adhesion, (0.3, 0.2, 0.01)), (Fo.adhesion_on_particle, (0.3, 0.2, 0.01)),
]


def _name(fn):
    return f"{fn.__module__.rsplit('.', 1)[-1]}.{fn.__name__}"


BAD_MESH = [
    (lambda: (X[:, :2], F), r"vertices must have shape \(V, 3\), got shape \(42, 2\)"),
    (lambda: (X.T, F), r"vertices must have shape \(V, 3\), got shape \(3, 42\); if it is transposed, pass "
                       r"vertices\.T"),
    (lambda: (X, F.astype(jnp.float64)), r"faces must be an integer array, got dtype float64\. Fix: pass "
                                         r"faces\.astype\(jnp\.int32\)"),
    (lambda: (M.vertices.tolist(), F), r"vertices must be a \(V, 3\) floating array, got a list"),
    (lambda: (X, M.faces.tolist()), r"faces must be a \(F, 3\) integer array, got a list"),
    (lambda: (X.astype(jnp.int64), F), r"vertices must be a floating array, got dtype int64"),
    (lambda: (X, F[:, :2]), r"faces must have shape \(F, 3\), got shape \(80, 2\)"),
]


@pytest.mark.parametrize("fn, extra", MESH_FUNCTIONS + CENTER_FUNCTIONS, ids=lambda v: getattr(v, "__name__", ""))
@pytest.mark.parametrize("bad, msg", BAD_MESH, ids=["V2", "transposed", "float-faces", "list", "list-faces",
                                                      "int-vertices", "F2"])
def test_bad_mesh_arrays_are_refused_naming_the_argument(fn, extra, bad, msg):
    x, f = bad()
    args = (x, f, C, *extra) if (fn, extra) in CENTER_FUNCTIONS else (x, f, *extra)
    with pytest.raises(ValueError, match=f"^{_name(fn)}: {msg}"):
        fn(*args)


@pytest.mark.parametrize("fn, extra", CENTER_FUNCTIONS, ids=lambda v: getattr(v, "__name__", ""))
@pytest.mark.parametrize("center, msg", [
    ([0.0, 0.0, 1.3], r"center must be a \(3,\) floating array, got a list"),
    (jnp.zeros(2), r"center must have shape \(3,\), got shape \(2,\)"),
    (jnp.zeros((1, 3)), r"center must have shape \(3,\), got shape \(1, 3\)"),
    (jnp.asarray([0, 0, 2]), r"center must be a floating array, got dtype int"),
])
def test_bad_centres_are_refused(fn, extra, center, msg):
    with pytest.raises(ValueError, match=f"^{_name(fn)}: {msg}"):
        fn(X, F, center, *extra)


def test_energy_terms_and_forces_check_vertices_faces_and_centres():
    p, t = D.make_params(radius=[0.3]), D.Terms(n_particles=1)
    for fn in (D.energy_terms, D.compute_forces):
        with pytest.raises(ValueError, match=rf"^dynamics.{fn.__name__}: centers must have shape \(P, 3\), got "
                                             r"shape \(1, 2\)"):
            fn(X, jnp.zeros((1, 2)), F, p, t)
        with pytest.raises(ValueError, match=rf"^dynamics.{fn.__name__}: vertices must have shape"):
            fn(X[:, :2], C[None], F, p, t)
        with pytest.raises(ValueError, match=rf"^dynamics.{fn.__name__}: faces must be an integer array"):
            fn(X, C[None], F * 1.0, p, t)
    with pytest.raises(ValueError, match=r"^energies.excluded_volume: centers must be a \(P, 3\) floating array"):
        E.excluded_volume([[0.0, 0.0, 0.0]], jnp.ones(1), 1.0)


def test_a_geometry_argument_must_be_a_geometry():
    with pytest.raises(ValueError, match=r"^energies.bending_from_geometry: geom must be the Geometry of the mesh, "
                                         r"got an object of type ArrayImpl\. Fix: pass compute_geometry"):
        E.bending_from_geometry(X, 0.01)
    with pytest.raises(ValueError, match=r"^forces.bending_from_geometry: geom must be the Geometry"):
        Fo.bending_from_geometry((X, F), F, 0.01)


def test_good_inputs_of_every_kind_pass():
    """numpy arrays, float32, unsigned and int64 faces, traced arrays under jit and vmap."""
    for v, f in ((M.vertices, M.faces), (M.vertices.astype(np.float32), M.faces.astype(np.uint32)),
                 (X, F.astype(jnp.int64)), (M.vertices, M.faces.astype(np.int8))):
        G.check_mesh_arrays(v, f, center=np.zeros(3), centers=np.zeros((0, 3)))
    G.check_mesh_arrays(None, None)                                              # nothing given: nothing checked
    area = jax.jit(G.total_area)
    a = float(area(X, F))
    assert float(G.total_area(M.vertices, M.faces)) == pytest.approx(a)          # numpy, eagerly
    assert float(area(X, F.astype(jnp.uint32))) == pytest.approx(a)
    xs = jnp.stack([X, 2.0 * X])
    np.testing.assert_allclose(jax.jit(jax.vmap(G.total_area, in_axes=(0, None)))(xs, F), [a, 4 * a], rtol=1e-12)
    assert np.isfinite(float(jax.jit(E.adhesion)(X, F, C, 0.3, 0.2, 0.01)))


def test_the_check_runs_at_trace_time_only(monkeypatch):
    """Under jit the check is Python on static shapes: the program is the same without it, and
    a wrong shape is refused when the function is traced, before XLA sees anything."""
    with pytest.raises(ValueError, match=r"^geometry.total_area: vertices must have shape"):
        jax.jit(G.total_area)(X[:, :2], F)
    checked = {fn: str(jax.make_jaxpr(fn)(X, F, *a)) for fn, a in ((G.compute_geometry, ()), (E.bending, (0.01,)),
                                                                    (Fo.bending, (0.01,)))}
    for mod in (G, E, Fo):
        monkeypatch.setattr(mod, "check_mesh_arrays", lambda *a, **k: None)
    for fn, a in ((G.compute_geometry, ()), (E.bending, (0.01,)), (Fo.bending, (0.01,))):
        assert str(jax.make_jaxpr(fn)(X, F, *a)) == checked[fn], fn.__name__
