"""A book of one small chapter in a temporary folder, for the student-edition and grading tests."""

from pathlib import Path

HEADER = '''---
jupytext:
  text_representation:
    extension: .md
    format_name: myst
kernelspec:
  display_name: Python 3
  language: python
  name: python3
---
'''


def make_book(tmp_path: Path, chapter: str, stem: str = "01_x", config: str = "title: T\n",
              extra_pages: dict[str, str] | None = None) -> Path:
    """``tmp_path/repo`` with ``_config.yml``, a ``_toc.yml`` listing ``chapters/<stem>`` (then the
    ``extra_pages``, ``book/<name>`` -> text), ``book/intro.md`` and the chapter (``HEADER`` + ``chapter``)."""
    root = tmp_path / "repo"
    (root / "chapters").mkdir(parents=True)
    (root / "book").mkdir()
    (root / "book" / "intro.md").write_text("# Intro\n\nTeachers: {doc}`instructors`.\n")
    toc = f"format: jb-book\nroot: book/intro\nparts:\n  - caption: C\n    chapters:\n      - file: chapters/{stem}\n"
    for name, text in (extra_pages or {}).items():
        (root / "book" / name).write_text(text)
        if name.endswith(".md"):
            toc += f"  - caption: {name}\n    chapters:\n      - file: book/{name[:-3]}\n"
    (root / "_config.yml").write_text(config)
    (root / "_toc.yml").write_text(toc)
    (root / "chapters" / f"{stem}.md").write_text(HEADER + chapter)
    return root
