"""Every ```python block of the README runs (in order, in one namespace)."""
import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python blocks"
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(README), "exec"), ns)
