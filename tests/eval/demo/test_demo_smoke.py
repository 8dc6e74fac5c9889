"""A shortened o3drf-demo run writes a valid report (the README's main command, in miniature)."""

import json

import pytest
import trimesh
from PIL import Image

from o3drf_eval.demo.cli import DemoArgs, run
from o3drf_eval.export.segments import load_segments
from o3drf_nerfstudio.encoders.labels import normalise_class_name
from tests.eval.demo.test_demo_eval2d import independent_2d
from tests.fakes import harmonic_mean


@pytest.mark.slow
def test_short_demo_writes_a_valid_report(tmp_path):
    out = tmp_path / "demo"
    report = run(
        DemoArgs(
            out=out,
            steps=3,
            num_views=10,  # nerfstudio holds out one view of 10 (none of 9 or fewer): the 2D scores
            width=32,
            height=24,
            embedding_dim=16,
            num_rays=4096,
            num_points=2000,
            device="cpu",
            splat_steps=2,
            num_gaussians=400,
            eval_2d=True,
        )
    )
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    labels = json.loads((out / "scene" / "labels.json").read_text())
    evaluated = {c["name"] for c in labels["classes"] if c["evaluate"]}
    assert len(evaluated) >= 8
    # Both protocols, the paper's first, for both methods.
    assert on_disk["protocols"] == ["poisson", "volumetric"]
    for method in ("nerf", "splat"):
        assert list(on_disk[method]["protocols"]) == ["poisson", "volumetric"]
        for part in on_disk[method]["protocols"].values():
            per_class = part["per_class"]
            assert set(per_class) == evaluated
            for score in per_class.values():
                assert score["f1"] == pytest.approx(harmonic_mean(score["precision"], score["recall"]), abs=1e-9)
                assert 0.0 <= score["precision"] <= 1.0 and 0.0 <= score["recall"] <= 1.0
            assert abs(part["mean_f1"] - sum(s["f1"] for s in per_class.values()) / len(per_class)) < 1e-9
    assert on_disk["nerf"]["threshold"] == 0.55 and on_disk["splat"]["threshold"] == 0.6
    for method in ("nerf", "splat"):  # the tabletop's objects: one true instance each
        instances = on_disk[method]["instances"]["per_class"]
        assert set(instances) == evaluated and all(s["true_instances"] == 1 for s in instances.values())
        for s in instances.values():
            assert s["found"] + s["extra"] == s["instances"] and s["found"] <= 1
        latency = on_disk[method]["find_ms"]  # find() on the loaded run, the segmentation's settings
        assert latency["min_ms"] <= latency["median_ms"] <= latency["max_ms"] and latency["device"] == "cpu"
        (scored,) = [s for name, s in instances.items() if normalise_class_name(name) == latency["query"]]
        assert latency["instances"] == scored["instances"]  # the live query splits as the saved points do
    # The tabletop's query is bounded by the scene box, and its closed objects are scored by their inside alone,
    # but for those thinner on average (2 V / A) than the 1 cm pitch, which their shell scores (the pencil).
    assert json.loads((out / "segments.json").read_text())["scene_box_crop"] is True
    assert on_disk["shell"] == "auto"
    meshes = {c["name"]: trimesh.load(out / "scene" / c["mesh"]) for c in labels["classes"] if c["evaluate"]}
    thin = {name for name, mesh in meshes.items() if 2 * mesh.volume / mesh.area < 0.01}
    assert thin == {"pencil"}
    for method in ("nerf", "splat"):
        for part in on_disk[method]["protocols"].values():
            assert {name for name, s in part["per_class"].items() if s["shell"]} == thin
    assert on_disk["splat"]["num_gaussians"] == 400
    timings = {
        "scene",
        "train",
        "load",
        "query",
        "find_latency",
        "pictures",
        "splat_train",
        "splat_query",
        "splat_find_latency",
        "splat_pictures",
        "mesh_score",
        "mesh_pictures",
        "splat_mesh_score",
        "splat_mesh_pictures",
        "relevancy_2d",
    }
    assert timings == set(on_disk["timings"])
    # The report's point counts are what the segment half saved for each class's query.
    for method in ("nerf", "splat"):
        saved = load_segments(out / f"segments_{method}.npz")
        assert all(saved.parts[name].volume is not None for name in evaluated)
        for part in on_disk[method]["protocols"].values():
            assert {name: s["num_points"] for name, s in part["per_class"].items()} == {
                name: len(saved.parts[name].points) for name in evaluated
            }
    markdown = (out / "report.md").read_text()
    assert "## o3drf-nerf" in markdown and "## o3drf-splat" in markdown and markdown.count("| **mean** |") == 4
    assert markdown.count("| class | true | instances | found | extra |") == 2
    assert markdown.count('`find("') == 2
    assert markdown.index("(the paper's protocol)") < markdown.index("volumetric: the carved occupancy")
    # The pictures, linked from report.md: per class RGB | relevancy at 320 x 240 (32 x 24 ten times), the composite
    # and each protocol's meshes over its view.
    for method in ("nerf", "splat"):
        shown = on_disk[method]["pictures"]
        assert set(shown["per_class"]) | set(shown["not_shown"]) == evaluated
        links = [e["file"] for e in shown["per_class"].values()] + [shown["composite"], *shown["meshes"].values()]
        assert list(shown["meshes"]) == ["poisson", "volumetric"]
        for link in links:
            assert f"]({link})" in markdown
        for entry in shown["per_class"].values():
            assert Image.open(out / entry["file"]).size == (320 + 2 + 320, 18 + 240)
        for link in (shown["composite"], *shown["meshes"].values()):
            width, height = Image.open(out / link).size
            assert width == 320 and height > 18 + 240
    # --eval-2d: both methods' relevancy at the held-out view, scored as computed here from the saved maps.
    for method in ("nerf", "splat"):
        part = on_disk["eval_2d"][method]
        assert part["views"] == ["frame_00008"]  # nerfstudio's eval split of 10 views
        expected = independent_2d(out / "scene", out / f"relevancy2d_{method}.npz", part["views"], 0.6)
        assert sorted(part["per_class"]) == sorted(evaluated)
        for name, row in part["per_class"].items():
            assert row["iou_lerf"] == pytest.approx(expected[name]["iou"], nan_ok=True)
            assert row["ap"] == pytest.approx(expected[name]["ap"], nan_ok=True)
    assert markdown.count("2D relevancy at the 1 held-out views") == 2


def test_the_demos_volume_defaults_are_the_evaluators() -> None:
    from o3drf_eval.demo import cli as demo
    from o3drf_eval.metrics import volume

    assert (
        (demo.DemoArgs().pitch, demo.DemoArgs().radius) == (volume.DEFAULT_PITCH, volume.DEFAULT_RADIUS) == (0.01, 0.02)
    )


@pytest.mark.slow
def test_a_scoring_half_that_dies_says_how_to_finish(tmp_path):
    """The score half runs in a process of its own; when it ends without a report the command says so and how to
    finish from the saved segments (here its stage record lacks the run's config, so it raises a KeyError)."""
    from o3drf_eval.demo.cli import ScoringStopped, score_in_own_process

    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("{}")  # a previous run's report must not pass for this one's
    stage = {"timings": {}, "scene": "tabletop", "seed": 0, "device": "cpu", "steps": 1}
    with pytest.raises(ScoringStopped, match=r"exit code 1\b.*finish with o3drf-demo --score-only .*--out"):
        score_in_own_process(stage, out, tmp_path / "no_scene", DemoArgs(out=out), out)
    assert not (out / "report.json").exists()
