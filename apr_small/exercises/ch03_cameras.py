"""Checkers for the exercises of chapter 3 (cameras and rendering).

Expected answers come from :mod:`apr_small.camera` (``project``, ``backproject``,
``scale_intrinsics``, ``pixel_rays``); the ray-plane checker tests the defining property
(the hit lies on the plane) instead.
"""

from __future__ import annotations

import torch

from ..camera import backproject, pixel_rays, project, scale_intrinsics
from ..geometry import pose_matrix, random_quat
from . import assert_close, checker, output_tensor as _output

CHAPTER = "03_cameras_and_rendering"


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[52.0, 0.0, 31.5], [0.0, 50.0, 24.25], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T_wc = pose_matrix(torch.randn(3, generator=g, dtype=torch.float64),
                       random_quat(1, generator=g, dtype=torch.float64)[0])
    Xc = torch.randn(10, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)
    Xw = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    return K, T_wc, Xc, Xw


@checker(chapter=CHAPTER, exercise="ex-03-project", number="3.1", function="project_point(K, T_wc, X_world)")
def check_project_point(fn):
    """Project world points with ``K`` and a camera-to-world pose."""
    K, T_wc, _, Xw = _inputs(0)
    uv, _ = project(K, T_wc, Xw)
    got = _output(fn(K, T_wc, Xw), tuple(uv.shape), "project_point(K, T_wc, X_world)")
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    wrong = (Xw @ R.T + t) @ K.T                # T_wc used as if it were world-to-camera
    if torch.allclose(got, wrong[:, :2] / wrong[:, 2:], atol=1e-6):
        raise AssertionError("T_wc maps camera to world: a world point goes to the camera frame "
                             "with the inverse, R^T (X - t), not R X + t")
    assert_close(got, uv, "project_point(K, T_wc, X_world)", atol=1e-6)


@checker(chapter=CHAPTER, exercise="ex-03-backproject", number="3.2", function="backproject_mine(K, uv, depth)")
def check_backproject(fn):
    """Back-project pixels with their z-depth into the camera frame."""
    K, T_wc, Xc, Xw = _inputs(1)
    uv, z = project(K, T_wc, Xw)
    assert_close(fn(K, uv, z), backproject(K, uv, z), "backproject(K, uv, depth)", atol=1e-6)


@checker(chapter=CHAPTER, exercise="ex-03-scale", number="3.3", function="scale_K(K, old_hw, new_hw)")
def check_scale_intrinsics(fn):
    """Update ``K`` when the image is resized (non-uniformly)."""
    K, *_ = _inputs(2)
    for old, new in (((48, 64), (24, 32)), ((480, 640), (64, 64)), ((30, 40), (90, 100))):
        assert_close(fn(K, old, new), scale_intrinsics(K, old, new), f"scale_intrinsics(K, {old}, {new})")


@checker(chapter=CHAPTER, exercise="ex-03-ray", number="3.4", function="pixel_ray(K, T_wc, row, col)")
def check_pixel_ray(fn):
    """The world-frame ray through a pixel centre (centre of pixel (0, 0) at (0.5, 0.5))."""
    K, T_wc, *_ = _inputs(3)
    _, dirs = pixel_rays(K, 48, 64, T_wc)
    for row, col in ((0, 0), (10, 40), (47, 63)):
        assert_close(fn(K, T_wc, row, col), dirs[row, col], f"pixel_ray(K, T_wc, {row}, {col})", atol=1e-6)


@checker(chapter=CHAPTER, exercise="ex-03-ray-plane", number="3.5", function="ray_plane(o, d, p0, n)")
def check_ray_plane(fn):
    """Ray-plane intersection, the heart of the renderer."""
    g = torch.Generator().manual_seed(4)
    o = torch.randn(20, 3, generator=g, dtype=torch.float64)
    d = torch.randn(20, 3, generator=g, dtype=torch.float64)
    p0 = torch.tensor([0.5, -0.2, 3.0], dtype=torch.float64)
    n = torch.tensor([0.1, 0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    s = _output(fn(o, d, p0, n), (20,), "ray_plane(o, d, p0, n)")
    # o + s d lies on the plane for exactly one s (no ray here is parallel to it)
    X = o + s[:, None] * d
    assert_close((X - p0) @ n, torch.zeros(20, dtype=torch.float64),
                 "signed distance of the points o + s d to the plane (should be 0)", atol=1e-6)
