"""The o3drf panel of nerfstudio's viewer, for both methods: type a query and see it.

The panel is a nerfstudio ``ViewerControl`` the model holds (``viewer_panel``): the viewer finds it among the
model's attributes and calls ``_setup`` with itself once its own panels exist. The panel then builds its
elements first in the Control tab (nerfstudio would put model elements in a folder below every render option),
moves each new browser to the first training camera, and attaches the panel extensions other packages register
under the ``o3drf.viewer_panels`` entry-point group (``o3drf_eval``'s 3D segment and export: see docs/DESIGN.md).

Rendering goes through ``QueryViewMixin.get_outputs_for_camera``, which lets the panel say that a slow frame is
being rendered, switch the view to a new query once a frame holds it, keep relevancy on a fixed 0-1 scale, and
write each query's largest relevancy in view into the legend.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from importlib.metadata import entry_points

import torch
from nerfstudio.viewer.viewer_elements import ViewerControl

from o3drf_nerfstudio import viewer_bridge as bridge
from o3drf_nerfstudio.queries import (
    COMPOSITED,
    QUERY_COLOURS,
    QueryTexts,
    is_relevancy_output,
    relevancy_output_name,
)

LOGGER = logging.getLogger(__name__)

PANEL_EXTENSIONS_GROUP = "o3drf.viewer_panels"
"""Entry points ``name = "module:function"``; each function is called with the set-up ``QueryPanel``."""
SLOW_FRAME_S = 1.0
"""A frame still rendering after this long gets a notification (a NeRF frame on a CPU takes far longer)."""
PANEL_ORDER = -1.0
"""viser orders siblings by this; nerfstudio's Control-tab elements take the positive orders of its counter."""
EXTENSION_ORDERS = (10.0, 20.0)
"""Extensions' elements sit between the threshold's legend and the canonical phrases."""
QUERY_PROMPT = "Type what to find, e.g. **mug; spoon** (`;` separates queries)."
"""Shown above the empty query box: viser 0.2.7's text input has no placeholder of its own."""


def view_for(queries: list[str]) -> str | None:
    """The output to show once ``queries`` are rendered: the query's relevancy, or ``composited`` for several."""
    if not queries:
        return None
    return relevancy_output_name(queries[0]) if len(queries) == 1 else COMPOSITED


def legend_markdown(queries: list[str], threshold: float, max_in_view: dict[str, float]) -> str:
    """One line per query: its colour in ``composited`` and, once a frame is rendered, its largest relevancy."""
    lines = [f"**composited** colours relevancy > {threshold:.2f}:"]
    for index, query in enumerate(queries):
        line = f"`{QUERY_COLOURS[index % len(QUERY_COLOURS)]}` **{query}**"
        peak = max_in_view.get(query)
        if peak is not None:
            line += f": max {peak:.2f} in view" + ("" if peak > threshold else ", nothing above the threshold")
        lines.append(line)
    return "  \n".join(lines)


class QueryPanel(ViewerControl):
    """Query box, threshold slider + legend, canonical phrases, render status; the hooks the renderer calls."""

    def __init__(self, texts: QueryTexts, method: str) -> None:
        self.texts = texts
        self.method = method
        """``o3drf-nerf`` or ``o3drf-splat`` (messages, and what extensions offer)."""
        self.viewer = None
        self.folder = None
        self._pending_view: str | None = None
        self._shown_output: str | None = None
        self._user_range: bridge.ColormapRange | None = None
        self._max_in_view: dict[str, float] = {}
        self._extension_order = EXTENSION_ORDERS[0]
        self._frame_lock = threading.Lock()
        self._frame_id = 0
        self._frame_notices: list = []
        self._hide_start_frustum = False
        """Set when a browser starts at the first training camera: nerfstudio may draw that camera's frustum only
        after the browser connected, so the first frames after that hide it."""
        self.extensions: list = []
        """What each registered extension returned (its controls)."""

    # ------------------------------------------------------------------------------------------------ setup
    def _setup(self, viewer) -> None:
        super()._setup(viewer)
        self.viewer = viewer
        gui = viewer.viser_server.gui
        with bridge.control_tab(viewer):
            self.folder = gui.add_folder(f"{self.method}: query", order=PANEL_ORDER)
        with self.folder:
            self._prompt = gui.add_markdown(QUERY_PROMPT, order=1.0)
            self.query_box = gui.add_text("Query", "", order=2.0, hint="What to find; several separated by ';'")
            self.threshold_slider = gui.add_slider(
                "Threshold",
                0.0,
                1.0,
                0.01,
                self.texts.threshold,
                order=3.0,
                hint="composited colours pixels whose relevancy exceeds this; the 3D segment keeps such points",
            )
            self.legend = gui.add_markdown("", order=4.0, visible=False)
            self.canonical_box = gui.add_text(
                "Canonical phrases",
                "; ".join(self.texts.canonical),
                order=EXTENSION_ORDERS[1] + 1,
                hint="The negatives of the relevancy score, ';'-separated (at least one)",
            )
            self.status = gui.add_markdown("", order=EXTENSION_ORDERS[1] + 2, visible=False)
        self.query_box.on_update(lambda _: self.on_query(self.query_box.value))
        self.threshold_slider.on_update(lambda _: self.on_threshold(self.threshold_slider.value))
        self.canonical_box.on_update(lambda _: self.on_canonical(self.canonical_box.value))
        viewer.viser_server.on_client_connect(self._start_at_first_training_camera)
        for extension in _registered_extensions():
            try:
                self.extensions.append(extension.load()(self))
            except Exception as error:  # an extension must not take the viewer down with it
                LOGGER.exception("viewer panel extension %s failed", extension.value)
                self.notify("Panel extension failed", f"{extension.value}: {error}", colour="red")

    def extension_order(self) -> float:
        """A viser ``order`` for an extension's next element: after the legend, before the canonical phrases."""
        self._extension_order += 0.01
        return self._extension_order

    @property
    def model(self):
        return self.viewer.pipeline.model

    @property
    def config_path(self):
        """The run's config.yml, where nerfstudio's own render and export tabs take it from."""
        return self.viewer.log_filename.parent / "config.yml"

    def notify(self, title: str, body: str, loading: bool = False, colour: str | None = None) -> list:
        return bridge.notify(self.viewer, title, body, loading=loading, colour=colour) if self.viewer else []

    @contextlib.contextmanager
    def exclusive_model(self) -> Iterator[None]:
        """Hold the model while no frame renders (the viewer's lock), after asking a long frame to stop."""
        bridge.rerender(self.viewer)
        with self.viewer.train_lock if self.viewer.train_lock is not None else contextlib.nullcontext():
            yield

    def _start_at_first_training_camera(self, client) -> None:
        cameras = self.viewer.pipeline.datamanager.train_dataset.cameras
        pose = bridge.viser_pose(
            cameras.camera_to_worlds[0].cpu().numpy(), float(cameras.fy[0]), float(cameras.height[0])
        )
        moved = threading.Event()

        # viser knows a browser's camera only after its first camera message: move it then, once.
        @client.camera.on_update
        def _(_) -> None:
            if not moved.is_set():
                moved.set()
                self._hide_start_frustum = True
                bridge.move_client_camera(client, pose)

    # --------------------------------------------------------------------------------------- GUI callbacks
    def on_query(self, text: str) -> None:
        self.texts.set_queries(text)
        queries = list(self.texts.queries)
        self._pending_view = view_for(queries)
        self._max_in_view = {}
        if self.viewer is not None:
            self._prompt.visible = not queries
            self._refresh_legend()
            bridge.rerender(self.viewer)

    def on_threshold(self, value: float) -> None:
        self.texts.set_threshold(value)
        if self.viewer is not None:
            self._refresh_legend()
            bridge.rerender(self.viewer)

    def on_canonical(self, text: str) -> None:
        if not self.texts.set_canonical(text):
            kept = "; ".join(self.texts.canonical)
            self.notify(
                "At least one canonical phrase is needed",
                f"Kept: {kept}. To change them, type the new phrases over the old ones.",
                colour="yellow",
            )
            if self.viewer is not None:
                self.canonical_box.value = kept
            return
        if self.viewer is not None:
            bridge.rerender(self.viewer)

    def _refresh_legend(self) -> None:
        queries = list(self.texts.queries)
        self.legend.content = legend_markdown(queries, self.texts.threshold, self._max_in_view)
        self.legend.visible = bool(queries)

    # -------------------------------------------------------------------------------------- render hooks
    @contextlib.contextmanager
    def rendering(self, width: int, height: int) -> Iterator[None]:
        """Around one viewer frame: a notification when it is slow, the frame's time in the status line."""
        if self.viewer is None:
            yield
            return
        with self._frame_lock:
            self._frame_id += 1
            frame = self._frame_id
        self._close_frame_notices()
        timer = threading.Timer(SLOW_FRAME_S, self._announce_slow_frame, args=(frame, width, height))
        timer.daemon = True
        start = time.perf_counter()
        timer.start()
        try:
            yield
            self.status.content = f"Last frame: {width}x{height} px in {time.perf_counter() - start:.1f} s"
            self.status.visible = True
        finally:
            timer.cancel()
            with self._frame_lock:
                self._frame_id += 1  # a timer that fires now finds a newer frame and stays quiet
            self._close_frame_notices()

    def _announce_slow_frame(self, frame: int, width: int, height: int) -> None:
        with self._frame_lock:
            if frame != self._frame_id:
                return
            self._frame_notices = self.notify(
                f"Rendering {width}x{height} px on {self.model.device}",
                "The view updates when the frame is done; moving the camera starts a smaller one.",
                loading=True,
            )
        self.status.content = f"Rendering {width}x{height} px ..."
        self.status.visible = True

    def _close_frame_notices(self) -> None:
        with self._frame_lock:
            notices, self._frame_notices = self._frame_notices, []
        for notice in notices:
            notice.remove()

    def after_render(self, outputs: dict[str, torch.Tensor]) -> None:
        """Before the viewer shows ``outputs``: the legend's maxima, the view switch, the colormap range."""
        if self.viewer is None:
            return
        if self._hide_start_frustum and bridge.hide_training_frustum(self.viewer, 0):
            self._hide_start_frustum = False
        queries = list(self.texts.queries)
        maxima = {
            q: float(outputs[relevancy_output_name(q)].max()) for q in queries if relevancy_output_name(q) in outputs
        }
        if maxima:
            self._max_in_view = maxima
            self._refresh_legend()
        if self._pending_view is not None and self._pending_view in outputs:
            bridge.select_output(self.viewer, self._pending_view)
            self._pending_view = None
        self._follow_shown_output()

    def _follow_shown_output(self) -> None:
        """Relevancy on the fixed 0-1 scale while a relevancy output is shown; the user's range otherwise."""
        shown = bridge.current_output(self.viewer)
        was_relevancy = self._shown_output is not None and is_relevancy_output(self._shown_output)
        if is_relevancy_output(shown) and not was_relevancy:
            self._user_range = bridge.colormap_range(self.viewer)
            bridge.set_colormap_range(self.viewer, bridge.FIXED_RELEVANCY_RANGE)
        elif was_relevancy and not is_relevancy_output(shown) and self._user_range is not None:
            bridge.set_colormap_range(self.viewer, self._user_range)
            self._user_range = None
        self._shown_output = shown


def _registered_extensions():
    return sorted(entry_points(group=PANEL_EXTENSIONS_GROUP), key=lambda e: e.name)


class QueryViewMixin:
    """Both models' ``get_outputs_for_camera`` (what the viewer renders with) through the panel's hooks."""

    viewer_panel: QueryPanel

    def get_outputs_for_camera(self, camera, obb_box=None):
        width, height = int(camera.width.reshape(-1)[0]), int(camera.height.reshape(-1)[0])
        with self.viewer_panel.rendering(width, height):
            outputs = super().get_outputs_for_camera(camera, obb_box=obb_box)  # type: ignore[misc]
        self.viewer_panel.after_render(outputs)
        return outputs
