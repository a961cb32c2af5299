"""What a student reads of a check: the verdict first, in a box, their own frames only, maths as plain
text; the graded copy and the feedback pages the same way; and the grading run without its noise."""

import inspect
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from apr_small import exercises
from apr_small.booktools.student import edition, grading
from apr_small.booktools.student.sandbox import Limits, SandboxRun
from apr_small.exercises import CheckFailed, WHERE_IT_RAISED, check_quat_mul, plain_maths, verdict_box
from apr_small.exercises import record
from apr_small.exercises.record import Verdict

ROOT = Path(__file__).resolve().parents[1]
ANSI = re.compile(r"\x1b\[[0-9;]*m")
CHECKERS = str(Path(exercises.__file__).parent)


def helper(p):
    return p.nonexistent          # the student's bug, two frames down


def crashes(p, q):
    return helper(p) * q


def wrong(p, q):
    return p * q                  # componentwise: not the Hamilton product


def names(tb) -> list[str]:
    out = []
    while tb is not None:
        out.append(tb.tb_frame.f_code.co_name)
        tb = tb.tb_next
    return out


# ----------------------------------------------------------------------------- in a notebook


def test_ipython_shows_the_verdict_first_in_a_box_and_only_the_students_frames():
    """IPython (as Jupyter's kernel runs it) renders a failed strict check: the box, then the
    student's frames (both of them), and nothing of the checker or of chained exceptions."""
    script = "\n".join([
        "from IPython.core.interactiveshell import InteractiveShell",
        "shell = InteractiveShell.instance()",
        "shell.run_cell('from apr_small.exercises import check_quat_mul')",
        "shell.run_cell('def helper(p):\\n    return p.nonexistent\\n\\n'",
        "               'def mine(p, q):\\n    return helper(p) * q\\n')",
        "print('=== crash')",
        "shell.run_cell('check_quat_mul(mine, strict=True);')",
        "print('=== wrong')",
        "shell.run_cell('check_quat_mul(lambda p, q: p * q, strict=True);')",
    ])
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    crash, wrong_answer = ANSI.sub("", proc.stdout).split("=== crash\n")[1].split("=== wrong\n")
    lines = crash.strip("\n").split("\n")
    assert lines[0].startswith("┏━━") and lines[2].startswith("┗━━"), crash
    assert lines[1] == ("┃ ✗ Exercise 1.1 (check_quat_mul): your function raised AttributeError: 'Tensor' object "
                        "has no attribute 'nonexistent'")
    assert WHERE_IT_RAISED in crash
    assert "in mine" in crash and "in helper" in crash and "return p.nonexistent" in crash
    for checkers_own in (CHECKERS, "record.py", "Checker", "def run", "fail(", "During handling",
                         "direct cause"):
        assert checkers_own not in crash, checkers_own
    lines = wrong_answer.strip("\n").split("\n")
    assert len(lines) == 3 and lines[1].startswith("┃ ✗ Exercise 1.1 (check_quat_mul): not yet."), wrong_answer
    assert "Traceback" not in wrong_answer


def test_strict_failure_keeps_only_the_students_frames_as_its_cause():
    with pytest.raises(CheckFailed) as info:
        check_quat_mul(crashes, strict=True)
    err = info.value
    assert isinstance(err, AssertionError) and str(err).startswith("✗ Exercise 1.1 (check_quat_mul): your function "
                                                                   "raised AttributeError")
    assert isinstance(err.__cause__, AttributeError)
    assert names(err.__cause__.__traceback__) == ["crashes", "helper"]   # no checker frame above them
    rendered = "\n".join(err._render_traceback_())
    assert rendered.index("✗ Exercise 1.1") < rendered.index(WHERE_IT_RAISED) < rendered.index("in helper")
    assert CHECKERS not in rendered

    with pytest.raises(CheckFailed) as info:  # a wrong answer: the verdict alone, no chain into the checker
        check_quat_mul(wrong, strict=True)
    assert info.value.__cause__ is None and info.value.__suppress_context__
    assert info.value._render_traceback_()[1].startswith("\x1b[1;31m┃\x1b[0m \x1b[1m✗ Exercise 1.1")


def test_printed_verdict_comes_first_then_the_students_frames(capsys):
    assert check_quat_mul(crashes) is False
    out = capsys.readouterr()
    lines = out.out.split("\n")
    assert lines[0].startswith("┏") and lines[1].startswith("┃ ✗ Exercise 1.1 (check_quat_mul): your function raised")
    assert WHERE_IT_RAISED in out.out and "in helper" in out.out and "return p.nonexistent" in out.out
    assert CHECKERS not in out.out + out.err and "Traceback" not in out.err


def test_the_grader_replaying_a_crash_shows_no_frame_of_its_own(monkeypatch, tmp_path):
    """Judged from the record, the student's exception is rebuilt inside the checker's code: there is
    no frame of the student's to show, and none of the checker's is shown instead."""
    path = tmp_path / "record.jsonl"
    monkeypatch.setenv("APR_GRADE_RECORD", str(path))
    assert check_quat_mul(crashes, verbose=False) is False
    monkeypatch.delenv("APR_GRADE_RECORD")
    invocation = record.parse(path.read_bytes())[""].last("check_quat_mul")
    with pytest.raises(CheckFailed) as info:
        check_quat_mul.run(record.Replay(invocation), strict=True)
    assert str(info.value).endswith("your function raised AttributeError: 'Tensor' object has no attribute "
                                    "'nonexistent'")
    assert info.value.__cause__ is None and exercises.student_traceback(info.value.student_error) is None
    assert info.value._render_traceback_() == verdict_box(str(info.value), colour=True).split("\n")


# ----------------------------------------------------------------------------- plain maths


@pytest.mark.parametrize("tex, plain", [
    (r"$q \otimes p$", "q ⊗ p"), (r"$\|t\|$", "‖t‖"), (r"$\theta$", "θ"), (r"$R^T t$", "Rᵀ t"),
    (r"$R^\top$", "Rᵀ"), (r"$q^{-1}$", "q⁻¹"), (r"$\hat{t}$", "t̂"), (r"$\frac{a}{b}$", "a/b"),
    (r"$\|t - \hat t\|_2$", "‖t - t̂‖₂"), (r"$\mathbf{R}_{wc}$", "R_wc"), (r"$\sqrt{d_k}$", "√dₖ"),
    (r"$\left(\frac{1}{2}\right)$", "(1/2)"), (r"$$\beta \cdot x$$", "β · x"), ("no maths here", "no maths here"),
])
def test_tex_is_written_plainly(tex, plain):
    assert plain_maths(tex) == plain
    assert plain_maths(f"the loss {tex}, see Eq. 3") == f"the loss {plain}, see Eq. 3"


def test_a_checkers_tex_reaches_the_student_as_plain_text(capsys):
    def checks(fn):
        raise AssertionError(r"expected $q \otimes p$ with $\|t\|_2 < \epsilon$")

    c = exercises.Checker("check_tex", "01_x", "ex-x", "9.9", "f(x)", checks)
    with pytest.raises(AssertionError) as info:
        c(lambda x: x, strict=True)
    assert str(info.value) == "✗ Exercise 9.9 (check_tex): not yet. expected q ⊗ p with ‖t‖₂ < ε"
    assert c(lambda x: x) is False and "expected q ⊗ p with ‖t‖₂ < ε" in capsys.readouterr().out


# ----------------------------------------------------------------------------- grading feedback


def test_verdict_html_is_a_wrapping_box_on_one_line_that_shows_text_as_text():
    box = grading.verdict_html(["✗ Exercise 1.1: got <script>alert(1)</script> & more\r\rand\nmore"], passed=False)
    assert "\n" not in box and "\r" not in box                   # a blank line would end its Markdown block
    assert "<script>" not in box and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; more" in box
    assert "white-space: pre-wrap" in box and "overflow-wrap: anywhere" in box
    assert "mathjax_ignore" in box and "#c62828" in box             # red, and no TeX typeset in it
    assert "#2e7d32" in grading.verdict_html(["✓ fine"], passed=True)


def sandbox_run(executed=None) -> SandboxRun:
    return SandboxRun(executed or {}, b"", False, 0, 1.0, True)


def test_report_opens_with_every_verdict_in_a_box():
    checks = [("Exercise 1.1", Verdict(True, "✓ Exercise 1.1 (check_quat_mul): all checks passed.")),
              ("Exercise 1.2", Verdict(False, "✗ Exercise 1.2 (check_quat_to_matrix): not yet. R(q) is transposed"))]
    report = grading.report_cell(sandbox_run(), checks, ["time limit: cell 3 ran past 20 s"], Limits(), 60)
    assert report.startswith("## Grading report\n\n<div class=\"apr-verdict")
    box = report.split("\n")[2]
    assert "<b>1 of 2 checks passed</b>" in box and "#c62828" in box
    assert box.index("✓ Exercise 1.1") < box.index("✗ Exercise 1.2")
    assert report.index("✗ Exercise 1.2") < report.index("Graded in a sandbox") < report.index("time limit")


def test_graded_copy_shows_the_verdict_box_then_the_students_frames_and_scores_as_nbgrader_does():
    from nbgrader.utils import determine_grade

    meta = {"nbgrader": {"grade": True, "grade_id": "g", "locked": True, "points": 1, "solution": False,
                         "schema_version": 3, "task": False}}
    cells = [nbformat.v4.new_code_cell("check_quat_mul(quat_mul_mine, strict=True);", metadata=meta),
             nbformat.v4.new_code_cell("check_quat_mul(quat_mul_mine, strict=True);", metadata=meta)]
    nb = nbformat.v4.new_notebook(cells=cells)
    ran = nbformat.from_dict(json.loads(json.dumps(nb)))
    ran.cells[0].outputs = [nbformat.v4.new_output("error", ename="CheckFailed", evalue="forged", traceback=[
        "\x1b[1;31m┏━━\x1b[0m", "┃ ✗ whatever the kernel said", "", WHERE_IT_RAISED, "Cell In[2], line 5, in helper",
        "AttributeError: 'Tensor' object has no attribute 'nonexistent'"])]
    failed = Verdict(False, "✗ Exercise 1.1 (check_quat_mul): your function raised AttributeError: 'Tensor' object "
                            "has no attribute 'nonexistent'")
    passed = Verdict(True, "✓ Exercise 1.1 (check_quat_mul): all checks passed.")
    graded = grading.graded_copy(nb, ran, {0: failed, 1: passed}, "## Grading report")
    box, frames, error = graded.cells[1].outputs
    assert box.output_type == "display_data" and failed.message in box.data["text/html"]
    assert box.data["text/plain"] == verdict_box(failed.message)
    assert frames.output_type == "stream" and frames.name == "stdout"
    assert frames.text.startswith(WHERE_IT_RAISED) and "in helper" in frames.text and "whatever" not in frames.text
    assert error.output_type == "error" and error.evalue == failed.message and len(error.traceback) == 1
    assert [o.output_type for o in graded.cells[2].outputs] == ["display_data"]
    assert passed.message in graded.cells[2].outputs[0].data["text/html"]
    nbformat.validate(graded)
    assert determine_grade(graded.cells[1]) == (0, 1.0) and determine_grade(graded.cells[2]) == (1.0, 1.0)


def feedback_exporter(course: Path):
    """nbconvert's HTML exporter configured as the course's nbgrader_config.py configures
    ``nbgrader generate_feedback`` (which adds nbgrader's own CSS folder)."""
    import nbgrader
    from nbconvert import HTMLExporter
    from traitlets.config.loader import PyFileConfigLoader

    config = PyFileConfigLoader("nbgrader_config.py", path=str(course)).load_config()
    base = Path(nbgrader.__file__).parent / "server_extensions" / "formgrader"
    config.HTMLExporter.template_name = "feedback"
    config.HTMLExporter.extra_template_paths = [str(base / "static" / "node_modules" / "bootstrap" / "dist" / "css")]
    return HTMLExporter(config=config), config


def test_feedback_pages_render_maths_offline_and_wrap_long_lines(tmp_path):
    if grading.mathjax_source() is None:
        pytest.skip("sphinx-mathjax-offline (the book's offline MathJax) is not installed")
    course = tmp_path / "course"
    course.mkdir()
    (course / "nbgrader_config.py").write_text(grading.CONFIG.format(
        course_id="c", cell_timeout=60, feedback_template=grading.FEEDBACK_TEMPLATE))
    assert grading.write_feedback_template(course, grading._book_macros(ROOT))
    exporter, config = feedback_exporter(course)
    assert config.HTMLExporter.extra_template_basedirs[0] == str(course / grading.FEEDBACK_TEMPLATE)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell(r"The rotation $R \in \SO(3)$.")])
    page, _ = exporter.from_notebook_node(nb, resources={"nbgrader": {"notebook": "nb", "score": 0, "max_score": 1,
                                                                      "late_penalty": 0}})
    assert "cdnjs" not in page and "latest.js" not in page        # no MathJax from a CDN
    assert page.count("window.MathJax = ") == 1 and '"SO": "\\\\mathrm{SO}"' in page  # the book's macros
    assert grading.mathjax_source().read_text()[:2000] in page    # MathJax itself, inline
    assert "white-space: pre-wrap" in page and r"$R \in \SO(3)$" in page
    # the formgrader's own template is untouched by the course's setting
    from nbconvert import HTMLExporter

    config.HTMLExporter.template_name = "formgrade"
    formgrade = HTMLExporter(config=config)
    assert Path(formgrade.template.filename).parent.name == "formgrade"
    assert not any(str(course) in path for path in formgrade.template_paths)


# ----------------------------------------------------------------------------- noise


def test_nbgrader_runs_without_sqlalchemys_warnings_and_nothing_else_is_silenced():
    code = "\n".join([
        "import warnings",
        "from sqlalchemy.exc import SAWarning",
        "w = lambda msg, cat, module: warnings.warn_explicit(msg, cat, 'api.py', 2229, module=module)",
        "w(\"Object of type <SubmittedAssignment> not in session, add operation along 'Student.submissions' will not "
        "proceed\", SAWarning, 'nbgrader.api')",
        "w('Object of type <SubmittedNotebook> not in session', SAWarning, 'nbgrader.api')",
        "w('a warning nbgrader.api has never given', SAWarning, 'nbgrader.api')",
        "w('Object of type <X> not in session', SAWarning, 'someone.else')",
        "w('a user warning', UserWarning, 'nbgrader.api')",
    ])
    env = grading.nbgrader_env({**os.environ, "PYTHONWARNINGS": "error::FutureWarning"})
    assert env["PYTHONWARNINGS"].endswith(",error::FutureWarning")   # the caller's own filters come last, and win
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "not in session, add operation" not in proc.stderr and "SubmittedNotebook" not in proc.stderr
    assert "a warning nbgrader.api has never given" in proc.stderr and "Object of type <X>" in proc.stderr
    assert "a user warning" in proc.stderr


@pytest.mark.slow
def test_kernels_of_the_student_edition_say_nothing_of_tcp_without_encryption(tmp_path, capfd):
    from nbclient import NotebookClient
    from ipykernel import kernelapp

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("print(6 * 7)")])
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    edition.execute_notebook(nb, tmp_path, timeout=120)
    assert nb.cells[0].outputs[0]["text"] == "42\n"
    assert "without encryption" not in capfd.readouterr().err
    if "without encryption" in inspect.getsource(kernelapp):  # this ipykernel warns: a kernel started as before does
        plain = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("1")])
        NotebookClient(plain, timeout=120, kernel_name="python3").execute()
        assert "without encryption" in capfd.readouterr().err
