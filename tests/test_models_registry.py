"""The model registry (apr_small.models): names, variants, sizes and their errors."""

import dataclasses
import importlib

import pytest
import torch

from apr_small.models import build_model, count_parameters, list_models, model_variants

FAMILIES = ["canet", "coatnet", "cohatnet", "mvgnn", "posenet", "transapr", "vgg_ca_spm"]
SEQUENCE = {"transapr", "mvgnn"}          # (B, N, C, H, W) input


def _variant_names():
    return [n for n in list_models("*") if "/" in n]


def test_list_models_without_pattern_is_the_seven_families():
    assert list_models() == FAMILIES


def test_pattern_lists_variants_in_table_order():
    assert list_models("coatnet*") == ["coatnet"] + [f"coatnet/{k}" for k in "01234"]
    assert list_models("canet/*") == ["canet/plain", "canet/cbam", "canet/cam", "canet/cam_dam"]
    assert list_models("*/cam*") == ["canet/cam", "canet/cam_dam"]
    assert list_models("transapr") == ["transapr"] and list_models("nothing*") == []
    for family in FAMILIES:
        assert [n for n in list_models(f"{family}/*")] == [f"{family}/{v}" for v in model_variants(family)]


def test_every_family_has_the_config_idiom():
    """PAPER and TINY (frozen dataclasses of one type) and VARIANTS (frozen dataclass rows with a ``row``)."""
    for family in FAMILIES:
        module = importlib.import_module(f"apr_small.models.{family}")
        assert type(module.PAPER) is type(module.TINY) and dataclasses.is_dataclass(module.PAPER)
        assert module.PAPER.__dataclass_params__.frozen
        rows = model_variants(family)
        assert rows == module.VARIANTS and rows is not module.VARIANTS
        for row in rows.values():
            assert dataclasses.is_dataclass(row) and row.__dataclass_params__.frozen and isinstance(row.row, str)


@pytest.mark.parametrize("name", _variant_names())
def test_every_listed_variant_builds_at_both_sizes(name):
    family = name.split("/")[0]
    torch.manual_seed(0)
    tiny = build_model(name, "tiny").eval()
    x = torch.rand(1, 2, 3, 32, 32) if family in SEQUENCE else torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        out = tiny(x)
    assert out["q"].shape[-1] == 4 and torch.allclose(out["q"].norm(dim=-1), torch.ones(out["q"].shape[:-1]),
                                                      atol=1e-5)
    with torch.device("meta"):                 # the paper sizes: counted, never allocated or run
        paper = build_model(name, "paper")
    assert count_parameters(paper) > count_parameters(tiny)
    # "family/variant" is build_model(family, variant=...)
    torch.manual_seed(0)
    same = build_model(family, "tiny", variant=name.split("/")[1])
    assert all(torch.equal(a, b) for a, b in zip(tiny.state_dict().values(), same.state_dict().values()))


@pytest.mark.parametrize("family", FAMILIES)
def test_variant_none_is_the_family_default(family):
    torch.manual_seed(0)
    a = build_model(family, "tiny", variant=None)
    torch.manual_seed(0)
    b = build_model(family, "tiny")
    assert repr(a) == repr(b)
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_unknown_model_lists_known_ones():
    with pytest.raises(ValueError, match="unknown model 'nope'; known models: canet, coatnet"):
        build_model("nope")
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        build_model("nope/cam")
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        model_variants("nope")


def test_unknown_variant_names_the_known_ones():
    for family in FAMILIES:
        known = ", ".join(repr(v) for v in model_variants(family))
        with pytest.raises(ValueError, match=f"unknown variant 'acmix' of model '{family}'; known variants: "
                                             f"{known}$".replace("(", r"\(").replace(")", r"\)")):
            build_model(family, "tiny", variant="acmix")
    with pytest.raises(ValueError, match="unknown variant 'acmix' of model 'canet'"):
        build_model("canet/acmix")
    with pytest.raises(ValueError, match="names variant 'cam', but variant='plain'"):
        build_model("canet/cam", variant="plain")


def test_unknown_size_and_bad_channels():
    with pytest.raises(ValueError, match="unknown size 'huge'"):
        build_model("posenet", size="huge")
    with pytest.raises(ValueError, match="in_channels must be >= 1"):
        build_model("posenet", in_channels=0)
