"""o3drf-demo --scene room in miniature: the Replica chain, its two halves, and the geometry report's values."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from PIL import Image

from o3drf_eval.demo.cli import DemoArgs, run
from o3drf_eval.demo.room import ground_truth, score_room
from o3drf_eval.export.loaded_scene import Segmented
from o3drf_eval.export.segments import MethodSegments, StoredSegments, load_segments, save_segments
from o3drf_eval.protocols.replica_eval import class_query
from o3drf_eval.synthetic.dataset import generate_scene
from o3drf_eval.synthetic.room import CLASS_NAMES

GPU_ROOM_FILES = ("results", "instances", "traj.txt", "cam_params.json", "labels.json")
"""The files of a room that the segment half (``--segment-only``, where the GPU is) reads."""
TINY = dict(steps=3, embedding_dim=16, num_rays=4096, num_points=2000, device="cpu", pitch=0.05, radius=0.1)


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(
        tmp_path_factory.mktemp("room") / "room", layout="room", seed=0, num_views=16, width=32, height=18
    )


@pytest.mark.slow
def test_room_demo_from_a_relative_folder_and_export_from_another(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    report = run(
        DemoArgs(
            scene="room", out=Path("demo_out"), num_views=16, width=32, height=18, splat=False, picture_width=64, **TINY
        )
    )
    out = tmp_path / "a" / "demo_out"
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report)) and on_disk["scene"] == "room"
    assert (out / "room" / "habitat" / "mesh_semantic.ply").is_file()
    nerf = on_disk["nerf"]
    assert list(nerf["protocols"]) == ["poisson", "volumetric"]
    saved = load_segments(out / "segments_nerf.npz")
    for part in nerf["protocols"].values():
        assert sorted(part["per_class"]) == sorted(CLASS_NAMES)  # one score per Replica class, wall-plug included
        assert abs(part["mean_f1"] - sum(s["f1"] for s in part["per_class"].values()) / len(CLASS_NAMES)) < 1e-9
        # The report's point counts are what the segment half saved, query by query.
        for name, score in part["per_class"].items():
            assert score["num_points"] == len(saved.parts[class_query(name)].points)
    assert sorted(nerf["surface"]["per_class"]) == sorted(CLASS_NAMES)
    instances = nerf["instances"]["per_class"]  # the room's true instances: one per object, two chairs
    assert sorted(instances) == sorted(CLASS_NAMES) and instances["chair"]["true_instances"] == 2
    assert all(s["true_instances"] == 1 for name, s in instances.items() if name != "chair")
    markdown = (out / "report.md").read_text()
    assert "synthetic room" in markdown and "Surface pool:" in markdown and "| wall-plug |" in markdown
    assert "### o3drf-nerf: instances" in markdown and "| chair | 2 |" in markdown
    shown = nerf["pictures"]  # at --picture-width 64: 32 x 18 twice
    assert set(shown["per_class"]) | set(shown["not_shown"]) == set(CLASS_NAMES)
    assert all(Image.open(out / e["file"]).size == (64 + 2 + 64, 18 + 36) for e in shown["per_class"].values())
    for link in (shown["composite"], shown["meshes"]["poisson"], shown["meshes"]["volumetric"]):
        assert f"]({link})" in markdown and Image.open(out / link).size[0] == 64

    # The run was trained with replica-data on the room; its saved config names only absolute paths.
    config_path = Path(on_disk["config"])
    assert config_path.is_absolute()
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    assert type(config.pipeline.datamanager.dataparser).__name__ == "ReplicaDataParserConfig"
    for path in (config.output_dir, config.pipeline.datamanager.data, config.pipeline.datamanager.dataparser.data):
        assert Path(path).is_absolute()

    # Scoring the saved segments again elsewhere gives the same scores.
    again = run(DemoArgs(score_only=out, out=tmp_path / "b" / "scored", pitch=0.05, radius=0.1))
    assert again["nerf"]["protocols"] == report["nerf"]["protocols"]
    assert again["nerf"]["surface"] == report["nerf"]["surface"]
    assert again["nerf"]["instances"] == report["nerf"]["instances"]
    scored = tmp_path / "b" / "scored"  # the segment half's pictures linked from there, the meshes' written there
    for entry in again["nerf"]["pictures"]["per_class"].values():
        assert (scored / entry["file"]).resolve().parent == out / "pictures"
    assert (scored / again["nerf"]["pictures"]["meshes"]["poisson"]).is_file()

    # From another working directory the run loads and exports.
    from o3drf_eval.export.loaded_scene import ExportArgs, main

    monkeypatch.chdir(tmp_path / "b")
    results = main(
        ExportArgs(
            load_config=config_path,
            query="wall",
            output_dir=Path("exports"),
            threshold=0.01,
            num_points=100,
            num_rays=1024,
        )
    )
    assert results[0]["query"] == "wall" and (tmp_path / "b" / Path(results[0]["points"])).is_file()


def _segments_of(points_by_query: dict, pool: np.ndarray) -> StoredSegments:
    parts = {
        query: Segmented(
            query,
            0.55,
            p.astype(np.float32),
            np.zeros_like(p, dtype=np.float32),
            np.zeros_like(p, dtype=np.float32) + p.mean(axis=0),
            None,
            p.astype(np.float32),
            np.zeros_like(p, dtype=np.float32) + p.mean(axis=0),
        )
        for query, p in points_by_query.items()
    }
    return StoredSegments(MethodSegments("nerf", 0.55, parts, pool.astype(np.float32)))


@pytest.mark.slow
def test_room_geometry_report_of_points_on_the_true_surfaces(room: Path, tmp_path: Path) -> None:
    """Points sampled on each class's true surface: the pool lies on the surfaces (distance 0), every class's
    surface is covered; the wall's points answering "floor" cover only the floor's strip along the walls."""
    gt = ground_truth(room)
    samples = {name: trimesh.sample.sample_surface(mesh, 30000, seed=1)[0] for name, mesh in gt.items()}
    exact = {class_query(name): points for name, points in samples.items()}
    pool = np.concatenate(list(samples.values()))
    scored = score_room(_segments_of(exact, pool), room, 0.55, 0.05, 0.1, 0, {"poisson": tmp_path / "exact"})
    distance = scored["surface"]["pool_distance"]
    assert distance["num_points"] == len(pool) and distance["median"] < 1e-5 and distance["within_2cm"] == 1.0
    for name in ("wall", "floor", "ceiling", "table", "sofa", "cabinet"):
        coverage = scored["surface"]["per_class"][name]
        assert coverage["coverage"] > 0.97 and coverage["accuracy"] == 1.0, (name, coverage)

    swapped = dict(exact, floor=samples["wall"])
    scored = score_room(_segments_of(swapped, pool), room, 0.55, 0.05, 0.1, 0, {"poisson": tmp_path / "swapped"})
    floor = scored["surface"]["per_class"]["floor"]
    # A strip of 5 cm along the room's ~18 m perimeter is about 5% of its ~20 m^2 floor.
    assert floor["coverage"] < 0.1 and floor["accuracy"] < 0.05, floor


def test_segments_file_round_trip_and_damage(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    nerf_points = rng.normal(size=(40, 3)).astype(np.float32)
    splat_points = rng.normal(size=(30, 3)).astype(np.float32)
    splat_samples = rng.normal(size=(50, 3)).astype(np.float32)
    parts = {
        "wall": Segmented(
            "wall",
            0.6,
            nerf_points,
            np.full((40, 3), 0.5, np.float32),
            nerf_points + 1,
            None,
            nerf_points.copy(),
            nerf_points + 1,
            relevancy=np.linspace(0.6, 0.9, 40, dtype=np.float32),
        ),
        "wall plug": Segmented(
            "wall plug",
            0.6,
            splat_points,
            np.zeros((30, 3), np.float32),
            splat_points * 0,
            None,
            splat_samples,
            splat_samples * 2,
        ),
        "vase": Segmented("vase", 0.6, nerf_points[:3], np.zeros((3, 3), np.float32), nerf_points[:3], None),
    }
    path = save_segments(tmp_path / "s.npz", MethodSegments("splat", 0.6, parts, nerf_points[:7]))
    loaded = load_segments(path)
    assert loaded.method == "splat" and loaded.threshold == 0.6 and list(loaded.parts) == ["wall", "wall plug", "vase"]
    np.testing.assert_array_equal(loaded.pool, nerf_points[:7])
    np.testing.assert_array_equal(loaded.parts["wall"].mesh_points, nerf_points)
    np.testing.assert_array_equal(loaded.parts["wall"].view_points, nerf_points + 1)
    np.testing.assert_allclose(loaded.parts["wall"].colors, 128 / 255)  # stored as uint8
    np.testing.assert_array_equal(loaded.parts["wall plug"].mesh_points, splat_samples)
    np.testing.assert_array_equal(loaded.parts["wall plug"].mesh_view_points, splat_samples * 2)
    assert loaded.parts["vase"].mesh_points is None  # 3 points: too few for a mesh, scored 0
    np.testing.assert_array_equal(loaded.parts["wall"].relevancy, np.linspace(0.6, 0.9, 40, dtype=np.float32))
    assert loaded.parts["vase"].relevancy is None  # not saved: its instances rank by size
    assert StoredSegments(loaded).segment_many(["wall"], mesh=False)["wall"].relevancy is loaded.parts["wall"].relevancy
    with pytest.raises(ValueError, match="no query"):
        StoredSegments(loaded).segment_many(["lamp"])
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="damaged"):
        load_segments(path)
    with pytest.raises(FileNotFoundError, match="segment-only"):
        load_segments(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError, match="no segments.json"):
        run(DemoArgs(score_only=tmp_path, out=tmp_path / "scored"))
    with pytest.raises(ValueError, match="exclude each other"):
        run(DemoArgs(score_only=tmp_path, segment_only=True))


@pytest.mark.slow
def test_the_segment_half_runs_without_open3d_libigl_or_embree(room: Path, tmp_path: Path) -> None:
    """--segment-only on a generated room needs none of them (the segment half runs where they may be absent) and
    reads only GPU_ROOM_FILES (no ground truth, no nerfstudio copy of the frames)."""
    slim = tmp_path / "room"
    slim.mkdir()
    for name in GPU_ROOM_FILES:
        (shutil.copytree if (room / name).is_dir() else shutil.copy)(room / name, slim / name)
    room, out = slim, tmp_path / "gpu"
    code = (
        "import sys\n"
        "for name in ('igl', 'open3d', 'embreex', 'pyembree'): sys.modules[name] = None\n"
        "from pathlib import Path\n"
        "from o3drf_eval.demo.cli import DemoArgs, run\n"
        f"run(DemoArgs(scene='room', scene_dir=Path({str(room)!r}), out=Path({str(out)!r}), segment_only=True,"
        f" outputs_dir=Path({str(tmp_path / 'runs')!r}), splat=False, steps=3, embedding_dim=16,"
        " num_rays=2048, num_points=500, device='cpu'))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == ["pictures", "segments.json", "segments_nerf.npz"]
    stage = json.loads((out / "segments.json").read_text())
    assert stage["scene_dir"] == str(room) and Path(stage["config"]).is_relative_to(tmp_path / "runs")
    assert sorted(load_segments(out / "segments_nerf.npz").parts) == sorted(class_query(n) for n in CLASS_NAMES)
