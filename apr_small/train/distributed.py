"""Data-parallel training (DDP) for :func:`apr_small.train.fit`: the process group and its collectives.

Under ``torchrun --nproc_per_node W`` every process runs the same ``fit``; each takes
``batch_size // W`` samples of every batch from a seeded ``DistributedSampler``, and
``DistributedDataParallel`` averages the gradients, so all processes hold the same
weights after every step. Whether to run distributed is read from
:func:`apr_small.config.dist_env` (``WORLD_SIZE`` > 1), never from ``os.environ`` here;
once the process group exists its rank and size are the group's.

The helpers below do nothing (and cost nothing) in a single process: the engine calls them
unconditionally.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
from torch.utils.data import Dataset

from ..config import dist_env

__all__ = ["Group", "group_exists", "join_process_group", "start", "stop", "wrap", "sampler", "any_rank", "mean_over_ranks",
           "from_rank0", "broadcast_buffers"]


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


def join_process_group(device: torch.device) -> bool:
    """Create the default process group (NCCL for a CUDA ``device``, else gloo) unless it exists.

    Returns whether this call created it. The rank and world size come from torchrun's
    environment (``env://``). A caller that creates the group before :func:`start` keeps it:
    ``fit`` destroys only a group it created. The command line does so, because freeing a gloo
    group can deadlock (:func:`apr_small.course.cli.main` says how).
    """
    import torch.distributed as dist

    if dist.is_initialized():
        return False
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return True


def start(device: torch.device, distributed: bool | None) -> Group:
    """The :class:`Group` of a ``fit`` call: DDP when ``distributed`` is True, or when it is
    ``None`` and :func:`apr_small.config.dist_env` says ``WORLD_SIZE`` > 1; the process group is
    created here when it does not exist yet (:func:`join_process_group`)."""
    enabled = dist_env().distributed if distributed is None else distributed
    if not enabled:
        return Group()
    import torch.distributed as dist

    own = join_process_group(device)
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
