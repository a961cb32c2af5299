from apr_small.course.report import markdown_table


def test_markdown_table_formats_known_and_unknown_columns():
    text = markdown_table({"PoseNet": {"median_t_m": 0.12345, "median_r_deg": 4.5, "extra": 3}},
                          columns=("median_t_m", "median_r_deg", "extra", "missing"))
    lines = text.splitlines()
    assert lines[0] == "| model | median t (m) | median R (deg) | extra | missing |"
    assert lines[2] == "| PoseNet | 0.123 | 4.50 | 3 | – |"


import pytest

from apr_small.course.report import aggregate, benchmark_table, error_cdf, pareto_front, provenance, versus


def _agg(values):
    return aggregate([{"median_t_m": v, "median_r_deg": 10 * v} for v in values])


def test_versus_applies_the_two_sd_rule():
    ref = _agg([0.30, 0.32, 0.34])          # sd 0.02
    assert versus(_agg([0.20, 0.21, 0.22]), ref) == "lower"     # gap 0.12 > 2 x 0.02
    assert versus(_agg([0.40, 0.41, 0.42]), ref) == "higher"
    assert versus(_agg([0.29, 0.30, 0.31]), ref) == "within 2 sd"  # gap 0.02
    assert versus(ref, ref) == "–"
    one, other = {"median_t_m": 0.3}, {"median_t_m": 0.5}
    assert versus(one, other) == "no spread"
    assert versus(one, other, yardstick_sd=0.05) == "lower"      # 0.2 > 0.1
    assert versus(one, other, yardstick_sd=0.15) == "within 2 sd"


def test_benchmark_table_adds_columns_and_shows_missing_rows():
    ref = _agg([0.30, 0.32, 0.34])
    const = {"median_t_m": 0.9, "median_r_deg": 20.0}
    rows = {"PoseNet": ref, "B": _agg([0.20, 0.21, 0.22]), "C": None, "constant": const}
    lines = benchmark_table(rows, flag_against=const, reference=ref, diff_keys=("median_t_m", "median_r_deg")).splitlines()
    assert lines[0] == ("| model | median t (m) | median R (deg) | seeds | beats constant pose "
                        "| median t (m) vs PoseNet | median R (deg) vs PoseNet |")
    assert lines[1].count("|") == lines[0].count("|")
    assert lines[2].endswith("| 3 | yes | – | – |")
    assert lines[3] == "| B | 0.210 ± 0.010 | 2.10 ± 0.10 | 3 | yes | lower | lower |"
    assert lines[4] == "| C | missing | – | – | – | – | – |"
    assert lines[5].endswith("| – | – | higher | higher |")
    assert all(line.count("|") == lines[0].count("|") for line in lines)


def test_benchmark_table_without_reference_or_rows():
    lines = benchmark_table({"A": None}, reference=None).splitlines()
    assert lines[2] == "| A | missing | – | – | – |"
    assert benchmark_table({"A": _agg([0.2, 0.3])}).splitlines()[2].endswith("| 2 | – |")


def test_error_cdf_counts_errors_at_most_each_threshold():
    assert error_cdf([0.1, 0.2, 0.2, 0.4], [0.0, 0.1, 0.2, 0.3, 1.0]) == [0.0, 0.25, 0.75, 0.75, 1.0]
    with pytest.raises(ValueError, match="empty"):
        error_cdf([], [0.1])


def test_pareto_front_keeps_non_dominated_points_in_order():
    pts = {"small_bad": (1, 0.5), "big_good": (10, 0.1), "dominated": (10, 0.5), "tie": (1, 0.5), "mid": (5, 0.3)}
    assert pareto_front(pts) == ["small_bad", "big_good", "tie", "mid"]
    assert pareto_front({"a": (2, 2), "b": (1, 1)}) == ["b"]


def test_provenance_names_records_of_other_builds():
    recs = {"a": {"budget": "book", "config": {"code": "abc"}}, "b": {"budget": "book", "config": {"code": "abc"}}}
    ok = provenance(recs, "book", "abc")
    assert ok["ok"] and ok["n"] == 2 and "All 2 run records" in ok["sentence"]
    recs.update(c={"budget": "smoke", "config": {"code": "abc"}}, d={"budget": "book", "config": {"code": "old"}},
                e={"budget": "book", "config": {}})
    bad = provenance(recs, "book", "abc")
    assert not bad["ok"]
    assert (bad["wrong_budget"], bad["other_code"], bad["no_code"]) == (["c"], ["d"], ["e"])
    assert "1 written by another code version (old, not abc)" in bad["sentence"]
    empty = provenance({}, "book", "abc")
    assert not empty["ok"] and "No run records" in empty["sentence"]
