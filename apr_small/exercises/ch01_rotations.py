"""Checkers for the code exercises of chapter 1 (rotations and quaternions).

Every checker builds seeded inputs and computes its expected answer with
``scipy.spatial.transform.Rotation`` (which stores quaternions scalar *last*,
``(x, y, z, w)``), independently of ``apr_small.geometry``, and compares.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from . import assert_close, checker, name_the_slip, output_tensor as _output

__all__ = ["check_quat_mul", "check_quat_to_matrix", "check_rotation_error_deg", "check_quat_log"]

CHAPTER = "01_rotations"


# ----------------------------------------------------------------------------- helpers


def _seeded_quats(n: int, seed: int) -> torch.Tensor:
    """``n`` random unit quaternions (n, 4), wxyz, float64, with both signs of ``w``."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def _to_scipy(q: torch.Tensor) -> Rotation:
    """scipy rotations from wxyz quaternions (n, 4)."""
    return Rotation.from_quat(q.numpy()[:, [1, 2, 3, 0]])


def _from_scipy(r: Rotation) -> torch.Tensor:
    """wxyz quaternions (n, 4) of scipy rotations."""
    return torch.from_numpy(r.as_quat()[:, [3, 0, 1, 2]].copy())


def _align_sign(actual: torch.Tensor, expected: torch.Tensor) -> torch.Tensor:
    """Flip each quaternion of ``actual`` to the hemisphere of ``expected`` (q and -q are one rotation)."""
    sign = torch.where((actual * expected).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(actual.dtype)
    return actual * sign


# ----------------------------------------------------------------------------- checkers


@checker(chapter=CHAPTER, exercise="ex-01-hamilton", number="1.1", function="quat_mul_mine(p, q)")
def check_quat_mul(fn):
    """The Hamilton product ``fn(p, q)`` of wxyz quaternions (B, 4) -> (B, 4)."""
    p, q = _seeded_quats(64, 1), _seeded_quats(64, 2)
    # scipy: r1 * r2 applies r2 first; its composition is the plain quaternion product
    # (no sign fixing), so this is the Hamilton product p ⊗ q with its own sign
    exact = _from_scipy(_to_scipy(p) * _to_scipy(q))
    out = _output(fn(p, q), (64, 4), "quat_mul(p, q)")
    conj = torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=p.dtype)
    slips = {"this is q ⊗ p, the product in the other order: the Hamilton product does not commute "
             "(p ⊗ q applies q first, then p)": _from_scipy(_to_scipy(q) * _to_scipy(p)),
             "this is p* ⊗ q, with p conjugated (the inverse of p): check the signs of p's vector part":
                 _from_scipy(_to_scipy(p * conj) * _to_scipy(q)),
             "this is p ⊗ q*, with q conjugated (the inverse of q): check the signs of q's vector part":
                 _from_scipy(_to_scipy(p) * _to_scipy(q * conj))}
    name_the_slip(_align_sign(out, exact), {k: _align_sign(v, exact) for k, v in slips.items()},
                  "quat_mul(p, q)", atol=1e-9)
    # compare up to the sign q ~ -q first ...
    assert_close(_align_sign(out, exact), exact, "quat_mul(p, q) (up to sign)", atol=1e-9)
    # ... then exactly: the Hamilton product of unit quaternions has one definite sign.
    # (the plain product, or the same flipped to w >= 0 as apr_small.geometry.quat_mul does)
    canonical = exact * torch.where(exact[:, :1] < 0, -1.0, 1.0).to(exact.dtype)
    if not (torch.allclose(out, exact, atol=1e-9) or torch.allclose(out, canonical, atol=1e-9)):
        raise AssertionError("quat_mul(p, q) is the right rotation but its sign is flipped for some "
                             "entries: return the plain Hamilton product (or flip all to w >= 0)")
    e = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    out = _output(fn(e, q[:1]), (1, 4), "quat_mul(identity, q)")
    assert_close(_align_sign(out, q[:1]), q[:1], "quat_mul(identity, q)")


@checker(chapter=CHAPTER, exercise="ex-01-quat-to-matrix", number="1.2", function="quat_to_matrix_mine(q)")
def check_quat_to_matrix(fn):
    """Rotation matrix ``fn(q)`` (B, 3, 3) of unit wxyz quaternions (B, 4)."""
    q = _seeded_quats(64, 3)
    expected = torch.from_numpy(_to_scipy(q).as_matrix())
    out = _output(fn(q), (64, 3, 3), "quat_to_matrix(q)")
    if torch.allclose(out, expected.transpose(-1, -2), atol=1e-9):
        raise AssertionError("quat_to_matrix(q) returns the transpose (the inverse rotation) of R(q)")
    assert_close(out, expected, "quat_to_matrix(q)", atol=1e-9)
    assert_close(_output(fn(-q), (64, 3, 3), "quat_to_matrix(-q)"), expected,
                 "quat_to_matrix(-q) (q and -q are the same rotation)", atol=1e-9)


@checker(chapter=CHAPTER, exercise="ex-01-rotation-error", number="1.3",
         function="rotation_error_mine(q_hat, q)")
def check_rotation_error_deg(fn):
    """Rotation error ``fn(q_hat, q)`` in degrees (B,) between (B, 4) quaternions."""
    q = _seeded_quats(48, 4)
    g = torch.Generator().manual_seed(5)
    # q_hat: q perturbed by rotations of known angles, some by almost 180 degrees.
    angles = torch.cat([torch.rand(40, generator=g, dtype=torch.float64) * math.pi,
                        torch.tensor([0.0, 1e-3, math.pi - 1e-3, math.pi], dtype=torch.float64),
                        torch.rand(4, generator=g, dtype=torch.float64)])
    axes = torch.randn(48, 3, generator=g, dtype=torch.float64)
    rotvec = axes / axes.norm(dim=-1, keepdim=True) * angles[:, None]
    q_hat = _from_scipy(_to_scipy(q) * Rotation.from_rotvec(rotvec.numpy()))
    q_hat[-4:] = q[-4:]            # exactly equal: <q_hat, q> may round to just above 1
    q_hat[::3] = -q_hat[::3]       # the other sign: same rotations
    expected = torch.from_numpy(np.degrees((_to_scipy(q_hat).inv() * _to_scipy(q)).magnitude()))
    out = _output(fn(q_hat, q), (48,), "rotation_error_deg(q_hat, q)")
    flipped = torch.zeros(48, dtype=torch.bool)
    flipped[::3] = True
    if bool(((out - (360.0 - expected)).abs() < 1e-3)[flipped & (expected > 1.0)].all()):
        raise AssertionError("for q_hat = -q (the same rotation) you report about 360 degrees: "
                             "use the absolute value |<q_hat, q>|")
    if torch.allclose(out, expected / 2.0, atol=1e-4):
        raise AssertionError("the error is half the rotation angle: it is 2 acos|<q_hat, q>|")
    name_the_slip(out, {"the error is in radians: the exercise asks for degrees (torch.rad2deg)":
                        torch.deg2rad(expected),
                        "the error is half the angle, in radians: it is 2 acos|<q_hat, q>|, in degrees":
                        torch.deg2rad(expected) / 2.0}, "rotation_error_deg(q_hat, q)", atol=1e-6)
    assert_close(out, expected, "rotation_error_deg(q_hat, q) in degrees", atol=1e-4, rtol=1e-6)
    q_scaled = 3.0 * q
    assert_close(_output(fn(q_hat, q_scaled), (48,), "rotation_error_deg(q_hat, 3 q)"), expected,
                 "rotation_error_deg(q_hat, 3 q) (normalise the quaternions first)", atol=1e-4, rtol=1e-6)


@checker(chapter=CHAPTER, exercise="ex-01-quat-log", number="1.4", function="quat_log_mine(q)")
def check_quat_log(fn):
    """The MapNet log-quaternion ``fn(q)`` (B, 3) of unit wxyz quaternions (B, 4), w >= 0."""
    q = _seeded_quats(64, 6)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0).to(q.dtype)  # canonical w >= 0
    q[0] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # the identity: v = 0
    # for w >= 0 the rotation angle is in [0, pi] and log q is half of scipy's rotation vector
    expected = torch.from_numpy(_to_scipy(q).as_rotvec() / 2.0)
    out = _output(fn(q), (64, 3), "quat_log(q)")
    if torch.allclose(out[1:], 2.0 * expected[1:], atol=1e-6):
        raise AssertionError("quat_log(q) returns the rotation vector (axis * angle): "
                             "log q is half of it, arccos(w) v / ||v||")
    assert_close(out, expected, "quat_log(q)", atol=1e-7)
