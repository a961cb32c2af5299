"""Per-chapter numbers in the book: Exercise 8.4, Eq. (8.3), Theorem 5.1.

Sphinx numbers figures, equations, exercises and theorems (everything "enumerable")
within sections only when the toctree is numbered; our TOC is not (the front matter and
the benchmark chapter 50 have no place in 1, 2, 3, ...), so Sphinx would count them
across the whole book ("Exercise 45"). This extension renumbers them per page after
Sphinx has assigned its numbers: on a chapter page ``chapters/NN_topic`` item k of each
kind becomes ``NN.k``; on any other page it becomes ``k``. The chapter number is the
file's ``NN`` prefix (DESIGN.md fixes it), so the book, the student notebooks
(:mod:`apr_small.booktools.student`) and the checkers' messages (:mod:`apr_small.exercises`) use one
numbering.

Use: ``sphinx: extra_extensions: [apr_small.booktools.numbering]`` in ``_config.yml``.
"""

from __future__ import annotations

import re
from pathlib import PurePosixPath

_CHAPTER = re.compile(r"^(\d+)_")


def chapter_number(name) -> int | None:
    """The chapter number of a chapter file or docname (``chapters/08_canet`` -> 8), else None."""
    path = PurePosixPath(str(name).replace("\\", "/"))
    if len(path.parts) < 2 or path.parts[-2] != "chapters":
        return None
    m = _CHAPTER.match(path.name)
    return int(m.group(1)) if m else None


def renumber(fignumbers: dict[str, dict[str, dict[str, tuple[int, ...]]]]) -> dict:
    """Per-page numbers from Sphinx's book-wide ones.

    ``fignumbers[docname][figtype][node_id]`` is Sphinx's number tuple; the result keeps
    each page's order of each figtype and numbers it ``(chapter, k)`` on chapter pages and
    ``(k,)`` elsewhere, k = 1, 2, ...
    """
    out = {}
    for docname, by_type in fignumbers.items():
        prefix = () if chapter_number(docname) is None else (chapter_number(docname),)
        out[docname] = {
            figtype: {node_id: (*prefix, k) for k, node_id in enumerate(sorted(ids, key=ids.get), start=1)}
            for figtype, ids in by_type.items()
        }
    return out


def _renumber_env(app, env) -> list[str]:
    new = renumber(env.toc_fignumbers)
    previous = getattr(env, "apr_small_fignumbers", {})
    env.toc_fignumbers = new
    env.apr_small_fignumbers = new
    return [doc for doc, nums in new.items() if nums != previous.get(doc)]


def setup(app):
    # priority 900: after Sphinx's own TocTreeCollector (500) has assigned book-wide numbers
    app.connect("env-get-updated", _renumber_env, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
