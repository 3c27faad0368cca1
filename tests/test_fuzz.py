"""Property-based fault tests (issue 21, item 7): every generated input to the scene parser, the
job configs and the command line is either accepted or refused with a message (SceneError /
ValueError, exit 2), never another exception or a traceback; what is accepted survives the
round trip through run.h5's JSON unchanged.

Nothing compiles and no job runs: the jobs the CLI would start are replaced by a stub that
raises `Accepted`. Deterministic (``derandomize``; no example database is written), 100 examples
per property by default; ``JAXVESICLE_FUZZ_EXAMPLES=5000`` explores more.
"""
import contextlib
import dataclasses
import io
import json
import os
import tempfile

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxvesicle import scenes as S
from jaxvesicle.config import LandscapeConfig, RelaxConfig

FUZZ = settings(max_examples=int(os.environ.get("JAXVESICLE_FUZZ_EXAMPLES", "100")), deadline=None,
                derandomize="JAXVESICLE_FUZZ_EXAMPLES" not in os.environ, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# --------------------------------------------------------------------------
# values as TOML and the command line give them

PLAUSIBLE = [0, 1, 2, 3, -1, 0.0, 0.01, 0.1, 0.3, 0.5, 0.65, 0.9, 0.99, 1.0, 1.5, 4.0, 100.0, 1e-300, 1e300,
             10 ** 400, -0.0]
WORDS = ["top", "bottom", "waist", "outside", "inside", "euler", "fire", "precond", "oblate", "prolate", "sphere",
         "cup", "space", "body", "float32", "float64", "analytic", "autodiff", "vertex", "quad4", "touching",
         "wrapped", "equilibrium", "paper", "stiff", "rate", "normal", "full", "", ".", "..", "/", "a/b", "x.vtu"]
NUMBERS = st.one_of(st.sampled_from(PLAUSIBLE), st.integers(-10 ** 20, 10 ** 20),
                    st.floats(allow_nan=True, allow_infinity=True))
TEXT = st.one_of(st.sampled_from(WORDS), st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=10))
SCALARS = st.one_of(NUMBERS, st.booleans(), TEXT)
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(TEXT, inner, max_size=3)), max_leaves=6)
VEC3 = st.lists(st.one_of(NUMBERS, SCALARS), min_size=2, max_size=4)


# values that pass each key's own check, so that the examples reach the checks behind it
GOOD = {
    "level": [1, 2, 3], "radius": [0.3, 1.0, 2.0], "reduced_volume": [0.65, 1.0],
    "start": ["oblate", "prolate", "cup", "sphere"], "prepare_route": ["fire", "precond"],
    "prepare_max_steps": [100], "kappa_b": [0.01, 1.0], "kappa_a": [1.0], "kappa_v": [0.0, 2.0], "H0": [0.0, 0.5],
    "kappa_G": [0.0], "A0": [12.5], "V0": [4.0], "frame": ["space", "body"], "route": ["euler", "fire"],
    "dt": [0.01, 0.05, 30.0], "gamma": [1.0], "force_mode": ["analytic", "autodiff"], "dtype": ["float64", "float32"],
    "block_steps": [20, 50], "remesh_every": [0, 1], "k_chi": [10.0], "k_ev": [0.0, 1.0], "bias_ramp": [0.02],
    "f_tol": [0.05], "e_tol": [1e-5], "snapshot_every": [2.0], "snapshot_times": [[0.0, 5.0]], "png": [True, False],
    "equilibrium": [True, False], "equilibrium_max_steps": [100], "u": [0.0, 2.0], "rho": [0.01],
    "mobility": [0.01], "target": [0.5], "stage": [1, 2], "site": ["top", "bottom", "waist", "outside", "inside"],
    "position": [[0.0, 0.0, 1.3]], "side": ["outside", "inside"], "azimuth": [90.0], "direction": [[1.0, 0.0, 0.0]],
    "gap": [0.0], "name": ["p", "a b"], "max_time": [10.0], "max_steps": [100],
}


def value(key):
    """Mostly a value that passes the key's own check; else any value."""
    good = st.sampled_from(GOOD[key]) if key in GOOD else VALUES
    return st.one_of(good, good, good, VALUES, VEC3)


@st.composite
def _sometimes_unknown(draw, base):
    """``base`` with, in about one example in ten, an unknown key added."""
    d = draw(base)
    if draw(st.sampled_from([False] * 9 + [True])):
        d = {**d, draw(TEXT): draw(VALUES)}
    return d


def table(keys):
    """A TOML table: some of ``keys`` (and now and then an unknown one) with generated values."""
    return _sometimes_unknown(st.fixed_dictionaries({}, optional={k: value(k) for k in keys}))


SCENE_TABLES = {
    "vesicle": ["level", "mesh", "radius", "reduced_volume", "start", "prepare_route", "prepare_max_steps"],
    "membrane": ["kappa_b", "kappa_a", "kappa_v", "H0", "kappa_G", "A0", "V0"],
    "dynamics": ["frame", "route", "dt", "gamma", "force_mode", "dtype", "block_steps", "remesh_every", "k_chi",
                 "k_ev", "bias_ramp", "f_tol", "e_tol"],
    "output": ["snapshot_every", "snapshot_times", "png", "equilibrium", "equilibrium_max_steps"],
}
PARTICLE_KEYS = [f.name for f in dataclasses.fields(S.ParticleSpec)]
STAGE_KEYS = ["name", "max_time", "max_steps", "route"]

_SCENE = st.fixed_dictionaries({}, optional={
    "name": st.one_of(TEXT, TEXT, TEXT, VALUES), "description": st.one_of(TEXT, TEXT, TEXT, VALUES),
    **{k: st.one_of(table(keys), table(keys), table(keys), VALUES) for k, keys in SCENE_TABLES.items()},
    "particles": st.one_of(st.lists(table(PARTICLE_KEYS), max_size=3), st.lists(table(PARTICLE_KEYS), max_size=3),
                           VALUES),
    "stages": st.one_of(st.lists(table(STAGE_KEYS), min_size=1, max_size=3), VALUES),
})
SCENES = _sometimes_unknown(_SCENE)


# --------------------------------------------------------------------------
# the scene parser


@FUZZ
@given(SCENES)
def test_scene_parser_accepts_or_refuses_with_a_scene_error(data):
    try:
        scene = S.parse_scene(data, "fuzz.toml")
    except S.SceneError as err:
        assert str(err).startswith("fuzz.toml: ") or "fuzz.toml" in str(err), str(err)
        return
    # accepted: it survives run.h5's JSON (`Scene.to_dict` / `from_dict`) unchanged
    assert S.Scene.from_dict(json.loads(json.dumps(scene.to_dict(), allow_nan=False))) == scene


@FUZZ
@given(st.one_of(st.binary(max_size=200),
                 st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=200).map(str.encode),
                 st.sampled_from([b"[vesicle]\nlevel = 2\n", b"[[particles]]\nradius = 0.3\nsite = 'top'\n",
                                  b"name = 1\n", b"a = [[[]]]\n", b"\xef\xbb\xbfname = 'x'\n", b"x = 1979-05-27\n",
                                  b"[dynamics]\ndt = 1e400\n", b"[[stages]]\nmax_steps = 99999999999999999999\n"])))
def test_scene_files_of_any_bytes_are_read_or_refused_with_a_scene_error(content):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "fuzz.toml")
        with open(path, "wb") as fh:
            fh.write(content)
        try:
            S.load_scene(path)
        except S.SceneError as err:
            assert path in str(err), str(err)


# --------------------------------------------------------------------------
# the job configs


def _config_kwargs(cls, required=()):
    fields = {f.name: st.one_of(VALUES, st.none()) for f in dataclasses.fields(cls) if f.name not in required}
    return st.fixed_dictionaries({}, optional=fields)


def _accepted_or_value_error(cls, *args, **kw):
    try:
        cfg = cls(*args, **kw)
    except ValueError as err:
        assert str(err), "a ValueError without a message"
        return None
    # what is accepted is what run.h5 stores, and rebuilds the same config
    stored = json.loads(json.dumps(dataclasses.asdict(cfg), allow_nan=True))
    assert cls(**stored) == cfg
    return cfg


@FUZZ
@given(_config_kwargs(LandscapeConfig))
def test_landscape_config_accepts_or_refuses_with_a_value_error(kw):
    _accepted_or_value_error(LandscapeConfig, **kw)


@FUZZ
@given(st.one_of(VALUES, st.sampled_from([0.65, 0.9, 1.0])), _config_kwargs(RelaxConfig, ["reduced_volume"]))
def test_relax_config_accepts_or_refuses_with_a_value_error(v, kw):
    _accepted_or_value_error(RelaxConfig, v, **kw)


# --------------------------------------------------------------------------
# the command line (argparse and the option checks behind it)


class Accepted(Exception):
    """Raised by the stubs in place of a job: the command line accepted every option."""


def _stub(*a, **k):
    raise Accepted


NUMBER_TEXT = st.one_of(NUMBERS.map(str), st.sampled_from(["1e400", "-1e400", "nan", "0x10", "1_000", " 2", "3.",
                                                           "0.1:0.9:0.1", "0.5,0.1", "0.3,0.3", "0:1:1e-9"]))
ARG = st.one_of(NUMBER_TEXT, TEXT.filter(lambda t: not t.startswith("-")))
FLAGS = {   # each option with values its own check accepts (the rest: any ARG)
    "relax": {"--reduced-volume": ["0.65", "0.9", "1"], "--preset": ["stiff", "paper"], "--level": ["1", "2", "3"],
              "--from": ["sphere", "oblate", "prolate"], "--route": ["precond", "fire", "euler"],
              "--force-mode": ["analytic", "autodiff"], "--dtype": ["float64", "float32"], "--kappa-b": ["0.01"],
              "--kappa-a": ["1", "100"], "--kappa-v": ["2"], "--dt": ["0.01", "0.05", "30"],
              "--max-steps": ["50", "100", "2000"]},
    "landscape": {"--radius": ["0.3"], "--side": ["outside", "inside"], "--particles": ["1", "2"],
                  "--particle-frame": ["body", "space"], "--level": ["2", "3", "4"],
                  "--targets": ["0.1,0.5", "0.1:0.9:0.1"], "--dtype": ["float64", "float32"],
                  "--preset": ["equilibrium", "paper"], "--adhesion": ["vertex", "quad4"],
                  "--forces": ["normal", "full"], "--test": ["equilibrium", "rate"], "--f-tol": ["1e-3"],
                  "--force-mode": ["analytic", "autodiff"], "--route": ["fire", "euler"],
                  "--max-steps": ["600", "1000"], "--block-steps": ["20", "100"], "--remesh-every": ["0", "5"],
                  "--k-chi": ["10"], "--e-tol": ["1e-4"], "--ramp": ["0.1"], "--kappa-a": ["1"], "--dt": ["0.01"],
                  "--start": ["touching", "wrapped"], "--devices": ["auto", "one", "all", "cores"]},
    "run": {"--level": ["2", "3"], "--max-time": ["1", "10"], "--movie": ["gif", "mp4"]},
}
SWITCHES = {"relax": ["--overwrite"], "landscape": ["--resume", "--overwrite", "--repair-inverted"],
            "run": ["--resume", "--overwrite"]}


@st.composite
def command_lines(draw):
    cmd = draw(st.sampled_from(sorted(FLAGS)))
    argv = [cmd]
    if cmd == "run":
        argv.append(draw(st.one_of(st.sampled_from(sorted(S.shipped_scenes())), ARG)))
    if cmd == "relax" and draw(st.integers(0, 4)):
        argv += ["--reduced-volume", draw(st.sampled_from(FLAGS["relax"]["--reduced-volume"]))]
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.integers(0, 5))
        if kind == 0:
            argv.append(draw(st.sampled_from(SWITCHES[cmd])))
        else:
            flag = draw(st.sampled_from(sorted(FLAGS[cmd])))
            argv += [flag, draw(st.sampled_from(FLAGS[cmd][flag]) if kind > 2 else ARG)]
    return argv


@FUZZ
@given(command_lines())
def test_command_line_accepts_or_refuses_with_exit_2_and_one_message(argv):
    from jaxvesicle import driver, landscape, umbrella
    from jaxvesicle.cli import main

    err = io.StringIO()
    with tempfile.TemporaryDirectory() as d, pytest.MonkeyPatch.context() as mp:
        for mod, name in ((driver, "reduced_volume_vesicle"), (landscape, "run_landscape"), (S, "run_scene")):
            mp.setattr(mod, name, _stub)
        for name in ("auto_devices", "cpu_core_devices"):   # the device set-up is not an option check
            mp.setattr(umbrella, name, lambda: None)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(argv + ["--out", os.path.join(d, "out"), "--quiet"])
        except Accepted:
            return
        except SystemExit as exc:                                 # argparse: usage and error, exit 2
            assert exc.code == 2 and "error:" in err.getvalue(), (exc.code, err.getvalue())
            return
    text = err.getvalue()
    assert rc == 2, (rc, text)
    assert "Traceback" not in text and text.startswith("jaxvesicle: error: ") and text.endswith("\n"), text
    assert text.count("\n") == 1, text
