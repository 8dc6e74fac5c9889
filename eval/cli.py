"""``o3drf-eval``: evaluation subcommands.

Each subcommand is a dataclass (its fields are the flags, parsed by tyro) with a ``main() -> int`` method
that returns the exit status. To add one (e.g. ``replica``), define its dataclass and add one entry to
:data:`COMMANDS`.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Dict, Optional, Protocol

import tyro
from rich.console import Console
from rich.table import Table

from o3drf_eval import eval2d, replica_eval
from o3drf_eval.atomic import write_text_atomic
from o3drf_eval.volume import DEFAULT_PITCH, DEFAULT_RADIUS, MeshInputError, volume_f1

EXIT_BAD_INPUT = 2


class EvalCommand(Protocol):
    def main(self) -> int: ...


@dataclass
class VolumeF1Command:
    """Volume precision / recall / F1 of a predicted mesh against a ground-truth mesh (the paper's 3D
    protocol: grid points inside each mesh by winding number, matched within a radius)."""

    pred: Path
    """Predicted mesh (.ply or any mesh format trimesh reads)."""
    gt: Path
    """Ground-truth mesh."""
    pitch: float = DEFAULT_PITCH
    """Grid spacing in scene units (1 cm for metric scenes)."""
    radius: float = DEFAULT_RADIUS
    """Match radius in scene units (2 cm for metric scenes)."""
    json_path: Annotated[Optional[Path], tyro.conf.arg(name="json")] = None
    """Also write the result as JSON to this file."""

    def main(self) -> int:
        for role, path in (("predicted mesh", self.pred), ("ground-truth mesh", self.gt)):
            if not path.is_file():
                return _bad_input(f"{role} file not found: {path}")
        if not (math.isfinite(self.pitch) and self.pitch > 0):
            return _bad_input(f"--pitch must be a positive finite number, got {self.pitch}")
        if not (math.isfinite(self.radius) and self.radius >= 0):
            return _bad_input(f"--radius must be a finite number >= 0, got {self.radius}")
        try:
            result = volume_f1(self.pred, self.gt, pitch=self.pitch, radius=self.radius)
        except MeshInputError as error:
            return _bad_input(str(error))

        table = Table(title=f"volume F1  (pitch {self.pitch:g}, radius {self.radius:g})")
        for column in ("precision", "recall", "F1", "pred points", "gt points"):
            table.add_column(column, justify="right")
        table.add_row(
            f"{result.precision:.4f}",
            f"{result.recall:.4f}",
            f"{result.f1:.4f}",
            str(result.num_pred),
            str(result.num_gt),
        )
        Console().print(table)
        if self.json_path is not None:
            record = {"pred": str(self.pred), "gt": str(self.gt), "pitch": self.pitch, "radius": self.radius}
            record.update(result._asdict())
            write_text_atomic(self.json_path, json.dumps(record, indent=2) + "\n")
        return 0


COMMANDS: Dict[str, type] = {
    "f1": VolumeF1Command,
    "replica": replica_eval.ReplicaCommand,
    "replica-all": replica_eval.ReplicaAllCommand,
    "replica-gt": replica_eval.ReplicaGroundTruthCommand,
    "lerf": eval2d.LerfCommand,
    "3dovs": eval2d.OVS3DCommand,
}
"""Subcommand name -> command dataclass (fields = flags, ``main() -> int`` = what it does)."""


def _bad_input(message: str) -> int:
    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return EXIT_BAD_INPUT


def entrypoint() -> None:
    """Console entry point of ``o3drf-eval``."""
    command: EvalCommand = tyro.extras.subcommand_cli_from_dict(
        COMMANDS, prog="o3drf-eval", description="Score o3drf results: 3D volume F1 and 2D metrics."
    )
    sys.exit(command.main())


if __name__ == "__main__":
    entrypoint()
