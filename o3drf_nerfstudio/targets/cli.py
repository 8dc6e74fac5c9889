"""``o3drf-targets``: build a dataset's language and DINO targets into its cache before training, on one or more GPUs.

It takes ``ns-train o3drf-nerf``'s dataset flags (``--data``, a dataparser subcommand) and its
``--pipeline.backends.*`` flags, so that the same flags find the same entries when training starts. Launched by
torchrun it joins the ranks torchrun describes (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT), each rank
builds its shard on GPU LOCAL_RANK, and each then verifies the others' entries; run plainly it is one process.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
import torch.distributed as dist
import tyro
from nerfstudio.configs.dataparser_configs import AnnotatedDataParserUnion
from nerfstudio.data.dataparsers.base_dataparser import DataParserConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.utils.rich_utils import CONSOLE

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.targets.dataset_targets import build_dataset_targets, training_image_paths
from o3drf_nerfstudio.targets.ranks import RankGroup, join_torchrun_group, ranks_of_process_group, torchrun_local_rank
from o3drf_nerfstudio.targets.sharded import RankFailedError, ShardReport, agreed_step, reports_table
from o3drf_nerfstudio.training_inputs import check_training_data


@dataclass
class TargetsCommand:
    """Build (or complete, and verify) the o3drf targets of a dataset's training images."""

    data: Path
    """The dataset, as for ns-train --data: a nerfstudio dataset folder (with transforms.json) or what the
    dataparser subcommand reads."""
    backends: Annotated[BackendsConfig, tyro.conf.arg(name="pipeline.backends")] = field(default_factory=BackendsConfig)
    """The target backends and cache, the same flags as ns-train o3drf-nerf's --pipeline.backends.*."""
    dataparser: AnnotatedDataParserUnion = field(default_factory=NerfstudioDataParserConfig)
    """The dataparser training will use (its train split's images are built), as for ns-train."""
    device_type: Literal["auto", "cuda", "cpu"] = "auto"
    """Where SAM, OpenCLIP and DINO run: ``auto`` is CUDA when a GPU is visible, else the CPU. Under torchrun
    each rank uses GPU LOCAL_RANK."""
    progress: bool = True
    """Show a progress bar per rank."""


def rank_device(device_type: str, local_rank: int) -> str:
    """``cuda:<local rank>`` (made the current device) or ``cpu``."""
    use_cuda = torch.cuda.is_available() if device_type == "auto" else device_type == "cuda"
    if not use_cuda:
        return "cpu"
    visible = torch.cuda.device_count()
    if visible == 0:
        raise ValueError("--device-type cuda, but no GPU is visible; pass --device-type cpu to build on the CPU")
    if local_rank >= visible:
        raise ValueError(
            f"local rank {local_rank} has no GPU: {visible} are visible on this machine; launch at most {visible} "
            "processes per machine (torchrun --nproc-per-node)"
        )
    torch.cuda.set_device(local_rank)
    return f"cuda:{local_rank}"


def build(command: TargetsCommand, ranks: RankGroup) -> list[ShardReport]:
    """Every rank's report of building ``command``'s dataset's targets over ``ranks``."""
    data = Path(command.data).expanduser()

    def images_and_device() -> tuple[list[Path], str]:
        check_training_data(command.dataparser, data)
        dataparser: DataParserConfig = command.dataparser
        dataparser.data = data
        return training_image_paths(dataparser), rank_device(command.device_type, torchrun_local_rank())

    # together: a rank without the dataset or a GPU stops every rank with its message
    (image_paths, device), _ = agreed_step(
        ranks, "reading the dataset and choosing its device", images_and_device, share=lambda result: None
    )
    if ranks.rank == 0:
        CONSOLE.print(
            f"[bold]o3drf-targets[/bold]: {len(image_paths)} training images of {data}, {ranks.world_size} "
            f"rank(s), cache: {command.backends.cache_root(data)}"
        )
    built = build_dataset_targets(
        image_paths, command.backends, data, device, ranks, progress=command.progress, keep_entries=False
    )
    return built.reports


def main(command: TargetsCommand) -> list[ShardReport]:
    """Run ``command`` as this process's rank (joining torchrun's group if launched by it); rank 0 prints the table."""
    joined = join_torchrun_group()
    try:
        with ranks_of_process_group() as ranks:
            reports = build(command, ranks)
        if ranks.rank == 0:
            if ranks.is_distributed:
                CONSOLE.print(reports_table(reports))
            for kind in sorted({report.kind for report in reports}):
                of_kind = [report for report in reports if report.kind == kind]
                built = sum(report.built + report.rebuilt for report in of_kind)
                cached = sum(report.cached for report in of_kind)
                CONSOLE.print(f"{kind} targets: {built} built, {cached} found cached")
        return reports
    finally:
        if joined:
            dist.destroy_process_group()


def entrypoint() -> None:
    command = tyro.cli(TargetsCommand)
    try:
        main(command)
    except (OSError, ValueError, RankFailedError) as error:  # bad input; a bug keeps its traceback
        print(f"o3drf-targets: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":  # torchrun -m o3drf_nerfstudio.targets.cli
    entrypoint()
