"""Execute chapters as notebooks outside the book build and report how long each took.

    python -m apr_small.run_chapter chapters/01_rotations.md [more.md ...] [--budget smoke|book|full]

Each chapter is read with jupytext, executed with nbclient in its own folder, and
the executed notebook is written to ``_build/executed/<name>.ipynb``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .config import BUDGETS, budget


def toc_files(root: Path) -> list[str]:
    """Every file listed in ``root/_toc.yml`` (without suffix), in book order, the root page first."""
    import yaml

    found: list[str] = []

    def walk(node):
        if isinstance(node, dict):
            if "file" in node:
                found.append(node["file"])
            for key in ("parts", "chapters", "sections"):
                for child in node.get(key, []):
                    walk(child)

    toc = yaml.safe_load((Path(root) / "_toc.yml").read_text())
    found.append(toc["root"])
    walk(toc)
    return found


def toc_chapters(root: Path) -> list[Path]:
    """The chapter notebooks (``chapters/*.md``) listed in ``root/_toc.yml``, in book order."""
    return [Path(root) / f"{f}.md" for f in toc_files(root) if f.startswith("chapters/")]


def execute(path: Path, out_dir: Path, timeout: int = 900) -> float:
    """Execute one MyST notebook; return the wall time in seconds (raises on any cell error)."""
    import jupytext
    import nbformat
    from nbclient import NotebookClient

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no chapter at {path}")
    nb = jupytext.read(path)
    start = time.perf_counter()
    NotebookClient(nb, timeout=timeout, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent.resolve())}}).execute()
    seconds = time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, out_dir / f"{path.stem}.ipynb")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("chapters", nargs="+", type=Path)
    parser.add_argument("--budget", choices=BUDGETS, default=None,
                        help="default: $APR_BUDGET, or book when it is unset or empty")
    parser.add_argument("--out", type=Path, default=Path("_build/executed"))
    args = parser.parse_args(argv)
    if args.budget is None:  # argparse checks choices only for given values, not for defaults
        try:
            args.budget = budget()
        except ValueError as err:
            parser.error(str(err))
    os.environ["APR_BUDGET"] = args.budget
    total = 0.0
    for chapter in args.chapters:
        seconds = execute(chapter, args.out)
        total += seconds
        print(f"{chapter}: {seconds:.1f} s (APR_BUDGET={args.budget})", flush=True)
    print(f"total: {total:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
