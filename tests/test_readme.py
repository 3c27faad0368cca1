"""Every ```python block of the README runs (in order, in one namespace, in a temporary folder),
and the values its comments promise hold."""
import math
import pathlib
import re

import numpy as np
import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(tmp_path, monkeypatch):
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python blocks"
    monkeypatch.chdir(tmp_path)   # the tour writes runs/ and my_vesicle.ply where it runs
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(README), "exec"), ns)

    # API tour: "# 2,562 vertices, 5,120 faces"
    assert (ns["mesh"].n_vertices, ns["mesh"].n_faces) == (2562, 5120)
    # "print(g.H.mean(), g.area, g.volume)  # ~1, ~4 pi, ~4 pi / 3": measured 1 + 1.7e-6,
    # 4 pi (1 - 1.2e-3), 4 pi / 3 (1 - 2.2e-3)
    g = ns["g"]
    assert abs(float(g.H.mean()) - 1.0) < 1e-5
    assert abs(float(g.area) / (4 * np.pi) - 1.0) < 3e-3
    assert abs(float(g.volume) / (4 * np.pi / 3) - 1.0) < 5e-3
    # "print(energies.bending(x, f, kb) / energies.energy_norm(kb))  # ~0.9988": measured 0.998809
    eb = float(ns["energies"].bending(ns["x"], ns["f"], ns["kb"]) / ns["energies"].energy_norm(ns["kb"]))
    assert round(eb, 4) == 0.9988, eb
    # "f_p = forces.adhesion_on_particle(...)  # (3,), Morse part only"
    assert ns["f_p"].shape == (3,)

    # Relaxing: "Here FIRE takes 600 steps and precond 3,100 (E_b within 4e-4)"
    res, res2 = ns["res"], ns["res2"]
    assert res.converged and res2.converged
    assert (res.last["step"], res2.last["step"]) == (600, 3100)
    rel = abs(res2.last["E_bending"] - res.last["E_bending"]) / res.last["E_bending"]
    assert rel < 4e-4, rel   # measured 3.8e-4
    # "True, 0.703: Table 1's penalties are soft": measured 0.70293 in 1,400 steps
    disc = ns["disc"]
    assert disc.converged and abs(disc.last["reduced_volume"] - 0.703) < 0.001

    # Your own mesh: loaded back with the faces it was saved with, relaxed, written
    assert ns["mine"].n_faces == 1280 and ns["r"].converged
    assert (tmp_path / "my_vesicle_relaxed.vtu").exists()

    # A landscape: one window with a status and finite numbers, and the job's files
    rows = ns["rows"]
    assert len(rows) == 1 and rows[0]["chi_target"] == 0.5 and math.isfinite(rows[0]["chi"])
    # 200 steps are two 100-step blocks: the equilibrium test compares the energy before each remesh
    # over two remesh cycles, so no window can pass it this early; the budget ends the run
    assert rows[0]["status"] == "step budget", rows[0]["status"]
    assert rows[0]["steps"] == 200 and 0.4 < rows[0]["chi"] < 0.6, rows[0]
    for name in ("landscape.csv", "landscape.png", "run.h5"):
        assert (tmp_path / "runs" / "tour-landscape" / name).exists(), name

    # Scenes: "('bending', 'area', 'volume', 'adhesion')" and "... plus 'excluded_volume'"
    scenes, seq = ns["scenes"], ns["seq"]
    assert scenes.stage_terms(seq, 1).names() == ("bending", "area", "volume", "adhesion")
    assert scenes.stage_terms(seq, 2).names() == ("bending", "area", "volume", "adhesion", "excluded_volume")
    summary = ns["summary"]
    assert len(summary["chi"]) == 2 and summary["steps"] == 100 and math.isfinite(summary["distance"])
    assert (tmp_path / "runs" / "tour-two-outside" / "summary.json").exists()


@pytest.mark.slow   # measured: about 1 minute of CPU (13,000 FIRE steps at level 4)
def test_readme_precond_pays_off_on_the_stiff_level4_vesicle():
    """The Relaxing block's comment: "precond pays off on the stiff vesicles of level 4 and up
    (kappa = 100, v = 0.65: 1,300 steps against FIRE's 13,000)" -- the biconcave vesicle of the
    speed/accuracy benchmark (oblate start at v = 0.65, kappa_a = kappa_v = 100; FIRE at dt = 0.01,
    precond at 0.05)."""
    from jaxvesicle import driver, dynamics, shapes

    mesh = shapes.spheroid_with_reduced_volume(4, 0.65, "oblate", area=4 * np.pi)
    terms = dynamics.Terms(bending=True, area=True, volume=True)
    state = dynamics.init_state(np.asarray(mesh.vertices))
    V0 = driver.volume_for_reduced_volume(0.65, 4 * np.pi)
    steps = {}
    for route, dt in (("fire", 0.01), ("precond", 0.05)):
        p = dynamics.make_params(kappa_a=100.0, kappa_v=100.0, A0=4 * np.pi, V0=V0, dt=dt)
        r = driver.relax(state, mesh.faces, p, terms, route=route, max_steps=40_000)
        assert r.converged, (route, r.reason)
        steps[route] = r.last["step"]
    assert steps == {"fire": 13_000, "precond": 1_300}, steps
