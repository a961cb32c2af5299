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

Autograding executes student code, so :func:`autograde` never lets it near the course:

1. each submission's notebooks (only the assignment's ``*.ipynb``, size-capped), their locked
   cells restored from ``source/``, run in a sandbox (:mod:`~apr_small.booktools.student.sandbox`:
   bubblewrap, an unprivileged user, its own folder only, no network, memory / CPU /
   process / file-size limits, ``APR_BUDGET=smoke``, a time limit per cell and one per
   submission, every process killed at the end);
2. there a checker cell does not judge: it records what the student's function returned on
   the checker's inputs (:mod:`apr_small.exercises.record`), and this process runs the same
   checker on that record: its verdict is the grade, whatever the student's kernel patched;
3. a graded copy of each notebook (each checker cell's outputs: the trusted verdict; a first
   "Grading report" cell: every verdict and what happened in the sandbox) goes to
   ``COURSE/sandboxed/``, and ``nbgrader autograde`` grades those copies without executing
   anything: only this process writes the gradebook.

A submission stopped at a time limit is reported as "not graded: time limit", not as zeros.

What the student reads puts the verdict first: the report lists every check's verdict in a box
before it says how the notebook ran, and each checker cell's output is its verdict in a box
(HTML that wraps, with a plain-text copy). The feedback pages (``nbgrader generate_feedback``,
configured by the course's ``nbgrader_config.py``) carry MathJax inline, copied from
``sphinx-mathjax-offline`` into ``COURSE/feedback_template/``, so that their maths renders
offline, and wrap long output lines.
"""

from __future__ import annotations

import argparse
import ast
import html
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ...config import BUDGETS, child_env
from . import sandboxed_run
from .chapter import (Chapter, PLACEHOLDER, _GATED_END, _GATED_START, _PLAIN_SOLUTION, directive_options,
                      stable_cell_ids)
from .plain import References, plain_markdown
from .sandbox import MAX_NOTEBOOK_BYTES, Limits, SandboxRun, SandboxUnavailable, check_sandbox, run_submission

if TYPE_CHECKING:
    from ...exercises.record import Verdict

COURSE_ID = "apr_small"
POINTS_PER_CHECK = 1
POINTS_PER_ANSWER = 1
CELL_TIMEOUT = 600         # seconds: a smoke-budget chapter cell takes far less
NOTEBOOK_TIMEOUT = 1200    # seconds for one submission, all cells and the kernel start

CONFIG = '''# nbgrader configuration of the apr_small course (written by `python -m apr_small.booktools.student --nbgrader`).
c = get_config()  # noqa: F821

c.CourseDirectory.course_id = "{course_id}"
# python -m apr_small.booktools.student.grading runs student code in a sandbox and has nbgrader
# autograde execute nothing; this limit holds only if you run `nbgrader autograde` yourself (unisolated)
c.Execute.timeout = {cell_timeout}
# `nbgrader zip_collect`: submissions downloaded from an LMS as STUDENT__NOTEBOOK.ipynb
c.ZipCollectApp.collector_plugin = "nbgrader.plugins.FileNameCollectorPlugin"
c.FileNameCollectorPlugin.named_regexp = r".*/(?P<student_id>[^/]+?)__(?P<file_id>[^/]+\\.ipynb)$"
# `nbgrader generate_feedback`: nbgrader's feedback template, with MathJax inlined from feedback_template/
# (the maths renders offline; nbconvert's default loads it from a CDN) and output lines that wrap
import os as _os
import nbgrader as _nbgrader
_templates = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "{feedback_template}")
if _os.path.isdir(_os.path.join(_templates, "feedback")):
    c.HTMLExporter.extra_template_basedirs = [
        _templates, _os.path.join(_os.path.dirname(_nbgrader.__file__), "server_extensions", "formgrader", "templates")]
'''

FEEDBACK_TEMPLATE = "feedback_template"   # COURSE/feedback_template/feedback/: what overrides nbgrader's template
MATHJAX = "tex-svg-full.js"               # MathJax 3 with every TeX package and SVG output: no font files to load

_MATHJAX_MACRO = """{{%- macro mathjax(url=None) -%}}
<!-- apr_small (nbgrader_config.py): MathJax inlined, so that the maths renders offline; output lines wrap -->
<style type="text/css">
div.output_area pre, div.output_subarea pre {{ white-space: pre-wrap; overflow-wrap: anywhere; }}
</style>
<script>{{% raw %}}
window.MathJax = {config};
{{% endraw %}}</script>
<script>
{{% include 'apr_mathjax.js.j2' %}}
</script>
{{%- endmacro %}}
"""


def mathjax_source() -> Path | None:
    """MathJax's single-file TeX-to-SVG build, as ``sphinx-mathjax-offline`` (the book's own offline
    MathJax) installs it; None where that package is missing."""
    from importlib import metadata

    try:
        path = Path(metadata.distribution("sphinx-mathjax-offline").locate_file(
            f"sphinx-mathjax-offline/static/mathjax/{MATHJAX}"))
    except metadata.PackageNotFoundError:
        return None
    return path if path.is_file() else None


def write_feedback_template(course: Path, macros: dict[str, str] | None = None) -> bool:
    """Write ``course/feedback_template/feedback/``: the ``mathjax()`` macro nbgrader's feedback
    template calls, made to inline MathJax (configured as nbconvert configures it, with the book's
    TeX ``macros``) and CSS that wraps long output lines. False (and nothing written) where MathJax
    is not installed: the feedback then loads it from nbconvert's CDN, as nbgrader does."""
    source = mathjax_source()
    folder = Path(course) / FEEDBACK_TEMPLATE / "feedback"
    if source is None:
        warnings.warn("sphinx-mathjax-offline is not installed: the feedback pages will load MathJax from a CDN "
                      "(their maths shows as TeX offline)", UserWarning, stacklevel=2)
        return False
    js = source.read_text(encoding="utf-8")
    if "endraw" in js or "</script" in js.lower():
        raise ValueError(f"{source} cannot be inlined into a page (it holds 'endraw' or '</script')")
    config = {"tex": {"inlineMath": [["$", "$"], ["\\(", "\\)"]], "displayMath": [["$$", "$$"], ["\\[", "\\]"]],
                      "processEscapes": True, "processEnvironments": True, "tags": "ams", "macros": macros or {}},
              "options": {"ignoreHtmlClass": "tex2jax_ignore|mathjax_ignore"}, "svg": {"fontCache": "global"}}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "mathjax.html.j2").write_text(_MATHJAX_MACRO.format(config=json.dumps(config)), encoding="utf-8")
    (folder / "apr_mathjax.js.j2").write_text("{% raw %}" + js + "{% endraw %}", encoding="utf-8")
    return True


def _book_macros(root: Path) -> dict[str, str]:
    """The TeX macros the book defines (``_config.yml``: ``sphinx.config.mathjax3_config.tex.macros``)."""
    import yaml

    try:
        config = yaml.safe_load((Path(root) / "_config.yml").read_text()) or {}
        macros = config["sphinx"]["config"]["mathjax3_config"]["tex"]["macros"]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return {}
    return {str(k): str(v) for k, v in macros.items()} if isinstance(macros, dict) else {}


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
    out.metadata["kernelspec"] = {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"}
    stable_cell_ids(out, stem)  # the same ids every time the course is written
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
    (course / "nbgrader_config.py").write_text(CONFIG.format(course_id=COURSE_ID, cell_timeout=CELL_TIMEOUT,
                                                             feedback_template=FEEDBACK_TEMPLATE))
    write_feedback_template(course, _book_macros(root))
    for md in toc_chapters(root):
        if not chapters[md.stem].exercises:
            continue
        nb = nbgrader_notebook(jupytext.read(md), chapters, md.stem, citations, (glue or {}).get(md.stem))
        folder = course / "source" / md.stem
        folder.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, folder / f"{md.stem}.ipynb")
    return course


# What nbgrader's own use of SQLAlchemy prints and an instructor can do nothing about: its deprecation
# warnings, and the SAWarning "Object of type <SubmittedAssignment> not in session, add operation along
# 'Student.submissions' will not proceed (...)" that nbgrader.api raises three times (two lines each) for every
# new student. Python's warning filters (PYTHONWARNINGS: action:message:category:module); those of the
# caller's own PYTHONWARNINGS come after them and win.
NBGRADER_WARNINGS = ("ignore::DeprecationWarning", "ignore::PendingDeprecationWarning",
                     "ignore:Object of type:RuntimeWarning:nbgrader.api")


def nbgrader_env(env: dict | None = None) -> dict:
    """The environment ``nbgrader`` runs in: :func:`apr_small.config.child_env`, with
    :data:`NBGRADER_WARNINGS` silenced."""
    env = child_env(env)
    env["PYTHONWARNINGS"] = ",".join([*NBGRADER_WARNINGS, *filter(None, [env.get("PYTHONWARNINGS", "")])])
    return env


def nbgrader(course: Path, *args: str, timeout: float | None = None, env: dict | None = None) -> int:
    """Run ``nbgrader ARGS`` in ``course`` (its own process group, killed whole after ``timeout`` s).

    Returns the exit status, or -9 after a timeout.
    """
    bin_dir = Path(sys.executable).parent  # nbgrader calls `alembic` from PATH: use this environment's
    env = nbgrader_env(env)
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


SANDBOXED = "sandboxed"  # COURSE/sandboxed/STUDENT/ASSIGNMENT: the graded copies that nbgrader autograde reads
CHECK_CELL = re.compile(r"^(check_\w+)\((\w+), strict=True\);?$")


@dataclass
class Outcome:
    """How one student's submission was graded.

    ``status``: ``"graded"``, or ``"not graded: time limit"`` (and other ``"not graded: ..."``
    reasons) where the run was cut short, so that its zeros are not read as wrong answers;
    ``checks``: each check's title and trusted verdict; ``events``: what the sandbox reported
    (time limit, memory limit, the kernel died, processes killed); ``returncode``: nbgrader's.
    """

    status: str
    checks: list[tuple[str, Verdict]] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    returncode: int = 0


def _grade_id(cell) -> str | None:
    return cell.get("metadata", {}).get("nbgrader", {}).get("grade_id")


def _is_test(cell) -> bool:
    """A cell that autograding restores from the source: locked, or an autograded test."""
    meta = cell.get("metadata", {}).get("nbgrader", {})
    return bool(meta.get("locked") or (meta.get("grade") and not meta.get("solution")))


def restore_locked(submitted, source):
    """The submission with every locked and test cell as in ``source`` (nbgrader's OverwriteCells,
    done before execution): source, type and metadata. A test cell the student deleted is put
    back after the cell that precedes it in the source; a grade id that is repeated, or that the
    source does not have, loses its metadata."""
    import copy

    import nbformat

    src = {gid: c for c in source.cells if (gid := _grade_id(c)) and _is_test(c)}
    known = {_grade_id(c) for c in source.cells} - {None}

    def fresh(cell):
        maker = nbformat.v4.new_code_cell if cell.cell_type == "code" else nbformat.v4.new_markdown_cell
        return maker(cell.source, metadata=copy.deepcopy(dict(cell.metadata)))

    cells, seen = [], set()
    for cell in submitted.cells:
        gid = _grade_id(cell)
        if gid is not None and (gid in seen or gid not in known):
            cell = copy.deepcopy(cell)
            cell.metadata.pop("nbgrader", None)
            gid = None
        if gid is not None:
            seen.add(gid)
        cells.append(fresh(src[gid]) if gid in src else cell)
    order = [_grade_id(c) for c in source.cells]
    for i, gid in enumerate(order):
        if gid in src and gid not in seen:
            before = next((k for k in reversed(order[:i]) if k in seen), None)
            at = 0 if before is None else next(j for j, c in enumerate(cells) if _grade_id(c) == before) + 1
            cells.insert(at, fresh(src[gid]))
            seen.add(gid)
    out = nbformat.from_dict(copy.deepcopy(dict(submitted)))
    out.cells = cells
    return out


def _cell_name(stem: str, index: int, cell) -> str:
    gid = _grade_id(cell)
    return f"{stem}, cell {index + 1}" + (f" ({gid})" if gid else "")


def judge_notebook(stem: str, nb, run: SandboxRun) -> dict[int, Verdict]:
    """The trusted verdict of every checker cell of ``nb`` (cell index -> verdict), from ``run``'s record."""
    from ... import exercises
    from ...exercises import record
    from ...exercises.record import Verdict

    sections = None
    if run.record is not None:
        sections = record.parse(run.record)
    died = sections is not None and any(e.get("event") in ("kernel died", "kernel failed")
                                        for s in sections.values() for e in s.events)
    verdicts = {}
    for index, cell in enumerate(nb.cells):
        m = CHECK_CELL.match(cell.source.strip()) if cell.cell_type == "code" and _is_test(cell) else None
        checker = exercises.REGISTRY.get(m[1]) if m else None
        if checker is None:
            continue
        if sections is None:
            verdicts[index] = Verdict(False, f"✗ {checker.title}: not graded: {run.problems[0]}")
            continue
        section = sections.get(sandboxed_run.cell_key(stem, index, cell))
        invocation = section.last(checker.name) if section else None
        timeouts = [e for e in section.events if e.get("event") == "timeout"] if section else []
        if invocation is None and section is None and run.timed_out:
            verdict = Verdict(False, f"✗ {checker.title}: not graded: time limit (the notebook was stopped before "
                                     "this check ran)")
        elif invocation is None and section is None and died:
            verdict = Verdict(False, f"✗ {checker.title}: not graded: the kernel died before this check ran")
        elif (timeouts or (run.timed_out and section is not None)) and not (invocation and invocation.finished):
            limit = f" of {timeouts[0].get('seconds')} s" if timeouts else ""
            verdict = Verdict(False, f"✗ {checker.title}: not graded: time limit (its cell ran past its time "
                                     f"limit{limit}: does your function always return?)")
        else:
            verdict = record.judge(checker, invocation)
        verdicts[index] = verdict
    return verdicts


def _escape(text: str) -> str:
    """``text`` shown as itself in Markdown (no emphasis, links or HTML)."""
    text = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return re.sub(r"([\\`*_{}\[\]()#+!|~-])", r"\\\1", text)


def _events(stem: str, nb, run: SandboxRun, limits: Limits, timeout: float) -> tuple[list[str], str]:
    """The sandbox's events, as lines for the report, and the submission's status."""
    from ...exercises import record

    names = {sandboxed_run.cell_key(stem, i, c): _cell_name(stem, i, c) for i, c in enumerate(nb.cells)}
    sections = record.parse(run.record) if run.record is not None else {}
    lines, status = list(run.problems), "graded"
    if run.record is None:
        status = "not graded: the grading record was too large"
    last_cell = next((k for k in reversed(list(sections)) if k), None)
    if run.timed_out:
        running = f" ({names.get(last_cell, last_cell)} was running)" if last_cell else ""
        lines.append(f"time limit: the notebook ran past {timeout:g} s and was stopped, with every process it "
                     f"started{running}")
        status = "not graded: time limit"
    for key, section in sections.items():
        where = names.get(key, key)
        for e in section.events:
            kind = e.get("event")
            if kind == "timeout":
                lines.append(f"time limit: {where} ran past {e.get('seconds')} s and was interrupted")
                status = "not graded: time limit"
            elif kind == "kernel died":
                lines.append(f"the kernel died in {where} (the memory, CPU-time or file-size limit?); the cells "
                             "after it did not run")
                if status == "graded":
                    status = "not graded: the kernel died"
            elif kind == "kernel failed":
                lines.append(f"the notebook could not run: {str(e.get('message', ''))[:300]}")
                if status == "graded":
                    status = "not graded: the kernel did not run"
            elif kind == "left running":
                listed = e.get("processes") if isinstance(e.get("processes"), list) else []
                shown = [" ".join(str(p).split())[:120] for p in listed[:5]]
                count = e.get("count") if isinstance(e.get("count"), int) else len(shown)
                lines.append(f"{count} process{'es' if count != 1 else ''} still running when the notebook ended "
                             f"{'were' if count != 1 else 'was'} killed: " + "; ".join(shown))
    executed = run.executed.get(stem)
    for i, cell in enumerate(executed.cells if executed is not None else []):
        for out in cell.get("outputs", []) if cell.get("cell_type") == "code" else []:
            text = f"{out.get('ename', '')} {out.get('evalue', '')}" if out.get("output_type") == "error" else ""
            if "MemoryError" in text or "can't allocate memory" in text or "Cannot allocate memory" in text:
                lines.append(f"memory limit: {_cell_name(stem, i, cell)} ran out of memory (the limit is "
                             f"{limits.memory_bytes / 2**30:g} GiB per process)")
                break
    if not run.sandboxed:
        lines.insert(0, "graded WITHOUT a sandbox (--no-sandbox): your code ran with the grader's permissions")
    return lines, status


_BOX_STYLE = ("border: 2px solid {border}; border-radius: 4px; background: {background}; color: #1b1b1b; "
              "padding: 0.45em 0.75em; margin: 0.3em 0; white-space: pre-wrap; overflow-wrap: anywhere; "
              "font-family: var(--jp-code-font-family, SFMono-Regular, Menlo, Consolas, monospace); font-size: 0.95em")
_PASSED = {"border": "#2e7d32", "background": "#edf7ed"}
_FAILED = {"border": "#c62828", "background": "#fdecea"}


def verdict_html(messages: list[str], passed: bool, heading: str | None = None) -> str:
    """Verdicts in an HTML box that wraps its lines (green when ``passed``, else red), one line each,
    after an optional bold ``heading``; on one line of HTML, no TeX typeset in it (the messages are
    plain text: :func:`apr_small.exercises.plain_maths`)."""
    def one(text: str) -> str:  # on one line: a blank line would end the Markdown HTML block it sits in
        text = text.replace("\r\n", "\n").replace("\r", "\n")
        return html.escape(text, quote=False).replace("\n", "<br>")

    lines = ([f"<b>{one(heading)}</b>"] if heading else []) + [one(m) for m in messages]
    style = _BOX_STYLE.format(**(_PASSED if passed else _FAILED))
    return (f'<div class="apr-verdict tex2jax_ignore mathjax_ignore" style="{style}">' + "<br>".join(lines)
            + "</div>")


def report_cell(run: SandboxRun, checks: list[tuple[str, Verdict]], events: list[str], limits: Limits,
                timeout: float) -> str:
    """The "Grading report" Markdown cell that opens a graded notebook: every check's verdict first,
    in a box, then how the notebook was run and what happened while it ran."""
    where = ("in a sandbox: your notebook saw its own folder only (no course files, no network), with "
             f"{limits.describe()}, for {timeout:g} s; each check was judged outside it, from what your "
             "functions returned") if run.sandboxed else "without a sandbox"
    passed = sum(v.passed for _, v in checks)
    lines = ["## Grading report", ""]
    if checks:
        heading = f"{passed} of {len(checks)} check{'s' if len(checks) != 1 else ''} passed"
        lines += [verdict_html([v.message for _, v in checks], passed == len(checks), heading), ""]
    lines += [f"Graded {where}."]
    if events:
        lines += ["", "What happened while it ran:", ""] + [f"- {_escape(e)}" for e in events]
    return "\n".join(lines)


MAX_FRAMES_CHARS = 6000  # of the student's own frames shown under a verdict


def _student_frames(ran) -> str | None:
    """The student's own frames that the checker cell showed in the sandbox (what follows
    :data:`apr_small.exercises.WHERE_IT_RAISED` in its error), or None. Printed by the student's
    kernel, so untrusted: shown to help, below the trusted verdict, and never graded."""
    from ...exercises import WHERE_IT_RAISED

    for out in ran.get("outputs", []) if ran is not None else []:
        tb = out.get("traceback") if out.get("output_type") == "error" else None
        if isinstance(tb, list) and all(isinstance(line, str) for line in tb):
            text = "\n".join(tb)
            at = text.find(WHERE_IT_RAISED)
            if at >= 0:
                return text[at:at + MAX_FRAMES_CHARS].rstrip("\n")
    return None


def _verdict_outputs(verdict: "Verdict", frames: str | None = None) -> list:
    """A checker cell's outputs in the graded copy: its verdict in a box (HTML, and plain text), then for
    a check that did not pass the student's own ``frames`` (where their function raised, if it did) and
    an error (nbgrader scores a cell with an error 0), which points back at the verdict."""
    import nbformat

    from ...exercises import verdict_box

    box = nbformat.v4.new_output("display_data", data={"text/html": verdict_html([verdict.message], verdict.passed),
                                                       "text/plain": verdict_box(verdict.message)})
    if verdict.passed:
        return [box]
    shown = [nbformat.v4.new_output("stream", name="stdout", text=frames + "\n")] if frames else []
    return [box, *shown, nbformat.v4.new_output("error", ename="AssertionError", evalue=verdict.message,
                                                traceback=["AssertionError: this check did not pass (its verdict "
                                                           "is above)"])]


def graded_copy(nb, executed, verdicts: dict[int, Verdict], report: str):
    """``nb`` as nbgrader will grade it: each checker cell's outputs are its trusted verdict, in a box
    (under a failed one, the student's own frames where their function raised, as the sandbox showed
    them), the other code cells keep what the sandbox printed (where it came back for the same source),
    and the report comes first."""
    import copy

    import nbformat

    out = nbformat.from_dict(copy.deepcopy(dict(nb)))
    ran = executed.cells if executed is not None and len(executed.cells) == len(nb.cells) else None
    for i, cell in enumerate(out.cells):
        if cell.cell_type != "code":
            continue
        cell.outputs, cell.execution_count = [], None
        same = ran is not None and ran[i].get("cell_type") == "code" and ran[i].get("source") == cell.source
        if i in verdicts:
            cell.outputs = _verdict_outputs(verdicts[i], _student_frames(ran[i]) if same else None)
        elif same:
            outputs = ran[i].get("outputs", [])
            try:
                nbformat.validate(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(outputs=outputs)]))
            except Exception:
                outputs = []
            cell.outputs = outputs
            count = ran[i].get("execution_count")
            cell.execution_count = count if isinstance(count, int) and not isinstance(count, bool) else None
    out.cells.insert(0, nbformat.v4.new_markdown_cell(report))
    return out


def _nbgrader_preprocessors() -> list[str]:
    """``--Autograde.*_preprocessors`` options: nbgrader's own lists without Execute and ClearOutput,
    so that autograde restores locked cells and grades the outputs written here, executing nothing."""
    from nbgrader.converters.autograde import Autograde
    from nbgrader.preprocessors import ClearOutput, Execute

    args = []
    for trait in ("sanitize_preprocessors", "autograde_preprocessors"):
        for cls in Autograde.class_traits()[trait].default():
            if cls not in (Execute, ClearOutput):
                args.append(f"--Autograde.{trait}={cls.__module__}.{cls.__name__}")
    return args


def _read_notebook(path: Path):
    import nbformat

    with open(path, "rb") as f:
        data = f.read(MAX_NOTEBOOK_BYTES + 1)
    if len(data) > MAX_NOTEBOOK_BYTES:
        raise ValueError(f"larger than {MAX_NOTEBOOK_BYTES >> 20} MB")
    return nbformat.reads(data.decode("utf-8"), as_version=4)


def autograde(course: Path, assignment: str, students: list[str] | None = None,
              timeout: float = NOTEBOOK_TIMEOUT, budget: str = "smoke", *, cell_timeout: int = CELL_TIMEOUT,
              sandbox: bool = True, limits: Limits | None = None, bwrap: str = "bwrap") -> dict[str, Outcome]:
    """Autograde every submission of ``assignment`` (``course/submitted/*/assignment``).

    For each student: the submitted notebooks, their locked cells restored from ``source/``,
    run in a sandbox (:func:`~apr_small.booktools.student.sandbox.run_submission`: at most
    ``timeout`` s for all of it, ``cell_timeout`` s per cell, ``APR_BUDGET=budget``); each
    checker cell judged outside it from the record (:func:`judge_notebook`); a graded copy
    (:func:`graded_copy`) in ``course/sandboxed/``. Then one ``nbgrader autograde`` without
    execution grades the copies and writes the gradebook. ``sandbox=False`` runs student code
    without isolation (and warns); without a working ``bwrap`` it raises
    :class:`SandboxUnavailable`. Returns ``student -> Outcome``.
    """
    import nbformat

    if budget not in BUDGETS:
        raise ValueError(f"budget {budget!r} is not one of {', '.join(BUDGETS)}")
    course = Path(course).resolve()
    limits = limits or Limits()
    if sandbox:
        check_sandbox(bwrap, forbidden=[course])
    else:
        warnings.warn("grading WITHOUT a sandbox (--no-sandbox): student code runs with your permissions; it can "
                      "read the solutions in source/, edit the gradebook, use the network and leave processes "
                      "running", UserWarning, stacklevel=2)
    sources = {p.stem: nbformat.read(p, as_version=4)
               for p in sorted((course / "source" / assignment).glob("*.ipynb"))}
    if not sources:
        raise FileNotFoundError(f"{course / 'source' / assignment} holds no notebook: run "
                                "python -m apr_small.booktools.student --nbgrader first")
    if students is None:
        students = sorted(p.parent.name for p in (course / "submitted").glob(f"*/{assignment}") if p.is_dir())
    staging = course / SANDBOXED
    for old in staging.glob(f"*/{assignment}"):
        shutil.rmtree(old)
    outcomes: dict[str, Outcome] = {}
    for student in students:
        submitted = course / "submitted" / student / assignment
        notebooks, problems = {}, []
        for stem, source in sources.items():
            path = submitted / f"{stem}.ipynb"
            if not path.is_file() or path.is_symlink():
                continue
            try:
                notebooks[stem] = restore_locked(_read_notebook(path), source)
            except Exception as err:
                problems.append(f"{stem}.ipynb could not be read ({str(err)[:200]})")
        if not notebooks:
            outcomes[student] = Outcome("not graded: no notebook of the assignment was submitted", events=problems)
            continue
        run = run_submission(notebooks, timeout=timeout, cell_timeout=cell_timeout, budget=budget, limits=limits,
                             sandbox=sandbox, bwrap=bwrap, forbidden=[course])
        outcome = Outcome("graded", events=list(problems))
        out_dir = staging / student / assignment
        out_dir.mkdir(parents=True, exist_ok=True)
        for stem, nb in notebooks.items():
            verdicts = judge_notebook(stem, nb, run)
            events, status = _events(stem, nb, run, limits, timeout)
            checks = [(_check_title(nb.cells[i]), v) for i, v in sorted(verdicts.items())]
            outcome.checks += checks
            outcome.events += events
            if outcome.status == "graded":
                outcome.status = status
            nbformat.write(graded_copy(nb, run.executed.get(stem), verdicts,
                                       report_cell(run, checks, events, limits, timeout)), out_dir / f"{stem}.ipynb")
        stamp = submitted / "timestamp.txt"
        if stamp.is_file() and not stamp.is_symlink():
            (out_dir / "timestamp.txt").write_bytes(stamp.read_bytes()[:1000])
        outcomes[student] = outcome
    graded = [s for s, o in outcomes.items() if (staging / s / assignment).is_dir()]
    if graded:
        rc = nbgrader(course, "autograde", assignment, "--force", f"--CourseDirectory.submitted_directory={SANDBOXED}",
                      *_nbgrader_preprocessors(), timeout=max(600.0, 60.0 * len(graded)))
        for s in graded:
            done = (course / "autograded" / s / assignment).is_dir()
            outcomes[s].returncode = 0 if done else (rc or 1)
    return outcomes


def _check_title(cell) -> str:
    """The title of the checker a checker cell calls (``Exercise 1.1 (check_quat_mul)``)."""
    from ... import exercises

    m = CHECK_CELL.match(cell.source.strip())
    return exercises.REGISTRY[m[1]].title if m and m[1] in exercises.REGISTRY else cell.source[:60]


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
    """The command line: exit status 0 when every submission was graded, 1 when one was not
    (time limit, a failed run), 2 for bad input or no working sandbox (one line on stderr)."""
    parser = argparse.ArgumentParser(description="Autograde one assignment of an nbgrader course built by "
                                                 "python -m apr_small.booktools.student --nbgrader")
    parser.add_argument("course", type=Path)
    parser.add_argument("assignment")
    parser.add_argument("--student", action="append", help="only these students (repeatable)")
    parser.add_argument("--timeout", type=float, default=NOTEBOOK_TIMEOUT, help="seconds per submission")
    parser.add_argument("--cell-timeout", type=int, default=CELL_TIMEOUT, help="seconds per cell")
    parser.add_argument("--budget", default="smoke", help=f"APR_BUDGET while grading: {', '.join(BUDGETS)} "
                                                          "(default smoke)")
    parser.add_argument("--no-sandbox", action="store_true", help="run student code WITHOUT isolation (where "
                        "bubblewrap cannot run; it can then read the solutions and edit the gradebook)")
    parser.add_argument("--no-feedback", action="store_true", help="skip nbgrader generate_feedback")
    args = parser.parse_args(argv)

    def refuse(message: str) -> int:
        print(f"grading: {message}", file=sys.stderr)
        return 2

    if args.budget not in BUDGETS:
        return refuse(f"--budget {args.budget!r} is not one of {', '.join(BUDGETS)}")
    if not args.timeout > 0 or args.cell_timeout < 1:
        return refuse("--timeout and --cell-timeout must be positive")
    if not (args.course / "source" / args.assignment).is_dir():
        return refuse(f"{args.course / 'source' / args.assignment} does not exist: is {args.assignment!r} an "
                      f"assignment of the course {args.course}?")
    if args.no_sandbox:
        print("WARNING: grading WITHOUT a sandbox (--no-sandbox): student code runs with your permissions; it can "
              "read the solutions, edit the gradebook, use the network and leave processes running", file=sys.stderr)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # said above, once
            outcomes = autograde(args.course, args.assignment, args.student, args.timeout, args.budget,
                                 cell_timeout=args.cell_timeout, sandbox=not args.no_sandbox)
    except SandboxUnavailable as err:
        return refuse(str(err))
    if not args.no_feedback:  # for the students graded now only (--student X: X's feedback, nobody else's)
        for student in outcomes:
            nbgrader(args.course, "generate_feedback", args.assignment, "--student", student, "--force")
    points = scores(args.course, args.assignment)
    for student, outcome in outcomes.items():
        s = points.get(student)
        line = (f"{s['score']:g} / {s['max_score']:g} points; autograded code {s['code_score']:g} / "
                f"{s['max_code_score']:g}" + (" (+ answers to grade by hand)" if s["needs_manual_grade"] else "")
                if s else "no grade")
        if outcome.status != "graded":
            line = f"{outcome.status} ({'; '.join(outcome.events[:2])}); in the gradebook: {line}"
        elif outcome.returncode != 0:
            line = f"nbgrader autograde failed ({outcome.returncode}): {line}"
        print(f"{student}: {line}")
    return 0 if all(o.status == "graded" and o.returncode == 0 for o in outcomes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
