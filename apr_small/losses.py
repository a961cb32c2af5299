"""Pose-regression losses of the course's papers.

Predictions and targets are dicts ``{"t": (B, 3), "q": (B, 4)}`` (sequence and
graph models: ``(B, T, 3)`` / ``(B, T, 4)``); extra keys of a target (``depth``,
``K``, ``T_wc``...) are ignored unless a loss needs them. Quaternions are wxyz,
poses camera-to-world (see :mod:`apr_small.geometry`).

============================  ==========================================================
function / class              equation
============================  ==========================================================
:func:`posenet_loss`          Eq. (3) of the VGG-CA-SPM paper (PoseNet 2015, beta weight)
:class:`HomoscedasticLoss`    Kendall & Cipolla 2017; Eq. (14) of CA-Net; Eq. (7) of TransAPR
:func:`reprojection_loss`     Kendall & Cipolla 2017, geometric reprojection loss
:func:`homography_loss`       Eq. (5) of CoHatNet (Boittiaux et al. 2022), closed form
:func:`sequence_loss`         Eq. (6) of TransAPR (MapNet-style absolute + relative)
:func:`graph_loss`            graph loss of Xue et al. 2020 (MV-GNN)
============================  ==========================================================
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn as nn

from .geometry import (
    pose_inverse,
    pose_matrix,
    quat_canonical,
    quat_conj,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
)

__all__ = [
    "posenet_loss",
    "HomoscedasticLoss",
    "ROTATION_LOSSES",
    "points_from_depth",
    "reprojection_loss",
    "homography_loss",
    "homography_loss_numeric",
    "depth_percentiles",
    "relative_poses",
    "consecutive_edges",
    "all_pairs_edges",
    "graph_loss",
    "sequence_loss",
    "SequenceLoss",
]


def _get(d: dict, key: str, name: str, last: int) -> torch.Tensor:
    if not isinstance(d, dict) or key not in d:
        raise ValueError(f"{name} must be a dict with key {key!r}, got {type(d).__name__} "
                         f"with keys {list(d) if isinstance(d, dict) else None}")
    x = torch.as_tensor(d[key])
    if x.dim() < 1 or x.shape[-1] != last:
        raise ValueError(f"{name}[{key!r}] must have shape (..., {last}), got {tuple(x.shape)}")
    return x


def _pair(pred: dict, target: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    t_hat, q_hat = _get(pred, "t", "pred", 3), _get(pred, "q", "pred", 4)
    t, q = _get(target, "t", "target", 3), _get(target, "q", "target", 4)
    if t_hat.shape != t.shape or q_hat.shape != q.shape:
        raise ValueError(f"pred and target shapes differ: t {tuple(t_hat.shape)} vs {tuple(t.shape)}, "
                         f"q {tuple(q_hat.shape)} vs {tuple(q.shape)}")
    return t_hat, q_hat, t.to(t_hat), q.to(q_hat)


# ----------------------------------------------------------------------------- PoseNet


def posenet_loss(pred: dict, target: dict, beta: float = 500.0, sign_invariant: bool = False) -> torch.Tensor:
    """PoseNet loss ``||t_hat - t||_2 + beta * ||q - q_hat / ||q_hat|| ||_2`` (scalar), batch mean.

    Eq. (3) of the VGG-CA-SPM paper ("An efficient indoor localization based on deep
    attention learning model"), the loss of PoseNet (Kendall et al. 2015, eq. 2).

    Choices (documented, tested):

    * as in Eq. (3) the *prediction* is normalised to unit length; the target is a unit
      quaternion and is flipped to the canonical hemisphere ``w >= 0`` (the labels of
      PoseNet live in one hemisphere, so the network learns to predict that one);
    * q and -q are the same rotation. With ``sign_invariant=False`` (the paper) a
      prediction in the other hemisphere is penalised; with ``sign_invariant=True`` the
      rotation term is ``min(||q - q_hat||, ||q + q_hat||)``, so q_hat and -q_hat cost the same;
    * the norms are plain (not squared) Euclidean norms per image, averaged over the batch.

    pred, target: ``{"t": (B, 3), "q": (B, 4)}`` (any leading dims).
    """
    t_hat, q_hat, t, q = _pair(pred, target)
    q = quat_canonical(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12))
    q_hat = q_hat / q_hat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    l_t = (t_hat - t).norm(dim=-1)
    l_q = (q_hat - q).norm(dim=-1)
    if sign_invariant:
        l_q = torch.minimum(l_q, (q_hat + q).norm(dim=-1))
    return (l_t + beta * l_q).mean()


# ----------------------------------------------------------------------------- homoscedastic


def _rot_l1_quat(q_hat: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    # both canonical (w >= 0), L1 over the 4 components
    return (quat_normalize(q_hat) - quat_canonical(q)).abs()


def _rot_dot(q_hat: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    qh = q_hat / q_hat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    qq = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return (1.0 - (qh * qq).sum(-1) ** 2)[..., None]


def _rot_l1_log(q_hat: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    return (quat_log(quat_normalize(q_hat)) - quat_log(quat_canonical(q))).abs()


ROTATION_LOSSES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "l1_quat": _rot_l1_quat,
    "dot": _rot_dot,
    "l1_log": _rot_l1_log,
}


class HomoscedasticLoss(nn.Module):
    """Learned-weight loss ``L_t exp(-s_t) + s_t + L_q exp(-s_q) + s_q`` (Kendall & Cipolla 2017).

    Eq. (14) of CA-Net (``rotation="dot"``: ``L_q = 1 - <q_hat, q>^2``, beta = s_t,
    gamma = s_q), Eq. (7) of TransAPR (``rotation="l1_log"``: L1 between MapNet
    log-quaternions, :func:`apr_small.geometry.quat_log`), and the loss of PoseNet17 /
    geomapnet's PoseNet (``rotation="l1_quat"``: L1 between quaternions, both flipped to
    ``w >= 0``). ``s_t`` and ``s_q`` are learned parameters, initialised to 0 and -3.

    ``reduction`` fixes what "L1" averages over:

    * ``"mean"`` (default, geomapnet's ``nn.L1Loss()``): the mean over the batch *and the
      components*, i.e. the per-image L1 norm divided by 3 (translation, log-quaternion) or
      4 (quaternion). The initial values s_t = 0, s_q = -3 were tuned with this convention.
    * ``"norm"``: the batch mean of per-image L1 norms, the formula as written in the papers.

    The ``"dot"`` term is a single number per image, so both reductions agree for it.
    Inputs: ``{"t": (..., 3), "q": (..., 4)}``; every leading dim is averaged over.

    A model that regresses the log-quaternion itself (TransAPR, MapNet) may add it to its
    prediction, ``pred["log_q"]`` (..., 3); with ``rotation="l1_log"`` the rotation term is
    then the L1 between it and the target's log, as in MapNet's code. (``log(q_hat)`` of
    ``q_hat = exp(r)`` folds ``r`` into the ball ``||r|| <= pi/2``: the loss becomes periodic
    in ``r``, and a prediction that crosses the ball's surface is pushed further out.)
    """

    def __init__(self, s_t: float = 0.0, s_q: float = -3.0, rotation: str = "l1_quat",
                 reduction: str = "mean", learn: bool = True):
        super().__init__()
        if rotation not in ROTATION_LOSSES:
            raise ValueError(f"unknown rotation loss {rotation!r}; use one of {sorted(ROTATION_LOSSES)}")
        if reduction not in ("mean", "norm"):
            raise ValueError(f"reduction must be 'mean' or 'norm', got {reduction!r}")
        self.rotation, self.reduction = rotation, reduction
        self.s_t = nn.Parameter(torch.tensor(float(s_t)), requires_grad=learn)
        self.s_q = nn.Parameter(torch.tensor(float(s_q)), requires_grad=learn)

    def _reduce(self, per_component: torch.Tensor) -> torch.Tensor:
        if self.reduction == "mean":
            return per_component.mean()
        return per_component.sum(-1).mean()

    def terms(self, pred: dict, target: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The unweighted ``(L_t, L_q)`` (two scalars)."""
        t_hat, q_hat, t, q = _pair(pred, target)
        if self.rotation == "l1_log" and "log_q" in pred:
            rot = (_get(pred, "log_q", "pred", 3) - quat_log(quat_canonical(q))).abs()
        else:
            rot = ROTATION_LOSSES[self.rotation](q_hat, q)
        return self._reduce((t_hat - t).abs()), self._reduce(rot)

    def combine(self, l_t: torch.Tensor, l_q: torch.Tensor) -> torch.Tensor:
        """``l_t exp(-s_t) + s_t + l_q exp(-s_q) + s_q`` for given unweighted terms."""
        return l_t * torch.exp(-self.s_t) + self.s_t + l_q * torch.exp(-self.s_q) + self.s_q

    def forward(self, pred: dict, target: dict) -> torch.Tensor:
        return self.combine(*self.terms(pred, target))

    def extra_repr(self) -> str:
        return f"rotation={self.rotation!r}, reduction={self.reduction!r}"


# ----------------------------------------------------------------------------- reprojection


def points_from_depth(depth, K, T_wc, n: int = 256, generator: torch.Generator | None = None,
                      seed: int = 0) -> torch.Tensor:
    """Sample ``n`` scene points (B, n, 3), in world coordinates, from valid depth pixels.

    depth: (B, 1, H, W) or (B, H, W) metres (0 = invalid); K: (3, 3) or (B, 3, 3) for the
    depth map's resolution; T_wc: (B, 4, 4). Pixels are drawn uniformly with replacement
    among the valid ones of each image (seeded: ``generator`` or ``seed``), back-projected
    with ``X_cam = z K^-1 (u + 0.5, v + 0.5, 1)`` (pixel centres) and moved to the world.
    An image without valid depth raises ``ValueError``.
    """
    depth = torch.as_tensor(depth)
    if depth.dim() == 4:
        if depth.shape[1] != 1:
            raise ValueError(f"depth must have shape (B, 1, H, W), got {tuple(depth.shape)}")
        depth = depth[:, 0]
    if depth.dim() != 3:
        raise ValueError(f"depth must have shape (B, 1, H, W) or (B, H, W), got {tuple(depth.shape)}")
    B, H, W = depth.shape
    K = torch.as_tensor(K, dtype=depth.dtype).expand(B, 3, 3)
    T_wc = torch.as_tensor(T_wc, dtype=depth.dtype)
    if T_wc.shape != (B, 4, 4):
        raise ValueError(f"T_wc must have shape ({B}, 4, 4), got {tuple(T_wc.shape)}")
    g = generator if generator is not None else torch.Generator().manual_seed(seed)
    flat = depth.reshape(B, -1)
    valid = (flat > 0) & torch.isfinite(flat)
    counts = valid.sum(1)
    if bool((counts == 0).any()):
        raise ValueError(f"points_from_depth: image(s) {torch.nonzero(counts == 0).flatten().tolist()} "
                         "have no valid depth pixel")
    # uniform with replacement among the valid pixels
    idx = torch.multinomial(valid.to(torch.float64), n, replacement=True, generator=g)
    z = flat.gather(1, idx)
    u = (idx % W).to(depth.dtype) + 0.5
    v = (idx // W).to(depth.dtype) + 0.5
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # (B, n, 3)
    X_cam = (pix @ torch.linalg.inv(K).transpose(-1, -2)) * z[..., None]
    R, t = T_wc[:, :3, :3], T_wc[:, :3, 3]
    return X_cam @ R.transpose(-1, -2) + t[:, None, :]


def _project(t: torch.Tensor, q: torch.Tensor, X: torch.Tensor, K: torch.Tensor, min_depth: float):
    """Pixels (B, N, 2) and depths (B, N) of world points X (B, N, 3) seen by cameras (t, q)."""
    # X_cam = R^T (X - t), with R = R_wc of q
    R = quat_to_matrix(q)
    X_cam = (X - t[:, None, :]) @ R
    z = X_cam[..., 2]
    x = X_cam @ K.transpose(-1, -2)
    uv = x[..., :2] / z.clamp_min(min_depth)[..., None]
    return uv, z


def reprojection_loss(pred: dict, target: dict, points_world, K, max_px: float = 100.0,
                      min_depth: float = 0.1, norm: str = "l1") -> torch.Tensor:
    """Geometric reprojection loss of Kendall & Cipolla 2017 (scalar).

    ``L_g = 1/|G'| sum_i || pi(t, q, g_i) - pi(t_hat, q_hat, g_i) ||``: the scene points
    ``g_i`` (``points_world`` (B, N, 3), e.g. from :func:`points_from_depth`) are projected
    with the true and the predicted camera (``K`` (3, 3) or (B, 3, 3)) and their pixel
    distance is averaged. As in the paper, which notes that the loss is unstable early in
    training, the per-point error is clipped at ``max_px`` pixels (default 100, a choice
    of this course: a clipped point gives no gradient), and points in front of the true
    camera but behind (depth < ``min_depth``) the predicted one are projected with their
    depth clamped to ``min_depth`` (so the loss stays finite). ``norm`` is ``"l1"`` (the
    paper's choice, ``|du| + |dv|``) or ``"l2"`` (Euclidean pixel distance).
    """
    t_hat, q_hat, t, q = _pair(pred, target)
    X = torch.as_tensor(points_world).to(t_hat)
    if X.dim() != 3 or X.shape[-1] != 3 or X.shape[0] != t.shape[0]:
        raise ValueError(f"points_world must have shape ({t.shape[0]}, N, 3), got {tuple(X.shape)}")
    K = torch.as_tensor(K).to(t_hat).expand(t.shape[0], 3, 3)
    uv, z = _project(t, q, X, K, min_depth)
    uv_hat, _ = _project(t_hat, q_hat, X, K, min_depth)
    d = uv_hat - uv
    if norm == "l1":
        err = d.abs().sum(-1)
    elif norm == "l2":
        err = d.norm(dim=-1)
    else:
        raise ValueError(f"norm must be 'l1' or 'l2', got {norm!r}")
    keep = (z > min_depth).to(err.dtype)  # points the true camera sees
    err = err.clamp(max=max_px) * keep
    return err.sum() / keep.sum().clamp_min(1.0)


# ----------------------------------------------------------------------------- homography


def _relative_to_true(t_hat, q_hat, t, q):
    """(R, t_rel) with ``X_pred_cam = R X_true_cam + t_rel``: ``[R | t_rel] = inv(T_pred) @ T_true``."""
    T_hat = pose_matrix(t_hat, q_hat)
    T = pose_matrix(t, q)
    rel = pose_inverse(T_hat) @ T
    return rel[..., :3, :3], rel[..., :3, 3]


def homography_loss(pred: dict, target: dict, x_min: float, x_max: float) -> torch.Tensor:
    """Homography loss, closed form (scalar, batch mean). Eq. (5) of CoHatNet (Boittiaux et al. 2022).

    ``L_H = 1/(x_max - x_min) int_{x_min}^{x_max} ||I - H(x)||_F^2 dx`` with the homography
    ``H(x) = R - t n^T / x`` induced by the plane ``z = x`` of the *true* camera, ``n = (0, 0, -1)``.

    Definition of R and t: ``[R | t] = inv(T_pred) @ T_true``, the rigid motion taking
    coordinates in the true camera frame to the predicted camera frame,
    ``X_pred = R X_true + t``. For a point of the plane, ``z = -n^T X_true = x``, so
    ``X_pred = (R + t (-n)^T / x) X_true = H(x) X_true``: H maps the true view to the
    predicted one and equals I exactly when the poses agree. (The value below is the same
    if the inverse motion ``[R^T | -R^T t]`` is used instead: ``||I - R^T|| = ||I - R||``,
    ``||R^T t|| = ||t||`` and ``(-R^T t)^T (I - R^T) n = t^T (I - R) n``.)

    Derivation: with ``A = I - R``, ``I - H = A + t n^T / x`` and ``||n|| = 1``,
    ``||I - H||_F^2 = ||A||_F^2 + (2/x) tr(A^T t n^T) + ||t||^2 / x^2``
    and ``tr(A^T t n^T) = t^T A n``. Averaging over x uniform in [x_min, x_max],
    ``E[1/x] = ln(x_max/x_min) / (x_max - x_min)`` and ``E[1/x^2] = 1 / (x_min x_max)``:

    ``L_H = ||I - R||_F^2 + 2 t^T (I - R) n ln(x_max/x_min)/(x_max - x_min) + ||t||^2/(x_min x_max)``.

    ``x_min``, ``x_max``: positive scalars (or (B,) tensors), e.g. depth percentiles
    (:func:`depth_percentiles`); CoHatNet uses the 2.5th and 97.5th. ``x_min == x_max``
    uses the limit ``E[1/x] = 1/x_min``.
    """
    t_hat, q_hat, t, q = _pair(pred, target)
    x_min = torch.as_tensor(x_min, dtype=t_hat.dtype)
    x_max = torch.as_tensor(x_max, dtype=t_hat.dtype)
    if bool((x_min <= 0).any()) or bool((x_max < x_min).any()):
        raise ValueError(f"need 0 < x_min <= x_max, got x_min={x_min.tolist()}, x_max={x_max.tolist()}")
    R, tr = _relative_to_true(t_hat, q_hat, t, q)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    A = eye - R
    n = torch.tensor([0.0, 0.0, -1.0], dtype=R.dtype, device=R.device)
    width = x_max - x_min
    mean_inv = torch.where(width > 1e-12 * x_max,
                           torch.log(x_max / x_min) / width.clamp_min(1e-30), 1.0 / x_min)
    cross = (tr * (A @ n)).sum(-1)
    loss = (A * A).sum((-1, -2)) + 2.0 * cross * mean_inv + (tr * tr).sum(-1) / (x_min * x_max)
    return loss.mean()


def homography_loss_numeric(pred: dict, target: dict, x_min: float, x_max: float, n: int = 20001) -> torch.Tensor:
    """The definition of Eq. (5) of CoHatNet integrated by the trapezoid rule (for tests and figures).

    Same R, t as :func:`homography_loss`; returns the batch mean (scalar).
    """
    t_hat, q_hat, t, q = _pair(pred, target)
    R, tr = _relative_to_true(t_hat, q_hat, t, q)
    nvec = torch.tensor([0.0, 0.0, -1.0], dtype=R.dtype)
    xs = torch.linspace(float(x_min), float(x_max), n, dtype=R.dtype)
    eye = torch.eye(3, dtype=R.dtype)
    H = R[..., None, :, :] - (tr[..., :, None] * nvec)[..., None, :, :] / xs[:, None, None]
    f = ((eye - H) ** 2).sum((-1, -2))  # (..., n)
    return (torch.trapezoid(f, xs, dim=-1) / (float(x_max) - float(x_min))).mean()


def depth_percentiles(depth, lo: float = 2.5, hi: float = 97.5) -> tuple[float, float]:
    """``(x_min, x_max)``: the ``lo`` and ``hi`` percentiles of the valid (> 0, finite) depths.

    depth: any shape (e.g. (N, 1, H, W) metres, 0 = invalid); CoHatNet's choice is 2.5 / 97.5.
    """
    d = torch.as_tensor(depth).flatten().to(torch.float64)
    d = d[(d > 0) & torch.isfinite(d)]
    if d.numel() == 0:
        raise ValueError("depth_percentiles: no valid (positive, finite) depth value")
    if not 0 <= lo < hi <= 100:
        raise ValueError(f"need 0 <= lo < hi <= 100, got lo={lo}, hi={hi}")
    qs = torch.quantile(d[:: max(1, d.numel() // 2_000_000)], torch.tensor([lo / 100, hi / 100], dtype=torch.float64))
    return float(qs[0]), float(qs[1])


# ----------------------------------------------------------------------------- relative poses, graphs


def consecutive_edges(T: int) -> torch.Tensor:
    """Edges ``(i, i+1)`` of a sequence of T frames (T-1, 2), long."""
    i = torch.arange(T - 1)
    return torch.stack([i, i + 1], -1)


def all_pairs_edges(T: int) -> torch.Tensor:
    """All ordered pairs ``(i, j)``, ``i != j`` (T(T-1), 2), as in Eq. (6) of TransAPR."""
    ii, jj = torch.meshgrid(torch.arange(T), torch.arange(T), indexing="ij")
    keep = ii != jj
    return torch.stack([ii[keep], jj[keep]], -1)


def relative_poses(t, q, edges) -> tuple[torch.Tensor, torch.Tensor]:
    """Relative poses ``T_ij = inv(T_i) @ T_j`` on the edges: t (B, E, 3), q (B, E, 4), ``w >= 0``.

    t: (B, T, 3) camera centres, q: (B, T, 4) camera-to-world quaternions, edges: (E, 2)
    shared by the batch, or (B, E, 2) per sample (MV-GNN's pooled graphs).
    ``t_ij = R_i^T (t_j - t_i)`` is frame j's centre in camera i, ``q_ij = q_i^* q_j``.
    """
    t, q = torch.as_tensor(t), torch.as_tensor(q)
    edges = torch.as_tensor(edges, dtype=torch.long)
    if t.dim() != 3 or q.dim() != 3:
        raise ValueError(f"t, q must have shapes (B, T, 3), (B, T, 4), got {tuple(t.shape)}, {tuple(q.shape)}")
    if edges.shape[-1:] != (2,) or edges.dim() not in (2, 3) or (edges.dim() == 3 and edges.shape[0] != t.shape[0]):
        raise ValueError(f"edges must have shape (E, 2) or ({t.shape[0]}, E, 2), got {tuple(edges.shape)}")
    b = torch.arange(t.shape[0], device=t.device)[:, None]  # (B, 1): broadcasts with (E,) and (B, E)
    i, j = edges[..., 0], edges[..., 1]
    qi_conj = quat_conj(q[b, i])
    t_ij = quat_rotate(qi_conj / q[b, i].norm(dim=-1, keepdim=True).clamp_min(1e-12), t[b, j] - t[b, i])
    q_ij = quat_mul(qi_conj, q[b, j])
    return t_ij, quat_normalize(q_ij)


def graph_loss(pred: dict, target: dict, edges, abs_loss: Callable, rel_loss: Callable | None = None) -> torch.Tensor:
    """Graph loss of MV-GNN (Xue et al. 2020): ``1/|V| sum_i d(p_i) + 1/|E| sum_(i,j) d(w_ij)``.

    pred, target: ``{"t": (B, N, 3), "q": (B, N, 4)}``; edges (E, 2) node pairs, or (B, E, 2)
    per sample (the edges MV-GNN keeps after its last pooling); ``abs_loss``
    and ``rel_loss`` (default: ``abs_loss``) are losses on pose dicts, e.g.
    :class:`HomoscedasticLoss` with ``rotation="l1_log"`` (the d of the paper). The relative
    poses ``w_ij`` are :func:`relative_poses` of the predicted and of the true poses.
    Both losses average over their inputs, which gives the ``1/|V|`` and ``1/|E|`` of the paper.
    A predicted ``log_q`` (B, N, 3) goes to the absolute term (see :class:`HomoscedasticLoss`).
    """
    t_hat, q_hat, t, q = _pair(pred, target)
    if t_hat.dim() != 3:
        raise ValueError(f"graph/sequence losses need (B, N, 3) poses, got {tuple(t_hat.shape)}")
    rel_loss = abs_loss if rel_loss is None else rel_loss
    node_pred = {"t": t_hat, "q": q_hat, **({"log_q": pred["log_q"]} if "log_q" in pred else {})}
    loss = abs_loss(node_pred, {"t": t, "q": q})
    edges = torch.as_tensor(edges, dtype=torch.long)
    if edges.numel() == 0:
        return loss
    tr_hat, qr_hat = relative_poses(t_hat, q_hat, edges)
    tr, qr = relative_poses(t, q, edges)
    return loss + rel_loss({"t": tr_hat, "q": qr_hat}, {"t": tr, "q": qr})


def sequence_loss(pred: dict, target: dict, abs_loss: Callable, rel_loss: Callable | None = None,
                  pairs: str = "consecutive") -> torch.Tensor:
    """Sequence loss of MapNet / Eq. (6) of TransAPR: absolute loss on every frame + relative-pose loss.

    ``pairs="consecutive"`` uses the pairs (i, i+1) (MapNet), ``"all"`` every ordered pair
    i != j (Eq. (6) of TransAPR). pred, target: ``{"t": (B, T, 3), "q": (B, T, 4)}``.
    Terms are means over frames and pairs (MapNet's convention), not sums.
    """
    T = _get(pred, "t", "pred", 3).shape[-2]
    if pairs == "consecutive":
        edges = consecutive_edges(T)
    elif pairs == "all":
        edges = all_pairs_edges(T)
    else:
        raise ValueError(f"pairs must be 'consecutive' or 'all', got {pairs!r}")
    return graph_loss(pred, target, edges, abs_loss, rel_loss)


class SequenceLoss(nn.Module):
    """Eq. (6)-(7) of TransAPR as a module: learned (beta, gamma) shared by the absolute and
    relative terms (``shared=True``, TransAPR) or separate pairs for each (``shared=False``,
    MapNet's s_x, s_q, s_rx, s_rq). Rotation term: L1 on log-quaternions by default.
    """

    def __init__(self, s_t: float = 0.0, s_q: float = -3.0, rotation: str = "l1_log",
                 pairs: str = "consecutive", shared: bool = True, reduction: str = "mean"):
        super().__init__()
        self.pairs = pairs
        self.abs_loss = HomoscedasticLoss(s_t, s_q, rotation, reduction)
        self.rel_loss = self.abs_loss if shared else HomoscedasticLoss(s_t, s_q, rotation, reduction)

    @property
    def s_t(self):
        return self.abs_loss.s_t

    @property
    def s_q(self):
        return self.abs_loss.s_q

    def forward(self, pred: dict, target: dict) -> torch.Tensor:
        return sequence_loss(pred, target, self.abs_loss, self.rel_loss, self.pairs)
