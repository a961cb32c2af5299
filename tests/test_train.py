"""Training engine: learning, determinism, bit-identical resume, checkpoints, learning-rate groups."""

import pytest
import torch

from _fake_data import PoseColourDataset
from apr_small.losses import HomoscedasticLoss, posenet_loss
from apr_small.models import build_model
from apr_small.train import CHECKPOINT_NAME, History, fit, load_checkpoint, param_groups

torch.set_num_threads(2)


def _model(seed=0):
    torch.manual_seed(seed)
    return build_model("posenet", "tiny")


@pytest.fixture(scope="module")
def data():
    return PoseColourDataset(48, 16, seed=0), PoseColourDataset(16, 16, seed=1)


def _same(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    return all(torch.equal(sa[k], sb[k]) for k in sa)


def test_fit_learns_and_records(data, tmp_path):
    train, val = data
    m = _model()
    h = fit(m, train, val, epochs=6, batch_size=16, lr=3e-3, seed=0, progress=False, checkpoint_dir=tmp_path)
    assert isinstance(h, History) and h.epochs == 6 and h.epoch == list(range(1, 7))
    assert h.train_loss[-1] < h.train_loss[0]
    assert set(h.val[-1]) >= {"median_t_m", "median_r_deg", "mean_t_m", "mean_r_deg", "acc_5cm_5deg"}
    assert h.s_t[-1] != 0.0 and h.s_q[-1] != -3.0  # the loss weights were trained
    assert h.lr[-1] < h.lr[0]  # cosine schedule
    assert all(b >= a for a, b in zip(h.time_s, h.time_s[1:]))
    state = load_checkpoint(tmp_path / CHECKPOINT_NAME)  # weights_only=True
    assert state["epoch"] == 6 and set(state) >= {"model", "optimizer", "scheduler", "loss", "rng", "history"}
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    # a finished run is loaded, not trained again
    m2 = _model(seed=5)
    h2 = fit(m2, train, val, epochs=6, batch_size=16, lr=3e-3, seed=0, progress=False, checkpoint_dir=tmp_path)
    assert h2.train_loss == h.train_loss and _same(m, m2)
    # a different run in the same folder is refused
    with pytest.raises(ValueError, match="different run"):
        fit(_model(), train, epochs=6, batch_size=16, lr=1e-2, seed=0, progress=False, checkpoint_dir=tmp_path)


def test_same_seed_same_weights(data):
    train, _ = data
    a, b = _model(), _model()
    fit(a, train, epochs=2, batch_size=16, seed=3, progress=False)
    fit(b, train, epochs=2, batch_size=16, seed=3, progress=False)
    assert _same(a, b)


class _Crash(Exception):
    pass


def test_resume_is_bit_identical(data, tmp_path):
    train, val = data
    kw = dict(epochs=4, batch_size=16, lr=3e-3, backbone_lr=1e-3, seed=1, progress=False, val_set=val,
              weight_decay=1e-4, schedule="step")
    ref, ref_loss = _model(), HomoscedasticLoss()
    h_ref = fit(ref, train, loss=ref_loss, **kw)

    def crash(epoch, history):
        if epoch == 2:
            raise _Crash

    m, loss = _model(), HomoscedasticLoss()
    with pytest.raises(_Crash):
        fit(m, train, loss=loss, checkpoint_dir=tmp_path, callback=crash, **kw)
    assert load_checkpoint(tmp_path / CHECKPOINT_NAME)["epoch"] == 2
    # a fresh process would rebuild the model and the loss from scratch
    m, loss = _model(seed=9), HomoscedasticLoss()
    torch.manual_seed(1234)  # unrelated global state must not matter
    h = fit(m, train, loss=loss, checkpoint_dir=tmp_path, **kw)
    assert _same(ref, m)
    assert torch.equal(ref_loss.s_t, loss.s_t) and torch.equal(ref_loss.s_q, loss.s_q)
    assert h.train_loss == h_ref.train_loss and h.epochs == 4
    assert h_ref.resumed_at == 0 and h.resumed_at == 2          # epochs done when the call began
    assert "resumed_at" not in h.as_dict()                      # the call, not the run: not stored
    assert fit(_model(), train, loss=HomoscedasticLoss(), checkpoint_dir=tmp_path, **kw).resumed_at == 4


def test_param_groups_and_plain_loss(data):
    train, _ = data
    m = _model()
    loss = HomoscedasticLoss()
    groups = param_groups(m, 1e-3, 1e-4, 5e-4, loss)
    names = {g["name"]: g for g in groups}
    assert names["backbone"]["lr"] == 1e-4 and names["head"]["lr"] == 1e-3 and names["loss"]["weight_decay"] == 0.0
    n_model = sum(p.numel() for g in groups[:2] for p in g["params"])
    assert n_model == sum(p.numel() for p in m.parameters())
    # a plain function as loss, no schedule, augmentation with a generator
    seen = []

    def augment(images, generator):
        seen.append(images.shape)
        return (images + 0.01 * torch.randn(images.shape, generator=generator)).clamp(0, 1)

    h = fit(m, train, loss=lambda p, t: posenet_loss(p, t, beta=10.0), epochs=2, batch_size=16, schedule=None,
            augment=augment, progress=False)
    assert h.epochs == 2 and h.s_t[-1] is None and len(seen) == 2 * 3 and h.lr == [1e-3, 1e-3]
    with pytest.raises(ValueError, match="schedule"):
        fit(m, train, epochs=1, schedule="linear", progress=False)


def test_a_run_needs_a_length(data):
    """No default number of epochs (it depended on the budget): epochs or max_steps must be given."""
    train, _ = data
    with pytest.raises(ValueError, match="epochs=... or max_steps="):
        fit(_model(), train, progress=False)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        fit(_model(), train, max_steps=0, progress=False)
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        fit(_model(), train, epochs=0, progress=False)


def test_schedule_rules():
    import math

    from apr_small.train.schedule import EpochCosine, cosine, step_size, steps_per_epoch, steps_to_epochs

    assert cosine(0, 10) == 1.0 and cosine(10, 10) == pytest.approx(0.01) and cosine(5, 10) == pytest.approx(0.505)
    assert cosine(3, 7) == 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 3 / 7))   # bit for bit, as fit used it
    assert EpochCosine(4)(9) == cosine(4, 4)                                       # held at the floor after the run
    assert [step_size(e) for e in (1, 2, 3, 30)] == [1, 1, 2, 20]
    assert steps_per_epoch(100, 32) == 3 and steps_per_epoch(32, 32) == 1 and steps_per_epoch(5, 32) == 1
    assert steps_to_epochs(7, 100, 32) == 3


def test_max_steps_stops_exactly_and_decays_the_cosine_per_step():
    """fit(max_steps=N) takes exactly N optimisation steps (the last epoch cut short), and the
    cosine factor reaches its floor at the last step, not at the last whole epoch."""
    import math

    from _fake_data import PoseColourDataset
    from apr_small.models import build_model
    from apr_small.train import fit

    data = PoseColourDataset(40, 16, seed=0)          # 40 frames at batch 8: 5 steps per epoch
    model = build_model("posenet", "tiny")
    seen = []
    orig = torch.optim.Adam.step

    def counting_step(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return orig(self, *a, **k)

    torch.optim.Adam.step = counting_step
    try:
        h = fit(model, data, max_steps=12, batch_size=8, lr=1e-2, seed=0, progress=False)
    finally:
        torch.optim.Adam.step = orig
    assert len(seen) == 12 and h.epoch == [1, 2, 3]       # 5 + 5 + 2 steps
    expected = [1e-2 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * i / 12))) for i in range(12)]
    assert seen == pytest.approx(expected, rel=1e-9)
    with pytest.raises(ValueError, match="epochs"):
        fit(model, data, max_steps=12, epochs=5, batch_size=8, progress=False)
