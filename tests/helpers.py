"""Small shapes shared by the tests."""
import jax.numpy as jnp
import numpy as np

import jaxvesicle as jv


def sphere(level, radius=1.0, dtype=np.float64):
    m = jv.icosphere(level, radius)
    return jnp.asarray(m.vertices, dtype), jnp.asarray(m.faces)


def ellipsoid(level, axes=(1.0, 1.0, 1.5), dtype=np.float64):
    m = jv.icosphere(level)
    return jnp.asarray(m.vertices * np.asarray(axes), dtype), jnp.asarray(m.faces)


def perturbed_sphere(level, amplitude=0.02, seed=0):
    """Icosphere with random radial and tangential jitter (a rough, irregular mesh)."""
    m = jv.icosphere(level)
    r = np.random.default_rng(seed)
    x = m.vertices * (1.0 + amplitude * r.standard_normal((m.n_vertices, 1)))
    x = x + 0.5 * amplitude * r.standard_normal(x.shape) * np.mean(np.linalg.norm(x, axis=1)) / (2 ** level)
    return jnp.asarray(x), jnp.asarray(m.faces)


def rel_l2(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
