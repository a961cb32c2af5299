"""Evaluating pose regressors: per-frame errors, medians and accuracies (metrics only).

Recording a run is :func:`apr_small.course.results.record_run`; the plots of errors and
trajectories are in :mod:`apr_small.plotting`.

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

__all__ = ["THRESHOLDS", "predict", "pose_metrics", "evaluate"]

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
