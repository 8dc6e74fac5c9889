"""``o3drf-export`` without a trained model (a fake scene that returns real ``Segmented`` results): one set of
files per exact query text, stale meshes removed, a manifest of what the run wrote, out-of-range numbers and
unusable paths refused before anything is loaded, and configs checked before nerfstudio builds a model."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
import yaml

from o3drf_eval.export import loaded_scene as export
from o3drf_eval.export.files import export_stem
from o3drf_eval.export.loaded_scene import ExportArgs, Segmented, read_run_config, write_segmented
from o3drf_eval.export.meshing import read_points_ply
from o3drf_eval.export.volumes import DatasetVolume, load_volume, volume_mesh
from o3drf_eval.inputs import MissingInputError
from tests.fakes import SegmentManyFake, assert_same_parameters
from tests.flag_refusals import SEGMENTATION_REFUSALS


def segmented(query: str, num_points: int, with_mesh: bool = True, threshold: float = 0.55) -> Segmented:
    rng = np.random.default_rng(num_points)
    points = rng.uniform(size=(num_points, 3)).astype(np.float32)
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.1) if with_mesh else None
    return Segmented(
        query, threshold, points, rng.uniform(size=(num_points, 3)).astype(np.float32), np.zeros((num_points, 3)), mesh
    )


class FakeScene(SegmentManyFake):
    """Stands in for a loaded run: known segmentation results per query."""

    method = "nerf"

    def __init__(self, results: dict[str, Segmented]) -> None:
        self.results = results
        self.calls: list = []

    def answer(self, query: str, threshold) -> Segmented:
        return self.carved(self.results[query]) if self.volume else self.results[query]

    @staticmethod
    def carved(part: Segmented) -> Segmented:
        """The part with a volume: a 2 x 2 x 2 block of 5 cm voxels where it has points enough, else no voxel."""
        occupancy = np.zeros((4, 4, 4), dtype=bool)
        if len(part.points) >= 16:
            occupancy[1:3, 1:3, 1:3] = True
        occupied = DatasetVolume(occupancy, np.diag([0.05, 0.05, 0.05, 1.0]))
        return dataclasses.replace(part, volume=occupied, volume_mesh=volume_mesh(occupied))


def test_the_fake_scene_takes_the_real_scenes_parameters():
    assert_same_parameters(FakeScene, export.LoadedScene, "segment_many")


def run_export(monkeypatch, scene, *args: str) -> int:
    monkeypatch.setattr(export.LoadedScene, "load", classmethod(lambda cls, path: scene))
    monkeypatch.setattr(sys, "argv", ["o3drf-export", "--load-config", "run/config.yml", *args])
    try:
        export.entrypoint()
    except SystemExit as exit_info:
        return exit_info.code
    return 0


def test_distinct_query_texts_get_distinct_bounded_file_names():
    queries = ["red box", "Red Box", "red-box", "красная коробка", "赤い箱", "x" * 300, "mug " * 80]
    stems = [export_stem(q) for q in queries]
    assert len(set(stems)) == len(queries)
    assert all(len(stem) <= 49 for stem in stems)
    assert stems[0].startswith("red_box_") and stems[3].startswith("query_") and stems[4].startswith("query_")
    assert export_stem("red box") == export_stem("red box")  # stable across runs


def test_queries_sharing_a_slug_keep_their_own_files(monkeypatch, tmp_path):
    # Before: both wrote red_box_*.ply, leaving a 0-point points file beside the other query's mesh.
    scene = FakeScene({"red box": segmented("red box", 40), "red-box": segmented("red-box", 0, with_mesh=False)})
    status = run_export(monkeypatch, scene, "--query", "red box; red-box", "--output-dir", str(tmp_path))
    assert status == export.EXIT_INCOMPLETE  # red-box has no mesh
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    entries = {entry["query"]: entry for entry in manifest["queries"]}
    assert entries["red box"]["points"] != entries["red-box"]["points"]
    assert read_points_ply(tmp_path / entries["red box"]["points"]).points.shape == (40, 3)
    assert read_points_ply(tmp_path / entries["red-box"]["points"]).points.shape == (0, 3)
    assert (tmp_path / entries["red box"]["mesh"]).is_file() and entries["red-box"]["mesh"] is None
    assert manifest["complete"] is False and manifest["num_points"] == 30000 and manifest["cleanup"] is True
    assert entries["red box"]["threshold"] == 0.55 and entries["red box"]["num_points"] == 40
    assert "fewer than the 16 a mesh needs" in entries["red-box"]["note"]


def test_a_repeated_query_is_written_once_with_a_notice(monkeypatch, capsys, tmp_path):
    scene = FakeScene({"red box": segmented("red box", 40)})
    assert run_export(monkeypatch, scene, "--query", "red box; red box ", "--output-dir", str(tmp_path)) == 0
    assert scene.calls[0][0] == ["red box"]
    assert "'red box' is given 2 times in --query: it is segmented and written once" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert [entry["query"] for entry in manifest["queries"]] == ["red box"]


def test_a_query_without_a_mesh_removes_its_stale_mesh(monkeypatch, tmp_path):
    assert (
        run_export(
            monkeypatch, FakeScene({"mug": segmented("mug", 50)}), "--query", "mug", "--output-dir", str(tmp_path)
        )
        == 0
    )
    first = json.loads((tmp_path / "manifest.json").read_text())
    mesh_file = tmp_path / first["queries"][0]["mesh"]
    assert mesh_file.is_file() and first["complete"] is True

    assert (
        run_export(
            monkeypatch,
            FakeScene({"mug": segmented("mug", 3, with_mesh=False)}),
            "--query",
            "mug",
            "--output-dir",
            str(tmp_path),
        )
        == export.EXIT_INCOMPLETE
    )
    assert not mesh_file.exists()  # an earlier run's mesh no longer passes for this run's result
    second = json.loads((tmp_path / "manifest.json").read_text())
    assert mesh_file.name in second["queries"][0]["removed"] and second["queries"][0]["mesh"] is None
    assert read_points_ply(tmp_path / second["queries"][0]["points"]).points.shape == (3, 3)


def test_both_protocols_files_are_written_and_listed(monkeypatch, tmp_path):
    scene = FakeScene({"mug": segmented("mug", 50)})
    assert run_export(monkeypatch, scene, "--query", "mug", "--output-dir", str(tmp_path)) == 0
    assert scene.volume is not None  # both protocols by default: the volume is carved
    entry = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    assert entry["protocols"] == ["poisson", "volumetric"] and entry["complete"] is True
    assert entry["volume"] == f"{export_stem('mug')}_volume.npz"
    volume = load_volume(tmp_path / entry["volume"])
    assert volume.num_voxels == 8 and entry["voxels"] == 8
    assert entry["volume_size"] == pytest.approx(8 * 0.05**3)  # dataset units cubed
    surface = trimesh.load(tmp_path / entry["volume_mesh"])
    assert surface.is_watertight and (tmp_path / entry["mesh"]).is_file()


def test_one_protocols_export_removes_the_others_earlier_files(monkeypatch, tmp_path):
    scene = FakeScene({"mug": segmented("mug", 50)})
    assert run_export(monkeypatch, scene, "--query", "mug", "--output-dir", str(tmp_path)) == 0
    first = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    args = ("--query", "mug", "--output-dir", str(tmp_path), "--protocols", "volumetric")
    assert run_export(monkeypatch, FakeScene({"mug": segmented("mug", 50)}), *args) == 0
    second = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    assert not (tmp_path / first["mesh"]).exists() and second["removed"] == [first["mesh"]]
    assert "mesh" not in second and (tmp_path / second["volume_mesh"]).is_file()


def test_a_volume_without_voxels_is_noted_and_incomplete(monkeypatch, tmp_path):
    scene = FakeScene({"mug": segmented("mug", 5, with_mesh=False)})
    args = ("--query", "mug", "--output-dir", str(tmp_path), "--protocols", "volumetric")
    assert run_export(monkeypatch, scene, *args) == export.EXIT_INCOMPLETE
    entry = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    assert entry["volume_mesh"] is None and entry["voxels"] == 0 and "no voxel is the query's" in entry["note"]


def two_chairs() -> Segmented:
    """Two 40 cm cubes' surfaces 2 m apart, the first (at the origin, where FakeScene carves) the more relevant."""
    cubes = [trimesh.creation.box(extents=[0.4] * 3).apply_translation(c) for c in ([0.1, 0.1, 0.1], [2.1, 0.1, 0.1])]
    points = np.concatenate([trimesh.sample.sample_surface(c, 600, seed=k)[0] for k, c in enumerate(cubes)])
    points = points.astype(np.float32)
    relevancy = np.repeat(np.array([0.9, 0.7], dtype=np.float32), 600)
    mesh = trimesh.creation.icosphere(subdivisions=1)  # the query's own mesh (not the instances')
    return Segmented("chair", 0.55, points, points * 0 + 0.5, points * 4, mesh, points, points * 4, relevancy=relevancy)


def test_instances_get_their_own_files_listed_with_their_boxes(monkeypatch, capsys, tmp_path):
    args = ("--query", "chair", "--output-dir", str(tmp_path), "--instances")
    assert run_export(monkeypatch, FakeScene({"chair": two_chairs()}), *args) == 0
    assert "instance 1: 600 points at (2.100, 0.100, 0.100)" in capsys.readouterr().out
    entry = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    first, second = entry["instances"]
    stem = export_stem("chair")
    assert first["points"] == f"{stem}_instance0_points.ply" and first["mesh"] == f"{stem}_instance0_mesh.ply"
    assert (first["rank"], second["rank"]) == (0, 1) and first["mean_relevancy"] == pytest.approx(0.9)
    np.testing.assert_allclose(first["centroid"], [0.1, 0.1, 0.1], atol=0.01)
    np.testing.assert_allclose(second["centroid"], [2.1, 0.1, 0.1], atol=0.01)
    np.testing.assert_allclose(np.sort(second["box"]["extent"]), [0.4] * 3, atol=0.01)
    for instance, offset in ((first, 0), (second, 600)):
        written = read_points_ply(tmp_path / instance["points"]).points
        np.testing.assert_array_equal(written, two_chairs().points[offset : offset + 600])
        mesh = trimesh.load(tmp_path / instance["mesh"])
        assert np.abs(mesh.bounds.mean(axis=0) - instance["centroid"]).max() < 0.05  # its own cube's surface
    # FakeScene carves a 10 cm block at the origin: the first chair's; the second has no voxel, hence no mesh.
    assert first["volume_source"] == "carved" and first["volume"] == pytest.approx(8 * 0.05**3)
    assert trimesh.load(tmp_path / first["volume_mesh"]).is_watertight
    assert second["volume"] == 0 and second["volume_mesh"] is None

    # Exported again without --instances, the query's instance files go: no file outlives its query's result.
    assert run_export(monkeypatch, FakeScene({"chair": two_chairs()}), *args[:-1]) == 0
    again = json.loads((tmp_path / "manifest.json").read_text())["queries"][0]
    assert "instances" not in again
    assert sorted(again["removed"]) == sorted(
        [first["points"], first["mesh"], first["volume_mesh"], second["points"], second["mesh"]]
    )
    assert not list(tmp_path.glob("*_instance*"))


def test_a_users_file_of_an_instances_name_is_never_replaced(monkeypatch, capsys, tmp_path):
    (tmp_path / f"{export_stem('chair')}_instance0_points.ply").write_text("mine")
    message = _refused_before_loading(monkeypatch, capsys, "--query", "chair", "--output-dir", str(tmp_path))
    assert f"{export_stem('chair')}_instance0_points.ply" in message and "no o3drf-export manifest" in message


def _refused_before_loading(monkeypatch, capsys, *args: str, config: str = "run/config.yml") -> str:
    monkeypatch.setattr(export.LoadedScene, "load", classmethod(lambda cls, path: pytest.fail("loaded a model")))
    monkeypatch.setattr(sys, "argv", ["o3drf-export", "--load-config", config, *args])
    with pytest.raises(SystemExit) as exit_info:
        export.entrypoint()
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_a_users_files_of_the_export_names_are_never_replaced(monkeypatch, capsys, tmp_path):
    # A user's own manifest.json, and a .ply of the name a query's points get, were replaced without a word.
    own_manifest = tmp_path / "manifest.json"
    own_manifest.write_text('{"my": "notes"}\n')
    message = _refused_before_loading(monkeypatch, capsys, "--query", "mug", "--output-dir", str(tmp_path))
    assert f"{own_manifest} was not written by o3drf-export" in message and "choose another --output-dir" in message
    assert own_manifest.read_text() == '{"my": "notes"}\n'

    own_manifest.unlink()
    own_points = tmp_path / f"{export_stem('mug')}_points.ply"
    own_points.write_bytes(b"my own scan")
    message = _refused_before_loading(monkeypatch, capsys, "--query", "spoon; mug", "--output-dir", str(tmp_path))
    assert f"already holds {own_points.name}, which no o3drf-export manifest there lists" in message
    assert own_points.read_bytes() == b"my own scan" and not own_manifest.exists()

    # Beside an export of the same run: the user's file is still not the export's.
    scene = FakeScene({"spoon": segmented("spoon", 30)})
    assert run_export(monkeypatch, scene, "--query", "spoon", "--output-dir", str(tmp_path)) == 0
    message = _refused_before_loading(monkeypatch, capsys, "--query", "mug", "--output-dir", str(tmp_path))
    assert "which no o3drf-export manifest there lists" in message and own_points.read_bytes() == b"my own scan"


def test_another_runs_export_is_never_replaced(monkeypatch, capsys, tmp_path):
    # Exporting "red box" from the splat into the NeRF's export folder replaced its points with the splat's 0
    # points and deleted its mesh.
    nerf = FakeScene({"red box": segmented("red box", 40)})
    assert run_export(monkeypatch, nerf, "--query", "red box", "--output-dir", str(tmp_path)) == 0
    before = {path.name: path.read_bytes() for path in tmp_path.iterdir()}
    message = _refused_before_loading(
        monkeypatch, capsys, "--query", "red box", "--output-dir", str(tmp_path), config="splat_run/config.yml"
    )
    assert f"holds the export of another run ({Path('run/config.yml').resolve()}" in message
    assert {path.name: path.read_bytes() for path in tmp_path.iterdir()} == before


def test_a_runs_own_export_is_replaced_query_by_query_with_a_notice(monkeypatch, capsys, tmp_path):
    first = FakeScene({"mug": segmented("mug", 50), "spoon": segmented("spoon", 20)})
    assert run_export(monkeypatch, first, "--query", "mug; spoon", "--output-dir", str(tmp_path)) == 0
    spoon_files = {path: path.read_bytes() for path in tmp_path.glob(f"{export_stem('spoon')}_*")}
    capsys.readouterr()
    again = FakeScene({"mug": segmented("mug", 60)})
    assert run_export(monkeypatch, again, "--query", "mug", "--output-dir", str(tmp_path), "--seed", "3") == 0
    stem = export_stem("mug")
    replaced = f"{stem}_points.ply, {stem}_mesh.ply, {stem}_volume.npz, {stem}_volume_mesh.ply"
    assert f"replaced 4 files an earlier export of this run wrote: {replaced}" in capsys.readouterr().out
    assert {path: path.read_bytes() for path in spoon_files} == spoon_files  # the other query's files are kept
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    entries = {entry["query"]: entry for entry in manifest["queries"]}
    assert entries["mug"]["num_points"] == 60 and entries["mug"]["settings"]["seed"] == 3
    assert entries["spoon"]["num_points"] == 20 and entries["spoon"]["settings"]["seed"] == 0
    assert manifest["generator"] == "o3drf-export" and manifest["seed"] == 3


def test_the_default_output_folder_is_the_runs_own(monkeypatch, tmp_path):
    config = tmp_path / "outputs" / "scene" / "o3drf-nerf" / "2025" / "config.yml"
    scene = FakeScene({"mug": segmented("mug", 50)})
    monkeypatch.setattr(export.LoadedScene, "load", classmethod(lambda cls, path: scene))
    results = export.main(ExportArgs(load_config=config, query="mug"))
    assert Path(results[0]["points"]).parent == config.parent / "exports"
    assert (config.parent / "exports" / "manifest.json").is_file()


def test_write_segmented_keeps_its_signature_and_returns_what_it_wrote(tmp_path):
    written = write_segmented(segmented("vase", 20), tmp_path)
    assert written["query"] == "vase" and written["num_points"] == 20
    assert Path(written["points"]).is_file() and Path(written["mesh"]).is_file()
    assert Path(written["points"]).name == f"{export_stem('vase')}_points.ply"


@pytest.mark.parametrize("flags, message", SEGMENTATION_REFUSALS)
def test_out_of_range_numbers_are_refused_before_loading(monkeypatch, capsys, tmp_path, flags, message):
    monkeypatch.setattr(export.LoadedScene, "load", classmethod(lambda cls, path: pytest.fail("loaded a model")))
    monkeypatch.setattr(
        sys,
        "argv",
        ["o3drf-export", "--load-config", "run/config.yml", "--query", "mug", "--output-dir", str(tmp_path), *flags],
    )
    with pytest.raises(SystemExit) as exit_info:
        export.entrypoint()
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_unusable_output_dir_is_refused_before_loading(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(export.LoadedScene, "load", classmethod(lambda cls, path: pytest.fail("loaded a model")))
    blocker = tmp_path / "exports"
    blocker.write_text("a file")
    for folder, message in ((blocker, "is a file, not a folder"), (blocker / "sub", "cannot be created")):
        with pytest.raises(MissingInputError, match=message):
            export.main(ExportArgs(load_config=Path("run/config.yml"), query="mug", output_dir=folder))


def _dump(config, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.dump(config), encoding="utf-8")
    return path


def _trainer_config(method_name: str, model, output_dir: Path):
    from nerfstudio.engine.trainer import TrainerConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    return TrainerConfig(method_name=method_name, output_dir=output_dir, pipeline=VanillaPipelineConfig(model=model))


def test_run_configs_are_checked_before_a_model_is_built(tmp_path):
    from nerfstudio.models.nerfacto import NerfactoModelConfig

    from o3drf_nerfstudio.model import O3DRFModelConfig

    garbage = tmp_path / "garbage" / "config.yml"
    garbage.parent.mkdir()
    garbage.write_text("{{{ this: is: not yaml ]", encoding="utf-8")
    # A ValueError too: o3drf-demo and other callers of LoadedScene.load catch ValueError.
    with pytest.raises(ValueError, match="is not a nerfstudio config.yml"):
        read_run_config(garbage)
    listing = _dump({"method_name": "o3drf-nerf"}, tmp_path / "dict" / "config.yml")
    with pytest.raises(MissingInputError, match="holds a dict, not a nerfstudio training config"):
        read_run_config(listing)

    nerfacto = _trainer_config("nerfacto", NerfactoModelConfig(), tmp_path / "outputs")
    with pytest.raises(MissingInputError, match="is a nerfacto run, not o3drf-nerf or o3drf-splat"):
        read_run_config(_dump(nerfacto, tmp_path / "nerfacto" / "config.yml"))

    o3drf = _trainer_config("o3drf-nerf", O3DRFModelConfig(), tmp_path / "outputs")
    o3drf.set_timestamp()
    config_path = _dump(o3drf, tmp_path / "o3drf" / "config.yml")
    with pytest.raises(MissingInputError, match=r"no checkpoint \(step-\*\.ckpt\) in .*the run stopped before"):
        read_run_config(config_path)
    checkpoint_dir = o3drf.get_checkpoint_dir()
    checkpoint_dir.mkdir(parents=True)
    torch.save({"step": 9}, checkpoint_dir / "step-000000009.ckpt")
    assert read_run_config(config_path).method_name == "o3drf-nerf"
    assert read_run_config(config_path.parent).method_name == "o3drf-nerf"  # the run folder stands for its config


def test_a_run_is_refused_with_a_message_where_o3drf_is_importable_but_not_installed(monkeypatch, tmp_path):
    # Code on PYTHONPATH without `pip install`: nerfstudio's registry (filled from entry points) lacks the method,
    # and its eval_setup would raise a bare KeyError after every training job of a benchmark.
    from nerfstudio.configs import method_configs

    from o3drf_nerfstudio.model import O3DRFModelConfig

    o3drf = _trainer_config("o3drf-nerf", O3DRFModelConfig(), tmp_path / "outputs")
    o3drf.set_timestamp()
    config_path = _dump(o3drf, tmp_path / "o3drf" / "config.yml")
    o3drf.get_checkpoint_dir().mkdir(parents=True)
    torch.save({"step": 9}, o3drf.get_checkpoint_dir() / "step-000000009.ckpt")
    assert "o3drf-nerf" in method_configs.all_methods  # installed here: the registry knows it
    monkeypatch.delitem(method_configs.all_methods, "o3drf-nerf")
    with pytest.raises(MissingInputError, match=r"the o3drf package is not installed .*pip install -e \."):
        read_run_config(config_path)


def test_fake_scene_takes_what_loaded_scene_takes():
    """The fake must not drift from the real signature (a drifted fake hid a crash once)."""
    import inspect

    real = inspect.signature(export.LoadedScene.segment_many).parameters
    fake = inspect.signature(FakeScene.segment_many).parameters
    assert list(real) == list(fake)


def test_crop_box_flags_reach_the_pool_and_must_come_together(monkeypatch, tmp_path):
    scene = FakeScene({"chair": segmented("chair", 0, with_mesh=False)})
    code = run_export(
        monkeypatch,
        scene,
        "--query",
        "chair",
        "--output-dir",
        str(tmp_path / "a"),
        "--obb-center",
        "0",
        "0",
        "1",
        "--obb-rotation",
        "0",
        "0",
        "0",
        "--obb-scale",
        "2",
        "2",
        "2",
    )
    assert scene.crop == export.CropBox((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    assert code == 3  # the fake's 0 points make no mesh
    code = run_export(
        monkeypatch, scene, "--query", "chair", "--output-dir", str(tmp_path / "b"), "--obb-center", "0", "0", "1"
    )
    assert code == 2
    box = export.CropBox((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (2.0, 2.0, 2.0)).oriented_box()
    import torch

    inside = box.within(torch.tensor([[0.5, -0.5, 1.9], [0.0, 0.0, -0.1]]))
    assert inside.tolist() == [True, False]


def _o3drf_run(tmp_path: Path) -> Path:
    """An o3drf-nerf run folder's config.yml (nothing trained) with an empty checkpoint folder."""
    from o3drf_nerfstudio.model import O3DRFModelConfig

    o3drf = _trainer_config("o3drf-nerf", O3DRFModelConfig(), tmp_path / "outputs")
    o3drf.set_timestamp()
    config_path = _dump(o3drf, o3drf.get_base_dir() / "config.yml")
    o3drf.get_checkpoint_dir().mkdir(parents=True)
    return config_path


def test_empty_or_truncated_checkpoints_are_named_before_torch_reads_them(tmp_path):
    # torch.load said only EOFError (empty) or "PytorchStreamReader failed finding central directory" (truncated).
    config_path = _o3drf_run(tmp_path)
    checkpoints = config_path.parent / "nerfstudio_models"
    torch.save({"step": 4}, checkpoints / "step-000000004.ckpt")
    latest = checkpoints / "step-000000009.ckpt"
    latest.write_bytes(b"")
    with pytest.raises(MissingInputError, match=rf"the checkpoint '{latest}' is empty \(0 bytes\)"):
        read_run_config(config_path)
    torch.save({"step": 9, "pipeline": {"weights": torch.zeros(1000)}}, latest)
    latest.write_bytes(latest.read_bytes()[:2000])
    with pytest.raises(MissingInputError, match=r"\(2000 bytes\) is truncated or is not a torch file") as error:
        read_run_config(config_path)
    assert "previous checkpoint (step-000000004.ckpt)" in str(error.value)


def test_a_run_folder_is_accepted_and_a_folder_without_a_config_is_explained(tmp_path):
    config_path = _o3drf_run(tmp_path)
    torch.save({"step": 1}, config_path.parent / "nerfstudio_models" / "step-000000001.ckpt")
    assert export.run_config_path(config_path.parent) == config_path
    experiment = config_path.parent.parent  # outputs/<experiment>/<method>: runs below it, no config.yml
    with pytest.raises(MissingInputError) as error:
        read_run_config(experiment)
    assert f"--load-config {experiment} is a folder without config.yml" in str(error.value)
    assert f"the newest {config_path.parent}" in str(error.value)


def test_a_config_only_run_folder_is_refused_by_the_command_with_status_2(monkeypatch, capsys, tmp_path):
    config_path = _o3drf_run(tmp_path)  # ns-train wrote config.yml and was stopped before its first save
    monkeypatch.setattr(sys, "argv", ["o3drf-export", "--load-config", str(config_path.parent), "--query", "mug"])
    with pytest.raises(SystemExit) as exit_info:
        export.entrypoint()
    assert exit_info.value.code == 2
    assert "--load-config: no checkpoint (step-*.ckpt) in" in capsys.readouterr().err
