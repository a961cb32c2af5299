"""Sanity baselines: constant pose, the nearest-training-pose oracle, retrieval rows; the seed aggregates."""

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from apr_small.baselines import (BASELINE_NAMES, beats, constant_pose, nearest_training_distance,
                                 oracle_nearest_pose, sanity_baselines)
from apr_small.course.report import aggregate, compare, differs, seed_table


class Poses(torch.utils.data.Dataset):
    """A pose-only dataset (no images needed by the pose baselines)."""

    def __init__(self, t, q):
        self.t, self.q = torch.as_tensor(t, dtype=torch.float64), torch.as_tensor(q, dtype=torch.float64)

    def __len__(self):
        return len(self.t)

    def __getitem__(self, i):
        return {"t": self.t[i], "q": self.q[i], "image": torch.full((3, 4, 4), float(i) / len(self))}


def _wxyz(rot: Rotation) -> torch.Tensor:
    xyzw = torch.tensor(rot.as_quat())
    q = torch.cat([xyzw[..., 3:], xyzw[..., :3]], -1)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0)


def test_constant_pose_of_a_known_set():
    t = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [1.0, 3.0, -3.0]])
    # rotations about z by -10, 0 and +10 degrees: their average is the identity
    q = _wxyz(Rotation.from_euler("z", [[a] for a in [-10, 0, 10]], degrees=True))
    c = constant_pose(Poses(t, q))
    torch.testing.assert_close(c["t"], torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(c["q"], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64), atol=1e-9, rtol=0)


def test_constant_pose_treats_q_and_minus_q_alike():
    q = _wxyz(Rotation.from_euler("x", [[a] for a in [20, 20]], degrees=True))
    q[1] = -q[1]
    c = constant_pose(Poses(torch.zeros(2, 3), q))
    assert abs(float((c["q"] * q[0]).sum())) == pytest.approx(1.0)


def test_oracle_returns_the_exact_pose_of_a_training_frame():
    g = torch.Generator().manual_seed(0)
    t = torch.randn(50, 3, generator=g, dtype=torch.float64)
    q = _wxyz(Rotation.random(50, random_state=1))
    train = Poses(t, q)
    test = Poses(t[[7, 30]], q[[7, 30]])
    out = oracle_nearest_pose(train, test)
    assert out["idx"].tolist() == [7, 30]
    torch.testing.assert_close(out["t"], t[[7, 30]])
    torch.testing.assert_close(out["dist"], torch.zeros(2, dtype=torch.float64), atol=1e-6, rtol=0)


def test_oracle_trades_position_against_angle():
    train = Poses([[0.0, 0, 0], [0.3, 0, 0]], _wxyz(Rotation.from_euler("z", [[a] for a in [90, 0]], degrees=True)))
    test = Poses([[0.0, 0, 0]], _wxyz(Rotation.from_euler("z", [[a] for a in [0]], degrees=True)))
    # frame 0: 0 m + 1 m/rad * pi/2 = 1.57; frame 1: 0.3 m + 0 -> frame 1 is nearer
    assert oracle_nearest_pose(train, test)["idx"].tolist() == [1]
    assert oracle_nearest_pose(train, test, metres_per_radian=0.1)["idx"].tolist() == [0]
    with pytest.raises(ValueError, match="metres_per_radian"):
        oracle_nearest_pose(train, test, metres_per_radian=-1)


def test_nearest_training_distance():
    train = Poses([[0.0, 0, 0], [1.0, 0, 0]], _wxyz(Rotation.from_euler("z", [[a] for a in [0, 30]], degrees=True)))
    test = Poses([[0.0, 0.5, 0]], _wxyz(Rotation.from_euler("z", [[a] for a in [20]], degrees=True)))
    d = nearest_training_distance(train, test)
    assert d["median_nearest_t_m"] == pytest.approx(0.5)
    assert d["median_nearest_r_deg"] == pytest.approx(10.0)


def test_sanity_baselines_rows_and_flags():
    g = torch.Generator().manual_seed(3)
    t = torch.randn(40, 3, generator=g, dtype=torch.float64)
    q = _wxyz(Rotation.random(40, random_state=4))
    train, test = Poses(t[:30], q[:30]), Poses(t[30:] + 0.01, q[30:])
    rows = sanity_baselines(train, test, k=3)
    assert list(rows) == list(BASELINE_NAMES.values())
    oracle, const = rows[BASELINE_NAMES["oracle"]], rows[BASELINE_NAMES["constant"]]
    assert oracle["median_t_m"] >= 0 and math.isfinite(const["median_r_deg"])
    assert beats({"median_t_m": 0.1, "median_r_deg": 1.0}, {"median_t_m": 0.2, "median_r_deg": 2.0})
    assert not beats({"median_t_m": 0.1, "median_r_deg": 3.0}, {"median_t_m": 0.2, "median_r_deg": 2.0})
    with pytest.raises(ValueError, match="unknown baselines"):
        sanity_baselines(train, test, which=("constant", "magic"))


def test_aggregate_and_the_two_sd_rule():
    a = aggregate([{"median_t_m": v} for v in (1.0, 2.0, 3.0)], keys=("median_t_m",))
    assert a["median_t_m"] == 2.0 and a["median_t_m_sd"] == pytest.approx(1.0) and a["n_seeds"] == 3
    b = aggregate([{"median_t_m": v} for v in (4.5, 4.6, 4.4)], keys=("median_t_m",))
    assert differs(a, b)  # gap 2.5 > 2 * 1.0
    c = aggregate([{"median_t_m": v} for v in (3.0, 3.5, 4.0)], keys=("median_t_m",))
    assert not differs(a, c)  # gap 1.5 < 2 * 1.0
    assert "do not differ" in compare(a, c, names=("A", "C"))
    assert compare(b, a, names=("B", "A")).startswith("A is lower than B")
    single = {"median_t_m": 2.9}
    with pytest.raises(ValueError, match="yardstick"):
        differs(single, {"median_t_m": 3.0})
    assert differs(single, {"median_t_m": 3.0}, yardstick_sd=0.01)
    table = seed_table({"constant": {"median_t_m": 5.0, "median_r_deg": 9.0},
                        "model": aggregate([{"median_t_m": 1.0, "median_r_deg": 2.0},
                                            {"median_t_m": 1.2, "median_r_deg": 2.2}])},
                       flag_against={"median_t_m": 5.0, "median_r_deg": 9.0})
    assert "1.100 ± 0.141" in table and "| yes |" in table
