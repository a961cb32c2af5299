"""The student edition: the book with solutions hidden, and notebooks without solution cells.

    python -m apr_small.student [--out _build/student] [--no-html]

* Notebooks: every chapter of ``_toc.yml`` is written to ``<out>/notebooks/NN_topic.ipynb``
  with each ``{solution}`` block and every cell between ``{solution-start}`` and
  ``{solution-end}`` removed; an empty code cell takes the place of a removed gated
  solution, so the student has somewhere to write.
* HTML: the same solution-free chapters, with the front matter, are copied to
  ``<out>/src`` and built (executed, ``-W -n``) into ``<out>/_build/html``, with
  ``hide_solutions: true`` for good measure. Building the stripped chapters, rather than
  hiding solutions at render time, keeps the reference code out of the student HTML
  altogether (and avoids sphinx-exercise's failure to render gated solutions hidden).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from .run_chapter import toc_chapters

_PLAIN_SOLUTION = re.compile(
    r"^(?P<fence>`{3,}|:{3,})\{solution\}[^\n]*\n.*?^(?P=fence)[ \t]*(?:\n|\Z)", re.S | re.M
)
_GATED_START = re.compile(r"^(?P<fence>`{3,}|:{3,})\{solution-start\}[^\n]*\n", re.M)
_GATED_END = re.compile(r"^(?P<fence>`{3,}|:{3,})\{solution-end\}[^\n]*\n(?:.*?\n)??(?P=fence)[ \t]*(?:\n|\Z)", re.S | re.M)
PLACEHOLDER = "# Your solution here; then run the checker named in the exercise.\n"


def strip_solutions(nb):
    """Return a copy of the notebook ``nb`` (nbformat) without solutions. Shapes: cells in order."""
    import copy

    import nbformat

    out = copy.deepcopy(nb)
    cells = []
    skipping = False
    for cell in out.cells:
        src = cell.source
        if cell.cell_type != "markdown":
            if not skipping:
                cells.append(cell)
            continue
        if skipping:
            m = _GATED_END.search(src)
            if not m:
                continue  # markdown inside a gated solution
            src = src[m.end():]
            skipping = False
        src = _PLAIN_SOLUTION.sub("", src)
        m = _GATED_START.search(src)
        if m:
            end = _GATED_END.search(src, m.end())
            if end:  # start and end in the same cell: no code cell between them
                src = src[: m.start()] + src[end.end():]
            else:
                src = src[: m.start()]
                skipping = True
                cell.source = src.rstrip() + "\n"
                if cell.source.strip():
                    cells.append(cell)
                cells.append(nbformat.v4.new_code_cell(PLACEHOLDER))
                continue
        cell.source = src
        if src.strip():
            cells.append(cell)
    if skipping:
        raise ValueError("a {solution-start} block has no matching {solution-end}")
    out.cells = cells
    return out


def write_student_sources(root: Path, src: Path) -> Path:
    """A buildable copy of the book in ``src``: front matter, TOC, student config, stripped chapters."""
    import jupytext

    if src.exists():
        shutil.rmtree(src)
    (src / "chapters").mkdir(parents=True)
    shutil.copytree(root / "book", src / "book")
    shutil.copy(root / "_toc.yml", src / "_toc.yml")
    shutil.copy(write_student_config(root, src), src / "_config.yml")
    for md in toc_chapters(root):
        jupytext.write(strip_solutions(jupytext.read(md)), src / "chapters" / md.name, fmt="md:myst")
    return src


def write_student_notebooks(root: Path, out_dir: Path) -> list[Path]:
    """Write solution-free ``.ipynb`` copies of every chapter into ``out_dir``."""
    import jupytext
    import nbformat

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for md in toc_chapters(root):
        nb = strip_solutions(jupytext.read(md))
        path = out_dir / f"{md.stem}.ipynb"
        nbformat.write(nb, path)
        written.append(path)
    return written


def write_student_config(root: Path, out_dir: Path) -> Path:
    """A copy of ``_config.yml`` with ``hide_solutions: true`` and a student title."""
    import yaml

    config = yaml.safe_load((root / "_config.yml").read_text())
    config["title"] = f"{config.get('title', 'Book')} (student edition)"
    config.setdefault("sphinx", {}).setdefault("config", {})["hide_solutions"] = True
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "_config_student.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path.cwd())
    parser.add_argument("--out", type=Path, default=Path("_build/student"))
    parser.add_argument("--no-html", action="store_true", help="only write the notebooks")
    args = parser.parse_args(argv)
    root, out = args.root.resolve(), args.out.resolve()
    for path in write_student_notebooks(root, out / "notebooks"):
        print(f"wrote {path}")
    if not args.no_html:
        src = write_student_sources(root, out / "src")
        jb = Path(sys.executable).with_name("jupyter-book")
        cmd = [str(jb), "build", str(src), "--path-output", str(out), "-W", "-n", "--keep-going"]
        env = dict(os.environ, APR_BUDGET=os.environ.get("APR_BUDGET", "book"))
        subprocess.run(cmd, check=True, env=env)
        print(f"student HTML: {out / '_build' / 'html' / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
