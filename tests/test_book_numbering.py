"""The book numbers exercises, equations and theorems per chapter: Exercise 2.1, Eq. (2.1), Theorem 2.1."""

import subprocess
import sys

import pytest

from apr_small.booktools.numbering import chapter_number, renumber

CONF = '''
extensions = ["myst_parser", "sphinx_exercise", "sphinx_proof", "apr_small.booktools.numbering"]
myst_enable_extensions = ["dollarmath", "amsmath"]
numfig = True
math_numfig = True
math_eqref_format = "Eq. ({number})"
'''

CHAPTER = '''# Chapter {n}

$$
x = {n}
$$ (eq-{n}-a)

```{{prf:theorem}} A theorem
:label: thm-{n}
It holds, by {{eq}}`eq-{n}-a`.
```

```{{exercise}} First
:label: ex-{n}-a
Use {{eq}}`eq-{n}-a`.
```

```{{exercise}} Second
:label: ex-{n}-b
See {{ref}}`ex-{n}-a` and {{prf:ref}}`thm-{n}`.
```
'''


def test_chapter_number_comes_from_the_file_name():
    assert chapter_number("chapters/08_canet") == 8
    assert chapter_number("chapters/50_benchmarks.md") == 50
    assert chapter_number("book/notation") is None
    assert chapter_number("08_canet") is None


def test_renumber_keeps_the_order_within_a_page():
    sphinx_numbers = {"chapters/02_b": {"exercise": {"x": (7,), "y": (6,)}}, "book/intro": {"exercise": {"z": (1,)}}}
    assert renumber(sphinx_numbers) == {"chapters/02_b": {"exercise": {"y": (2, 1), "x": (2, 2)}},
                                        "book/intro": {"exercise": {"z": (1,)}}}


@pytest.mark.slow
def test_a_built_book_numbers_per_chapter(tmp_path):
    src = tmp_path / "src"
    (src / "chapters").mkdir(parents=True)
    (src / "conf.py").write_text(CONF)
    (src / "index.md").write_text("# Book\n\n```{toctree}\nchapters/01_a\nchapters/02_b\n```\n")
    for n, name in ((1, "01_a"), (2, "02_b")):
        (src / "chapters" / f"{name}.md").write_text(CHAPTER.format(n=n))
    out = tmp_path / "html"
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-b", "html", "-W", "-q", str(src), str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    html = (out / "chapters" / "02_b.html").read_text()
    for expected in ("Exercise 2.1", "Exercise 2.2", "Eq. (2.1)", "(2.1)", "Theorem 2.1"):
        assert expected in html, expected
    assert "Exercise 3" not in html and "Exercise 4" not in html  # not counted across the book
    assert "Exercise 1.2" in (out / "chapters" / "01_a.html").read_text()
