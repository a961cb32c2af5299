"""Checkers for the code exercises of chapter 8 (CA-Net: cascade and dual-stream attention).

Each checker builds seeded inputs and compares the reader's function with an answer it
holds no copy of: the modules of :mod:`apr_small.models.blocks` loaded with the same
weights, :class:`apr_small.losses.HomoscedasticLoss`, values computed once and stored, or
the network run by hand.
"""

from __future__ import annotations

import torch

from . import as_tensor as _tensor, assert_close, checker

__all__ = ["check_dam_off", "check_psa_groups", "check_cam_conv_params",
           "check_dam_forward", "check_eq14_terms"]

CHAPTER = "08_canet"


# ----------------------------------------------------------------------------- DAM switched off


def switched_off_prediction(fn, model, name: str, x: torch.Tensor, what: str) -> dict:
    """The prediction on ``x`` of ``fn(model)``, a copy of ``model`` with ``what`` switched off.

    Refused when ``fn`` returns ``model`` itself, changes ``model``'s weights, or returns a
    copy that still predicts what ``model`` does.
    """
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        on = model(x)
    off = fn(model)
    if off is model:
        raise AssertionError(f"{name} returned the model itself: return a copy (copy.deepcopy), so that the "
                             "trained model stays as it is")
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    if changed:
        raise AssertionError(f"{name} changed the model it was given ({', '.join(changed[:3])}): work on a copy")
    with torch.no_grad():
        got = off.eval()(x)
    if torch.allclose(got["t"], on["t"], atol=1e-6):
        raise AssertionError(f"the copy predicts what the model does with its {what} on: set its weight(s) to 0")
    return got


@checker(chapter=CHAPTER, exercise="ex-08-gamma", number="8.1", function="dam_off(model)")
def check_dam_off(fn):
    """A copy of a CA-Net whose DAM streams add nothing (gamma = eps = 0); the model given is left unchanged.

    Compared with the network run by hand without the two attention streams:
    ``head(pool(fuse(X + X)))`` with ``X`` the encoder's output (paper Eq. 12 with
    ``Y_p = Y_c = X``).
    """
    from ..models import build_model

    torch.manual_seed(8)
    model = build_model("canet", "tiny").eval()
    with torch.no_grad():                       # a "trained" DAM: streams switched on, fusion not 1/2 I
        model.dam.position.gamma.fill_(0.7)
        model.dam.channel.gamma.fill_(-0.4)
        model.dam.fuse.weight.normal_(0.0, 0.05)
    x = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        h = model.backbone.forward_features(x)[-1]            # the encoder's last map X
        expected = model.head(torch.flatten(model.pool(model.dam.fuse(h + h)), 1))
    got = switched_off_prediction(fn, model, "dam_off", x, "DAM streams (gamma, eps)")
    if torch.allclose(got["t"], model.head(torch.flatten(model.pool(h), 1))["t"], atol=1e-6):
        raise AssertionError("the copy skips the whole DAM: only the two attention streams are switched off, the "
                             "fusion convolution of Eq. 12 stays")
    for key in ("t", "q"):
        assert_close(got[key], expected[key], f"prediction '{key}' with both attention streams switched off",
                     atol=1e-5)


# ----------------------------------------------------------------------------- group rule


@checker(chapter=CHAPTER, exercise="ex-08-groups", number="8.2",
         function="psa_groups(kernels)")
def check_psa_groups(fn):
    """Group counts of the four CAM branches from ``G = 2^((S-1)/2)``."""
    for kernels, expected in (((3, 5, 7, 9), (2, 4, 8, 16)), ((1, 3), (1, 2)), ((11,), (32,))):
        out = _tensor(fn(kernels), f"groups for kernels {kernels}")
        assert_close(out, torch.tensor(expected), f"groups for kernels {kernels}", atol=0, rtol=0)


# ----------------------------------------------------------------------------- CAM parameters


@checker(chapter=CHAPTER, exercise="ex-08-groups", number="8.2",
         function="cam_conv_params(C, kernels, groups)")
def check_cam_conv_params(fn):
    """How many weights CAM's four grouped convolutions hold (no bias)."""
    from ..models.blocks import CascadeAttention

    for c, groups in ((64, (2, 4, 8, 16)), (256, (2, 4, 8, 16)), (32, (1, 2, 4, 8))):
        m = CascadeAttention(c, groups=groups)
        expected = sum(p.numel() for p in m.convs.parameters())
        out = _tensor(fn(c, (3, 5, 7, 9), groups), f"conv parameters of CAM({c}, groups={groups})")
        assert_close(out, torch.tensor(expected), f"conv parameters of CAM({c}, groups={groups})", atol=0, rtol=0)


# ----------------------------------------------------------------------------- paper Eqs. 8-12


@checker(chapter=CHAPTER, exercise="ex-08-dam", number="8.3",
         function="dam_forward(x, w_q, w_k, w_v, gamma, eps, w_fuse, b_fuse)")
def check_dam_forward(fn):
    """The whole DAM on a tiny tensor (paper Eqs. 8-12)."""
    from ..models.blocks import DualAttention

    g = torch.Generator().manual_seed(80)
    c, inner, c_out = 8, 2, 6

    def rnd(*shape, scale=0.5):
        return torch.randn(*shape, generator=g, dtype=torch.float64) * scale

    x = rnd(2, c, 3, 4, scale=0.4)
    w_q, w_k, w_v = rnd(inner, c), rnd(inner, c), rnd(c, c)
    w_fuse, b_fuse = rnd(c_out, c), rnd(c_out)
    dam = DualAttention(c, c_out, reduction=c // inner, max_minus_energy=False).double()
    for gamma, eps in ((0.7, -0.4), (0.0, 0.0)):
        with torch.no_grad():
            for conv, wm in ((dam.position.query, w_q), (dam.position.key, w_k), (dam.position.value, w_v)):
                conv.weight.copy_(wm[:, :, None, None])
                conv.bias.zero_()
            dam.position.gamma.fill_(gamma)
            dam.channel.gamma.fill_(eps)
            dam.fuse.weight.copy_(w_fuse[:, :, None, None])
            dam.fuse.bias.copy_(b_fuse)
            expected = dam(x)
        out = _tensor(fn(x.clone(), w_q, w_k, w_v, gamma, eps, w_fuse, b_fuse), "Y_res")
        assert_close(out, expected, f"Y_res = Conv(Y_p + Y_c) with gamma={gamma}, eps={eps}", atol=1e-8, rtol=1e-6)


# ----------------------------------------------------------------------------- paper Eq. 14


@checker(chapter=CHAPTER, exercise="ex-08-loss", number="8.4", function="eq14_terms(model, dataset)")
def check_eq14_terms(fn):
    """The two unweighted terms of CA-Net's loss (paper Eq. 14), each the mean over a data set's frames.

    ``(mean ||t - t_hat||_1, mean 1 - <q, q_hat / ||q_hat||>^2)`` of a model in eval mode (no
    dropout), as a (2,) tensor; compared with :meth:`apr_small.losses.HomoscedasticLoss.terms`
    of CA-Net's loss on the same predictions.
    """
    from ..models.canet import canet_loss
    from .ch06_posenet import _seeded_pose_frames, _seeded_tiny_model

    data = _seeded_pose_frames(12, 32, seed=14)
    model = _seeded_tiny_model("posenet", seed=14)           # dropout on: the checker hands it over in train mode
    images = torch.stack([d["image"] for d in data])
    target = {"t": torch.stack([d["t"] for d in data]).double(), "q": torch.stack([d["q"] for d in data]).double()}
    with torch.no_grad():
        model.eval()
        out = model(images)
        model.train()
        pred = {"t": out["t"].double(), "q": out["q"].double()}
        l_t, l_q = canet_loss().double().terms(pred, target)
        dt = pred["t"] - target["t"]
        q_unit = pred["q"] / pred["q"].norm(dim=-1, keepdim=True)
        dot = (q_unit * target["q"]).sum(-1)
    got = _tensor(fn(model, data), "eq14_terms(model, dataset)").reshape(-1).to(torch.float64)
    if got.numel() != 2:
        raise AssertionError(f"expected the two terms (mean translation term, mean rotation term), got {got.numel()} "
                             "numbers")
    expected = torch.stack([l_t, l_q])
    if not torch.allclose(got, expected, atol=1e-6):
        if torch.allclose(got[0], dt.norm(dim=-1).mean(), atol=1e-6):
            raise AssertionError("the translation term is the L1 norm ||t - t_hat||_1 (a sum of absolute values), "
                                 "not the Euclidean distance")
        if torch.allclose(got[1], (1 - dot.abs()).mean(), atol=1e-6):
            raise AssertionError("the rotation term squares the dot product: 1 - <q, q_hat>^2")
        raise AssertionError(f"expected terms {expected.numpy().round(6).tolist()}, got "
                             f"{got.numpy().round(6).tolist()}; is the model in eval mode (no dropout), and "
                             "are both terms means over the frames?")
    if not model.training:
        raise AssertionError("the model was handed over in training mode and came back in eval mode: restore "
                             "model.train(was) afterwards, or the next training step runs without dropout")
