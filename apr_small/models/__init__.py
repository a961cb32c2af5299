"""Model registry: ``build_model(name, size="tiny" | "paper", in_channels=3, variant=None, **kwargs)``.

Every model's forward returns ``{"t": (B, 3), "q": (B, 4)}`` with unit ``q``
(sequence models: ``(B, T, 3)`` / ``(B, T, 4)``). ``size="paper"`` is the
faithful full-size network of the paper (no pretrained weights); ``size="tiny"``
is the CPU version the book trains.

One configuration idiom for every family; the family's module holds

* ``<Family>Config``, a frozen dataclass of what sets the network's size, and its two
  values ``PAPER`` and ``TINY``;
* ``<Family>Variant``, a frozen dataclass of one *row* of the paper's table: what the
  variant changes, the paper's name for it (``row``) and its published numbers (the
  ``paper_*`` / ``loop1`` fields), and ``VARIANTS``, a dict ``name -> row`` in the paper's
  order (like timm's ``model_cfgs``). CoHatNet shares CoAtNet's sizes and rows.

A variant applies at both sizes. A builder resolves ``size config <- variant row <- keyword
overrides`` (the later wins); its default variant is the family's full model (CoAtNet /
CoHatNet: Table 1 row ``"0"``; MV-GNN: no row, the size's own depth). The variants, by family:

=============  ===================================================  ==========================
family         ``VARIANTS`` (default first)                          the paper's table
=============  ===================================================  ==========================
posenet        resnet34                                             none (one network)
canet          cam_dam; plain, cbam, cam                            CA-Net, Table 6
vgg_ca_spm     attention_spm; baseline, attention                   VGG-CA-SPM, Table 3
coatnet        0; 1, 2, 3, 4                                        CoHatNet, Table 1
cohatnet       0; 1, 2, 3, 4                                        CoHatNet, Table 1
transapr       full; none, spatial, temporal, spatial_temporal,     TransAPR, Table V
               multi_scale, multi_level
mvgnn          (the size's own); mp1, mp2, mp3, mp4, mp1_nograph,   the review's RobotCar
               mp1_vector                                           ablation
=============  ===================================================  ==========================

Names: a family (``"canet"``) or one of its variants, ``"family/variant"``
(``"canet/cam"``, ``"coatnet/2"``); :func:`list_models` lists the families, or with an
``fnmatch`` pattern both (``list_models("coatnet*")`` gives ``"coatnet"``, ``"coatnet/0"``
... ``"coatnet/4"``); :func:`model_variants` gives a family's rows. Model modules register
a builder and their ``VARIANTS`` with :func:`register_model`; they are imported lazily on
the first call.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import importlib
import pkgutil
from typing import Any, Callable, Iterable, Mapping

import torch.nn as nn

SIZES = ("tiny", "paper")
_BUILDERS: dict[str, Callable[..., nn.Module]] = {}
_VARIANTS: dict[str, Mapping[str, Any]] = {}


def register_model(name: str, variants: Mapping[str, Any]):
    """Decorator registering ``builder(size, in_channels, variant=..., **kwargs) -> nn.Module`` as ``name``.

    ``variants`` is the family's ``VARIANTS`` table (``variant name -> row``); the registry
    lists it (:func:`list_models`, :func:`model_variants`) and checks ``variant=`` against it.
    """
    if "/" in name or any("/" in v for v in variants):
        raise ValueError(f"model and variant names may not contain '/': {name!r}, {list(variants)}")

    def wrap(builder):
        if name in _BUILDERS and _BUILDERS[name] is not builder:
            raise ValueError(f"model {name!r} registered twice")
        _BUILDERS[name] = builder
        _VARIANTS[name] = variants
        return builder

    return wrap


def _import_all() -> None:
    for info in pkgutil.iter_modules(__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")


def _family(name: str) -> str:
    _import_all()
    if name not in _BUILDERS:
        raise ValueError(f"unknown model {name!r}; known models: {', '.join(sorted(_BUILDERS)) or 'none'}")
    return name


def variant_row(table: Mapping[str, Any], variant: str, family: str):
    """The row ``table[variant]`` of a family's ``VARIANTS`` (``family`` names the model in the error);
    an unknown name raises ``ValueError`` listing the known ones."""
    if variant not in table:
        raise ValueError(f"unknown variant {variant!r} of model {family!r}; known variants: "
                         f"{', '.join(map(repr, table))}")
    return table[variant]


def configure(config, overrides: Mapping[str, Any], family: str, switches: Iterable[str] = ()):
    """``(config', rest)``: ``config`` (a frozen dataclass) with the fields named in ``overrides``
    replaced, and the entries of ``overrides`` that are ``switches`` (builder arguments that are
    not config fields). A ``None`` value keeps the config's field; any other name raises
    ``ValueError`` listing the known ones."""
    names = {f.name for f in dataclasses.fields(config)}
    switches = tuple(switches)
    unknown = sorted(set(overrides) - names - set(switches))
    if unknown:
        raise ValueError(f"unknown {family} option(s) {unknown}; config fields ({type(config).__name__}): "
                         f"{sorted(names)}" + (f", switches: {list(switches)}" if switches else ""))
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()
              if k in names and v is not None}
    return (dataclasses.replace(config, **fields) if fields else config), \
        {k: v for k, v in overrides.items() if k in switches}


def list_models(pattern: str | None = None) -> list[str]:
    """Registered names: the families sorted, each followed by its variants in its table's order.

    No ``pattern``: the model families only (``"canet"``, ``"coatnet"``, ...). With a pattern
    (``fnmatch``, case-sensitive): every family name and every ``"family/variant"`` name
    that matches it, e.g. ``list_models("coatnet*")`` -> ``["coatnet", "coatnet/0", ...,
    "coatnet/4"]``, ``list_models("*/cam*")`` -> ``["canet/cam", "canet/cam_dam"]``.
    """
    _import_all()
    if pattern is None:
        return sorted(_BUILDERS)
    names = [n for f in sorted(_BUILDERS) for n in (f, *(f"{f}/{v}" for v in _VARIANTS[f]))]
    return [n for n in names if fnmatch.fnmatchcase(n, pattern)]


def model_variants(name: str) -> dict[str, Any]:
    """The ``VARIANTS`` rows of family ``name`` (a new dict ``variant -> row``, in the paper's order)."""
    return dict(_VARIANTS[_family(name)])


def build_model(name: str, size: str = "tiny", in_channels: int = 3, variant: str | None = None,
                **kwargs) -> nn.Module:
    """Build a registered model: ``name`` is a family or ``"family/variant"``.

    ``variant``: a name of the family's ``VARIANTS`` (:func:`model_variants`); ``None`` is
    the family's default. ``kwargs`` override single settings (see each builder). Unknown
    names, variants or sizes raise ``ValueError`` listing the known ones.
    """
    family, _, named = name.partition("/")
    family = _family(family)
    if named:
        if variant is not None and variant != named:
            raise ValueError(f"model {name!r} names variant {named!r}, but variant={variant!r} was passed too")
        variant = named
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; use one of {SIZES}")
    if in_channels < 1:
        raise ValueError(f"in_channels must be >= 1, got {in_channels}")
    if variant is not None:
        variant_row(_VARIANTS[family], variant, family)
        kwargs["variant"] = variant
    return _BUILDERS[family](size=size, in_channels=in_channels, **kwargs)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
