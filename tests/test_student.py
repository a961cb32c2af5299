"""The student edition: no solution, a stub and a checker call per code exercise, plain Markdown
that any Jupyter renders, and an HTML book without the instructor pages."""

import re
from pathlib import Path

import jupytext
import nbformat
import pytest
import yaml

import _mini_book
from apr_small import exercises
from apr_small.booktools import student
from apr_small.booktools.student.plain import References, plain_markdown

ROOT = Path(__file__).resolve().parents[1]

CHAPTER = '''# A chapter

See {doc}`../book/instructors` and {cite:t}`kendall2015posenet`.

```{code-cell} ipython3
x = 1
from myst_nb import glue
from apr_small.exercises import check_quat_mul
glue("answer", 0.123456, display=False)
```

The answer is {glue:text}`answer:.2f`, from {eq}`eq-01-x`:

$$
x = 1
$$ (eq-01-x)

```{prf:theorem} Double cover
:label: thm-01-double
Two.
```

```{exercise} Think
:label: ex-01-think
Why? Compare with {ref}`ex-01-hamilton`.
```

```{solution} ex-01-think
:class: dropdown
Because SECRET-PLAIN.
```

```{exercise-start} Code it
:label: ex-01-hamilton
```
Write `quat_mul_mine`, {prf:ref}`thm-01-double`.
```{exercise-end}
```

```{solution-start} ex-01-hamilton
:class: dropdown
```

```{code-cell} ipython3
def quat_mul_mine(p, q):
    return "SECRET-CODE"
```

Some SECRET-TEXT inside the solution.

```{code-cell} ipython3
check_quat_mul(quat_mul_mine, strict=True)
```

```{solution-end}
```

```{exercise-start} Free form
:label: ex-01-free
```
Plot something.
```{exercise-end}
```

```{solution-start} ex-01-free
```

```{code-cell} ipython3
print("SECRET-PLOT")
```

```{solution-end}
```

## After

```{code-cell} ipython3
y = 2
```
'''

BIB = "@article{kendall2015posenet, author = {Kendall, Alex and Grimes, Matthew and Cipolla, Roberto}, " \
      "title = {PoseNet}, journal = {ICCV}, year = {2015}}\n"


def make_book(tmp_path: Path) -> Path:
    return _mini_book.make_book(
        tmp_path, CHAPTER, config='title: T\nexclude_patterns: ["chapters/*.ipynb"]\nbibtex_bibfiles: [book/refs.bib]\n',
        extra_pages={"instructors.md": "# For instructors\n", "refs.bib": BIB})


def test_strip_solutions_leaves_stubs_and_checker_calls(tmp_path):
    root = make_book(tmp_path)
    nb = student.strip_solutions(jupytext.read(root / "chapters" / "01_x.md"))
    text = "\n".join(c.source for c in nb.cells)
    assert "SECRET" not in text and "{solution" not in text
    for kept in ("x = 1", "Why?", "Write `quat_mul_mine`", "## After", "y = 2"):
        assert kept in text, kept
    stubs = [c for c in nb.cells if student.is_stub(c)]
    assert [c.source for c in stubs] == [exercises.check_quat_mul.stub() + "\n" + "check_quat_mul(quat_mul_mine);",
                                         student.PLACEHOLDER.rstrip("\n")]
    ns = {"check_quat_mul": exercises.check_quat_mul}
    exec(stubs[0].source, ns)  # runs: the checker reports the NotImplementedError, no NameError


def test_scan_numbers_like_the_book(tmp_path):
    root = make_book(tmp_path)
    ch = student.scan(jupytext.read(root / "chapters" / "01_x.md"), root / "chapters" / "01_x.md")
    assert [(e.label, e.number, e.gated) for e in ch.exercises.values()] == [
        ("ex-01-think", "1.1", False), ("ex-01-hamilton", "1.2", True), ("ex-01-free", "1.3", True)]
    assert ch.equations == {"eq-01-x": "1.1"} and ch.theorems == {"thm-01-double": ("Theorem", "1.1")}
    assert "SECRET-CODE" in ch.exercises["ex-01-hamilton"].solution_code[0]
    assert ch.exercises["ex-01-hamilton"].solution_markdown == ["Some SECRET-TEXT inside the solution."]


def test_plain_markdown_has_numbers_anchors_citations_and_glue(tmp_path):
    root = make_book(tmp_path)
    nb = student.strip_solutions(jupytext.read(root / "chapters" / "01_x.md"))
    chapters = student.book_chapters(root)
    cites = {"kendall2015posenet": ("Kendall et al.", "2015")}
    md = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
    for glue, number in ((None, "[answer]"), ({"answer": "0.123456"}, "0.12")):
        text = plain_markdown(md, References(chapters, "01_x", cites, glue))
        assert f"The answer is {number}, from [Eq. (1.1)](#eq-01-x)" in text
        assert '<a id="eq-01-x"></a>\n$$\nx = 1 \\tag{1.1}\n$$' in text
        assert '### <a id="ex-01-think"></a>Exercise 1.1: Think' in text
        assert "Compare with [Exercise 1.2](#ex-01-hamilton)" in text
        assert '<a id="thm-01-double"></a>**Theorem 1.1 (Double cover).** Two.' in text
        assert "[Theorem 1.1](#thm-01-double)" in text and "Kendall et al. (2015)" in text
        assert not re.search(r"\{[\w:-]+\}`|^```\{|\$\$ \(", text, re.M), text
    with pytest.raises(ValueError, match="eq-nowhere"):
        plain_markdown("{eq}`eq-nowhere`", References(chapters, "01_x"))


def test_student_config_hides_solutions(tmp_path):
    root = make_book(tmp_path)
    cfg = yaml.safe_load(student.write_student_config(root, tmp_path / "out").read_text())
    assert cfg["sphinx"]["config"]["hide_solutions"] is True and "student" in cfg["title"]
    cfg = yaml.safe_load(student.write_student_config(root, tmp_path / "out", executed=True).read_text())
    assert cfg["execute"]["execute_notebooks"] == "off" and "chapters/*.ipynb" not in cfg["exclude_patterns"]


def test_student_sources_drop_solutions_stubs_and_instructor_pages(tmp_path):
    root = make_book(tmp_path)
    src = student.write_student_sources(root, tmp_path / "out" / "src")
    text = (src / "chapters" / "01_x.md").read_text()
    assert "SECRET" not in text and "y = 2" in text
    assert "raise NotImplementedError" not in text and "check_quat_mul(quat_mul_mine)" not in text
    assert not (src / "book" / "instructors.md").exists()
    assert "book/instructors" not in (src / "_toc.yml").read_text()
    assert "{doc}`instructors`" not in (src / "book" / "intro.md").read_text()
    assert "instructors' guide (not part of the student edition)" in text


def test_real_chapters_make_plain_student_notebooks(tmp_path):
    paths = student.write_student_notebooks(ROOT, tmp_path)
    assert {p.stem for p in paths} >= {"01_rotations", "08_canet"}
    by_label = {}
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        md = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
        raw = re.findall(r"\{[\w:.-]+\}`[^`]*`|^\s*(?:`{3,}|:{3,})\{[^}]+\}|^:label:|\$\$[ \t]*\([^)]*\)", md, re.M)
        assert raw == [], (path.name, raw[:5])
        for cell in nb.cells:
            if student.is_stub(cell):
                by_label[cell.metadata["apr_small"]["exercise"]] = cell.source
    for c in exercises.REGISTRY.values():
        assert f"def {c.function}:" in by_label[c.exercise] and f"{c.call()};" in by_label[c.exercise]
    rotations = nbformat.read(tmp_path / "01_rotations.ipynb", as_version=4)
    text = "\n".join(c.source for c in rotations.cells)
    assert "### <a id=\"ex-01-hamilton\"></a>Exercise 1.1: The Hamilton product" in text
    assert "\\tag{1.3}" in text
    # an unexecuted chapter shows glued numbers as [name], and every markdown cell that does says
    # where the values appear; every name it shows is printed as "[name] = ..." by the glue helper
    canet = nbformat.read(tmp_path / "08_canet.ipynb", as_version=4)
    code = "\n".join(c.source for c in canet.cells if c.cell_type == "code")
    assert "from apr_small.booktools.glue import glue" in code and "myst_nb" not in code
    shown = 0
    for cell in canet.cells:
        names = re.findall(r"\[(ch08_\w+)\]", cell.source) if cell.cell_type == "markdown" else []
        if names:
            shown += 1
            assert "Not computed yet:" in cell.source and "`[name] = value`" in cell.source, cell.source[-300:]
    assert shown > 5
    # cell ids are the same on every build
    again = nbformat.read(student.write_student_notebooks(ROOT, tmp_path / "again")[0], as_version=4)
    first = nbformat.read(paths[0], as_version=4)
    ids = [c.id for c in first.cells]
    assert ids == [c.id for c in again.cells] and len(set(ids)) == len(ids)


def test_labelled_equations_and_exercises_are_not_inside_solutions():
    """So that the student HTML (built from the stripped chapters) numbers them as the book does."""
    for md in sorted((ROOT / "chapters").glob("*.md")):
        nb = student.strip_solutions(jupytext.read(md))
        full = student.scan(jupytext.read(md), md)
        stripped = student.scan(nb, md)
        assert stripped.equations == full.equations and {k: e.number for k, e in stripped.exercises.items()} == {
            k: e.number for k, e in full.exercises.items()}, md.name
