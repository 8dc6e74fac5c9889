"""A shortened o3drf-demo run writes a valid report (the README's main command, in miniature)."""

import json

from PIL import Image

from o3drf_eval.demo import DemoArgs, run


def test_short_demo_writes_a_valid_report(tmp_path):
    out = tmp_path / "demo"
    report = run(DemoArgs(out=out, steps=3, num_views=8, width=32, height=24, embedding_dim=16, num_rays=4096,
                          num_points=2000, device="cpu"))
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    labels = json.loads((out / "scene" / "labels.json").read_text())
    evaluated = {c["name"] for c in labels["classes"] if c["evaluate"]}
    per_class = on_disk["nerf"]["per_class"]
    assert set(per_class) == evaluated and len(evaluated) >= 8
    for score in per_class.values():
        assert 0.0 <= score["precision"] <= 1.0 and 0.0 <= score["recall"] <= 1.0 and 0.0 <= score["f1"] <= 1.0
    assert abs(on_disk["nerf"]["mean_f1"] - sum(s["f1"] for s in per_class.values()) / len(per_class)) < 1e-9
    assert {"scene", "train", "load", "query_mesh_score", "relevancy_maps"} <= set(on_disk["timings"])
    assert "| **mean** |" in (out / "report.md").read_text()
    assert len(on_disk["relevancy_maps"]) == 3
    for png in on_disk["relevancy_maps"]:
        assert Image.open(png).size == (32, 24)
