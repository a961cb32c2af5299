"""Matplotlib helpers shared by the chapters: coordinate frames, camera frustums, trajectories,
error CDFs.

All poses are camera-to-world ``T_wc`` (4x4); the camera looks along its +z axis,
x right, y down (OpenCV).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from .geometry import as_tensor


def _np(x) -> np.ndarray:
    return as_tensor(x).detach().cpu().double().numpy()


def axes3d(ax=None, figsize=(5, 5)):
    """A 3D matplotlib axis (created if ``ax`` is None)."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig = plt.figure(figsize=figsize)
        ax = fig.add_subplot(projection="3d")
    return ax


def set_equal_3d(ax, points=None, margin: float = 0.1) -> None:
    """Give a 3D axis equal scale on x, y, z around ``points`` (N, 3) or its current limits."""
    if points is None:
        lims = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    else:
        p = np.asarray(points).reshape(-1, 3)
        lims = np.stack([p.min(0), p.max(0)], axis=1)
    centre = lims.mean(axis=1)
    radius = (lims[:, 1] - lims[:, 0]).max() / 2 * (1 + margin) + 1e-9
    ax.set_xlim3d(centre[0] - radius, centre[0] + radius)
    ax.set_ylim3d(centre[1] - radius, centre[1] + radius)
    ax.set_zlim3d(centre[2] - radius, centre[2] + radius)
    ax.set_box_aspect((1, 1, 1))


def plot_frame(ax, T, length: float = 1.0, label: str | None = None, alpha: float = 1.0, lw: float = 2.0):
    """Draw the x (red), y (green), z (blue) axes of the frame ``T`` (4, 4) on a 3D axis."""
    T = _np(T)
    o = T[:3, 3]
    for k, c in enumerate(("tab:red", "tab:green", "tab:blue")):
        e = o + length * T[:3, k]
        ax.plot(*zip(o, e), color=c, alpha=alpha, lw=lw)
    if label:
        ax.text(*o, f" {label}", fontsize=9)
    return ax


def frustum_points(K=None, image_size=(48, 64), depth: float = 0.3) -> np.ndarray:
    """Camera-frame points (5, 3) of a frustum: the centre and the four image corners at ``depth``.

    ``K`` (3, 3) defaults to a 60 degree horizontal field of view; ``image_size`` is (H, W).
    """
    h, w = image_size
    if K is None:
        f = 0.5 * w / np.tan(np.radians(30.0))
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    Kinv = np.linalg.inv(_np(K))
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=float)
    rays = corners @ Kinv.T
    return np.vstack([np.zeros(3), rays / rays[:, 2:3] * depth])


def plot_frustum(ax, T_wc, K=None, image_size=(48, 64), depth: float = 0.3, color="tab:blue",
                 alpha: float = 0.8, lw: float = 1.0):
    """Draw a camera frustum at pose ``T_wc`` (4, 4); the top edge is drawn thicker (image 'up')."""
    T = _np(T_wc)
    P = frustum_points(K, image_size, depth) @ T[:3, :3].T + T[:3, 3]
    c = P[0]
    for k in range(1, 5):
        ax.plot(*zip(c, P[k]), color=color, alpha=alpha, lw=lw)
    for a, b in ((1, 2), (2, 3), (3, 4), (4, 1)):
        ax.plot(*zip(P[a], P[b]), color=color, alpha=alpha, lw=lw * (2.5 if (a, b) == (1, 2) else 1))
    return ax


def plot_trajectory(ax, T_wc, every: int = 10, depth: float = 0.2, color="tab:blue", label=None,
                    K=None, image_size=(48, 64), lw: float = 1.5):
    """Draw the camera centres of ``T_wc`` (N, 4, 4) as a line and every ``every``-th frustum."""
    T = _np(T_wc)
    centres = T[:, :3, 3]
    ax.plot(centres[:, 0], centres[:, 1], centres[:, 2], color=color, lw=lw, label=label)
    if every:
        for Ti in T[::every]:
            plot_frustum(ax, Ti, K=K, image_size=image_size, depth=depth, color=color, alpha=0.6, lw=0.8)
    return ax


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
