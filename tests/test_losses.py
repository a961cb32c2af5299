"""Losses: hand-computed values, zero at the truth, homography closed form vs a numerical integral."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from apr_small import geometry as G
from apr_small import losses as L


def _poses(n=5, seed=0, scale=1.0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(n, 3, generator=g, dtype=dtype) * scale
    q = G.random_quat(n, generator=g, dtype=dtype)
    return {"t": t, "q": q}


def _perturb(p, seed=1, dt=0.3, angle=0.2):
    g = torch.Generator().manual_seed(seed)
    n = p["t"].shape[0]
    axis = torch.randn(n, 3, generator=g, dtype=p["t"].dtype)
    dq = G.quat_from_axis_angle(axis, torch.full((n,), angle, dtype=p["t"].dtype))
    return {"t": p["t"] + dt * torch.randn(n, 3, generator=g, dtype=p["t"].dtype), "q": G.quat_mul(p["q"], dq)}


# ----------------------------------------------------------------------------- PoseNet


def test_posenet_loss_hand_value():
    pred = {"t": torch.tensor([[1.0, 2.0, 2.0]]), "q": torch.tensor([[2.0, 0.0, 0.0, 0.0]])}  # unnormalised
    c, s = math.cos(0.3), math.sin(0.3)
    target = {"t": torch.zeros(1, 3), "q": torch.tensor([[c, s, 0.0, 0.0]])}
    expected = 3.0 + 10.0 * math.sqrt((1 - c) ** 2 + s ** 2)
    assert L.posenet_loss(pred, target, beta=10.0).item() == pytest.approx(expected, rel=1e-6)
    assert L.posenet_loss(target, target, beta=10.0).item() == pytest.approx(0.0, abs=1e-6)


def test_posenet_loss_sign():
    p = _poses(4, dtype=torch.float32)
    flipped = {"t": p["t"], "q": -p["q"]}
    assert L.posenet_loss(flipped, p, beta=1.0).item() == pytest.approx(2.0, abs=1e-5)  # ||-q - q|| = 2
    assert L.posenet_loss(flipped, p, beta=1.0, sign_invariant=True).item() == pytest.approx(0.0, abs=1e-5)
    # the target's hemisphere does not matter (it is canonicalised)
    assert L.posenet_loss(p, flipped, beta=1.0).item() == pytest.approx(0.0, abs=1e-5)


# ----------------------------------------------------------------------------- homoscedastic


@pytest.mark.parametrize("rotation", ["l1_quat", "dot", "l1_log"])
def test_homoscedastic_zero_and_grads(rotation):
    loss = L.HomoscedasticLoss(rotation=rotation)
    p = _poses(6, dtype=torch.float32)
    at_truth = loss(p, p)
    # at the truth only the regularisers remain: s_t + s_q = -3
    assert at_truth.item() == pytest.approx(-3.0, abs=1e-5)
    pred = _perturb(p, dt=0.1, angle=0.3)
    pred = {k: v.float().requires_grad_() for k, v in pred.items()}
    value = loss(pred, {k: v.float() for k, v in p.items()})
    value.backward()
    assert loss.s_t.grad is not None and loss.s_q.grad is not None
    assert loss.s_t.grad.item() != 0.0 and loss.s_q.grad.item() != 0.0
    assert pred["t"].grad.abs().sum() > 0 and pred["q"].grad.abs().sum() > 0


def test_homoscedastic_hand_value():
    # translation error (1, -2, 2): L1 mean = 5/3 (geomapnet), norm = 5 (paper formula)
    c, s = math.cos(0.25), math.sin(0.25)  # rotation of 0.5 rad about x
    pred = {"t": torch.tensor([[1.0, -2.0, 2.0]]), "q": torch.tensor([[c, s, 0.0, 0.0]])}
    target = {"t": torch.zeros(1, 3), "q": torch.tensor([[1.0, 0.0, 0.0, 0.0]])}
    s_t, s_q = 0.5, -2.0
    for reduction, n_t in (("mean", 3), ("norm", 1)):
        lt = 5.0 / n_t
        # dot: 1 - cos^2(0.25) = sin^2(0.25)
        got = L.HomoscedasticLoss(s_t, s_q, "dot", reduction)(pred, target).item()
        assert got == pytest.approx(lt * math.exp(-s_t) + s_t + s ** 2 * math.exp(-s_q) + s_q, rel=1e-5)
        # l1_log: log q = (0.25, 0, 0)
        got = L.HomoscedasticLoss(s_t, s_q, "l1_log", reduction)(pred, target).item()
        lq = 0.25 / n_t
        assert got == pytest.approx(lt * math.exp(-s_t) + s_t + lq * math.exp(-s_q) + s_q, rel=1e-5)
        # l1_quat: |c - 1| + s over 4 components
        got = L.HomoscedasticLoss(s_t, s_q, "l1_quat", reduction)(pred, target).item()
        lq = ((1 - c) + s) / (4 if reduction == "mean" else 1)
        assert got == pytest.approx(lt * math.exp(-s_t) + s_t + lq * math.exp(-s_q) + s_q, rel=1e-5)


@pytest.mark.parametrize("rotation", ["l1_quat", "dot", "l1_log"])
def test_homoscedastic_sign_invariant(rotation):
    p = _poses(5, dtype=torch.float64)
    pred = _perturb(p)
    loss = L.HomoscedasticLoss(rotation=rotation)
    a = loss(pred, p)
    b = loss({"t": pred["t"], "q": -pred["q"]}, {"t": p["t"], "q": -p["q"]})
    assert a.item() == pytest.approx(b.item(), rel=1e-9)


def test_homoscedastic_bad_input():
    with pytest.raises(ValueError, match="rotation"):
        L.HomoscedasticLoss(rotation="nope")
    with pytest.raises(ValueError, match="shape"):
        L.HomoscedasticLoss()({"t": torch.zeros(2, 2), "q": torch.zeros(2, 4)}, _poses(2))


def test_learned_weights_move():
    """s_q rises towards log(L_q) when only the weights are trained (optimum s = log L)."""
    p = _poses(8, dtype=torch.float32)
    pred = {k: v.float() for k, v in _perturb(p, dt=0.5, angle=0.4).items()}
    loss = L.HomoscedasticLoss(rotation="l1_log")
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    for _ in range(400):
        opt.zero_grad()
        loss(pred, p).backward()
        opt.step()
    l_t, l_q = loss.terms(pred, p)
    assert loss.s_t.item() == pytest.approx(math.log(l_t.item()), abs=1e-2)
    assert loss.s_q.item() == pytest.approx(math.log(l_q.item()), abs=1e-2)


# ----------------------------------------------------------------------------- reprojection


def test_points_from_depth_back_projects():
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    depth = torch.full((2, 1, 12, 16), 2.0)
    depth[0, 0, :, :8] = 0.0  # invalid half
    T = G.pose_matrix(torch.tensor([[1.0, 2, 3], [0, 0, 0]]), G.random_quat(2, torch.Generator().manual_seed(0)))
    X = L.points_from_depth(depth, K, T, n=50, seed=3)
    assert X.shape == (2, 50, 3)
    X_cam = G.transform_points(G.pose_inverse(T), X)
    assert torch.allclose(X_cam[..., 2], torch.full((2, 50), 2.0), atol=1e-5)
    uv = (X_cam @ K.T)[..., :2] / 2.0
    assert bool((uv[0, :, 0] >= 8).all())  # only valid pixels of image 0
    assert torch.equal(X, L.points_from_depth(depth, K, T, n=50, seed=3))  # seeded
    with pytest.raises(ValueError, match="no valid depth"):
        L.points_from_depth(torch.zeros(1, 1, 4, 4), K, T[:1])


def test_reprojection_loss():
    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]], dtype=torch.float64)
    target = {"t": torch.zeros(1, 3, dtype=torch.float64), "q": torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)}
    X = torch.tensor([[[0.0, 0.0, 2.0], [0.5, -0.5, 4.0]]], dtype=torch.float64)
    assert L.reprojection_loss(target, target, X, K).item() == pytest.approx(0.0, abs=1e-9)
    # camera moved 0.1 m along x: every point shifts by -f * 0.1 / z pixels in u (L1)
    pred = {"t": torch.tensor([[0.1, 0.0, 0.0]], dtype=torch.float64), "q": target["q"]}
    expected = (100 * 0.1 / 2 + 100 * 0.1 / 4) / 2
    assert L.reprojection_loss(pred, target, X, K).item() == pytest.approx(expected, rel=1e-9)
    # clipping
    assert L.reprojection_loss(pred, target, X, K, max_px=3.0).item() == pytest.approx(3.0 / 2 + 2.5 / 2, rel=1e-9)


# ----------------------------------------------------------------------------- homography


def _numeric_quad(R, t, x_min, x_max):
    n = np.array([0.0, 0.0, -1.0])
    def f(x):
        H = R - np.outer(t, n) / x
        return float(((np.eye(3) - H) ** 2).sum())
    return quad(f, x_min, x_max, epsabs=1e-12, epsrel=1e-12)[0] / (x_max - x_min)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_homography_closed_form_vs_quad(seed):
    p = _poses(1, seed=seed)
    pred = _perturb(p, seed=seed + 10, dt=0.7, angle=0.6)
    x_min, x_max = 0.5, 6.0
    T_rel = G.relative_pose(G.pose_matrix(pred["t"], pred["q"]), G.pose_matrix(p["t"], p["q"]))[0].numpy()
    expected = _numeric_quad(T_rel[:3, :3], T_rel[:3, 3], x_min, x_max)
    got = L.homography_loss(pred, p, x_min, x_max).item()
    assert got == pytest.approx(expected, rel=1e-9)
    assert L.homography_loss_numeric(pred, p, x_min, x_max).item() == pytest.approx(expected, rel=1e-4)
    # the sign of the middle term matters: flipping it gives a different (wrong) value
    R, t = T_rel[:3, :3], T_rel[:3, 3]
    middle = 2 * t @ (np.eye(3) - R) @ np.array([0, 0, -1.0]) * math.log(x_max / x_min) / (x_max - x_min)
    assert abs(middle) > 1e-3


def test_homography_limits_and_truth():
    p = _poses(4, seed=5)
    x_min, x_max = 1.0, 3.0
    assert L.homography_loss(p, p, x_min, x_max).item() == pytest.approx(0.0, abs=1e-12)
    # pure rotation of the camera (same centre): ||I - R||_F^2 = 8 sin^2(a/2) ... = 4 (1 - cos a)
    a = 0.4
    dq = G.quat_from_axis_angle(torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), torch.tensor([a], dtype=torch.float64))
    pred = {"t": p["t"][:1], "q": G.quat_mul(p["q"][:1], dq)}
    assert L.homography_loss(pred, {k: v[:1] for k, v in p.items()}, x_min, x_max).item() == pytest.approx(
        4 * (1 - math.cos(a)), rel=1e-9)
    # pure translation (same orientation): ||t||^2 / (x_min x_max), t = the centre offset
    d = torch.tensor([[0.3, -0.2, 0.6]], dtype=torch.float64)
    pred = {"t": p["t"][:1] + d, "q": p["q"][:1]}
    assert L.homography_loss(pred, {k: v[:1] for k, v in p.items()}, x_min, x_max).item() == pytest.approx(
        float((d * d).sum()) / (x_min * x_max), rel=1e-9)


def test_homography_inverse_symmetry_and_grad():
    p = _poses(3, seed=7)
    pred = _perturb(p, seed=8, dt=0.4, angle=0.3)
    a = L.homography_loss(pred, p, 0.7, 4.0)
    b = L.homography_loss(p, pred, 0.7, 4.0)  # swapped roles = inverse relative motion
    assert a.item() == pytest.approx(b.item(), rel=1e-9)
    pred = {k: v.clone().requires_grad_() for k, v in pred.items()}
    L.homography_loss(pred, p, 0.7, 4.0).backward()
    assert pred["t"].grad.abs().sum() > 0 and pred["q"].grad.abs().sum() > 0
    with pytest.raises(ValueError, match="x_min"):
        L.homography_loss(pred, p, 0.0, 1.0)


def test_depth_percentiles():
    depth = torch.cat([torch.zeros(100), torch.linspace(1.0, 5.0, 401)]).reshape(1, 1, 1, -1)
    lo, hi = L.depth_percentiles(depth, 2.5, 97.5)
    assert lo == pytest.approx(1.1, abs=1e-6) and hi == pytest.approx(4.9, abs=1e-6)
    with pytest.raises(ValueError):
        L.depth_percentiles(torch.zeros(3))


# ----------------------------------------------------------------------------- sequence / graph


def test_relative_poses_match_matrices():
    g = torch.Generator().manual_seed(0)
    t = torch.randn(2, 3, 3, generator=g, dtype=torch.float64)
    q = G.random_quat(6, g, dtype=torch.float64).reshape(2, 3, 4)
    edges = L.all_pairs_edges(3)
    assert edges.shape == (6, 2)
    t_ij, q_ij = L.relative_poses(t, q, edges)
    T = G.pose_matrix(t, q)
    T_ij = G.relative_pose(T[:, edges[:, 0]], T[:, edges[:, 1]])
    assert torch.allclose(t_ij, T_ij[..., :3, 3], atol=1e-12)
    assert torch.allclose(G.quat_to_matrix(q_ij), T_ij[..., :3, :3], atol=1e-12)


def test_relative_poses_per_sample_edges():
    # (B, E, 2): each sample its own edges (MV-GNN's pooled graphs), same as one call per sample
    g = torch.Generator().manual_seed(3)
    t = torch.randn(2, 4, 3, generator=g, dtype=torch.float64)
    q = G.random_quat(8, g, dtype=torch.float64).reshape(2, 4, 4)
    edges = torch.tensor([[[0, 1], [2, 3]], [[1, 3], [0, 2]]])
    t_ij, q_ij = L.relative_poses(t, q, edges)
    for b in range(2):
        tb, qb = L.relative_poses(t[b:b + 1], q[b:b + 1], edges[b])
        assert torch.equal(t_ij[b:b + 1], tb) and torch.equal(q_ij[b:b + 1], qb)
    with pytest.raises(ValueError, match=r"edges must have shape \(E, 2\) or \(2, E, 2\)"):
        L.relative_poses(t, q, edges[:1])


def test_sequence_loss():
    g = torch.Generator().manual_seed(1)
    t = torch.randn(2, 3, 3, generator=g)
    q = G.random_quat(6, g).reshape(2, 3, 4)
    target = {"t": t, "q": q}
    seq = L.SequenceLoss()
    # at the truth: absolute and relative terms each contribute s_t + s_q = -3
    assert seq(target, target).item() == pytest.approx(-6.0, abs=1e-5)
    # a common offset of all frames leaves the relative translations unchanged
    shifted = {"t": t + torch.tensor([1.0, 0.0, 0.0]), "q": q}
    hl = L.HomoscedasticLoss(rotation="l1_log", s_t=0.0, s_q=0.0)
    val = L.sequence_loss(shifted, target, hl, pairs="all")
    assert val.item() == pytest.approx(1.0 / 3 + 0.0 + 0.0, abs=1e-5)  # abs: L1 mean = 1/3; rel: 0
    # separate weights for the relative term (MapNet)
    sep = L.SequenceLoss(shared=False)
    assert len(list(sep.parameters())) == 4
    shaky = {"t": t + 0.1 * torch.randn(2, 3, 3, generator=g), "q": q}
    v = seq(shaky, target)
    v.backward()
    assert seq.s_t.grad is not None
    with pytest.raises(ValueError, match="pairs"):
        L.sequence_loss(target, target, hl, pairs="bad")


def test_graph_loss_edges():
    g = torch.Generator().manual_seed(2)
    t = torch.randn(1, 4, 3, generator=g)
    q = G.random_quat(4, g).reshape(1, 4, 4)
    target = {"t": t, "q": q}
    hl = L.HomoscedasticLoss(s_t=0.0, s_q=0.0, rotation="l1_log")
    # move only node 3; an edge set that avoids node 3 sees only the absolute error
    t2 = t.clone()
    t2[0, 3] += torch.tensor([0.0, 0.0, 0.4])
    pred = {"t": t2, "q": q}
    no3 = torch.tensor([[0, 1], [1, 2]])
    assert L.graph_loss(pred, target, no3, hl).item() == pytest.approx(0.4 / 12, abs=1e-6)
    with3 = torch.tensor([[2, 3]])
    assert L.graph_loss(pred, target, with3, hl).item() > 0.4 / 12 + 1e-3
