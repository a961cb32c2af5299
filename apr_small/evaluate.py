"""Evaluating pose regressors: per-frame errors, medians, accuracies, run records and plots.

Errors follow the course conventions: translation error ``||t_hat - t||_2`` in metres,
rotation error ``2 acos(|<q_hat, q>|)`` in degrees (:mod:`apr_small.geometry`).
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from .geometry import rotation_error_deg, translation_error
from .results import save_result

__all__ = ["THRESHOLDS", "predict", "pose_metrics", "evaluate", "record_run", "plot_error_cdf", "plot_trajectories"]

#: accuracy thresholds ``name: (metres, degrees)``: a frame counts when both errors are below
THRESHOLDS = {"acc_5cm_5deg": (0.05, 5.0), "acc_25cm_10deg": (0.25, 10.0), "acc_2m_5deg": (2.0, 5.0)}


def _to(batch, device):
    if torch.is_tensor(batch):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch


@torch.no_grad()
def predict(model: nn.Module | Callable, dataset: Dataset, batch_size: int = 64, device="cpu",
            input_fn: Callable | None = None) -> dict:
    """Run ``model`` (in eval mode) over ``dataset``; return ``t_pred`` (N, 3), ``q_pred`` (N, 4),
    ``t_true``, ``q_true`` (float64 CPU tensors). Sequence outputs (B, T, .) are flattened to N = B T."""
    input_fn = input_fn or (lambda b: b["image"])
    was_training = getattr(model, "training", False)
    if isinstance(model, nn.Module):
        model.eval()
    out = {"t_pred": [], "q_pred": [], "t_true": [], "q_true": []}
    try:
        for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
            batch = _to(batch, device)
            pred = model(input_fn(batch))
            out["t_pred"].append(pred["t"].reshape(-1, 3).double().cpu())
            out["q_pred"].append(pred["q"].reshape(-1, 4).double().cpu())
            out["t_true"].append(batch["t"].reshape(-1, 3).double().cpu())
            out["q_true"].append(batch["q"].reshape(-1, 4).double().cpu())
    finally:
        if isinstance(model, nn.Module) and was_training:
            model.train()
    if not out["t_pred"]:
        raise ValueError("predict: the data set is empty")
    return {k: torch.cat(v) for k, v in out.items()}


def pose_metrics(t_pred, q_pred, t_true, q_true, thresholds: Mapping[str, tuple[float, float]] | None = None) -> dict:
    """Metrics of predicted poses against the truth (all (N, 3) / (N, 4)).

    Returns ``median_t_m, median_r_deg, mean_t_m, mean_r_deg``, one accuracy per threshold
    (fraction of frames within both limits, default :data:`THRESHOLDS`), ``n``, the per-frame
    errors ``t_err_m``, ``r_err_deg`` (lists) and the predictions ``t_pred``, ``q_pred`` (lists).
    """
    t_pred, q_pred = torch.as_tensor(t_pred, dtype=torch.float64), torch.as_tensor(q_pred, dtype=torch.float64)
    t_true, q_true = torch.as_tensor(t_true, dtype=torch.float64), torch.as_tensor(q_true, dtype=torch.float64)
    if t_pred.shape != t_true.shape or q_pred.shape != q_true.shape or t_pred.shape[0] != q_pred.shape[0]:
        raise ValueError(f"shape mismatch: t {tuple(t_pred.shape)} vs {tuple(t_true.shape)}, "
                         f"q {tuple(q_pred.shape)} vs {tuple(q_true.shape)}")
    te = translation_error(t_pred, t_true)
    re = rotation_error_deg(q_pred, q_true)
    m = {
        "median_t_m": float(te.quantile(0.5)),
        "median_r_deg": float(re.quantile(0.5)),
        "mean_t_m": float(te.mean()),
        "mean_r_deg": float(re.mean()),
        "n": int(te.numel()),
    }
    for name, (dt, dr) in (THRESHOLDS if thresholds is None else thresholds).items():
        m[name] = float(((te < dt) & (re < dr)).double().mean())
    m["t_err_m"] = te.tolist()
    m["r_err_deg"] = re.tolist()
    m["t_pred"] = t_pred.tolist()
    m["q_pred"] = q_pred.tolist()
    return m


def evaluate(model: nn.Module | Callable, dataset: Dataset, batch_size: int = 64, device="cpu",
             input_fn: Callable | None = None, thresholds: Mapping[str, tuple[float, float]] | None = None) -> dict:
    """Evaluate ``model`` on ``dataset``: :func:`pose_metrics` of :func:`predict` (medians are the
    exact sample medians; with an even count, the mean of the two middle values)."""
    p = predict(model, dataset, batch_size=batch_size, device=device, input_fn=input_fn)
    return pose_metrics(p["t_pred"], p["q_pred"], p["t_true"], p["q_true"], thresholds)


def _round(value, digits: int):
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, dict):
        return {k: _round(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_round(v, digits) for v in value]
    if torch.is_tensor(value) or isinstance(value, np.ndarray):
        return _round(value.tolist(), digits)
    return value


def record_run(name: str, metrics: dict, config: dict | None = None, history=None,
               keep_predictions: bool = False, digits: int = 6):
    """Save a run's metrics as compact JSON, ``<results_dir>/<name>.json`` (:func:`apr_small.results.save_result`).

    Per-frame errors are kept; the predictions ``t_pred``/``q_pred`` only with
    ``keep_predictions=True``; floats are rounded to ``digits`` significant digits.
    ``history`` (a :class:`apr_small.train.History` or a dict) is stored as ``metrics["history"]``.
    A NaN or infinite metric is saved as JSON ``null`` (and reads back as ``None``): JSON has
    no NaN, and the string ``"nan"`` that was written before read back as text, which
    compares and sorts silently wrong. Returns the path written.
    """
    m = dict(metrics)
    if not keep_predictions:
        m.pop("t_pred", None)
        m.pop("q_pred", None)
    if history is not None:
        m["history"] = history.as_dict() if hasattr(history, "as_dict") else dict(history)
    return save_result(name, _round(m, digits), _round(dict(config or {}), digits))


# ----------------------------------------------------------------------------- plots


def plot_error_cdf(ax, errors: Mapping[str, Sequence[float]], xlabel: str = "translation error [m]",
                   max_x: float | None = None, log: bool = False):
    """Cumulative distribution of per-frame errors, one curve per ``{label: errors}``.

    The y axis is the fraction of frames with an error at most x; the median is marked.
    """
    for label, e in errors.items():
        e = np.sort(np.asarray(e, dtype=float))
        if e.size == 0:
            continue
        y = np.arange(1, e.size + 1) / e.size
        (line,) = ax.step(e, y, where="post", label=f"{label} (median {np.median(e):.3g})")
        ax.plot([np.median(e)], [0.5], "o", color=line.get_color(), ms=4)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of frames")
    ax.set_ylim(0, 1.02)
    if log:
        ax.set_xscale("log")
    elif max_x is not None:
        ax.set_xlim(0, max_x)
    else:
        ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return ax


def plot_trajectories(ax, T_true, t_pred=None, axes: tuple[int, int] | None = None, every: int = 1,
                      labels: tuple[str, str] = ("ground truth", "predicted"), connect: bool = True):
    """Ground-truth camera path and predicted positions.

    T_true: (N, 4, 4) camera-to-world poses (or (N, 3) centres); t_pred: (N, 3) or None.
    On a 3D axes (``apr_small.plotting.axes3d()``) it plots in 3D; otherwise a top view on the
    two world axes ``axes`` (default: the two of largest spread of the true centres), with a
    thin line from each true position to its prediction.
    """
    T_true = np.asarray(torch.as_tensor(T_true, dtype=torch.float64))
    c = T_true[:, :3, 3] if T_true.ndim == 3 else T_true
    p = None if t_pred is None else np.asarray(torch.as_tensor(t_pred, dtype=torch.float64))
    if p is not None and p.shape != c.shape:
        raise ValueError(f"t_pred must have shape {c.shape}, got {p.shape}")
    sel = slice(None, None, max(1, every))
    if hasattr(ax, "zaxis"):
        ax.plot(*c.T, "-", color="k", lw=1, label=labels[0])
        if p is not None:
            ax.scatter(*p[sel].T, s=6, color="tab:red", label=labels[1])
        ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
        ax.legend(fontsize="small")
        return ax
    if axes is None:
        axes = tuple(sorted(np.argsort(c.std(0))[::-1][:2].tolist()))
    i, j = axes
    ax.plot(c[:, i], c[:, j], "-" if connect else ".", color="k", lw=1, label=labels[0])
    if p is not None:
        for a, b in zip(c[sel], p[sel]):
            ax.plot([a[i], b[i]], [a[j], b[j]], "-", color="tab:red", lw=0.4, alpha=0.5)
        ax.scatter(p[sel, i], p[sel, j], s=6, color="tab:red", label=labels[1], zorder=3)
    ax.set_xlabel(f"{'xyz'[i]} [m]")
    ax.set_ylabel(f"{'xyz'[j]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize="small")
    return ax
