"""Evaluation: metrics against hand-made errors, accuracies, run records, plots."""

import json
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from _fake_data import PoseColourDataset  # noqa: E402
from apr_small import geometry as G  # noqa: E402
from apr_small.evaluate import evaluate, pose_metrics
from apr_small.plotting import plot_error_cdf, plot_trajectories
from apr_small.course.results import record_run  # noqa: E402
from apr_small.course.results import load_result  # noqa: E402


def test_pose_metrics_hand_values():
    t_true = torch.zeros(4, 3)
    t_pred = torch.tensor([[0.01, 0, 0], [0, 0.1, 0], [0, 0, 1.0], [3.0, 4.0, 0]])
    q_true = torch.tensor([[1.0, 0, 0, 0]]).expand(4, 4)
    angles = torch.tensor([1.0, 4.0, 8.0, 30.0])
    q_pred = G.quat_from_axis_angle(torch.tensor([0.0, 0, 1]).expand(4, 3), torch.deg2rad(angles))
    q_pred[1] = -q_pred[1]  # sign does not matter
    m = pose_metrics(t_pred, q_pred, t_true, q_true)
    assert m["t_err_m"] == pytest.approx([0.01, 0.1, 1.0, 5.0], abs=1e-6)
    assert m["r_err_deg"] == pytest.approx([1.0, 4.0, 8.0, 30.0], abs=1e-4)
    assert m["median_t_m"] == pytest.approx(0.55, abs=1e-6)  # even count: mean of the middle two
    assert m["median_r_deg"] == pytest.approx(6.0, abs=1e-4)
    assert m["mean_t_m"] == pytest.approx(6.11 / 4, abs=1e-6)
    assert m["acc_5cm_5deg"] == 0.25 and m["acc_25cm_10deg"] == 0.5 and m["acc_2m_5deg"] == 0.5
    with pytest.raises(ValueError, match="shape"):
        pose_metrics(t_pred[:3], q_pred, t_true, q_true)


def test_evaluate_oracle_and_record(tmp_path):
    data = PoseColourDataset(10, 8, seed=0)

    def oracle(images):  # looks the poses up by image
        idx = [int((data.images - im).abs().flatten(1).sum(1).argmin()) for im in images]
        return {"t": data.t[idx], "q": -data.q[idx]}

    m = evaluate(oracle, data, batch_size=3)
    assert m["n"] == 10 and m["median_t_m"] == 0.0 and m["median_r_deg"] < 1e-3 and m["acc_5cm_5deg"] == 1.0
    path = record_run("test_eval_run", m, {"model": "oracle", "lr": 1 / 3}, history={"train_loss": [1.0, 0.5]})
    rec = load_result("test_eval_run")
    assert rec["metrics"]["n"] == 10 and len(rec["metrics"]["t_err_m"]) == 10
    assert "t_pred" not in rec["metrics"] and rec["metrics"]["history"]["train_loss"] == [1.0, 0.5]
    assert rec["config"]["lr"] == pytest.approx(1 / 3, rel=1e-5)
    assert json.loads(path.read_text())["name"] == "test_eval_run"


def test_plots():
    data = PoseColourDataset(20, 8, seed=0)
    fig, (a, b) = plt.subplots(1, 2)
    plot_error_cdf(a, {"x": [0.1, 0.2, 0.3], "y": [0.5, 1.0]})
    assert len(a.get_lines()) == 4
    T = torch.stack([data[i]["T_wc"] for i in range(20)])
    plot_trajectories(b, T, data.t + 0.05)
    assert b.get_xlabel() and b.get_ylabel()
    from apr_small.plotting import axes3d
    ax = axes3d()
    plot_trajectories(ax, T, data.t)
    plt.close("all")
    with pytest.raises(ValueError):
        plot_trajectories(b, T, data.t[:3])
