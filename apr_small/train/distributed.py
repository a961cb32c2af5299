"""Data-parallel training (DDP) for :func:`apr_small.train.fit`: the process group and its collectives.

Under ``torchrun --nproc_per_node W`` every process runs the same ``fit``; each takes
``batch_size // W`` samples of every batch from a seeded ``DistributedSampler``, and
``DistributedDataParallel`` averages the gradients, so all processes hold the same
weights after every step. Whether to run distributed is read from
:func:`apr_small.config.dist_env` (``WORLD_SIZE`` > 1), never from ``os.environ`` here;
once the process group exists its rank and size are the group's.

The helpers below do nothing (and cost nothing) in a single process: the engine calls them
unconditionally.

Two things keep a broken run from hanging. Every collective gives up after ``timeout``
seconds (:data:`DDP_TIMEOUT_S` unless ``fit(ddp_timeout=...)`` or ``--ddp-timeout`` says
otherwise, instead of torch's 30 minutes), and :func:`timed_out` turns the backend's
error into a :class:`PeerTimeout` that names the ranks that stopped answering and the
collective this one waited in. And a worker exits when its parent (the torchrun agent)
goes (:func:`exit_with_parent`), so a killed agent leaves no orphans training on.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.nn as nn
from torch.utils.data import Dataset

from ..config import dist_env

__all__ = ["Group", "group_exists", "join_process_group", "start", "stop", "wrap", "sampler", "any_rank", "mean_over_ranks",
           "from_rank0", "broadcast_buffers", "DDP_TIMEOUT_S", "PeerTimeout", "timed_out", "exit_with_parent"]

#: seconds a process waits in a collective for the others before it gives up (torch's default is 30 minutes)
DDP_TIMEOUT_S = 300.0


@dataclass(frozen=True)
class Group:
    """The processes one call of ``fit`` trains with.

    ``enabled``: DDP is used (also for a group of one, with ``distributed=True``);
    ``rank``, ``world``: this process and the number of processes (0 and 1 without DDP);
    ``own``: ``fit`` created the process group, so it destroys it at the end.
    """

    enabled: bool = False
    rank: int = 0
    world: int = 1
    own: bool = False


def group_exists() -> bool:
    """Whether this process has a default process group (``torch.distributed`` initialised)."""
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized()


_timeout_s = DDP_TIMEOUT_S  # the timeout of the group this process joined (for the messages)
_exits_with_parent = 0  # the pid of the process that called exit_with_parent()


def join_process_group(device: torch.device, timeout: float = DDP_TIMEOUT_S) -> bool:
    """Create the default process group (NCCL for a CUDA ``device``, else gloo) unless it exists.

    Returns whether this call created it. The rank and world size come from torchrun's
    environment (``env://``); every collective of the group gives up after ``timeout``
    seconds (:func:`timed_out`). The process is made to exit with its parent
    (:func:`exit_with_parent`). A caller that creates the group before :func:`start` keeps it:
    ``fit`` destroys only a group it created. The command line does so, because freeing a gloo
    group can deadlock (:func:`apr_small.course.cli.main` says how).
    """
    import torch.distributed as dist

    global _timeout_s
    if dist.is_initialized():
        return False
    if not timeout > 0:  # NaN too
        raise ValueError(f"the DDP timeout must be > 0 seconds, got {timeout}")
    exit_with_parent()
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timedelta(seconds=timeout))
    _timeout_s = float(timeout)
    return True


def start(device: torch.device, distributed: bool | None, timeout: float = DDP_TIMEOUT_S) -> Group:
    """The :class:`Group` of a ``fit`` call: DDP when ``distributed`` is True, or when it is
    ``None`` and :func:`apr_small.config.dist_env` says ``WORLD_SIZE`` > 1; the process group is
    created here when it does not exist yet (:func:`join_process_group`, with ``timeout``)."""
    enabled = dist_env().distributed if distributed is None else distributed
    if not enabled:
        return Group()
    import torch.distributed as dist

    own = join_process_group(device, timeout)
    return Group(True, dist.get_rank(), dist.get_world_size(), own)


def stop(group: Group) -> None:
    """Destroy the process group if :func:`start` created it."""
    if group.own:
        import torch.distributed as dist

        dist.destroy_process_group()


def wrap(module: nn.Module, device: torch.device, group: Group) -> nn.Module:
    """``module`` in ``DistributedDataParallel`` under DDP (rank 0's weights are broadcast), else as it is."""
    if not group.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(module, device_ids=[device.index] if device.type == "cuda" else None)


def sampler(dataset: Dataset, group: Group, seed: int, epoch: int, drop_last: bool):
    """This process's share of an epoch's shuffled indices (``DistributedSampler`` seeded with
    ``seed``, at ``epoch``)."""
    from torch.utils.data.distributed import DistributedSampler

    out = DistributedSampler(dataset, num_replicas=group.world, rank=group.rank, shuffle=True, seed=seed,
                             drop_last=drop_last)
    out.set_epoch(epoch)
    return out


def any_rank(flag: bool, group: Group, device: torch.device) -> bool:
    """Whether ``flag`` is true on any process (an all-reduce with MAX), so that all stop together."""
    value = torch.tensor(float(flag), device=device)
    if group.enabled:
        import torch.distributed as dist

        dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def mean_over_ranks(total: torch.Tensor, count: int, group: Group) -> float:
    """The mean over every process of ``total`` (a float64 sum over ``count`` samples) per sample:
    ``sum(total) / sum(count)`` (an all-reduce; 0 when no process had a sample)."""
    sums = torch.stack([total, torch.tensor(float(count), dtype=torch.float64)])
    if group.enabled:
        import torch.distributed as dist

        dist.all_reduce(sums)
    return float(sums[0] / sums[1].clamp_min(1))


def from_rank0(flag: bool, group: Group, device: torch.device) -> bool:
    """Rank 0's ``flag``, on every process (a broadcast)."""
    if not group.enabled:
        return flag
    import torch.distributed as dist

    value = torch.tensor(float(flag), device=device)
    dist.broadcast(value, 0)
    return bool(value.item())


def broadcast_buffers(model: nn.Module, group: Group) -> None:
    """Copy rank 0's buffers (BatchNorm statistics) to every process, so that all hold the same model."""
    if group.enabled:
        import torch.distributed as dist

        for b in model.buffers():
            dist.broadcast(b, 0)


# ----------------------------------------------------------------------------- hangs


class PeerTimeout(RuntimeError):
    """A collective did not complete within the group's timeout: another process stopped
    answering. The message names this rank, the ranks that did not answer and what this
    one waited in; ``silent`` holds those ranks (``None`` where they could not be found)."""

    def __init__(self, message: str, silent: list[int] | None):
        super().__init__(message)
        self.silent = silent


#: the functions a collective is called from (innermost first wins) -> what a rank waits in there
_WAITS = {
    "any_rank": "the all-reduce that checks every process for a non-finite loss (after each forward)",
    "mean_over_ranks": "the all-reduce of the epoch's mean training loss",
    "from_rank0": "the broadcast of rank 0's verdict on its validation predictions",
    "broadcast_buffers": "the broadcast of rank 0's BatchNorm statistics (end of training)",
    "backward": "the gradient all-reduce of DDP in loss.backward()",
    "_sync_buffers": "DDP's broadcast of rank 0's buffers (BatchNorm statistics) before a forward",
    "_pre_forward": "DDP's synchronisation before a forward",
    "wrap": "DDP's broadcast of rank 0's initial weights",
}
_TIMEOUT_WORDS = ("timed out", "timeout")


def _waited_in(err: BaseException) -> str:
    names, tb = [], err.__traceback__
    while tb is not None:
        names.append(tb.tb_frame.f_code.co_name)
        tb = tb.tb_next
    for name in reversed(names):
        if name in _WAITS:
            return _WAITS[name]
    return "a collective operation"


def _silent_ranks(group: Group, grace: float) -> list[int] | None:
    """The ranks that did not report a timeout of their own within ``grace`` seconds (through the
    rendezvous store); ``None`` when the store cannot be reached (its server may be the stopped one)."""
    import torch.distributed as dist

    try:
        store = dist.distributed_c10d._get_default_store()
        store.set(f"apr_small/timed_out/{group.rank}", "1")
        deadline = time.monotonic() + grace
        while True:
            silent = [r for r in range(group.world)
                      if r != group.rank and not store.check([f"apr_small/timed_out/{r}"])]
            if not silent or time.monotonic() >= deadline:
                return silent
            time.sleep(0.1)
    except Exception:  # noqa: BLE001 (a store that does not answer raises its own timeout)
        return None


def timed_out(err: BaseException, group: Group, where: str = "") -> PeerTimeout | None:
    """The :class:`PeerTimeout` that ``err`` is, or ``None`` when it is no collective's timeout.

    A process that times out posts that in the rendezvous store and waits a little for the
    others to do the same: every process that is still running times out too (each waits,
    directly or through a neighbour, on the one that stopped), so the ranks that post
    nothing are the ones that stopped answering. ``where`` (e.g. ``"epoch 3"``) is added to
    the message."""
    if not group.enabled or not isinstance(err, (RuntimeError, TimeoutError)) or isinstance(err, PeerTimeout):
        return None
    if not any(w in str(err).lower() for w in _TIMEOUT_WORDS):
        return None
    silent = _silent_ranks(group, grace=min(_timeout_s, 10.0))
    if silent is None:
        who = ("the rendezvous store does not answer either, so the process that serves it (rank 0, or the "
               "torchrun agent) is likely the one that stopped")
    elif silent:
        who = f"rank{'s' if len(silent) > 1 else ''} {', '.join(map(str, silent))} stopped answering"
    else:
        who = "every rank timed out (a process was slower than the timeout, or the network dropped)"
    return PeerTimeout(
        f"rank {group.rank}: {who}; rank {group.rank} waited {_timeout_s:g} s in {_waited_in(err)}"
        f"{' at ' + where if where else ''}. A process that is only slow needs a longer timeout "
        f"(--ddp-timeout, fit(ddp_timeout=...)); a stopped one must be continued or killed. ({err})", silent)


def exit_with_parent() -> None:
    """Make this process exit (``SIGKILL``) when its parent exits, e.g. a killed torchrun agent,
    so that its workers do not train on as orphans.

    On Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, and an exit at once if the parent is already
    gone. Elsewhere: a daemon thread that checks ``os.getppid()`` every second. Once per process."""
    global _exits_with_parent
    if _exits_with_parent == os.getpid():  # a forked child is not armed: PR_SET_PDEATHSIG is not inherited
        return
    _exits_with_parent = os.getpid()
    parent = os.getppid()

    def die() -> None:
        os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))

    armed = False
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            armed = False
    if armed:
        if os.getppid() != parent:  # the parent went before the signal was armed
            die()
        return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        die()

    threading.Thread(target=watch, name="apr_small-exit-with-parent", daemon=True).start()
