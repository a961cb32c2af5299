"""Checkers for the code exercises of chapter 2 (rigid motions, SE(3), camera poses).

Expected answers are computed independently of ``apr_small.geometry``: with
``numpy.linalg.inv`` and ``scipy.spatial.transform.Rotation`` (scalar-last quaternions).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from . import assert_close, checker, output_tensor as _output

__all__ = ["check_pose_inverse", "check_relative_pose", "check_cambridge_to_T_wc", "check_camera_centre"]

CHAPTER = "02_rigid_motions"


def _seeded_poses(n: int, seed: int) -> torch.Tensor:
    """``n`` random rigid transforms (n, 4, 4), float64, translations of a few metres."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    T[:, :3, 3] = rng.normal(scale=3.0, size=(n, 3))
    return torch.from_numpy(T)


# ----------------------------------------------------------------------------- checkers


@checker(chapter=CHAPTER, exercise="ex-02-pose-inverse", number="2.1", function="pose_inverse_mine(T)")
def check_pose_inverse(fn):
    """``fn(T)`` (B, 4, 4) -> the inverse rigid transforms (B, 4, 4)."""
    T = _seeded_poses(32, 11)
    expected = torch.from_numpy(np.linalg.inv(T.numpy()))
    out = _output(fn(T), (32, 4, 4), "pose_inverse(T)")
    R_t = T[:, :3, :3].transpose(-1, -2)
    if torch.allclose(out[:, :3, :3], T[:, :3, :3], atol=1e-9):
        raise AssertionError("the rotation block of the inverse is R^T (the inverse rotation); you kept R")
    if torch.allclose(out[:, :3, 3], -T[:, :3, 3], atol=1e-6):
        raise AssertionError("the translation of the inverse is -R^T t, not -t")
    if torch.allclose(out[:, :3, :3], R_t, atol=1e-9) and torch.allclose(out[:, :3, 3], T[:, :3, 3], atol=1e-9):
        raise AssertionError("you transposed the rotation but kept t: the translation is -R^T t")
    assert_close(out, expected, "pose_inverse(T) vs numpy.linalg.inv", atol=1e-9)


@checker(chapter=CHAPTER, exercise="ex-02-relative-pose", number="2.2", function="relative_pose_mine(T_i, T_j)")
def check_relative_pose(fn):
    """``fn(T_i, T_j)`` (B, 4, 4) -> the pose of camera j in camera i, inv(T_i) T_j."""
    T_i, T_j = _seeded_poses(32, 12), _seeded_poses(32, 13)
    inv = np.linalg.inv
    expected = torch.from_numpy(inv(T_i.numpy()) @ T_j.numpy())
    out = _output(fn(T_i, T_j), (32, 4, 4), "relative_pose(T_i, T_j)")
    if torch.allclose(out, torch.from_numpy(inv(T_j.numpy()) @ T_i.numpy()), atol=1e-9):
        raise AssertionError("you returned inv(T_j) T_i, the pose of camera i in camera j: swap them")
    if torch.allclose(out, torch.from_numpy(T_j.numpy() @ inv(T_i.numpy())), atol=1e-9):
        raise AssertionError("you returned T_j inv(T_i): the order of the product matters")
    assert_close(out, expected, "relative_pose(T_i, T_j)", atol=1e-9)
    eye = torch.eye(4, dtype=torch.float64).expand(32, 4, 4)
    assert_close(_output(fn(T_i, T_i), (32, 4, 4), "relative_pose(T_i, T_i)"), eye,
                 "relative_pose(T_i, T_i) (must be the identity)", atol=1e-9)


@checker(chapter=CHAPTER, exercise="ex-02-cambridge", number="2.3", function="cambridge_to_T_wc(c, q_cw)")
def check_cambridge_to_T_wc(fn):
    """``fn(c, q_cw)``, centre (3,) and world-to-camera wxyz quaternion (4,) -> T_wc (4, 4)."""
    rng = np.random.default_rng(14)
    for k in range(8):
        c = rng.normal(scale=20.0, size=3)
        r_cw = Rotation.random(random_state=rng)
        xyzw = r_cw.as_quat()
        q_cw = np.r_[xyzw[3], xyzw[:3]] * (-1.0 if k % 2 else 1.0)  # both signs occur in real files
        expected = np.eye(4)
        expected[:3, :3] = r_cw.inv().as_matrix()
        expected[:3, 3] = c
        c_t, q_t = torch.from_numpy(c), torch.from_numpy(q_cw)
        out = _output(fn(c_t, q_t), (4, 4), f"cambridge_to_T_wc(c, q_cw) for line {k}")
        if np.allclose(out[:3, :3].numpy(), r_cw.as_matrix(), atol=1e-9):
            raise AssertionError("the rotation block is R(q_cw), world-to-camera; T_wc needs its transpose")
        if np.allclose(out[:3, 3].numpy(), -r_cw.inv().apply(c), atol=1e-6):
            raise AssertionError("XYZ in a Cambridge file is already the camera centre: use it as t directly")
        assert_close(out, torch.from_numpy(expected), f"cambridge_to_T_wc(c, q_cw) for line {k}", atol=1e-9)


@checker(chapter=CHAPTER, exercise="ex-02-camera-centre", number="2.4", function="camera_centre(T_cw)")
def check_camera_centre(fn):
    """``fn(T_cw)`` (B, 4, 4), world-to-camera -> camera centres in the world (B, 3)."""
    T_cw = _seeded_poses(32, 15)
    expected = torch.from_numpy(np.linalg.inv(T_cw.numpy())[:, :3, 3].copy())
    out = _output(fn(T_cw), (32, 3), "camera_centre(T_cw)")
    if torch.allclose(out, T_cw[:, :3, 3], atol=1e-9):
        raise AssertionError("the translation column of T_cw is not the centre: it is -R c")
    if torch.allclose(out, -T_cw[:, :3, 3], atol=1e-9):
        raise AssertionError("-t is not the centre: rotate it back, c = -R^T t")
    assert_close(out, expected, "camera_centre(T_cw)", atol=1e-9)
