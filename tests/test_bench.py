"""The speed index, the 3x3-conv peak and the training-step table (apr_small.course.speed, bench)."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from apr_small.course import bench, speed
from apr_small.course.experiments import default_image_size
from apr_small.course.results import load_result
from apr_small.models import build_model


def test_threads_restores_the_count():
    before = torch.get_num_threads()
    with speed.threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_speed_index_and_peak_are_measured_and_saved():
    out = speed.measure()
    assert out["reference_step_ms"] > 0 and out["conv_peak_gflops_1t"] > 0 and out["conv_peak_gflops_2t"] > 0
    saved = load_result("speed_index")
    assert saved["metrics"]["reference_step_ms"] == pytest.approx(out["reference_step_ms"])
    assert saved["config"]["reference"]["threads"] == 1


def test_step_row_times_the_protocol_step_and_counts_its_flops():
    row = bench.step_row("posenet", thread_counts=(1,), steps=2, warmup=1, peak={1: 10.0})
    assert "error" not in row, row
    assert row["images_per_step"] == 32
    # oracle: the FLOPs of one forward + backward of PoseNet tiny on a batch of 32 images of the
    # budget's size (the engine's step adds only the loss, whose FLOPs the counter does not count)
    size = default_image_size()
    model = build_model("posenet", "tiny")
    with FlopCounterMode(display=False) as counter:
        out = model(torch.rand(32, 3, size, size))
        (out["t"].sum() + out["q"].sum()).backward()
    assert row["gflop_per_step"] == pytest.approx(counter.get_total_flops() / 1e9, rel=1e-6)
    assert row["ms_per_step_1t"] > 0
    assert row["gflops_1t"] == pytest.approx(row["gflop_per_step"] / (row["ms_per_step_1t"] / 1000))
    assert row["peak_fraction_1t"] == pytest.approx(row["gflops_1t"] / 10.0)


def test_step_row_counts_every_image_of_a_window():
    row = bench.step_row("transapr", thread_counts=(1,), steps=1, warmup=1)
    assert "error" not in row, row
    assert row["images_per_step"] == 11 * 3   # 11 windows of T = 3 frames


def test_step_table_refuses_an_unknown_family():
    with pytest.raises(ValueError, match="unknown family"):
        bench.step_table(["posenett"], save=False)


def test_format_step_table_shows_errors_and_percentages():
    table = {"speed": {"reference_step_ms": 40.0, "conv_peak_gflops_1t": 40.0, "conv_peak_gflops_2t": 70.0,
                       "measured_at": "today"},
             "rows": [{"family": "posenet", "images_per_step": 32, "gflop_per_step": 1.0, "ms_per_step_1t": 50.0,
                       "gflops_1t": 20.0, "peak_fraction_1t": 0.5}, {"family": "x", "error": "boom"}]}
    text = bench.format_step_table(table)
    assert "| posenet | 32 | 1.00 | 50.0 | – | 20.0 | 50 % | – | – | – |" in text
    table["rows"][0].update(ms_per_step_2t=40.0)    # two 1-thread jobs: 2 x 40 / 50 = 1.6 times one 2-thread job
    assert "| 1.60x |" in bench.format_step_table(table)
    assert "| x | boom |" in text and "40.0 ms per reference step" in text


def test_the_saved_step_table_is_not_counted_as_a_training_run(monkeypatch):
    from apr_small.booktools.sphinx.runs import collect_runs

    def measure(save=True):
        assert not save, "the step table must not overwrite the build's speed index"
        return {"reference_step_ms": 40.0, "conv_peak_gflops_1t": 40.0, "conv_peak_gflops_2t": 70.0,
                "measured_at": "now"}

    monkeypatch.setattr(speed, "measure", measure)
    monkeypatch.setattr(bench, "step_row", lambda family, scene, steps, peak: {"family": family, "peak": peak})
    from apr_small.course.results import save_result

    save_result("speed_index", {"reference_step_ms": 55.0})
    bench.step_table(["posenet"], steps=1)
    assert load_result("bench_steps")["metrics"]["rows"][0]["family"] == "posenet"
    assert load_result("speed_index")["metrics"]["reference_step_ms"] == 55.0   # the build's own index is kept
    assert collect_runs() == {}
