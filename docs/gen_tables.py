"""Write the tables of the docs from their CSV files (docs/data/*.csv).

Every table of docs/validation.md, docs/numerics.md, docs/performance.md,
docs/differentiable.md, docs/thermal.md and docs/lab-notes.md (and the README's speed table) sits
between two markers,

    <!-- BEGIN table:NAME -->
    ...generated: do not edit...
    <!-- END table:NAME -->

and is rendered from ``docs/data/NAME.csv``. A CSV file starts with comment
lines (``# key: value``), then a header row and the rows, cells as they are
shown (the numbers as the benchmark printed them):

    # command: python benchmarks/extremes.py dt --levels 3 4 --scenes membrane --steps 2000
    # note: measured on the idle 2-core CPU, float64
    # align: lrrr          (optional: l/r/c per column; default r for numeric columns)
    scene,level,largest stable dt
    membrane,3,0.124

Below each table the region names its CSV and the command that reproduces the
numbers (``command``, one or more lines). To change a table, change (or
regenerate with its command) the CSV and run

    python docs/gen_tables.py           # rewrite the marked regions
    python docs/gen_tables.py --check   # exit 1 if a region is out of date (tests/test_docs.py)

``--extract FILE.md`` turns hand-written Markdown tables preceded by a line
``<!-- table:NAME | COMMAND -->`` into a CSV and a marked region (how the
tables of the old README were moved here).
"""

from __future__ import annotations

import argparse
import csv
import io
import pathlib
import re
import sys

DOCS = pathlib.Path(__file__).resolve().parent
DATA = DOCS / "data"
PAGES = ("validation.md", "numerics.md", "performance.md", "lab-notes.md", "differentiable.md", "thermal.md")
"""The docs pages whose every table is generated (the README's marked regions are generated too;
its other tables are the manual's own)."""

REGION = re.compile(r"<!-- BEGIN table:(?P<name>[\w.-]+) -->\n(?P<body>.*?)<!-- END table:(?P=name) -->",
                    re.S)
_NUMERIC = re.compile(r"^[*~<>=≈]*[+\-−]?(\d[\d,]*\.?\d*|\.\d+)(e[+\-]?\d+)?\s*(%|x|s|ms)?[*]*$")


def read_csv(path: pathlib.Path) -> tuple[dict, list, list]:
    """``(meta, header, rows)`` of a docs CSV: ``meta`` maps a comment key to its lines."""
    meta: dict = {}
    body = []
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        if not body and line.startswith("#"):
            key, _, val = line[1:].strip().partition(":")
            meta.setdefault(key.strip(), []).append(val.strip())
        else:
            body.append(line)
    table = list(csv.reader(io.StringIO("".join(body))))
    if not table:
        raise ValueError(f"{path}: no header row")
    header, rows = table[0], [r for r in table[1:] if r]
    for i, r in enumerate(rows):
        if len(r) != len(header):
            raise ValueError(f"{path}: row {i + 1} has {len(r)} cells, the header {len(header)}")
    return meta, header, rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _align(meta, header, rows) -> list:
    if "align" in meta:
        spec = meta["align"][0].replace(" ", "")
        if len(spec) != len(header):
            raise ValueError(f"align {spec!r} has {len(spec)} letters for {len(header)} columns")
        return list(spec)
    out = []
    for j in range(len(header)):
        cells = [r[j].strip() for r in rows if r[j].strip()]
        out.append("r" if cells and all(_NUMERIC.match(c) for c in cells) else "l")
    return out


def render(name: str, page: pathlib.Path) -> str:
    """The generated body of region ``name`` on ``page`` (a Markdown table and its source line)."""
    path = DATA / f"{name}.csv"
    if not path.exists():
        raise FileNotFoundError(f"{page.name}: region table:{name} has no {path.relative_to(DOCS.parent)}")
    meta, header, rows = read_csv(path)
    rule = {"l": "---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |",
             "|" + "|".join(rule[a] for a in _align(meta, header, rows)) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
    rel = path.relative_to(page.parent).as_posix()
    src = f"<small>Generated from [`{path.relative_to(DOCS.parent).as_posix()}`]({rel})"
    cmds = meta.get("command", [])
    if cmds:
        src += "; reproduce with " + "; ".join(f"`{c}`" for c in cmds)
    for n in meta.get("note", []):
        src += f". {n[:1].upper()}{n[1:]}"
    src += ".</small>"
    return "\n".join(lines) + "\n\n" + src + "\n"


def update(page: pathlib.Path, *, write: bool) -> list:
    """Regenerate the regions of ``page``; returns the names of those that were out of date."""
    text = page.read_text(encoding="utf-8")
    stale = []

    def sub(m):
        body = render(m["name"], page)
        if body != m["body"]:
            stale.append(m["name"])
        return f"<!-- BEGIN table:{m['name']} -->\n{body}<!-- END table:{m['name']} -->"

    new = REGION.sub(sub, text)
    if write and new != text:
        page.write_text(new, encoding="utf-8")
    return stale


def check() -> list:
    """``"page: name"`` for every region that differs from its CSV (empty: all up to date), and
    every CSV under docs/data that no page uses."""
    problems, used = [], set()
    for p in PAGES + ("../README.md",):
        page = (DOCS / p).resolve()
        if not page.exists():
            continue
        used |= {m["name"] for m in REGION.finditer(page.read_text(encoding="utf-8"))}
        problems += [f"{p}: table:{n} is out of date" for n in update(page, write=False)]
    problems += [f"docs/data/{c.name} is used by no page" for c in sorted(DATA.glob("*.csv"))
                 if c.stem not in used]
    return problems


def _split_row(line: str) -> list:
    s = line.strip()
    s = s[1:] if s.startswith("|") else s
    s = s[:-1] if s.endswith("|") and not s.endswith("\\|") else s
    cells = re.split(r"(?<!\\)\|", s)
    return [c.strip().replace("\\|", "|") for c in cells]


def extract(page: pathlib.Path) -> list:
    """Turn every ``<!-- table:NAME | COMMAND -->`` + Markdown table of ``page`` into
    docs/data/NAME.csv and a marked region; returns the names."""
    lines = page.read_text(encoding="utf-8").split("\n")
    out, names, i = [], [], 0
    mark = re.compile(r"<!-- table:([\w.-]+)(?: \| (.*?))? -->$")
    while i < len(lines):
        m = mark.match(lines[i].strip())
        if not m:
            out.append(lines[i])
            i += 1
            continue
        name, command = m[1], m[2]
        i += 1
        while i < len(lines) and not lines[i].strip():
            i += 1
        rows = []
        while i < len(lines) and lines[i].lstrip().startswith("|"):
            rows.append(lines[i])
            i += 1
        if len(rows) < 2:
            raise ValueError(f"{page.name}: table:{name} is not followed by a table")
        header, rule, body = _split_row(rows[0]), _split_row(rows[1]), [_split_row(r) for r in rows[2:]]
        align = "".join("c" if r.startswith(":") and r.endswith(":") else "r" if r.endswith(":") else "l"
                        for r in rule)
        buf = io.StringIO()
        if command:
            for c in command.split(" ;; "):
                buf.write(f"# command: {c}\n")
        buf.write(f"# align: {align}\n")
        csv.writer(buf, lineterminator="\n").writerows([header] + body)
        DATA.mkdir(exist_ok=True)
        (DATA / f"{name}.csv").write_text(buf.getvalue(), encoding="utf-8")
        out += [f"<!-- BEGIN table:{name} -->", "<!-- END table:{name} -->".format(name=name)]
        names.append(name)
    page.write_text("\n".join(out), encoding="utf-8")
    update(page, write=True)
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a generated region is out of date")
    ap.add_argument("--extract", metavar="FILE.md", help="move the marked hand-written tables of a page to CSV")
    a = ap.parse_args(argv)
    if a.extract:
        print("extracted:", ", ".join(extract(pathlib.Path(a.extract).resolve())))
        return 0
    if a.check:
        problems = check()
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            print("run: python docs/gen_tables.py", file=sys.stderr)
        return 1 if problems else 0
    for p in PAGES + ("../README.md",):
        if (DOCS / p).exists():
            stale = update((DOCS / p).resolve(), write=True)
            if stale:
                print(f"{p}: rewrote {', '.join(stale)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
