"""The 3D segment in nerfstudio's viewer: the current queries' segmented points (then their Poisson mesh) drawn in
the viser scene, and an Export button that writes the files ``o3drf-export`` writes.

A panel extension of ``o3drf_nerfstudio.viewer_panel`` (entry point ``o3drf.viewer_panels``: the core package
never imports this one). Both buttons run ``LoadedScene.segment_many``, the export command's own code, on the
viewer's pipeline, with the panel's threshold; one ``LoadedScene`` per viewer caches the query pool, so a NeRF
casts its rays over the training cameras once per ray count, on first use.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from o3drf_eval.export import (
    DEFAULT_NUM_RAYS,
    MIN_MESH_POINTS,
    LoadedScene,
    Segmented,
    write_segmented,
)
from o3drf_eval.export_files import export_stem
from o3drf_nerfstudio.paper_constants import PAPER_NUM_POINTS
from o3drf_nerfstudio.queries import query_colour
from o3drf_nerfstudio.viewer_bridge import VISER_SCALE

LOGGER = logging.getLogger(__name__)

SCENE_ROOT = "/o3drf_segment"
"""Where the segments sit in viser's scene tree: ``/o3drf_segment/<query>/points`` and ``.../mesh``."""
POINT_SIZE = 0.03
"""viser units (the model frame times 10): 3 mm in a model frame scaled to the unit cube."""
MESH_OPACITY = 0.6


def add_segment_controls(panel) -> "SegmentControls":
    """Entry point: the 3D-segment controls in ``panel`` (an ``o3drf_nerfstudio.viewer_panel.QueryPanel``)."""
    return SegmentControls(panel)


SegmentKey = tuple[tuple[str, ...], float, int]
"""What a segmentation depends on in the viewer: the queries, the threshold, the NeRF's pool rays."""


class SegmentControls:
    def __init__(self, panel) -> None:
        self.panel = panel
        self._scene: LoadedScene | None = None
        self._last: tuple[SegmentKey, dict[str, Segmented]] | None = None
        self._nodes: list = []
        self._busy = threading.Lock()
        gui = panel.viewer.viser_server.gui
        with panel.folder:
            self.show_button = gui.add_button(
                "Show 3D segment",
                order=panel.extension_order(),
                hint="Segment the queries in 3D with the threshold above and draw the points, then the mesh",
            )
            self.export_button = gui.add_button(
                "Export .ply",
                order=panel.extension_order(),
                hint="Write <query>_points.ply and <query>_mesh.ply, as o3drf-export does, into the run's exports/",
            )
            self.clear_button = gui.add_button("Clear 3D segment", order=panel.extension_order())
            self.rays = gui.add_number(
                "Rays (NeRF)",
                DEFAULT_NUM_RAYS,
                min=1024,
                step=1024,
                order=panel.extension_order(),
                visible=panel.method == "o3drf-nerf",
                hint="Rays cast over the training cameras for the surface points (o3drf-export --num-rays)",
            )
        self.show_button.on_click(lambda _: self._in_background(self.show))
        self.export_button.on_click(lambda _: self._in_background(self.export))
        self.clear_button.on_click(lambda _: self.clear())

    @property
    def export_dir(self) -> Path:
        return self.panel.config_path.parent / "exports"

    # ------------------------------------------------------------------------------------------- actions
    def show(self) -> dict[str, Segmented]:
        """Draw the current queries' points at once, then their meshes (Poisson takes seconds per query)."""
        segments = self.segment(mesh=False)
        self._draw(segments)
        try:
            segments = self.segment(mesh=True)
        except ImportError as error:  # open3d is an eval-side dependency, absent on lean GPU installs
            self.panel.notify("Points only", f"No mesh: {error}. Install open3d to mesh.", colour="yellow")
            return segments
        self._draw(segments)
        return segments

    def export(self) -> list[dict]:
        """Write the current queries' points and meshes with ``write_segmented`` (what o3drf-export writes)."""
        try:
            segments = self.segment(mesh=True)
        except ImportError as error:
            self.panel.notify("Exporting points only", f"No mesh: {error}. Install open3d to mesh.", colour="yellow")
            segments = self.segment(mesh=False)
        written = [write_segmented(part, self.export_dir) for part in segments.values()]
        files = [Path(path).name for result in written for path in (result["points"], result.get("mesh")) if path]
        self.panel.notify("Exported", f"{self.export_dir}: " + ", ".join(files), colour="green")
        return written

    def clear(self) -> None:
        for node in self._nodes:
            node.remove()
        self._nodes = []

    # ---------------------------------------------------------------------------------------------- work
    def segment(self, mesh: bool) -> dict[str, Segmented]:
        """``segment_many`` of the panel's queries at its threshold; reused while those (and the rays) are the
        same and the meshes asked for are there."""
        queries = list(self.panel.texts.queries)
        if not queries:
            raise ValueError("Type a query first: the 3D segment is that of the queries in the query box")
        key: SegmentKey = (tuple(queries), float(self.panel.texts.threshold), int(self.rays.value))
        if self._last is not None and self._last[0] == key and (not mesh or self._has_meshes(self._last[1])):
            return self._last[1]
        scene = self._loaded_scene()
        notices = self.panel.notify(
            "3D query", f"'{'; '.join(queries)}' above {key[1]:.2f}" + self._pool_note(key[2]), loading=True
        )
        try:
            with self.panel.exclusive_model(), self.panel.texts.without_queries():
                segments = scene.segment_many(
                    queries, threshold=key[1], num_points=PAPER_NUM_POINTS, num_rays=key[2], mesh=mesh
                )
        finally:
            for notice in notices:
                notice.remove()
        self._last = (key, segments)
        return segments

    def _pool_note(self, num_rays: int) -> str:
        if self.panel.method != "o3drf-nerf":
            return ""
        return (
            f"; the surface points are cast once per ray count ({num_rays} rays over the training cameras, "
            "progress in the terminal)"
        )

    @staticmethod
    def _has_meshes(segments: dict[str, Segmented]) -> bool:
        return all(part.mesh is not None or len(part.points) < MIN_MESH_POINTS for part in segments.values())

    def _loaded_scene(self) -> LoadedScene:
        if self._scene is None:
            self._scene = LoadedScene(self.panel.config_path, self.panel.viewer.pipeline)
        return self._scene

    def _draw(self, segments: dict[str, Segmented]) -> None:
        """Points (and meshes) in viser's scene, in the model's frame as the viewer shows it, one colour per query."""
        self.clear()
        frame = self._loaded_scene().frame
        scene_api = self.panel.viewer.viser_server.scene
        empty = []
        for index, (query, part) in enumerate(segments.items()):
            if len(part.points) == 0:
                empty.append(query)
                continue
            colour = tuple(int(round(255 * c)) for c in query_colour(index))
            node = f"{SCENE_ROOT}/{export_stem(query)}"  # one node per exact query text, as its files
            points = (frame.to_dataparser(part.points) * VISER_SCALE).astype(np.float32)
            self._nodes.append(
                scene_api.add_point_cloud(
                    f"{node}/points", points=points, colors=colour, point_size=POINT_SIZE, point_shape="circle"
                )
            )
            if part.mesh is not None:
                vertices = (frame.to_dataparser(np.asarray(part.mesh.vertices)) * VISER_SCALE).astype(np.float32)
                self._nodes.append(
                    scene_api.add_mesh_simple(
                        f"{node}/mesh",
                        vertices=vertices,
                        faces=np.asarray(part.mesh.faces, dtype=np.int32),
                        color=colour,
                        opacity=MESH_OPACITY,
                        side="double",
                    )
                )
        if empty:
            self.panel.notify(
                "Nothing segmented",
                f"No point of {', '.join(map(repr, empty))} has relevancy above "
                f"{self.panel.texts.threshold:.2f}: lower the threshold",
                colour="yellow",
            )

    def _in_background(self, action: Callable[[], object]) -> None:
        """Run a button's work off viser's message thread, one at a time (both buttons disabled meanwhile), errors
        shown in the browser."""
        if not self._busy.acquire(blocking=False):
            self.panel.notify("Busy", "A 3D query is running; its result comes first.", colour="yellow")
            return
        buttons = (self.show_button, self.export_button)
        for button in buttons:
            button.disabled = True

        def run() -> None:
            try:
                action()
            except (ValueError, FileNotFoundError, KeyError) as error:
                self.panel.notify("3D segment", str(error), colour="red")
            except Exception as error:
                LOGGER.exception("the viewer's 3D segment failed")
                self.panel.notify("3D segment failed", f"{type(error).__name__}: {error}", colour="red")
            finally:
                for button in buttons:
                    button.disabled = False
                self._busy.release()

        threading.Thread(target=run, name="o3drf-segment", daemon=True).start()
