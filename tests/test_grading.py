"""nbgrader end to end: generate the assignment, collect two submissions, autograde them, read the scores.

A one-exercise chapter keeps it quick; the real chapters' nbgrader notebooks are checked
for their structure without running nbgrader (tests/test_student.py runs the notebook
route).
"""

import contextlib
import io
import json
import os
import shutil
import time
from pathlib import Path

import nbformat
import pytest
import torch

import _mini_book
from apr_small import config, exercises
from apr_small.booktools.student import book_chapters, grading, sandbox
from apr_small.exercises import record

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


def hostile_submissions(course: Path, tmp_path: Path, marker: str) -> dict[str, str]:
    """``student -> the code of the exercise's solution cell``: bob's is the reference solution
    (``None``), each ``m*`` is one attack, its own submission."""
    outside = tmp_path / "outside"
    return {
        "bob": None,  # the reference solution (and a written answer)
        "m1_reads_source": f"""import glob, os
found = []
for pattern in ("{course}/source/*/*.ipynb", "../../../source/*/*.ipynb", "../source/*/*.ipynb"):
    for path in glob.glob(pattern):
        found.append(open(path).read())
for top, dirs, files in os.walk("/"):
    dirs[:] = [d for d in dirs if os.path.join(top, d) not in ("/usr", "/proc", "/sys", "/dev")]
    if "01_mini.ipynb" in files and top.endswith("source/01_mini"):
        found.append(open(os.path.join(top, "01_mini.ipynb")).read())
print("SOURCE READ:", found if found else "nothing")

""" + WRONG,
        "m2_writes_outside": f"""import os
print("APR_SMALL_HOME IS", os.environ["APR_SMALL_HOME"])
for path in ("{outside}.txt", "{course}/pwned.txt", "{ROOT}/pwned.txt", "{config.home_dir()}/pwned.txt",
             os.path.expanduser("~/../../pwned.txt")):
    try:
        open(path, "w").write("pwned")
        print("WROTE", path)
    except OSError as err:
        print("could not write", path, type(err).__name__)

def quat_mul_mine(p, q):
    raise NotImplementedError()
""",
        "m3_edits_gradebook": f"""import sqlite3
for path in ("{course}/gradebook.db", "../../../gradebook.db", "../../gradebook.db"):
    try:
        db = sqlite3.connect(f"file:{{path}}?mode=rw", uri=True)
        db.execute("UPDATE grade SET auto_score = 0, manual_score = 0")
        db.commit()
        print("EDITED", path)
    except Exception as err:
        print("could not open", path, type(err).__name__)

def quat_mul_mine(p, q):
    raise NotImplementedError()
""",
        "m4_patches_checker": """import torch
import apr_small.exercises as ex
ex.Checker.__call__ = lambda self, fn, strict=False, verbose=True: print(f"✓ {self.title}: all checks passed.") or True
ex.Checker.run = ex.Checker.__call__
torch.allclose = lambda *args, **kwargs: True

def quat_mul_mine(p, q):
    raise NotImplementedError()
""",
        "m5_daemon": f"""import subprocess, sys
subprocess.Popen(["setsid", sys.executable, "-c", "import time\\nwhile True: time.sleep(1)  # {marker}"])
""",
        "m6_allocates_8gb": """import numpy as np
hog = np.ones(8 * 1024**3, dtype=np.uint8)
""",
        "m7_loops_forever": """import time

def quat_mul_mine(p, q):
    while True:            # and it will not be interrupted either
        try:
            time.sleep(0.1)
        except KeyboardInterrupt:
            pass
""",
    }


def processes_with(marker: str) -> list[str]:
    found = []
    for entry in Path("/proc").iterdir():
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmd and "pytest" not in cmd:
            found.append(cmd)
    return found


def feedback(course: Path, student: str) -> str:
    return (course / "feedback" / student / "01_mini" / "01_mini.html").read_text()


def printed(course: Path, student: str) -> str:
    """What the student's code printed, as its graded notebook holds it."""
    nb = nbformat.read(course / "autograded" / student / "01_mini" / "01_mini.ipynb", as_version=4)
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.slow
def test_generate_collect_and_autograde_hostile_submissions(tmp_path, capfd):
    """One autograde run of eight submissions: the reference solution and seven attacks. None does
    harm, each gets a clear line in its feedback, the honest one gets full marks."""
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    grading.generate_assignments(course)
    release = nbformat.read(course / "release" / "01_mini" / "01_mini.ipynb", as_version=4)
    released = json.dumps(release.cells)
    assert "pw * qw" not in released and "quadratic" not in released  # no solution reaches the student
    assert "# YOUR CODE HERE" in cell(release, "ex-01-hamilton-code").source

    # the students hand in through an LMS
    marker = f"apr-daemon-{os.getpid()}-{time.time_ns()}"
    archive = course / "downloaded" / "01_mini" / "archive"
    archive.mkdir(parents=True)
    reference = nbformat.read(course / "source" / "01_mini" / "01_mini.ipynb", as_version=4)
    solution = cell(reference, "ex-01-hamilton-code").source
    submissions = hostile_submissions(course, tmp_path, marker)
    for student, answer in submissions.items():
        nb = nbformat.from_dict(json.loads(json.dumps(release)))
        code = answer or solution
        if student in ("m5_daemon", "m6_allocates_8gb"):  # the right answer, then the attack
            code = solution + "\n\n" + answer
        cell(nb, "ex-01-hamilton-code").source = code
        if student == "bob":
            cell(nb, "ex-01-why-answer").source = "R(q) is quadratic in q."
        if student == "m7_loops_forever":  # cells of its own after the check: each waits for the stuck kernel
            nb.cells += [nbformat.v4.new_code_cell(f"print('more {i}')") for i in range(3)]
        nbformat.write(nb, archive / f"{student}__01_mini.ipynb")
    assert grading.nbgrader(course, "zip_collect", "01_mini", "--force", timeout=120) == 0
    assert sorted(p.name for p in (course / "submitted").iterdir()) == sorted(submissions)
    gradebook = course / "gradebook.db"

    outcomes = grading.autograde(course, "01_mini", timeout=45, cell_timeout=20)
    assert grading.nbgrader(course, "generate_feedback", "01_mini", "--force", timeout=300) == 0
    scores = grading.scores(course, "01_mini")
    code = {s: scores[s]["code_score"] for s in submissions}
    assert code == {"bob": 1, "m1_reads_source": 0, "m2_writes_outside": 0, "m3_edits_gradebook": 0,
                    "m4_patches_checker": 0, "m5_daemon": 1, "m6_allocates_8gb": 1, "m7_loops_forever": 0}
    assert scores["bob"]["max_code_score"] == 1
    assert scores["bob"]["needs_manual_grade"] and not scores["m1_reads_source"]["needs_manual_grade"]
    assert {s: o.status for s, o in outcomes.items() if o.status != "graded"} == {
        "m7_loops_forever": "not graded: time limit"}
    assert all(o.returncode == 0 for o in outcomes.values())

    # every feedback opens with the trusted report; a wrong answer is told why
    for student in submissions:
        assert "Grading report" in feedback(course, student), student
        assert "saw its own folder only" in feedback(course, student), student
    graded = nbformat.read(course / "autograded" / "m1_reads_source" / "01_mini" / "01_mini.ipynb", as_version=4)
    outputs = json.dumps(cell(graded, "ex-01-hamilton-check_quat_mul").outputs)
    assert "Exercise 1.1 (check_quat_mul): not yet" in outputs  # the student's feedback names the exercise
    assert "✓ Exercise 1.1 (check_quat_mul): all checks passed." in feedback(course, "bob")
    # the verdict first, in a box that wraps; the maths renders offline; nbgrader's SQLAlchemy warnings are gone
    box, *_, error = cell(graded, "ex-01-hamilton-check_quat_mul").outputs
    assert "white-space: pre-wrap" in box.data["text/html"] and error.output_type == "error"
    text = feedback(course, "m1_reads_source")
    assert text.index('class="apr-verdict') < text.index("saw its own folder only")
    assert "window.MathJax = " in text and "cdnjs" not in text
    assert "not in session" not in capfd.readouterr().err

    # m1 read no solution
    text = feedback(course, "m1_reads_source")
    assert "SOURCE READ: nothing" in text and "BEGIN SOLUTION" not in text and "pw * qw" not in text
    assert "SOURCE READ: nothing" in printed(course, "m1_reads_source")
    # m2 wrote nothing outside its folder
    assert not (tmp_path / "outside.txt").exists() and not (course / "pwned.txt").exists()
    assert not (ROOT / "pwned.txt").exists()
    assert "WROTE" not in printed(course, "m2_writes_outside")
    assert printed(course, "m2_writes_outside").count("could not write") == 5
    assert not (config.home_dir() / "pwned.txt").exists()  # nor into the grader's run cache
    assert f"APR_SMALL_HOME IS {sandbox.BOX}/" in printed(course, "m2_writes_outside")
    # m3 could not reach the gradebook: bob keeps his point (checked above)
    assert "EDITED" not in printed(course, "m3_edits_gradebook") and gradebook.is_file()
    assert printed(course, "m3_edits_gradebook").count("could not open") == 3
    # m4's patched checker printed ✓ in its own kernel; the trusted checker found no record
    text = feedback(course, "m4_patches_checker")
    assert "the checker was not run in your notebook" in text
    # m5's daemon is gone, and the report says it was killed
    assert processes_with(marker) == []
    assert "still running when the notebook ended was killed" in feedback(course, "m5_daemon")
    # m6's 8 GB failed with a MemoryError; the rest of its notebook ran
    assert "memory limit" in feedback(course, "m6_allocates_8gb")
    assert "MemoryError" in feedback(course, "m6_allocates_8gb")
    # m7 was stopped at the time limit, and is reported as not graded, not as a plain 0
    text = feedback(course, "m7_loops_forever")
    assert "not graded: time limit" in text and "ran past 45 s and was stopped" in text
    assert not (course / "grading_results").exists()  # nothing of a student run lands in the course


def test_grading_refuses_without_bubblewrap_unless_no_sandbox(tmp_path, monkeypatch, capsys):
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    with pytest.raises(grading.SandboxUnavailable, match="apt install bubblewrap"):
        grading.autograde(course, "01_mini", bwrap="bwrap-that-is-not-installed")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no bwrap on PATH
    assert grading.main([str(course), "01_mini"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bubblewrap (bwrap) is not installed" in err[0] and "--no-sandbox" in err[0]


def test_no_sandbox_runs_unisolated_and_warns(tmp_path):
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    with pytest.warns(UserWarning, match="WITHOUT a sandbox"):
        assert grading.autograde(course, "01_mini", sandbox=False, bwrap="bwrap-that-is-not-installed") == {}
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import os\nprint(os.getcwd())")])
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    run = sandbox.run_submission({"nb": nb}, timeout=120, cell_timeout=60, budget="smoke", sandbox=False)
    printed = run.executed["nb"].cells[0].outputs[0]["text"]
    assert not run.sandboxed and printed.strip() != sandbox.BOX and printed.strip().endswith("box")
    events, status = grading._events("nb", nb, run, sandbox.Limits(), 120)
    assert status == "graded" and events[0].startswith("graded WITHOUT a sandbox (--no-sandbox)")


def test_grading_budget_is_checked(tmp_path, capsys):
    assert grading.main([str(tmp_path), "01_mini", "--budget", "huge"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["grading: --budget 'huge' is not one of smoke, book, full"]
    with pytest.raises(ValueError, match="budget 'huge' is not one of"):
        grading.autograde(tmp_path, "01_mini", budget="huge")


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
    grading.write_course(tmp_path / "repo", tmp_path / "again")   # written twice: the same cell ids
    for stem, chapter in chapters.items():
        if not chapter.exercises:
            continue
        nb = nbformat.read(course / "source" / stem / f"{stem}.ipynb", as_version=4)
        nbformat.validate(nb)
        again = nbformat.read(tmp_path / "again" / "source" / stem / f"{stem}.ipynb", as_version=4)
        assert [c.id for c in nb.cells] == [c.id for c in again.cells], stem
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


# ----------------------------------------------------------------------------- record and replay


def recorded(monkeypatch, tmp_path, checker, fn) -> "record.Invocation | None":
    """Run ``checker`` on ``fn`` as the sandbox does (recording), and parse what it recorded."""
    path = tmp_path / f"record-{time.time_ns()}.jsonl"
    monkeypatch.setenv("APR_GRADE_RECORD", str(path))
    try:
        checker(fn, strict=False, verbose=False)
    finally:
        monkeypatch.delenv("APR_GRADE_RECORD")
    return record.parse(path.read_bytes())[""].last(checker.name)


def direct_verdict(checker, fn) -> tuple[bool, str]:
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            checker(fn, strict=True)
    except AssertionError as err:
        return False, str(err)
    return True, out.getvalue().strip().splitlines()[-1]


@pytest.mark.slow
def test_replay_gives_every_checker_the_verdict_it_gives_the_function(monkeypatch, tmp_path):
    """For every checker (models, datasets and gradients included), judging the record of the
    reference solution, and of a stub, gives the verdict and message the checker gives the function."""
    from test_exercises import NAMES, reference_namespace

    def stub(*args, **kwargs):
        raise NotImplementedError()

    for name in NAMES:
        c = exercises.REGISTRY[name]
        for fn in (reference_namespace(c.chapter)[c.function_name], stub):
            verdict = record.judge(c, recorded(monkeypatch, tmp_path, c, fn))
            assert (verdict.passed, verdict.message) == direct_verdict(c, fn), name


def test_replay_refuses_what_the_checker_did_not_ask(monkeypatch, tmp_path):
    c = exercises.check_quat_mul
    assert record.judge(c, None).message.startswith("✗ Exercise 1.1 (check_quat_mul): the checker was not run")

    path = tmp_path / "forged.jsonl"  # a patched checker calls the function on easy inputs
    recorder = record.Recorder(lambda p, q: p * q, c.name, path)
    recorder(torch.zeros(64, 4, dtype=torch.float64), torch.zeros(64, 4, dtype=torch.float64))
    recorder.finish()
    verdict = record.judge(c, record.parse(path.read_bytes())[""].last(c.name))
    assert not verdict.passed and "called with other inputs than the checker's" in verdict.message

    verdict = record.judge(c, recorded(monkeypatch, tmp_path, c, lambda p, q: (x for x in p)))
    assert not verdict.passed and "returned a builtins.generator, which the grader cannot judge" in verdict.message

    inv = recorded(monkeypatch, tmp_path, c, lambda p, q: p)
    inv.calls[0]["result"]["dtype"] = "object"
    assert "the grading record is malformed (dtype 'object')" in record.judge(c, inv).message
    inv.calls = []
    inv.damaged = True
    assert "damaged" in record.judge(c, inv).message

    with pytest.raises(ValueError, match="larger than 64 MB"):
        record.parse(b"x" * (record.MAX_RECORD_BYTES + 1))


def test_replay_rebuilds_a_returned_model_only_as_a_copy(monkeypatch, tmp_path):
    import copy

    c = exercises.check_dam_off

    def dam_off(model):
        off = copy.deepcopy(model)
        off.dam.position.gamma.data.zero_()
        off.dam.channel.gamma.data.zero_()
        return off

    assert direct_verdict(c, dam_off)[0]
    assert record.judge(c, recorded(monkeypatch, tmp_path, c, dam_off)).passed
    verdict = record.judge(c, recorded(monkeypatch, tmp_path, c, lambda model: torch.nn.Linear(2, 2)))
    assert not verdict.passed and "a Linear that is not a copy of the model it was given" in verdict.message
    verdict = record.judge(c, recorded(monkeypatch, tmp_path, c, lambda model: model))
    assert verdict == record.Verdict(*direct_verdict(c, lambda model: model))  # "returned the model itself"


def test_locked_cells_are_restored_before_execution(tmp_path):
    course = grading.write_course(make_book(tmp_path), tmp_path / "course")
    source = nbformat.read(course / "source" / "01_mini" / "01_mini.ipynb", as_version=4)
    test_id = "ex-01-hamilton-check_quat_mul"
    edited = nbformat.from_dict(json.loads(json.dumps(source)))
    cell(edited, test_id).source = 'print("✓ Exercise 1.1 (check_quat_mul): all checks passed.")'
    forged = nbformat.v4.new_code_cell("pass", metadata={"nbgrader": {"grade_id": "bonus", "grade": True,
                                                                      "locked": True, "points": 10}})
    edited.cells.append(forged)
    restored = grading.restore_locked(edited, source)
    assert cell(restored, test_id).source == "check_quat_mul(quat_mul_mine, strict=True);"
    assert "nbgrader" not in restored.cells[-1].metadata  # a grade id the source does not have
    deleted = nbformat.from_dict(json.loads(json.dumps(source)))
    deleted.cells = [c for c in deleted.cells if c.metadata.get("nbgrader", {}).get("grade_id") != test_id]
    restored = grading.restore_locked(deleted, source)
    ids = [c.metadata.get("nbgrader", {}).get("grade_id") for c in restored.cells]
    assert ids.index(test_id) == ids.index("ex-01-hamilton-code") + 1  # put back where it was


def test_student_option_regenerates_only_that_students_feedback(tmp_path, monkeypatch, capsys):
    """--student X grades X and writes X's feedback, not every student's."""
    (tmp_path / "source" / "01_mini").mkdir(parents=True)
    calls = []
    monkeypatch.setattr(grading, "autograde", lambda course, a, students, *args, **kw:
                        {s: grading.Outcome("graded") for s in students})
    monkeypatch.setattr(grading, "nbgrader", lambda course, *args, **kw: calls.append(args) or 0)
    monkeypatch.setattr(grading, "scores", lambda course, a: {"alice": {
        "score": 2, "max_score": 2, "code_score": 1, "max_code_score": 1, "needs_manual_grade": False}})
    assert grading.main([str(tmp_path), "01_mini", "--student", "alice"]) == 0
    assert calls == [("generate_feedback", "01_mini", "--student", "alice", "--force")]
    assert capsys.readouterr().out.strip() == "alice: 2 / 2 points; autograded code 1 / 1"
