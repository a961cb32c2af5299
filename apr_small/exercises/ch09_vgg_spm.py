"""Checkers for chapter 9: VGG-16 with channel attention and a scale pyramid module."""

from __future__ import annotations

import math

import numpy as np
import torch

from . import assert_close, checker, output_tensor

CHAPTER = "09_vgg_attention_spm"


# --------------------------------------------------------------------------- attention switched off


@checker(chapter=CHAPTER, exercise="ex-09-alpha", number="9.1", function="attention_off(model)")
def check_attention_off(fn):
    """A copy of a VGG-CA-SPM whose channel attention adds nothing (alpha = 0, paper Eq. 2); the model is kept.

    Compared with the same network without its attention module (``attention = None``):
    with ``alpha = 0``, Eq. (2) gives ``C_final = F``.
    """
    import copy

    from ..models import build_model
    from .ch08_canet import switched_off_prediction

    torch.manual_seed(9)
    model = build_model("vgg_ca_spm", "tiny").eval()
    with torch.no_grad():                       # a "trained" alpha: the attention changes the features
        model.attention.alpha.weight.normal_(0.0, 0.5)
        model.attention.alpha.bias.normal_(0.0, 0.5)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(9))
    without = copy.deepcopy(model)
    without.attention = None
    weight_only = copy.deepcopy(model)
    with torch.no_grad():
        expected = without(x)
        weight_only.attention.alpha.weight.zero_()
        bias_left = weight_only(x)
    got = switched_off_prediction(fn, model, "attention_off", x, "channel attention (alpha)")
    if torch.allclose(got["t"], bias_left["t"], atol=1e-6):
        raise AssertionError("alpha is a 1x1 convolution with a bias: zero its bias too, or Eq. 2 still adds it")
    for key in ("t", "q"):
        assert_close(got[key], expected[key], f"prediction '{key}' with the channel attention switched off",
                     atol=1e-5)


# --------------------------------------------------------------------------- receptive field

# Receptive fields worked out by hand (a 3x3 kernel of dilation r on a map of stride s adds
# 2 r s input pixels) and stored: on VGG-16's conv4_3, and two small stacks.
_SPM_BRANCH_RF = {1: 108, 2: 124, 4: 156, 8: 220, 12: 284}
_OTHER_RF = {(5, 1, 2): 9, (1, 4, 3): 25}


@checker(chapter=CHAPTER, exercise="ex-09-rf", number="9.2",
         function="spm_branch_rf(rf_in, stride_in, rate)")
def check_spm_branch_receptive_field(fn):
    """Receptive field of each SPM branch on top of VGG-16's conv4_3 (rf 92, stride 8)."""
    rf, stride = 92, 8   # VGG-16 after conv4_3: ten 3x3 convolutions and three 2x2 pools
    for rate, expected in _SPM_BRANCH_RF.items():
        assert_close(fn(rf, stride, rate), float(expected),
                     f"receptive field of the rate-{rate} branch on conv4_3 (rf {rf}, stride {stride})",
                     atol=0, rtol=0)
    for (rf_in, stride_in, rate), expected in _OTHER_RF.items():
        assert_close(fn(rf_in, stride_in, rate), float(expected), f"rf_in={rf_in}, stride {stride_in}, rate {rate}",
                     atol=0, rtol=0)


# --------------------------------------------------------------------------- valid taps


@checker(chapter=CHAPTER, exercise="ex-09-taps", number="9.3",
         function="valid_taps(h, w, rate)")
def check_spm_valid_tap_fraction(fn):
    """How much of a dilated kernel sees the image, checked with a convolution of ones."""
    for h, w, rate in [(8, 8, 2), (8, 8, 4), (8, 8, 8), (8, 8, 12), (28, 28, 12), (4, 6, 2), (28, 28, 2)]:
        ones = torch.ones(1, 1, h, w, dtype=torch.float64)
        kernel = torch.ones(1, 1, 3, 3, dtype=torch.float64)
        count = torch.nn.functional.conv2d(ones, kernel, padding=rate, dilation=rate)  # real taps per pixel
        expected = float(count.sum() / (9 * h * w))
        assert_close(fn(h, w, rate), expected, f"valid-tap fraction for a {h}x{w} map, rate {rate}",
                     atol=1e-9, rtol=0)


# --------------------------------------------------------------------------- paper Eq. 3


@checker(chapter=CHAPTER, exercise="ex-09-loss", number="9.4", function="balancing_beta(pred, target)")
def check_balancing_beta(fn):
    """The beta at which the two terms of paper Eq. 3 have the same batch mean (a float).

    ``mean ||t - t_hat||_2 / mean ||q - q_hat / ||q_hat|| ||_2`` with the label in the
    ``w >= 0`` hemisphere, i.e. the ratio of the two terms of
    :func:`apr_small.losses.posenet_loss` (measured from it at beta 0 and 1).
    """
    from ..losses import posenet_loss

    g = torch.Generator().manual_seed(93)
    t, t_hat = torch.randn(8, 3, generator=g, dtype=torch.float64), torch.randn(8, 3, generator=g, dtype=torch.float64)
    q = torch.nn.functional.normalize(torch.randn(8, 4, generator=g, dtype=torch.float64), dim=-1)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)          # labels in the w >= 0 hemisphere
    q_hat = 2.5 * (q + 0.4 * torch.randn(8, 4, generator=g, dtype=torch.float64))   # not unit: Eq. 3 normalises it
    pred, target = {"t": t_hat, "q": q_hat}, {"t": t, "q": q}
    l_t = posenet_loss(pred, target, beta=0.0)
    l_q = posenet_loss(pred, target, beta=1.0) - l_t
    expected = float(l_t / l_q)
    got = fn({k: v.clone() for k, v in pred.items()}, {k: v.clone() for k, v in target.items()})
    got = float(got)
    if math.isclose(got, float(l_q / l_t), rel_tol=1e-6):
        raise AssertionError("upside down: beta multiplies the rotation term, so the balancing beta is the "
                             "translation term over the rotation term")
    unnormalised = float((t_hat - t).norm(dim=-1).mean() / (q_hat - q).norm(dim=-1).mean())
    if math.isclose(got, unnormalised, rel_tol=1e-6):
        raise AssertionError("normalise the predicted quaternion to unit length first, as Eq. (3) does")
    squared = float(((t_hat - t) ** 2).sum(-1).mean() / ((q_hat / q_hat.norm(dim=-1, keepdim=True) - q) ** 2).sum(-1).mean())
    if math.isclose(got, squared, rel_tol=1e-6):
        raise AssertionError("Eq. (3) uses the norms themselves, not their squares")
    assert_close(torch.tensor(got), torch.tensor(expected), "the balancing beta", atol=1e-9, rtol=1e-7)


# --------------------------------------------------------------------------- zoom and roll


@checker(chapter=CHAPTER, exercise="ex-09-zoom", number="9.5",
         function="forward_shift(t_from, t_to, q)")
def check_forward_shift(fn):
    """(N,) component of ``t_to - t_from`` along each camera's optical axis (its z axis in the world, SciPy)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(95)
    rot = Rotation.random(6, random_state=rng)
    xyzw = rot.as_quat()
    q = torch.from_numpy(np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1))
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0).double()
    t_from = torch.from_numpy(rng.normal(size=(6, 3)))
    t_to = torch.from_numpy(rng.normal(size=(6, 3)))
    axis = rot.apply(np.array([0.0, 0.0, 1.0]))              # camera z (viewing direction) in world coordinates
    expected = torch.from_numpy(((t_to - t_from).numpy() * axis).sum(-1))
    got = output_tensor(fn(t_from.clone(), t_to.clone(), q.clone()), (6,), "forward_shift for 6 cameras")
    if torch.allclose(got, (t_to - t_from)[:, 2], atol=1e-9):
        raise AssertionError("that is the world z component of the shift: project it on the camera's own z axis, "
                             "the third column of R(q)")
    if torch.allclose(got, -expected, atol=1e-9):
        raise AssertionError("the sign is flipped: a positive shift means the prediction moved forward, "
                             "along the viewing direction (t_to - t_from)")
    assert_close(got, expected, "shift along the optical axis (m)", atol=1e-9)


@checker(chapter=CHAPTER, exercise="ex-09-roll", number="9.6",
         function="roll_label(q, theta)")
def check_roll_label(fn):
    """The true orientation of a camera rolled about its optical axis (T_wc @ Rz)."""
    from ..geometry import quat_to_matrix, random_quat, rotation_error_deg

    g = torch.Generator().manual_seed(4)
    q = random_quat(5, generator=g).double()
    for theta in (math.radians(20), math.radians(-45)):
        got = torch.as_tensor(fn(q.clone(), theta), dtype=torch.float64)
        if tuple(got.shape) != tuple(q.shape):
            raise AssertionError(f"labels: expected shape {tuple(q.shape)}, got {tuple(got.shape)}")
        c, s = math.cos(theta), math.sin(theta)
        Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        R_expected = quat_to_matrix(q) @ Rz
        assert_close(quat_to_matrix(got), R_expected, f"rotation of the rolled camera, theta={theta:.3f} rad",
                     atol=1e-6)
        if (got[:, 0] < 0).any():
            raise AssertionError("labels must be canonical quaternions, w >= 0")
        err = rotation_error_deg(got, q)
        assert_close(err, torch.full((5,), abs(math.degrees(theta)), dtype=torch.float64),
                     "angle between the rolled and the original camera", atol=1e-4)
