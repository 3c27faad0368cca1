"""The tour notebooks run top to bottom with their small settings (nbclient + ipykernel).

Each notebook runs in a fresh kernel whose working directory is a temporary
folder and whose ``PYTHONPATH`` starts with this checkout, so it tests this
tree's package and writes nothing into the repository. Their committed
``.ipynb`` files must equal what ``notebooks/build.py`` builds: no outputs, and
no hand edits that the build script would lose.
"""
import importlib.util
import os
import pathlib
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
TIMEOUT_S = 300  # per cell; a notebook takes ~10-30 s on 2 idle cores


def _build_module():
    spec = importlib.util.spec_from_file_location("notebooks_build", NB_DIR / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_there_are_notebooks_and_they_match_the_build_script():
    build = _build_module()
    assert {p.name for p in NOTEBOOKS} == set(build.NOTEBOOKS), \
        "notebooks/*.ipynb and notebooks/build.py list different notebooks"
    assert len(NOTEBOOKS) >= 3
    for name, nb in build.build().items():
        on_disk = (NB_DIR / name).read_text()
        assert on_disk == nbformat.writes(nb) + "\n", \
            f"{name} differs from notebooks/build.py: run `python notebooks/build.py`"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    assert not any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        f"{path.name} has committed outputs"
    extra = os.environ.get("PYTHONPATH")
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + (os.pathsep + extra if extra else ""))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    before = {p.name for p in ROOT.iterdir()} | {p.name for p in NB_DIR.iterdir()}
    # the kernel uses the suite's user cache (JAXVESICLE_CACHE_DIR, tests/conftest.py) as a user's
    # notebook would call jaxvesicle.cache.enable(): programs and window starts the other tests
    # built are read, not rebuilt (the committed notebook is not changed)
    nb.cells.insert(0, nbformat.v4.new_code_cell("from jaxvesicle import cache\ncache.enable()"))
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert images >= 3, f"{path.name} showed only {images} pictures"
    after = {p.name for p in ROOT.iterdir()} | {p.name for p in NB_DIR.iterdir()}
    assert after <= before | {"__pycache__"}, f"{path.name} wrote {sorted(after - before)} into the repository"
