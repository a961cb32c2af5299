"""No silent wrong results in training: checkpoint integrity, complete resume checks, divergence,
unreadable checkpoints, stale temporaries, file modes, set_epoch, unwritable folders (issue 11)."""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from _fake_data import PoseColourDataset
from apr_small.data import Augment
from apr_small.losses import HomoscedasticLoss
from apr_small.models import build_model
from apr_small.io import atomic_write, atomic_write_text
from apr_small.course.results import save_result
from apr_small.train import (CHECKPOINT_NAME, CheckpointError, TrainingDiverged, fit, load_checkpoint,
                             save_checkpoint)

torch.set_num_threads(1)
KW = dict(epochs=1, batch_size=16, lr=3e-3, seed=0, progress=False)


def _model(seed=0):
    torch.manual_seed(seed)
    return build_model("posenet", "tiny")


@pytest.fixture(scope="module")
def train():
    return PoseColourDataset(32, 16, seed=0)


def _images_times(scale):
    return lambda images, generator: images * scale


def _input_image(batch):
    return batch["image"]


def _input_flipped(batch):
    return batch["image"].flip(-1)


# ----------------------------------------------------------------------------- 1. corrupted bytes


def test_checkpoint_with_flipped_bytes_is_refused(train, tmp_path):
    fit(_model(), train, checkpoint_dir=tmp_path, **KW)
    path = tmp_path / CHECKPOINT_NAME
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 16] = bytes(b ^ 0xFF for b in raw[mid:mid + 16])
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="sha256") as err:
        fit(_model(), train, checkpoint_dir=tmp_path, **KW)
    assert str(path) in str(err.value) and "resume=False" in str(err.value)
    # resume=False starts afresh and writes a valid checkpoint again
    fit(_model(), train, checkpoint_dir=tmp_path, resume=False, **KW)
    assert load_checkpoint(path)["epoch"] == 1


# ----------------------------------------------------------------------------- 5. unreadable files


@pytest.mark.parametrize("content", [b"", "truncated", b"this is a text file, not a checkpoint\n", "torch.save"])
def test_unreadable_checkpoint_gives_one_clear_message(train, tmp_path, content):
    path = tmp_path / CHECKPOINT_NAME
    if content == "truncated":
        save_checkpoint(path, {"epoch": 1, "model": _model().state_dict()})
        content = path.read_bytes()[: path.stat().st_size // 2]
    elif content == "torch.save":  # a plain torch file without our checksum
        torch.save({"epoch": 1}, path)
        content = path.read_bytes()
    path.write_bytes(content)
    for call in (lambda: load_checkpoint(path), lambda: fit(_model(), train, checkpoint_dir=tmp_path, **KW)):
        with pytest.raises(CheckpointError) as err:
            call()
        msg = str(err.value)
        assert str(path) in msg and "Delete it" in msg and "resume=False" in msg
        assert "weights_only" not in msg and err.value.__cause__ is None and err.value.__context__ is None


def test_checkpoint_round_trip_keeps_tensors_exactly(tmp_path):
    state = {"epoch": 3, "model": _model().state_dict(), "note": "x"}
    back = load_checkpoint(save_checkpoint(tmp_path / "c.pt", state))
    assert back["epoch"] == 3 and back["note"] == "x"
    assert all(torch.equal(back["model"][k], v) for k, v in state["model"].items())


# ----------------------------------------------------------------------------- 2. complete resume checks


@pytest.fixture(scope="module")
def finished(train, tmp_path_factory):
    """A finished one-epoch run and the arguments it was trained with."""
    folder = tmp_path_factory.mktemp("finished")
    args = dict(loss=HomoscedasticLoss(), augment=_images_times(1.0), input_fn=_input_image, grad_clip=None)
    model = _model()
    history = fit(model, train, checkpoint_dir=folder, **args, **KW)
    return folder, args, history, model


@pytest.mark.parametrize("change, key", [
    (dict(grad_clip=1.0), "grad_clip"),
    (dict(loss=HomoscedasticLoss(rotation="dot")), "loss"),
    (dict(loss=HomoscedasticLoss(s_q=-2.0)), "loss"),
    (dict(loss=HomoscedasticLoss(learn=False)), "loss"),
    (dict(train=PoseColourDataset(32, 16, seed=7)), "train"),  # same length, other scene
    (dict(augment=_images_times(0.5)), "augment"),  # the same lambda, another constant
    (dict(augment=None), "augment"),
    (dict(input_fn=_input_flipped), "input_fn"),
])
def test_resume_refuses_any_changed_argument(train, finished, change, key):
    folder, args, history, _ = finished
    args = dict(args, **change)
    data = args.pop("train", train)
    with pytest.raises(CheckpointError, match="different run") as err:
        fit(_model(), data, checkpoint_dir=folder, **args, **KW)
    assert re.search(rf"(^|: |; ){key}(\.[\w.]+)? \(checkpoint: ", str(err.value)), str(err.value)
    assert str(folder / CHECKPOINT_NAME) in str(err.value)


def test_resume_with_the_same_arguments_returns_the_finished_run(train, finished):
    folder, args, history, model = finished
    # fresh objects equal to the original ones: the description, not the identity, decides
    again = dict(args, loss=HomoscedasticLoss(), augment=_images_times(1.0))
    m2 = _model(seed=3)
    h2 = fit(m2, train, checkpoint_dir=folder, **again, **KW)
    assert h2.train_loss == history.train_loss
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), m2.state_dict().values()))


# ----------------------------------------------------------------------------- 4. divergence


def test_huge_learning_rate_raises_divergence_not_a_quaternion_error(train):
    val = PoseColourDataset(16, 16, seed=1)
    with pytest.raises(TrainingDiverged,
                       match=r"training diverged at epoch \d+, step \d+ \(loss = .*\); lower the learning rate"):
        fit(_model(), train, val, **dict(KW, lr=1e6, epochs=3))


def test_divergence_keeps_the_last_good_checkpoint(train, tmp_path):
    calls = []

    def loss(pred, batch):  # forced divergence: a NaN loss at the second step of epoch 2
        calls.append(1)
        value = HomoscedasticLoss(learn=False)(pred, batch)
        return value * float("nan") if len(calls) == 4 else value

    kw = dict(KW, epochs=3)  # 32 frames, batch 16: two steps per epoch
    with pytest.raises(TrainingDiverged, match=r"epoch 2, step 2 \(loss = nan\); lower the learning rate") as err:
        fit(_model(), train, loss=loss, checkpoint_dir=tmp_path, **kw)
    assert "epoch 1" in str(err.value) and str(tmp_path / CHECKPOINT_NAME) in str(err.value)
    state = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert state["epoch"] == 1 and all(torch.isfinite(v).all() for v in state["model"].values())


def test_non_finite_weights_are_never_checkpointed(train, tmp_path):
    class Poison(torch.nn.Module):  # a loss whose parameter becomes inf after the first epoch's steps
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.tensor(1.0))
            self.n = 0

        def forward(self, pred, batch):
            self.n += 1
            if self.n == 2:
                with torch.no_grad():
                    self.w.fill_(float("inf"))
                return (pred["t"] - batch["t"]).abs().mean() + 0 * self.w.clamp(max=0.0)
            return (pred["t"] - batch["t"]).abs().mean() * self.w

    with pytest.raises(TrainingDiverged, match=r"epoch 1, step 2 .*Poison.w is not finite"):
        fit(_model(), train, loss=Poison(), checkpoint_dir=tmp_path, **dict(KW, schedule=None))
    assert not (tmp_path / CHECKPOINT_NAME).exists()


# ----------------------------------------------------------------------------- set_epoch


class _RecordingAugment:
    def __init__(self):
        self._epochs = []  # private: not part of the run's description

    def set_epoch(self, epoch):
        self._epochs.append(epoch)

    def __call__(self, item, index=0):
        return item


class _AugmentedSet(PoseColourDataset):
    def __init__(self, augment):
        super().__init__(32, 16, seed=0)
        self.augment = augment

    def __getitem__(self, i):
        return self.augment(super().__getitem__(i), i)


class _Stop(Exception):
    pass


def test_fit_calls_set_epoch_every_epoch_also_after_resume(tmp_path):
    rec, batch_rec = _RecordingAugment(), _RecordingAugment()
    data = _AugmentedSet(rec)

    def stop(epoch, history):
        if epoch == 2:
            raise _Stop

    def batch_augment(images, generator):
        return images

    batch_augment.set_epoch = batch_rec.set_epoch  # fit's own augment gets set_epoch too
    with pytest.raises(_Stop):
        fit(_model(), data, checkpoint_dir=tmp_path, callback=stop, augment=batch_augment, **dict(KW, epochs=4))
    assert rec._epochs == [0, 1] and batch_rec._epochs == [0, 1]
    fit(_model(), data, checkpoint_dir=tmp_path, augment=batch_augment, **dict(KW, epochs=4))
    assert rec._epochs == [0, 1, 2, 3] and batch_rec._epochs == [0, 1, 2, 3]
    aug = Augment(crop=0.3, seed=1)
    fit(_model(), _AugmentedSet(aug), **dict(KW, epochs=3))
    assert aug.epoch == 2  # the crops of the last epoch were those of epoch 2, not of epoch 0


# ----------------------------------------------------------------------------- unwritable folder


def test_unwritable_checkpoint_dir_fails_before_training(train, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    steps = []

    def loss(pred, batch):
        steps.append(1)
        return (pred["t"] - batch["t"]).abs().mean()

    with pytest.raises(OSError, match="cannot write checkpoints into"):
        fit(_model(), train, loss=loss, checkpoint_dir=blocker / "run", **KW)
    assert steps == []  # not a single step was trained (and lost)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_read_only_checkpoint_dir_fails_before_training(train, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(PermissionError, match="cannot write checkpoints into"):
            fit(_model(), train, checkpoint_dir=folder, **KW)
    finally:
        folder.chmod(0o700)


# ----------------------------------------------------------------------------- 6. stale temporaries

_KILLED_WRITER = """
import os, signal, sys
from apr_small.io import atomic_write

def write(f):
    f.write(b"x" * 100_000)
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)

atomic_write(sys.argv[1], write)
"""


def _temporaries(folder: Path, name: str) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.startswith(f".{name}.") and p.name.endswith(".tmp"))


def test_stale_temporaries_of_a_killed_writer_are_removed(tmp_path):
    target = tmp_path / "last.pt"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                       os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(target)], env=env)
    assert proc.returncode == -signal.SIGKILL
    left = _temporaries(tmp_path, "last.pt")
    assert len(left) == 1 and left[0].stat().st_size == 100_000 and not target.exists()
    host = left[0].name[len(".last.pt."):].split("-")[0]
    # temporaries that must survive: another target's, a live writer's, a recent one of unknown writer
    other = tmp_path / f".last.pt.sha256.{host}-999999999.zzzzzzzz.tmp"
    alive = tmp_path / f".last.pt.{host}-{os.getpid()}.abcdefgh.tmp"
    recent = tmp_path / ".last.pt.abcdefgh.tmp"  # tempfile's own name, as an older apr_small wrote
    ancient = tmp_path / ".last.pt.hgfedcba.tmp"
    for p in (other, alive, recent, ancient):
        p.write_bytes(b"x")
    os.utime(ancient, (0, 0))  # untouched for decades: stale whoever wrote it
    save_checkpoint(target, {"epoch": 1})
    assert _temporaries(tmp_path, "last.pt") == sorted([other, alive, recent])
    assert load_checkpoint(target)["epoch"] == 1


# ----------------------------------------------------------------------------- 7. file modes


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_written_files_follow_the_umask(tmp_path, monkeypatch, umask, mode):
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    old = os.umask(umask)
    try:
        paths = [save_checkpoint(tmp_path / "last.pt", {"epoch": 1}), save_result("mode_test", {"x": 1.0}),
                 atomic_write(tmp_path / "cache.bin", lambda f: f.write(b"data"))]
        atomic_write_text(tmp_path / "m.json", json.dumps({}))
        paths.append(tmp_path / "m.json")
    finally:
        os.umask(old)
    for p in paths:
        assert p.stat().st_mode & 0o777 == mode, p
