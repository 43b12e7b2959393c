"""Data-parallel helpers: process-group set-up under `torchrun`, DDP wrapping, collectives.

`torchrun --nproc_per_node N pointuv train ...` sets RANK / WORLD_SIZE / LOCAL_RANK / MASTER_*;
`init_distributed()` reads them and joins the group (nccl on CUDA, gloo on CPU). Without those
variables everything runs in one process and the helpers here are no-ops. The training loop
only asks `current()` where it stands, so it runs the same inside and outside torchrun.

The evaluation side (`harness.shards`) also runs whole jobs on one rank of a group (a training
stage, one shard of a sample set): inside `local_process()` `current()` answers "one process",
so such a job does no collectives and writes its files as rank 0 would. `gather_to_main` and
`broadcast_from_main` move picklable results between ranks; `shard_of` is which shape ids a
rank works on.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from pointuv.errors import SettingError


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands.

    Attributes:
        rank: global rank in [0, world_size).
        world_size: number of processes (1 outside torchrun).
        local_rank: rank on this machine (picks the CUDA device).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise SettingError(f"environment variable {name}={raw!r} is not an integer") from None


def init_distributed(backend: str | None = None) -> DistInfo:
    """Join the process group described by torchrun's environment (idempotent).

    Args:
        backend: "nccl" | "gloo"; default nccl when CUDA is available, else gloo.
    """
    world = _env_int("WORLD_SIZE", 1)
    if world > 1 and not dist.is_initialized():
        backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
        local_rank = _env_int("LOCAL_RANK", 0)
        if backend == "nccl":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend, init_method="env://")
    return current()


_LOCAL_DEPTH = 0  # > 0 inside `local_process()`


def current() -> DistInfo:
    """This process's rank and world size (1 process when no group is initialised, or inside
    `local_process()`)."""
    if _LOCAL_DEPTH:
        return DistInfo(0, 1, _env_int("LOCAL_RANK", 0))
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), _env_int("LOCAL_RANK", dist.get_rank()))
    return DistInfo()


def group_info() -> DistInfo:
    """The process group's rank and size, even inside `local_process()`."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), _env_int("LOCAL_RANK", dist.get_rank()))
    return DistInfo()


@contextlib.contextmanager
def local_process() -> Iterator[None]:
    """Run a block as if this were the only process (rank 0 of 1), keeping LOCAL_RANK's device.

    For work one rank does alone while the others do other work: a training stage trained
    here takes the one-process code path (no DDP, no barriers), so its checkpoint is the one a
    single process writes.
    """
    global _LOCAL_DEPTH
    _LOCAL_DEPTH += 1
    try:
        yield
    finally:
        _LOCAL_DEPTH -= 1


def shard_of(ids: Sequence[str], rank: int, world_size: int) -> list[str]:
    """The ids rank `rank` of `world_size` works on: every world_size-th of the sorted ids,
    starting at `rank` (returned sorted). The shards partition `ids` whatever its order."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside a group of {world_size} processes")
    return sorted(set(ids))[rank::world_size]


def gather_to_main(obj: Any) -> list[Any] | None:
    """Every rank's picklable `obj`, in rank order, on rank 0 (None on the others); [obj]
    outside a group."""
    info = group_info()
    if not info.distributed:
        return [obj]
    out = [None] * info.world_size if info.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out


def broadcast_from_main(obj: Any) -> Any:
    """Rank 0's picklable `obj` on every rank (`obj` itself outside a group)."""
    if not group_info().distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def resolve_device(spec: str, info: DistInfo | None = None) -> torch.device:
    """The device a rank trains on: "auto" = cuda:LOCAL_RANK when CUDA is available, else cpu."""
    info = info or current()
    if spec == "auto":
        return torch.device(f"cuda:{info.local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    device = torch.device(spec)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SettingError(f"train.device={spec!r} but CUDA is not available on this machine")
        if device.index is None:
            device = torch.device(f"cuda:{info.local_rank}")
    return device


def wrap_ddp(model: nn.Module, device: torch.device, find_unused_parameters: bool = False) -> nn.Module:
    """DistributedDataParallel around `model` when running distributed; `model` itself otherwise.

    DDP averages gradients over ranks, so with every rank's loss a mean over an equal share of
    the global batch the update equals that of one process on the whole batch.
    """
    if not current().distributed:
        return model

    device_ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids, find_unused_parameters=find_unused_parameters)


def unwrap(model: nn.Module) -> nn.Module:
    """The network inside a DDP wrapper (or `model` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of `values` over ranks (a copy; `values` itself when not distributed)."""
    if not current().distributed:
        return values
    out = values.clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / dist.get_world_size()


def barrier() -> None:
    if current().distributed:
        dist.barrier()


def group_barrier() -> None:
    """A barrier over the whole group, also inside `local_process()`."""
    if group_info().distributed:
        dist.barrier()
