"""Relevancy-map render time and error of each feature mode against stock 512-d gsplat (issue 5).

    python benchmarks/render_speed.py --out render_speed.json                       # GPU: 1M Gaussians, gsplat
    python benchmarks/render_speed.py --load-config outputs/.../config.yml --out r.json   # also a trained scene
    python benchmarks/render_speed.py --device cpu --check --out smoke.json          # CPU: reference rasterizer

Modes are o3drf-splat's ``feature_render_mode``s, rendered and scored through its own ``rasterize`` and
``feature_relevancy`` (gsplat's ``rasterization`` with gsplat's defaults on CUDA, the reference rasterizer on the
CPU), each timed from rendering to the ``[Q, H, W]`` relevancy maps, for 1 query and for 10 at once:

- ``exact``: the 512-d features in float32 through ``rasterization`` (``channel_chunk`` 32: 16 passes),
  normalised, then ``relevancy``. Its maps are the reference every other mode is scored against. ``exact, fp16
  storage`` renders them rounded to fp16, as o3drf-splat stores them (the model converts its stored channels to
  float32 once, not per frame, so only the error differs).
- ``subspace``: the coefficients of the features in the exact span of the field's final linear layer
  (``exact_span_basis``; width 256 gives k = 257, i.e. 9 passes) and, as a bottleneck variant, of a field whose
  final layer reads 31 hidden units (k = 32, one pass); ``relevancy_from_coefficients`` on the rendered ``z``.
- ``pca``: the top-k uncentred principal directions of the features (``pca_basis``), k in {8, 16, 24, 32}, fp32
  coefficients, and k = 32 with its coefficients rounded to fp16.
- ``rgb``: a 3-channel render, the floor; ``stock 512-d, render only``: the baseline of gpu/README.md.

Scene (a): 1M random Gaussians drawn as ``/work/shared/gpu/bench_gsplat_baseline.py`` draws them (identity
camera, f = 0.8 W, centres uniform in [-2.5, 2.5] x [-1.5, 1.5] x [2, 6], log-scales U(-5.5, -3.9), opacities
U(0.1, 0.9)). Their features are SYNTHETIC, not from a ``LanguageField``: a random field (checked: its outputs
have cosine 0.977 to 1.0 with their mean for hash tables drawn in +-1e-3 to +-1) would make relevancy flat and its
thresholded masks meaningless. Instead each Gaussian belongs to one of 24 objects (the Voronoi cell of 24 random
anchors, so objects are spatially coherent) and its feature is ``normalize(W h + b)`` as the field's last layer
makes it: ``W`` a random ``[512, width]`` matrix with orthonormal columns, ``b`` a shared dominant direction
(norm 1.2: features of different objects have cosine ~0.6, roughly as CLIP image embeddings do), ``h`` the
object's random code plus per-Gaussian noise (norm 0.2: cosine ~0.98 inside an object). Query texts are
``normalize(f + noise)`` around the features of random Gaussians, canonical phrases ``normalize(mean f + noise)``.
The exact span is exact by construction; PCA errors on these features are only indicative: ``--load-config``
scores every mode on a trained o3drf-splat scene too (its baked features ``baked_language`` are the reference,
its ``language_head`` ``[W | b]`` gives the exact span; first training camera, at its resolution).

Errors: max abs relevancy difference to ``exact`` over all pixels (and queries), and the IoU of the masks
thresholded at 0.5 and 0.6 (worst query). A 1-query map is the first row of the 10-query map (a query's relevancy
does not depend on the others), so its errors are those of query 0. ``--check`` exits 1 unless the subspace modes of
the random scene match ``exact`` to 1e-4 (they are exact up to float32 rounding).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import torch
import torch.nn.functional as F
from _timing import base_parser, environment, print_table, repeats_and_warmup, resolve_device, time_call, write_json

from o3drf_splat.feature_subspace import exact_span_basis, explained_energy, pca_basis, project
from o3drf_splat.language_features import feature_relevancy
from o3drf_splat.rasterizer import rasterize, resolve_backend, world_to_camera_opencv

EMBEDDING_DIM = 512
NUM_QUERIES, NUM_CANONICAL = 10, 4
NUM_OBJECTS = 24
FIELD_WIDTH, BOTTLENECK_WIDTH = 256, 31
SHARED_DIRECTION_NORM, POINT_NOISE_NORM, TEXT_NOISE_NORM = 1.2, 0.2, 0.8
PCA_RANKS = (8, 16, 24, 32)
THRESHOLDS = (0.5, 0.6)
CHANNEL_CHUNK = 32
SUBSPACE_TOLERANCE = 1e-4
TARGETS = {"speedup_vs_stock_1_query": 10.0, "max_abs_error": 0.01, "iou": 0.99, "ten_over_one_query": 1.5}
GPU_SCENE = {"num_gaussians": 1_000_000, "resolutions": ((640, 480), (1280, 720))}
CPU_SCENE = {"num_gaussians": 3000, "resolutions": ((64, 48), (96, 54))}


@dataclass
class Gaussians:
    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    rgb: torch.Tensor


@dataclass
class Camera:
    viewmats: torch.Tensor  # [1, 4, 4] world-to-camera, OpenCV axes
    Ks: torch.Tensor  # [1, 3, 3]
    width: int
    height: int


@dataclass
class FeatureSet:
    """The features of one scene at full precision, with the texts that query them."""

    name: str
    features: torch.Tensor  # [N, D] float32
    positives: torch.Tensor  # [Q, D]
    negatives: torch.Tensor  # [C, D]
    span: Optional[tuple[torch.Tensor, torch.Tensor]] = None  # (weight [D, h], bias [D]) of the last layer


@dataclass
class Mode:
    name: str
    kind: str  # o3drf-splat's feature_render_mode: exact, subspace or pca
    feature_set: FeatureSet
    colors: torch.Tensor  # what is rendered: features or coefficients, [N, c] float32
    basis: Optional[torch.Tensor] = None  # [D, k]; None renders the features themselves
    reference: bool = False  # the maps every mode of this feature set is scored against

    @property
    def channels(self) -> int:
        return int(self.colors.shape[1])


def random_gaussians(n: int, seed: int, device: torch.device) -> Gaussians:
    generator = torch.Generator(device=device).manual_seed(seed)
    means = torch.empty(n, 3, device=device)
    means[:, 0].uniform_(-2.5, 2.5, generator=generator)
    means[:, 1].uniform_(-1.5, 1.5, generator=generator)
    means[:, 2].uniform_(2.0, 6.0, generator=generator)
    quats = F.normalize(torch.randn(n, 4, device=device, generator=generator), dim=-1)
    scales = torch.exp(torch.empty(n, 3, device=device).uniform_(-5.5, -3.9, generator=generator))
    opacities = torch.empty(n, device=device).uniform_(0.1, 0.9, generator=generator)
    rgb = torch.rand(n, 3, device=device, generator=generator)
    return Gaussians(means, quats, scales, opacities, rgb)


def pinhole_camera(width: int, height: int, device: torch.device) -> Camera:
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]], device=device)
    return Camera(torch.eye(4, device=device)[None], K[None], width, height)


def object_ids(means: torch.Tensor, seed: int) -> torch.Tensor:
    """Index of the nearest of ``NUM_OBJECTS`` random anchors in the Gaussians' bounding box."""
    generator = torch.Generator().manual_seed(seed)
    low, high = means.amin(0).cpu(), means.amax(0).cpu()
    anchors = (low + torch.rand(NUM_OBJECTS, 3, generator=generator) * (high - low)).to(means.device)
    return torch.cat([torch.cdist(chunk, anchors).argmin(-1) for chunk in means.split(1 << 18)])


def synthetic_features(objects: torch.Tensor, width: int, seed: int, name: str) -> FeatureSet:
    """``normalize(W h + b)`` per Gaussian (see the module docstring), float32."""
    device = objects.device
    generator = torch.Generator().manual_seed(seed)
    weight = torch.linalg.qr(torch.randn(EMBEDDING_DIM, width, generator=generator)).Q
    bias = SHARED_DIRECTION_NORM * F.normalize(torch.randn(EMBEDDING_DIM, generator=generator), dim=0)
    codes = F.normalize(torch.randn(NUM_OBJECTS, width, generator=generator), dim=-1).to(device)
    weight, bias = weight.to(device), bias.to(device)
    noise_generator = torch.Generator(device=device).manual_seed(seed + 1)
    chunks = []
    for ids in objects.split(1 << 18):
        noise = torch.randn(ids.shape[0], width, device=device, generator=noise_generator)
        hidden = codes[ids] + POINT_NOISE_NORM * noise / math.sqrt(width)
        chunks.append(F.normalize(hidden @ weight.T + bias, dim=-1))
    features = torch.cat(chunks)
    positives, negatives = query_texts(features, seed + 2)
    return FeatureSet(name, features, positives, negatives, span=(weight, bias))


def query_texts(features: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Queries near the features of random Gaussians; canonical phrases near the mean feature."""
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randint(0, features.shape[0], (NUM_QUERIES,), generator=generator).to(features.device)
    noise = TEXT_NOISE_NORM * torch.randn(NUM_QUERIES + NUM_CANONICAL, features.shape[1], generator=generator)
    noise = (noise / math.sqrt(features.shape[1])).to(features.device)
    mean = features.float().mean(0, keepdim=True)
    positives = F.normalize(features[rows].float() + noise[:NUM_QUERIES], dim=-1)
    negatives = F.normalize(mean + noise[NUM_QUERIES:], dim=-1)
    return positives, negatives


def make_renderer(device: torch.device) -> Callable:
    """``(gaussians, colors, camera) -> [1, H, W, c]`` through o3drf-splat's own ``rasterize``: gsplat's
    ``rasterization`` on CUDA, the reference rasterizer on the CPU."""
    backend = resolve_backend("auto", device)

    def render(g: Gaussians, colors: torch.Tensor, cam: Camera) -> torch.Tensor:
        return rasterize(backend, g.means, g.quats, g.scales, g.opacities, colors, cam.viewmats, cam.Ks, cam.width,
                         cam.height, channel_chunk=CHANNEL_CHUNK)[0]  # fmt: skip

    return render


def relevancy_maps(render: Callable, g: Gaussians, mode: Mode, cam: Camera, num_queries: int) -> torch.Tensor:
    """``[Q, H, W]`` from one render of the mode's channels, as o3drf-splat's viewer output computes them."""
    rendered = render(g, mode.colors, cam)[0]
    basis = mode.basis if mode.basis is not None else rendered.new_zeros((rendered.shape[-1], 0))
    return feature_relevancy(mode.kind, rendered, basis, mode.feature_set.positives[:num_queries],
                             mode.feature_set.negatives)  # fmt: skip


def build_modes(feature_sets: List[FeatureSet]) -> List[Mode]:
    modes: List[Mode] = []
    for feature_set in feature_sets:
        features = feature_set.features
        exact = f"exact {features.shape[1]}-d"
        modes.append(Mode(f"{exact}{_suffix(feature_set)}", "exact", feature_set, features.float(), reference=True))
        if feature_set is feature_sets[0]:
            modes.append(Mode(f"{exact}, fp16 storage", "exact", feature_set, features.half().float()))
        if feature_set.span is not None:
            basis = exact_span_basis(*feature_set.span)
            modes.append(Mode(f"subspace k={basis.shape[1]}{_suffix(feature_set)}", "subspace", feature_set,
                              project(features, basis), basis))  # fmt: skip
        if feature_set is feature_sets[0]:
            for k in PCA_RANKS:
                basis = pca_basis(features, k)
                modes.append(Mode(f"pca k={k}", "pca", feature_set, project(features, basis), basis))
            modes.append(Mode(f"pca k={PCA_RANKS[-1]}, fp16 coefficients", "pca", feature_set,
                              modes[-1].colors.half().float(), modes[-1].basis))  # fmt: skip
    return modes


def _suffix(feature_set: FeatureSet) -> str:
    return "" if feature_set.name == "main" else f" ({feature_set.name})"


def score(maps: torch.Tensor, exact: torch.Tensor) -> Dict[str, float]:
    """Max abs difference and worst-query IoU per threshold (an empty union counts as IoU 1)."""
    result = {"max_abs_error": (maps - exact).abs().max().item()}
    for threshold in THRESHOLDS:
        mine, theirs = (maps > threshold).flatten(1), (exact > threshold).flatten(1)
        union = (mine | theirs).sum(-1)
        iou = torch.where(union > 0, (mine & theirs).sum(-1) / union.clamp(min=1), torch.ones_like(union).float())
        result[f"iou_{threshold}"] = iou.min().item()
        result[f"exact_mask_share_{threshold}"] = theirs.float().mean().item()
    return result


def benchmark_scene(
    label: str, g: Gaussians, feature_sets: List[FeatureSet], cameras: List[Camera], device, repeats, warmup
) -> List[Dict[str, Any]]:
    render = make_renderer(device)
    modes = build_modes(feature_sets)
    rows: List[Dict[str, Any]] = []
    for cam in cameras:
        resolution = f"{cam.width}x{cam.height}"
        print(f"{label} {resolution}: {len(modes)} modes", flush=True)
        floor = time_call(lambda: render(g, g.rgb, cam), device, repeats, warmup)
        stock = time_call(lambda: render(g, modes[0].colors, cam), device, repeats, warmup)
        rows.append({"scene": label, "resolution": resolution, "mode": "rgb (floor)", "channels": 3,
                     "ms_1_query": floor.median_ms})  # fmt: skip
        rows.append({"scene": label, "resolution": resolution, "mode": f"stock {modes[0].channels}-d, render only",
                     "channels": modes[0].channels, "ms_1_query": stock.median_ms})  # fmt: skip
        exact_maps = {m.feature_set.name: relevancy_maps(render, g, m, cam, NUM_QUERIES) for m in modes if m.reference}
        for mode in modes:
            one = time_call(lambda: relevancy_maps(render, g, mode, cam, 1), device, repeats, warmup)
            ten = time_call(lambda: relevancy_maps(render, g, mode, cam, NUM_QUERIES), device, repeats, warmup)
            maps = relevancy_maps(render, g, mode, cam, NUM_QUERIES)
            reference = exact_maps[mode.feature_set.name]
            row = {"scene": label, "resolution": resolution, "mode": mode.name, "channels": mode.channels,
                   "passes": math.ceil(mode.channels / CHANNEL_CHUNK), "ms_1_query": one.median_ms,
                   "ms_10_queries": ten.median_ms, "ten_over_one": ten.median_ms / one.median_ms,
                   "speedup_vs_stock_1_query": stock.median_ms / one.median_ms,
                   "over_rgb_floor": one.median_ms / floor.median_ms,
                   "error_1_query": score(maps[:1], reference[:1]),
                   "error_10_queries": score(maps, reference)}  # fmt: skip
            if mode.basis is not None:
                row["explained_energy"] = explained_energy(mode.feature_set.features, mode.basis)
            rows.append(row)
            del maps
        del exact_maps
    return rows


def trained_scene(config: Path, device: torch.device) -> tuple[Gaussians, FeatureSet, Camera]:
    """A trained o3drf-splat run: its Gaussians, baked features and final-layer span, its first training camera."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(config, test_mode="inference")
    model = pipeline.model
    if getattr(model, "baked_language", None) is None or model.baked_language.numel() == 0:
        raise SystemExit(f"--load-config {config}: not an o3drf-splat run with baked language features")
    with torch.no_grad():
        g = Gaussians(model.means.detach().to(device), model.quats.detach().to(device),
                      torch.exp(model.scales.detach()).to(device),
                      torch.sigmoid(model.opacities.detach()).reshape(-1).to(device),
                      torch.zeros(model.means.shape[0], 3, device=device))  # fmt: skip
    features = model.baked_language.detach().to(device).float()  # the stored values are the truth here
    head = model.language_head.detach().to(device).float()
    positives, negatives = query_texts(features, seed=5)
    camera = pipeline.datamanager.train_dataset.cameras[0:1].to(device)
    cam = Camera(world_to_camera_opencv(camera.camera_to_worlds), camera.get_intrinsics_matrices(),
                 int(camera.width[0, 0]), int(camera.height[0, 0]))  # fmt: skip
    return g, FeatureSet("main", features, positives, negatives, span=(head[:, :-1], head[:, -1])), cam


def subspace_failures(rows: List[Dict[str, Any]]) -> List[str]:
    return [
        f"{row['scene']} {row['resolution']} {row['mode']}: max abs error "
        f"{row['error_10_queries']['max_abs_error']:.2e}"
        for row in rows
        if row["scene"].startswith("random") and row["mode"].startswith("subspace")
        and row["error_10_queries"]["max_abs_error"] > SUBSPACE_TOLERANCE
    ]  # a trained scene's fp16 baked features lie in the span only up to their rounding


def print_rows(rows: List[Dict[str, Any]]) -> None:
    table = []
    for r in rows:
        e1, e10 = r.get("error_1_query", {}), r.get("error_10_queries", {})
        table.append([r["scene"], r["resolution"], r["mode"], r["channels"], r["ms_1_query"],
                      r.get("ms_10_queries", ""), r.get("speedup_vs_stock_1_query", ""), r.get("over_rgb_floor", ""),
                      e1.get("max_abs_error", ""), e1.get("iou_0.5", ""), e10.get("max_abs_error", ""),
                      e10.get("iou_0.5", ""), e10.get("iou_0.6", "")])  # fmt: skip
    headers = ["scene", "WxH", "mode", "ch", "ms 1q", "ms 10q", "x stock", "x rgb", "err 1q", "IoU.5 1q", "err 10q",
               "IoU.5 10q", "IoU.6 10q"]  # fmt: skip
    print_table("relevancy maps: time (render + relevancy) and error against the exact render", headers,
                table, digits=4)  # fmt: skip


def main(argv: Optional[List[str]] = None) -> Dict[str, Any]:
    parser = base_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 unless the subspace modes match exact to 1e-4")
    parser.add_argument("--load-config", type=Path, help="also a trained o3drf-splat scene (its config.yml)")
    parser.add_argument("--num-gaussians", type=int, help="random scene size (default 1M on GPU, 3000 on CPU)")
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    repeats, warmup = repeats_and_warmup(args, device)
    sizes = GPU_SCENE if device.type == "cuda" else CPU_SCENE
    n = args.num_gaussians or sizes["num_gaussians"]

    g = random_gaussians(n, seed=0, device=device)
    objects = object_ids(g.means, seed=1)
    feature_sets = [
        synthetic_features(objects, FIELD_WIDTH, seed=10, name="main"),
        synthetic_features(objects, BOTTLENECK_WIDTH, seed=20, name=f"bottleneck width {BOTTLENECK_WIDTH}"),
    ]
    cameras = [pinhole_camera(w, h, device) for w, h in sizes["resolutions"]]
    rows = benchmark_scene(f"random {n}", g, feature_sets, cameras, device, repeats, warmup)
    del g, feature_sets
    if args.load_config is not None:
        trained, features, cam = trained_scene(args.load_config, device)
        rows += benchmark_scene(f"trained {args.load_config.parent.name}", trained, [features], [cam], device,
                                repeats, warmup)  # fmt: skip
    print_rows(rows)
    failures = subspace_failures(rows)
    payload = {
        "benchmark": "render_speed",
        "environment": environment(device),
        "renderer": resolve_backend("auto", device),
        "num_gaussians": n,
        "features": "synthetic normalize(W h + b), 24 spatial objects (module docstring)",
        "channel_chunk": CHANNEL_CHUNK,
        "targets": TARGETS,
        "rows": rows,
        "subspace_failures": failures,
    }
    write_json(args.out, payload)
    if failures:
        print("subspace modes do not match exact:\n  " + "\n  ".join(failures))
        if args.check:
            sys.exit(1)
    return payload


if __name__ == "__main__":
    main()
