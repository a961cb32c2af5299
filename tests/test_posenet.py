"""PoseNet: shapes, unit quaternions, the paper-size parameter count, learning on a fixed batch, the bench."""

import pytest
import torch

from apr_small.losses import HomoscedasticLoss
from apr_small.models import build_model, count_parameters, list_models

from _fake_data import train_on_batch


def test_registered_and_shapes():
    assert "posenet" in list_models()
    torch.manual_seed(0)
    for c in (3, 4):
        m = build_model("posenet", "tiny", in_channels=c).eval()
        out = m(torch.rand(5, c, 64, 64))
        assert out["t"].shape == (5, 3) and out["q"].shape == (5, 4)
        assert torch.allclose(out["q"].norm(dim=-1), torch.ones(5), atol=1e-5)
        assert bool((out["q"][:, 0] >= 0).all())
        assert m.embed(torch.rand(2, c, 64, 64)).shape == (2, 256)


def test_paper_parameter_count():
    m = build_model("posenet", "paper")
    resnet34_without_fc = 21_797_672 - (512 * 1000 + 1000)
    expected = resnet34_without_fc + (512 * 2048 + 2048) + (2048 * 3 + 3) + (2048 * 4 + 4)
    n = count_parameters(m)
    print(f"PoseNet paper size: {n:,} parameters; tiny: {count_parameters(build_model('posenet')):,}")
    assert n == expected == 22_349_639


def test_sizes_variant_and_overrides():
    from apr_small.models.posenet import PAPER, TINY, VARIANTS

    assert (PAPER.backbone, PAPER.feat_dim, TINY.backbone, TINY.feat_dim) == ("resnet34", 2048, "resnet_tiny", 256)
    assert list(VARIANTS) == ["resnet34"]
    m = build_model("posenet", "tiny", width=8, feat_dim=64, dropout=0.2)
    assert m.backbone.stage_channels[0] == 8 and m.head.fc.out_features == 64 and m.head.dropout == 0.2
    with pytest.raises(ValueError, match=r"unknown posenet option\(s\) \['depth'\]"):
        build_model("posenet", depth=3)
    with pytest.raises(ValueError, match="unknown PoseNet backbone 'vgg'"):
        build_model("posenet", backbone="vgg")


def test_learns_a_fixed_batch():
    torch.manual_seed(0)
    m = build_model("posenet", "tiny")
    loss_fn = HomoscedasticLoss()
    g = torch.Generator().manual_seed(1)
    x = torch.rand(16, 3, 64, 64, generator=g)
    target = {"t": torch.randn(16, 3, generator=g), "q": torch.nn.functional.normalize(torch.randn(16, 4, generator=g), dim=-1)}
    losses = train_on_batch(m, loss_fn, x, target, steps=30, lr=1e-3)
    assert losses[-1] < losses[0] - 0.5


def test_bench_runs_and_saves(capsys):
    from apr_small.course.bench import main
    from apr_small.course.results import load_result

    rows = main(["--models", "posenet", "--image-size", "32", "--repeats", "1", "--batch-size", "8"])
    assert rows[0]["params_tiny"] == count_parameters(build_model("posenet"))
    assert rows[0]["params_paper"] == 22_349_639 and rows[0]["train_img_per_s"] > 0 and "error" not in rows[0]
    assert "posenet" in capsys.readouterr().out
    assert load_result("bench")["metrics"]["rows"][0]["model"] == "posenet"
