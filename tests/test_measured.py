"""The README's measured section is generated from a build's records, never typed in."""

import json

import pytest

from apr_small.booktools import measured
from apr_small.course import results


def test_chapter_budget_matches_the_readme_bounds():
    # 25 min at 56 ms, two chapters at a time, a minute outside the chapters: 2 x 1,440 s / 0.056 s
    assert measured.chapter_budget(25, 56.0) == pytest.approx(2 * 1440 / 0.056)
    assert measured.chapter_budget(20, 43.0, jobs=1) == pytest.approx(1140 / 0.043)


def test_measured_section_from_a_build_and_written_between_the_markers(tmp_path, monkeypatch):
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path / "home"))
    with pytest.raises(SystemExit, match="make book"):
        measured.measured_section(tmp_path)
    executed = tmp_path / "_build" / "executed"
    executed.mkdir(parents=True)
    (executed / "execution.json").write_text(json.dumps({
        "finished": "2026-12-22T10:00:00+00:00", "budget": "book", "jobs": 2, "cpus": 2, "wall_s": 600.0,
        "chapters": {"chapters/01_a.md": 40.0, "chapters/02_b.md": 1160.0}, "alone": []}))
    results.save_result("speed_index", {"reference_step_ms": 40.0, "conv_peak_gflops_1t": 80.0,
                                        "conv_peak_gflops_2t": 140.0, "measured_at": "now"})
    section = measured.measured_section(tmp_path, test_seconds=300)
    assert section.startswith(measured.START) and section.endswith(measured.END)
    assert "Speed index 40.0 ms" in section and "Chapter execution 1,200 s (30.0k reference steps)" in section
    assert "| 02_b | 1,160 | 29.0k | 1,160 s |" in section and "| cold `make test` | ≤ 6 min | ≤ 4 min | 5.0 min |" in section
    readme = f"# Title\n\nbefore\n\n{measured.START}\nold numbers\n{measured.END}\n\nafter\n"
    out = measured.replace_section(readme, section)
    assert "old numbers" not in out and out.startswith("# Title\n\nbefore\n\n") and out.endswith("\n\nafter\n")
    with pytest.raises(ValueError, match="no measured section"):
        measured.replace_section("# no markers\n", section)


def test_the_readme_carries_a_generated_measured_section():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start, end = text.find(measured.START), text.find(measured.END)
    assert 0 <= start < end, "the README lost the markers of its measured section"
    assert "Measured by the cold `make book` of commit `" in text[start:end], \
        "regenerate it after a cold build: python -m apr_small.booktools.measured --write README.md"
