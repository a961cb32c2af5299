"""A small, seeded, resumable training engine for pose regressors (plain PyTorch).

:func:`fit` trains a model whose forward returns ``{"t", "q"}`` on a dataset of
dicts (``image``, ``t``, ``q``, ...; see :mod:`apr_small.data`):

* Adam with separate learning rates for ``model.backbone`` (``backbone_lr``) and the
  rest of the model (``lr``); the parameters of the loss module (``s_t``, ``s_q`` of
  :class:`~apr_small.losses.HomoscedasticLoss`) are trained too, without weight decay;
* a per-epoch learning-rate schedule (``"cosine"``, ``"step"`` or ``None``);
* validation each epoch (median errors, :func:`apr_small.evaluate.evaluate`);
* checkpoints written atomically after every epoch, with a sha256 of their bytes that is
  checked when they are read; a run that is interrupted and started again with the same
  arguments resumes and ends with bit-identical weights. A finished run is not trained
  again: calling :func:`fit` with the same arguments and ``checkpoint_dir`` loads the
  weights and returns the stored :class:`History`. "The same arguments" is the run's
  description (:mod:`apr_small.runspec`): the datasets, the loss with its settings,
  ``augment``, ``input_fn``, ``grad_clip`` and every other argument that changes the result;
  a checkpoint of another run is refused, naming what differs;
* divergence is caught: a non-finite loss, prediction or weight, or degenerate validation
  predictions, raise :class:`TrainingDiverged` (epoch, step, loss) and the last good
  checkpoint is kept;
* multi-process data parallel training (DDP) when started by ``torchrun`` (the
  ``WORLD_SIZE`` environment variable) or with ``distributed=True``.

Determinism: at the start of epoch ``e`` the engine seeds torch's global generator and
the data-loader shuffling with a number derived from ``(seed, e)``, so dropout, the
shuffling order and ``augment`` depend only on ``seed`` and the epoch, not on whether
the run was resumed. (It therefore changes torch's global random state.) Runs bounded
by ``time_budget_s`` stop after a wall-clock time and are not reproducible.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import random
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from ..config import by_budget
from ..io import atomic_write
from ..runspec import describe, spec_diff, spec_digest

__all__ = ["History", "fit", "default_batch_size", "param_groups", "save_checkpoint", "load_checkpoint", "CHECKPOINT_NAME",
           "probe_writable",
           "CheckpointError", "TrainingDiverged"]

CHECKPOINT_NAME = "last.pt"
_MAGIC = "APR-SMALL-CHECKPOINT"
_FORMAT = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, corrupt, or of another run. The message
    names the file and what to do (delete it, or pass ``resume=False``)."""


class TrainingDiverged(FloatingPointError):
    """Training produced a non-finite loss, prediction or weight (or degenerate predictions)."""


@dataclass
class History:
    """What :func:`fit` measured, one entry per epoch.

    ``train_loss``: mean training loss; ``val``: validation metrics (dict of scalars, e.g.
    ``median_t_m``, ``median_r_deg``) or ``None`` where not validated; ``s_t``/``s_q``: the
    learned loss weights at the end of the epoch (``None`` without them); ``lr``: learning
    rate of the head group; ``time_s``: cumulative training seconds (over resumes).
    """

    epoch: list = field(default_factory=list)
    train_loss: list = field(default_factory=list)
    val: list = field(default_factory=list)
    s_t: list = field(default_factory=list)
    s_q: list = field(default_factory=list)
    lr: list = field(default_factory=list)
    time_s: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "History":
        return cls(**{k: list(d.get(k, [])) for k in cls.__dataclass_fields__})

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


def _rng_state() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                  int(np_state[3]), float(np_state[4])],
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    v, s, g = state["python"]
    random.setstate((v, tuple(s), g))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Save the checkpoint ``state`` to ``path`` atomically (:func:`apr_small.io.atomic_write`).

    File format (ours): one header line ``APR-SMALL-CHECKPOINT 2 sha256=<hex> bytes=<n>``
    followed by the ``n`` bytes of ``torch.save(state)``; :func:`load_checkpoint` checks
    both, since torch's zip reader does not check CRCs and would load flipped bytes.
    """
    buf = io.BytesIO()
    torch.save(state, buf)
    body = buf.getbuffer()
    header = f"{_MAGIC} {_FORMAT} sha256={hashlib.sha256(body).hexdigest()} bytes={len(body)}\n".encode()

    def write(f):
        f.write(header)
        f.write(body)

    return atomic_write(path, write)


def _checkpoint_body(data: bytes) -> tuple[memoryview | None, str | None]:
    """The torch bytes of a checkpoint file and ``None``, or ``None`` and what is wrong with it."""
    if not data:
        return None, "the file is empty (0 bytes)"
    if data[:2] == b"PK":
        return None, "it has no checksum (written by torch.save or by an older apr_small)"
    end = data.find(b"\n", 0, 256)
    fields = data[:end].decode("ascii", "replace").split() if end > 0 else []
    if len(fields) != 4 or fields[0] != _MAGIC or not fields[2].startswith("sha256=") \
            or not fields[3].startswith("bytes=") or not fields[3][6:].isdigit():
        return None, "it is not a checkpoint of apr_small.train (no valid header line)"
    if fields[1] != str(_FORMAT):
        return None, f"it has checkpoint format {fields[1]}, this version reads format {_FORMAT}"
    body = memoryview(data)[end + 1:]
    if len(body) != int(fields[3][6:]):
        return None, f"it is truncated or extended ({len(body)} bytes instead of {fields[3][6:]})"
    if hashlib.sha256(body).hexdigest() != fields[2][7:]:
        return None, "its sha256 does not match the one recorded when it was written (the bytes are corrupt)"
    return body, None


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint`, after checking its size and sha256.

    Only tensors and plain types are unpickled (``weights_only=True``). A missing file raises
    ``FileNotFoundError``; an empty, truncated, corrupt or foreign one raises
    :class:`CheckpointError` naming the file and what to do.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        body, problem = _checkpoint_body(path.read_bytes())
    except OSError as err:
        body, problem = None, f"it cannot be read ({err.strerror or err})"
    if body is not None:
        try:
            return torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
        except Exception as err:  # noqa: BLE001 (torch raises many types; its advice is not ours)
            problem = f"torch cannot unpickle it ({type(err).__name__})"
    raise CheckpointError(f"checkpoint {path} cannot be used: {problem}. Delete it, or pass resume=False "
                          "to start the run afresh.")


def _run_spec(model: nn.Module, **parts) -> dict:
    """The description of a run that decides whether a checkpoint may be resumed (:mod:`apr_small.runspec`)."""
    shapes = [[k, list(v.shape)] for k, v in model.state_dict().items()]
    spec = {"model": {"type": type(model).__name__, "repr": repr(model), "shapes": shapes}}
    spec.update({k: describe(v) for k, v in parts.items()})
    return spec


def _short(value, n: int = 100) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= n else text[: n - 3] + "..."


def _refuse_other_run(path: Path, stored: dict, spec: dict) -> None:
    diffs = spec_diff(stored, spec) if stored else []
    what = "; ".join(f"{k} (checkpoint: {_short(a)}, now: {_short(b)})" for k, a, b in diffs[:4])
    more = f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""
    raise CheckpointError(f"checkpoint {path} belongs to a different run: "
                          f"{what or 'other arguments or model'}{more}. Delete it, or pass resume=False.")


def probe_writable(folder: Path) -> None:
    """Create ``folder`` and a temporary file in it; the ``OSError`` of a read-only place propagates."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass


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


class _Cosine:
    """Cosine factor from 1 to 0.01 over ``epochs`` (a class, not a lambda, so it pickles)."""

    def __init__(self, epochs: int):
        self.epochs = epochs

    def __call__(self, e: int) -> float:
        return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(e, self.epochs) / self.epochs))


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


def _loss_scalars(loss_fn) -> tuple[float | None, float | None]:
    s_t, s_q = getattr(loss_fn, "s_t", None), getattr(loss_fn, "s_q", None)
    f = lambda s: float(s.detach()) if torch.is_tensor(s) and s.numel() == 1 else None  # noqa: E731
    return f(s_t), f(s_q)


# ----------------------------------------------------------------------------- fit


def default_batch_size() -> int:
    """The batch size :func:`fit` uses when none is given: smoke 32, book 32, full 64."""
    return by_budget(smoke=32, book=32, full=64)


def fit(
    model: nn.Module,
    train_set: Dataset,
    val_set: Dataset | None = None,
    loss: Callable | None = None,
    epochs: int | None = None,
    time_budget_s: float | None = None,
    lr: float = 1e-3,
    backbone_lr: float | None = None,
    weight_decay: float = 0.0,
    batch_size: int | None = None,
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
) -> History:
    """Train ``model`` on ``train_set``; return the :class:`History`. The model is trained in place.

    loss: ``loss(pred, batch) -> scalar``; ``batch`` is the collated dict of the data set
    (``"t"``, ``"q"`` and whatever else the items hold, e.g. ``depth``, ``K``), on ``device``.
    Default: :class:`~apr_small.losses.HomoscedasticLoss` (L1, learned weights). An
    ``nn.Module`` loss has its parameters trained and checkpointed.
    epochs: number of epochs (default by budget: smoke 2, book 30, full 100);
    max_steps: stop after exactly this many optimisation steps (the last epoch is cut short);
    ``epochs`` defaults to the whole epochs that hold them, and a cosine schedule then
    decays per step over ``max_steps`` instead of per epoch;
    time_budget_s: stop after this much training time (then ``epochs`` is only an upper
    bound, default 10000, and a cosine schedule follows the elapsed fraction of the budget).
    lr, backbone_lr (default ``lr``), weight_decay: Adam; loss_lr (default ``lr``): the
    learning rate of the loss module's parameters (e.g. ``s_t``, ``s_q``); schedule: ``"cosine"`` (to 1% of
    the initial rate), ``"step"`` (x0.1 at 2/3 of the epochs) or ``None``.
    batch_size: global batch size (default by budget: 32); under DDP each of the
    ``W`` processes uses ``batch_size // W``. Batches are shuffled with a seeded generator,
    ``num_workers=0``; the last incomplete batch is dropped when the set is larger than a batch.
    augment: ``augment(images (B, C, H, W), generator) -> images``, applied to
    ``batch["image"]`` in training only. input_fn: ``input_fn(batch) -> model input``
    (default ``batch["image"]``). Objects with a ``set_epoch`` method (``augment``, the
    training set, its ``augment`` such as :class:`apr_small.data.Augment`, and its ``base``)
    get ``set_epoch(e)`` (0-based) at the start of every epoch.
    checkpoint_dir: where ``last.pt`` is written after every epoch (only by rank 0); it is
    checked to be writable before training starts. With ``resume=True`` an existing
    checkpoint of the *same* run (the description of :mod:`apr_small.runspec`: datasets,
    loss and its settings, ``augment``, ``input_fn``, the model's type, repr and shapes, and
    the arguments ``epochs, time_budget_s, lr, backbone_lr, loss_lr, weight_decay, batch_size, seed,
    schedule, grad_clip, val_every`` and the world size) is continued; a different, corrupt or
    unreadable one raises :class:`CheckpointError` (a ``ValueError``) naming the file.
    ``device``, ``progress``, ``val_batch_size`` and ``callback`` are not part of the run.
    callback: ``callback(epoch, history)`` after each epoch (after the checkpoint).
    Divergence: a non-finite loss or prediction at a step, non-finite weights at the end
    of an epoch, or non-finite or zero-norm quaternion validation predictions raise
    :class:`TrainingDiverged` ("training diverged at epoch E, step S (loss = ...); lower
    the learning rate"); E counts from 1 as in ``History.epoch``, S from 1 within the
    epoch. Nothing is written for that epoch, so the last good checkpoint is kept.
    distributed: ``None`` = use DDP when ``WORLD_SIZE > 1``; the process group is
    created (gloo on CPU, nccl on CUDA) when it does not exist and destroyed again at the end.
    channels_last: keep the model's convolution weights and 4-d image batches in the
    channels-last memory layout (measured about 1.3x faster training of the tiny models on
    this course's 2-core CPU; the numbers computed are those of the same convolutions).
    """
    from ..evaluate import pose_metrics, predict  # local import: evaluate imports nothing from here
    from ..losses import HomoscedasticLoss

    batch_size = batch_size or default_batch_size()
    if max_steps is not None:
        if max_steps < 1 or time_budget_s is not None:
            raise ValueError(f"max_steps must be >= 1 and cannot be combined with time_budget_s, got {max_steps}")
        per_epoch = max(1, len(train_set) // batch_size) if len(train_set) > batch_size else 1
        if epochs not in (None, math.ceil(max_steps / per_epoch)):
            raise ValueError(f"max_steps={max_steps} at {per_epoch} steps per epoch needs "
                             f"{math.ceil(max_steps / per_epoch)} epochs, got epochs={epochs}; leave epochs unset")
        epochs = math.ceil(max_steps / per_epoch)
    if epochs is None:
        epochs = 10_000 if time_budget_s is not None else by_budget(smoke=2, book=30, full=100)
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch_size must be >= 1, got {epochs}, {batch_size}")
    if schedule not in ("cosine", "step", None):
        raise ValueError(f"schedule must be 'cosine', 'step' or None, got {schedule!r}")
    if len(train_set) == 0:
        raise ValueError("fit: the training set is empty")
    device = torch.device(device)
    loss_fn = HomoscedasticLoss() if loss is None else loss
    input_fn = input_fn or _default_input

    # ---- distributed set-up
    world = int(os.environ.get("WORLD_SIZE", "1"))
    distributed = world > 1 if distributed is None else distributed
    rank, own_group = 0, False
    if distributed:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
            own_group = True
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        world = 1
    per_rank_batch = max(1, batch_size // world)

    model.to(device)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    if isinstance(loss_fn, nn.Module):
        loss_fn.to(device)
    torch.manual_seed(_epoch_seed(seed, -1))
    # fused: one kernel for all parameters instead of ~10 small ops per tensor; measured on the
    # 2-core build machine, a PoseNet-tiny batch-32 step 27 -> 22 ms (CA-Net tiny 70 -> 67 ms)
    optimizer = torch.optim.Adam(param_groups(model, lr, backbone_lr, weight_decay, loss_fn, loss_lr), fused=True)
    per_step_cosine = schedule == "cosine" and max_steps is not None  # set per step in the loop
    if schedule == "cosine" and time_budget_s is None and max_steps is None:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _Cosine(epochs))
    elif schedule == "step" and time_budget_s is None:
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=max(1, (2 * epochs) // 3), gamma=0.1)
    else:
        scheduler = None
    base_lrs = [g["lr"] for g in optimizer.param_groups]

    cfg = dict(epochs=epochs, time_budget_s=time_budget_s, lr=lr, backbone_lr=backbone_lr,
               weight_decay=weight_decay, batch_size=batch_size, seed=seed, schedule=schedule,
               world=world, grad_clip=grad_clip, val_every=val_every, channels_last=channels_last)
    if loss_lr is not None:  # only when set, so the description of every other run is unchanged
        cfg["loss_lr"] = loss_lr
    if max_steps is not None:
        cfg["max_steps"] = max_steps
    spec = _run_spec(model, train=train_set, val=val_set, loss=loss_fn, augment=augment,
                     input_fn=None if input_fn is _default_input else input_fn, **cfg)
    spec_json = json.dumps(spec, sort_keys=True, default=str)
    fingerprint = spec_digest(spec)
    history, start = History(), 0
    ckpt_path = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    good_epoch = None  # the epoch of the last checkpoint written or read (kept when training diverges)
    if ckpt_path is not None and resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, map_location=device)
        if state.get("fingerprint") != fingerprint:
            _refuse_other_run(ckpt_path, json.loads(state.get("spec", "{}")), json.loads(spec_json))
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        if isinstance(loss_fn, nn.Module) and state.get("loss") is not None:
            loss_fn.load_state_dict(state["loss"])
        history = History.from_dict(state["history"])
        start = good_epoch = int(state["epoch"])
        _set_rng_state(state["rng"])

    def diverged(epoch1: int, step: int, loss_value: float, what: str):
        kept = ""
        if ckpt_path is not None:
            kept = (f" The last good checkpoint (epoch {good_epoch}) is kept: {ckpt_path}." if good_epoch
                    else " No checkpoint had been written.")
        return TrainingDiverged(f"training diverged at epoch {epoch1}, step {step} (loss = {loss_value:.6g}); "
                                f"lower the learning rate (lr = {lr:g}) or set grad_clip. Cause: {what}.{kept}")

    step_module: nn.Module = _Step(model, loss_fn, input_fn)
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        step_module = DDP(step_module, device_ids=[device.index] if device.type == "cuda" else None)

    from tqdm.auto import tqdm

    bar = tqdm(total=epochs if time_budget_s is None else None, initial=start, desc="fit",
               disable=(not progress) or rank != 0, leave=True)
    elapsed = history.time_s[-1] if history.time_s else 0.0
    epoch = start
    history.resumed_at = start  # epochs already done when this call began (not saved in checkpoints)
    if ckpt_path is not None and rank == 0 and epoch < epochs and (time_budget_s is None or elapsed < time_budget_s):
        _check_writable(ckpt_path.parent)  # before training, not after the first epoch
    try:
        while epoch < epochs and (time_budget_s is None or elapsed < time_budget_s):
            t0 = time.perf_counter()
            _set_epoch(train_set, epoch)  # e.g. Augment: other crops every epoch
            _set_epoch(augment, epoch)
            es = _epoch_seed(seed, epoch)
            torch.manual_seed(es)
            gen = torch.Generator().manual_seed(es)
            aug_gen = torch.Generator().manual_seed(es + 1)
            if time_budget_s is not None and schedule == "cosine":
                frac = min(1.0, elapsed / time_budget_s)
                for g, b in zip(optimizer.param_groups, base_lrs):
                    g["lr"] = b * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * frac)))
            drop_last = len(train_set) > per_rank_batch * world
            if distributed:
                from torch.utils.data.distributed import DistributedSampler

                sampler = DistributedSampler(train_set, num_replicas=world, rank=rank, shuffle=True,
                                             seed=seed, drop_last=drop_last)
                sampler.set_epoch(epoch)
                loader = DataLoader(train_set, batch_size=per_rank_batch, sampler=sampler, num_workers=0,
                                    drop_last=drop_last)
            else:
                loader = DataLoader(train_set, batch_size=per_rank_batch, shuffle=True, generator=gen,
                                    num_workers=0, drop_last=drop_last)
            model.train()
            total, count = torch.zeros((), dtype=torch.float64), 0
            step = 0
            done = epoch * len(loader)  # steps of the epochs before this one
            for step, batch in enumerate(loader, start=1):
                if max_steps is not None and done + step > max_steps:
                    step -= 1
                    break
                if per_step_cosine:
                    factor = 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * (done + step - 1) / max_steps))
                    for g, b in zip(optimizer.param_groups, base_lrs):
                        g["lr"] = b * factor
                batch = _to(batch, device)
                if augment is not None:
                    batch["image"] = augment(batch["image"], aug_gen)
                if channels_last and torch.is_tensor(batch.get("image")) and batch["image"].dim() == 4:
                    batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
                value, pred = step_module(batch)
                bad = torch.tensor(float(_nonfinite([value, *(pred.values() if isinstance(pred, dict) else [pred])])),
                                   device=device)
                if distributed:  # every rank stops at the same step
                    import torch.distributed as dist

                    dist.all_reduce(bad, op=dist.ReduceOp.MAX)
                if bad.item():
                    raise diverged(epoch + 1, step, float(value.detach()),
                                   "the loss or the predictions are not finite")
                optimizer.zero_grad(set_to_none=True)
                value.backward()
                if grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
                optimizer.step()
                n = len(batch["t"]) if isinstance(batch, dict) and "t" in batch else 1
                total += float(value.detach()) * n
                count += n
            mean_loss = torch.stack([total, torch.tensor(float(count), dtype=torch.float64)])
            if distributed:
                import torch.distributed as dist

                dist.all_reduce(mean_loss)
            train_loss = float(mean_loss[0] / mean_loss[1].clamp_min(1))
            if scheduler is not None:
                scheduler.step()
            epoch += 1
            problem = _bad_weights(model, loss_fn)  # the same on every rank (identical weights)
            if problem is not None:
                raise diverged(epoch, step, train_loss, problem)
            val = None
            if val_set is not None and (epoch % val_every == 0 or epoch == epochs):
                if rank == 0:
                    p = predict(model, val_set, batch_size=val_batch_size, device=device, input_fn=input_fn)
                    problem = _bad_predictions(p)
                if distributed:
                    import torch.distributed as dist

                    flag = torch.tensor(float(problem is not None), device=device)
                    dist.broadcast(flag, 0)
                    problem = problem or ("rank 0's validation predictions are degenerate" if flag.item() else None)
                if problem is not None:
                    raise diverged(epoch, step, train_loss, problem)
                if rank == 0:
                    m = pose_metrics(p["t_pred"], p["q_pred"], p["t_true"], p["q_true"])
                    val = {k: v for k, v in m.items() if isinstance(v, (int, float))}
            elapsed += time.perf_counter() - t0
            s_t, s_q = _loss_scalars(loss_fn)
            history.epoch.append(epoch)
            history.train_loss.append(train_loss)
            history.val.append(val)
            history.s_t.append(s_t)
            history.s_q.append(s_q)
            history.lr.append(float(optimizer.param_groups[_head_index(optimizer)]["lr"]))
            history.time_s.append(elapsed)
            if ckpt_path is not None and rank == 0:
                save_checkpoint(ckpt_path, {
                    "format": _FORMAT,
                    "fingerprint": fingerprint,
                    "spec": spec_json,
                    "config": {k: v for k, v in cfg.items() if v is not None},
                    "epoch": epoch,
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict() if scheduler is not None else None,
                    "loss": loss_fn.state_dict() if isinstance(loss_fn, nn.Module) else None,
                    "history": history.as_dict(),
                    "rng": _rng_state(),
                })
                good_epoch = epoch
            postfix = {"loss": f"{train_loss:.4f}"}
            if val is not None and "median_t_m" in val:
                postfix.update(t=f"{val['median_t_m']:.3f}m", r=f"{val['median_r_deg']:.2f}deg")
            bar.set_postfix(postfix)
            bar.update(1)
            if callback is not None:
                callback(epoch, history)
        if distributed:
            import torch.distributed as dist

            for b in model.buffers():  # BN statistics: rank 0's, so every rank holds the same model
                dist.broadcast(b, 0)
    finally:
        bar.close()
        if own_group:
            import torch.distributed as dist

            dist.destroy_process_group()
    model.eval()
    return history


def _head_index(optimizer) -> int:
    for i, g in enumerate(optimizer.param_groups):
        if g.get("name") == "head":
            return i
    return 0


