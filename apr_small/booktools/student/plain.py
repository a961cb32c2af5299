"""MyST Markdown -> Markdown that plain Jupyter renders (Notebook, Lab without MyST, VS Code).

The book's chapters use MyST: exercise and theorem directives, ``{eq}`` / ``{ref}`` /
``{cite}`` / ``{glue:text}`` roles, labelled ``$$ ... $$ (label)`` equations. Plain
Jupyter shows those as raw text. :func:`plain_markdown` rewrites one markdown cell:

* ``{exercise}`` / ``{exercise-start}`` -> a heading ``### Exercise 8.4: Title`` with an
  anchor ``<a id="ex-08-loss"></a>``; ``{exercise-end}`` disappears;
* ``{prf:theorem}`` -> ``**Theorem 5.1 (Title).**``, ``{prf:proof}`` -> ``*Proof.* ... ∎``;
  admonitions become block quotes; other directives keep their text;
* a labelled equation gets ``\\tag{1.3}`` (MathJax numbers it) and an anchor;
* ``{eq}`` -> ``Eq. (1.3)``, ``{ref}`` / ``{numref}`` / ``{prf:ref}`` -> ``Exercise 8.6``,
  ``Theorem 5.1`` or the target's heading, linked to its anchor (in another chapter's
  notebook where it lives there);
* ``{cite}`` / ``{cite:p}`` -> ``(Kendall et al., 2015)``, ``{cite:t}`` -> ``Kendall et al. (2015)``;
* ``{glue:text}`name:.2f``` -> the glued value, formatted as the book does, when the
  notebook was executed; otherwise ``[name]`` (the top of the notebook says what that is).

Code blocks and inline code are left alone. An unknown label raises ``ValueError``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from .chapter import DIRECTIVE, Chapter, directive_options

_ROLE = re.compile(r"\{(?P<role>[\w:.-]+)\}`(?P<content>[^`]*)`")
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,}|:{3,})(?P<info>[^\n]*)$")
_EXPLICIT = re.compile(r"^(?P<text>.*?)\s*<(?P<target>[^<>]+)>$", re.S)
_ADMONITIONS = {"note", "tip", "hint", "important", "warning", "caution", "attention", "danger", "error",
                "seealso", "admonition", "margin", "sidebar", "dropdown", "topic"}
GLUE_PLACEHOLDER = "[{name}]"


@dataclass
class References:
    """Everything a chapter's roles can point to, across the book's chapters.

    ``chapters`` maps a chapter stem to its :class:`~apr_small.booktools.student.chapter.Chapter`;
    ``current`` is the stem being converted (links to it stay in the notebook);
    ``citations`` maps a BibTeX key to ``(authors, year)``; ``glue`` maps a glue name to its
    text/plain value, or is ``None`` when the notebook was not executed; ``unfilled`` collects
    the names written as placeholders (``[name]``) since it was last cleared.
    """

    chapters: dict[str, Chapter]
    current: str
    citations: dict[str, tuple[str, str]] = field(default_factory=dict)
    glue: dict[str, str] | None = None
    unfilled: list[str] = field(default_factory=list)

    def _link(self, text: str, stem: str, label: str) -> str:
        where = "" if stem == self.current else f"{stem}.ipynb"
        return f"[{text}]({where}#{label})"

    def equation(self, label: str) -> str:
        for stem, ch in self.chapters.items():
            if label in ch.equations:
                return self._link(f"Eq. ({ch.equations[label]})", stem, label)
        raise ValueError(f"{self.current}: {{eq}} names an unknown equation label {label!r}")

    def reference(self, label: str, text: str | None = None) -> str:
        for stem, ch in self.chapters.items():
            if label in ch.exercises:
                return self._link(text or f"Exercise {ch.exercises[label].number}", stem, label)
            if label in ch.theorems:
                kind, number = ch.theorems[label]
                return self._link(text or f"{kind} {number}", stem, label)
            if label in ch.equations:
                return self._link(text or f"Eq. ({ch.equations[label]})", stem, label)
            if label in ch.targets:
                return self._link(text or ch.targets[label], stem, label)
        raise ValueError(f"{self.current}: a reference names an unknown label {label!r}")

    def cite(self, keys: str, textual: bool) -> str:
        parts = []
        for key in (k.strip() for k in keys.split(",") if k.strip()):
            if key not in self.citations:
                raise ValueError(f"{self.current}: {{cite}} names {key!r}, which is not in the bibliography")
            authors, year = self.citations[key]
            parts.append(f"{authors} ({year})" if textual else f"{authors}, {year}")
        return "; ".join(parts) if textual else f"({'; '.join(parts)})"

    def glued(self, spec: str) -> str:
        from myst_nb.core.variables import format_plain_text

        name, _, fmt = spec.rpartition(":") if ":" in spec else (spec, "", "")
        if self.glue is None:
            self.unfilled.append(name)
            return GLUE_PLACEHOLDER.format(name=name)
        if name not in self.glue:
            raise ValueError(f"{self.current}: glue {name!r} is used in the text but no cell glues it")
        return format_plain_text(self.glue[name], fmt)


def citations_from_bibtex(path) -> dict[str, tuple[str, str]]:
    """``key -> (authors, year)`` in author-year style ("Kendall et al.", "2015") from a .bib file."""
    from pybtex.database import parse_file

    out = {}
    for key, entry in parse_file(str(path)).entries.items():
        people = entry.persons.get("author") or entry.persons.get("editor") or []
        last = [" ".join(p.last_names).replace("{", "").replace("}", "") for p in people]
        if not last:
            authors = entry.fields.get("organization", key)
        elif len(last) == 1:
            authors = last[0]
        elif len(last) == 2:
            authors = f"{last[0]} and {last[1]}"
        else:
            authors = f"{last[0]} et al."
        out[key] = (authors, entry.fields.get("year", "n.d."))
    return out


def _roles(text: str, refs: References) -> str:
    """Replace the MyST roles of a line of prose, leaving inline code alone."""

    def role(m: re.Match) -> str:
        name, content = m["role"], m["content"]
        explicit = _EXPLICIT.match(content)
        text, target = (explicit["text"], explicit["target"]) if explicit else (None, content)
        if name == "eq":
            return refs.equation(target)
        if name in ("ref", "numref", "prf:ref"):
            return refs.reference(target, text)
        if name.startswith("cite"):
            return refs.cite(target, textual=name in ("cite:t", "cite:ts", "cite:ct"))
        if name.startswith("glue"):
            return refs.glued(content)
        if name == "math":
            return f"${content}$"
        if name == "doc":
            return text or target.rsplit("/", 1)[-1]
        return text or content  # sub, sup, abbr, term, ...: their text

    return _ROLE.sub(role, text)


def _closing(lines: list[str], i: int, fence: str) -> int:
    """Index of the line closing the fence opened on line ``i`` (``len(lines)`` if none)."""
    close = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$")
    for j in range(i + 1, len(lines)):
        if close.match(lines[j]):
            return j
    return len(lines)


def _anchor(label: str) -> str:
    return f'<a id="{label}"></a>'


def _directive(name: str, arg: str, body: str, refs: References) -> list[str]:
    options, body = directive_options(body)
    label = options.get("label")
    chapter = refs.chapters.get(refs.current)
    inner = plain_markdown(body, refs).strip("\n")
    title = _roles(arg, refs).strip()
    if name in ("exercise", "exercise-start"):
        number = chapter.exercises[label].number if chapter and label in chapter.exercises else "?"
        head = f"### {_anchor(label) if label else ''}Exercise {number}" + (f": {title}" if title else "")
        return [head, ""] + ([inner, ""] if inner else [])
    if name in ("exercise-end", "solution", "solution-start", "solution-end"):
        return []
    if name == "prf:proof":
        return [f"*Proof.* {inner} ∎", ""]
    if name.startswith("prf:"):
        kind, number = chapter.theorems.get(label, (name.split(":", 1)[1].capitalize(), "")) if chapter else ("", "")
        head = f"{kind} {number}".strip() + (f" ({title})" if title else "")
        return [(f"{_anchor(label)}" if label else "") + f"**{head}.** {inner}", ""]
    if name == "math":
        number = chapter.equations.get(label) if chapter and label else None
        tag = f" \\tag{{{number}}}" if number else ""
        return ([_anchor(label)] if label else []) + [f"$$\n{body.strip()}{tag}\n$$", ""]
    if name in _ADMONITIONS:
        head = title if name == "admonition" and title else (title or name.capitalize())
        quoted = [f"> **{head}.**", ">"] + [f"> {line}" if line else ">" for line in inner.split("\n")]
        return quoted + [""]
    if name == "figure":
        caption = inner.strip()
        return [f"![{caption}]({arg.strip()})", "", f"*{caption}*" if caption else "", ""]
    return ([f"**{title}**", ""] if title else []) + ([inner, ""] if inner else [])


def _display_math(lines: list[str], i: int, refs: References) -> tuple[list[str], int]:
    """A ``$$ ... $$`` block starting on line ``i``; with a label it gets ``\\tag`` and an anchor."""
    first = lines[i].strip()
    j = i
    if not (len(first) > 2 and first.rstrip().endswith("$$") and first != "$$") and not re.search(
            r"^\$\$.*\$\$[ \t]*\([^)]+\)$", first):
        j = i + 1
        while j < len(lines) and "$$" not in lines[j]:
            j += 1
    block = "\n".join(lines[i:j + 1])
    m = re.search(r"\$\$[ \t]*\((?P<label>[^)\s]+)\)[ \t]*$", block)
    if not m:
        return lines[i:j + 1], j + 1
    label = m["label"]
    chapter = refs.chapters.get(refs.current)
    number = chapter.equations.get(label) if chapter else None
    body = block[: m.start()].rstrip()
    assert body.startswith("$$")
    body = body[2:].strip("\n")
    tag = f" \\tag{{{number}}}" if number else ""
    return [_anchor(label), f"$$\n{body.strip()}{tag}\n$$"], j + 1


def plain_markdown(text: str, refs: References) -> str:
    """One MyST markdown cell as plain Jupyter Markdown (see the module docstring)."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        fence = _FENCE.match(line)
        if fence:
            j = _closing(lines, i, fence["fence"])
            d = DIRECTIVE.match(line)
            if d:
                out.extend(_directive(d["name"], d["arg"], "\n".join(lines[i + 1:j]), refs))
            else:
                out.extend(lines[i:j + 1])  # a code block: verbatim
            i = j + 1
            continue
        if line.strip().startswith("$$"):
            block, i = _display_math(lines, i, refs)
            out.extend(block)
            continue
        target = re.match(r"^\((?P<label>[^)\s]+)\)=[ \t]*$", line)
        if target:
            out.append(_anchor(target["label"]))
            i += 1
            continue
        out.append(_roles(line, refs))
        i += 1
    return re.sub(r"\n{3,}", "\n\n", "\n".join(out)).strip("\n") + "\n"
