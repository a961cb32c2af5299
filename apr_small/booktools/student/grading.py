"""Grading with nbgrader: the course's chapters as nbgrader assignments, autograded by the checkers.

    python -m apr_small.booktools.student --nbgrader COURSE          # write COURSE/source, generate COURSE/release
    python -m apr_small.booktools.student.grading COURSE ASSIGNMENT  # autograde COURSE/submitted, feedback, scores

:func:`nbgrader_notebook` turns a chapter (the instructor version, with solutions) into an
nbgrader *source* notebook:

* a code exercise's solution becomes a **solution cell**: each function the checker
  registry names for it, with its body between ``### BEGIN SOLUTION`` / ``### END
  SOLUTION`` (the released cell is the stub ``def f(...): # YOUR CODE HERE / raise
  NotImplementedError()``), followed by one locked **autograded test cell** per checker,
  ``check_quat_mul(quat_mul_mine, strict=True)``, worth one point: it prints ✓ or raises
  the checker's message, so a wrong answer scores 0 and the student sees why;
* a written answer (a ``{solution}``, or the prose of a code exercise's solution) becomes
  a **manually graded answer cell** worth one point (released as "YOUR ANSWER HERE");
  an exercise's code without a checker becomes a manually graded code cell;
* everything else is the student notebook of :mod:`apr_small.booktools.student.plain`.

No test is hidden: the checkers ship in ``apr_small``, so hiding their call would hide
nothing a student cannot read. nbgrader's ``### BEGIN HIDDEN TESTS`` markers are there for
instructors who add tests of their own (see ``book/instructors.md``).

Autograding executes student code: :func:`autograde` runs each submission with
``APR_BUDGET=smoke``, a time limit per cell and one per notebook, in its own process group.
Run it as a user with nothing to lose, in a container or VM without network.
"""

from __future__ import annotations

import argparse
import ast
import os
import signal
import subprocess
import sys
from pathlib import Path

from ...config import child_env
from .chapter import Chapter, PLACEHOLDER, _GATED_END, _GATED_START, _PLAIN_SOLUTION, directive_options
from .plain import References, plain_markdown

COURSE_ID = "apr_small"
POINTS_PER_CHECK = 1
POINTS_PER_ANSWER = 1
CELL_TIMEOUT = 600         # seconds: a smoke-budget chapter cell takes far less
NOTEBOOK_TIMEOUT = 1200    # seconds for one submission, all cells and the kernel start

CONFIG = '''# nbgrader configuration of the apr_small course (written by `python -m apr_small.booktools.student --nbgrader`).
c = get_config()  # noqa: F821

c.CourseDirectory.course_id = "{course_id}"
# autograding executes student code: every cell gets at most this many seconds
# (python -m apr_small.booktools.student.grading also limits each notebook and sets APR_BUDGET=smoke)
c.Execute.timeout = {cell_timeout}
# `nbgrader zip_collect`: submissions downloaded from an LMS as STUDENT__NOTEBOOK.ipynb
c.ZipCollectApp.collector_plugin = "nbgrader.plugins.FileNameCollectorPlugin"
c.FileNameCollectorPlugin.named_regexp = r".*/(?P<student_id>[^/]+?)__(?P<file_id>[^/]+\\.ipynb)$"
'''


def _meta(grade_id: str, *, solution: bool, grade: bool, locked: bool, points: int | None = None) -> dict:
    meta = {"grade": grade, "grade_id": grade_id, "locked": locked, "schema_version": 3,
            "solution": solution, "task": False}
    if grade:
        meta["points"] = points
    return {"nbgrader": meta}


def solution_regions(code: str, functions: list[str]) -> str:
    """The functions ``functions`` of a solution, each body between BEGIN/END SOLUTION markers.

    Other top-level statements of the solution (the checker call, prints that use chapter
    state) are dropped; a top-level helper function that is not asked for raises
    ``ValueError`` (its body would be lost).
    """
    tree = ast.parse(code)
    lines = code.split("\n")
    found, out = {}, []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if node.name not in functions:
                raise ValueError(f"the solution defines {node.name}(), which no checker asks for: "
                                 f"register it or move it into the function it helps")
            first = min([node.lineno] + [d.lineno for d in node.decorator_list]) - 1
            body_start = node.body[0].lineno - 1
            if isinstance(node.body[0], ast.Expr) and isinstance(getattr(node.body[0], "value", None), ast.Constant):
                body_start = node.body[0].end_lineno  # keep the docstring visible
            head = lines[first:body_start]
            body = lines[body_start:node.end_lineno]
            indent = " " * (len(body[0]) - len(body[0].lstrip())) if body else "    "
            found[node.name] = "\n".join(head + [f"{indent}### BEGIN SOLUTION"] + body + [f"{indent}### END SOLUTION"])
    missing = [f for f in functions if f not in found]
    if missing:
        raise ValueError(f"the solution does not define {', '.join(missing)}")
    for name in functions:
        out.append(found[name])
    return "\n\n\n".join(dict.fromkeys(out))


def nbgrader_notebook(nb, chapters: dict[str, Chapter], stem: str, citations: dict, glue: dict | None = None):
    """The nbgrader source notebook of one chapter (``nb``: the instructor version, with solutions)."""
    import nbformat

    from ... import exercises

    refs = References(chapters, stem, citations, glue)
    cells = []

    def markdown(text: str):
        if text.strip():
            cells.append(nbformat.v4.new_markdown_cell(plain_markdown(text, refs)))

    def answer(label: str, text: str):
        cell = nbformat.v4.new_markdown_cell(plain_markdown(text, refs) if text.strip() else "YOUR ANSWER HERE")
        cell.metadata.update(_meta(f"{label}-answer", solution=True, grade=True, locked=False,
                                   points=POINTS_PER_ANSWER))
        cells.append(cell)

    def code_exercise(label: str, code_cells: list[str], prose: list[str]):
        checkers = exercises.for_exercise(label)
        if prose:
            answer(label, "\n\n".join(prose))
        code = "\n\n".join(code_cells)
        if not checkers:
            cell = nbformat.v4.new_code_cell(f"### BEGIN SOLUTION\n{code}\n### END SOLUTION"
                                             if code.strip() else PLACEHOLDER)
            cell.metadata.update(_meta(f"{label}-code", solution=True, grade=True, locked=False,
                                       points=POINTS_PER_ANSWER))
            cells.append(cell)
            return
        functions = list(dict.fromkeys(c.function_name for c in checkers))
        cell = nbformat.v4.new_code_cell(solution_regions(code, functions))
        cell.metadata.update(_meta(f"{label}-code", solution=True, grade=False, locked=False))
        cells.append(cell)
        for c in checkers:
            test = nbformat.v4.new_code_cell(f"{c.name}({c.function_name}, strict=True);")
            test.metadata.update(_meta(f"{label}-{c.name}", solution=False, grade=True, locked=True,
                                       points=POINTS_PER_CHECK))
            cells.append(test)

    gated = None
    for cell in nb.cells:
        if cell.cell_type != "markdown":
            if gated is not None:
                gated["code"].append(cell.source)
            else:
                cells.append(nbformat.v4.new_code_cell(cell.source, metadata=dict(cell.metadata)))
            continue
        src = cell.source
        pos = 0
        while True:
            if gated is not None:
                end = _GATED_END.search(src, pos)
                if not end:
                    if src[pos:].strip():
                        gated["prose"].append(src[pos:].strip())
                    break
                if src[pos:end.start()].strip():
                    gated["prose"].append(src[pos:end.start()].strip())
                code_exercise(gated["label"], gated["code"], gated["prose"])
                gated, pos = None, end.end()
                continue
            start = _GATED_START.search(src, pos)
            chunk = src[pos:start.start() if start else len(src)]
            last = 0
            for m in _PLAIN_SOLUTION.finditer(chunk):
                markdown(chunk[last:m.start()])
                answer(m["label"], directive_options(m["body"])[1])
                last = m.end()
            markdown(chunk[last:])
            if not start:
                break
            gated, pos = {"label": start["label"], "code": [], "prose": []}, start.end()
    if gated is not None:
        raise ValueError(f"{stem}: the {{solution-start}} of {gated['label']!r} has no {{solution-end}}")
    out = nbformat.v4.new_notebook(cells=cells, metadata=dict(nb.metadata))
    out.metadata.pop("jupytext", None)
    out.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    return out


def write_course(root: Path, course: Path, glue: dict[str, dict] | None = None) -> Path:
    """Write ``course/nbgrader_config.py`` and ``course/source/<chapter>/<chapter>.ipynb`` for every
    chapter with exercises. ``glue``: ``stem -> {name: text}`` from executed chapters, if any."""
    import jupytext
    import nbformat

    from ..toc import toc_chapters
    from .book import book_chapters, book_citations

    root, course = Path(root), Path(course)
    chapters, citations = book_chapters(root), book_citations(root)
    course.mkdir(parents=True, exist_ok=True)
    (course / "nbgrader_config.py").write_text(CONFIG.format(course_id=COURSE_ID, cell_timeout=CELL_TIMEOUT))
    for md in toc_chapters(root):
        if not chapters[md.stem].exercises:
            continue
        nb = nbgrader_notebook(jupytext.read(md), chapters, md.stem, citations, (glue or {}).get(md.stem))
        folder = course / "source" / md.stem
        folder.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, folder / f"{md.stem}.ipynb")
    return course


def nbgrader(course: Path, *args: str, timeout: float | None = None, env: dict | None = None) -> int:
    """Run ``nbgrader ARGS`` in ``course`` (its own process group, killed whole after ``timeout`` s).

    Returns the exit status, or -9 after a timeout.
    """
    bin_dir = Path(sys.executable).parent  # nbgrader calls `alembic` from PATH: use this environment's
    env = child_env(env)
    env["PATH"] = os.pathsep.join([str(bin_dir), env.get("PATH", "")])
    proc = subprocess.Popen([str(bin_dir / "nbgrader"), *args], cwd=course, env=env, start_new_session=True)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        return -9


def generate_assignments(course: Path, assignments: list[str] | None = None) -> None:
    """``nbgrader generate_assignment`` for every assignment in ``course/source`` (or those named)."""
    course = Path(course)
    for name in assignments or sorted(p.name for p in (course / "source").iterdir() if p.is_dir()):
        if nbgrader(course, "generate_assignment", name, "--force") != 0:
            raise RuntimeError(f"nbgrader generate_assignment {name} failed in {course}")


def autograde(course: Path, assignment: str, students: list[str] | None = None,
              timeout: float = NOTEBOOK_TIMEOUT, budget: str = "smoke") -> dict[str, int]:
    """``nbgrader autograde`` every submission of ``assignment`` (``course/submitted/*/assignment``).

    Each student runs in its own process with ``APR_BUDGET=budget`` and at most ``timeout``
    seconds; returns ``student -> exit status`` (-9: killed at the time limit).
    """
    course = Path(course)
    if students is None:
        students = sorted(p.parent.name for p in (course / "submitted").glob(f"*/{assignment}") if p.is_dir())
    status = {}
    for s in students:
        # student runs record nothing in the book's results: each gets a folder of its own
        env = child_env(APR_BUDGET=budget, APR_RESULTS_DIR=course.resolve() / "grading_results" / s)
        status[s] = nbgrader(course, "autograde", assignment, "--student", s, "--force", timeout=timeout, env=env)
    return status


def scores(course: Path, assignment: str) -> dict[str, dict]:
    """``student -> {score, max_score, code_score, max_code_score, needs_manual_grade}`` from the gradebook."""
    from nbgrader.api import Gradebook

    out = {}
    with Gradebook(f"sqlite:///{Path(course).resolve() / 'gradebook.db'}") as gb:
        for sub in gb.assignment_submissions(assignment):
            out[sub.student_id] = {"score": sub.score, "max_score": sub.max_score, "code_score": sub.code_score,
                                   "max_code_score": sub.max_code_score,
                                   "needs_manual_grade": sub.needs_manual_grade}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Autograde one assignment of an nbgrader course built by "
                                                 "python -m apr_small.booktools.student --nbgrader")
    parser.add_argument("course", type=Path)
    parser.add_argument("assignment")
    parser.add_argument("--student", action="append", help="only these students (repeatable)")
    parser.add_argument("--timeout", type=float, default=NOTEBOOK_TIMEOUT, help="seconds per notebook")
    parser.add_argument("--budget", default="smoke", help="APR_BUDGET while grading (default smoke)")
    parser.add_argument("--no-feedback", action="store_true", help="skip nbgrader generate_feedback")
    args = parser.parse_args(argv)
    status = autograde(args.course, args.assignment, args.student, args.timeout, args.budget)
    for student, rc in status.items():
        if rc != 0:
            print(f"{student}: autograde exited with {rc}" + (" (time limit)" if rc == -9 else ""))
    if not args.no_feedback:
        nbgrader(args.course, "generate_feedback", args.assignment, "--force")
    for student, s in scores(args.course, args.assignment).items():
        manual = " (+ answers to grade by hand)" if s["needs_manual_grade"] else ""
        print(f"{student}: {s['score']:g} / {s['max_score']:g} points; autograded code "
              f"{s['code_score']:g} / {s['max_code_score']:g}{manual}")
    return 0 if all(rc == 0 for rc in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
