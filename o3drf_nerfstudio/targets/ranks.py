"""The ranks that build targets together: who this process is, which images are its own, how ranks agree.

Target building talks through a gloo group of its own (CPU tensors, pickled records) whatever the training's
backend is: nerfstudio's CUDA workers use nccl and never pick a current device, which object collectives on an
nccl group would need, and the group's timeout can be longer than the default group's 30 minutes, since a rank
waits at the barrier for the slowest shard. A rank that dies does not leave the others waiting out the timeout:
gloo reports the closed connection at once.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch.distributed as dist

SHARD_WAIT_TIMEOUT = timedelta(hours=6)
"""How long a rank waits for the others at a barrier: a shard of SAM ViT-H images takes long (its time per image:
BENCHMARKS.md, "Preprocessing throughput")."""
TORCHRUN_VARIABLES = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


def shard_indices(num_images: int, rank: int, world_size: int) -> list[int]:
    """The images rank ``rank`` builds: ``i % world_size == rank``.

    Interleaved rather than contiguous, so a cache half-filled by an interrupted run (its first images) leaves
    every rank about the same work.
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is outside a world of {world_size} ranks")
    return list(range(rank, num_images, world_size))


@dataclass
class RankGroup:
    """This process's rank among ``world_size`` target builders and the gloo group they agree through."""

    rank: int = 0
    world_size: int = 1
    group: Any | None = None
    """A ``torch.distributed`` gloo group of all ranks; None for a single process."""

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def label(self) -> str:
        """What this rank's progress bars and log lines start with ("" for a single process)."""
        return f"rank {self.rank}/{self.world_size}: " if self.is_distributed else ""

    def exchange(self, record: Any) -> list[Any]:
        """Every rank's ``record``, in rank order; a barrier too (no rank returns before all have called it)."""
        if not self.is_distributed:
            return [record]
        records: list[Any] = [None] * self.world_size
        dist.all_gather_object(records, record, group=self.group)
        return records


@contextlib.contextmanager
def ranks_of_process_group(timeout: timedelta = SHARD_WAIT_TIMEOUT) -> Iterator[RankGroup]:
    """The initialised default process group's ranks (one process when there is none), with a gloo group.

    Every rank of the default group must enter this at the same point: creating a group is collective.
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        yield RankGroup()
        return
    group = dist.new_group(backend="gloo", timeout=timeout)
    try:
        yield RankGroup(rank=dist.get_rank(), world_size=dist.get_world_size(), group=group)
    finally:
        dist.destroy_process_group(group)


def torchrun_world_size() -> int:
    """WORLD_SIZE as torchrun sets it (1 when launched as a plain process); a clear error for a broken launch."""
    raw = os.environ.get("WORLD_SIZE", "1")
    try:
        world_size = int(raw)
    except ValueError as error:
        raise ValueError(f"WORLD_SIZE is '{raw}', not a number of processes; launch with torchrun") from error
    if world_size < 1:
        raise ValueError(f"WORLD_SIZE is {world_size}; it must be at least 1")
    if world_size > 1:
        missing = [name for name in TORCHRUN_VARIABLES if name not in os.environ]
        if missing:
            raise ValueError(
                f"WORLD_SIZE is {world_size} but {', '.join(missing)} are not set: launch the ranks with torchrun "
                "(torchrun --nproc-per-node N ...), or unset WORLD_SIZE to run one process"
            )
    return world_size


def torchrun_local_rank() -> int:
    """This process's rank on its machine (LOCAL_RANK, which torchrun sets; 0 for a plain process)."""
    raw = os.environ.get("LOCAL_RANK", "0")
    try:
        return int(raw)
    except ValueError as error:
        raise ValueError(f"LOCAL_RANK is '{raw}', not a rank; launch with torchrun") from error


def join_torchrun_group(timeout: timedelta = SHARD_WAIT_TIMEOUT) -> bool:
    """Join the process group torchrun describes in the environment; False when launched as one process.

    gloo, because target building only exchanges small CPU records (each rank still computes on its own GPU).
    """
    if dist.is_initialized() or torchrun_world_size() == 1:
        return False
    dist.init_process_group(backend="gloo", init_method="env://", timeout=timeout)
    return True
