"""The training engine: :func:`fit` trains a pose regressor, seeded, resumable and checkpointed.

``python -m apr_small.train`` is the command line for one training run
(:mod:`apr_small.course.cli`). :func:`evaluate` is :func:`apr_small.evaluate.evaluate`,
re-exported here because DESIGN.md names it beside :func:`fit`.
"""

from ..evaluate import evaluate
from .engine import (CHECKPOINT_NAME, CheckpointError, History, TrainingDiverged, default_batch_size, fit,
                     load_checkpoint, param_groups, probe_writable, save_checkpoint)

__all__ = ["fit", "History", "evaluate", "param_groups", "default_batch_size", "save_checkpoint", "load_checkpoint",
           "probe_writable", "CHECKPOINT_NAME", "CheckpointError", "TrainingDiverged"]
