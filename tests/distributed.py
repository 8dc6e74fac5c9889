"""Run a test function as each rank of a gloo process group on the CPU, one spawned process per rank.

A test-only stand-in for nerfstudio's ``_distributed_worker``, which asserts CUDA and picks nccl: the same
process group (tcp init, one world), with gloo and a short timeout, so that a test of a hang fails instead of
hanging. ``function(rank, world_size, *args)`` must be importable (a module-level function of a test module);
it reports through files, and a rank that raises exits with status 1 after printing its traceback.
"""

from __future__ import annotations

import multiprocessing
import socket
import time
import traceback
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import torch.distributed as dist

GLOO_TIMEOUT = timedelta(seconds=120)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _rank_main(rank: int, world_size: int, port: int, function: Callable, args: tuple) -> None:
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size, timeout=GLOO_TIMEOUT
    )
    try:
        function(rank, world_size, *args)
    except BaseException as error:
        traceback.print_exc()
        raise SystemExit(1) from error
    dist.destroy_process_group()


def start_ranks(function: Callable, world_size: int, *args: Any) -> list[multiprocessing.process.BaseProcess]:
    """Start ``world_size`` spawned processes running ``function`` as ranks 0..world_size-1."""
    context = multiprocessing.get_context("spawn")
    port = free_port()
    processes = [
        context.Process(target=_rank_main, args=(rank, world_size, port, function, args), daemon=True)
        for rank in range(world_size)
    ]
    for process in processes:
        process.start()
    return processes


def join_ranks(processes: list[multiprocessing.process.BaseProcess], timeout_s: float) -> list[int]:
    """Every rank's exit code; kills them all and fails if any is still running after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    running = [rank for rank, process in enumerate(processes) if process.is_alive()]
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join()
    assert not running, f"ranks {running} still running after {timeout_s:.0f} s (a collective that never completed?)"
    return [int(process.exitcode) for process in processes]


def run_ranks(function: Callable, world_size: int, *args: Any, timeout_s: float = 300.0) -> None:
    """Run ``function`` on ``world_size`` ranks; fail unless every rank exits cleanly within ``timeout_s``."""
    codes = join_ranks(start_ranks(function, world_size, *args), timeout_s)
    assert codes == [0] * world_size, f"rank exit codes {codes} (tracebacks above)"
