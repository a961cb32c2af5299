"""Small ways to get silently wrong results: empty environment variables, an unchecked budget,
broadcast pose errors, NaN metrics in JSON, and the one description of a run (issue 11)."""

import json
import os
from pathlib import Path

import pytest
import torch

from apr_small import config, runspec
from apr_small.course import experiments
from apr_small.booktools import run_chapter
from apr_small.course.results import record_run
from apr_small.geometry import rotation_error_deg, translation_error
from apr_small.course.results import load_result, save_result


def test_empty_environment_variables_mean_the_defaults(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("APR_SMALL_HOME", "")
    assert config.home_dir() == tmp_path / ".cache" / "apr_small"
    monkeypatch.setenv("APR_SMALL_HOME", "  ")
    assert config.home_dir() == tmp_path / ".cache" / "apr_small"
    monkeypatch.setenv("APR_SMALL_HOME", "~/elsewhere")
    assert config.home_dir() == tmp_path / "elsewhere"
    monkeypatch.setenv("APR_BUDGET", "")
    assert config.budget() == "book"
    monkeypatch.setenv("APR_BUDGET", " Smoke ")
    assert config.budget() == "smoke"


def test_run_chapter_validates_a_budget_from_the_environment(monkeypatch, capsys):
    ran = []
    envs = []
    monkeypatch.setattr(run_chapter, "execute", lambda path, out, env, **kw: ran.append(path) or envs.append(env) or 0.0)
    monkeypatch.setenv("APR_BUDGET", "bogus")
    with pytest.raises(SystemExit) as err:
        run_chapter.main(["chapters/01_rotations.md"])
    assert err.value.code == 2 and ran == [] and "APR_BUDGET='bogus'" in capsys.readouterr().err
    monkeypatch.setenv("APR_BUDGET", "")  # empty: the default
    assert run_chapter.main(["chapters/01_rotations.md"]) == 0 and ran == [Path("chapters/01_rotations.md")]
    assert "APR_BUDGET=book" in capsys.readouterr().out
    # the kernel gets the budget and the chapter's name in its own environment, not in ours
    assert envs[0]["APR_BUDGET"] == "book" and envs[0]["APR_CHAPTER"] == "01_rotations"
    assert os.environ.get("APR_CHAPTER") is None and os.environ["APR_BUDGET"] == ""


def test_pose_errors_do_not_broadcast_silently():
    t5, q5 = torch.randn(5, 3), torch.nn.functional.normalize(torch.randn(5, 4), dim=-1)
    with pytest.raises(ValueError, match=r"t_hat and t must have the same shape .* got \(1, 3\) and \(5, 3\)"):
        translation_error(t5[:1], t5)
    with pytest.raises(ValueError, match=r"q_hat and q must have the same shape .* got \(5, 4\) and \(2, 4\)"):
        rotation_error_deg(q5, q5[:2])
    # allowed: equal shapes, a single reference pose, and broadcasting on purpose
    assert translation_error(t5, t5[0]).shape == (5,) and rotation_error_deg(q5[0], q5).shape == (5,)
    pairs = translation_error(t5[:, None], t5[None, :], broadcast=True)
    torch.testing.assert_close(pairs, torch.cdist(t5, t5), atol=1e-5, rtol=0)
    assert rotation_error_deg(q5[:, None], q5[None, :], broadcast=True).shape == (5, 5)


def test_nan_metrics_are_saved_as_json_null(tmp_path, monkeypatch):
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path))

    def strict(text):  # JSON proper: no NaN / Infinity tokens
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))

    path = save_result("nan_run", {"median_t_m": float("nan"), "mean": float("inf"), "ok": 0.5,
                                   "per_frame": torch.tensor([1.0, float("nan")])})
    m = strict(path.read_text())["metrics"]
    assert m == {"median_t_m": None, "mean": None, "ok": 0.5, "per_frame": [1.0, None]}
    record_run("nan_run2", {"median_t_m": float("nan"), "t_err_m": [float("nan"), 0.1]})
    assert load_result("nan_run2")["metrics"] == {"median_t_m": None, "t_err_m": [None, 0.1]}


def test_run_key_and_resume_check_share_one_description():
    assert experiments._describe is runspec.describe

    def make(beta):
        return lambda pred, batch: beta * pred

    # two lambdas of the same name differ by what they close over; the same closure is the same
    assert runspec.describe(make(1.0)) == runspec.describe(make(1.0)) != runspec.describe(make(2.0))
    assert runspec.spec_digest(runspec.describe({"lr": 1e-3})) != runspec.spec_digest(runspec.describe({"lr": 1e-2}))
    diffs = runspec.spec_diff({"a": {"b": 1, "c": 2}, "d": 3}, {"a": {"b": 1, "c": 5}, "d": 3})
    assert diffs == [("a.c", 2, 5)]


def test_parallel_execution_summary_reaches_the_build_report(tmp_path):
    """run_chapter --jobs writes a summary (chapter seconds, wall time, jobs) that the build
    report's sentence states; without one, the sentence says so instead of inventing numbers."""
    import json

    from apr_small.booktools.sphinx.runs import execution_sentence

    path = tmp_path / run_chapter.EXECUTION_SUMMARY
    run_chapter.write_summary(path, {Path("chapters/01_a.md"): 10.04, Path("chapters/50_b.md"): 5.0}, 12.34, 2,
                              "smoke", {Path("chapters/50_b.md")})
    summary = json.loads(path.read_text())
    assert summary["chapters"] == {"chapters/01_a.md": 10.0, "chapters/50_b.md": 5.0}
    assert summary["wall_s"] == 12.3 and summary["jobs"] == 2 and summary["alone"] == ["chapters/50_b.md"]
    text = execution_sentence(summary)
    assert "2 chapters 2 at a time" in text and "15 s of chapter execution in 12 s" in text
    assert "chapters/50_b.md afterwards, alone" in text and "budget smoke" in text
    assert "No record" in execution_sentence(None)


def test_build_report_converts_seconds_into_reference_steps():
    from apr_small.booktools.sphinx.runs import reference_steps, speed_index, speed_sentence
    from apr_small.course.results import save_result

    assert reference_steps(10.0, None) == "–" and "No speed index" in speed_sentence(None)
    save_result("speed_index", {"reference_step_ms": 40.0, "conv_peak_gflops_1t": 30.0, "conv_peak_gflops_2t": 55.0})
    index = speed_index()
    assert reference_steps(400.0, index) == "10.0k"          # 400 s / 0.040 s = 10,000 steps
    text = speed_sentence(index, 800.0)
    assert "40.0 ms per reference step" in text and "800 s of execution are 20.0k reference steps" in text


def test_a_chapter_keeps_its_threads_when_it_is_retried():
    """run_parallel asks chapter_threads for first tries and retries alike: two chapters at a time
    train at one thread each, the chapters run last alone at the default."""
    chapters = [Path("chapters/08_canet.md"), Path("chapters/50_benchmarks.md")]
    assert run_chapter.chapter_threads(chapters, 2, {chapters[1]}) == {chapters[0]: 1, chapters[1]: None}
    assert run_chapter.chapter_threads(chapters, 1) == {chapters[0]: None, chapters[1]: None}
    import inspect

    source = inspect.getsource(run_chapter.run_parallel)
    assert source.count("threads_of[") == 2 and "None, cache is not None" not in source


def test_build_report_bench_rows_give_reference_steps_and_errors():
    from apr_small.booktools.sphinx.runs import bench_rows

    table = {"speed": {"reference_step_ms": 40.0},
             "rows": [{"family": "canet", "images_per_step": 32, "gflop_per_step": 2.0, "ms_per_step_1t": 100.0,
                       "ms_per_step_2t": 60.0, "gflops_1t": 20.0, "peak_fraction_1t": 0.5, "peak_fraction_2t": 0.4},
                      {"family": "mvgnn", "error": "RuntimeError: boom"}]}
    rows = bench_rows(table)
    assert rows[0] == ["canet", "32", "2.00", "100.0", "2.50", "60.0", "20.0", "50 %", "40 %", "1.20"]
    assert rows[1][:2] == ["mvgnn", "RuntimeError: boom"] and len(rows[1]) == len(rows[0])


def test_build_report_lists_the_slowest_cells(tmp_path):
    from apr_small.booktools.run_chapter import CELL_TIMES_SUFFIX, write_cell_times
    from apr_small.booktools.sphinx.runs import slowest_cells

    write_cell_times(tmp_path / f"06_posenet{CELL_TIMES_SUFFIX}", [{"cell": 1, "seconds": 2.0, "first_line": "import x"},
                                                                 {"cell": 4, "seconds": 90.5, "first_line": "runs = ..."}])
    write_cell_times(tmp_path / f"08_canet{CELL_TIMES_SUFFIX}", [{"cell": 3, "seconds": 40.0, "first_line": "fit()"}])
    (tmp_path / f"09_bad{CELL_TIMES_SUFFIX}").write_text("not json")   # unreadable: left out, not fatal
    cells = slowest_cells(tmp_path, n=2)
    assert [(c["chapter"], c["cell"], c["seconds"]) for c in cells] == [("06_posenet", 4, 90.5), ("08_canet", 3, 40.0)]
    assert slowest_cells(tmp_path / "none") == []


def test_chapter_cost_note_adds_what_another_chapter_trained_and_rendered():
    from apr_small.booktools.sphinx.runs import chapter_cost

    scenes = [{"file": "office_train.npz", "bytes": 40_000_000, "render_s": 9.0, "rendered_by": "06_posenet",
               "chapters": ["06_posenet", "08_canet"]},
              {"file": "dynamic_train.npz", "bytes": 10_000_000, "render_s": 3.0, "rendered_by": "08_canet",
               "chapters": ["08_canet"]},
              {"file": "fire_train.npz", "bytes": 5_000_000, "render_s": 2.0, "rendered_by": "06_posenet",
               "chapters": ["06_posenet"]}]
    runs = {"trained": 2, "cached": 3, "steps": 2000, "seconds": 150.0, "unpaid_seconds": 90.0, "runs": []}
    text = chapter_cost("08_canet", 300.0, runs, scenes, factor=0.5)
    assert "executed in 300 s" in text and "trained 2 runs (2,000 optimisation steps, 150 s of training)" in text
    assert "loaded 3 from the run cache" in text and "(90 s of their training)" in text
    assert "2 rendered scene splits, 50 MB on disk (12 s of rendering, 9 s of it done by another chapter" in text
    # alone: 300 + 90 (runs another chapter trained) + 9 (rendering another chapter did) = 399 s; x 0.5 / 60 = 3 min
    assert "about 399 s on one thread, about 3 min on two" in text
    assert "trains no model" in chapter_cost("01_rotations", 5.0, None, scenes, None)
    assert "renders no scene" in chapter_cost("01_rotations", 5.0, None, scenes, None)
    assert "no record" in chapter_cost("01_rotations", None, None, [], None)


def test_scene_uses_are_recorded_per_chapter(tmp_path, monkeypatch):
    from apr_small.data import SyntheticScene
    from apr_small.data.synthetic import scene_costs

    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path))
    kw = dict(image_size=8, n_seq=1, frames_per_seq=2)
    SyntheticScene("office", "test", **kw)                    # outside a chapter: no use recorded
    monkeypatch.setenv("APR_CHAPTER", "06_posenet")
    SyntheticScene("office", "test", **kw)
    monkeypatch.setenv("APR_CHAPTER", "08_canet")
    SyntheticScene("office", "test", **kw)
    SyntheticScene("office", "test", **kw)                    # twice: listed once
    monkeypatch.setenv("APR_CHAPTER", "09_vgg")
    SyntheticScene("fire", "test", **kw)                      # rendered by this chapter
    costs = {c["file"].split("_")[0]: c for c in scene_costs()}
    assert costs["office"]["chapters"] == ["06_posenet", "08_canet"] and costs["office"]["rendered_by"] is None
    assert costs["fire"]["chapters"] == ["09_vgg"] and costs["fire"]["rendered_by"] == "09_vgg"
    assert costs["fire"]["render_s"] >= 0 and costs["fire"]["bytes"] > 0
