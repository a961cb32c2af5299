"""The training engine: :func:`~apr_small.train.fit` trains a pose regressor, seeded, resumable and checkpointed.

* :mod:`~apr_small.train.engine`: :func:`fit` and its pieces (setup, one epoch
  :func:`train_epoch`, validation, save), :class:`History`, :func:`param_groups`;
* :mod:`~apr_small.train.checkpoint`: the checkpoint file (header line with a sha256, then
  ``torch.save``), its random state, and the check that it belongs to the same run;
* :mod:`~apr_small.train.schedule`: the cosine and step schedules, and the steps of an epoch;
* :mod:`~apr_small.train.distributed`: data-parallel training (DDP) under ``torchrun``.

``python -m apr_small.train`` is the command line for one training run
(:mod:`apr_small.course.cli`). :func:`evaluate` is :func:`apr_small.evaluate.evaluate`,
re-exported here because DESIGN.md names it beside :func:`fit`.
"""

from ..evaluate import evaluate
from .checkpoint import CHECKPOINT_NAME, CheckpointError, load_checkpoint, probe_writable, save_checkpoint
from .engine import History, TrainingDiverged, fit, param_groups, train_epoch
from .schedule import cosine, steps_per_epoch, steps_to_epochs

__all__ = ["fit", "History", "evaluate", "train_epoch", "param_groups", "cosine", "steps_per_epoch",
           "steps_to_epochs", "save_checkpoint", "load_checkpoint", "probe_writable", "CHECKPOINT_NAME",
           "CheckpointError", "TrainingDiverged"]
