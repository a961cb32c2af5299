"""A small, seeded, resumable training engine for pose regressors (plain PyTorch).

:func:`fit` trains a model whose forward returns ``{"t", "q"}`` on a dataset of dicts
(``image``, ``t``, ``q``, ...; see :mod:`apr_small.data`). It is four pieces, run in turn:

* :func:`setup`: checks the arguments and builds a :class:`Run`: the model on its device,
  Adam with named parameter groups (:func:`param_groups`: ``model.backbone`` at
  ``backbone_lr``, the rest at ``lr``, the loss module's ``s_t``, ``s_q`` at ``loss_lr``
  without weight decay), the schedule (:mod:`apr_small.train.schedule`), the DDP group
  (:mod:`apr_small.train.distributed`), and the state of an interrupted run, resumed from
  its checkpoint (:mod:`apr_small.train.checkpoint`);
* :func:`train_epoch`: one pass over the training set, one optimisation step per batch;
* :func:`validate`: the median errors on the validation set (:func:`apr_small.evaluate.predict`);
* :func:`save_epoch`: the checkpoint, written atomically after every epoch.

A run that is interrupted and started again with the same arguments resumes and ends with
bit-identical weights; a finished run is not trained again (its weights are loaded and its
:class:`History` returned). "The same arguments" is the run's description
(:mod:`apr_small.runspec`): the datasets, the loss with its settings, ``augment``,
``input_fn``, ``grad_clip`` and every other argument that changes the result; a checkpoint
of another run is refused, naming what differs. Divergence is caught: a non-finite loss,
prediction or weight, or degenerate validation predictions, raise :class:`TrainingDiverged`
(epoch, step, loss) and the last good checkpoint is kept.

Determinism: at the start of epoch ``e`` the engine seeds torch's global generator and the
data-loader shuffling with a number derived from ``(seed, e)``, so dropout, the shuffling
order and ``augment`` depend only on ``seed`` and the epoch, not on whether the run was
resumed. (It therefore changes torch's global random state.) A run's length is a number of
epochs or of optimisation steps, never wall-clock time.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from ..evaluate import pose_metrics, predict
from ..losses import HomoscedasticLoss
from . import distributed as ddp
from .checkpoint import (CHECKPOINT_NAME, FORMAT, check_same_run, load_checkpoint, probe_writable, rng_state,
                         run_spec, save_checkpoint, set_rng_state, spec_fingerprint)
from .schedule import SCHEDULES, cosine, epoch_scheduler, set_lr, steps_per_epoch, steps_to_epochs

__all__ = ["History", "Run", "fit", "setup", "train_epoch", "validate", "save_epoch", "param_groups",
           "TrainingDiverged"]


class TrainingDiverged(FloatingPointError):
    """Training produced a non-finite loss, prediction or weight (or degenerate predictions)."""


@dataclass
class History:
    """What :func:`fit` measured, one entry per epoch.

    ``train_loss``: mean training loss; ``val``: validation metrics (dict of scalars, e.g.
    ``median_t_m``, ``median_r_deg``) or ``None`` where not validated; ``s_t``/``s_q``: the
    learned loss weights at the end of the epoch (``None`` without them); ``lr``: learning
    rate of the head group; ``time_s``: cumulative training seconds (over resumes).
    ``resumed_at``: the epochs already done when this call of :func:`fit` began (0 for a fresh
    run, ``epochs`` for a finished one loaded from its checkpoint); it describes the call, not
    the run, so :meth:`as_dict` (the checkpoint's and the results' copy) leaves it out.
    """

    epoch: list = field(default_factory=list)
    train_loss: list = field(default_factory=list)
    val: list = field(default_factory=list)
    s_t: list = field(default_factory=list)
    s_q: list = field(default_factory=list)
    lr: list = field(default_factory=list)
    time_s: list = field(default_factory=list)
    resumed_at: int = field(default=0, compare=False)

    def as_dict(self) -> dict:
        """The per-epoch lists (not ``resumed_at``), as stored in checkpoints and results."""
        return {k: v for k, v in asdict(self).items() if k != "resumed_at"}

    @classmethod
    def from_dict(cls, d: dict, resumed_at: int = 0) -> "History":
        """The history of :meth:`as_dict`'s ``d``; missing lists are empty."""
        lists = [f.name for f in fields(cls) if f.name != "resumed_at"]
        return cls(**{k: list(d.get(k, [])) for k in lists}, resumed_at=resumed_at)

    @property
    def epochs(self) -> int:
        return len(self.epoch)

    def last_val(self) -> dict | None:
        """The most recent validation metrics, or None."""
        for v in reversed(self.val):
            if v is not None:
                return v
        return None

    def __repr__(self) -> str:
        loss = f"{self.train_loss[-1]:.4f}" if self.train_loss else "-"
        return f"History(epochs={self.epochs}, last train_loss={loss}, last val={self.last_val()})"


# ----------------------------------------------------------------------------- helpers


def _epoch_seed(seed: int, epoch: int) -> int:
    return (int(seed) * 1_000_003 + int(epoch) * 7919 + 12345) % (2**63 - 1)


def param_groups(model: nn.Module, lr: float, backbone_lr: float | None, weight_decay: float,
                 loss_fn: Any = None, loss_lr: float | None = None) -> list[dict]:
    """Optimizer parameter groups: ``model.backbone`` at ``backbone_lr``, the rest at ``lr``,
    the loss module's parameters at ``loss_lr`` (default ``lr``) without weight decay.
    Groups are named ``"backbone"``, ``"head"`` and ``"loss"``."""
    backbone = getattr(model, "backbone", None)
    bb_ids = {id(p) for p in backbone.parameters()} if isinstance(backbone, nn.Module) else set()
    bb = [p for p in model.parameters() if id(p) in bb_ids and p.requires_grad]
    head = [p for p in model.parameters() if id(p) not in bb_ids and p.requires_grad]
    groups = []
    if bb:
        groups.append({"name": "backbone", "params": bb, "lr": lr if backbone_lr is None else backbone_lr,
                       "weight_decay": weight_decay})
    if head:
        groups.append({"name": "head", "params": head, "lr": lr, "weight_decay": weight_decay})
    if isinstance(loss_fn, nn.Module):
        lp = [p for p in loss_fn.parameters() if p.requires_grad]
        if lp:
            groups.append({"name": "loss", "params": lp, "lr": lr if loss_lr is None else loss_lr,
                           "weight_decay": 0.0})
    if not groups:
        raise ValueError("fit: the model has no trainable parameter")
    return groups


def _head_index(optimizer) -> int:
    for i, g in enumerate(optimizer.param_groups):
        if g.get("name") == "head":
            return i
    return 0


def _to(batch: Any, device) -> Any:
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to(v, device) for v in batch)
    return batch


def _default_input(batch: dict) -> torch.Tensor:
    if not isinstance(batch, dict) or "image" not in batch:
        raise ValueError("fit: dataset items must be dicts with an 'image' entry (or pass input_fn=...)")
    return batch["image"]


def _check_writable(folder: Path) -> None:
    """:func:`probe_writable` before training, with an error that says what to pass instead."""
    try:
        probe_writable(folder)
    except OSError as err:
        raise type(err)(err.errno, f"fit: cannot write checkpoints into {folder} ({err.strerror or err}); "
                        "pass another checkpoint_dir (runs of apr_small.course.experiments are kept under "
                        "$APR_SMALL_HOME/runs)") from None


def _set_epoch(obj, epoch: int, _seen=None) -> None:
    """Call ``set_epoch(epoch)`` on ``obj`` and on the augmentations and base datasets it holds."""
    _seen = set() if _seen is None else _seen
    if obj is None or id(obj) in _seen:
        return
    _seen.add(id(obj))
    if callable(getattr(obj, "set_epoch", None)):
        obj.set_epoch(epoch)
    for name in ("augment", "base", "dataset"):
        _set_epoch(getattr(obj, name, None), epoch, _seen)
    for child in getattr(obj, "datasets", None) or ():
        _set_epoch(child, epoch, _seen)


def _nonfinite(tensors) -> bool:
    flags = [torch.isfinite(t).all() for t in tensors if torch.is_tensor(t) and t.is_floating_point()]
    return bool(flags) and not bool(torch.stack(flags).all())


def _bad_weights(*modules) -> str | None:
    for module in modules:
        if isinstance(module, nn.Module):
            for name, t in list(module.named_parameters()) + list(module.named_buffers()):
                if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                    return f"{type(module).__name__}.{name} is not finite"
    return None


def _bad_predictions(p: dict) -> str | None:
    if not (torch.isfinite(p["t_pred"]).all() and torch.isfinite(p["q_pred"]).all()):
        return "the validation predictions are not finite"
    if bool((p["q_pred"].norm(dim=-1) < 1e-6).any()):
        return "a predicted quaternion has (near) zero norm"
    return None


class _Step(nn.Module):
    """Model + loss in one module, so DDP averages the gradients of both (s_t, s_q included)."""

    def __init__(self, model: nn.Module, loss_fn: Callable, input_fn: Callable):
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn  # registered as a submodule when it is an nn.Module
        self.input_fn = input_fn

    def forward(self, batch: dict) -> tuple[torch.Tensor, Any]:
        pred = self.model(self.input_fn(batch))
        return self.loss_fn(pred, batch), pred


def _outputs(pred) -> list:
    """The tensors of a model's output (the values of its dict)."""
    return list(pred.values()) if isinstance(pred, dict) else [pred]


def _loss_scalars(loss_fn) -> tuple[float | None, float | None]:
    s_t, s_q = getattr(loss_fn, "s_t", None), getattr(loss_fn, "s_q", None)
    f = lambda s: float(s.detach()) if torch.is_tensor(s) and s.numel() == 1 else None  # noqa: E731
    return f(s_t), f(s_q)


# ----------------------------------------------------------------------------- the run


@dataclass
class Run:
    """Everything one call of :func:`fit` works with; :func:`setup` builds it.

    ``step_module`` is the model and the loss in one module (wrapped in DDP under
    ``group``), so that one backward pass trains both; ``batch_size`` is this process's
    share of the global batch; ``base_lrs`` are the groups' initial rates (for the per-step
    cosine); ``epoch`` counts the epochs done; ``good_epoch`` is the epoch of the last
    checkpoint written or read (kept when training diverges); ``elapsed`` the training
    seconds so far (over resumes).
    """

    model: nn.Module
    loss_fn: Callable
    input_fn: Callable
    augment: Callable | None
    train_set: Dataset
    val_set: Dataset | None
    step_module: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any
    base_lrs: list
    group: ddp.Group
    device: torch.device
    seed: int
    epochs: int
    max_steps: int | None
    schedule: str | None
    batch_size: int
    lr: float
    grad_clip: float | None
    channels_last: bool
    val_every: int
    val_batch_size: int
    checkpoint: Path | None
    spec_json: str
    fingerprint: str
    config: dict
    history: History
    epoch: int = 0
    good_epoch: int | None = None
    elapsed: float = 0.0

    @property
    def per_step_cosine(self) -> bool:
        """The cosine decays per optimisation step (a run of ``max_steps``), not per epoch."""
        return self.schedule == "cosine" and self.max_steps is not None

    def trained_parameters(self) -> list[nn.Parameter]:
        """Every parameter Adam trains (the model's and the loss module's), in group order."""
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    def diverged(self, epoch: int, step: int, loss: float, what: str) -> TrainingDiverged:
        """The error of a run that diverged at ``epoch`` (from 1), ``step`` (from 1 in the epoch)."""
        kept = ""
        if self.checkpoint is not None:
            kept = (f" The last good checkpoint (epoch {self.good_epoch}) is kept: {self.checkpoint}."
                    if self.good_epoch else " No checkpoint had been written.")
        return TrainingDiverged(f"training diverged at epoch {epoch}, step {step} (loss = {loss:.6g}); "
                                f"lower the learning rate (lr = {self.lr:g}) or set grad_clip. Cause: {what}.{kept}")


def _run_length(train_set: Dataset, epochs: int | None, max_steps: int | None, batch_size: int) -> int:
    """The number of epochs of a run given by ``epochs`` or by ``max_steps`` (the epochs that hold them)."""
    if epochs is None and max_steps is None:
        raise ValueError("fit: give the run's length, epochs=... or max_steps=... (optimisation steps)")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        needed = steps_to_epochs(max_steps, len(train_set), batch_size)
        if epochs not in (None, needed):
            per_epoch = steps_per_epoch(len(train_set), batch_size)
            raise ValueError(f"max_steps={max_steps} at {per_epoch} steps per epoch needs {needed} epochs, "
                             f"got epochs={epochs}; leave epochs unset")
        return needed
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    return epochs


def setup(model: nn.Module, train_set: Dataset, *, val_set: Dataset | None, loss: Callable | None,
          epochs: int | None, max_steps: int | None, lr: float, backbone_lr: float | None, weight_decay: float,
          batch_size: int, loss_lr: float | None, seed: int, schedule: str | None, checkpoint_dir,
          resume: bool, augment: Callable | None, device, distributed: bool | None, input_fn: Callable | None,
          val_every: int, val_batch_size: int, grad_clip: float | None, channels_last: bool,
          origin: dict | None = None, ddp_timeout: float = ddp.DDP_TIMEOUT_S) -> Run:
    """Check :func:`fit`'s arguments and build its :class:`Run`; resume the run's checkpoint if there is one.

    In order: the run's length; the DDP group; the model (and the loss module) on ``device``;
    Adam over :func:`param_groups` and the per-epoch scheduler; the run's description and
    fingerprint (:func:`~apr_small.train.checkpoint.run_spec`); with ``resume``, the weights,
    optimizer, scheduler, loss, history and random state of an existing checkpoint of the
    same run; the model and the loss wrapped together (in DDP under several processes). The
    checkpoint folder is checked to be writable before any step is trained.
    """
    epochs = _run_length(train_set, epochs, max_steps, batch_size)
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be 'cosine', 'step' or None, got {schedule!r}")
    if len(train_set) == 0:
        raise ValueError("fit: the training set is empty")
    device = torch.device(device)
    loss_fn = HomoscedasticLoss() if loss is None else loss
    input_fn = input_fn or _default_input
    group = ddp.start(device, distributed, ddp_timeout)

    model.to(device)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    if isinstance(loss_fn, nn.Module):
        loss_fn.to(device)
    torch.manual_seed(_epoch_seed(seed, -1))
    # fused: one kernel for all parameters instead of ~10 small ops per tensor; measured on the
    # 2-core build machine, a PoseNet-tiny batch-32 step 27 -> 22 ms (CA-Net tiny 70 -> 67 ms)
    optimizer = torch.optim.Adam(param_groups(model, lr, backbone_lr, weight_decay, loss_fn, loss_lr), fused=True)
    scheduler = epoch_scheduler(optimizer, schedule, epochs, per_step=max_steps is not None)
    base_lrs = [g["lr"] for g in optimizer.param_groups]

    config = dict(epochs=epochs, lr=lr, backbone_lr=backbone_lr, weight_decay=weight_decay, batch_size=batch_size,
                  seed=seed, schedule=schedule, world=group.world, grad_clip=grad_clip, val_every=val_every,
                  channels_last=channels_last)
    if loss_lr is not None:  # only when set, so the description of every other run is unchanged
        config["loss_lr"] = loss_lr
    if max_steps is not None:
        config["max_steps"] = max_steps
    spec_json, fingerprint = spec_fingerprint(run_spec(
        model, train=train_set, val=val_set, loss=loss_fn, augment=augment,
        input_fn=None if input_fn is _default_input else input_fn, origin=origin, **config))
    ckpt = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    history, start = History(), 0
    if ckpt is not None and resume and ckpt.exists():
        state = load_checkpoint(ckpt, map_location=device)
        check_same_run(ckpt, state, spec_json, fingerprint)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        if isinstance(loss_fn, nn.Module) and state.get("loss") is not None:
            loss_fn.load_state_dict(state["loss"])
        start = int(state["epoch"])
        history = History.from_dict(state["history"], resumed_at=start)
        set_rng_state(state["rng"])

    run = Run(model=model, loss_fn=loss_fn, input_fn=input_fn, augment=augment, train_set=train_set,
              val_set=val_set, step_module=ddp.wrap(_Step(model, loss_fn, input_fn), device, group),
              optimizer=optimizer, scheduler=scheduler, base_lrs=base_lrs, group=group, device=device, seed=seed,
              epochs=epochs, max_steps=max_steps, schedule=schedule, batch_size=max(1, batch_size // group.world),
              lr=lr, grad_clip=grad_clip, channels_last=channels_last, val_every=val_every,
              val_batch_size=val_batch_size, checkpoint=ckpt, spec_json=spec_json, fingerprint=fingerprint,
              config=config, history=history, epoch=start, good_epoch=start or None,
              elapsed=history.time_s[-1] if history.time_s else 0.0)
    if ckpt is not None and group.rank == 0 and start < epochs:
        _check_writable(ckpt.parent)  # before training, not after the first epoch
    return run


# ----------------------------------------------------------------------------- one epoch


def _epoch_batches(run: Run, epoch: int) -> tuple[DataLoader, torch.Generator]:
    """The shuffled batches of ``epoch`` and the generator of ``augment``, both seeded from
    ``(seed, epoch)``; torch's global generator (dropout) is seeded too, and every object of
    the training set with a ``set_epoch`` method is told the epoch."""
    _set_epoch(run.train_set, epoch)  # e.g. Augment: other crops every epoch
    _set_epoch(run.augment, epoch)
    es = _epoch_seed(run.seed, epoch)
    torch.manual_seed(es)
    gen = torch.Generator().manual_seed(es)
    aug_gen = torch.Generator().manual_seed(es + 1)
    data, per_batch = run.train_set, run.batch_size
    drop_last = len(data) > per_batch * run.group.world
    if run.group.enabled:
        sampler = ddp.sampler(data, run.group, run.seed, epoch, drop_last)
        loader = DataLoader(data, batch_size=per_batch, sampler=sampler, num_workers=0, drop_last=drop_last)
    else:
        loader = DataLoader(data, batch_size=per_batch, shuffle=True, generator=gen, num_workers=0,
                            drop_last=drop_last)
    return loader, aug_gen


def _prepare(run: Run, batch: dict, aug_gen: torch.Generator) -> dict:
    """A training batch on the device, its images augmented and in the channels-last layout."""
    batch = _to(batch, run.device)
    if run.augment is not None:
        batch["image"] = run.augment(batch["image"], aug_gen)
    if run.channels_last and torch.is_tensor(batch.get("image")) and batch["image"].dim() == 4:
        batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
    return batch


def train_epoch(run: Run, epoch: int) -> tuple[float, int]:
    """Train epoch ``epoch`` (0-based): one Adam step per batch. Returns the mean training loss
    (over every sample of every process) and the number of steps taken. The attention modules
    keep no maps meanwhile (:func:`~apr_small.models.blocks.attention_maps_off`: the fused path)."""
    from ..models.blocks import attention_maps_off

    with attention_maps_off(run.model):
        return _train_epoch(run, epoch)


def _train_epoch(run: Run, epoch: int) -> tuple[float, int]:
    loader, aug_gen = _epoch_batches(run, epoch)     # shuffled, seeded from (seed, epoch)
    run.model.train()
    total, count, step = torch.zeros((), dtype=torch.float64), 0, 0
    done = epoch * len(loader)                       # steps of the epochs before this one
    for step, batch in enumerate(loader, start=1):
        if run.max_steps is not None and done + step > run.max_steps:
            step -= 1                                # the run's last epoch is cut short
            break
        if run.per_step_cosine:                      # lr_k = lr * cosine(k, S)
            set_lr(run.optimizer, run.base_lrs, cosine(done + step - 1, run.max_steps))
        batch = _prepare(run, batch, aug_gen)        # on the device, augmented
        loss, pred = run.step_module(batch)          # the model's forward, then the loss
        if ddp.any_rank(_nonfinite([loss, *_outputs(pred)]), run.group, run.device):
            raise run.diverged(epoch + 1, step, float(loss.detach()), "the loss or the predictions are not finite")
        run.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if run.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(run.trained_parameters(), run.grad_clip)
        run.optimizer.step()
        n = len(batch["t"]) if isinstance(batch, dict) and "t" in batch else 1
        total += float(loss.detach()) * n
        count += n
    return ddp.mean_over_ranks(total, count, run.group), step


# ----------------------------------------------------------------------------- validation, save


def validate(run: Run, step: int, train_loss: float) -> dict | None:
    """The validation metrics after epoch ``run.epoch`` (its scalars: median and mean errors,
    accuracies), or ``None`` when there is no validation set or this epoch is not validated
    (every ``val_every`` epochs, and the last). Predicted on rank 0; non-finite or zero-norm
    predictions raise :class:`TrainingDiverged` on every process."""
    if run.val_set is None or not (run.epoch % run.val_every == 0 or run.epoch == run.epochs):
        return None
    problem = None
    if run.group.rank == 0:
        p = predict(run.model, run.val_set, batch_size=run.val_batch_size, device=run.device, input_fn=run.input_fn)
        problem = _bad_predictions(p)
    if ddp.from_rank0(problem is not None, run.group, run.device):
        raise run.diverged(run.epoch, step, train_loss, problem or "rank 0's validation predictions are degenerate")
    if run.group.rank != 0:
        return None
    m = pose_metrics(p["t_pred"], p["q_pred"], p["t_true"], p["q_true"])
    return {k: v for k, v in m.items() if isinstance(v, (int, float))}


def _record(run: Run, train_loss: float, val: dict | None) -> None:
    """Append the epoch just trained to ``run.history``."""
    s_t, s_q = _loss_scalars(run.loss_fn)
    h = run.history
    h.epoch.append(run.epoch)
    h.train_loss.append(train_loss)
    h.val.append(val)
    h.s_t.append(s_t)
    h.s_q.append(s_q)
    h.lr.append(float(run.optimizer.param_groups[_head_index(run.optimizer)]["lr"]))
    h.time_s.append(run.elapsed)


def save_epoch(run: Run) -> None:
    """Write the checkpoint of the epochs done (rank 0 only; nothing without ``checkpoint_dir``):
    weights, optimizer, scheduler, loss, history, random state and the run's description."""
    if run.checkpoint is None or run.group.rank != 0:
        return
    save_checkpoint(run.checkpoint, {
        "format": FORMAT,
        "fingerprint": run.fingerprint,
        "spec": run.spec_json,
        "config": {k: v for k, v in run.config.items() if v is not None},
        "epoch": run.epoch,
        "model": run.model.state_dict(),
        "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict() if run.scheduler is not None else None,
        "loss": run.loss_fn.state_dict() if isinstance(run.loss_fn, nn.Module) else None,
        "history": run.history.as_dict(),
        "rng": rng_state(),
    })
    run.good_epoch = run.epoch


# ----------------------------------------------------------------------------- fit


def fit(
    model: nn.Module,
    train_set: Dataset,
    val_set: Dataset | None = None,
    loss: Callable | None = None,
    epochs: int | None = None,
    lr: float = 1e-3,
    backbone_lr: float | None = None,
    weight_decay: float = 0.0,
    batch_size: int = 32,
    loss_lr: float | None = None,
    seed: int = 0,
    schedule: str | None = "cosine",
    checkpoint_dir: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    augment: Callable | None = None,
    device: str | torch.device = "cpu",
    distributed: bool | None = None,
    input_fn: Callable | None = None,
    val_every: int = 1,
    val_batch_size: int = 64,
    grad_clip: float | None = None,
    callback: Callable[[int, History], None] | None = None,
    channels_last: bool = True,
    max_steps: int | None = None,
    origin: dict | None = None,
    ddp_timeout: float = ddp.DDP_TIMEOUT_S,
) -> History:
    """Train ``model`` on ``train_set``; return the :class:`History`. The model is trained in place.

    loss: ``loss(pred, batch) -> scalar``; ``batch`` is the collated dict of the data set
    (``"t"``, ``"q"`` and whatever else the items hold, e.g. ``depth``, ``K``), on ``device``.
    Default: :class:`~apr_small.losses.HomoscedasticLoss` (L1, learned weights). An
    ``nn.Module`` loss has its parameters trained and checkpointed.
    epochs, max_steps: the run's length, one of them required (``ValueError`` otherwise).
    ``max_steps`` stops after exactly this many optimisation steps (the last epoch is cut
    short); ``epochs`` then defaults to the whole epochs that hold them
    (:func:`~apr_small.train.schedule.steps_to_epochs`), and a cosine schedule decays per step
    over ``max_steps`` instead of per epoch.
    lr, backbone_lr (default ``lr``), weight_decay: Adam; loss_lr (default ``lr``): the
    learning rate of the loss module's parameters (e.g. ``s_t``, ``s_q``); schedule: ``"cosine"`` (to 1% of
    the initial rate, :func:`~apr_small.train.schedule.cosine`), ``"step"`` (x0.1 at 2/3 of the
    epochs) or ``None``.
    batch_size: global batch size (default 32); under DDP each of the ``W`` processes uses
    ``batch_size // W``. Batches are shuffled with a seeded generator, ``num_workers=0``; the
    last incomplete batch is dropped when the set is larger than a batch.
    augment: ``augment(images (B, C, H, W), generator) -> images``, applied to
    ``batch["image"]`` in training only. input_fn: ``input_fn(batch) -> model input``
    (default ``batch["image"]``). Objects with a ``set_epoch`` method (``augment``, the
    training set, its ``augment`` such as :class:`apr_small.data.Augment`, and its ``base``)
    get ``set_epoch(e)`` (0-based) at the start of every epoch.
    checkpoint_dir: where ``last.pt`` is written after every epoch (only by rank 0); it is
    checked to be writable before training starts. With ``resume=True`` an existing
    checkpoint of the *same* run (the description of :mod:`apr_small.runspec`: datasets,
    loss and its settings, ``augment``, ``input_fn``, the model
    (:func:`~apr_small.runspec.describe_model`: type, repr, shapes, submodules' settings), ``origin``, and
    the arguments ``epochs, max_steps, lr, backbone_lr, loss_lr, weight_decay, batch_size, seed,
    schedule, grad_clip, val_every, channels_last`` and the world size) is continued; a
    different, corrupt or unreadable one raises :class:`~apr_small.train.CheckpointError` (a
    ``ValueError``) naming the file.
    origin: how the model was made, where the caller knows more than the model shows
    (``origin`` of :class:`apr_small.course.experiments.RunPlan`: the build callable's description and
    the digest of the initial weights); part of the run's description when given, so a
    checkpoint of a model made otherwise is not resumed.
    ``device``, ``progress``, ``val_batch_size``, ``callback`` and ``ddp_timeout`` are not part of the run.
    callback: ``callback(epoch, history)`` after each epoch (after the checkpoint).
    Divergence: a non-finite loss or prediction at a step, non-finite weights at the end
    of an epoch, or non-finite or zero-norm quaternion validation predictions raise
    :class:`TrainingDiverged` ("training diverged at epoch E, step S (loss = ...); lower
    the learning rate"); E counts from 1 as in ``History.epoch``, S from 1 within the
    epoch. Nothing is written for that epoch, so the last good checkpoint is kept.
    distributed: ``None`` = use DDP when ``WORLD_SIZE > 1`` (:func:`apr_small.config.dist_env`);
    the process group is created (gloo on CPU, nccl on CUDA) when it does not exist and
    destroyed again at the end (:mod:`apr_small.train.distributed`). ddp_timeout: seconds a
    process waits for the others in a collective (default
    :data:`~apr_small.train.distributed.DDP_TIMEOUT_S`) before it raises
    :class:`~apr_small.train.distributed.PeerTimeout`, naming the ranks that stopped answering.
    channels_last: keep the model's convolution weights and 4-d image batches in the
    channels-last memory layout (measured about 1.3x faster training of the tiny models on
    this course's 2-core CPU; the numbers computed are those of the same convolutions).
    """
    run = setup(model, train_set, val_set=val_set, loss=loss, epochs=epochs, max_steps=max_steps, lr=lr,
                backbone_lr=backbone_lr, weight_decay=weight_decay, batch_size=batch_size, loss_lr=loss_lr, seed=seed,
                schedule=schedule, checkpoint_dir=checkpoint_dir, resume=resume, augment=augment, device=device,
                distributed=distributed, input_fn=input_fn, val_every=val_every, val_batch_size=val_batch_size,
                grad_clip=grad_clip, channels_last=channels_last, origin=origin, ddp_timeout=ddp_timeout)
    from tqdm.auto import tqdm

    bar = tqdm(total=run.epochs, initial=run.epoch, desc="fit", disable=(not progress) or run.group.rank != 0,
               leave=True)
    try:
        while run.epoch < run.epochs:
            t0 = time.perf_counter()
            train_loss, step = train_epoch(run, run.epoch)
            if run.scheduler is not None:
                run.scheduler.step()
            run.epoch += 1
            problem = _bad_weights(run.model, run.loss_fn)  # the same on every rank (identical weights)
            if problem is not None:
                raise run.diverged(run.epoch, step, train_loss, problem)
            val = validate(run, step, train_loss)
            run.elapsed += time.perf_counter() - t0
            _record(run, train_loss, val)
            save_epoch(run)
            postfix = {"loss": f"{train_loss:.4f}"}
            if val is not None and "median_t_m" in val:
                postfix.update(t=f"{val['median_t_m']:.3f}m", r=f"{val['median_r_deg']:.2f}deg")
            bar.set_postfix(postfix)
            bar.update(1)
            if callback is not None:
                callback(run.epoch, run.history)
        ddp.broadcast_buffers(run.model, run.group)
    except (RuntimeError, TimeoutError) as err:
        stopped = ddp.timed_out(err, run.group, f"epoch {run.epoch + 1}")
        if stopped is None:
            raise
        run.group = ddp.Group()  # a group broken by a timeout can hang when destroyed: leave it to the exit
        raise stopped from err
    finally:
        bar.close()
        ddp.stop(run.group)
    run.model.eval()
    return run.history
