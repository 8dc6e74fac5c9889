"""The pure-torch reference rasterizer against gsplat 1.4.0 ``rasterization(..., packed=False)`` on random scenes.

GPU (compares, needs CUDA and gsplat; prints a table, ``--out`` writes JSON):

    python -m benchmarks.raster_vs_gsplat --out raster_vs_gsplat.json

CPU (reference only, invariants of a tiny scene; exits 1 when one fails):

    python -m benchmarks.raster_vs_gsplat --device cpu --check

Both renderers get identical inputs (OpenCV world-to-camera viewmats, pinhole Ks) and gsplat's defaults, spelled
out in ``GSPLAT_SETTINGS``. Differences are reported relative to the largest gsplat value: float32 rounding and
the kernel's fast ``__expf`` leave about 1e-6; a Gaussian whose alpha sits on the 1/255 threshold (or whose
transmittance step sits on 1e-4) on one side in one renderer and on the other side in the other flips a pixel by
up to about ``1/255 * |colour|``, which shows as a rare larger maximum, hence the share of pixels above 1e-4 too.
On the small scene it also compares the gradients of a fixed random linear loss (reference autograd against
gsplat's backward kernels).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from o3drf_nerfstudio.atomic import write_text_atomic
from o3drf_splat.reference_rasterizer import rasterize_reference

GSPLAT_SETTINGS = {
    "near_plane": 0.01,
    "far_plane": 1e10,
    "eps2d": 0.3,
    "radius_clip": 0.0,
    "rasterize_mode": "classic",
    "sh_degree": None,
    "packed": False,
    "tile_size": 16,
}
PIXEL_TOLERANCE = 1e-4
"""Relative difference above which a pixel counts as differing (threshold flips, not rounding)."""


@dataclass
class Scene:
    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    features: torch.Tensor  # [N, 512], unit rows like CLIP embeddings
    rgb: torch.Tensor  # [N, 3] in [0, 1]
    viewmats: torch.Tensor
    Ks: torch.Tensor
    width: int
    height: int


def random_scene(n: int, width: int, height: int, cameras: int, seed: int, device: str) -> Scene:
    """Gaussians filling a frustum (depth 2..10) plus a margin off-image and behind the camera, to exercise culling.

    Footprints range from sub-pixel to tens of pixels; the first camera is the identity, others are rotated and
    translated.
    """
    generator = torch.Generator(device="cpu").manual_seed(seed)
    focal = 0.8 * width
    depth = torch.empty(n).uniform_(-1.0, 10.0, generator=generator)  # ~1/11 of them behind the near plane
    half_extent = torch.tensor([0.75 * width / focal, 0.75 * height / focal])  # 1.5x the image, some off-image
    xy = (torch.rand(n, 2, generator=generator) * 2 - 1) * half_extent * depth.abs().clamp(min=1.0)[:, None]
    means = torch.cat([xy, depth[:, None]], dim=1)
    scales = torch.exp(torch.empty(n, 3).uniform_(-5.0, -2.0, generator=generator))
    viewmats = [torch.eye(4)]
    for cam in range(1, cameras):
        angle = 0.15 * cam
        pose = torch.eye(4)
        pose[:3, :3] = torch.tensor(
            [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]]
        )
        pose[:3, 3] = torch.tensor([-0.3 * cam, 0.1 * cam, 0.2 * cam])
        viewmats.append(pose)
    K = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    to = {"device": device}
    return Scene(
        means=means.to(**to),
        quats=torch.randn(n, 4, generator=generator).to(**to),
        scales=scales.to(**to),
        opacities=torch.sigmoid(torch.randn(n, generator=generator) * 2).to(**to),
        features=F.normalize(torch.randn(n, 512, generator=generator), dim=-1).to(**to),
        rgb=torch.rand(n, 3, generator=generator).to(**to),
        viewmats=torch.stack(viewmats).to(**to),
        Ks=K.expand(cameras, 3, 3).contiguous().to(**to),
        width=width,
        height=height,
    )


def positional(scene: Scene, colors: torch.Tensor) -> tuple:
    """The arguments that gsplat's ``rasterization`` and ``rasterize_reference`` both take first, in their order."""
    return (
        scene.means,
        scene.quats,
        scene.scales,
        scene.opacities,
        colors,
        scene.viewmats,
        scene.Ks,
        scene.width,
        scene.height,
    )


def render_reference(scene: Scene, colors: torch.Tensor, backgrounds: torch.Tensor | None):
    return rasterize_reference(
        *positional(scene, colors),
        near_plane=GSPLAT_SETTINGS["near_plane"],
        far_plane=GSPLAT_SETTINGS["far_plane"],
        backgrounds=backgrounds,
        eps2d=GSPLAT_SETTINGS["eps2d"],
        tile_size=GSPLAT_SETTINGS["tile_size"],
    )


def render_gsplat(scene: Scene, colors: torch.Tensor, backgrounds: torch.Tensor | None):
    from gsplat import rasterization

    return rasterization(
        *positional(scene, colors),
        backgrounds=backgrounds,
        **GSPLAT_SETTINGS,
    )


def timed(fn) -> tuple[object, float]:
    torch.cuda.synchronize()
    start = time.perf_counter()
    result = fn()
    torch.cuda.synchronize()
    return result, time.perf_counter() - start


def difference(reference: torch.Tensor, gsplat: torch.Tensor) -> dict[str, float]:
    scale = gsplat.abs().max().item()
    absolute = (reference - gsplat).abs()
    per_pixel = absolute.amax(dim=-1) / max(scale, 1e-30)
    return {
        "max_abs": absolute.max().item(),
        "max_rel": absolute.max().item() / max(scale, 1e-30),
        "mean_abs": absolute.mean().item(),
        "pixels_over_tol": per_pixel.gt(PIXEL_TOLERANCE).float().mean().item(),
        "gsplat_max": scale,
    }


def compare(name: str, scene: Scene, with_gradients: bool) -> dict:
    generator = torch.Generator(device=scene.means.device).manual_seed(3)
    background = torch.rand(scene.viewmats.shape[0], 3, device=scene.means.device, generator=generator)
    result: dict = {"scene": name, "n": scene.means.shape[0], "width": scene.width, "height": scene.height}
    result["cameras"] = scene.viewmats.shape[0]
    for label, colors, backgrounds in (("rgb3_bg", scene.rgb, background), ("feat512", scene.features, None)):
        render_gsplat(scene, colors, backgrounds)  # warm-up (kernel selection, caching allocator)
        (g_colors, g_alphas, g_meta), g_seconds = timed(functools.partial(render_gsplat, scene, colors, backgrounds))
        (r_colors, r_alphas, r_meta), r_seconds = timed(functools.partial(render_reference, scene, colors, backgrounds))
        visible_g, visible_r = g_meta["radii"] > 0, r_meta["radii"] > 0
        both = visible_g & visible_r
        result[label] = {
            "colors": difference(r_colors, g_colors),
            "alphas": difference(r_alphas, g_alphas),
            "radii_mismatches": int((g_meta["radii"] != r_meta["radii"]).sum()),
            "visible": int(visible_g.sum()),
            "means2d_max_abs": (g_meta["means2d"] - r_meta["means2d"])[both].abs().max().item(),
            "conics_max_rel": (
                ((g_meta["conics"] - r_meta["conics"]).abs() / g_meta["conics"].abs().amax(-1, keepdim=True))[both]
                .max()
                .item()
            ),
            "gsplat_seconds": g_seconds,
            "reference_seconds": r_seconds,
        }
        del g_colors, r_colors
        torch.cuda.empty_cache()
    if with_gradients:
        result["gradients_rgb3"] = compare_gradients(scene, scene.rgb)
    return result


def compare_gradients(scene: Scene, colors: torch.Tensor) -> dict[str, dict[str, float]]:
    """Autograd through the reference against gsplat's hand-written backward, for a fixed random linear loss."""
    generator = torch.Generator(device=scene.means.device).manual_seed(7)
    shape = (scene.viewmats.shape[0], scene.height, scene.width)
    colour_weights = torch.randn(*shape, colors.shape[1], device=scene.means.device, generator=generator)
    alpha_weights = torch.randn(*shape, 1, device=scene.means.device, generator=generator)
    names = ("means", "quats", "scales", "opacities")

    def gradients(render) -> list[torch.Tensor]:
        leaves = [getattr(scene, name).clone().requires_grad_(True) for name in names]
        leaf_colors = colors.clone().requires_grad_(True)
        rendered, alphas, _ = render(
            dataclasses.replace(scene, **dict(zip(names, leaves, strict=True))), leaf_colors, None
        )
        loss = (rendered * colour_weights).sum() + (alphas * alpha_weights).sum()
        return list(torch.autograd.grad(loss, [*leaves, leaf_colors]))

    result = {}
    for name, g_grad, r_grad in zip(
        (*names, "colors"), gradients(render_gsplat), gradients(render_reference), strict=True
    ):
        result[name] = {
            "max_rel": ((r_grad - g_grad).abs().max() / g_grad.abs().max().clamp(min=1e-30)).item(),
            "l2_rel": ((r_grad - g_grad).norm() / g_grad.norm().clamp(min=1e-30)).item(),
        }
    return result


def print_comparison(results: list[dict]) -> None:
    header = (
        f"{'scene':<22}{'channels':<10}{'colour max rel':>15}{'alpha max abs':>15}{'px > 1e-4':>11}"
        f"{'radii diff':>11}{'gsplat s':>10}{'ref s':>9}"
    )
    print(header)
    print("-" * len(header))
    for result in results:
        scene = f"{result['n']} @ {result['width']}x{result['height']} x{result['cameras']}"
        for label in ("rgb3_bg", "feat512"):
            row = result[label]
            print(
                f"{scene:<22}{label:<10}{row['colors']['max_rel']:>15.2e}{row['alphas']['max_abs']:>15.2e}"
                f"{row['colors']['pixels_over_tol']:>11.2e}{row['radii_mismatches']:>11d}"
                f"{row['gsplat_seconds']:>10.4f}{row['reference_seconds']:>9.3f}"
            )
    for result in results:
        if "gradients_rgb3" in result:
            size = f"{result['n']} @ {result['width']}x{result['height']}"
            print(f"\ngradients, {size}, rgb: reference autograd vs gsplat's backward")
            for name, row in result["gradients_rgb3"].items():
                print(f"  d/d{name:<10} max rel {row['max_rel']:.2e}   l2 rel {row['l2_rel']:.2e}")


def invariant_checks(device: str) -> list[tuple[str, float, float]]:
    """(name, observed error, tolerance) for invariants of the reference that need no gsplat."""
    scene = random_scene(300, 48, 40, cameras=2, seed=0, device=device)
    colors = scene.features[:, :8].contiguous()
    base_colors, base_alphas, _ = render_reference(scene, colors, None)
    checks = []

    outside = torch.maximum(-base_alphas.min(), base_alphas.max() - (1 - 1e-4)).clamp(min=0)
    checks.append(("alpha within [0, 1 - 1e-4]", abs(float(outside)), 0.0))
    checks.append(("scene covers pixels: 0.9 - max alpha", float((0.9 - base_alphas.max()).clamp(min=0)), 0.0))

    constant = torch.full((scene.means.shape[0], 3), 0.7, device=device)
    background = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], device=device)
    flat, flat_alphas, _ = render_reference(scene, constant, background)
    expected = 0.7 * flat_alphas + background[:, None, None, :] * (1 - flat_alphas)
    checks.append(("constant colour c: c alpha + (1 - alpha) bg", float((flat - expected).abs().max()), 1e-6))

    permutation = torch.randperm(scene.means.shape[0], generator=torch.Generator().manual_seed(1)).to(device)
    permuted = dataclasses.replace(
        scene,
        means=scene.means[permutation],
        quats=scene.quats[permutation],
        scales=scene.scales[permutation],
        opacities=scene.opacities[permutation],
    )
    perm_colors, _, _ = render_reference(permuted, colors[permutation], None)
    checks.append(("input order does not matter", float((perm_colors - base_colors).abs().max()), 1e-6))

    subset, _, _ = render_reference(scene, colors[:, 2:5].contiguous(), None)
    checks.append(("channels are independent", float((subset - base_colors[..., 2:5]).abs().max()), 1e-6))

    chunked, _, _ = rasterize_reference(*positional(scene, colors), chunk_elements=100)
    checks.append(("chunk size does not matter", float((chunked - base_colors).abs().max()), 1e-6))
    return checks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda (compare with gsplat) or cpu (needs --check)")
    parser.add_argument("--check", action="store_true", help="only check the reference's invariants on a tiny scene")
    parser.add_argument("--skip-large", action="store_true", help="skip the 100k-Gaussian 640x480 scene")
    parser.add_argument("--out", help="write the results as JSON to this path")
    args = parser.parse_args()

    if args.check:
        checks = invariant_checks(args.device)
        width = max(len(name) for name, _, _ in checks)
        failed = [name for name, error, tolerance in checks if error > tolerance]
        for name, error, tolerance in checks:
            verdict = "ok" if error <= tolerance else "FAIL"
            print(f"{name:<{width}}  error {error:.2e}  tolerance {tolerance:.0e}  {verdict}")
        if args.out:
            payload = {
                "device": args.device,
                "checks": [dict(zip(("name", "error", "tolerance"), c, strict=True)) for c in checks],
            }
            write_text_atomic(args.out, json.dumps(payload, indent=2))
        return 1 if failed else 0

    if args.device != "cuda" or not torch.cuda.is_available():
        parser.error("comparing with gsplat needs --device cuda on a machine with CUDA (or use --device cpu --check)")
    scenes = [("2k @ 160x120, 2 cameras", random_scene(2000, 160, 120, cameras=2, seed=0, device="cuda"))]
    if not args.skip_large:
        scenes.append(("100k @ 640x480", random_scene(100_000, 640, 480, cameras=1, seed=1, device="cuda")))
    import gsplat

    results = [compare(name, scene, with_gradients=scene.means.shape[0] <= 10_000) for name, scene in scenes]
    print_comparison(results)
    if args.out:
        payload = {
            "gpu": torch.cuda.get_device_name(0),
            "torch": torch.__version__,
            "gsplat": gsplat.__version__,
            "settings": GSPLAT_SETTINGS,
            "pixel_tolerance": PIXEL_TOLERANCE,
            "results": results,
        }
        write_text_atomic(args.out, json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
