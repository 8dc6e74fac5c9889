"""The benchmark scripts' CPU smoke modes, run in-process: they complete, write the JSON they promise, and what
they report agrees with facts known without them (which losses each model sums, the exact-span identity, the
DINO patch grid of a 64 x 48 image, a ratio worked by hand)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import ablation_ps_loss  # noqa: E402
import bake_query  # noqa: E402
import nerf_iteration  # noqa: E402
import preprocess_throughput  # noqa: E402
import render_speed  # noqa: E402

QUICK = ["--device", "cpu", "--repeats", "1", "--warmup", "0"]


def numbers(value):
    """Every int/float in a JSON document (bools are flags, not measurements)."""
    if isinstance(value, dict):
        for item in value.values():
            yield from numbers(item)
    elif isinstance(value, list):
        for item in value:
            yield from numbers(item)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield value


def load(path: Path, returned: dict) -> dict:
    written = json.loads(path.read_text())
    assert written == json.loads(json.dumps(returned))
    assert all(math.isfinite(x) for x in numbers(written))
    assert {"date", "commit", "device", "torch"} <= set(written["environment"])
    return written


def test_nerf_iteration_times_every_variant_with_its_losses(tmp_path):
    out = tmp_path / "nerf.json"
    result = load(out, nerf_iteration.main([*QUICK, "--out", str(out)]))
    variants = result["variants"]
    assert list(variants) == [v.name for v in nerf_iteration.VARIANTS]
    assert all(row["median_ms"] > 0 for row in variants.values())
    assert variants["nerfacto"]["ratio_to_nerfacto"] == 1.0
    nerfacto_losses = set(variants["nerfacto"]["losses"])
    assert {"rgb_loss", "interlevel_loss", "distortion_loss"} <= nerfacto_losses
    assert "language_loss" not in nerfacto_losses
    assert set(variants["o3drf (point-wise)"]["losses"]) == nerfacto_losses | {"language_loss", "dino_loss"}
    assert set(variants["o3drf (point-wise, no DINO)"]["losses"]) == nerfacto_losses | {"language_loss"}
    assert variants["o3drf (rendered loss)"]["language_loss"] == "rendered"
    assert variants["o3drf (point-wise)"]["parameters"] > variants["o3drf (point-wise, no DINO)"]["parameters"]


def test_preprocess_throughput_clip_and_dino(tmp_path):
    # SAM is left out: its ViT always encodes 1024 x 1024 (~25 s per call here); the script's own
    # `--device cpu` smoke runs it.
    out = tmp_path / "preprocess.json"
    result = load(out, preprocess_throughput.main([*QUICK, "--skip-sam", "--out", str(out)]))
    assert result["sam"] == [] and result["total_complete"] is False
    assert result["clip"][0]["masks"] == 4 and result["clip"][0]["median_ms"] > 0
    # 64 x 48 -> shorter side 64 -> 85 x 64 px -> 10 x 8 patches of 8 px, 384 channels.
    assert result["dino"]["grid"] == [8, 10, 384]
    expected_total = result["clip"][0]["median_ms"] + result["dino"]["median_ms"]
    assert result["total_s_per_image"] == pytest.approx(expected_total / 1e3)


def test_bake_query_variants_agree_with_the_reference(tmp_path):
    out = tmp_path / "bake.json"
    result = load(out, bake_query.main([*QUICK, "--out", str(out)]))
    names = [row["name"] for row in result["bake"]]
    assert len(names) == 7 and not any("error" in row for row in result["bake"])
    reference = result["bake"][0]
    assert reference["feature_max_abs"] == 0 and reference["relevancy_max_abs"] == 0
    assert all(row["dtype"] == "float16" for row in result["bake"])
    # float32 variants differ from the reference by chunking only: at most one fp16 rounding step.
    assert all(row["feature_max_abs"] <= 2**-11 for row in result["bake"] if not row["autocast_fp16"])
    query = {row["name"]: row for row in result["query"]}
    # The margin form is eq. 3 rewritten (sigmoid is monotonic): equal to the reference up to rounding.
    assert query["one fp16 matmul of 40 text differences, fp16 features"]["max_abs_vs_reference"] < 1e-3
    assert query["relevancy(), fp16 features (reference)"]["max_abs_vs_reference"] == 0


def test_render_speed_check_subspace_is_exact(tmp_path):
    out = tmp_path / "render.json"
    result = load(out, render_speed.main([*QUICK, "--check", "--out", str(out)]))
    rows = [row for row in result["rows"] if "error_10_queries" in row]
    modes = {row["mode"] for row in rows}
    assert {"subspace k=257", "subspace k=32 (bottleneck width 31)", "pca k=8", "pca k=32"} <= modes
    assert {row["channels"] for row in rows if row["mode"].startswith("subspace")} == {257, 32}
    for row in rows:
        if row["mode"].startswith(("subspace", "exact 512-d")) and "fp16" not in row["mode"]:
            # The exact-span identity: <U z, t> = <z, U^T t>, ||U z|| = ||z||.
            assert row["error_10_queries"]["max_abs_error"] < 1e-4, row["mode"]
            assert row["error_10_queries"]["iou_0.5"] == 1.0 and row["error_10_queries"]["iou_0.6"] == 1.0
    assert result["subspace_failures"] == []


def test_ablation_compares_two_runs_on_one_scene(tmp_path):
    out = tmp_path / "ablation.json"
    argv = ["--steps", "3", "--num-views", "4", "--width", "32", "--height", "24", "--num-rays", "4096",
            "--num-points", "2000", "--device", "cpu", "--work-dir", str(tmp_path / "runs"), "--out", str(out)]
    result = load(out, ablation_ps_loss.main(argv))
    assert result["runs"]["pointwise"]["nerf"]["language_loss"] == "pointwise"
    assert result["runs"]["rendered"]["nerf"]["language_loss"] == "rendered"
    assert (tmp_path / "runs/pointwise/scene").resolve() == (tmp_path / "runs/rendered/scene").resolve()
    classes = result["per_class_f1"]
    assert classes and all(0.0 <= f1 <= 1.0 for scores in classes.values() for f1 in scores.values())
    for loss in ("pointwise", "rendered"):
        mean = sum(scores[loss] for scores in classes.values()) / len(classes)
        assert result["mean_f1"][loss] == pytest.approx(mean)


def test_ablation_ratio_on_a_hand_made_report():
    def report(f1s):
        per_class = {name: {"precision": 1.0, "recall": 1.0, "f1": f1} for name, f1 in f1s.items()}
        return {"nerf": {"per_class": per_class, "mean_f1": sum(f1s.values()) / len(f1s)}}

    reports = {"pointwise": report({"mug": 0.8, "spoon": 0.4}), "rendered": report({"mug": 0.2, "spoon": 0.2})}
    comparison = ablation_ps_loss.compare(reports)
    assert comparison["per_class_f1"] == {"mug": {"pointwise": 0.8, "rendered": 0.2},
                                          "spoon": {"pointwise": 0.4, "rendered": 0.2}}  # fmt: skip
    assert comparison["ratio_pointwise_over_rendered"] == pytest.approx(0.6 / 0.2)
    reports["rendered"] = report({"mug": 0.0, "spoon": 0.0})
    assert ablation_ps_loss.compare(reports)["ratio_pointwise_over_rendered"] is None


def test_points_file_round_trip_keeps_the_grid_precision_and_the_cameras(tmp_path):
    from _segmented_points import MAX_BYTES, ClassPoints, read_points_file, write_points_file

    rng = np.random.default_rng(0)
    cameras = np.array([[0.0, 0.0, 3.0], [2.0, -1.0, 3.0]])
    nerf_points = rng.uniform(-1.0, 1.0, size=(500, 3))
    centres = rng.uniform(-0.5, 0.5, size=(40, 3))
    samples = rng.uniform(-0.6, 0.6, size=(300, 3))
    methods = {
        "nerf": {"mug": ClassPoints(nerf_points, nerf_points, cameras[rng.integers(0, 2, 500)]),
                 "spoon": ClassPoints(np.zeros((3, 3)), None, None)},
        "splat": {"mug": ClassPoints(centres, samples, cameras[np.arange(300) % 2]),
                  "spoon": ClassPoints(np.zeros((0, 3)), None, None)},
    }  # fmt: skip
    path = tmp_path / "points.npz"
    size = write_points_file(path, cameras, methods, {"scene": "s"})
    assert size == path.stat().st_size <= MAX_BYTES
    header, restored = read_points_file(path)
    # The grid spans every point and camera in 65535 steps per axis.
    every = np.concatenate([cameras, nerf_points, centres, samples, np.zeros((1, 3))])
    low, high = every.min(axis=0), every.max(axis=0)
    assert np.allclose(header["low"], low) and header["scene"] == "s"
    half_step = (high - low) / 65535 / 2
    assert np.allclose(header["max_coordinate_error"], half_step)
    for method, classes in methods.items():
        for name, found in classes.items():
            back = restored[method][name]
            assert np.all(np.abs(back.points - found.points) <= half_step * 1.01 + 1e-12)
            if found.mesh_points is None:
                assert back.mesh_points is None and back.mesh_view_points is None
            else:
                assert np.all(np.abs(back.mesh_points - found.mesh_points) <= half_step * 1.01)
                assert np.array_equal(back.mesh_view_points, found.mesh_view_points)  # an exact camera index


def test_points_file_refuses_view_points_that_are_no_camera(tmp_path):
    from _segmented_points import ClassPoints, write_points_file

    found = ClassPoints(np.zeros((2, 3)), np.zeros((2, 3)), np.full((2, 3), 0.5))
    with pytest.raises(ValueError, match="from every camera"):
        write_points_file(tmp_path / "p.npz", np.zeros((1, 3)), {"nerf": {"mug": found}}, {})


def test_gpu_e2e_runs_both_initialisations_and_scores_their_points_on_the_cpu(tmp_path):
    import gpu_e2e

    from o3drf_eval.synthetic.dataset import generate_scene

    scene = generate_scene(tmp_path / "scene", seed=1, num_views=8, width=32, height=24)
    run_json, score_json, points = tmp_path / "run.json", tmp_path / "score.json", tmp_path / "points.npz"
    argv = ["--scene", str(scene), "--work", str(tmp_path / "runs"), "--device", "cpu", "--nerf-steps", "2",
            "--splat-steps", "1", "--num-gaussians", "200", "--init", "surface", "density", "--init-max-rays", "4096",
            "--num-rays", "2048", "--num-points", "1000", "--embedding-dim", "16", "--repeats", "1",
            "--points-out", str(points), "--out", str(run_json)]  # fmt: skip
    result = load(run_json, gpu_e2e.main(argv))
    methods = ("nerf", "splat_surface", "splat_density")
    assert all(m in result for m in methods) and result["points_file_bytes"] == points.stat().st_size
    for method in methods:
        pool = result[method]["pool"]
        for counts in result[method]["per_class"].values():
            assert counts["kept"] <= min(counts["selected"], 1000) and counts["selected"] <= pool
    assert result["splat_surface"]["pool"] <= 200 and result["splat_surface"]["timings"]["num_gaussians"] == 200
    # The tiny NeRF's meshes span the whole scene: a coarse grid keeps the scoring to seconds.
    scored = load(score_json, gpu_e2e.main(["--scene", str(scene), "--score", str(points), "--pitch", "2",
                                            "--radius", "4", "--out", str(score_json)]))  # fmt: skip
    assert list(scored["methods"]) == list(methods)
    for method in methods:
        per_class = scored["methods"][method]["per_class"]
        assert set(per_class) == set(result[method]["per_class"])
        assert all(0.0 <= s["f1"] <= 1.0 for s in per_class.values())
        assert scored["methods"][method]["mean_f1"] == pytest.approx(np.mean([s["f1"] for s in per_class.values()]))
        for name, s in per_class.items():
            assert s["points"] == result[method]["per_class"][name]["kept"]
