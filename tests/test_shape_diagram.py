"""Two points of the shape diagram at level 3 against the axisymmetric reference.

Tolerance: `benchmarks/shape_diagram.py --levels 3` measured level-3 errors of
-0.97% to -2.54% over both branches (the coarse mesh underestimates E_b);
3% bounds that with margin, and the sign is asserted too.
"""
import csv
import importlib.util
import pathlib

import numpy as np
import pytest

from jaxvesicle import driver

REF = pathlib.Path(__file__).parent / "data" / "shapes_h0.csv"  # copy of shared/reference
_spec = importlib.util.spec_from_file_location(
    "shape_diagram", pathlib.Path(__file__).parent.parent / "benchmarks" / "shape_diagram.py")
shape_diagram = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(shape_diagram)


def _reference():
    rows = [ln for ln in REF.read_text().splitlines() if not ln.startswith("#")]
    return {float(r["v"]): r for r in csv.DictReader(rows)}


@pytest.mark.parametrize("v,branch,start", [(0.9, "prolate", "prolate"), (0.65, "oblate", "oblate")])
def test_level3_shape_energy_against_reference(v, branch, start):
    ref = float(_reference()[v][branch])
    res = driver.reduced_volume_vesicle(v, level=3, start=start, kappa_a=100.0, kappa_v=100.0,
                                        max_steps=20000)
    assert res.converged
    eb = res.last["E_bending"] / (8 * np.pi * 0.01)
    err = (eb - ref) / ref
    assert -0.03 < err < 0.0, f"E_b/(8 pi kb) = {eb:.4f}, reference {ref:.4f}"
    assert abs(res.last["reduced_volume"] - v) < 0.002
    x = np.asarray(res.state.x)
    if branch == "oblate":  # the discocyte is biconcave: thinner at the centre than at the rim
        r = np.hypot(x[:, 0], x[:, 1])
        assert np.ptp(x[r < 0.25 * r.max(), 2]) < 0.8 * np.ptp(x[:, 2])
    else:  # prolate: elongated along z
        ext = np.ptp(x, axis=0)
        assert ext[2] > 1.3 * ext[0]


def test_cup_start_that_closes_is_stopped_with_a_clear_status():
    # level 3 cannot resolve the stomatocyte's neck: the run must stop with that status, not return a
    # wrong shape. How it stops depends on round-off: a fold (DivergenceError; the kernel before
    # 4950cec) or slivers that re-form after every remesh until the step budget (measured since then)
    row = shape_diagram.run_point(0.6, "stomatocyte", 3, 100.0, 20000, start="cup")
    assert not row["converged"]
    assert row["status"].startswith("stopped: neck below mesh resolution"), row["status"]


def test_stomatocyte_start_pinches_its_neck_and_matches_the_reference():
    # nested spheres with a resolved neck (shapes.stomatocyte): the neck closes to about one edge, the
    # run is reported as stopped by it, with the lowest-energy state. The benchmark measured level-3
    # errors of -1.24% to +0.03% at the three reference points (level 4: +0.30% to +0.39%), and the
    # 3% of the other branches' level-3 test bounds them
    v = 0.6
    ref = float(_reference()[v]["stomatocyte"])
    row = shape_diagram.run_point(v, "stomatocyte", 3, 100.0, 5000, route="precond")
    assert not row["converged"]
    assert row["status"].startswith("stopped: neck below mesh resolution"), row["status"]
    assert row["neck_edges"] < 1.5
    assert abs(row["E_b_norm"] - ref) / ref < 0.03, (row["E_b_norm"], ref)
    assert abs(row["v_reached"] - v) < 0.002
