"""Which volume a volume F1 counts: the winding-number inside, or that united with the surface shell.

The paper's protocol counts the grid points inside each mesh. The shell (``o3drf_eval.surface_shell``) exists for
ground truths that have no inside: open, single-sided scans (Replica's walls, floor, ceiling, many objects). Where
the ground truth is a closed surface it encloses a volume, and the paper's definition applies as it is: then
neither mesh gets the shell. Otherwise a predicted open surface (an open stray sheet Poisson meshed from points
in empty space) counts for nothing, as the paper counts it, instead of adding its area times 1.8 pitches to the
predicted volume (docs/DESIGN.md, "Volume F1"). So ``auto``, the default, decides per ground truth:
the shell for both meshes exactly when the ground truth encloses no volume.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import trimesh
from jaxtyping import Float, Int

ShellMode = Literal["auto", "always", "never"]
"""auto: the shell for both meshes only when the ground truth encloses no volume (``encloses_volume``); always:
winding number + shell for both; never: winding number only (the paper's protocol everywhere)."""
SHELL_MODES: tuple[ShellMode, ...] = ("auto", "always", "never")
VOLUME_NAMES: dict[ShellMode, str] = {
    "auto": "winding number, + shell where the ground truth encloses nothing",
    "always": "winding number + shell",
    "never": "winding number",
}
"""How reports name each mode."""


def encloses_volume(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> bool:
    """Whether the mesh is closed: every edge bounds exactly two faces, as given or once coincident vertices are
    merged (a mesh written with per-face vertices, or a PLY round trip, is closed all the same). A union of
    closed parts (two chairs) is closed; one open part makes the whole open."""
    if len(faces) == 0:
        return False
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    if mesh.is_watertight:
        return True
    mesh.merge_vertices()
    return bool(mesh.is_watertight)


def uses_shell(
    shell: bool | ShellMode, gt_vertices: Float[np.ndarray, "V 3"], gt_faces: Int[np.ndarray, "F 3"]
) -> bool:
    """Whether a volume F1 against this ground truth counts the shell (``True`` / ``False``: always / never)."""
    if shell is True or shell == "always":
        return True
    if shell is False or shell == "never":
        return False
    if shell == "auto":
        return not encloses_volume(gt_vertices, gt_faces)
    raise ValueError(f"shell must be one of {SHELL_MODES} (or True / False), got {shell!r}")
