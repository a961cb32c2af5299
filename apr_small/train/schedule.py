"""Learning-rate schedules and the length of an epoch, in optimisation steps.

:func:`apr_small.train.fit` multiplies every parameter group's initial rate by a factor:

* ``"cosine"``: :func:`cosine`, from 1 down to 0.01 (SGDR's cosine annealing without
  restarts, Loshchilov & Hutter 2017, eq. 5 with ``eta_min = 0.01 eta_max``), over the
  epochs of the run, or over its steps when the run is ``max_steps`` long;
* ``"step"``: x0.1 every :func:`step_size` epochs (once, at 2/3 of the run, for runs of
  three epochs or more);
* ``None``: constant.

:func:`steps_per_epoch` is the rule of fit's data loader (the last incomplete batch is
dropped when the set is larger than a batch), which :mod:`apr_small.course.experiments`
and the command line use to turn a number of steps into epochs.
"""

from __future__ import annotations

import math

import torch

__all__ = ["SCHEDULES", "cosine", "EpochCosine", "step_size", "epoch_scheduler", "set_lr", "steps_per_epoch",
           "steps_to_epochs"]

#: the schedules :func:`apr_small.train.fit` knows
SCHEDULES = ("cosine", "step", None)


def cosine(done: int, total: int) -> float:
    """The cosine factor after ``done`` of ``total`` steps (or epochs): 1 at 0, 0.01 at ``total``.

    ``0.01 + 0.99 * 0.5 * (1 + cos(pi * done / total))``: SGDR's eq. 5 (Loshchilov & Hutter 2017)
    with ``eta_min / eta_max = 0.01``. ``done`` and ``total`` are passed apart, not as a fraction,
    because ``pi * done / total`` and ``pi * (done / total)`` differ in the last bit.
    """
    return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * done / total))


class EpochCosine:
    """:func:`cosine` over ``epochs`` epochs, held at its floor after them: the factor of
    ``torch.optim.lr_scheduler.LambdaLR`` (a class, not a lambda, so that it pickles; its state
    in a checkpoint is ``{"epochs": epochs}``)."""

    def __init__(self, epochs: int):
        self.epochs = epochs

    def __call__(self, e: int) -> float:
        return cosine(min(e, self.epochs), self.epochs)


def step_size(epochs: int) -> int:
    """Epochs between the x0.1 decays of the ``"step"`` schedule: 2/3 of the run (at least 1)."""
    return max(1, (2 * epochs) // 3)


def epoch_scheduler(optimizer: torch.optim.Optimizer, schedule: str | None, epochs: int,
                    per_step: bool) -> torch.optim.lr_scheduler.LRScheduler | None:
    """The scheduler stepped once per epoch, or ``None``: for ``"step"``, and for ``"cosine"``
    unless it decays per step (``per_step``: a run of ``max_steps``, set with :func:`set_lr`)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be 'cosine', 'step' or None, got {schedule!r}")
    if schedule == "cosine" and not per_step:
        return torch.optim.lr_scheduler.LambdaLR(optimizer, EpochCosine(epochs))
    if schedule == "step":
        return torch.optim.lr_scheduler.StepLR(optimizer, step_size=step_size(epochs), gamma=0.1)
    return None


def set_lr(optimizer: torch.optim.Optimizer, base_lrs: list[float], factor: float) -> None:
    """Set every parameter group's rate to its initial rate (``base_lrs``, in group order) times ``factor``."""
    for group, base in zip(optimizer.param_groups, base_lrs):
        group["lr"] = base * factor


def steps_per_epoch(n: int, batch_size: int) -> int:
    """Optimisation steps of one epoch over ``n`` samples: ``n // batch_size`` (the last incomplete
    batch is dropped), or 1 when the set is no larger than a batch."""
    return max(1, n // batch_size) if n > batch_size else 1


def steps_to_epochs(steps: int, n: int, batch_size: int) -> int:
    """The number of whole epochs over ``n`` samples that holds at least ``steps`` optimisation steps."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return max(1, math.ceil(steps / steps_per_epoch(n, batch_size)))
