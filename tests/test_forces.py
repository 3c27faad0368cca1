import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import energies, forces
from helpers import ellipsoid, perturbed_sphere, rel_l2, sphere

KB = 0.01
SHAPES = {"sphere": lambda: sphere(3), "perturbed": lambda: perturbed_sphere(3, 0.03)}


@pytest.mark.parametrize("shape", SHAPES)
def test_area_force_is_exact(shape):
    x, f = SHAPES[shape]()
    A0 = 4 * np.pi * 1.1
    a = forces.area(x, f, 1.0, A0)
    b = forces.autodiff(energies.area)(x, f, 1.0, A0)
    assert rel_l2(a, b) < 1e-10


@pytest.mark.parametrize("shape", SHAPES)
def test_volume_force_is_exact(shape):
    x, f = SHAPES[shape]()
    a = forces.volume(x, f, 2.0, 3.0)
    b = forces.autodiff(energies.volume)(x, f, 2.0, 3.0)
    assert rel_l2(a, b) < 1e-10


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("height,rho", [(1.3, 0.01), (1.25, 0.05), (1.2, 0.02)])
def test_adhesion_force_is_exact(shape, height, rho):
    x, f = SHAPES[shape]()
    c = jnp.array([0.05, -0.02, height])
    U = energies.adhesion_strength(2.0, KB, 0.3)
    a = forces.adhesion(x, f, c, 0.3, U, rho)
    b = forces.autodiff(energies.adhesion)(x, f, c, 0.3, U, rho)
    assert float(jnp.linalg.norm(b)) > 0
    assert rel_l2(a, b) < 1e-10


def test_particle_reaction_force():
    x, f = perturbed_sphere(3, 0.03)
    c = jnp.array([0.05, -0.02, 1.25])
    U = energies.adhesion_strength(2.0, KB, 0.3)
    fp = forces.adhesion_on_particle(x, f, c, 0.3, U, 0.02)
    assert fp.shape == (3,)
    # areas do not depend on c, so the Morse part is exactly -dE_ad/dc
    ref = -jax.grad(energies.adhesion, argnums=2)(x, f, c, 0.3, U, 0.02)
    np.testing.assert_allclose(fp, ref, rtol=1e-10, atol=1e-14)
    # Newton's third law: area variations are translation invariant, so the
    # membrane's total adhesion force balances the particle's
    fm = forces.adhesion(x, f, c, 0.3, U, 0.02)
    np.testing.assert_allclose(jnp.sum(fm, 0), -fp, atol=1e-12 * float(jnp.abs(fm).max()))


def test_bending_force_sign_and_convergence_on_ellipsoid():
    """Eq. (8) vs -grad E_b: measured relative L2 difference per level.

    Measured (axes 1:1:1.5): level 2 0.134, 3 0.0553, 4 0.0259, 5 0.0110
    (level 6: 0.0043) -- between first and second order in the edge length.
    """
    diffs, cosines = [], []
    for level in (3, 4, 5):
        x, f = ellipsoid(level)
        a = forces.bending(x, f, KB)
        b = forces.autodiff(energies.bending)(x, f, KB)
        diffs.append(rel_l2(a, b))
        cosines.append(float(jnp.sum(a * b) / jnp.linalg.norm(a) / jnp.linalg.norm(b)))
    print("eq. (8) vs -grad E_b, rel. L2 by level 3,4,5:", diffs)
    assert cosines[0] > 0.99  # eq. (8) as printed points along -grad E_b
    assert diffs[0] > diffs[1] > diffs[2]
    assert diffs[1] / diffs[2] > 1.8
    assert diffs[2] < 0.02


def test_bending_force_vanishes_on_sphere():
    # H0 = 0 on a sphere: H^2 - G -> 0 and Lap H = 0 up to discretisation
    maxes = [float(jnp.max(jnp.abs(forces.bending(*sphere(L), KB)))) for L in (3, 4, 5)]
    # measured 5.5e-6, 6.6e-7, 1.2e-7 (a typical ellipsoid force is ~1e-2)
    assert maxes[0] > maxes[1] > maxes[2]
    assert maxes[2] < 1e-6
    # and spheres of any radius are stationary with H0 = 1/R
    x, f = sphere(4, 2.0)
    assert float(jnp.max(jnp.abs(forces.bending(x, f, KB, H0=0.5)))) < 1e-6


def test_kappa_G_gives_no_force():
    x, f = ellipsoid(3)
    g = forces.autodiff(energies.bending)(x, f, KB, 0.0, 0.7) - forces.autodiff(energies.bending)(x, f, KB)
    assert float(jnp.max(jnp.abs(g))) < 1e-13   # measured 1.1e-14, margin 9x
    np.testing.assert_array_equal(forces.bending(x, f, KB, 0.0, 0.7), forces.bending(x, f, KB))


@pytest.mark.parametrize("fn", ["bending", "area", "volume", "adhesion"])
def test_float32_matches_float64(fn):
    x64, f = perturbed_sphere(3, 0.02)
    x32 = x64.astype(jnp.float32)
    c = jnp.array([0.0, 0.0, 1.3])
    U = energies.adhesion_strength(2.0, KB, 0.3)
    args = {"bending": (KB,), "area": (1.0, 4 * np.pi * 1.05), "volume": (2.0, 3.9),
            "adhesion": (c, 0.3, U, 0.01)}[fn]
    a64 = getattr(forces, fn)(x64, f, *args)
    args32 = tuple(jnp.asarray(a, jnp.float32) for a in args)
    a32 = getattr(forces, fn)(x32, f, *args32)
    assert a32.dtype == jnp.float32
    # float32 round-off through the cotangent sums: measured rel. L2 8.4e-7 (bending), 7.5e-6 (area),
    # 2.9e-7 (volume), 5.1e-6 (adhesion); margin about 6x
    tol = {"bending": 5e-6, "area": 5e-5, "volume": 2e-6, "adhesion": 3e-5}[fn]
    assert rel_l2(a32.astype(jnp.float64), a64) < tol


def test_force_functions_trace_once():
    x, f = sphere(3)
    n = []

    @jax.jit
    def all_forces(y, kb, ka, kv, c, U):
        n.append(1)
        return (forces.bending(y, f, kb) + forces.area(y, f, ka, 12.0) + forces.volume(y, f, kv, 4.0)
                + forces.adhesion(y, f, c, 0.3, U, 0.01))

    for k in (0.01, 0.1):
        all_forces(x, k, 1.0, 2.0 * k, jnp.array([0.0, 0, 1.3 + k]), 0.2).block_until_ready()
    assert len(n) == 1


def test_total_is_the_sum_of_the_public_terms():
    from jaxvesicle import forces as Fo
    from jaxvesicle.mesh import icosphere

    m = icosphere(2)
    rng = np.random.default_rng(3)
    x = jnp.asarray(np.asarray(m.vertices) * (1 + 0.03 * rng.standard_normal((m.n_vertices, 1))))
    f = jnp.asarray(m.faces)
    c = jnp.asarray([0.0, 0.0, 1.25])
    kw = dict(kappa_b=0.01, H0=0.1, kappa_a=1.0, A0=12.0, kappa_v=2.0, V0=4.0, center=c, radius=0.3, U=0.2,
              rho=0.05)
    ref = (Fo.bending(x, f, 0.01, 0.1) + Fo.area(x, f, 1.0, 12.0) + Fo.volume(x, f, 2.0, 4.0)
           + Fo.adhesion(x, f, c, 0.3, 0.2, 0.05))
    got = jax.jit(lambda x: Fo.total(x, f, **kw))(x)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(ref))))
    np.testing.assert_allclose(Fo.total(x, f, kappa_a=1.0, A0=12.0), Fo.area(x, f, 1.0, 12.0), rtol=1e-13)
    assert float(jnp.max(jnp.abs(ref))) > 1e-3          # the adhesion acts: the particle is in range
    with pytest.raises(ValueError, match="center, radius, U and rho together"):
        Fo.total(x, f, center=c, radius=0.3)
