"""Build the student edition: notebooks, the solution-free HTML book, the nbgrader course.

    python -m apr_small.booktools.student [--out _build/student] [--no-html] [--execute] [--nbgrader DIR]

* ``<out>/notebooks/NN_topic.ipynb``: every chapter of ``_toc.yml`` without its solutions
  (:func:`~apr_small.booktools.student.chapter.strip_solutions`: each code exercise gets a stub
  and its checker call), its MyST turned into Markdown that plain Jupyter renders
  (:mod:`~apr_small.booktools.student.plain`: numbered exercise headings, equation numbers,
  citations, glued numbers).
* HTML (unless ``--no-html``): the chapters are executed once (``APR_BUDGET``, default
  ``book``); the executed, solution-free chapters without the stub cells (which cannot
  run on a static page) and the front matter without the instructors' guide and the
  build report are built (``-W -n``) into ``<out>/_build/html``. The student notebooks
  then carry the same outputs: figures, and the glued numbers in the text.
  ``--no-html`` writes the notebooks alone, unexecuted, in seconds; ``--execute`` executes
  them anyway.
* ``--nbgrader DIR``: the nbgrader course of :mod:`apr_small.booktools.student.grading`.

Building the stripped chapters, rather than hiding solutions at render time, keeps the
reference code out of the student HTML altogether.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

from ...config import budget, child_env
from ..toc import toc_chapters
from .book import book_chapters, book_citations
from .chapter import Chapter, is_stub, stable_cell_ids, strip_solutions
from .plain import References, plain_markdown

#: front-matter pages that stay out of the student HTML
INSTRUCTOR_PAGES = ("book/instructors", "book/build_report")
_DOC_ROLE = re.compile(r"\{doc\}`(?:[^`<]*<)?(?P<path>[^`<>]+)>?`")


def glue_values(nb) -> dict[str, str]:
    """``name -> text/plain`` of every ``glue(...)`` in an executed notebook (myst-nb's own reader)."""
    import copy

    from myst_nb.ext.glue import extract_glue_data_cell

    values = {}
    for cell in copy.deepcopy(nb).cells:  # the reader removes hidden glue outputs from the cells
        if cell.cell_type == "code":
            for key, output in extract_glue_data_cell(cell):
                if "text/plain" in output.get("data", {}):
                    values[key] = output["data"]["text/plain"]
    return values


def _header(chapter: Chapter, executed: bool, budget: str | None) -> str:
    numbers = (f"Numbers in the text were computed when this notebook was built "
               f"(`APR_BUDGET={budget}`); running it again recomputes the outputs, not the text."
               if executed else
               "This notebook has not been run yet: a number in the text appears as **[name]**, the "
               "name of the value a code cell computes (`glue(\"name\", ...)`). When you run that cell "
               "it prints `[name] = value`, so search the outputs for the name to find the number.")
    return (f"*Student edition of chapter {chapter.number}.* Each code exercise has a cell with the "
            "function to write (it raises `NotImplementedError` until you do) and its checker call, "
            "which prints ✓ or what is still wrong. " + numbers + "\n")


def placeholder_note(names: list[str]) -> str:
    """The note under a markdown cell of an unexecuted notebook that shows numbers as ``[name]``."""
    shown = ", ".join(f"`[{n}]`" for n in dict.fromkeys(names))
    return (f"*Not computed yet: {shown}. The code cell that computes each prints "
            f"`[name] = value` when you run it.*")


def student_notebook(nb, chapters: dict[str, Chapter], stem: str, citations: dict[str, tuple[str, str]],
                     executed: bool = False, budget: str | None = None):
    """A stripped (and possibly executed) chapter notebook with its MyST made plain."""
    import copy

    import nbformat

    refs = References(chapters, stem, citations, glue_values(nb) if executed else None)
    nb = nbformat.from_dict(copy.deepcopy(nb))
    for cell in nb.cells:
        if cell.cell_type == "code":  # the hidden glue outputs mean nothing to Jupyter
            cell.outputs = [o for o in cell.get("outputs", []) if "scrapbook" not in o.get("metadata", {})
                            or not o["metadata"]["scrapbook"].get("mime_prefix")]
        if cell.cell_type == "markdown":
            refs.unfilled.clear()
            cell.source = plain_markdown(cell.source, refs)
            if refs.unfilled:
                cell.source += "\n\n" + placeholder_note(refs.unfilled)
    nb.cells.insert(0, nbformat.v4.new_markdown_cell(_header(chapters[stem], executed, budget)))
    stable_cell_ids(nb, stem)
    return nb


def kernel_config():
    """Config for the kernels this process starts: CurveZMQ transport encryption where jupyter_client
    and the kernelspec support it ("auto"), which is what ipykernel's "Kernel is running over TCP
    without encryption" warning, printed once per kernel otherwise, asks for. Empty where the
    installed jupyter_client or pyzmq cannot (the kernel then warns, as before)."""
    import zmq
    from jupyter_client import KernelManager
    from traitlets.config import Config

    if "transport_encryption" in KernelManager.class_traits() and zmq.has("curve"):
        return Config({"KernelManager": {"transport_encryption": "auto"}})
    return Config()


def execute_notebook(nb, cwd: Path, timeout: int = 900):
    """Execute ``nb`` in place with the ``python3`` kernel in folder ``cwd``, at the active budget
    (:func:`apr_small.config.budget`, passed to the kernel); raises on a cell error."""
    from nbclient import NotebookClient

    NotebookClient(nb, timeout=timeout, kernel_name="python3", config=kernel_config(),
                   resources={"metadata": {"path": str(Path(cwd).resolve())}}).execute(
        env=child_env(APR_BUDGET=budget()))
    return nb


def stripped_chapters(root: Path, execute: bool = False, timeout: int = 900) -> dict[str, object]:
    """``stem -> notebook``: every TOC chapter without solutions, executed if asked."""
    import jupytext

    out = {}
    for md in toc_chapters(root):
        nb = strip_solutions(jupytext.read(md))
        if execute:
            print(f"executing {md.name} (APR_BUDGET={budget()})", flush=True)
            execute_notebook(nb, md.parent, timeout)
        out[md.stem] = nb
    return out


def write_student_notebooks(root: Path, out_dir: Path, stripped: dict | None = None, executed: bool = False,
                            budget: str | None = None) -> list[Path]:
    """Write the student ``.ipynb`` of every chapter into ``out_dir``; return their paths."""
    import nbformat

    root = Path(root)
    stripped = stripped_chapters(root) if stripped is None else stripped
    chapters, citations = book_chapters(root), book_citations(root)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, nb in stripped.items():
        path = out_dir / f"{stem}.ipynb"
        nbformat.write(student_notebook(nb, chapters, stem, citations, executed, budget), path)
        written.append(path)
    return written


def write_student_config(root: Path, out_dir: Path, executed: bool = False) -> Path:
    """A copy of ``_config.yml`` with ``hide_solutions: true``, a student title, and no execution
    when the chapters come already executed."""
    import yaml

    config = yaml.safe_load((Path(root) / "_config.yml").read_text())
    config["title"] = f"{config.get('title', 'Book')} (student edition)"
    config.setdefault("sphinx", {}).setdefault("config", {})["hide_solutions"] = True
    if executed:  # the chapters come as executed notebooks: build them as they are
        config.setdefault("execute", {})["execute_notebooks"] = "off"
        config["exclude_patterns"] = [p for p in config.get("exclude_patterns", []) if not p.endswith(".ipynb")]
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "_config_student.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def _student_toc(toc: dict) -> dict:
    """The TOC without :data:`INSTRUCTOR_PAGES` (and without parts left empty)."""

    def keep(entries):
        out = []
        for e in entries:
            if isinstance(e, dict) and e.get("file") in INSTRUCTOR_PAGES:
                continue
            if isinstance(e, dict):
                e = dict(e)
                for key in ("chapters", "sections"):
                    if key in e:
                        e[key] = keep(e[key])
            out.append(e)
        return out

    toc = dict(toc)
    if "parts" in toc:
        toc["parts"] = [p for p in keep(toc["parts"]) if p.get("chapters")]
    for key in ("chapters", "sections"):
        if key in toc:
            toc[key] = keep(toc[key])
    return toc


def _unlink_instructor_pages(text: str) -> str:
    """``{doc}`` links to a page left out of the student edition become plain words."""

    def repl(m: re.Match) -> str:
        name = m["path"].rsplit("/", 1)[-1]
        if any(page.endswith("/" + name) for page in INSTRUCTOR_PAGES):
            return {"instructors": "the instructors' guide", "build_report": "the build report"}.get(
                name, name) + " (not part of the student edition)"
        return m.group(0)

    return _DOC_ROLE.sub(repl, text)


def write_student_sources(root: Path, src: Path, stripped: dict | None = None, executed: bool = False) -> Path:
    """A buildable copy of the book in ``src``: front matter without the instructor pages, the
    student TOC and config, and the solution-free chapters without their stub cells (``.ipynb``
    with outputs when ``executed``, else MyST ``.md``)."""
    import jupytext
    import nbformat
    import yaml

    root = Path(root)
    stripped = stripped_chapters(root) if stripped is None else stripped
    if src.exists():
        shutil.rmtree(src)
    (src / "chapters").mkdir(parents=True)
    shutil.copytree(root / "book", src / "book")
    for page in INSTRUCTOR_PAGES:
        (src / f"{page}.md").unlink(missing_ok=True)
    for page in (src / "book").glob("*.md"):
        page.write_text(_unlink_instructor_pages(page.read_text()))
    toc = yaml.safe_load((root / "_toc.yml").read_text())
    (src / "_toc.yml").write_text(yaml.safe_dump(_student_toc(toc), sort_keys=False))
    shutil.copy(write_student_config(root, src, executed), src / "_config.yml")
    for stem, nb in stripped.items():
        html_nb = nbformat.from_dict(nb)
        html_nb.cells = [c for c in html_nb.cells if not is_stub(c)]
        for cell in html_nb.cells:
            if cell.cell_type == "markdown":
                cell.source = _unlink_instructor_pages(cell.source)
        if executed:
            nbformat.write(html_nb, src / "chapters" / f"{stem}.ipynb")
        else:
            jupytext.write(html_nb, src / "chapters" / f"{stem}.md", fmt="md:myst")
    return src


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path.cwd())
    parser.add_argument("--out", type=Path, default=Path("_build/student"))
    parser.add_argument("--no-html", action="store_true", help="only write the notebooks (unexecuted, fast)")
    parser.add_argument("--execute", action="store_true", help="execute the notebooks even with --no-html")
    parser.add_argument("--nbgrader", type=Path, metavar="DIR",
                        help="also write the nbgrader course (source/ and release/) into DIR")
    args = parser.parse_args(argv)
    root, out = args.root.resolve(), args.out.resolve()
    budget_name = budget()
    execute = args.execute or not args.no_html
    stripped = stripped_chapters(root, execute=execute)
    for path in write_student_notebooks(root, out / "notebooks", stripped, executed=execute, budget=budget_name):
        print(f"wrote {path}")
    if args.nbgrader:
        from .grading import generate_assignments, write_course

        glue = {stem: glue_values(nb) for stem, nb in stripped.items()} if execute else None
        course = write_course(root, args.nbgrader.resolve(), glue=glue)
        generate_assignments(course)
        print(f"nbgrader course: {course} (source/ and release/)")
    if not args.no_html:
        src = write_student_sources(root, out / "src", stripped, executed=True)
        jb = Path(sys.executable).with_name("jupyter-book")
        cmd = [str(jb), "build", str(src), "--path-output", str(out), "-W", "-n", "--keep-going"]
        subprocess.run(cmd, check=True, env=child_env(APR_BUDGET=budget_name))
        print(f"student HTML: {out / '_build' / 'html' / 'index.html'}")
    return 0
