"""The matching rules of apr_small.booktools.sphinx.apilinks: which code mentions link to which API anchor."""

import types

import pytest

from apr_small.booktools.sphinx.apilinks import (_keep_api_stubs, documented_names, imported_names,
                                                 mention_name, mention_target)

OBJECTS = {
    "apr_small.train": "module",
    "apr_small.train.fit": "function",
    "apr_small.train.evaluate": "function",
    "apr_small.evaluate": "module",
    "apr_small.evaluate.evaluate": "function",
    "apr_small.course.experiments": "module",
    "apr_small.course.experiments.standard_fit": "function",
    "apr_small.data": "module",
    "apr_small.data.samplers": "module",
    "apr_small.data.samplers.evaluate_centres": "function",
    "apr_small.data.samplers.ViewGroupDataset": "class",
    "apr_small.data.samplers.ViewGroupDataset.set_epoch": "method",
    "apr_small.data.synthetic.SyntheticScene": "class",
    "apr_small.render": "module",
    "apr_small.scenes.Scene.render": "method",
    "apr_small.models.canet.VARIANTS": "data",
    "apr_small.models.transapr.VARIANTS": "data",
}
MODULES = {name for name, kind in OBJECTS.items() if kind == "module"}
NAMES = {name: name for name in OBJECTS} | {"apr_small.data.SyntheticScene": "apr_small.data.synthetic.SyntheticScene"}


@pytest.mark.parametrize("text, name", [
    ("fit", "fit"),
    ("experiments.standard_fit()", "experiments.standard_fit"),
    ("build_model('posenet', size=\"tiny\")", "build_model"),
    ("fit(model, train, steps=10)", "fit"),
    ("x + y", None),
    ("(B, 3)", None),
    ("T_wc[:3, 3]", None),
    ("", None),
])
def test_mention_name_strips_the_call_and_rejects_non_names(text, name):
    assert mention_name(text) == name


@pytest.mark.parametrize("text, target", [
    # a fully qualified name, a dotted suffix that starts after a dot, a bare unique name
    ("apr_small.data.samplers.evaluate_centres", "apr_small.data.samplers.evaluate_centres"),
    ("experiments.standard_fit()", "apr_small.course.experiments.standard_fit"),
    ("fit", "apr_small.train.fit"),
    ("data.samplers.ViewGroupDataset", "apr_small.data.samplers.ViewGroupDataset"),
    ("ViewGroupDataset.set_epoch(3)", "apr_small.data.samplers.ViewGroupDataset.set_epoch"),
    # a re-exported name and the defining module's name are the same object: not ambiguous
    ("SyntheticScene", "apr_small.data.synthetic.SyntheticScene"),
    ("data.SyntheticScene", "apr_small.data.synthetic.SyntheticScene"),
    # modules only by a dotted mention
    ("data.samplers", "apr_small.data.samplers"),
    ("apr_small.train", "apr_small.train"),
    ("train", None),
    # a bare name that is both train.evaluate and evaluate.evaluate: ambiguous
    ("evaluate", None),
    ("evaluate.evaluate", "apr_small.evaluate.evaluate"),
    ("render", None),  # the module apr_small.render and the method Scene.render
    ("Scene.render", "apr_small.scenes.Scene.render"),
    ("VARIANTS", None),
    # no partial component: "fit" must not match "standard_fit"'s tail, nor unknown names anything
    ("ard_fit", None),
    ("quat_mul", None),
    ("torch.stack", None),
])
def test_mention_target(text, target):
    assert mention_target(text, NAMES, MODULES) == target


def test_imported_names_resolve_aliases_and_disambiguate():
    imported = {"G": "apr_small.train", "VARIANTS": "apr_small.models.canet.VARIANTS",
                "P": "apr_small.plotting", "standard_fit": "", "experiments": "apr_small.course.experiments"}
    assert mention_target("G.fit(model)", NAMES, MODULES, imported) == "apr_small.train.fit"
    assert mention_target("G", NAMES, MODULES, imported) is None  # bare: never a module
    assert mention_target("experiments.standard_fit()", NAMES, MODULES, imported) == \
        "apr_small.course.experiments.standard_fit"
    assert mention_target("standard_fit()", NAMES, MODULES, imported) is None  # the page's own function
    # a page variable called like a subpackage does not hide a dotted mention of the package
    assert mention_target("data.samplers.evaluate_centres", NAMES, MODULES, {"data": ""}) == \
        "apr_small.data.samplers.evaluate_centres"
    assert mention_target("VARIANTS", NAMES, MODULES, imported) == "apr_small.models.canet.VARIANTS"
    assert mention_target("P.plot_frames", NAMES, MODULES, imported) is None  # not documented
    assert mention_target("fit", NAMES, MODULES, imported) == "apr_small.train.fit"  # not imported: usual rules


def test_imported_names_reads_import_statements():
    source = (
        "%matplotlib inline\n"
        "import numpy as np\n"
        "import apr_small.geometry as G\n"
        "from apr_small import camera, plotting as P\n"
        "from apr_small.course import experiments\n"
        "from apr_small.models.transformer import (MultiHeadSelfAttention,\n"
        "                                          encoder_layer_parameters)\n"
        "from torch import nn\n"
        "import apr_small.config\n"
        "def aggregate(messages, att, adj):\n"
        "    from apr_small.course.report import aggregate\n"
        "    return aggregate(messages)\n"
        "history = fit(model)\n"
        "from apr_small.train import fit\n"
    )
    assert imported_names(source) == {
        "np": "", "nn": "", "apr_small": "apr_small", "aggregate": "", "history": "",
        "fit": "apr_small.train.fit",  # bound last by the import
        "G": "apr_small.geometry",
        "experiments": "apr_small.course.experiments",
        "P": "apr_small.plotting", "camera": "apr_small.camera",
        "MultiHeadSelfAttention": "apr_small.models.transformer.MultiHeadSelfAttention",
        "encoder_layer_parameters": "apr_small.models.transformer.encoder_layer_parameters",
    }
    assert imported_names("this is not ( python") == {}


def test_documented_names_adds_the_aliases_of_a_package_all(tmp_path, monkeypatch):
    pkg = tmp_path / "fakepkg_apilinks"
    pkg.mkdir()
    (pkg / "impl.py").write_text("class Foo:\n    pass\n\ndef bar():\n    pass\n")
    (pkg / "__init__.py").write_text("from .impl import Foo, bar\n__all__ = ['Foo', 'bar']\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    objects = {"fakepkg_apilinks": "module", "fakepkg_apilinks.impl": "module",
               "fakepkg_apilinks.impl.Foo": "class"}  # bar is not documented: no alias for it
    names = documented_names(objects, ["fakepkg_apilinks", "fakepkg_apilinks.impl", "missing_module_xyz"])
    assert names == {**{n: n for n in objects}, "fakepkg_apilinks.Foo": "fakepkg_apilinks.impl.Foo"}


def test_keep_api_stubs_removes_only_the_stub_exclusions():
    config = types.SimpleNamespace(apilinks_stub_dir="book/api", apilinks_undocumented=["apr_small.booktools"],
                                   autosummary_context={"other": 1},
                                   exclude_patterns=["_build", "book/api/apr_small.geometry.rst", "book/notes/x.md"])
    _keep_api_stubs(None, config)
    # the undocumented package's stubs (itself and its modules) stay out; the template is told
    assert config.exclude_patterns == ["_build", "book/notes/x.md", "book/api/apr_small.booktools.rst",
                                       "book/api/apr_small.booktools.*.rst"]
    assert config.autosummary_context == {"other": 1, "undocumented": ["apr_small.booktools"]}
