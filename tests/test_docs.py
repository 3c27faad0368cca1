"""The documentation: generated tables match their CSVs, links resolve, the README stays a manual.

Fast (no JAX): text checks only. The site itself is built by `.ci/run` (`mkdocs build --strict`).
"""
import importlib.util
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _gen_tables():
    spec = importlib.util.spec_from_file_location("gen_tables", DOCS / "gen_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_tables_are_up_to_date_with_their_csv():
    """Every `<!-- BEGIN table:NAME -->` region equals what docs/gen_tables.py renders from
    docs/data/NAME.csv, and every CSV there is used (run `python docs/gen_tables.py` to fix)."""
    assert _gen_tables().check() == []


def test_the_table_pages_have_no_hand_written_tables():
    """validation, numerics, performance and lab notes: every table row lies in a generated region."""
    gen = _gen_tables()
    for name in gen.PAGES:
        text = gen.REGION.sub("", (DOCS / name).read_text())
        rows = [ln for ln in text.splitlines() if re.match(r"\s*\|.*\|\s*$", ln)]
        assert not rows, f"{name}: a table outside a generated region: {rows[0]!r}"


def test_render_escapes_pipes_and_names_the_command(tmp_path, monkeypatch):
    gen = _gen_tables()
    monkeypatch.setattr(gen, "DOCS", tmp_path)
    monkeypatch.setattr(gen, "DATA", tmp_path / "data")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "t.csv").write_text("# command: python x.py --y\n# note: measured idle\n"
                                    "a,max |f|\nrow,1.5e-3\n")
    body = gen.render("t", tmp_path / "page.md")
    assert "| a | max \\|f\\| |" in body and "|---|---:|" in body and "| row | 1.5e-3 |" in body
    assert "`python x.py --y`" in body and "Measured idle" in body and "](data/t.csv)" in body


_MD_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _local_links(md: pathlib.Path):
    for target in _MD_LINK.findall(md.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        yield target.split("#")[0]


def _exists(md: pathlib.Path, target: str) -> bool:
    path = (md.parent / target).resolve()
    if path.exists():
        return True
    # the site serves notebooks/*.ipynb beside the docs pages (docs/hooks.py)
    return path.is_relative_to(DOCS / "notebooks") and (ROOT / path.relative_to(DOCS)).exists()


def test_every_relative_link_of_the_readme_and_the_docs_resolves():
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted(DOCS.rglob("*.md"))]
    missing = [f"{md.relative_to(ROOT)} -> {t}" for md in pages if md.exists()
               for t in _local_links(md) if not _exists(md, t)]
    assert not missing, missing


def test_docs_paths_named_in_code_and_tests_exist():
    """A message or comment that sends the reader to a page under docs/ (the CLI's stall hint,
    ...) names a page that exists."""
    named = set()
    for d in ("jaxvesicle", "tests", "benchmarks", "notebooks"):
        for py in (ROOT / d).rglob("*.py"):
            named |= set(re.findall(r"docs/[\w./-]+?\.md", py.read_text()))
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, missing


def test_the_readme_is_a_manual():
    """At most ~400 lines (issue 22), and the quick start's two commands are there verbatim."""
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 420
    assert "pip install . && jaxvesicle landscape" in text
    assert "pip install '.[test]' && python -m pytest -q" in text
