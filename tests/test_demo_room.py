"""o3drf-demo --scene room in miniature: the Replica chain, the geometry report, and configs usable from anywhere."""

import json
from pathlib import Path

import pytest
import yaml
from PIL import Image

from o3drf_eval.demo import DemoArgs, run
from o3drf_eval.synthetic.room import CLASS_NAMES
from tests.fakes import harmonic_mean


def test_room_demo_from_a_relative_folder_and_export_from_another(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    report = run(
        DemoArgs(
            scene="room",
            out=Path("demo_out"),
            steps=3,
            num_views=16,
            width=32,
            height=18,
            embedding_dim=16,
            num_rays=4096,
            num_points=2000,
            device="cpu",
            splat=False,
            pitch=0.05,
            radius=0.1,
        )
    )
    out = tmp_path / "a" / "demo_out"
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report)) and on_disk["scene"] == "room"
    assert (out / "room" / "habitat" / "mesh_semantic.ply").is_file()
    nerf = on_disk["nerf"]
    assert sorted(nerf["per_class"]) == sorted(CLASS_NAMES)  # one score per Replica class, wall-plug included
    for score in nerf["per_class"].values():
        assert score["f1"] == pytest.approx(harmonic_mean(score["precision"], score["recall"]), abs=1e-9)
    assert abs(nerf["mean_f1"] - sum(s["f1"] for s in nerf["per_class"].values()) / len(CLASS_NAMES)) < 1e-9
    pool = nerf["surface"]["pool_distance"]
    # Three iterations leave the field nearly transparent: the pool may be empty, and then says so.
    assert pool["num_points"] >= 0 and (pool["median"] is None) == (pool["num_points"] == 0)
    assert sorted(nerf["surface"]["per_class"]) == sorted(CLASS_NAMES)
    for coverage in nerf["surface"]["per_class"].values():
        assert 0.0 <= coverage["coverage"] <= 1.0 and 0.0 < coverage["seen_share"] <= 1.0
    markdown = (out / "report.md").read_text()
    assert "synthetic room" in markdown and "Surface pool:" in markdown and "| wall-plug |" in markdown
    assert [Path(p).name for p in on_disk["relevancy_maps"]] == [
        "relevancy_wall.png",
        "relevancy_floor.png",
        "relevancy_table.png",
    ]
    assert all(Image.open(p).size == (32, 18) for p in on_disk["relevancy_maps"])

    # The run was trained with replica-data on the room; its saved config names only absolute paths.
    config_path = Path(on_disk["config"])
    assert config_path.is_absolute()
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    assert type(config.pipeline.datamanager.dataparser).__name__ == "ReplicaDataParserConfig"
    for path in (config.output_dir, config.pipeline.datamanager.data, config.pipeline.datamanager.dataparser.data):
        assert Path(path).is_absolute()

    # From another working directory the run loads and exports.
    from o3drf_eval.export import ExportArgs, main

    monkeypatch.chdir(tmp_path / "b")
    results = main(
        ExportArgs(
            load_config=config_path,
            query="wall",
            output_dir=Path("exports"),
            threshold=1e-6,  # keeps (nearly) every point of a three-iteration field
            num_points=100,
            num_rays=1024,
        )
    )
    assert results[0]["query"] == "wall" and (tmp_path / "b" / Path(results[0]["points"])).is_file()
