"""Pure-torch mirror of gsplat 1.4.0 ``rasterization(..., packed=False, rasterize_mode="classic")``.

gsplat has no CPU path, so tests and CPU runs render through this module instead. It reproduces gsplat's image
formation step by step (constants re-derived from gsplat's CUDA kernels ``fully_fused_projection_fwd.cu``,
``utils.cuh``, ``isect_tiles.cu`` and ``rasterize_to_pixels_fwd.cu``):

1. ``Sigma = R S S^T R^T`` from a wxyz quaternion (normalised here) and per-axis scales.
2. World to camera with the ``[C, 4, 4]`` world-to-camera matrix (OpenCV axes: x right, y down, z forward).
3. Gaussians with camera depth ``z < near_plane`` or ``z > far_plane`` are culled.
4. EWA projection ``J Sigma_c J^T``; the Jacobian is evaluated at the mean with ``x/z`` and ``y/z`` clamped to
   ``(width - cx)/fx + 0.3 * tan_fovx`` and ``-(cx/fx + 0.3 * tan_fovx)`` (``tan_fovx = 0.5 width / fx``), i.e.
   1.3 times the half field of view for a centred principal point. The projected mean is not clamped.
5. ``eps2d`` (0.3) is added to the 2D covariance diagonal; a non-positive determinant culls.
6. ``radius = ceil(3 sqrt(b + sqrt(max(0.01, b^2 - det))))`` with ``b`` half the trace; ``radius <= 0`` culls,
   as does a bounding square ``mean2d +- radius`` that lies entirely off the image.
7. Each Gaussian is binned to the 16-pixel tiles its bounding square touches; a pixel sees exactly the Gaussians of
   its tile, so a Gaussian can light pixels beyond its radius inside a tile and none outside its tiles.
8. Per pixel (centre at ``+0.5``), Gaussians front to back by camera depth (ties by input index, as gsplat's stable
   radix sort): ``power = 0.5 d^T Sigma2d^-1 d``, ``alpha = min(0.999, o exp(-power))``, skipped when
   ``power < 0`` or ``alpha < 1/255``; compositing stops before the first Gaussian that would take the
   transmittance to ``<= 1e-4`` (that Gaussian is excluded); ``color = sum alpha_i T_i c_i + T bg``,
   ``render_alpha = 1 - T``.

Unlike gsplat it is brute force within each tile (every pixel against every Gaussian of its tile) and
differentiable by plain autograd; it runs on any device and dtype (float64 for gradient checks) and any channel
count. On an H100 it matches gsplat to float32 rounding except at pixels where a threshold decision flips
(``benchmarks/raster_vs_gsplat.py``), and its autograd gradients match gsplat's backward to about 1e-5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int

TILE_SIZE = 16
"""gsplat's default tile edge in pixels; tile binning decides which Gaussians a pixel sees."""
ALPHA_MAX = 0.999
ALPHA_MIN = 1.0 / 255.0
TRANSMITTANCE_MIN = 1e-4
JACOBIAN_FOV_MARGIN = 0.3
"""The Jacobian's ``x/z`` is clamped to the image edge plus this fraction of ``tan(half fov)``."""
RADIUS_SIGMAS = 3.0
RADIUS_DISCRIMINANT_FLOOR = 0.01

DEFAULT_CHUNK_ELEMENTS = 1 << 22
"""Largest ``pixels x Gaussians`` matrix composited at once; bounds memory (about 10 such matrices live)."""


@dataclass
class ProjectedGaussians:
    """Per-camera screen-space Gaussians, laid out ``[C, N]`` like gsplat's ``packed=False`` output.

    Culled Gaussians have ``radii == 0`` and zeros in the other fields (gsplat leaves its zero-initialised buffers).
    """

    radii: Int[torch.Tensor, "C N"]
    means2d: Float[torch.Tensor, "C N 2"]
    depths: Float[torch.Tensor, "C N"]
    conics: Float[torch.Tensor, "C N 3"]
    """Upper triangle ``(a, b, c)`` of the inverse 2D covariance ``[[a, b], [b, c]]``."""

    def camera(self, index: int) -> ProjectedGaussians:
        """The ``[N]`` fields of one camera."""
        return ProjectedGaussians(self.radii[index], self.means2d[index], self.depths[index], self.conics[index])


def quat_scale_to_covar(
    quats: Float[torch.Tensor, "N 4"], scales: Float[torch.Tensor, "N 3"]
) -> Float[torch.Tensor, "N 3 3"]:
    """``R S S^T R^T`` with ``R`` from the wxyz quaternion after normalisation (gsplat does not require unit quats)."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    rotation = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)
    rotation_scale = rotation * scales[:, None, :]  # columns of R scaled: R @ diag(s)
    return rotation_scale @ rotation_scale.transpose(-1, -2)


def world_to_camera(
    means: Float[torch.Tensor, "N 3"],
    covars: Float[torch.Tensor, "N 3 3"],
    viewmats: Float[torch.Tensor, "C 4 4"],
) -> tuple[Float[torch.Tensor, "C N 3"], Float[torch.Tensor, "C N 3 3"]]:
    rotation = viewmats[:, :3, :3]
    translation = viewmats[:, :3, 3]
    means_c = torch.einsum("cij,nj->cni", rotation, means) + translation[:, None, :]
    covars_c = torch.einsum("cij,njk,clk->cnil", rotation, covars, rotation)
    return means_c, covars_c


def perspective_jacobian(
    means_c: Float[torch.Tensor, "C N 3"],
    Ks: Float[torch.Tensor, "C 3 3"],
    width: int,
    height: int,
) -> Float[torch.Tensor, "C N 2 3"]:
    """Jacobian of the pinhole projection at each mean, with ``x/z, y/z`` clamped to 1.3x the half FOV.

    The clamp keeps Gaussians far outside the frustum from getting huge, sheared footprints (the projection
    linearisation is poor there). ``means_c`` must have ``z > 0``.
    """
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_half_fov_x = 0.5 * width / fx
    tan_half_fov_y = 0.5 * height / fy
    x_limit_pos = (width - cx) / fx + JACOBIAN_FOV_MARGIN * tan_half_fov_x
    x_limit_neg = cx / fx + JACOBIAN_FOV_MARGIN * tan_half_fov_x
    y_limit_pos = (height - cy) / fy + JACOBIAN_FOV_MARGIN * tan_half_fov_y
    y_limit_neg = cy / fy + JACOBIAN_FOV_MARGIN * tan_half_fov_y
    x, y, z = means_c.unbind(-1)
    x_clamped = z * torch.clamp(x / z, min=-x_limit_neg, max=x_limit_pos)
    y_clamped = z * torch.clamp(y / z, min=-y_limit_neg, max=y_limit_pos)
    zeros = torch.zeros_like(z)
    return torch.stack(
        [fx / z, zeros, -fx * x_clamped / (z * z), zeros, fy / z, -fy * y_clamped / (z * z)], dim=-1
    ).reshape(*z.shape, 2, 3)


def project_gaussians(
    means: Float[torch.Tensor, "N 3"],
    covars: Float[torch.Tensor, "N 3 3"],
    viewmats: Float[torch.Tensor, "C 4 4"],
    Ks: Float[torch.Tensor, "C 3 3"],
    image_size: tuple[int, int],
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> ProjectedGaussians:
    """Steps 2-6 of the module docstring: gsplat's ``fully_fused_projection`` for a pinhole camera, given the
    world-space covariances (``quat_scale_to_covar``) and the image's ``(width, height)``."""
    width, height = image_size
    means_c, covars_c = world_to_camera(means, covars, viewmats)
    depths = means_c[..., 2]
    in_depth_range = (depths >= near_plane) & (depths <= far_plane)
    # Culled Gaussians get a harmless depth so that no inf/nan reaches the gradient through torch.where.
    safe_means_c = torch.where(in_depth_range[..., None], means_c, means_c.new_tensor([0.0, 0.0, 1.0]))

    jacobian = perspective_jacobian(safe_means_c, Ks, width, height)
    covars2d = jacobian @ covars_c @ jacobian.transpose(-1, -2)
    covars2d = covars2d + eps2d * torch.eye(2, dtype=covars2d.dtype, device=covars2d.device)
    a, b, c = covars2d[..., 0, 0], 0.5 * (covars2d[..., 0, 1] + covars2d[..., 1, 0]), covars2d[..., 1, 1]
    det = a * c - b * b
    positive_definite = det > 0
    safe_det = torch.where(positive_definite, det, torch.ones_like(det))
    conics = torch.stack([c / safe_det, -b / safe_det, a / safe_det], dim=-1)

    x, y, z = safe_means_c.unbind(-1)
    means2d = torch.stack(
        [Ks[:, 0, 0, None] * x / z + Ks[:, 0, 2, None], Ks[:, 1, 1, None] * y / z + Ks[:, 1, 2, None]], dim=-1
    )

    with torch.no_grad():  # the radius is a culling bound, not part of the differentiable image
        half_trace = 0.5 * (a + c)
        largest_eigenvalue = half_trace + torch.sqrt(
            torch.clamp(half_trace * half_trace - det, min=RADIUS_DISCRIMINANT_FLOOR)
        )
        radius = torch.ceil(RADIUS_SIGMAS * torch.sqrt(largest_eigenvalue))
        u, v = means2d.unbind(-1)
        on_image = (u + radius > 0) & (u - radius < width) & (v + radius > 0) & (v - radius < height)
        visible = in_depth_range & positive_definite & (radius > 0) & on_image
        radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)

    return ProjectedGaussians(
        radii=radii,
        means2d=torch.where(visible[..., None], means2d, torch.zeros_like(means2d)),
        depths=torch.where(visible, depths, torch.zeros_like(depths)),
        conics=torch.where(visible[..., None], conics, torch.zeros_like(conics)),
    )


def tile_ranges(
    means2d: Float[torch.Tensor, "G 2"],
    radii: Int[torch.Tensor, " G"],
    tile_size: int,
    tiles_x: int,
    tiles_y: int,
) -> tuple[Int[torch.Tensor, "G 2"], Int[torch.Tensor, "G 2"]]:
    """Inclusive lower and exclusive upper ``(tile_x, tile_y)`` of each Gaussian's bounding square (isect_tiles)."""
    tile_centre = means2d.detach() / tile_size
    tile_radius = radii.to(means2d.dtype)[:, None] / tile_size
    limits = torch.tensor([tiles_x, tiles_y], device=means2d.device)
    lower = torch.floor(tile_centre - tile_radius).long().clamp(min=0).minimum(limits)
    upper = torch.ceil(tile_centre + tile_radius).long().clamp(min=0).minimum(limits)
    return lower, upper


class SortedGaussians(NamedTuple):
    """Screen-space Gaussians of one camera sorted front to back: what compositing reads."""

    means2d: Float[torch.Tensor, "G 2"]
    conics: Float[torch.Tensor, "G 3"]
    opacities: Float[torch.Tensor, " G"]
    colors: Float[torch.Tensor, "G D"]

    def select(self, index: torch.Tensor) -> SortedGaussians:
        return SortedGaussians(*(values[index] for values in self))


def composite(
    pixel_xy: Int[torch.Tensor, "P 2"], gaussians: SortedGaussians
) -> tuple[Float[torch.Tensor, "P D"], Float[torch.Tensor, " P"]]:
    """Front-to-back alpha compositing at integer pixels; returns (color, transmittance after the last Gaussian).

    The Gaussians are those binned to the pixels' tile, sorted front to back. The kernel's sequential loop is
    replaced by cumulative products: skipped Gaussians get ``alpha = 0`` (factor 1), and because the
    transmittance only decreases along the list, "stop before the first Gaussian whose next transmittance is
    <= 1e-4" is the same as "keep exactly those whose next transmittance is > 1e-4".
    """
    means2d, conics, opacities, colors = gaussians
    delta = means2d[None, :, :] - (pixel_xy.to(means2d.dtype)[:, None, :] + 0.5)  # [P, G, 2]
    dx, dy = delta.unbind(-1)
    power = 0.5 * (conics[:, 0] * dx * dx + conics[:, 2] * dy * dy) + conics[:, 1] * dx * dy
    alpha = torch.clamp(opacities * torch.exp(-power), max=ALPHA_MAX)
    alpha = torch.where((power >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
    transmittance_after = torch.cumprod(1 - alpha, dim=-1)
    alpha = torch.where(transmittance_after > TRANSMITTANCE_MIN, alpha, torch.zeros_like(alpha))
    transmittance_after = torch.cumprod(1 - alpha, dim=-1)
    transmittance_before = torch.cat([torch.ones_like(alpha[:, :1]), transmittance_after[:, :-1]], dim=-1)
    color = (alpha * transmittance_before) @ colors
    final_transmittance = transmittance_after[:, -1] if alpha.shape[1] > 0 else alpha.new_ones(alpha.shape[0])
    return color, final_transmittance


def _tiles(width: int, height: int, tile_size: int, device: torch.device):
    """The image's tiles as (tile x, tile y, integer pixel xy [P, 2]) in row-major order."""
    for tile_y, y0 in enumerate(range(0, height, tile_size)):
        for tile_x, x0 in enumerate(range(0, width, tile_size)):
            ys = torch.arange(y0, min(y0 + tile_size, height), device=device)
            xs = torch.arange(x0, min(x0 + tile_size, width), device=device)
            grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
            yield tile_x, tile_y, torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)


def _render_camera(
    projected: ProjectedGaussians,
    opacities: Float[torch.Tensor, " N"],
    colors: Float[torch.Tensor, "N D"],
    width: int,
    height: int,
    tile_size: int,
    chunk_elements: int,
) -> tuple[Float[torch.Tensor, "H W D"], Float[torch.Tensor, "H W"]]:
    """One camera's image and final transmittance from its ``[N]`` projection (``ProjectedGaussians.camera``)."""
    visible = torch.nonzero(projected.radii > 0).squeeze(-1)
    order = visible[torch.sort(projected.depths.detach()[visible], stable=True).indices]  # front to back, ties by index
    sorted_gaussians = SortedGaussians(projected.means2d, projected.conics, opacities, colors).select(order)
    tile_lower, tile_upper = tile_ranges(
        sorted_gaussians.means2d,
        projected.radii[order],
        tile_size,
        math.ceil(width / tile_size),
        math.ceil(height / tile_size),
    )
    pixel_ids, pixel_colors, pixel_transmittances = [], [], []
    for tile_x, tile_y, pixel_xy in _tiles(width, height, tile_size, projected.means2d.device):
        # Per tile, as gsplat bins them: measured 7x faster on CPU than 4x4-tile blocks, which composite many
        # Gaussians that reach none of a pixel's tile.
        overlaps = (
            (tile_lower[:, 0] <= tile_x)
            & (tile_upper[:, 0] > tile_x)
            & (tile_lower[:, 1] <= tile_y)
            & (tile_upper[:, 1] > tile_y)
        )
        selected = torch.nonzero(overlaps).squeeze(-1)
        tile_gaussians = sorted_gaussians.select(selected)
        pixels_per_chunk = max(1, chunk_elements // max(1, selected.numel()))
        for pixel_chunk in pixel_xy.split(pixels_per_chunk):
            color, transmittance = composite(pixel_chunk, tile_gaussians)
            pixel_ids.append(pixel_chunk[:, 1] * width + pixel_chunk[:, 0])
            pixel_colors.append(color)
            pixel_transmittances.append(transmittance)
    inverse = torch.argsort(torch.cat(pixel_ids))
    image = torch.cat(pixel_colors)[inverse].reshape(height, width, -1)
    transmittance = torch.cat(pixel_transmittances)[inverse].reshape(height, width)
    return image, transmittance


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds) -> None:
    n = means.shape[0]
    expected = {
        "means": (means, (n, 3)),
        "quats": (quats, (n, 4)),
        "scales": (scales, (n, 3)),
        "opacities": (opacities, (n,)),
    }
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(f"{name} must have shape {shape} for N={n} Gaussians, got {tuple(tensor.shape)}")
    if colors.ndim != 2 or colors.shape[0] != n:
        raise ValueError(f"colors must be [N={n}, D] (post-activation, no SH), got {tuple(colors.shape)}")
    if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4):
        raise ValueError(f"viewmats must be [C, 4, 4] world-to-camera matrices, got {tuple(viewmats.shape)}")
    if tuple(Ks.shape) != (viewmats.shape[0], 3, 3):
        raise ValueError(f"Ks must be [C={viewmats.shape[0]}, 3, 3], got {tuple(Ks.shape)}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    if backgrounds is not None and tuple(backgrounds.shape) != (viewmats.shape[0], colors.shape[1]):
        raise ValueError(
            f"backgrounds must be [C={viewmats.shape[0]}, D={colors.shape[1]}], got {tuple(backgrounds.shape)}"
        )


def rasterize_reference(
    means: Float[torch.Tensor, "N 3"],
    quats: Float[torch.Tensor, "N 4"],
    scales: Float[torch.Tensor, "N 3"],
    opacities: Float[torch.Tensor, " N"],
    colors: Float[torch.Tensor, "N D"],
    viewmats: Float[torch.Tensor, "C 4 4"],
    Ks: Float[torch.Tensor, "C 3 3"],
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    backgrounds: Float[torch.Tensor, "C D"] | None = None,
    eps2d: float = 0.3,
    tile_size: int = TILE_SIZE,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> tuple[Float[torch.Tensor, "C H W D"], Float[torch.Tensor, "C H W 1"], dict]:
    """Render like gsplat's ``rasterization(..., packed=False, rasterize_mode="classic", sh_degree=None)``.

    ``opacities`` are post-activation in [0, 1] and ``colors`` post-activation features of any width. All inputs
    are cast to ``means.dtype``. ``tile_size`` is gsplat's (it decides which Gaussians a pixel sees).
    ``chunk_elements`` caps the ``pixels x Gaussians`` matrices composited at once and does not change the result;
    it bounds memory without autograd, while a graph being recorded keeps every chunk's intermediates. Returns
    ``(render_colors, render_alphas, meta)`` with ``meta`` holding gsplat's ``radii, means2d, depths, conics``
    (``[C, N, ...]``) and the tile grid.
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds)
    dtype = means.dtype
    quats, scales, opacities, colors = (t.to(dtype) for t in (quats, scales, opacities, colors))
    viewmats, Ks = viewmats.to(dtype), Ks.to(dtype)
    covars = quat_scale_to_covar(quats, scales)
    projected = project_gaussians(means, covars, viewmats, Ks, (width, height), near_plane, far_plane, eps2d)

    render_colors, render_alphas = [], []
    for cam in range(viewmats.shape[0]):
        image, transmittance = _render_camera(
            projected.camera(cam), opacities, colors, width, height, tile_size, chunk_elements
        )
        if backgrounds is not None:
            image = image + transmittance[..., None] * backgrounds[cam].to(dtype)
        render_colors.append(image)
        render_alphas.append(1 - transmittance[..., None])

    meta = {
        "radii": projected.radii,
        "means2d": projected.means2d,
        "depths": projected.depths,
        "conics": projected.conics,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "tile_width": math.ceil(width / tile_size),
        "tile_height": math.ceil(height / tile_size),
    }
    return torch.stack(render_colors), torch.stack(render_alphas), meta
