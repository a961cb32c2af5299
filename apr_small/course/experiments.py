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
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch.nn as nn

from ..config import by_budget, home_dir, seed_everything
from ..config import chapter as config_chapter
from ..io import file_lock
from ..runspec import describe as _describe  # one description of a run, shared with train.fit

__all__ = ["code_version", "scene_data", "novel_data", "condition_data", "default_image_size", "train_and_evaluate", "RunResult",
           "STANDARD_FIT", "standard_steps", "standard_fit", "standard_run", "seed_runs", "seed_name", "baseline",
           "baseline_seeds", "HEADLINE_SEEDS", "steps_to_epochs", "evaluate_novel"]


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


_SMOKE_SPLITS = {"train": {"n_seq": 3, "frames_per_seq": 16}, "test": {"n_seq": 1, "frames_per_seq": 24},
                 "novel": {"n_seq": 1, "frames_per_seq": 16}}


def _split_kw(split: str, kw: dict) -> dict:
    """Arguments of a split: the budget's sizes; ``kw`` (e.g. ``n_seq``) changes the training split only."""
    out = dict(by_budget(smoke=_SMOKE_SPLITS[split], book={}))
    if split == "train":
        out.update(kw)
    return out


def scene_data(scene: str, image_size: int | None = None, **kw):
    """Train and test splits ``(train, test)`` of ``scene`` for the current budget.

    Uses :func:`apr_small.data.load_scene_for_chapter`, so ``APR_SEVEN_SCENES`` /
    ``APR_CAMBRIDGE`` switch to a real dataset. Book and full budgets use the default
    splits of :class:`apr_small.data.SyntheticScene` (32 x 150 training frames, 2 x 200
    test frames); smoke mode shortens them (3 x 16, 1 x 24). ``**kw`` goes to the
    training split (e.g. ``n_seq``, ``frames_per_seq`` for a learning curve, ``seed``);
    the test split is always the protocol's, so runs with other training sets are tested
    on the same frames.
    """
    from ..data import load_scene_for_chapter

    size = image_size or default_image_size()
    train = load_scene_for_chapter(scene, "train", image_size=size, **_split_kw("train", kw))
    test = load_scene_for_chapter(scene, "test", image_size=size, **_split_kw("test", kw))
    return train, test


def novel_data(scene: str, image_size: int | None = None, **kw):
    """The novel-viewpoint test split of ``scene``: views no training sequence covers.

    Synthetic scenes only (a real dataset has no such split): raises ``ValueError`` when
    ``APR_SEVEN_SCENES`` / ``APR_CAMBRIDGE`` replace the scene.
    """
    from ..data import SyntheticScene
    from ..data.chapter import real_scene

    real = real_scene(scene)
    if real is not None:
        raise ValueError(f"{scene!r} is read from ${real[0]}: a real dataset has no novel-viewpoint split")
    size = image_size or default_image_size()
    return SyntheticScene(scene, "novel", image_size=size, **_split_kw("novel", kw))



def condition_data(scene: str, light: str | None = None, freeze_objects: bool = False,
                   image_size: int | None = None):
    """The test split of a synthetic ``scene`` rendered under a controlled condition.

    The same test poses as :func:`scene_data`'s test split, with ``light`` (``"train"`` /
    ``"test"``: the scene's training or test light instead of the split's own) and
    ``freeze_objects`` (moving objects at rest); see :class:`apr_small.data.SyntheticScene`.
    Evaluation only: chapter 8 separates "the light differs" from "objects moved" with it.
    """
    from ..data import SyntheticScene

    size = image_size or default_image_size()
    return SyntheticScene(scene, "test", image_size=size, light=light, freeze_objects=freeze_objects,
                          **_split_kw("test", {}))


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
    steps: int | None = None,
    evaluate_fn: Callable | None = None,
    **fit_kwargs,
) -> RunResult:
    """Build a model with ``build()`` after seeding, train, evaluate on ``test_set``, record.

    Length: exactly ``steps`` optimisation steps (``fit(max_steps=...)``: the last epoch is
    cut short and the cosine schedule decays per step), or ``epochs``; by default the budget's
    :func:`standard_steps`. Never wall-clock time, so every machine gives the same
    numbers. ``**fit_kwargs`` go to :func:`apr_small.train.fit` (``lr``, ``batch_size``,
    ``schedule``, ``augment``, ``input_fn``...). The model is the one after the last step
    (a fixed schedule, no model selection on the test split). ``train_seconds`` is the
    training time of the run that produced the weights; ``from_cache`` says whether this
    call loaded them from the checkpoint of an identical finished run instead of training.
    ``evaluate_fn(model, test_set) -> metrics`` replaces :func:`apr_small.evaluate.evaluate` (e.g.
    :func:`apr_small.data.samplers.evaluate_centres` for a sequence model); it is part of the run key.
    """
    from ..evaluate import evaluate
    from ..losses import HomoscedasticLoss
    from ..train import default_batch_size, fit

    batch = fit_kwargs.get("batch_size") or default_batch_size()  # the batch fit will use
    if epochs is None:  # exactly `steps` steps: fit cuts the last epoch short
        n_steps = standard_steps() if steps is None else steps
        epochs = steps_to_epochs(n_steps, len(train_set), batch)
        fit_kwargs = dict(fit_kwargs, max_steps=n_steps)
    else:
        n_steps = epochs * _steps_per_epoch(len(train_set), batch)
    seed_everything(seed)
    model = build()
    loss_fn = loss if loss is not None else HomoscedasticLoss()
    config = {
        "run": run_name, "model": type(model).__name__,
        "n_params": sum(p.numel() for p in model.parameters()),
        "train": _describe(train_set), "test": _describe(test_set), "loss": _describe(loss_fn),
        "seed": seed, "epochs": epochs, "steps": n_steps, "fit": _describe(fit_kwargs), "code": code_version(),
    }
    if evaluate_fn is not None:
        config["evaluate"] = _describe(evaluate_fn)
    key = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:12]
    ckpt = home_dir() / "runs" / f"{run_name}-{key}"
    # Chapters executed in parallel share runs (chapter 6's PoseNet baselines): the second asker
    # waits here, then resumes the first one's finished checkpoint instead of training it again.
    with file_lock(home_dir() / "runs" / f".{run_name}.lock"):
        start = time.perf_counter()
        history = fit(model, train_set, loss=loss_fn, epochs=epochs, seed=seed, checkpoint_dir=ckpt,
                      progress=progress, **fit_kwargs)
        seconds = time.perf_counter() - start
        input_fn = fit_kwargs.get("input_fn")
        metrics = (evaluate(model, test_set, input_fn=input_fn) if evaluate_fn is None
                   else evaluate_fn(model, test_set))
        trained = history.time_s[-1] if history.time_s else seconds
        from_cache = getattr(history, "resumed_at", 0) >= epochs  # a finished checkpoint: nothing trained now
        if record:
            _record(run_name, key, metrics, {k: v for k, v in config.items() if k not in ("train", "test")},
                    history, from_cache, trained)
    return RunResult(run_name, model, history, metrics, trained, from_cache, ckpt)


def _record(run_name: str, key: str, metrics: dict, config: dict, history, from_cache: bool, trained: float) -> None:
    """Record a run; a run served from the cache keeps the record of the chapter that trained it.

    The record names the chapter that trained the run (``chapter``: :func:`apr_small.config.chapter`,
    set by the book's chapter runner; ``train_s``); a later
    chapter that reuses the identical run (same ``key``) is appended to ``reused_by``.
    """
    from .results import record_run
    from .results import load_result, save_result

    chapter = config_chapter()
    if from_cache:
        try:
            old = load_result(run_name)
        except (FileNotFoundError, ValueError):
            old = None
        if old is not None and old.get("config", {}).get("key") == key:
            reused = list(old["config"].get("reused_by") or [])
            if chapter not in reused:
                reused.append(chapter)
            save_result(run_name, old["metrics"], dict(old["config"], reused_by=reused))
            return
    extra = {"key": key, "chapter": chapter, "from_cache": from_cache, "train_s": trained, "reused_by": []}
    record_run(run_name, metrics, dict(config, **extra), history=history)


def evaluate_novel(result: RunResult, scene: str, evaluate_fn: Callable | None = None,
                   input_fn: Callable | None = None, image_size: int | None = None) -> dict:
    """Evaluate a trained run on ``scene``'s novel-viewpoint split; record it as ``<run>_novel``.

    No training: the model of ``result`` as it is. ``evaluate_fn(model, dataset) -> metrics``
    replaces :func:`apr_small.evaluate.evaluate` (a sequence or multi-view model); ``input_fn``
    is passed to ``evaluate`` (e.g. RGB-D input). The record names the run it evaluated
    (``of_run``, ``of_key``), so chapter 50 can set it beside the run's test errors.
    """
    from ..evaluate import evaluate
    from .results import record_run

    novel = novel_data(scene, image_size=image_size)
    metrics = (evaluate(result.model, novel, input_fn=input_fn) if evaluate_fn is None
               else evaluate_fn(result.model, novel))
    record_run(f"{result.name}_novel", metrics, {"of_run": result.name, "split": "novel", "scene": scene,
                                                 "chapter": config_chapter(), "code": code_version()})
    return metrics


def _steps_per_epoch(n: int, batch_size: int) -> int:
    return max(1, n // batch_size) if n > batch_size else 1  # fit drops the last incomplete batch


def steps_to_epochs(steps: int, n_train: int, batch_size: int) -> int:
    """The number of whole epochs that holds at least ``steps`` optimisation steps."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return max(1, math.ceil(steps / _steps_per_epoch(n_train, batch_size)))


def standard_steps() -> int:
    """Optimisation steps of a standard run: smoke 6, book 1,000, full 6,000 (at :data:`STANDARD_FIT`'s batch).

    Exact since ``fit(max_steps=...)`` (the last epoch is cut short); before, they were
    rounded up to whole epochs (1,050 at batch 32)."""
    return by_budget(smoke=6, book=1000, full=6000)


# The protocol every architecture chapter shares: change it here, and every chapter's
# model and baseline change together. Adam, batch 32, cosine decay to 1 % over a fixed
# number of steps, colour jitter (ColourJitter's defaults), the last model evaluated.
# Our choices, measured on PoseNet tiny, office, seed 0, 1,000 steps (median translation):
# lr 1e-3 / batch 32: 0.242 m; 2e-3 / 32: 0.200 m; 3e-3 / 32: 0.193 m; 2e-3 / 16: 0.227 m
# (stairs 0.170 m at batch 32, 0.196 m at 16). Batch 16 was tried for a whole cold build and
# dropped: 1,000 steps round up to 4 epochs (1,200 steps) of 300, and a step of these tiny
# models costs ~0.8-0.9 of a batch-32 step (per-step overhead dominates), so a run took as
# long as at batch 32 (CA-Net 75 s, PoseNet 25-44 s) and was less accurate (office, 3 seeds,
# 0.268 m against 0.247 m at batch 32 and lr 1e-3).
#: the training protocol of every chapter's standard runs (see the comments above)
STANDARD_FIT = {"lr": 2e-3, "batch_size": 32, "schedule": "cosine", "weight_decay": 0.0}

#: the seeds of a headline comparison: run ``<name>``, ``<name>_seed1``, ``<name>_seed2``
HEADLINE_SEEDS = (0, 1, 2)


def standard_fit() -> dict:
    """:data:`STANDARD_FIT` plus the standard colour-jitter augmentation (a fresh dict)."""
    from ..data import ColourJitter

    return dict(STANDARD_FIT, augment=ColourJitter())


def seed_name(run_name: str, seed: int) -> str:
    """``<run>`` for seed 0, ``<run>_seed<k>`` for seed k >= 1 (DESIGN.md)."""
    return run_name if seed == 0 else f"{run_name}_seed{seed}"


def standard_run(run_name: str, build: Callable[[], nn.Module], scene: str, loss: Callable | None = None,
                 seed: int = 0, epochs: int | None = None, image_size: int | None = None,
                 steps: int | None = None, train_kw: dict | None = None, **overrides) -> RunResult:
    """Train ``build()`` on ``scene`` with :func:`standard_fit` (plus ``overrides``) and evaluate.

    ``steps`` defaults to :func:`standard_steps`; ``train_kw`` changes the training split
    (:func:`scene_data`). The run is recorded as ``<run_name>`` and cached like
    :func:`train_and_evaluate`.
    """
    train, test = scene_data(scene, image_size=image_size, **(train_kw or {}))
    kw = dict(standard_fit(), **overrides)
    return train_and_evaluate(run_name, build, train, test, loss=loss, seed=seed, epochs=epochs, steps=steps, **kw)


def seed_runs(run_name: str, build: Callable[[], nn.Module], scene: str, seeds=HEADLINE_SEEDS,
              **kw) -> list[RunResult]:
    """:func:`standard_run` once per seed, named by :func:`seed_name`; the results in seed order."""
    return [standard_run(seed_name(run_name, s), build, scene, seed=s, **kw) for s in seeds]


def baseline(scene: str, seed: int = 0, image_size: int | None = None) -> RunResult:
    """The PoseNet baseline of chapter 6 on ``scene`` (recorded as ``posenet_<scene>[_seed<k>]``).

    Every chapter that compares with PoseNet calls this, so the baseline is trained once
    per build (the run cache) and is the same model everywhere.
    """
    from ..models import build_model

    return standard_run(seed_name(f"posenet_{scene}", seed), lambda: build_model("posenet", "tiny"), scene,
                        seed=seed, image_size=image_size)


def baseline_seeds(scene: str, seeds=HEADLINE_SEEDS, image_size: int | None = None) -> list[RunResult]:
    """:func:`baseline` for every seed of a headline comparison."""
    return [baseline(scene, seed=s, image_size=image_size) for s in seeds]
