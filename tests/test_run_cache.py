"""The run cache never serves the wrong model (issue 23, section 2).

Each change below once came back as the old model with ``from_cache=True`` under the same run name; each
now trains anew (another run key), an unchanged run is still served from the cache, the resume guard names
what changed, and a finished checkpoint whose weights were changed after training (its sha256 recomputed)
is refused on the chapter route and on the command line's, leaving the recorded result as it was.
"""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from _fake_data import PoseColourDataset, export_real_copies
from apr_small.course import experiments, results
from apr_small.course.cli import main
from apr_small.data import SevenScenes
from apr_small.models import build_model
from apr_small.runspec import state_digest
from apr_small.train import CheckpointError, fit, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
KW = dict(steps=2, batch_size=16)
SCALE = 1.0  # read by scaled_input as a global


def scaled_input(batch):
    return batch["image"] * SCALE


def tiny():
    return build_model("posenet", "tiny")


@pytest.fixture(scope="module")
def data():
    return PoseColourDataset(48, 16, seed=0), PoseColourDataset(16, 16, seed=1)


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    return tmp_path


def _run(name, build, train, test, **kw):
    return experiments.train_and_evaluate(name, build, train, test, **dict(KW, **kw))


def _poison(path: Path) -> None:
    """Change the weights of a checkpoint and write it back with a valid header (its sha256 recomputed)."""
    state = load_checkpoint(path)
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name] = state["model"][name] + 0.5
    save_checkpoint(path, state)


def test_an_identical_run_is_served_from_the_cache(home, data):
    a = _run("same", tiny, *data)
    b = _run("same", lambda: build_model("posenet", "tiny"), *data)  # another callable: another run
    c = _run("same", lambda: build_model("posenet", "tiny"), *data)  # the same code again: the same run
    assert not a.from_cache and not b.from_cache and c.from_cache and c.checkpoint_dir == b.checkpoint_dir
    assert results.load_result("same")["config"]["weights"] == state_digest(c.model)
    d = _run("same", tiny, *data)
    assert d.from_cache and d.checkpoint_dir == a.checkpoint_dir


def test_a_dropout_rate_held_as_a_plain_attribute_is_another_run(home, data, monkeypatch):
    from apr_small.models import posenet

    def with_dropout(p):
        def build():
            m = build_model("posenet", "tiny")
            m.head.dropout = p
            return m
        return build

    a = _run("drop", with_dropout(0.1), *data)
    b = _run("drop", with_dropout(0.9), *data)  # the probe's case: the same weights, another dropout
    assert not b.from_cache and b.checkpoint_dir != a.checkpoint_dir
    # the same build callable, the same weights: only the model's own attribute differs
    base = _run("drop2", tiny, *data)
    monkeypatch.setattr(posenet, "TINY", dataclasses.replace(posenet.TINY, dropout=0.9))
    other = _run("drop2", tiny, *data)
    assert other.model.head.dropout == 0.9 and state_digest(base.model) != state_digest(other.model)
    assert not other.from_cache and other.checkpoint_dir != base.checkpoint_dir


def test_another_initialisation_is_another_run(home, data, monkeypatch):
    a = _run("init", tiny, *data)
    normal = torch.nn.init.normal_
    monkeypatch.setattr(torch.nn.init, "kaiming_normal_", lambda t, *a, **k: normal(t, 0.0, 0.01))
    b = _run("init", tiny, *data)  # the same build callable and model settings, other initial weights
    assert not b.from_cache and b.checkpoint_dir != a.checkpoint_dir


def test_a_global_read_by_input_fn_is_part_of_the_run(home, data, monkeypatch):
    a = _run("glob", tiny, *data, input_fn=scaled_input)
    monkeypatch.setattr(sys.modules[__name__], "SCALE", 0.5)
    b = _run("glob", tiny, *data, input_fn=scaled_input)
    assert not b.from_cache and b.checkpoint_dir != a.checkpoint_dir
    monkeypatch.setattr(sys.modules[__name__], "SCALE", 1.0)
    assert _run("glob", tiny, *data, input_fn=scaled_input).from_cache


def test_edited_real_images_are_another_run_and_their_digests_are_cached(home, monkeypatch):
    from apr_small.data import files

    seven, _ = export_real_copies(home / "real")

    def splits():
        return [SevenScenes(seven, "office", s, image_size=16, depth=False) for s in ("train", "test")]

    a = _run("real", tiny, *splits())
    calls = []
    scan = files.scan_file
    monkeypatch.setattr(files, "scan_file", lambda path: calls.append(Path(path).name) or scan(path))
    assert _run("real", tiny, *splits()).from_cache and calls == []  # unchanged files are not read again
    for path in sorted((seven / "office").glob("seq-0[12]/*.color.png")):
        cv2.imwrite(str(path), 255 - cv2.imread(str(path)))  # every training image inverted
    b = _run("real", tiny, *splits())
    assert not b.from_cache and b.checkpoint_dir != a.checkpoint_dir
    assert len(calls) == 8  # the eight edited files, hashed once (the test split's build reuses them)


def test_the_resume_guard_names_a_changed_setting_and_origin(data, tmp_path):
    train, _ = data
    kw = dict(epochs=1, batch_size=16, progress=False, checkpoint_dir=tmp_path)
    torch.manual_seed(0)
    fit(tiny(), train, origin={"init": "aaaa"}, **kw)
    torch.manual_seed(0)
    m = tiny()
    m.head.dropout = 0.9
    with pytest.raises(CheckpointError, match=r"different run: model\.modules\.head\.dropout \(checkpoint: 0\.1, "
                                              r"now: 0\.9\)"):
        fit(m, train, origin={"init": "aaaa"}, **kw)
    with pytest.raises(CheckpointError, match=r"origin\.init \(checkpoint: \"aaaa\", now: \"bbbb\"\)"):
        fit(tiny(), train, origin={"init": "bbbb"}, **kw)
    assert fit(tiny(), train, origin={"init": "aaaa"}, **kw).resumed_at == 1


def test_a_poisoned_checkpoint_is_refused_on_the_chapter_route(home, data):
    a = _run("poison", tiny, *data)
    ckpt = a.checkpoint_dir / "last.pt"
    record = results.results_dir() / "poison.json"
    before = record.read_text()
    _poison(ckpt)
    with pytest.raises(CheckpointError, match=rf"checkpoint {ckpt} of a finished run holds weights .* it was changed "
                                              r"after training"):
        _run("poison", tiny, *data)
    (a.checkpoint_dir / experiments.WEIGHTS_NAME).unlink()  # the recorded result still knows the weights
    with pytest.raises(CheckpointError, match=r"the run's recorded result"):
        _run("poison", tiny, *data)
    assert record.read_text() == before


def test_a_poisoned_checkpoint_is_refused_by_the_command_line(home, capsys):
    out = home / "out"
    args = ["--model", "posenet", "--scene", "office", "--budget", "smoke", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    result = out / "posenet_office_seed0.json"
    assert main(args + ["--resume"]) == 0  # a finished run, unchanged: served
    before = result.read_text()
    _poison(out / "checkpoints" / "posenet_office_seed0" / "last.pt")
    capsys.readouterr()
    assert main(args + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "changed after training" in err and "Traceback" not in err
    assert result.read_text() == before


def test_run_keys_are_the_same_in_every_process(tmp_path):
    """The book shares runs between chapters, each in its own kernel: a key must not depend on the process."""
    code = ("import json\n"
            "from apr_small.config import budget_scope\n"
            "from apr_small.course import experiments\n"
            "from apr_small.models import build_model\n"
            "WIDTHS = {'a', 'b', 'c'}\n"
            "build = lambda: build_model('posenet', 'tiny') if WIDTHS else None\n"
            "with budget_scope('smoke'):\n"
            "    train, test = experiments.scene_data('office')\n"
            "    keys = [experiments.protocol_plan('posenet', 'office').key,\n"
            "            experiments.plan_run('x', build, train, test, steps=2).key]\n"
            "print(json.dumps(keys))\n")
    keys = []
    for seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=seed, APR_SMALL_HOME=str(tmp_path / "home"))
        out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                             check=True)
        keys.append(out.stdout.strip().splitlines()[-1])
    assert keys[0] == keys[1]
