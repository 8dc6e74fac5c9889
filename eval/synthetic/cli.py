"""``o3drf-synth``: write the synthetic scene of a seed as a nerfstudio dataset with ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from o3drf_eval.synthetic.dataset import SceneFolderError, generate_scene


@dataclass
class SynthArgs:
    """Render the procedural tabletop scene (images, depth, instance masks, GT meshes, labels.json)."""

    out: Path
    """Output folder (a nerfstudio dataset: train with --data OUT)."""
    seed: int = 0
    """Scene seed: object sizes, colours, rotations and positions."""
    num_views: int = 64
    """Number of cameras on the hemisphere around the scene."""
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    """Image height in pixels."""
    overwrite: bool = False
    """Replace a different or incomplete scene in OUT (only the generator's own files are removed)."""


def main(args: SynthArgs) -> Path:
    out = generate_scene(
        args.out, seed=args.seed, num_views=args.num_views, width=args.width, height=args.height,
        overwrite=args.overwrite,
    )
    print(f"Synthetic scene (seed {args.seed}) in {out}")
    return out


def entrypoint() -> None:
    try:
        main(tyro.cli(SynthArgs))
    except SceneFolderError as error:
        raise SystemExit(f"o3drf-synth: {error}") from None


if __name__ == "__main__":
    entrypoint()
