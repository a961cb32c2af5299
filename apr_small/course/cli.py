"""``python -m apr_small.train``: train one model on one scene from the command line.

The command runs the book's standard experiment (:mod:`apr_small.course.experiments`) on a
synthetic scene or on a local copy of 7-Scenes or Cambridge Landmarks, on the CPU or a
GPU, in one process or data-parallel under ``torchrun``::

    python -m apr_small.train --model posenet --scene office --out runs/
    python -m apr_small.train --model canet --seven-scenes /data/7scenes --scene office --out runs/
    torchrun --standalone --nproc_per_node 4 -m apr_small.train --model coatnet --size paper \\
        --cambridge /data/cambridge --scene ShopFacade --image-size 224 --device cuda --out runs/

It writes ``<out>/<run>.json`` (the :func:`apr_small.evaluate.evaluate` metrics on the
test split, the arguments, the training seconds, the history) and the checkpoints
``<out>/checkpoints/<run>/last.pt`` of :func:`apr_small.train.fit`.

The protocol is the chapters' (our choices, stated in :mod:`apr_small.course.experiments`):
:func:`~apr_small.course.experiments.standard_fit` (Adam, :data:`~apr_small.course.experiments.STANDARD_FIT`'s
learning rate and batch, cosine decay, colour jitter) for
:func:`~apr_small.course.experiments.standard_steps` optimisation steps exactly (the last epoch
cut short, the cosine decaying per step), the last model evaluated. With the defaults, ``--model posenet --scene office``
trains exactly the run of :func:`apr_small.course.experiments.baseline` and gives the same
numbers. Sequence and multi-view models are trained as chapters 11 and 12 train them
(:data:`SEQUENCE_PROTOCOL`, :data:`VIEW_PROTOCOL`).

Under ``torchrun`` every process loads the data and :func:`~apr_small.train.fit` trains with
DDP (gloo on the CPU, NCCL on GPUs); ``--batch-size`` stays the *global* batch (each of
the ``W`` processes takes ``batch_size / W``, so it must divide), and only rank 0 writes
files. Errors in the input (an unknown model or scene, a missing dataset folder, an
unwritable ``--out``, a bad number, a run that already exists) print one message and
return 2 before anything is written.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser", "SEQUENCE_PROTOCOL", "VIEW_PROTOCOL", "CliError"]

#: chapter 11's TransAPR protocol: centred windows of ``T`` frames ``skip`` apart; a training
#: epoch holds the windows centred on every ``every``-th frame (``CentredWindows(every=...)``)
SEQUENCE_PROTOCOL = {"T": 3, "skip": 2, "every": 5}
#: chapter 12's MV-GNN protocol: disjoint random groups of the model's ``n_views`` frames within
#: blocks of ``window`` consecutive frames, redrawn every epoch (``ViewGroupDataset``)
VIEW_PROTOCOL = {"mode": "random", "window": 20}
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
CAMBRIDGE = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "Street")
_RUN_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
EXIT_USAGE = 2


class CliError(Exception):
    """A problem with the command's input: printed as one message, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print the usage and call sys.exit(2)
        raise CliError(f"{message} (see --help)")


def _number(kind, minimum, strict: bool = False):
    """An argparse ``type``: a ``kind`` (int or float) ``>= minimum`` (``> minimum`` when ``strict``)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if not (value > minimum if strict else value >= minimum):  # NaN fails both
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m apr_small.train`` (its ``--help`` lists every default)."""
    from .experiments import STANDARD_FIT, default_image_size, standard_steps
    from ..models import list_models

    p = _Parser(prog="python -m apr_small.train",
                description="Train one pose regressor on one scene with the book's protocol, evaluate it on the "
                            "test split, and write DIR/<run>.json. Under torchrun the same job runs data-parallel.",
                epilog="Defaults marked (protocol) are those of apr_small.course.experiments, the runs every chapter "
                       "trains; (budget) values follow APR_BUDGET or --budget (smoke / book / full). Exit "
                       "status: 0 done, 2 bad input (nothing written), 1 training diverged, 130 interrupted "
                       "(continue with --resume).")
    what = p.add_argument_group("what to train")
    what.add_argument("--model", required=True, help=f"a registered model: {', '.join(list_models())}")
    what.add_argument("--size", choices=("tiny", "paper"), default="tiny",
                      help="tiny: the CPU version the book trains; paper: the full-size network (default tiny)")
    data = p.add_argument_group("data (a synthetic scene, or one of the real datasets)")
    data.add_argument("--scene", required=True,
                      help="a synthetic scene (office, fire, ...); with --seven-scenes or --cambridge a scene "
                           "folder of that dataset (office, ShopFacade, ...)")
    real = data.add_mutually_exclusive_group()
    real.add_argument("--seven-scenes", metavar="ROOT", type=Path, help="root of a local copy of 7-Scenes")
    real.add_argument("--cambridge", metavar="ROOT", type=Path, help="root of a local copy of Cambridge Landmarks")
    data.add_argument("--image-size", type=_number(int, 8), metavar="PX",
                      help=f"square image size in pixels (budget: {_per_budget(default_image_size)})")
    fitg = p.add_argument_group("training")
    fitg.add_argument("--epochs", type=_number(int, 1),
                      help=f"epochs (protocol: the standard run's optimisation steps, "
                           f"{_per_budget(standard_steps)}, exactly: the last epoch is cut short)")
    fitg.add_argument("--batch-size", type=_number(int, 1),
                      help=f"global batch: images, windows (transapr) or view groups (mvgnn) per step "
                           f"(protocol: {STANDARD_FIT['batch_size']} images; transapr "
                           f"{_sequence_batch(SEQUENCE_PROTOCOL['T'])} windows of {SEQUENCE_PROTOCOL['T']}, mvgnn "
                           f"{_sequence_batch(4, round_=False)} groups of 4)")
    fitg.add_argument("--lr", type=_number(float, 0.0, strict=True),
                      help=f"Adam learning rate, cosine decay to 1%% (protocol: {STANDARD_FIT['lr']:g})")
    fitg.add_argument("--seed", type=_number(int, 0), default=0, help="seed of every random source (0)")
    fitg.add_argument("--val-every", type=_number(int, 0), default=0, metavar="N",
                      help="also print the test split's median errors every N epochs (monitoring only: the "
                           "last model is kept; default 0, never, as in the protocol)")
    fitg.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                      help="cpu or cuda (under torchrun, cuda:LOCAL_RANK); default cpu")
    fitg.add_argument("--budget", choices=("smoke", "book", "full"),
                      help="sets APR_BUDGET for this run: data sizes and the default image size and length "
                           "(default: the environment's APR_BUDGET, else book)")
    out = p.add_argument_group("output")
    out.add_argument("--out", required=True, type=Path, metavar="DIR",
                     help="receives DIR/<run>.json and the checkpoints DIR/checkpoints/<run>/")
    out.add_argument("--run", help="run name (default <model>_<scene>_seed<S>)")
    out.add_argument("--resume", action="store_true",
                     help="continue an interrupted run from its checkpoint (a finished run is not trained "
                          "again: it is evaluated and its JSON rewritten)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar (the lines per epoch stay)")
    return p


def _per_budget(fn) -> str:
    """``"smoke A, book B, full C"``: what ``fn()`` returns under each budget (for ``--help``)."""
    from ..config import BUDGETS

    saved, parts = os.environ.get("APR_BUDGET"), []
    try:
        for name in BUDGETS:
            os.environ["APR_BUDGET"] = name
            parts.append(f"{name} {fn()}")
    finally:
        if saved is None:
            os.environ.pop("APR_BUDGET", None)
        else:
            os.environ["APR_BUDGET"] = saved
    return ", ".join(parts)


def _sequence_batch(n: int, round_: bool = True) -> int:
    """Samples of ``n`` frames per step that keep about :data:`STANDARD_FIT`'s images per step
    (chapter 11 rounds, chapter 12 floors)."""
    from .experiments import STANDARD_FIT

    b = STANDARD_FIT["batch_size"]
    return max(1, round(b / n) if round_ else b // n)


# ----------------------------------------------------------------------------- data


def _real_scene(kind: str, root: Path, scene: str, image_size: int):
    from ..data import CambridgeLandmarks, SevenScenes

    cls, known = (SevenScenes, SEVEN_SCENES) if kind == "7-Scenes" else (CambridgeLandmarks, CAMBRIDGE)
    if not root.is_dir():
        raise CliError(f"the {kind} folder {root} does not exist (or is not a folder); pass the root of a local "
                       f"copy, holding one folder per scene ({', '.join(known)})")
    if not (root / scene).is_dir():
        present = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise CliError(f"unknown {kind} scene {scene!r}: {root / scene} is not a folder; scenes in {root}: "
                       f"{', '.join(present) or 'none'} (the dataset's scenes: {', '.join(known)})")
    try:
        return [cls(root, scene, split, image_size=image_size) for split in ("train", "test")]
    except (FileNotFoundError, ValueError) as err:
        raise CliError(str(err)) from None


def _scene_splits(args, image_size: int):
    """(train, test) base datasets of the chosen scene (single frames)."""
    if args.seven_scenes is not None:
        return _real_scene("7-Scenes", args.seven_scenes, args.scene, image_size)
    if args.cambridge is not None:
        return _real_scene("Cambridge", args.cambridge, args.scene, image_size)
    from ..data import SyntheticScene
    from .experiments import _split_kw  # the splits of experiments.scene_data, without its real-data switch
    from ..scenes import list_scenes

    if args.scene not in list_scenes():
        raise CliError(f"unknown scene {args.scene!r}; synthetic scenes: {', '.join(list_scenes())} "
                       "(for a real dataset pass --seven-scenes ROOT or --cambridge ROOT)")
    return [SyntheticScene(args.scene, split, image_size=image_size, **_split_kw(split, {}))
            for split in ("train", "test")]


def _task(model, train, test, seed: int) -> dict:
    """What a model family trains and is tested on, as its chapter does: the training samples,
    ``val`` (what fit validates on), ``test`` and ``evaluate(model, test, input_fn=...)`` (the
    metrics recorded), the loss and the protocol's batch."""
    from ..evaluate import evaluate
    from .experiments import STANDARD_FIT
    from ..losses import HomoscedasticLoss

    name = type(model).__name__
    if name == "TransAPR":  # chapter 11: every test frame scored once, as the centre of its window
        from ..data.samplers import CentredWindows, evaluate_centres
        from ..models.transapr import transapr_loss

        T, skip = SEQUENCE_PROTOCOL["T"], SEQUENCE_PROTOCOL["skip"]
        return {"train": CentredWindows(train, T, skip, every=SEQUENCE_PROTOCOL["every"]),
                "val": CentredWindows(test, T, skip), "test": test, "loss": transapr_loss(),
                "evaluate": functools.partial(evaluate_centres, T=T, skip=skip), "batch": _sequence_batch(T),
                "sample": f"centred windows of {T} frames, {skip} apart (chapter 11)"}
    if name == "MVGNN":  # chapter 12: every test frame in exactly one group of views
        from ..data.samplers import ViewGroupDataset
        from ..models.mvgnn import MVGNNLoss

        n = model.frames_per_sample
        test_views = ViewGroupDataset(test, n_views=n, seed=0, **VIEW_PROTOCOL)
        return {"train": ViewGroupDataset(train, n_views=n, seed=seed, **VIEW_PROTOCOL), "val": test_views,
                "test": test_views, "loss": MVGNNLoss(graph=True), "evaluate": evaluate,
                "batch": _sequence_batch(n, round_=False), "sample": f"groups of {n} views (chapter 12)"}
    return {"train": train, "val": test, "test": test, "loss": HomoscedasticLoss(), "evaluate": evaluate,
            "batch": STANDARD_FIT["batch_size"], "sample": "single images"}


# ----------------------------------------------------------------------------- files


def _check_out(out: Path) -> None:
    from ..train import probe_writable

    try:
        probe_writable(out)
    except OSError as err:
        raise CliError(f"--out {out} is not a writable folder ({err.strerror or err}); pass another --out") from None


def _check_existing(json_path: Path, ckpt: Path, resume: bool) -> None:
    if resume:
        return
    if json_path.exists():
        raise CliError(f"the run already exists: {json_path} is its result; pass --resume to load it without "
                       "training again, or another --out or --run")
    if (ckpt / "last.pt").exists():
        raise CliError(f"an unfinished run has a checkpoint at {ckpt / 'last.pt'}; pass --resume to continue it, "
                       "or another --out or --run")


def _record(path: Path, record: dict) -> None:
    from .results import _jsonable
    from ..io import atomic_write_text

    atomic_write_text(path, json.dumps(_jsonable(record), indent=1, sort_keys=True, allow_nan=False) + "\n")


class _BatchProbe:
    """Forward pre-hook that measures what this process trained: training forwards (steps) and
    the largest batch (samples per step of this process; the global batch is that times W)."""

    def __init__(self):
        self.steps = self.largest = 0

    def __call__(self, module, inputs):
        if module.training and inputs and hasattr(inputs[0], "shape"):
            self.steps += 1
            self.largest = max(self.largest, int(inputs[0].shape[0]))


# ----------------------------------------------------------------------------- main


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _epoch_line(epoch: int, epochs: int, h) -> str:
    parts = [f"epoch {epoch}/{epochs}", f"loss {h.train_loss[-1]:.4f}", f"lr {h.lr[-1]:.2e}"]
    if h.s_t[-1] is not None:
        parts.append(f"s_t {h.s_t[-1]:+.3f} s_q {h.s_q[-1]:+.3f}")
    if h.val[-1]:
        parts.append(f"test median {h.val[-1]['median_t_m']:.3f} m {h.val[-1]['median_r_deg']:.2f} deg")
    parts.append(f"{h.time_s[-1]:.1f} s")
    return " | ".join(parts)


def _join_process_group(device) -> None:
    """Create the process group here, not in :func:`~apr_small.train.fit`, so that it is never freed.

    torch 2.13's gloo group joins its worker threads when it is freed, holding the GIL, while a
    worker may still need the GIL to free the tensors of a finished collective: freed at the end
    of ``fit`` (with its DDP wrapper), it deadlocked 3 of 6 two-process CPU runs on a busy 2-core
    machine (both processes stuck in ``~ProcessGroupGloo``; a barrier before it did not help). A group that ``fit`` did not create is left alone, and :func:`main`
    ends a distributed process with ``os._exit`` (after flushing), which frees nothing.
    """
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        _OWN_GROUP.append(True)


_OWN_GROUP: list = []


def main(argv: list[str] | None = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) a process whose process group this command created
    does not return: it flushes its output and ends with ``os._exit(status)``
    (:func:`_join_process_group` says why)."""
    saved_budget = os.environ.get("APR_BUDGET")
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    try:
        code = _main(argv, rank, world)
    except CliError as err:
        prefix = f"rank {rank}: " if world > 1 and rank else ""
        print(f"python -m apr_small.train: error: {prefix}{err}", file=sys.stderr)
        code = EXIT_USAGE
    finally:  # --budget holds for this call only (main may be called in-process, by tests)
        if saved_budget is None:
            os.environ.pop("APR_BUDGET", None)
        else:
            os.environ["APR_BUDGET"] = saved_budget
    if _OWN_GROUP:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv, rank: int, world: int) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help
        return int(done.code or 0)
    if args.budget:
        os.environ["APR_BUDGET"] = args.budget

    import torch

    from ..config import budget, seed_everything
    from .experiments import _steps_per_epoch, code_version, default_image_size, standard_fit, standard_steps
    from .experiments import steps_to_epochs
    from ..models import build_model, list_models
    from ..train import CheckpointError, TrainingDiverged, fit

    if args.model not in list_models():
        raise CliError(f"unknown model {args.model!r}; models: {', '.join(list_models())}")
    run = args.run or f"{args.model}_{args.scene}_seed{args.seed}"
    if not _RUN_NAME.match(run):
        raise CliError(f"--run {run!r} may only use letters, digits, '_', '-' and '.'")
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError("--device cuda: no CUDA device is available to this PyTorch "
                           f"({torch.__version__}); use --device cpu")
        if world > 1:
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
    json_path, ckpt = args.out / f"{run}.json", args.out / "checkpoints" / run
    _check_existing(json_path, ckpt, args.resume)

    image_size = args.image_size or default_image_size()
    train_base, test_base = _scene_splits(args, image_size)
    seed_everything(args.seed)  # as experiments.train_and_evaluate: the weights depend on the seed only
    model = build_model(args.model, args.size)
    task = _task(model, train_base, test_base, args.seed)
    batch = args.batch_size or task["batch"]
    if batch % world:
        raise CliError(f"--batch-size {batch} is the global batch and must divide among the {world} processes "
                       f"(each takes batch / {world}); pass a multiple of {world}")
    n_train = len(task["train"])
    max_steps = None if args.epochs else standard_steps()  # the protocol's exact steps, as in the book
    epochs = args.epochs or steps_to_epochs(standard_steps(), n_train, batch)
    if rank == 0:
        _check_out(args.out)

    kw = dict(standard_fit(), batch_size=batch)
    if args.lr is not None:
        kw["lr"] = args.lr
    probe = _BatchProbe()
    hook = model.register_forward_pre_hook(probe)
    say = print if rank == 0 else (lambda *a, **k: None)
    n_params = sum(p.numel() for p in model.parameters())
    say(f"{run}: {args.model} ({args.size}, {n_params:,} parameters) on {args.scene} "
        f"({len(train_base)} training, {len(test_base)} test frames at {image_size} px; {task['sample']}), "
        f"{epochs} epochs x {_plural(_steps_per_epoch(n_train, batch), 'step')}, batch {batch}"
        + (f" = {world} x {batch // world}" if world > 1 else "") + f", {budget()} budget, {device}")

    from tqdm.auto import tqdm

    def each_epoch(epoch, history):
        if rank == 0:
            tqdm.write(_epoch_line(epoch, epochs, history))

    if world > 1:
        _join_process_group(device)
    start = time.perf_counter()
    try:
        history = fit(model, task["train"], val_set=task["val"] if args.val_every else None, loss=task["loss"],
                      epochs=epochs, seed=args.seed, checkpoint_dir=ckpt, resume=args.resume,
                      progress=not args.no_progress, device=device, val_every=max(1, args.val_every),
                      callback=each_epoch, max_steps=max_steps, **kw)
    except CheckpointError as err:
        raise CliError(f"{err} From the command line: delete it, or pass another --run or --out.") from None
    except TrainingDiverged as err:
        print(f"python -m apr_small.train: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\ninterrupted; the checkpoint of the last finished epoch is kept in {ckpt}: run the same "
              "command with --resume to continue", file=sys.stderr)
        return 130
    finally:
        hook.remove()
    if rank != 0:
        return 0
    seconds = time.perf_counter() - start
    metrics = task["evaluate"](model, task["test"], input_fn=lambda b: b["image"].to(device))
    resumed = getattr(history, "resumed_at", 0)
    arguments = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    arguments.update(run=run, image_size=image_size, epochs=epochs, batch_size=batch, lr=kw["lr"], budget=budget())
    record = {
        "name": run, "budget": budget(), "args": arguments,
        "metrics": {k: v for k, v in metrics.items() if k not in ("t_pred", "q_pred")},
        "train_s": history.time_s[-1] if history.time_s else 0.0,
        "history": history.as_dict(),
        "config": {"model": type(model).__name__, "n_params": n_params, "code": code_version(),
                   "fit": {k: v for k, v in kw.items() if k != "augment"}, "augment": type(kw["augment"]).__name__,
                   "samples": task["sample"], "n_train": n_train, "steps_per_epoch": _steps_per_epoch(n_train, batch),
                   "world_size": world, "device": str(device), "checkpoint": str(ckpt / "last.pt"),
                   "epochs_trained_now": epochs - resumed, "seconds_this_call": seconds,
                   "measured": {"steps": probe.steps, "batch_per_process": probe.largest or None}},
    }
    _record(json_path, record)
    say(f"{run}: median {metrics['median_t_m']:.3f} m, {metrics['median_r_deg']:.2f} deg on {metrics['n']} test "
        f"frames; trained {record['train_s']:.1f} s" + (" (nothing trained now: the run was finished)"
                                                         if resumed >= epochs else "") + f" -> {json_path}")
    return 0
