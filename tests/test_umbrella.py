import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxvesicle import dynamics as D
from jaxvesicle import engine
from jaxvesicle import umbrella as U
from jaxvesicle.driver import push_out_of_particles


def test_windows_are_a_batch_with_own_faces_and_targets():
    b = U.single_particle_windows([0.2, 0.4, 0.6], radius=0.3, side="inside", level=2, start="touching")
    assert b.state.x.shape == (3, 162, 3) and b.faces.shape == (3, 320, 3)
    np.testing.assert_allclose(np.asarray(b.params.chi_target)[:, 0], [0.2, 0.4, 0.6])
    np.testing.assert_allclose(np.asarray(b.state.centers)[:, 0], [[0, 0, 0.7]] * 3)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_wrapped_windows_start_at_their_targets(side):
    from jaxvesicle.shapes import wrapped_vesicle

    targets = [0.2, 0.5, 0.8]
    b = U.single_particle_windows(targets, radius=0.3, side=side, level=3)   # the default start: wrapped
    assert b.state.x.shape == (3, 642, 3) and b.faces.shape == (3, 1280, 3)
    m, c = wrapped_vesicle(3, 0.3, side, 0.5)
    np.testing.assert_array_equal(np.asarray(b.state.x)[1], m.vertices)
    np.testing.assert_array_equal(b.faces[1], m.faces)
    np.testing.assert_allclose(np.asarray(b.state.centers)[1, 0], c)
    assert len({float(z) for z in np.asarray(b.state.centers)[:, 0, 2]}) == 3   # one centre per window
    e, chi = engine.energy_terms_jit(b.state.x[2], b.state.centers[2], jnp.asarray(b.faces[2]),
                                     engine.window(b.params, 2), t=b.terms)
    assert abs(float(chi[0]) - 0.8) < 0.03


def test_wrapped_start_refuses_a_mesh_too_coarse_for_its_neck():
    with pytest.raises(ValueError, match="too coarse|straddles"):
        U.single_particle_windows([0.9], radius=0.4, side="inside", level=1)
    with pytest.raises(ValueError, match="start must be one of"):
        U.single_particle_windows([0.5], level=2, start="flat")


def test_a_diverging_window_does_not_stop_the_others():
    # level 3: the Morse well's Euler limit there is dt ~ 0.02 (level 2: ~0.006)
    b = U.single_particle_windows([0.1, 0.1], radius=0.3, level=3)
    dt = np.array([0.01, 1e4])
    b = dataclasses.replace(b, params=dataclasses.replace(b.params, dt=jnp.asarray(dt)))
    out = U.run_windows(b, route="euler", block_steps=20, max_steps=100, remesh_every=2)
    assert out[1]["status"] == "diverged: NaN/inf at step 5 (block 1)"   # measured
    assert out[0]["status"] == "step budget"   # measured: last block's energy rate 2.6e-3, 26x e_tol (1e-4)
    assert np.isfinite(out[0]["E_total"]) and np.all(np.isfinite(out[1]["x"]))


def test_a_window_whose_fire_step_collapsed_is_stalled_not_converged():
    from jaxvesicle import integrators as I

    collapsed = I.Fire(dt_max_factor=1e-9, f_dec=1e-9)   # a stalled FIRE: its step falls to 1e-11 dt
    b = U.single_particle_windows([0.1], radius=0.3, level=2, start="touching")
    out = U.run_windows(b, route=collapsed, block_steps=9, max_steps=900, remesh_every=0)
    assert out[0]["status"] == "stalled" and not out[0]["converged"]
    assert out[0]["steps"] < 900                       # it stopped where the energy test passed


def test_batch_equals_single_window_runs():
    both = U.run_windows(U.single_particle_windows([0.1, 0.15], level=2), block_steps=20, max_steps=200,
                         remesh_every=0)
    one = U.run_windows(U.single_particle_windows([0.15], level=2), block_steps=20, max_steps=200,
                        remesh_every=0)
    np.testing.assert_allclose(both[1]["x"], one[0]["x"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kw,msg", [(dict(targets=[0.0]), r"chi\* must lie in \(0, 1\)"),
                                    (dict(targets=[1.2]), r"chi\* must lie in \(0, 1\)"),
                                    (dict(targets=[0.5], side="above"), "side must be"),
                                    (dict(targets=[0.5], radius=-0.2), "radius must lie in")])
def test_bad_window_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        U.single_particle_windows(level=1, **kw)


def test_push_out_puts_inside_vertices_on_the_particle():
    x = np.array([[0.0, 0.0, 1.05], [0.0, 0.0, 1.7], [0.1, 0.0, 1.1]])  # in, out, in
    y = push_out_of_particles(x, np.array([[0.0, 0.0, 1.3]]), np.array([0.3]))
    d = np.linalg.norm(y - np.array([0.0, 0.0, 1.3]), axis=1)
    np.testing.assert_allclose(d[[0, 2]], 0.3)
    np.testing.assert_array_equal(y[1], x[1])


def test_push_out_no_deeper_keeps_the_depth_a_vertex_had_before_the_remesh():
    """``before`` (`engine.PUSH_OUTS` "no-deeper"): a vertex the remesh drove deeper goes back to its
    old distance from the centre, one it left shallower stays, one that entered from outside goes
    onto the surface, one outside stays."""
    c, r = np.array([[0.0, 0.0, 0.0]]), np.array([0.3])
    before = np.array([[0.296, 0, 0], [0.296, 0, 0], [0.31, 0, 0], [0.4, 0, 0]])
    after = np.array([[0.0, 0.294, 0], [0.0, 0.298, 0], [0.0, 0.0, 0.29], [0.0, 0.35, 0]])
    y = push_out_of_particles(after, c, r, before=before)
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), [0.296, 0.298, 0.3, 0.35], rtol=0, atol=1e-15)
    np.testing.assert_allclose(y / np.linalg.norm(y, axis=1)[:, None],
                               after / np.linalg.norm(after, axis=1)[:, None], atol=1e-15)   # radially
    surface = push_out_of_particles(after, c, r)
    np.testing.assert_allclose(np.linalg.norm(surface, axis=1)[:3], 0.3, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="shape of x"):
        push_out_of_particles(after, c, r, before=before[:2])
    with pytest.raises(ValueError, match="push_out must be one of"):
        engine.LoopOptions(push_out="deep")


SHARD_SCRIPT = r"""
import jax, numpy as np
import jaxvesicle as jv
from jaxvesicle import dynamics as D
from jaxvesicle import engine
from jaxvesicle import umbrella as U
assert len(jax.devices()) == 2, jax.devices()
batch = U.single_particle_windows([0.1, 0.2], level=2)   # built once: run_windows does not change it
for batching in ("map", "vmap"):   # map: each device maps over its own windows (jax.shard_map)
    kw = dict(block_steps=20, max_steps=100, remesh_every=2, batching=batching)
    one = U.run_windows(batch, **kw)
    two = U.run_windows(batch, devices=jax.devices(), **kw)
    for a, b in zip(one, two):
        np.testing.assert_allclose(a["x"], b["x"], rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(a["faces"], b["faces"])
        assert a["status"] == b["status"]
print("SHARDED-OK")
"""


@pytest.mark.slow   # 32 s idle; sharding is also run by test_landscape (padding, --devices cores)
def test_windows_sharded_over_two_host_devices():
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "SHARDED-OK" in out.stdout


def test_mapped_batch_equals_the_vmapped_one():
    # "map" (the CPU default) runs each window with a lone window's arithmetic; "vmap" vectorises
    b = U.single_particle_windows([0.1, 0.2], level=2)
    kw = dict(block_steps=20, max_steps=200, remesh_every=5)
    mapped, vm = U.run_windows(b, batching="map", **kw), U.run_windows(b, batching="vmap", **kw)
    for a, c in zip(mapped, vm):
        np.testing.assert_allclose(a["x"], c["x"], rtol=1e-10, atol=1e-12)
        assert a["steps"] == c["steps"] and a["status"] == c["status"]
    assert U.default_batching() == "map"   # the tests run on the CPU
    with pytest.raises(ValueError, match="batching must be one of"):
        U.run_windows(b, batching="pmap", **kw)


def test_uneven_sharding_is_refused():
    import jax

    b = U.single_particle_windows([0.1, 0.2, 0.3], level=1)
    with pytest.raises(ValueError, match="cannot be split evenly over 2 devices"):
        U.run_windows(b, devices=[jax.devices()[0]] * 2, max_steps=1)


def test_resume_from_checkpoint_gives_the_same_result(tmp_path):
    from jaxvesicle import io

    kw = dict(block_steps=20, max_steps=120, remesh_every=2)
    full = U.run_windows(U.single_particle_windows([0.1, 0.2], level=2), **kw)
    saved = []

    class Stop(Exception):
        pass

    def ckpt(arrays):
        io.write_run(tmp_path / "run.h5", {"test": 1}, arrays, [])
        saved.append(1)
        if len(saved) == 3:
            raise Stop  # interrupted after block 3

    with pytest.raises(Stop):
        U.run_windows(U.single_particle_windows([0.1, 0.2], level=2), checkpoint=ckpt, **kw)
    meta, arrays, hist, attrs = io.read_run(tmp_path / "run.h5")
    assert meta == {"test": 1} and "jax_version" in attrs
    resumed = U.run_windows(U.single_particle_windows([0.1, 0.2], level=2), resume=arrays, **kw)
    for a, b in zip(full, resumed):
        np.testing.assert_array_equal(a["x"], b["x"])
        assert a["status"] == b["status"] and a["steps"] == b["steps"]


def _window_with_a_folded_vertex(level=2, drag=1.3):
    """Two windows at rest (dt ~ 0) whose start mesh has 2 inverted triangles: the
    lowest vertex is dragged ``drag`` edge lengths across a neighbour (at 1.3 the remesh's
    flips and tangential averaging repair it; at 3 they do not, the local unfold does)."""
    b = U.single_particle_windows([0.2, 0.2], radius=0.3, level=level)
    x = np.array(b.state.x[0])
    f = b.faces[0]
    i = int(np.argmin(x[:, 2]))
    nb = [j for j in np.unique(f[np.any(f == i, axis=1)]) if j != i]
    x[i] = x[i] + drag * (x[nb[0]] - x[i])
    x[i] /= np.linalg.norm(x[i])
    assert D.count_inverted(x, f) == 2
    state = dataclasses.replace(b.state, x=jnp.asarray(np.stack([x, x])))
    params = dataclasses.replace(b.params, dt=jnp.full((2,), 1e-9))
    return dataclasses.replace(b, state=state, params=params)


def test_inverted_triangles_that_a_remesh_repairs_do_not_stop_the_window():
    b = _window_with_a_folded_vertex()
    out = U.run_windows(b, route="euler", block_steps=5, max_steps=10, remesh_every=0, repair_inverted=True)

    for r in out:
        assert r["status"] == "step budget", r["status"]   # measured: energy rate 2.5e7 (the repair over a block of 5e-9 time)
        assert r["repairs"] == 1
        assert D.count_inverted(r["x"], r["faces"]) == 0
    off = U.run_windows(b, route="euler", block_steps=5, max_steps=10, remesh_every=0)  # the default: off
    assert off[0]["status"] == "diverged: 2 triangles inverted (block 1)"
    assert off[0]["repairs"] == 0


def test_a_fold_the_remesh_leaves_is_unfolded_locally():
    from jaxvesicle import remesh as R

    b = _window_with_a_folded_vertex(drag=3.0)
    x, f = np.asarray(b.state.x[0]), b.faces[0]
    x1, f1, _ = R.regularize(x, f)
    assert D.count_inverted(x1, f1) == 2                      # flips and tangential averaging: still folded
    out = U.run_windows(b, route="euler", block_steps=5, max_steps=10, remesh_every=0, repair_inverted=True)
    for r in out:
        assert r["status"] == "step budget", r["status"]
        assert r["repairs"] == 1
        assert D.count_inverted(r["x"], r["faces"]) == 0
        moved = np.linalg.norm(r["x"] - x1, axis=1) > 1e-4   # the blocks at dt = 1e-9 move by ~1e-8
        region = R.fold_region(f1, D.inverted_faces(x1, f1), rings=1)
        assert moved.any() and not (moved & ~region).any()    # only the fold and its ring moved


def test_inverted_triangles_the_remesh_cannot_repair_stop_the_window(monkeypatch):
    from jaxvesicle import remesh as R

    b = _window_with_a_folded_vertex()
    monkeypatch.setattr(R, "regularize", lambda x, f, **kw: (x, f, {"n_flipped": 0}))  # a remesh that repairs nothing
    monkeypatch.setattr(R, "vertex_averaging", lambda x, f, **kw: x)                   # nor does the unfold
    out = U.run_windows(b, route="euler", block_steps=5, max_steps=10, remesh_every=0, repair_inverted=True)
    for r in out:
        assert r["status"] == "diverged: 2 triangles inverted, 2 left after a remesh (block 1)"
        assert r["repairs"] == 0
        np.testing.assert_array_equal(r["x"], np.asarray(b.state.x[0]))  # the block's start state


@pytest.mark.slow   # 28 s idle: a smoke run of benchmarks/umbrella_batch.py
def test_umbrella_batch_benchmark_runs_sharded_over_host_devices():
    # a smoke run of benchmarks/umbrella_batch.py: --host-devices sets the device count before JAX starts
    import os
    import pathlib
    import subprocess
    import sys

    script = pathlib.Path(__file__).parent.parent / "benchmarks" / "umbrella_batch.py"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, str(script), "--level", "1", "--batches", "1", "2", "--steps", "2",
                          "--repeats", "1", "--host-devices", "2"], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [ln for ln in out.stdout.splitlines() if ln.startswith("| euler") or ln.startswith("| fire")]
    assert len(rows) == 8, out.stdout
    assert sum("over 2 devices" in r for r in rows) == 4


def test_two_particle_windows_with_a_distance_bias_hold_the_distance():
    """k_dist: the distance between the two free particles is a second umbrella coordinate. With
    the target 0.2 below the start's distance the particles move together to it, within 0.02
    after 400 FIRE steps at level 2 (a tenth of the move asked); the distance defaults to the start's, one per window or
    a single value, and bad values are refused before anything compiles."""
    start = np.asarray(U.two_particle_windows([0.3], level=2).state.centers)[0]
    d0 = float(np.linalg.norm(start[0] - start[1]))
    b = U.two_particle_windows([0.3, 0.5], level=2, k_dist=10.0)
    assert b.terms.distance_bias and np.asarray(b.params.dist_target) == pytest.approx([d0, d0], abs=1e-15)
    b = U.two_particle_windows([0.3, 0.5], level=2, k_dist=10.0, distance=[1.0, 1.5])
    assert np.asarray(b.params.dist_target).tolist() == [1.0, 1.5]
    with pytest.raises(ValueError, match="needs k_dist"):
        U.two_particle_windows([0.3], level=2, distance=1.0)
    with pytest.raises(ValueError, match="at least 2 R_p"):
        U.two_particle_windows([0.3], level=2, k_dist=10.0, distance=0.5)
    with pytest.raises(ValueError, match="one per window"):
        U.two_particle_windows([0.3, 0.5], level=2, k_dist=10.0, distance=[1.0, 1.2, 1.4])
    with pytest.raises(ValueError, match="k_dist must be positive"):
        U.two_particle_windows([0.3], level=2, k_dist=0.0)
    pre = U.PRESETS["equilibrium"]
    b = U.two_particle_windows([0.3], level=2, k_dist=100.0, distance=d0 - 0.2, adhesion_rule=pre.adhesion_rule,
                               force_mode=pre.force_mode, normal_forces=pre.normal_forces)
    r = U.run_windows(b, route="fire", test=pre.test, f_tol=pre.f_tol, max_steps=400, block_steps=100)[0]
    assert abs(r["distance"] - (d0 - 0.2)) < 0.02
    assert r["E_bias"] > 0.0
