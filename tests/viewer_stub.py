"""A stand-in for nerfstudio's ``Viewer`` around its REAL ``ControlPanel`` on a real viser server (no browser, no
render thread): what the o3drf panel reaches into is nerfstudio's own code, so a renamed attribute fails here."""

from __future__ import annotations

import contextlib
from pathlib import Path
from types import SimpleNamespace

import viser
from nerfstudio.viewer.control_panel import ControlPanel

from tests.browser import free_port


class StubViewer:
    def __init__(self, pipeline=None, log_filename: Path = Path("run/viewer_log_filename.txt")) -> None:
        self.viser_server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
        self.rerenders = 0
        self.output_type_changed = False
        self.train_lock = None
        self.pipeline = pipeline if pipeline is not None else SimpleNamespace(model=SimpleNamespace(device="cpu"))
        self.log_filename = Path(log_filename)
        self.camera_handles: dict = {}
        tabs = self.viser_server.gui.add_tab_group()
        with tabs.add_tab("Control"):
            self.control_panel = ControlPanel(
                self.viser_server, False, 10.0, self._trigger_rerender, lambda _: None, lambda _: None
            )

    def _trigger_rerender(self) -> None:
        self.rerenders += 1

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.viser_server.stop()
