"""The viewer's 3D segment on a tiny trained o3drf-nerf: drawn where the model's points are, and exported to the
very files ``o3drf-export`` writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from o3drf_eval.export import ExportArgs, LoadedScene, main
from o3drf_eval.export_files import export_stem
from o3drf_eval.viewer_segment import SCENE_ROOT, SegmentControls
from o3drf_nerfstudio.viewer_bridge import VISER_SCALE
from tests.splat_helpers import tiny_splat_config, train_tiny_nerf
from tests.viewer_stub import StubViewer

QUERIES = "floor; red box"
RAYS = 4096


def _attached_controls(scene: LoadedScene, config):
    viewer = StubViewer(scene.pipeline, log_filename=config.parent / "viewer_log_filename.txt")
    panel = scene.model.viewer_panel
    panel._setup(viewer)
    segment = next((e for e in panel.extensions if isinstance(e, SegmentControls)), None)
    assert segment is not None, "the o3drf.viewer_panels entry point did not attach the 3D segment (reinstall)"
    panel.on_query(QUERIES)
    panel.on_threshold(0.0)  # a few-step field: keep every candidate so there is something to compare
    return viewer, segment


@pytest.fixture(scope="module")
def nerf_config(tmp_path_factory):
    return train_tiny_nerf(tmp_path_factory.mktemp("viewer_segment"))


@pytest.fixture(scope="module")
def controls(nerf_config):
    config = nerf_config
    scene = LoadedScene.load(config)
    viewer, segment = _attached_controls(scene, config)
    segment.rays.value = RAYS
    yield config, scene, segment
    viewer.stop()


def test_viewer_export_writes_the_files_of_o3drf_export(controls, tmp_path):
    config, _, segment = controls
    written = segment.export()
    assert [w["query"] for w in written] == ["floor", "red box"]
    # o3drf-export refuses a threshold of 0 (the viewer's slider may go there): 1e-9 keeps the same points, since
    # relevancy is a sigmoid of 10 x a cosine margin in [-2, 2], hence at least sigmoid(-20) = 2e-9.
    reference = main(ExportArgs(load_config=config, query=QUERIES, output_dir=tmp_path, threshold=1e-9, num_rays=RAYS))
    for ours, theirs in zip(written, reference, strict=True):
        assert Path(ours["points"]).parent == segment.export_dir
        assert Path(ours["points"]).name == Path(theirs["points"]).name
        assert Path(ours["points"]).read_bytes() == Path(theirs["points"]).read_bytes(), ours["query"]
        # open3d's Poisson is not bit-reproducible from run to run: the same points give the same surface, not
        # the same bytes. Its bounds agree to a small fraction of the object's size.
        ours_mesh, their_mesh = trimesh.load(ours["mesh"]), trimesh.load(theirs["mesh"])
        extent = float(np.ptp(their_mesh.vertices, axis=0).max())
        assert np.abs(ours_mesh.bounds - their_mesh.bounds).max() < 0.05 * extent, ours["query"]


def test_shown_points_sit_on_the_models_surface_points(controls, monkeypatch):
    config, scene, segment = controls
    drawn = {}
    original = segment.panel.viewer.viser_server.scene.add_point_cloud

    def recording(name, points, **kwargs):
        drawn[name] = points
        return original(name, points=points, **kwargs)

    monkeypatch.setattr(segment.panel.viewer.viser_server.scene, "add_point_cloud", recording)
    segment.show()
    assert set(drawn) == {
        f"{SCENE_ROOT}/{export_stem('floor')}/points",
        f"{SCENE_ROOT}/{export_stem('red box')}/points",
    }
    # The model's own pool is in the frame the viewer shows (dataparser frame); viser's scene is 10x it.
    pool = scene.model.query_pool(scene.pipeline.datamanager.train_dataset.cameras, num_rays=RAYS).points.numpy()
    shown = drawn[f"{SCENE_ROOT}/{export_stem('floor')}/points"] / VISER_SCALE
    distance, _ = cKDTree(pool).query(shown)
    assert len(shown) > 0 and distance.max() < 1e-4
    assert segment.panel.texts.queries == ["floor", "red box"]  # the viewer's queries survive the 3D query


def test_no_query_is_a_clear_message(controls):
    _, _, segment = controls
    with segment.panel.texts.without_queries(), pytest.raises(ValueError, match="Type a query first"):
        segment.segment(mesh=False)


def test_a_splat_shows_its_segmented_gaussian_centres(nerf_config, tmp_path, monkeypatch):
    from nerfstudio.scripts.train import main as train_main

    config = tiny_splat_config(nerf_config, tmp_path / "splat", steps=2, feature_render_mode="exact")
    train_main(config)
    scene = LoadedScene.load(config.get_base_dir() / "config.yml")
    viewer, segment = _attached_controls(scene, config.get_base_dir() / "config.yml")
    try:
        assert not segment.rays.visible  # a splat's candidates are its centres: no rays to cast
        drawn = {}
        original = viewer.viser_server.scene.add_point_cloud

        def recording(name, points, **kwargs):
            drawn[name] = points
            return original(name, points=points, **kwargs)

        monkeypatch.setattr(viewer.viser_server.scene, "add_point_cloud", recording)
        segment.show()
        centres = scene.model.means.detach().numpy()
        distance, _ = cKDTree(centres).query(drawn[f"{SCENE_ROOT}/{export_stem('floor')}/points"] / VISER_SCALE)
        assert distance.max() < 1e-4
    finally:
        viewer.stop()
