"""What a chapter notebook holds for the student edition.

A chapter (``chapters/NN_topic.md``, read with jupytext) has exercises written with
sphinx-exercise: ``{exercise}`` with a ``{solution}`` (a written answer), or
``{exercise-start}`` ... ``{exercise-end}`` with a gated ``{solution-start}`` ...
``{solution-end}`` whose code cells are the reference solution. This module finds them,
gives every exercise, labelled equation and theorem the number the book gives it
(:mod:`apr_small.booktools.numbering`: ``8.4``), and removes the solutions.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..numbering import chapter_number

# a directive's opening fence: ```{name} argument  or  :::{name} argument
DIRECTIVE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|:{3,})\{(?P<name>[\w:.-]+)\}[ \t]*(?P<arg>[^\n]*)$", re.M)
_OPTION = re.compile(r"^[ \t]*:(?P<key>[\w-]+):[ \t]*(?P<value>[^\n]*)$")
_PLAIN_SOLUTION = re.compile(
    r"^(?P<fence>`{3,}|:{3,})\{solution\}[ \t]*(?P<label>\S*)[^\n]*\n(?P<body>.*?)^(?P=fence)[ \t]*(?:\n|\Z)",
    re.S | re.M,
)
_GATED_START = re.compile(r"^(?P<fence>`{3,}|:{3,})\{solution-start\}[ \t]*(?P<label>\S*)[^\n]*\n(?:.*?\n)??(?P=fence)[ \t]*(?:\n|\Z)",
                          re.S | re.M)
_GATED_END = re.compile(r"^(?P<fence>`{3,}|:{3,})\{solution-end\}[^\n]*\n(?:.*?\n)??(?P=fence)[ \t]*(?:\n|\Z)",
                        re.S | re.M)
# the closing line of a labelled display equation: ... $$ (eq-01-so3)
_EQUATION_LABEL = re.compile(r"\$\$[ \t]*\((?P<label>[^)\s]+)\)[ \t]*$", re.M)
# MyST targets: (label)=
_TARGET = re.compile(r"^\((?P<label>[^)\s]+)\)=[ \t]*\n+(?:#+[ \t]+(?P<heading>[^\n]+))?", re.M)
PLACEHOLDER = "# Your answer here (this exercise has no checker: your teacher reads it).\n"


@dataclass
class Exercise:
    """One exercise of a chapter: its label, the book's number, its title and its solution."""

    label: str
    number: str
    title: str
    gated: bool                                        # exercise-start/-end with a code solution
    solution_markdown: list[str] = field(default_factory=list)  # the written part of the solution
    solution_code: list[str] = field(default_factory=list)      # the code cells of the solution


@dataclass
class Chapter:
    """The numbered things of one chapter notebook, keyed by their labels."""

    stem: str
    number: int | None
    exercises: dict[str, Exercise]
    equations: dict[str, str]                    # label -> "1.3"
    theorems: dict[str, tuple[str, str]]         # label -> ("Theorem", "5.1")
    targets: dict[str, str]                      # label -> the heading text after "(label)="


def directive_options(body: str) -> tuple[dict[str, str], str]:
    """Split a directive's body into its ``:key: value`` options and the rest."""
    options, lines = {}, body.split("\n")
    while lines and (m := _OPTION.match(lines[0])):
        options[m["key"]] = m["value"].strip()
        lines.pop(0)
    return options, "\n".join(lines)


def _number(chapter: int | None, k: int) -> str:
    return f"{chapter}.{k}" if chapter is not None else str(k)


def _directive_spans(text: str):
    """``(name, arg, options, start, end)`` of every top-level directive of a markdown text."""
    pos = 0
    while (m := DIRECTIVE.search(text, pos)) is not None:
        fence = m["fence"]
        close = re.compile(rf"^{re.escape(m['indent'])}{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$", re.M)
        end = close.search(text, m.end())
        stop = end.end() if end else len(text)
        options, _ = directive_options(text[m.end() + 1: end.start() if end else len(text)])
        yield m["name"], m["arg"].strip(), options, m.start(), stop
        pos = m.end()  # nested directives are visited too (a theorem inside an admonition)


def scan(nb, path: Path) -> Chapter:
    """Find the exercises, labelled equations, theorems and targets of a chapter notebook."""
    path = Path(path)
    num = chapter_number(f"chapters/{path.name}")  # from the NN_ prefix, wherever the file lies
    exercises: dict[str, Exercise] = {}
    equations: dict[str, str] = {}
    theorems: dict[str, tuple[str, str]] = {}
    targets: dict[str, str] = {}
    counters: dict[str, int] = {}
    gated_label: str | None = None

    def count(kind: str) -> str:
        counters[kind] = counters.get(kind, 0) + 1
        return _number(num, counters[kind])

    for cell in nb.cells:
        if cell.cell_type != "markdown":
            if gated_label is not None:
                exercises[gated_label].solution_code.append(cell.source)
            continue
        src = cell.source
        # every numbered or solution-related thing of the cell, in the order of the text
        events = [(m.start(), m.end(), "gated-start", m["label"], None) for m in _GATED_START.finditer(src)]
        events += [(m.start(), m.end(), "gated-end", None, None) for m in _GATED_END.finditer(src)]
        events += [(m.start(), m.end(), "solution", m["label"], m["body"]) for m in _PLAIN_SOLUTION.finditer(src)]
        events += [(m.start(), m.end(), "equation", m["label"], None) for m in _EQUATION_LABEL.finditer(src)]
        events += [(m.start(), m.end(), "target", m["label"], m["heading"]) for m in _TARGET.finditer(src)]
        events += [(start, start + 1, name, arg, options) for name, arg, options, start, _ in _directive_spans(src)
                   if not name.startswith("solution")]
        pos = 0
        for start, end, kind, label, extra in sorted(events, key=lambda e: e[0]):
            if gated_label is not None and kind == "gated-end" and src[pos:start].strip():
                exercises[gated_label].solution_markdown.append(src[pos:start].strip())
            if kind == "gated-start":
                if label not in exercises:
                    raise ValueError(f"{path.name}: a {{solution-start}} for {label!r} comes before its exercise")
                gated_label, pos = label, end
            elif kind == "gated-end":
                gated_label = None
            elif kind == "solution":
                if label not in exercises:
                    raise ValueError(f"{path.name}: a {{solution}} for {label!r} comes before its exercise")
                exercises[label].solution_markdown.append(directive_options(extra)[1].strip())
            elif kind == "equation":
                equations[label] = count("equation")
            elif kind == "target":
                targets[label] = (extra or label).strip()
            elif kind in ("exercise", "exercise-start"):
                if not extra.get("label"):
                    raise ValueError(f"{path.name}: the exercise {label!r} has no :label:")
                exercises[extra["label"]] = Exercise(extra["label"], count("exercise"), label,
                                                     gated=kind == "exercise-start")
            elif kind.startswith("prf:") and kind != "prf:proof" and extra.get("label"):
                theorems[extra["label"]] = (kind.split(":", 1)[1].capitalize(), count(kind))
            elif kind == "math" and extra.get("label"):
                equations[extra["label"]] = count("equation")
        if gated_label is not None and src[pos:].strip():
            exercises[gated_label].solution_markdown.append(src[pos:].strip())
    if gated_label is not None:
        raise ValueError(f"{path.name}: the {{solution-start}} of {gated_label!r} has no {{solution-end}}")
    return Chapter(path.stem, num, exercises, equations, theorems, targets)


def _stub_cell(label: str):
    """The code cell that takes a gated solution's place: stubs and checker calls, or a placeholder."""
    import nbformat

    from ... import exercises

    checkers = exercises.for_exercise(label)
    if checkers:
        stubs = dict.fromkeys(c.stub() for c in checkers)
        # each call ends with ';': the checker prints its verdict, and Jupyter would echo True/False after it
        source = "\n\n".join(stubs) + "\n" + "\n".join(f"{c.call()};" for c in checkers)
    else:
        source = PLACEHOLDER
    cell = nbformat.v4.new_code_cell(source.rstrip("\n"))
    cell.metadata["apr_small"] = {"exercise": label, "role": "stub"}
    return cell


def is_stub(cell) -> bool:
    """Whether ``cell`` is the stub :func:`strip_solutions` put where a gated solution was."""
    return cell.get("metadata", {}).get("apr_small", {}).get("role") == "stub"


def strip_solutions(nb):
    """A copy of the notebook ``nb`` (nbformat) without solutions.

    Every ``{solution}`` block and every cell between ``{solution-start}`` and
    ``{solution-end}`` is removed. A gated solution's place is taken by one code cell (see
    :func:`is_stub`) with a stub of each function the exercise asks for and its checker
    call, ``check_quat_mul(quat_mul_mine);``, from the checker registry; an exercise
    without a checker gets a commented placeholder.
    """
    out = copy.deepcopy(nb)
    cells = []
    gated: str | None = None
    for cell in out.cells:
        if cell.cell_type != "markdown":
            if gated is None:
                cells.append(cell)
            continue
        src = cell.source
        if gated is not None:
            m = _GATED_END.search(src)
            if not m:
                continue  # markdown inside a gated solution
            src = src[m.end():]
            gated = None
        src = _PLAIN_SOLUTION.sub("", src)
        while (m := _GATED_START.search(src)) is not None:
            label = m["label"]
            end = _GATED_END.search(src, m.end())
            head = src[: m.start()]
            if head.strip():
                cells.append(_markdown_like(cell, head))
            cells.append(_stub_cell(label))
            if end:  # start and end in the same cell: no code cell between them
                src = src[end.end():]
            else:
                src, gated = "", label
        if src.strip():
            cells.append(_markdown_like(cell, src))
    if gated is not None:
        raise ValueError(f"the {{solution-start}} of {gated!r} has no matching {{solution-end}}")
    out.cells = cells
    return out


def _markdown_like(cell, source: str):
    """A new markdown cell with ``cell``'s metadata and the given source."""
    import nbformat

    return nbformat.v4.new_markdown_cell(source.strip("\n") + "\n", metadata=copy.deepcopy(cell.metadata))


def stable_cell_ids(nb, stem: str) -> None:
    """Number ``nb``'s cells ``<chapter>-<k>`` (``06-000``, ...): the same ids on every build, where
    nbformat's new cells would get random ones (and a re-released notebook would differ in every cell)."""
    prefix = stem.split("_")[0]
    for k, cell in enumerate(nb.cells):
        cell["id"] = f"{prefix}-{k:03d}"
