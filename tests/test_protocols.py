"""The protocol table (apr_small.course.protocols): one row per model family, read by the chapters and the CLI."""

import dataclasses
from pathlib import Path

import pytest
import torch

from apr_small.config import budget_scope
from apr_small.course import experiments, protocols
from apr_small.course.cli import plan
from apr_small.course.protocols import PROTOCOLS, STANDARD_FIT
from apr_small.data.samplers import CentredWindows, ViewGroupDataset
from apr_small.models import list_models
from apr_small.models.vgg_ca_spm import beta_from_spread

ROOT = Path(__file__).resolve().parents[1]
ROWS = list(PROTOCOLS.values())


def test_every_registered_family_has_one_row():
    assert sorted(PROTOCOLS) == list_models()
    assert all(name == row.family for name, row in PROTOCOLS.items())
    assert len({row.run for row in ROWS}) == len(ROWS)  # run names never collide
    assert protocols.protocol("canet") is PROTOCOLS["canet"]
    with pytest.raises(ValueError, match="no training protocol for 'posenett'.*posenet"):
        protocols.protocol("posenett")


def test_rows_start_from_the_standard_protocol():
    for row in ROWS:
        kw = row.fit_kwargs()
        assert kw["schedule"] == STANDARD_FIT["schedule"] and kw["weight_decay"] == STANDARD_FIT["weight_decay"]
        assert type(kw["augment"]).__name__ == "ColourJitter"
        assert (kw["lr"], kw["batch_size"]) == (row.lr, row.batch_size)
        assert ("input_fn" in kw) == (row.input_fn is not None)
        # about the standard protocol's images per step, whatever one sample is
        assert abs(row.batch_size * row.sampler.frames - STANDARD_FIT["batch_size"]) < row.sampler.frames, row.family
    # the one learning rate that differs is chapter 11's measured choice for TransAPR
    assert {row.family: row.lr for row in ROWS if row.lr != STANDARD_FIT["lr"]} == {"transapr": 1e-3}
    assert PROTOCOLS["cohatnet"].in_channels == 4 and PROTOCOLS["cohatnet"].run == "cohatnet_rgbd"
    assert protocols.standard_fit() is not protocols.standard_fit()  # a fresh dict (and augmentation) each time


def test_standard_steps_follow_the_budget():
    for name, steps in (("smoke", 6), ("book", 1000), ("full", 6000)):
        with budget_scope(name):
            assert protocols.standard_steps() == steps
            assert all(row.n_steps() == steps for row in ROWS if row.steps is None)
    assert dataclasses.replace(PROTOCOLS["posenet"], steps=7).n_steps() == 7


def test_samplers_make_the_chapters_samples():
    train, test = experiments.scene_data("office")
    w = PROTOCOLS["transapr"].sampler
    windows = w.train(train, seed=3)
    assert isinstance(windows, CentredWindows) and (windows.T, windows.skip, windows.every) == (3, 2, 5)
    assert w.test(test) is test and w.val(test).every == 1  # scored frame by frame, as the window centre
    v = PROTOCOLS["mvgnn"].sampler
    a, b = v.train(train, seed=0), v.train(train, seed=1)
    assert isinstance(a, ViewGroupDataset) and a.n_views == 4 and a.window == 20
    assert not torch.equal(a.groups(), b.groups())  # the run's seed draws the training groups
    assert torch.equal(v.test(test).groups(), ViewGroupDataset(test, n_views=4, window=20, seed=0).groups())
    f = PROTOCOLS["posenet"].sampler
    assert f.train(train, 1) is train and f.test(test) is test


def test_loss_factories_read_the_training_frames():
    train, _ = experiments.scene_data("office")
    loss = PROTOCOLS["vgg_ca_spm"].loss(train)
    assert loss.keywords["beta"] == beta_from_spread(train.t, train.q)  # Eq. (3) at chapter 9's beta
    canet = PROTOCOLS["canet"].loss(train)
    assert (canet.s_t.item(), canet.s_q.item()) == (0.0, -3.0)


def test_protocol_table_lists_every_row():
    table = protocols.protocol_table()
    assert list(table) == [row.label for row in ROWS]
    for row in table.values():
        assert {"family", "sample", "loss", "lr", "batch", "images_per_step", "input", "paper", "why"} <= set(row)
    assert table["TransAPR"]["sample"].startswith("centred windows of 3 frames")
    assert table["CoHatNet (RGB-D)"]["input"] == "RGB-D"


@pytest.mark.parametrize("family", list(PROTOCOLS))
def test_the_command_lines_default_run_is_the_chapters_headline_run(family, tmp_path):
    """``--model F --scene office`` (smoke budget) has the run key of the chapter's headline run of F
    on office, seed 0 (both planned without training): same model, data, loss, settings and length."""
    cli = plan(["--model", family, "--scene", "office", "--budget", "smoke", "--out", str(tmp_path / "out")])
    book = experiments.protocol_plan(family, "office", seed=0)
    assert book.name == PROTOCOLS[family].stem("office")
    assert cli.key == book.key
    assert {k: v for k, v in cli.config.items() if k != "run"} == {k: v for k, v in book.config.items() if k != "run"}
    assert (cli.epochs, cli.steps) == (book.epochs, book.steps)
    a, b = cli.model.state_dict(), book.model.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)  # the same initial weights
    assert not (tmp_path / "out").exists()


def test_a_changed_row_is_another_run():
    # chapter 10's CoHatNet on RGB: the family's row with another input
    rgb = dataclasses.replace(PROTOCOLS["cohatnet"], run="cohatnet", in_channels=3, input_fn=None)
    p = experiments.protocol_plan(rgb, "office")
    assert p.name == "cohatnet_office" and p.model.in_channels == 3 and "input_fn" not in p.fit_kwargs
    assert p.key != experiments.protocol_plan("cohatnet", "office").key
    assert experiments.protocol_plan("posenet", "office", seed=1).name == "posenet_office_seed1"


def test_every_chapter_trains_its_headline_run_from_its_row():
    for row in ROWS:
        (path,) = ROOT.glob(f"chapters/{row.chapter}_*.md")
        text = path.read_text()
        calls = ("experiments.baseline",) if row.family == "posenet" else (
            f'protocol_run("{row.family}"', f'protocol_runs("{row.family}"')
        assert any(c in text for c in calls), (path.name, row.family)


def test_a_variant_that_changes_the_loss_trains_with_its_own():
    """MV-GNN's ablation row without the graph term: the command line's --variant gets its loss."""
    from apr_small.course.protocols import protocol

    row = protocol("mvgnn")
    assert row.loss(None).graph is True
    assert row.loss(None, variant="mp1_nograph").graph is False
    assert row.loss(None, variant="mp2").graph is True
