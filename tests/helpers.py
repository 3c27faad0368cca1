"""Small shapes shared by the tests, and a loader for the repository's scripts."""
import importlib.util
import pathlib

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


def sphere_windows(W=2, kappa_a=10.0):
    """W free level-2 icospheres as a `umbrella.WindowBatch` (no particle, the area penalty of
    ``kappa_a`` about the mesh's own area A0, exact gradient): the thermal sampler's equipartition
    and resume tests. Returns ``(batch, A0)``."""
    import jax

    from jaxvesicle import dynamics as D
    from jaxvesicle import umbrella as U
    from jaxvesicle.geometry import total_area

    m = jv.icosphere(2)
    A0 = float(total_area(m.vertices, m.faces))
    p = D.make_params(kappa_a=kappa_a, A0=A0)
    params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), p)
    st = D.State(x=jnp.asarray(np.stack([np.asarray(m.vertices)] * W)), centers=jnp.zeros((W, 0, 3)),
                 step=jnp.zeros(W, jnp.int64), time=jnp.zeros(W))
    return U.WindowBatch(state=st, faces=np.stack([np.asarray(m.faces, np.int32)] * W), params=params,
                         terms=D.Terms(force_mode="autodiff"), targets=np.zeros((W, 0))), A0


ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_script(relpath, name=None):
    """Import a script of the repository that is not in a package (``"benchmarks/peers.py"``) as a
    fresh module named ``name`` (default: the file's stem)."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(name or path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
