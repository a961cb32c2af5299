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

The protocol is the model family's row of :mod:`apr_small.course.protocols`, the one its
chapter trains its headline run with (our choices, stated there): the row's samples (single
images, TransAPR's centred windows, MV-GNN's groups of views), loss, learning rate, batch and
input, on top of :func:`~apr_small.course.protocols.standard_fit` (Adam, cosine decay, colour
jitter) for :func:`~apr_small.course.protocols.standard_steps` optimisation steps exactly (the
last epoch cut short, the cosine decaying per step), the last model evaluated with the row's
test protocol. ``--variant`` builds another variant of the family
(``build_model(model, size, variant=...)``); ``--epochs``, ``--batch-size`` and ``--lr``
override the row. With the defaults, ``--model F --scene office`` trains exactly the run of
``apr_small.course.experiments.protocol_run(F, "office")`` and gives the same numbers: both
record the same run key (:func:`apr_small.course.experiments.run_key`; :func:`plan` computes
it without training).

Under ``torchrun`` every process loads the data and :func:`~apr_small.train.fit` trains with
DDP (gloo on the CPU, NCCL on GPUs); ``--batch-size`` stays the *global* batch (each of
the ``W`` processes takes ``batch_size / W``, so it must divide), and only rank 0 writes
files. Errors in the input (an unknown model or scene, a missing dataset folder, an
unwritable ``--out``, a bad number, a run that already exists) print one message and
return 2 before anything is written.

Exit status (:data:`EXIT_CODES`; the README has the same table): 0 done; 1 training diverged;
2 bad input, or a run refused (it exists, another process holds its lock, its checkpoint is
of another run or gone), or no space left on the disk (nothing is half-written: the last
checkpoint is kept); 3 a process of a data-parallel run stopped answering for
``--ddp-timeout`` seconds; 130 interrupted (Ctrl-C; what was saved is kept). A run holds the
lock ``<out>/<run>.lock`` for its whole life (:func:`apr_small.io.exclusive_lock`), so two
commands never train, or write, the same run at once.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .experiments import RunPlan
    from .protocols import Protocol

__all__ = ["main", "plan", "build_parser", "CliError"]

SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
CAMBRIDGE = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "Street")
EXIT_USAGE = 2
#: exit status -> what it means (the README's table of exit codes is this one)
EXIT_CODES = {
    0: "done: the result is written",
    1: "training diverged (the last good checkpoint is kept)",
    2: "bad input, or the run is refused (it exists, another process holds it, its checkpoint is of another "
       "run or gone), or no space is left on the disk; nothing is half-written",
    3: "a process of a data-parallel run stopped answering for --ddp-timeout seconds",
    130: "interrupted (Ctrl-C): what was saved is kept; continue with --resume",
}
EXIT_DIVERGED, EXIT_STOPPED, EXIT_INTERRUPTED = 1, 3, 130


class CliError(Exception):
    """A problem with the command's input: printed as one message, exit status 2."""


class _Interrupted(KeyboardInterrupt):
    """Ctrl-C outside training, with the message that says what was kept."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print the usage and call sys.exit(2)
        raise CliError(f"{message} (see --help)")


def _number(kind, minimum, strict: bool = False, maximum=None):
    """An argparse ``type``: a finite ``kind`` (int or float) ``>= minimum`` (``> minimum`` when
    ``strict``) and, with ``maximum``, ``<= maximum``; NaN and infinities are refused."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if not (value > minimum if strict else value >= minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {text}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m apr_small.train`` (its ``--help`` lists every default)."""
    from ..config import MAX_SEED
    from ..train.distributed import DDP_TIMEOUT_S
    from .experiments import default_image_size
    from .protocols import standard_steps
    from ..models import list_models

    p = _Parser(prog="python -m apr_small.train",
                description="Train one pose regressor on one scene with the book's protocol, evaluate it on the "
                            "test split, and write DIR/<run>.json. Under torchrun the same job runs data-parallel.",
                epilog="Defaults marked (protocol) are those of the model's row in apr_small.course.protocols, the "
                       "headline run its chapter trains; (budget) values follow APR_BUDGET or --budget "
                       "(smoke / book / full). Exit status: "
                       + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items()) + ".")
    what = p.add_argument_group("what to train")
    what.add_argument("--model", required=True, help=f"a registered model: {', '.join(list_models())}")
    what.add_argument("--size", choices=("tiny", "paper"), default="tiny",
                      help="tiny: the CPU version the book trains; paper: the full-size network (default tiny)")
    what.add_argument("--variant", metavar="NAME",
                      help="a variant of the model's family, built as build_model(model, size, variant=NAME) "
                           "(default: the one its chapter trains)")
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
                           f"(protocol: {_protocol_values(lambda r: f'{r.batch_size} {r.sampler.samples}')})")
    fitg.add_argument("--lr", type=_number(float, 0.0, strict=True),
                      help="Adam learning rate, cosine decay to 1%% "
                           f"(protocol: {_protocol_values(lambda r: f'{r.lr:g}')})")
    fitg.add_argument("--seed", type=_number(int, 0, maximum=MAX_SEED), default=0,
                      help=f"seed of every random source, 0 to {MAX_SEED} (0)")
    fitg.add_argument("--val-every", type=_number(int, 0), default=0, metavar="N",
                      help="also print the test split's median errors every N epochs (monitoring only: the "
                           "last model is kept; default 0, never, as in the protocol)")
    fitg.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                      help="cpu or cuda (under torchrun, cuda:LOCAL_RANK); default cpu")
    fitg.add_argument("--ddp-timeout", type=_number(float, 0.0, strict=True), default=DDP_TIMEOUT_S,
                      metavar="SECONDS",
                      help="under torchrun: how long a process waits for the others in a collective before it "
                           "stops, naming the rank that stopped answering (exit status 3; default %(default)g)")
    fitg.add_argument("--budget", choices=("smoke", "book", "full"),
                      help="the budget of this run: data sizes and the default image size and length "
                           "(default: the environment's APR_BUDGET, else book)")
    out = p.add_argument_group("output")
    out.add_argument("--out", required=True, type=Path, metavar="DIR",
                     help="receives DIR/<run>.json and the checkpoints DIR/checkpoints/<run>/")
    out.add_argument("--run", help="run name (default <run>[_<variant>]_<scene>_seed<S>, <run> the stem of the "
                                   "chapter's runs: posenet_office_seed0, cohatnet_rgbd_office_seed0, ...)")
    out.add_argument("--resume", action="store_true",
                     help="continue an interrupted run from its checkpoint (a finished run is not trained "
                          "again: it is evaluated and its JSON rewritten)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar (the lines per epoch stay)")
    return p


def _per_budget(fn) -> str:
    """``"smoke A, book B, full C"``: what ``fn()`` returns under each budget (for ``--help``)."""
    from ..config import BUDGETS, budget_scope

    parts = []
    for name in BUDGETS:
        with budget_scope(name):
            parts.append(f"{name} {fn()}")
    return ", ".join(parts)


def _protocol_values(value) -> str:
    """``"A; transapr B, mvgnn C"``: ``value(row)`` of the standard protocol, then of every row that differs."""
    from .protocols import PROTOCOLS

    rows = list(PROTOCOLS.values())
    common = value(rows[0])
    others = [f"{r.family} {value(r)}" for r in rows[1:] if value(r) != common]
    return common + (f"; {', '.join(others)}" if others else "")


# ----------------------------------------------------------------------------- data


def _real_scene(kind: str, root: Path, scene: str, image_size: int, depth: bool = True):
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
        kw = {"depth": depth} if cls is SevenScenes else {}  # depth maps are read only for RGB-D models
        return [cls(root, scene, split, image_size=image_size, **kw) for split in ("train", "test")]
    except (FileNotFoundError, ValueError) as err:
        raise CliError(str(err)) from None


def _scene_splits(args, image_size: int, depth: bool = True):
    """(train, test) base datasets of the chosen scene (single frames); ``depth``: whether 7-Scenes
    reads its depth maps (only a model that takes them)."""
    if args.seven_scenes is not None:
        return _real_scene("7-Scenes", args.seven_scenes, args.scene, image_size, depth)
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


# ----------------------------------------------------------------------------- files


def _check_out(out: Path) -> None:
    from ..train import probe_writable

    try:
        probe_writable(out)
    except OSError as err:
        raise CliError(f"--out {out} is not a writable folder ({err.strerror or err}); pass another --out") from None


def _check_existing(json_path: Path, ckpt: Path, resume: bool) -> None:
    """Refuse a run that would overwrite a recorded result: without ``resume`` any run that has a
    result or a checkpoint; with it, a result whose checkpoint is gone (it cannot be loaded, only
    trained again, which would replace the result)."""
    last = ckpt / "last.pt"
    if resume:
        if json_path.exists() and not last.exists():
            raise CliError(f"--resume: the run's result {json_path} exists but its checkpoint {last} does not, so the "
                           "run cannot be loaded without training it again, which would overwrite that result; "
                           f"delete {json_path} to train the run anew, or pass another --out or --run")
        return
    if json_path.exists():
        if last.exists():
            how = "pass --resume to load it and evaluate it again without training"
        else:
            how = (f"its checkpoint {last} is gone, so --resume cannot load it: delete {json_path} to train it "
                   "anew")
        raise CliError(f"the run already exists: {json_path} is its result; {how}, or pass another --out or --run")
    if last.exists():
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


def main(argv: list[str] | None = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) the command creates the process group itself, before
    :func:`~apr_small.train.fit`, so that it is never freed: torch 2.13's gloo group joins its
    worker threads when it is freed, holding the GIL, while a worker may still need the GIL to
    free the tensors of a finished collective; freed at the end of ``fit`` (with its DDP
    wrapper), it deadlocked 3 of 6 two-process CPU runs on a busy 2-core machine (both processes
    stuck in ``~ProcessGroupGloo``; a barrier before it did not help). ``fit`` leaves a group it
    did not create alone, and a process whose group this command created does not return: it
    flushes its output and ends with ``os._exit(status)``, which frees nothing.

    Under ``torchrun`` every process also exits when its parent, the torchrun agent, does
    (:func:`apr_small.train.distributed.exit_with_parent`). A full disk or quota anywhere (the
    checkpoint, the result, a scene cache) is one message naming the file, exit status 2;
    Ctrl-C before or after training is 130, as during it (:data:`EXIT_CODES`)."""
    from ..config import dist_env
    from ..io import NO_SPACE
    from ..train.distributed import exit_with_parent, group_exists

    try:
        env = dist_env()
    except ValueError as err:  # RANK / WORLD_SIZE / LOCAL_RANK that are not numbers
        print(f"python -m apr_small.train: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    rank, world = env.rank, env.world_size
    if world > 1:
        exit_with_parent()  # a killed torchrun agent leaves no worker behind
    had_group = group_exists()
    prefix = f"rank {rank}: " if world > 1 and rank else ""
    try:
        code = _main(argv, rank, world)
    except CliError as err:
        print(f"python -m apr_small.train: error: {prefix}{err}", file=sys.stderr)
        code = EXIT_USAGE
    except OSError as err:
        if err.errno not in NO_SPACE:
            raise
        where = f" (writing {err.filename})" if err.filename and str(err.filename) not in str(err.strerror) else ""
        print(f"python -m apr_small.train: error: {prefix}{err.strerror or err}{where}; nothing was half-written "
              "and the last checkpoint is kept: free space and run the same command again (with --resume if it "
              "had started training)", file=sys.stderr)
        code = EXIT_USAGE
    except KeyboardInterrupt as err:
        what = str(err) if isinstance(err, _Interrupted) else \
            "interrupted before training; nothing of the run was written"
        print(f"\n{prefix}{what}", file=sys.stderr)
        code = EXIT_INTERRUPTED
    if world > 1 and not had_group and group_exists():  # _main created it: never free it (see above)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv, rank: int, world: int) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help
        return int(done.code or 0)
    from ..config import budget_scope

    with budget_scope(_budget_arg(args)):  # --budget holds for this call only (tests call main in-process)
        job = _prepare(args, world)
        with _hold_run(job, rank):
            return _train(job, rank, world)


def _budget_arg(args) -> str | None:
    """``--budget``, or ``None`` after checking that ``APR_BUDGET`` names a budget (``CliError`` if not)."""
    from ..config import budget

    if args.budget is None:
        try:
            budget()
        except ValueError as err:
            raise CliError(str(err)) from None
    return args.budget


@contextmanager
def _hold_run(job: "_Job", rank: int):
    """Hold the lock ``<out>/<run>.lock`` while the block runs (rank 0), after checking ``--out`` and,
    once more under the lock, that the run may be written (:func:`_check_existing`). Another
    process holding it is a :class:`CliError` naming that process."""
    from ..io import LockHeld, exclusive_lock

    if rank != 0:
        yield
        return
    args = job.args
    _check_out(args.out)
    lock = args.out / f"{job.plan.name}.lock"
    with ExitStack() as stack:
        try:
            stack.enter_context(exclusive_lock(lock))
        except LockHeld as err:
            raise CliError(f"the run {job.plan.name} is being trained by another process: "
                           f"{err.holder or 'a process'} holds its lock {err.path}; wait for it to finish (then "
                           "pass --resume to load its result), or pass another --out or --run") from None
        _check_existing(job.json_path, job.ckpt, args.resume)  # again: another run may have finished meanwhile
        try:
            yield
        except KeyboardInterrupt:  # outside fit (which has its own message): while evaluating or recording
            last = job.ckpt / "last.pt"
            kept = (f"the checkpoint {last} is kept: run the same command with --resume to evaluate it without "
                    "training again" if last.exists() else "nothing of this run was written")
            raise _Interrupted(f"interrupted before the result was written; {kept}") from None


@dataclass
class _Job:
    """What one command trains: its arguments, the family's protocol row, the run's plan and files."""

    args: argparse.Namespace
    row: Protocol
    plan: RunPlan
    frames: Any        # the training split, single frames
    test_frames: Any   # the test split, single frames
    image_size: int
    device: Any
    json_path: Path
    ckpt: Path


def plan(argv: list[str]) -> RunPlan:
    """What ``main(argv)`` would train, without training or writing anything: the run's
    :class:`~apr_small.course.experiments.RunPlan` (seeded model, data, fit settings, config and
    run key). Bad input raises :class:`CliError`."""
    from ..config import budget_scope, dist_env

    args = build_parser().parse_args(argv)
    with budget_scope(_budget_arg(args)):
        return _prepare(args, dist_env().world_size).plan


def _prepare(args, world: int) -> _Job:
    """Check the input, load the data and plan the run of ``PROTOCOLS[args.model]`` (nothing written)."""
    import torch

    from ..config import dist_env
    from ..models import list_models
    from .experiments import default_image_size, plan_run
    from .protocols import PROTOCOLS
    from .results import check_run_name

    if args.model not in list_models():
        raise CliError(f"unknown model {args.model!r}; models: {', '.join(list_models())}")
    if args.model not in PROTOCOLS:
        raise CliError(f"model {args.model!r} has no training protocol; apr_small.course.protocols has rows for "
                       f"{', '.join(PROTOCOLS)}")
    row = PROTOCOLS[args.model]
    run = args.run if args.run is not None else \
        f"{row.run}{'_' + args.variant if args.variant else ''}_{args.scene}_seed{args.seed}"
    try:
        check_run_name(run, "--run")
    except ValueError as err:
        raise CliError(str(err)) from None
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError("--device cuda: no CUDA device is available to this PyTorch "
                           f"({torch.__version__}); use --device cpu")
        if world > 1:
            device = torch.device("cuda", dist_env().local_rank)
            torch.cuda.set_device(device)
    json_path, ckpt = args.out / f"{run}.json", args.out / "checkpoints" / run
    _check_existing(json_path, ckpt, args.resume)

    image_size = args.image_size or default_image_size()
    frames, test_frames = _scene_splits(args, image_size, depth=row.in_channels > 3)
    if row.in_channels > 3 and "depth" not in frames[0]:
        raise CliError(f"--model {args.model} trains on RGB-D images (its protocol, chapter {int(row.chapter)}), and "
                       f"the {'Cambridge' if args.cambridge else 'chosen'} scene {args.scene!r} has no depth; use a "
                       "synthetic scene or --seven-scenes")
    kw = row.fit_kwargs()
    if args.batch_size:
        kw["batch_size"] = args.batch_size
    if args.lr is not None:
        kw["lr"] = args.lr
    if kw["batch_size"] % world:
        raise CliError(f"--batch-size {kw['batch_size']} is the global batch and must divide among the {world} "
                       f"processes (each takes batch / {world}); pass a multiple of {world}")

    if args.variant is not None:
        from ..models import model_variants, variant_row

        try:
            variant_row(model_variants(args.model), args.variant, args.model)
        except ValueError as err:  # an unknown variant: the registry names the known ones
            raise CliError(f"--model {args.model} --variant {args.variant}: {err}") from None
    # described in the run key as experiments.protocol_plan describes the chapter's build
    build = functools.partial(row.build, args.size, args.variant)
    hardware = {"device": str(device), "world_size": world} if device.type != "cpu" or world > 1 else None
    plan_ = plan_run(run, build, row.sampler.train(frames, args.seed), row.sampler.test(test_frames),
                     loss=row.loss(frames, variant=args.variant), seed=args.seed, epochs=args.epochs,
                     steps=None if args.epochs else row.n_steps(), evaluate_fn=row.evaluate_fn, hardware=hardware,
                     **kw)
    return _Job(args, row, plan_, frames, test_frames, image_size, device, json_path, ckpt)


def _final_weights(job: _Job, finished_before: bool) -> str:
    """The digest of the weights the run ended with (:func:`apr_small.runspec.state_digest`), recorded
    beside its checkpoint; for a run that was finished before this call, checked against that record
    and the ``weights`` of ``<run>.json`` (:func:`~apr_small.course.experiments.verify_weights`) first."""
    from ..train import CheckpointError
    from .experiments import remember_weights, verify_weights

    if not finished_before:
        return remember_weights(job.ckpt, job.plan.model)
    try:
        recorded = json.loads(job.json_path.read_text()).get("config", {}).get("weights")
    except (OSError, ValueError, AttributeError):
        recorded = None  # no readable result: the record beside the checkpoint decides
    try:
        return verify_weights(job.ckpt, job.plan.model, recorded)
    except CheckpointError as err:
        raise CliError(f"{err} Nothing was written.") from None


def _batch_that_runs(batch: int, n_train: int, world: int) -> int:
    """The global batch a step takes: ``batch``, or all ``n_train`` samples when there are fewer
    (each of the ``world`` processes takes at most its share, ``ceil(n_train / world)``)."""
    return world * min(batch // world, -(-n_train // world))


def _checkpoint_bytes(model, loss) -> int:
    """About the size of the run's checkpoint: the weights and Adam's two moments of every parameter
    (the model's and the loss's), plus the buffers and 1 MB for the rest."""
    import torch.nn as nn

    modules = [m for m in (model, loss) if isinstance(m, nn.Module)]
    params = sum(t.numel() * t.element_size() for m in modules for t in m.parameters())
    buffers = sum(t.numel() * t.element_size() for m in modules for t in m.buffers())
    return 3 * params + buffers + 1_000_000


def _test_metrics(job: _Job, input_fn) -> dict | None:
    """The test metrics of the trained model, or ``None`` (after one message) when its predictions
    show that training diverged though no step's loss was non-finite: a quaternion of zero norm,
    or errors that are not finite. Nothing is recorded for such a model."""
    try:
        metrics = job.plan.metrics(input_fn=input_fn)
    except ValueError as err:
        if "zero norm" not in str(err):
            raise
        metrics, why = None, "a predicted quaternion has (near) zero norm"
    else:
        why = "its median test errors are not finite"
        if all(math.isfinite(metrics[k]) for k in ("median_t_m", "median_r_deg")):
            return metrics
    print(f"python -m apr_small.train: training diverged: {why}; lower the learning rate (--lr, now "
          f"{job.plan.fit_kwargs['lr']:g}). No result is recorded; the checkpoint {job.ckpt / 'last.pt'} holds the "
          "diverged weights: delete it (or pass another --run) to train again", file=sys.stderr)
    return None


def _train(job: _Job, rank: int, world: int) -> int:
    """Train ``job.plan`` (DDP under torchrun), evaluate it on the test split, write ``<run>.json`` (rank 0)."""
    from ..config import budget
    from ..runspec import code_version
    from ..io import NO_SPACE
    from ..train import CheckpointError, TrainingDiverged, fit, probe_writable, steps_per_epoch
    from ..train.distributed import PeerTimeout, join_process_group

    args, row, p, device = job.args, job.row, job.plan, job.device
    batch, n_train = p.fit_kwargs["batch_size"], len(p.train_set)
    ran = _batch_that_runs(batch, n_train, world)
    probe = _BatchProbe()
    hook = p.model.register_forward_pre_hook(probe)
    say = print if rank == 0 else (lambda *a, **k: None)
    n_params = p.config["n_params"]
    say(f"{p.name}: {args.model}{' ' + args.variant if args.variant else ''} ({args.size}, {n_params:,} parameters) "
        f"on {args.scene} ({len(job.frames)} training, {len(job.test_frames)} test frames at {job.image_size} px; "
        f"{row.sampler.describe()}), {p.epochs} epochs x {_plural(steps_per_epoch(n_train, batch), 'step')}, "
        f"batch {ran}" + (f" = {world} x {ran // world}" if world > 1 else "")
        + (f" (--batch-size {batch} is more than the {n_train} training samples: each step takes them all)"
           if ran != batch else "")
        + f", lr {p.fit_kwargs['lr']:g}, {budget()} budget, {device}; run key {p.key}")

    from tqdm.auto import tqdm

    def each_epoch(epoch, history):
        if rank == 0:
            tqdm.write(_epoch_line(epoch, p.epochs, history))

    if world > 1:
        join_process_group(device, args.ddp_timeout)  # here, not in fit, so that it is never freed (main says why)
    if rank == 0 and not (args.resume and (job.ckpt / "last.pt").exists()):
        probe_writable(job.ckpt, need_bytes=_checkpoint_bytes(p.model, p.loss))  # room for one checkpoint
    start = time.perf_counter()
    try:
        history = fit(p.model, p.train_set, val_set=row.sampler.val(job.test_frames) if args.val_every else None,
                      loss=p.loss, epochs=p.epochs, seed=p.seed, checkpoint_dir=job.ckpt, resume=args.resume,
                      progress=not args.no_progress, device=device, val_every=max(1, args.val_every),
                      callback=each_epoch, origin=p.origin, ddp_timeout=args.ddp_timeout, **p.fit_kwargs)
    except CheckpointError as err:
        raise CliError(f"{err} From the command line: delete it, or pass another --run or --out.") from None
    except TrainingDiverged as err:
        print(f"python -m apr_small.train: {err}", file=sys.stderr)
        return EXIT_DIVERGED
    except PeerTimeout as err:
        print(f"python -m apr_small.train: {err}", file=sys.stderr)
        return EXIT_STOPPED
    except KeyboardInterrupt:
        print(f"\ninterrupted; the checkpoint of the last finished epoch is kept in {job.ckpt}: run the same "
              "command with --resume to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as err:
        if err.errno not in NO_SPACE:
            raise
        raise CliError(f"{err.strerror} (writing {err.filename}); the checkpoint of the last finished epoch, if "
                       f"any, is kept in {job.ckpt}: free space and run the same command with --resume to "
                       "continue") from None
    finally:
        hook.remove()
    if rank != 0:
        return 0
    seconds = time.perf_counter() - start
    weights = _final_weights(job, history.resumed_at >= p.epochs)
    model_input = row.input_fn or (lambda b: b["image"])
    metrics = _test_metrics(job, lambda b: model_input(b).to(device))
    if metrics is None:
        return EXIT_DIVERGED
    resumed = history.resumed_at
    kw = p.fit_kwargs
    arguments = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    arguments.update(run=p.name, image_size=job.image_size, epochs=p.epochs, batch_size=ran, lr=kw["lr"],
                     budget=budget())
    if ran != batch:  # what ran is recorded; what was asked for beside it
        arguments["batch_size_asked"] = batch
    record = {
        "name": p.name, "budget": budget(), "args": arguments,
        "metrics": {k: v for k, v in metrics.items() if k not in ("t_pred", "q_pred")},
        "train_s": history.time_s[-1] if history.time_s else 0.0,
        "history": history.as_dict(),
        "config": {"model": p.config["model"], "n_params": n_params, "code": code_version(), "key": p.key,
                   "protocol": row.family,
                   "fit": {k: (ran if k == "batch_size" else v) for k, v in kw.items()
                           if k not in ("augment", "input_fn")},
                   "augment": type(kw["augment"]).__name__,
                   "input": getattr(kw.get("input_fn"), "__name__", "image"), "loss": row.loss.__name__,
                   "samples": row.sampler.describe(), "n_train": n_train,
                   "steps_per_epoch": steps_per_epoch(n_train, batch),
                   "world_size": world, "device": str(device), "checkpoint": str(job.ckpt / "last.pt"),
                   "weights": weights,
                   "epochs_trained_now": p.epochs - resumed, "seconds_this_call": seconds,
                   "measured": {"steps": probe.steps, "batch_per_process": probe.largest or None}},
    }
    _record(job.json_path, record)
    say(f"{p.name}: median {metrics['median_t_m']:.3f} m, {metrics['median_r_deg']:.2f} deg on {metrics['n']} test "
        f"frames; trained {record['train_s']:.1f} s" + (" (nothing trained now: the run was finished)"
                                                         if resumed >= p.epochs else "") + f" -> {job.json_path}")
    return 0
