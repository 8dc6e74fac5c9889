"""The dataset evaluation commands (``o3drf-eval replica / replica-all / replica-gt / lerf / 3dovs``) run
through the real CLI parser with a fake LoadedScene: scores equal the library calls / hand-computed values,
and missing inputs give a clear one-line error (exit status 2, no traceback)."""

from __future__ import annotations

import inspect
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import trimesh
import tyro

from o3drf_eval.export.loaded_scene import LoadedScene, Segmented
from o3drf_eval.metrics.volume import volume_f1
from o3drf_eval.protocols import eval2d, replica_eval
from o3drf_eval.protocols.cli import COMMANDS
from tests.eval.datasets.test_datasets_2d import lerf_label, write_lerf_fixture, write_ovs3d_fixture
from tests.eval.datasets.test_datasets_replica import write_semantic_ply
from tests.fakes import SegmentManyFake, assert_same_parameters
from tests.flag_refusals import SEGMENTATION_REFUSALS

PITCH, RADIUS = 0.02, 0.02


def run_cli(*args: str) -> int:
    return tyro.extras.subcommand_cli_from_dict(COMMANDS, args=list(args)).main()


def run_replica(config: Path, root: Path, *flags: str) -> int:
    """``o3drf-eval replica`` on ``config`` against the ground truth under ``root / "Replica"``."""
    return run_cli("replica", "--load-config", str(config), "--replica-root", str(root / "Replica"), *flags)


def segmented(query: str, mesh: trimesh.Trimesh | None, threshold: float, num_points: int = 0) -> Segmented:
    """A real export.Segmented: the mesh's vertices as points, or ``num_points`` points and no mesh."""
    points = np.asarray(mesh.vertices, np.float32) if mesh is not None else np.zeros((num_points, 3), np.float32)
    return Segmented(query, threshold, points, np.zeros_like(points), np.zeros_like(points), mesh)


@dataclass
class FakeScene(SegmentManyFake):
    """Stands in for o3drf_eval.export.loaded_scene.LoadedScene: known meshes per query (None: too few points for a
    mesh),
    known relevancy per image. Its methods take the real ones' arguments and return the real result types."""

    meshes: dict[str, trimesh.Trimesh | None] = field(default_factory=dict)
    relevancy: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    method: str = "nerf"
    default_threshold: float = 0.55
    calls: list = field(default_factory=list)

    def answer(self, query: str, threshold) -> Segmented:
        return segmented(query, self.meshes[query], threshold, num_points=5)

    def render_relevancy_at_image(self, image_name, queries):
        self.calls.append((image_name, list(queries)))
        return np.stack([self.relevancy[image_name][query] for query in queries]).astype(np.float32)


def test_the_fake_scene_takes_the_real_scenes_parameters():
    assert_same_parameters(FakeScene, LoadedScene, "segment_many", "render_relevancy_at_image")


def test_every_scene_score_scene_segments_takes_the_protocols_keywords():
    """The keywords ``score_scene_protocols`` passes, as the Protocol names them, bind on each implementation."""
    from o3drf_eval.export.segments import StoredSegments

    protocol = inspect.signature(replica_eval.SegmentingScene.segment_many).parameters
    keywords = {name: None for name, p in protocol.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
    assert sorted(keywords) == ["cleanup", "num_points", "num_rays", "seed", "threshold", "volume"]
    for implementation in (LoadedScene, StoredSegments, FakeScene):
        inspect.signature(implementation.segment_many).bind(None, ["mug"], **keywords)  # raises if one is missing


def cube(low, side=0.2) -> trimesh.Trimesh:
    low = np.asarray(low, float)
    placement = trimesh.transformations.translation_matrix(low + side / 2)
    return trimesh.creation.box(extents=[side] * 3, transform=placement)


GT_BOX, GT_PLUG = cube([0.0, 0.0, 0.0]), cube([0.5, 0.0, 0.0])


def write_replica_gt(root: Path, scene_folder: str) -> None:
    """A habitat scene of two objects: a 'box' cube and a 'wall-plug' cube (outward triangles)."""
    habitat = root / scene_folder / "habitat"
    habitat.mkdir(parents=True)
    vertices = np.concatenate([GT_BOX.vertices, GT_PLUG.vertices])
    faces = np.concatenate([GT_BOX.faces, GT_PLUG.faces + len(GT_BOX.vertices)])
    object_ids = [1] * len(GT_BOX.faces) + [2] * len(GT_PLUG.faces)
    write_semantic_ply(habitat / "mesh_semantic.ply", vertices, faces.tolist(), object_ids)
    objects = [{"id": 1, "class_id": 3, "class_name": "box"}, {"id": 2, "class_id": 4, "class_name": "wall-plug"}]
    (habitat / "info_semantic.json").write_text(json.dumps({"objects": objects}))


def predictions() -> dict[str, trimesh.Trimesh]:
    return {"box": cube([0.04, 0.0, 0.0]), "wall plug": cube([0.5, 0.06, 0.02], side=0.16)}


def touch(path: Path, checkpoint: bool = True) -> Path:
    """A run folder: config.yml and (``checkpoint``) nerfstudio_models/step-*.ckpt."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("method_name: o3drf-nerf\n")
    if checkpoint:
        (path.parent / "nerfstudio_models").mkdir(exist_ok=True)
        (path.parent / "nerfstudio_models" / "step-000000100.ckpt").write_bytes(b"")
    return path


# ------------------------------------------------------------------------------------------ replica


def test_replica_takes_a_run_folder_for_its_config(tmp_path, monkeypatch):
    write_replica_gt(tmp_path / "Replica", "office_0")
    config = touch(tmp_path / "run" / "config.yml")
    loaded = []
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: loaded.append(path) or FakeScene(meshes=predictions()))
    assert run_replica(config.parent, tmp_path, "--scene", "office0", "--pitch", str(PITCH)) == 0
    assert loaded == [config] and (config.parent / "eval" / "replica_office0_nerf.json").is_file()


def test_replica_command_f1_equals_volume_f1(tmp_path, monkeypatch):
    write_replica_gt(tmp_path / "Replica", "office_0")
    config = touch(tmp_path / "run" / "config.yml")
    scene = FakeScene(meshes=predictions())
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: scene)

    status = run_replica(
        config,
        tmp_path,
        "--scene",
        "office0",
        "--pitch",
        str(PITCH),
        "--radius",
        str(RADIUS),
        "--out",
        str(tmp_path / "out"),
    )
    assert status == 0
    # One batched call: the paper's Replica threshold for the NeRF, class names turned into plain-word queries.
    assert scene.calls == [(["box", "wall plug"], 0.55, 30000, 1 << 20, 0, True)]

    record = json.loads((tmp_path / "out" / "replica_office0_nerf.json").read_text())
    expected = {
        "box": volume_f1(predictions()["box"], GT_BOX, pitch=PITCH, radius=RADIUS),
        "wall-plug": volume_f1(predictions()["wall plug"], GT_PLUG, pitch=PITCH, radius=RADIUS),
    }
    assert [c["class_name"] for c in record["classes"]] == ["box", "wall-plug"]
    for entry in record["classes"]:
        reference = expected[entry["class_name"]]
        assert 0.0 < reference.f1 < 1.0  # a partial overlap, so the comparison means something
        assert entry["f1"] == pytest.approx(reference.f1, abs=1e-12)
        assert entry["precision"] == pytest.approx(reference.precision, abs=1e-12)
        assert entry["recall"] == pytest.approx(reference.recall, abs=1e-12)
        assert entry["num_gt_inside"] == reference.num_gt
    assert record["mean"]["f1"] == pytest.approx(np.mean([r.f1 for r in expected.values()]), abs=1e-12)
    assert record["threshold"] == 0.55
    markdown = (tmp_path / "out" / "replica_office0_nerf.md").read_text()
    assert "**mean**" in markdown and "wall-plug" in markdown
    saved = json.loads((tmp_path / "out" / "replica_office0_nerf_meshes" / "classes.json").read_text())
    assert sorted(saved) == ["box", "wall-plug"]


def test_replica_command_class_selection_and_threshold(tmp_path, monkeypatch, capsys):
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    scene = FakeScene(meshes=predictions())
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: scene)
    common = (
        "--load-config",
        str(config),
        "--replica-root",
        str(tmp_path / "Replica"),
        "--pitch",
        str(PITCH),
        "--no-save-meshes",
    )

    assert (
        run_cli(
            "replica",
            *common,
            "--classes",
            "wall-plug",
            "--threshold",
            "0.7",
            "--num-rays",
            "4096",
            "--seed",
            "3",
            "--no-cleanup",
        )
        == 0
    )
    assert scene.calls == [(["wall plug"], 0.7, 30000, 4096, 3, False)]
    record = json.loads((tmp_path / "run" / "eval" / "replica_office0_nerf.json").read_text())  # default --out
    assert [c["class_name"] for c in record["classes"]] == ["wall-plug"]

    assert run_cli("replica", *common, "--classes", "sofa") == 2
    error = capsys.readouterr().err
    assert "['sofa']" in error and "box, wall-plug" in error


def test_replica_missing_inputs_are_clear_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: pytest.fail("must not load a model"))
    config = touch(tmp_path / "run" / "config.yml")

    assert run_cli("replica", "--load-config", str(config), "--replica-root", str(tmp_path / "nowhere")) == 2
    assert f"Replica root folder not found: {tmp_path / 'nowhere'}" in capsys.readouterr().err

    (tmp_path / "Replica").mkdir()
    assert (
        run_cli(
            "replica", "--load-config", str(config), "--replica-root", str(tmp_path / "Replica"), "--scene", "room1"
        )
        == 2
    )
    error = capsys.readouterr().err
    assert "no ground truth for Replica scene 'room1'" in error
    assert str(tmp_path / "Replica" / "room_1" / "habitat") in error
    assert str(tmp_path / "Replica" / "semantic_labels_room1.txt") in error

    write_replica_gt(tmp_path / "Replica", "office0")
    assert (
        run_cli("replica", "--load-config", str(tmp_path / "missing.yml"), "--replica-root", str(tmp_path / "Replica"))
        == 2
    )
    assert f"--load-config {tmp_path / 'missing.yml'}: no such file or folder" in capsys.readouterr().err


def test_replica_gt_command_writes_class_meshes(tmp_path):
    write_replica_gt(tmp_path / "Replica", "office_0")
    assert (
        run_cli(
            "replica-gt",
            "--replica-root",
            str(tmp_path / "Replica"),
            "--scene",
            "office0",
            "--out",
            str(tmp_path / "gt"),
        )
        == 0
    )
    index = json.loads((tmp_path / "gt" / "office0" / "classes.json").read_text())
    box = trimesh.load(tmp_path / "gt" / "office0" / index["box"], process=False)
    assert len(box.faces) == 12 and np.allclose(box.bounds, GT_BOX.bounds)


def test_replica_all_uses_newest_run_with_a_checkpoint_per_scene_and_averages(tmp_path, monkeypatch, capsys):
    runs = tmp_path / "outputs"
    for scene in ("office0", "room0"):
        write_replica_gt(tmp_path / "Replica", scene)
        touch(runs / scene / "o3drf-nerf" / "2024-01-01_000000" / "config.yml")
        touch(runs / scene / "o3drf-nerf" / "2024-03-01_120000" / "config.yml")
        # A newer run killed before its first checkpoint: skipped with a note, not chosen.
        touch(runs / scene / "o3drf-nerf" / "2024-05-01_080000" / "config.yml", checkpoint=False)
    loaded = []

    def load(path):
        loaded.append(path)
        return FakeScene(meshes=predictions())

    monkeypatch.setattr(replica_eval, "load_scene", load)
    status = run_cli(
        "replica-all",
        "--configs-dir",
        str(runs),
        "--replica-root",
        str(tmp_path / "Replica"),
        "--scenes",
        "office0",
        "room0",
        "--pitch",
        str(PITCH),
        "--radius",
        str(RADIUS),
        "--no-save-meshes",
    )
    assert status == 0
    assert [p.parent.name for p in loaded] == ["2024-03-01_120000"] * 2
    printed = capsys.readouterr().out
    assert printed.count("note: skipping") == 2 and "2024-05-01_080000" in printed

    per_class = [
        volume_f1(predictions()["box"], GT_BOX, pitch=PITCH, radius=RADIUS).f1,
        volume_f1(predictions()["wall plug"], GT_PLUG, pitch=PITCH, radius=RADIUS).f1,
    ]
    record = json.loads((runs / "eval_replica" / "replica_all.json").read_text())
    run = record["runs"]["o3drf-nerf"]
    assert run["method"] == "nerf"
    assert run["per_scene_f1"]["office0"] == pytest.approx(np.mean(per_class), abs=1e-12)
    assert run["mean_f1"] == pytest.approx(np.mean(per_class), abs=1e-12)  # both scenes are identical
    markdown = (runs / "eval_replica" / "replica_all.md").read_text()
    assert "| Backbone | Method | Replica F1 |" in markdown
    assert "o3drf-NeRF (paper) | 0.1544" in markdown  # (0.1434 + 0.1654) / 2 from the paper's table
    assert (runs / "eval_replica" / "office0" / "replica_office0_o3drf-nerf.json").is_file()

    assert run_cli("replica-all", "--configs-dir", str(runs), "--replica-root", str(tmp_path / "Replica")) == 2
    error = capsys.readouterr().err
    assert "no trained run (config.yml with a checkpoint) for scenes ['office1'" in error


# ------------------------------------------------------------------------------------------ 2D


def lerf_relevancy() -> dict[str, dict[str, np.ndarray]]:
    mug = np.full((6, 8), 0.1)
    mug[1:3, 1:4] = 0.8  # 6 of the 12 mug pixels
    mug[0, 6:8] = 0.8  # and 2 background pixels
    spoon = np.full((6, 8), 0.2)
    ys, xs = np.mgrid[0:6, 0:8]
    spoon[(xs + ys) <= 4] = 0.7  # exactly the spoon
    # Rendered at half the label size: resized to 6 x 8 before scoring (a constant stays constant).
    return {"frame_00041": {"mug": mug, "spoon": spoon}, "frame_00105": {"mug": np.full((3, 4), 0.3)}}


def test_lerf_command_matches_hand_computed_miou_map(tmp_path, monkeypatch):
    write_lerf_fixture(tmp_path / "label" / "teatime")
    config = touch(tmp_path / "run" / "config.yml")
    scene = FakeScene(relevancy=lerf_relevancy())
    monkeypatch.setattr(eval2d, "load_scene", lambda path: scene)

    assert run_cli("lerf", "--load-config", str(config), "--labels-root", str(tmp_path / "label" / "teatime")) == 0
    assert scene.calls == [("frame_00041", ["mug", "spoon"]), ("frame_00105", ["mug"])]
    record = json.loads((tmp_path / "run" / "eval" / "lerf_teatime_nerf.json").read_text())
    assert record["threshold"] == 0.6 and record["scene"] == "teatime"
    ious = [s["iou"] for s in record["samples"]]
    aps = [s["ap"] for s in record["samples"]]
    # frame 41 mug: 8 predicted, 6 right, 12 true -> IoU 6 / 14; AP: the 0.8 tie holds 6 of its 8 pixels
    # (precision 3/4 for 6 positives), the 0.1 tie ends at 12 of 48 (1/4 for the other 6) -> 0.5.
    # frame 41 spoon: exact -> 1, 1. frame 105 mug: nothing above 0.6 -> IoU 0; one tie of 48, 7 true -> 7/48.
    assert ious == pytest.approx([3 / 7, 1.0, 0.0])
    assert aps == pytest.approx([0.5, 1.0, 7 / 48])
    assert record["miou"] == pytest.approx((3 / 7 + 1.0) / 3)
    assert record["map"] == pytest.approx((0.5 + 1.0 + 7 / 48) / 3)
    markdown = (tmp_path / "run" / "eval" / "lerf_teatime_nerf.md").read_text()
    assert f"{100 * (3 / 7 + 1.0) / 3:.2f}" in markdown


def test_3dovs_command_matches_hand_computed_miou_map(tmp_path, monkeypatch):
    write_ovs3d_fixture(tmp_path / "bed")
    config = touch(tmp_path / "run" / "config.yml")
    bed = np.full((6, 8), 0.1)
    bed[2:5, 1:4] = 0.9  # exactly the bed
    sheet = np.full((6, 8), 0.1)
    sheet[0, :] = 0.56  # half of the two sheet rows, just above the 0.55 threshold
    per_view = {"bed": bed, "white sheet": sheet}
    scene = FakeScene(relevancy={"IMG_00": per_view, "IMG_03": per_view})
    monkeypatch.setattr(eval2d, "load_scene", lambda path: scene)

    assert (
        run_cli(
            "3dovs", "--load-config", str(config), "--scene-root", str(tmp_path / "bed"), "--out", str(tmp_path / "out")
        )
        == 0
    )
    assert scene.calls == [("IMG_00", ["bed", "white sheet"]), ("IMG_03", ["bed", "white sheet"])]
    record = json.loads((tmp_path / "out" / "3dovs_bed_nerf.json").read_text())
    assert record["threshold"] == 0.55
    # bed: IoU 1, AP 1. sheet: IoU 8 / 16; AP: 8 positives at precision 1, 8 at 16 / 48 -> (8 + 8/3) / 16 = 2/3.
    assert [s["iou"] for s in record["samples"]] == pytest.approx([1.0, 0.5, 1.0, 0.5])
    assert record["miou"] == pytest.approx(0.75)
    assert record["map"] == pytest.approx((1.0 + 2 / 3) / 2)


def test_2d_missing_inputs_are_clear_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(eval2d, "load_scene", lambda path: pytest.fail("must not load a model"))
    config = touch(tmp_path / "run" / "config.yml")

    assert run_cli("lerf", "--load-config", str(config), "--labels-root", str(tmp_path / "label" / "ramen")) == 2
    assert f"LERF-OVS label folder (--labels-root, label/<scene>/) not found: {tmp_path / 'label' / 'ramen'}" in (
        capsys.readouterr().err
    )

    write_ovs3d_fixture(tmp_path / "bed")
    (tmp_path / "bed" / "segmentations" / "classes.txt").unlink()
    assert run_cli("3dovs", "--load-config", str(config), "--scene-root", str(tmp_path / "bed")) == 2
    assert str(tmp_path / "bed" / "segmentations" / "classes.txt") in capsys.readouterr().err

    assert run_cli("3dovs", "--load-config", str(tmp_path / "nope.yml"), "--scene-root", str(tmp_path / "bed")) == 2
    assert f"--load-config {tmp_path / 'nope.yml'}: no such file or folder" in capsys.readouterr().err


def test_2d_labels_without_objects_are_refused_before_loading(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(eval2d, "load_scene", lambda path: pytest.fail("must not load a model"))
    config = touch(tmp_path / "run" / "config.yml")
    labels = tmp_path / "label" / "empty"
    labels.mkdir(parents=True)
    (labels / "frame_00001.json").write_text(json.dumps(lerf_label("frame_00001.jpg", [])))

    assert run_cli("lerf", "--load-config", str(config), "--labels-root", str(labels)) == 2
    assert f"the labels in {labels} hold no objects" in capsys.readouterr().err


def test_replica_empty_and_misplaced_predictions_score_zero_with_a_note(tmp_path, monkeypatch):
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    far_away = cube([50.0, 50.0, 50.0])  # what a mesh left in another frame looks like
    scene = FakeScene(meshes={"box": trimesh.Trimesh(), "wall plug": far_away})
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: scene)
    assert run_replica(config, tmp_path, "--pitch", "0.05", "--radius", "0.05") == 0
    record = json.loads((tmp_path / "run" / "eval" / "replica_office0_nerf.json").read_text())
    box, plug = record["classes"]
    assert (box["f1"], box["num_pred_inside"], box["note"]) == (0.0, 0, "nothing segmented")
    assert plug["f1"] == 0.0 and "outside the ground-truth scene bounds" in plug["note"]
    assert record["mean"]["f1"] == 0.0


# ------------------------------------------------------------------------------------------ robustness


def test_replica_class_with_too_few_points_scores_zero_with_a_note(tmp_path, monkeypatch):
    # Before: len(mesh.faces) on the None mesh of a class with < 16 points, after all the compute.
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    scene = FakeScene(meshes={"box": predictions()["box"], "wall plug": None})
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: scene)
    assert run_replica(config, tmp_path, "--pitch", str(PITCH), "--radius", str(RADIUS)) == 0
    record = json.loads((tmp_path / "run" / "eval" / "replica_office0_nerf.json").read_text())
    box, plug = record["classes"]
    assert box["f1"] == pytest.approx(volume_f1(predictions()["box"], GT_BOX, pitch=PITCH, radius=RADIUS).f1)
    assert (plug["f1"], plug["precision"], plug["recall"], plug["num_pred_inside"]) == (0.0, 0.0, 0.0, 0)
    assert plug["num_segmented_points"] == 5 and "fewer than the 16 a mesh needs" in plug["note"]
    assert plug["num_gt_inside"] == volume_f1(predictions()["wall plug"], GT_PLUG, pitch=PITCH).num_gt
    assert record["complete"] is True and record["mean"]["f1"] == pytest.approx(box["f1"] / 2)
    # Both cubes are closed: scored by their inside alone, as the report says per class.
    assert record["shell"] == "auto" and box["shell"] is False and plug["shell"] is False
    markdown = (tmp_path / "run" / "eval" / "replica_office0_nerf.md").read_text()
    assert "| winding |" in markdown and "+ shell where the ground truth encloses nothing" in markdown
    saved = json.loads((tmp_path / "run" / "eval" / "replica_office0_nerf_meshes" / "classes.json").read_text())
    assert sorted(saved) == ["box"]


def test_replica_report_keeps_the_classes_scored_before_a_failure(tmp_path, monkeypatch):
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: FakeScene(meshes=predictions()))
    real_volume_f1, calls = replica_eval.volume_f1, []

    def fails_on_the_second_class(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("killed")
        return real_volume_f1(*args, **kwargs)

    monkeypatch.setattr(replica_eval, "volume_f1", fails_on_the_second_class)
    with pytest.raises(RuntimeError, match="killed"):
        run_cli(
            "replica", "--load-config", str(config), "--replica-root", str(tmp_path / "Replica"), "--pitch", str(PITCH)
        )
    record = json.loads((tmp_path / "run" / "eval" / "replica_office0_nerf.json").read_text())
    assert record["complete"] is False and [c["class_name"] for c in record["classes"]] == ["box"]
    assert "partial: 1 classes scored so far" in (tmp_path / "run" / "eval" / "replica_office0_nerf.md").read_text()


@pytest.mark.parametrize(
    "flags, message",
    [
        *SEGMENTATION_REFUSALS,
        (("--pitch", "1.0"), "--pitch 1 is coarse against every ground-truth class"),
        (("--pitch", "1e-5"), "use a pitch of"),
        (("--pitch", "nan"), "--pitch must be a positive finite number, got nan"),
        (("--radius", "-0.5"), "--radius must be a finite number >= 0, got -0.5"),
        (("--radius", "5"), "--radius 5 is large against every ground-truth class"),
        (("--max-grid-points", "0"), "--max-grid-points must be >= 1, got 0"),
    ],
)
def test_replica_bad_numbers_are_refused_before_loading(tmp_path, monkeypatch, capsys, flags, message):
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: pytest.fail("must not load a model"))
    assert run_replica(config, tmp_path, *flags) == 2
    assert message in capsys.readouterr().err


def test_replica_unusable_out_is_refused_before_loading(tmp_path, monkeypatch, capsys):
    write_replica_gt(tmp_path / "Replica", "office0")
    config = touch(tmp_path / "run" / "config.yml")
    monkeypatch.setattr(replica_eval, "load_scene", lambda path: pytest.fail("must not load a model"))
    (tmp_path / "report").write_text("a file")
    assert run_replica(config, tmp_path, "--out", str(tmp_path / "report")) == 2
    assert "report folder (--out)" in capsys.readouterr().err


def test_2d_unrendered_pixels_count_as_zero_relevancy_with_a_note(tmp_path, monkeypatch):
    write_lerf_fixture(tmp_path / "label" / "teatime")
    config = touch(tmp_path / "run" / "config.yml")
    relevancy = lerf_relevancy()
    relevancy["frame_00041"]["spoon"] = relevancy["frame_00041"]["spoon"].copy()
    relevancy["frame_00041"]["spoon"][5, :] = np.nan  # a row where nothing was rendered (spoon-free pixels)
    monkeypatch.setattr(eval2d, "load_scene", lambda path: FakeScene(relevancy=relevancy))
    assert run_cli("lerf", "--load-config", str(config), "--labels-root", str(tmp_path / "label" / "teatime")) == 0
    record = json.loads((tmp_path / "run" / "eval" / "lerf_teatime_nerf.json").read_text())
    spoon = record["samples"][1]
    # The NaN pixels are background (relevancy 0.2 before): as 0 they change neither IoU nor AP.
    assert (spoon["iou"], spoon["ap"]) == (1.0, 1.0)
    assert spoon["note"] == "8 pixels rendered no finite relevancy: scored as 0"
    assert record["complete"] is True


def test_2d_bad_threshold_and_out_are_refused_before_loading(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(eval2d, "load_scene", lambda path: pytest.fail("must not load a model"))
    write_lerf_fixture(tmp_path / "label" / "teatime")
    config = touch(tmp_path / "run" / "config.yml")
    common = ("lerf", "--load-config", str(config), "--labels-root", str(tmp_path / "label" / "teatime"))
    assert run_cli(*common, "--threshold", "-1") == 2
    assert "--threshold must lie strictly between 0 and 1" in capsys.readouterr().err
    (tmp_path / "blocked").write_text("a file")
    assert run_cli(*common, "--out", str(tmp_path / "blocked" / "eval")) == 2
    assert "cannot be created" in capsys.readouterr().err
