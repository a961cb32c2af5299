"""The standard experiment every chapter runs: same scenes, same budget, same seeds.

Chapters compare a model with the baselines "trained on the same data with the same
budget and seeds" (DESIGN.md). This module is that recipe, in one place:

* :func:`scene_data` gives the train and test splits of a scene at the budget's image
  size and length;
* :func:`train_and_evaluate` builds a model from a seed, trains it with
  :func:`apr_small.train.fit`, evaluates it on the test split and records the run as
  JSON (``$APR_RESULTS_DIR/<run_name>.json``).

A run is checkpointed under ``home_dir()/runs/<run_name>-<key>``, where the key hashes
the whole configuration *and the source code of apr_small*: a chapter that asks for a
run another chapter already trained in the same build (the PoseNet baseline, say) gets
the same weights without training again, and a change to the package can never serve a
stale model.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
import torch.nn as nn

from .config import by_budget, home_dir, seed_everything

__all__ = ["code_version", "scene_data", "default_image_size", "train_and_evaluate", "RunResult",
           "STANDARD_FIT", "standard_run", "baseline"]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of every ``.py`` file of the installed ``apr_small`` (changes whenever the code does)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def default_image_size() -> int:
    """Square image size of the budget: smoke 32, book 64, full 128 pixels."""
    return by_budget(smoke=32, book=64, full=128)


def scene_data(scene: str, image_size: int | None = None, **kw):
    """Train and test splits ``(train, test)`` of ``scene`` for the current budget.

    Uses :func:`apr_small.data.load_scene_for_chapter`, so ``APR_SEVEN_SCENES`` /
    ``APR_CAMBRIDGE`` switch to a real dataset. In smoke mode the synthetic splits are
    shortened (2 x 24 train frames, 1 x 24 test frames); ``**kw`` goes to
    :class:`apr_small.data.SyntheticScene` (e.g. ``n_seq``, ``frames_per_seq``).
    """
    from .data import load_scene_for_chapter

    size = image_size or default_image_size()
    train_kw = dict(by_budget(smoke={"n_seq": 2, "frames_per_seq": 24}, book={}), **kw)
    test_kw = dict(by_budget(smoke={"n_seq": 1, "frames_per_seq": 24}, book={}), **kw)
    train = load_scene_for_chapter(scene, "train", image_size=size, **train_kw)
    test = load_scene_for_chapter(scene, "test", image_size=size, **test_kw)
    return train, test


from .runspec import describe as _describe  # noqa: E402 (one description of a run, shared with train.fit)


@dataclass
class RunResult:
    """A trained model, its training history and its test metrics (``evaluate``'s dict)."""

    name: str
    model: nn.Module
    history: Any
    metrics: dict
    train_seconds: float
    from_cache: bool
    checkpoint_dir: Path

    def summary(self) -> dict:
        """The headline numbers: median/mean errors, accuracy at 25 cm / 10 deg, training time."""
        keys = ("median_t_m", "median_r_deg", "mean_t_m", "mean_r_deg", "acc_25cm_10deg")
        out = {k: self.metrics[k] for k in keys if k in self.metrics}
        out["train_s"] = self.train_seconds
        return out


def train_and_evaluate(
    run_name: str,
    build: Callable[[], nn.Module],
    train_set,
    test_set,
    loss: Callable | None = None,
    seed: int = 0,
    epochs: int | None = None,
    record: bool = True,
    progress: bool = False,
    **fit_kwargs,
) -> RunResult:
    """Build a model with ``build()`` after seeding, train, evaluate on ``test_set``, record.

    ``epochs`` defaults to the budget's (smoke 2, book 30, full 100); ``**fit_kwargs`` go
    to :func:`apr_small.train.fit` (``lr``, ``batch_size``, ``schedule``, ``augment``,
    ``input_fn``...). ``train_seconds`` is the training time of the run that produced the
    weights; ``from_cache`` says whether this call loaded them from the checkpoint of an
    identical finished run instead of training.
    """
    from .evaluate import evaluate, record_run
    from .losses import HomoscedasticLoss
    from .train import fit

    epochs = epochs if epochs is not None else by_budget(smoke=2, book=30, full=100)
    seed_everything(seed)
    model = build()
    loss_fn = loss if loss is not None else HomoscedasticLoss()
    config = {
        "run": run_name, "model": type(model).__name__,
        "n_params": sum(p.numel() for p in model.parameters()),
        "train": _describe(train_set), "test": _describe(test_set), "loss": _describe(loss_fn),
        "seed": seed, "epochs": epochs, "fit": _describe(fit_kwargs), "code": code_version(),
    }
    key = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:12]
    ckpt = home_dir() / "runs" / f"{run_name}-{key}"
    start = time.perf_counter()
    history = fit(model, train_set, loss=loss_fn, epochs=epochs, seed=seed, checkpoint_dir=ckpt,
                  progress=progress, **fit_kwargs)
    seconds = time.perf_counter() - start
    input_fn = fit_kwargs.get("input_fn")
    metrics = evaluate(model, test_set, input_fn=input_fn)
    if record:
        record_run(run_name, metrics, {k: v for k, v in config.items() if k not in ("train", "test")},
                   history=history)
    trained = history.time_s[-1] if history.time_s else seconds
    return RunResult(run_name, model, history, metrics, trained, seconds < 0.5 * trained, ckpt)


# The protocol every architecture chapter shares: change it here, and every chapter's
# model and baseline change together.
STANDARD_FIT = {"lr": 1e-3, "batch_size": 32, "schedule": "cosine", "weight_decay": 0.0}


def standard_run(run_name: str, build: Callable[[], nn.Module], scene: str, loss: Callable | None = None,
                 seed: int = 0, epochs: int | None = None, image_size: int | None = None,
                 **overrides) -> RunResult:
    """Train ``build()`` on ``scene`` with :data:`STANDARD_FIT` (plus ``overrides``) and evaluate.

    The run is recorded as ``<run_name>`` and cached like :func:`train_and_evaluate`.
    """
    train, test = scene_data(scene, image_size=image_size)
    kw = dict(STANDARD_FIT, **overrides)
    return train_and_evaluate(run_name, build, train, test, loss=loss, seed=seed, epochs=epochs, **kw)


def baseline(scene: str, seed: int = 0, image_size: int | None = None) -> RunResult:
    """The PoseNet baseline of chapter 6 on ``scene`` (recorded as ``posenet_<scene>``).

    Every chapter that compares with PoseNet calls this, so the baseline is trained once
    per build and is the same model everywhere.
    """
    from .models import build_model

    suffix = "" if seed == 0 else f"_seed{seed}"
    return standard_run(f"posenet_{scene}{suffix}", lambda: build_model("posenet", "tiny"), scene,
                        seed=seed, image_size=image_size)
