"""Centred windows (chapter 11): MapNet's [-k, 0, +k] window on every frame, and centre-only scoring."""

import math

import pytest
import torch
import torch.nn as nn

from apr_small.course import experiments
from apr_small.data.samplers import (CentredWindows, SequenceDataset, centred_windows, evaluate_centres,
                                     predict_centres)
from apr_small.evaluate import pose_metrics
from apr_small.geometry import quat_from_axis_angle


class FramesDataset(torch.utils.data.Dataset):
    """Two sequences (5 and 4 frames), stored out of order; each image is filled with its dataset index."""

    def __init__(self):
        self.seq = torch.tensor([7, 7, 7, 3, 3, 7, 3, 3, 7])
        self.frame = torch.tensor([2, 0, 1, 10, 11, 3, 12, 13, 4])
        n = len(self.seq)
        self.t = torch.stack([torch.arange(n).float(), torch.zeros(n), torch.ones(n)], -1)
        self.q = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0]).expand(n, 3), 0.1 * torch.arange(n).float())

    def __len__(self):
        return len(self.seq)

    def __getitem__(self, i):
        return {"image": torch.full((3, 2, 2), float(i)), "t": self.t[i], "q": self.q[i],
                "seq": int(self.seq[i]), "frame": int(self.frame[i])}


def _by_frame(ds, s):
    """Dataset indices of sequence ``s`` in frame order."""
    idx = [i for i in range(len(ds)) if int(ds.seq[i]) == s]
    return sorted(idx, key=lambda i: int(ds.frame[i]))


def test_every_frame_is_the_centre_of_its_row_and_windows_stay_in_their_sequence():
    ds = FramesDataset()
    for ends in ("clamp", "reflect"):
        for T, skip in ((1, 1), (3, 1), (3, 2), (5, 1)):
            w = centred_windows(ds.seq, ds.frame, T, skip, ends)
            assert w.shape == (len(ds), T)
            assert torch.equal(w[:, T // 2], torch.arange(len(ds)))
            assert torch.equal(ds.seq[w], ds.seq[:, None].expand(-1, T))


def test_interior_windows_are_mapnet_offsets_and_ends_clamp_or_reflect():
    ds = FramesDataset()
    s7 = _by_frame(ds, 7)   # frames 0..4 -> indices [1, 2, 0, 5, 8]
    assert s7 == [1, 2, 0, 5, 8]
    w = centred_windows(ds.seq, ds.frame, T=3, skip=1, ends="clamp")
    assert w[0].tolist() == [2, 0, 5]                         # frame 2: frames 1, 2, 3
    w2 = centred_windows(ds.seq, ds.frame, T=3, skip=2, ends="clamp")
    assert w2[0].tolist() == [1, 0, 8]                        # frame 2: frames 0, 2, 4
    assert w2[1].tolist() == [1, 1, 0]                        # frame 0: clamped to 0, 0, 2
    assert w2[8].tolist() == [0, 8, 8]                        # frame 4: 2, 4, clamped 4
    r2 = centred_windows(ds.seq, ds.frame, T=3, skip=2, ends="reflect")
    assert r2[1].tolist() == [0, 1, 0]                        # frame 0: -2 -> 2, 0, 2
    assert r2[8].tolist() == [0, 8, 0]                        # frame 4: 2, 4, 6 -> 2
    s3 = _by_frame(ds, 3)   # frames 10..13 -> [3, 4, 6, 7]
    r5 = centred_windows(ds.seq, ds.frame, T=5, skip=3, ends="reflect")
    # positions -6, -3, 0, 3, 6 of a 4-frame sequence: -6 -> 6 -> 0 (mirrored at both ends), -3 -> 3, 6 -> 0
    assert r5[3].tolist() == [s3[0], s3[3], s3[0], s3[3], s3[0]]
    c5 = centred_windows(ds.seq, ds.frame, T=5, skip=3, ends="clamp")
    assert c5[3].tolist() == [s3[0], s3[0], s3[0], s3[3], s3[3]]


def test_bad_arguments_raise():
    ds = FramesDataset()
    with pytest.raises(ValueError, match="odd"):
        centred_windows(ds.seq, ds.frame, T=4)
    with pytest.raises(ValueError, match="skip"):
        centred_windows(ds.seq, ds.frame, T=3, skip=0)
    with pytest.raises(ValueError, match="ends"):
        centred_windows(ds.seq, ds.frame, T=3, ends="wrap")
    with pytest.raises(ValueError, match="same length"):
        centred_windows(ds.seq, ds.frame[:-1], T=3)


def test_dataset_items_stack_the_window_frames():
    ds = FramesDataset()
    cw = CentredWindows(ds, T=3, skip=1)
    assert len(cw) == len(ds) and cw.centre == 1
    item = cw[0]
    assert item["image"].shape == (3, 3, 2, 2)
    assert item["image"][:, 0, 0, 0].tolist() == [2.0, 0.0, 5.0]
    assert torch.equal(item["t"][1], ds.t[0])
    # the same frames as SequenceDataset's forward windows, where a forward window fits
    fwd = SequenceDataset(ds, T=3, skip=1)
    centred = {tuple(r) for r in cw.windows.tolist()}
    assert {tuple(r) for r in fwd.windows.tolist()} <= centred


class CentreProbe(nn.Module):
    """Predicts t = (mean of the image values of each frame, slot index, 0): reveals which frame and slot is scored."""

    def forward(self, x):
        B, T = x.shape[:2]
        v = x.flatten(2).mean(-1)                                            # (B, T)
        slot = torch.arange(T, dtype=x.dtype).expand(B, T)
        t = torch.stack([v, slot, torch.zeros_like(v)], -1)
        q = torch.zeros(B, T, 4)
        q[..., 0] = 1
        return {"t": t, "q": q}


def test_predict_centres_keeps_only_the_centre_slot_once_per_frame_in_base_order():
    ds = FramesDataset()
    p = predict_centres(CentreProbe(), ds, T=5, skip=1, batch_size=4)
    assert p["t_pred"].shape == (len(ds), 3) and p["q_pred"].shape == (len(ds), 4)
    assert torch.equal(p["t_pred"][:, 0], torch.arange(len(ds)).double())  # frame i predicted from its own window
    assert torch.all(p["t_pred"][:, 1] == 2)                                 # ... at the centre slot
    assert torch.allclose(p["t_true"], ds.t.double()) and torch.allclose(p["q_true"], ds.q.double())


def test_evaluate_centres_equals_pose_metrics_of_the_centre_predictions():
    ds = FramesDataset()
    m = evaluate_centres(CentreProbe(), ds, T=3, skip=2)
    t_hat = torch.stack([torch.arange(len(ds)).double(), torch.ones(len(ds)).double(),
                         torch.zeros(len(ds)).double()], -1)
    q_hat = torch.tensor([1.0, 0, 0, 0]).double().expand(len(ds), 4)
    ref = pose_metrics(t_hat, q_hat, ds.t, ds.q)
    assert m["n"] == len(ds)
    assert m["t_err_m"] == pytest.approx(ref["t_err_m"]) and m["r_err_deg"] == pytest.approx(ref["r_err_deg"])
    assert m["median_t_m"] == pytest.approx(math.sqrt(2.0))


def test_predict_centres_restores_training_mode():
    model = CentreProbe().train()
    predict_centres(model, FramesDataset(), T=3)
    assert model.training


def test_train_and_evaluate_uses_evaluate_fn_and_keys_it(tmp_path, monkeypatch):
    from apr_small.models import build_model
    from apr_small.models.transapr import transapr_loss

    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path))
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    ds = FramesDataset()
    build = lambda: build_model("transapr", "tiny", d=16, heads=2, ffn=16)  # noqa: E731
    kw = dict(loss=transapr_loss(), epochs=1, batch_size=2, record=False)
    r = experiments.train_and_evaluate("centred_probe", build, SequenceDataset(ds, T=3), ds,
                                       evaluate_fn=lambda m, d: evaluate_centres(m, d, T=3), **kw)
    assert r.metrics["n"] == len(ds)
    plain = experiments.train_and_evaluate("centred_probe", build, SequenceDataset(ds, T=3),
                                           SequenceDataset(ds, T=3), **kw)
    assert plain.metrics["n"] == 3 * len(SequenceDataset(ds, T=3))   # the flattened default: every slot
    assert r.checkpoint_dir != plain.checkpoint_dir


def test_every_k_covers_each_frame_once_as_a_centre_over_k_epochs():
    ds = FramesDataset()                     # sequences of 5 and 4 frames
    cw = CentredWindows(ds, T=3, skip=1, every=2)
    assert len(cw) == 3 + 2                  # ceil(5/2) + ceil(4/2), the same in every epoch
    seen = []
    for e in range(2):
        cw.set_epoch(e)
        assert len(cw) == 5
        seen += [int(cw[i]["image"][1, 0, 0, 0]) for i in range(len(cw))]
    assert sorted(set(seen)) == list(range(len(ds)))          # every frame a centre
    assert len(seen) == len(ds) + 1                          # the 5-frame sequence repeats its last frame once
    cw.set_epoch(2)
    assert torch.equal(cw.centres_of_epoch(2), cw.centres_of_epoch(0))
    with pytest.raises(ValueError, match="every"):
        CentredWindows(ds, T=3, every=0)


def test_the_run_description_does_not_depend_on_the_epoch():
    from apr_small.runspec import describe

    cw = CentredWindows(FramesDataset(), T=3, skip=1, every=2)
    before = describe(cw)
    cw.set_epoch(1)
    assert describe(cw) == before
    assert describe(CentredWindows(FramesDataset(), T=3, skip=1, every=3)) != before
