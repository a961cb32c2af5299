"""nbgrader end to end: generate the assignment, collect two submissions, autograde them, read the scores.

A one-exercise chapter keeps it quick; the real chapters' nbgrader notebooks are checked
for their structure without running nbgrader (tests/test_student.py runs the notebook
route).
"""

import json
import shutil
import time
from pathlib import Path

import nbformat
import pytest

import _mini_book
from apr_small import exercises
from apr_small.booktools.student import book_chapters, grading

ROOT = Path(__file__).resolve().parents[1]

CHAPTER = '''# Quaternions, briefly

```{code-cell} ipython3
import torch
from apr_small.exercises import check_quat_mul
```

```{exercise-start} The Hamilton product
:label: ex-01-hamilton
```
Write `quat_mul_mine(p, q)`. Check it with `check_quat_mul(quat_mul_mine)`.
```{exercise-end}
```

```{solution-start} ex-01-hamilton
:class: dropdown
```

```{code-cell} ipython3
def quat_mul_mine(p, q):
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw * qw - px * qx - py * qy - pz * qz,
                        pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx,
                        pw * qz + px * qy - py * qx + pz * qw], dim=-1)

check_quat_mul(quat_mul_mine, strict=True);
```

```{solution-end}
```

```{exercise} Why two?
:label: ex-01-why
Why do q and -q give the same rotation?
```

```{solution} ex-01-why
:class: dropdown
Every entry of R(q) is quadratic in q.
```
'''

WRONG = '''def quat_mul_mine(p, q):
    return p * q   # componentwise: not the Hamilton product
'''


def make_book(tmp_path: Path) -> Path:
    return _mini_book.make_book(tmp_path, CHAPTER, stem="01_mini")


def cell(nb, grade_id):
    return next(c for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id)


def test_source_notebook_has_solution_regions_tests_and_answers(tmp_path):
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    nb = nbformat.read(course / "source" / "01_mini" / "01_mini.ipynb", as_version=4)
    solution = cell(nb, "ex-01-hamilton-code")
    assert solution.metadata.nbgrader["solution"] and not solution.metadata.nbgrader["grade"]
    assert solution.source.startswith("def quat_mul_mine(p, q):\n    ### BEGIN SOLUTION\n")
    assert "check_quat_mul" not in solution.source  # the check is its own, locked cell
    test = cell(nb, "ex-01-hamilton-check_quat_mul")
    assert test.source == "check_quat_mul(quat_mul_mine, strict=True);"
    assert test.metadata.nbgrader["locked"] and test.metadata.nbgrader["points"] == 1
    answer = cell(nb, "ex-01-why-answer")
    assert answer.cell_type == "markdown" and "quadratic" in answer.source
    assert answer.metadata.nbgrader["grade"] and answer.metadata.nbgrader["solution"]
    text = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
    assert "### <a id=\"ex-01-hamilton\"></a>Exercise 1.1: The Hamilton product" in text
    assert "{exercise" not in text and "{solution" not in text


@pytest.mark.slow
def test_generate_collect_autograde_scores(tmp_path):
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    grading.generate_assignments(course)
    release = nbformat.read(course / "release" / "01_mini" / "01_mini.ipynb", as_version=4)
    released = json.dumps(release.cells)
    assert "pw * qw" not in released and "quadratic" not in released  # no solution reaches the student
    assert "# YOUR CODE HERE" in cell(release, "ex-01-hamilton-code").source

    # two students hand in through an LMS: alice gets it wrong, bob copies the reference
    archive = course / "downloaded" / "01_mini" / "archive"
    archive.mkdir(parents=True)
    reference = nbformat.read(course / "source" / "01_mini" / "01_mini.ipynb", as_version=4)
    for student, answer in (("alice", WRONG), ("bob", cell(reference, "ex-01-hamilton-code").source)):
        nb = nbformat.from_dict(json.loads(json.dumps(release)))
        cell(nb, "ex-01-hamilton-code").source = answer
        if student == "bob":
            cell(nb, "ex-01-why-answer").source = "R(q) is quadratic in q."
        nbformat.write(nb, archive / f"{student}__01_mini.ipynb")
    assert grading.nbgrader(course, "zip_collect", "01_mini", "--force", timeout=120) == 0
    assert sorted(p.name for p in (course / "submitted").iterdir()) == ["alice", "bob"]

    status = grading.autograde(course, "01_mini", timeout=120)
    assert status == {"alice": 0, "bob": 0}
    scores = grading.scores(course, "01_mini")
    assert scores["alice"]["code_score"] == 0 and scores["bob"]["code_score"] == 1
    assert scores["bob"]["max_code_score"] == 1
    assert scores["bob"]["needs_manual_grade"] and not scores["alice"]["needs_manual_grade"]  # bob wrote an answer
    graded = nbformat.read(course / "autograded" / "alice" / "01_mini" / "01_mini.ipynb", as_version=4)
    outputs = json.dumps(cell(graded, "ex-01-hamilton-check_quat_mul").outputs)
    assert "Exercise 1.1 (check_quat_mul): not yet" in outputs  # the student's feedback names the exercise


def test_a_submission_that_hangs_is_stopped(tmp_path):
    course = tmp_path / "course"
    course.mkdir()
    (course / "nbgrader_config.py").write_text("c = get_config()\n")
    begin = time.perf_counter()
    assert grading.nbgrader(course, "--help-all", timeout=0.05) == -9
    assert time.perf_counter() - begin < 30


def test_real_chapters_make_valid_nbgrader_sources(tmp_path):
    chapters = book_chapters(ROOT)
    course = tmp_path / "course"
    (tmp_path / "repo").mkdir()
    for name in ("_config.yml", "_toc.yml"):
        shutil.copy(ROOT / name, tmp_path / "repo" / name)
    shutil.copytree(ROOT / "book", tmp_path / "repo" / "book")
    shutil.copytree(ROOT / "chapters", tmp_path / "repo" / "chapters")
    grading.write_course(tmp_path / "repo", course)
    for stem, chapter in chapters.items():
        if not chapter.exercises:
            continue
        nb = nbformat.read(course / "source" / stem / f"{stem}.ipynb", as_version=4)
        nbformat.validate(nb)
        ids = [c.metadata["nbgrader"]["grade_id"] for c in nb.cells if "nbgrader" in c.metadata]
        assert len(ids) == len(set(ids)), stem
        tests = [c for c in nb.cells if c.metadata.get("nbgrader", {}).get("locked")]
        expected = [c.name for c in exercises.REGISTRY.values() if c.chapter == stem]
        assert sorted(t.source.split("(")[0] for t in tests) == sorted(expected), stem
        answers = {c.metadata["nbgrader"]["grade_id"] for c in nb.cells
                   if c.cell_type == "markdown" and "nbgrader" in c.metadata}
        assert answers == {f"{label}-answer" for label, e in chapter.exercises.items() if e.solution_markdown}
        text = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
        assert "{glue" not in text and "{eq}" not in text and "{exercise" not in text, stem
