"""End to end on the GPU: o3drf-nerf then o3drf-splat on the synthetic scene, and the trained splat's timings.

The scene is generated beforehand (``o3drf-synth``: it needs embree, which the GPU machine lacks) and passed
with ``--scene``. Reports the NeRF's and the splat's training time, the bake time and count of Gaussians, the
3D query over the centres, and relevancy render times through gsplat for each feature mode (one and ten
queries) against the RGB render of the same model, all in this one run. Meshing is skipped (no open3d there).

    python benchmarks/gpu_e2e.py --scene data/synthetic --out result.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from benchmarks._timing import environment, time_call, write_json


def train_nerf(scene: Path, out: Path, steps: int, bottleneck: int) -> Path:
    from o3drf_nerfstudio.training import synthetic_config, train

    config = synthetic_config(scene, out, steps=steps, device="cuda", small=False, embedding_dim=512)
    config.pipeline.model.implementation = "torch"
    config.pipeline.model.language_bottleneck_dim = bottleneck
    return train(config)


def train_splat(nerf_config: Path, out: Path, steps: int, num_gaussians: int) -> Path:
    from o3drf_splat.training import splat_config_from_nerf, train_splat as run

    return run(splat_config_from_nerf(nerf_config, out, steps, num_gaussians, init_max_rays=1 << 23, device="cuda"))


def splat_timings(splat_config: Path, classes: list[str], repeats: int) -> dict:
    from o3drf_eval.export import LoadedScene

    scene = LoadedScene.load(splat_config)
    model = scene.model
    camera = scene.pipeline.datamanager.train_dataset.cameras[0:1].to(model.device)
    result = {"num_gaussians": int(model.means.shape[0])}

    def rgb():
        model.set_queries([])
        with torch.no_grad():
            model.get_outputs_for_camera(camera)

    result["rgb_ms"] = time_call(rgb, "cuda", repeats=repeats).median_ms
    for mode in ("exact", "subspace", "pca"):
        model.set_feature_render_mode(mode)
        result[f"{mode}_channels"] = int(model.render_channels().shape[1])
        for count in (1, 10):
            queries = (classes * 10)[:count]

            def render():
                model.set_queries(queries)
                with torch.no_grad():
                    model.get_outputs_for_camera(camera)

            result[f"{mode}_{count}q_ms"] = time_call(render, "cuda", repeats=repeats).median_ms
    start = time.perf_counter()
    segmented = scene.segment_many(classes, mesh=False)
    result["query_3d_ms"] = (time.perf_counter() - start) * 1e3
    result["query_3d_points"] = {q: int(len(s.points)) for q, s in segmented.items()}
    return result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, required=True)
    parser.add_argument("--work", type=Path, default=Path("/tmp/o3drf_e2e"))
    parser.add_argument("--nerf-steps", type=int, default=3000)
    parser.add_argument("--splat-steps", type=int, default=2000)
    parser.add_argument("--num-gaussians", type=int, default=300_000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--bottleneck", type=int, default=31,
                        help="language_bottleneck_dim of the NeRF (31: the exact subspace is 32-d, one gsplat pass)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    classes = [c["name"] for c in json.loads((args.scene / "labels.json").read_text())["classes"] if c["evaluate"]]
    result = {"environment": environment(torch.device("cuda")), "args": {k: str(v) for k, v in vars(args).items()}}
    start = time.perf_counter()
    nerf_config = train_nerf(args.scene, args.work / "nerf", args.nerf_steps, args.bottleneck)
    result["nerf_train_s"] = time.perf_counter() - start
    start = time.perf_counter()
    splat_config = train_splat(nerf_config, args.work / "splat", args.splat_steps, args.num_gaussians)
    result["splat_train_s"] = time.perf_counter() - start
    result["splat"] = splat_timings(splat_config, classes, args.repeats)
    result["configs"] = {"nerf": str(nerf_config), "splat": str(splat_config)}
    print(json.dumps(result, indent=2))
    if args.out is not None:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
