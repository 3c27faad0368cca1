"""MkDocs hooks (mkdocs.yml: ``hooks``): pages that live outside docs/.

* ``index.md`` is the README, with its ``docs/...`` links made relative to the
  site (one source for the manual's front page);
* ``changelog.md`` is CHANGELOG.md; a docs page's link to ``../README.md`` goes to ``index.md``;
* ``notebooks/NN_name.ipynb`` are the notebooks (rendered by mkdocs-jupyter,
  not executed: they are committed without outputs and the test suite runs
  them). They keep their repository path, because mkdocs-jupyter reads a
  notebook from the path its file is found at (a generated file with another
  path has none it can use).

The notebooks are added before mkdocs-jupyter sees the files (a higher event
priority), so that it renders them.
"""

from __future__ import annotations

import pathlib
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[1]
_LINK = re.compile(r"(\]\()docs/")


def readme_for_site(text: str) -> str:
    """The README with its ``](docs/...)`` links and images relative to the site root (and its
    link to CHANGELOG.md to the site's changelog page)."""
    return _LINK.sub(r"\1", text).replace("](CHANGELOG.md)", "](changelog.md)")


@event_priority(100)
def on_files(files, config):
    files.append(File.generated(config, "index.md", content=readme_for_site((ROOT / "README.md").read_text())))
    changelog = ROOT / "CHANGELOG.md"
    if changelog.exists():
        files.append(File.generated(config, "changelog.md", content=changelog.read_text()))
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(File(f"notebooks/{nb.name}", src_dir=str(ROOT), dest_dir=config.site_dir,
                          use_directory_urls=config.use_directory_urls))
    return files


def on_page_markdown(markdown, page, config, files):
    """A docs page's ``](../README.md...)`` link (it resolves in the repository) goes to the site's
    front page, which is the README."""
    return markdown.replace("](../README.md", "](index.md")
