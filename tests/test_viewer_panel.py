"""The viewer's query outputs and the o3drf panel's behaviour, on nerfstudio's real ControlPanel (no browser)."""

from __future__ import annotations

import pytest
import torch

import o3drf_nerfstudio.viewer_panel as viewer_panel
from o3drf_nerfstudio import viewer_bridge as bridge
from o3drf_nerfstudio.model import O3DRFModelConfig
from o3drf_nerfstudio.paper_constants import paper_threshold
from o3drf_nerfstudio.queries import (
    COMPOSITED,
    QueryTexts,
    query_colour,
    relevancy_maps,
    relevancy_output_name,
    relevancy_outputs,
)
from o3drf_nerfstudio.viewer_panel import QueryPanel, legend_markdown, view_for
from o3drf_splat.model import O3DRFSplatModelConfig
from tests.browser import wait_for
from tests.viewer_stub import StubViewer


def test_composited_colours_each_pixel_by_its_best_query_above_the_threshold():
    scores = torch.tensor([[0.9, 0.2, 0.6], [0.1, 0.8, 0.5]])  # 2 queries x 3 pixels
    rgb = torch.tensor([[0.2, 0.4, 0.6], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    red, green = torch.tensor(query_colour(0)), torch.tensor(query_colour(1))
    outputs = relevancy_outputs(scores, rgb, threshold=0.55, queries=["mug", "spoon"])
    assert set(outputs) == {"relevancy: mug", "relevancy: spoon", COMPOSITED}
    assert torch.equal(outputs["relevancy: spoon"][:, 0], scores[1])
    expected = torch.stack([0.5 * rgb[0] + 0.5 * red, 0.5 * rgb[1] + 0.5 * green, 0.5 * rgb[2] + 0.5 * red])
    assert torch.allclose(outputs[COMPOSITED], expected)
    # at 0.65 the third pixel's best score (0.6) is below: dimmed to 30 %
    dimmed = relevancy_outputs(scores, rgb, threshold=0.65, queries=["mug", "spoon"])[COMPOSITED]
    assert torch.allclose(dimmed[2], 0.3 * rgb[2]) and torch.allclose(dimmed[0], expected[0])
    with pytest.raises(ValueError, match="2 relevancy maps for 1 queries"):
        relevancy_outputs(scores, rgb, 0.5, ["mug"])


def test_relevancy_maps_reads_back_what_relevancy_outputs_wrote():
    scores = torch.rand(2, 4, 5)
    outputs = relevancy_outputs(scores, torch.rand(4, 5, 3), 0.5, ["a b", "c"])
    assert torch.equal(relevancy_maps(outputs, ["c", "a b", "c"]), scores[[1, 0, 1]])
    with pytest.raises(KeyError, match="'d'"):
        relevancy_maps(outputs, ["d"])


def test_query_colours_are_the_legend_hex_codes():
    assert query_colour(0) == (230 / 255, 25 / 255, 75 / 255)  # #e6194b
    assert query_colour(10) == query_colour(0)


def test_the_view_follows_the_number_of_queries():
    assert view_for([]) is None
    assert view_for(["mug"]) == "relevancy: mug"
    assert view_for(["mug", "spoon"]) == COMPOSITED


def test_legend_names_colours_and_largest_relevancy():
    text = legend_markdown(["mug", "spoon"], 0.55, {"mug": 0.812, "spoon": 0.3})
    assert text == (
        "**composited** colours relevancy > 0.55:  \n"
        "`#e6194b` **mug**: max 0.81 in view  \n"
        "`#3cb44b` **spoon**: max 0.30 in view, nothing above the threshold"
    )


def test_query_texts_reject_empty_canonical_phrases_and_bad_thresholds():
    texts = QueryTexts(["object", "things"], threshold=0.55)
    assert not texts.set_canonical(" ; ")
    assert texts.canonical == ["object", "things"]
    texts.set_queries("mug; mug ; spoon")
    assert texts.queries == ["mug", "spoon"]  # one output per name
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        texts.set_threshold(1.5)
    with pytest.raises(RuntimeError):
        with texts.without_queries():
            assert not texts.has_queries
            raise RuntimeError
    assert texts.queries == ["mug", "spoon"]


def test_the_sliders_default_is_the_papers_3d_threshold_of_each_method():
    assert O3DRFModelConfig().composite_threshold == paper_threshold("nerf", "replica") == 0.55
    assert O3DRFSplatModelConfig().composite_threshold == paper_threshold("splat", "replica") == 0.6


@pytest.fixture()
def panel():
    viewer = StubViewer()
    texts = QueryTexts(["object", "things"], threshold=0.55)
    panel = QueryPanel(texts, method="o3drf-nerf")
    panel._setup(viewer)
    yield panel
    viewer.stop()


def test_panel_sits_first_in_the_control_tab(panel):
    tab = bridge.control_tab(panel.viewer)
    first_nerfstudio_element = panel.viewer.control_panel._train_speed.gui_handle.order
    assert panel.folder.order < first_nerfstudio_element
    assert panel.folder._parent_container_id == tab._id
    assert panel.query_box.value == "" and panel._prompt.visible


def test_a_query_switches_the_view_once_a_frame_holds_it_on_the_fixed_scale(panel):
    viewer = panel.viewer
    panel.on_query("red box")
    assert not panel._prompt.visible and viewer.rerenders == 1
    frame = {"rgb": torch.zeros(2, 2, 3), relevancy_output_name("red box"): torch.full((2, 2, 1), 0.3)}

    def show(outputs):  # the model's hook, then what nerfstudio's render thread does with the outputs
        panel.after_render(outputs)
        viewer.control_panel.update_output_options(list(outputs))

    show({"rgb": frame["rgb"]})  # a frame rendered before the query took effect
    assert bridge.current_output(viewer) == "rgb"
    show(frame)
    assert bridge.current_output(viewer) == "relevancy: red box" and viewer.output_type_changed
    assert bridge.colormap_range(viewer) == bridge.FIXED_RELEVANCY_RANGE
    assert "max 0.30 in view, nothing above the threshold" in panel.legend.content
    viewer.control_panel._output_render.value = "rgb"  # the user picks another output
    show(frame)
    assert bridge.colormap_range(viewer) == bridge.ColormapRange(normalize=True, minimum=0.0, maximum=1.0)


def test_emptied_canonical_box_is_restored(panel):
    panel.canonical_box.value = ""
    panel.on_canonical("")
    assert panel.canonical_box.value == "object; things"
    assert panel.texts.canonical == ["object", "things"]
    panel.on_canonical("thing")
    assert panel.texts.canonical == ["thing"]


def test_threshold_slider_drives_the_texts(panel):
    panel.on_threshold(0.7)
    assert panel.texts.threshold == 0.7
    assert "relevancy > 0.70" in panel.legend.content


def test_a_slow_frame_says_it_is_rendering(panel, monkeypatch):
    monkeypatch.setattr(viewer_panel, "SLOW_FRAME_S", 0.0)
    with panel.rendering(64, 48):
        wait_for(lambda: panel.status.content.startswith("Rendering 64x48 px"), 10, "the rendering status")
    assert panel.status.content.startswith("Last frame: 64x48 px in")


def test_the_start_pose_sees_what_the_camera_sees():
    # camera at (0, 0, 2) looking along -z (OpenGL), y up, 90 degree vertical fov (fy = height / 2)
    pose = bridge.viser_pose(torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2]]).numpy(), fy=24.0, height=48)
    assert pose.position.tolist() == [0.0, 0.0, 20.0]  # viser's scene is 10x the model frame
    assert pose.look_at.tolist() == [0.0, 0.0, 0.0]  # orbit about the origin, on the optical axis
    assert pose.up.tolist() == [0.0, 1.0, 0.0]
    assert pose.fov == pytest.approx(torch.pi / 2)


def test_nerfstudio_names_the_bridge_uses_exist():
    import inspect

    import nerfstudio.viewer.viewer as nerfstudio_viewer

    assert bridge.VISER_SCALE == nerfstudio_viewer.VISER_NERFSTUDIO_SCALE_RATIO
    assert callable(nerfstudio_viewer.Viewer._trigger_rerender)
    source = inspect.getsource(nerfstudio_viewer)
    assert "self.camera_handles[idx] = camera_handle" in source and "self.output_type_changed" in source
