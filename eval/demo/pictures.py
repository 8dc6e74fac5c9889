"""``o3drf-demo``'s pictures: what each method's query looks like, linked from ``report.md``.

Per method, the segment half renders a few views of the trained run at ``MIN_WIDTH`` pixels or more (the camera's
resolution times the smallest integer that reaches it) and writes, under ``pictures/``:

- per class, its RGB render beside its relevancy map (turbo: blue 0, red 1), in the chosen view where the class
  covers most pixels;
- one composite of all classes: every pixel whose relevancy of some class exceeds the method's 3D threshold takes
  the colour of the class with the highest relevancy, over the RGB render;
- the composite view's RGB render, with its camera in the dataset's frame, for the score half.

The views are chosen from the scene's instance maps (``instances/``, the exact pixels of each object): greedily, the
view that shows the most classes not yet shown at ``NEAR_BEST`` of their size in their best view or more, at most
``MAX_VIEWS`` of them; the first is the composite's, and a class takes the chosen view where it is largest. The
score half then casts the composite view's rays at each protocol's meshes
(``o3drf_eval.synthetic.exact_views.first_hits``) and paints the first mesh each ray meets, in its class's colour and
shaded by the angle it is seen at, over that view's RGB render: the segmented 3D meshes over the scene.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, UInt8

from o3drf_eval.protocols.relevancy_pictures import save_png, side_by_side, turbo

LOGGER = logging.getLogger(__name__)

MIN_WIDTH = 320
"""Rendered pictures are at least this many pixels wide."""
MAX_VIEWS = 3
"""At most this many views are rendered per method (each costs a full render of the run)."""
NEAR_BEST = 0.5
"""A view shows a class where the class covers at least this much of the share of pixels it covers in its best
view."""
PICTURES = "pictures"
"""The folder under the demo's ``--out`` that holds the pictures."""
CAPTION_PX = 18
OVERLAY_ALPHA = 0.7
"""How much of a class's colour covers the RGB where the composite or a mesh paints a pixel."""


def class_colours(names: Sequence[str]) -> dict[str, tuple[int, int, int]]:
    """One colour per class, in order: matplotlib's ``tab10`` (``tab20`` beyond ten classes)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps

    palette = colormaps["tab10" if len(names) <= 10 else "tab20"].colors
    return {name: tuple(int(round(255 * c)) for c in palette[i % len(palette)][:3]) for i, name in enumerate(names)}


def choose_views(
    shares: Float[np.ndarray, "V K"], max_views: int = MAX_VIEWS, near_best: float = NEAR_BEST
) -> list[int]:
    """Greedy cover of the classes by views, where a view shows a class whose pixels there are at least
    ``near_best`` of its largest share in any view: each step takes the view showing the most classes not yet shown
    (ties: the larger share of those classes' pixels, then the lower index), until every class some view shows is
    shown or ``max_views`` are taken."""
    shares = np.asarray(shares, dtype=np.float64)
    best_share = shares.max(axis=0, initial=0.0)
    shown = (shares >= near_best * best_share) & (shares > 0.0)
    remaining = shown.any(axis=0)
    chosen: list[int] = []
    while remaining.any() and len(chosen) < max_views:
        counts = (shown & remaining).sum(axis=1)
        pixels = np.where(remaining, shares, 0.0).sum(axis=1)
        best = min(range(len(shares)), key=lambda v: (-counts[v], -pixels[v], v))
        chosen.append(best)
        remaining &= ~shown[best]
    return chosen


def class_shares(masks: Sequence[Mapping[str, Bool[np.ndarray, "H W"]]], names: Sequence[str]) -> np.ndarray:
    """[V, K]: the share of each view's pixels that each class covers (0 where a view's masks lack the class)."""
    shares = np.zeros((len(masks), len(names)))
    for v, view in enumerate(masks):
        for k, name in enumerate(names):
            if name in view:
                shares[v, k] = float(np.mean(view[name]))
    return shares


def upscale_factor(width: int, min_width: int = MIN_WIDTH) -> int:
    """The smallest integer factor that brings ``width`` to at least ``min_width``."""
    return max(1, math.ceil(min_width / int(width)))


def to_uint8(rgb: Float[np.ndarray, "H W 3"]) -> UInt8[np.ndarray, "H W 3"]:
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def captioned(image: UInt8[np.ndarray, "H W 3"], text: str) -> UInt8[np.ndarray, "H2 W 3"]:
    """``image`` under a black strip of ``CAPTION_PX`` with ``text`` in white."""
    from PIL import Image, ImageDraw, ImageFont

    strip = Image.new("RGB", (image.shape[1], CAPTION_PX))
    ImageDraw.Draw(strip).text((4, 2), text, fill=(255, 255, 255), font=ImageFont.load_default(size=13))
    return np.concatenate([np.asarray(strip), image], axis=0)


def class_panel(
    rgb: Float[np.ndarray, "H W 3"], relevancy: Float[np.ndarray, "H W"], name: str
) -> UInt8[np.ndarray, "H2 W2 3"]:
    """The RGB render beside the relevancy map, captioned with the class."""
    return captioned(side_by_side(to_uint8(rgb), turbo(relevancy)), f"{name}: RGB | relevancy (blue 0, red 1)")


def paint(
    rgb: Float[np.ndarray, "H W 3"],
    owner: np.ndarray,
    colours: Sequence[tuple[int, int, int]],
    shade: Float[np.ndarray, "H W"] | None = None,
) -> UInt8[np.ndarray, "H W 3"]:
    """``rgb`` with every pixel of ``owner >= 0`` covered by ``OVERLAY_ALPHA`` of its owner's colour (times
    ``shade`` in [0, 1] where given)."""
    image = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0).copy()
    painted = owner >= 0
    if painted.any():
        colour = np.asarray(colours, dtype=np.float64)[owner[painted]] / 255.0
        if shade is not None:
            colour = colour * shade[painted][:, None]
        image[painted] = (1.0 - OVERLAY_ALPHA) * image[painted] + OVERLAY_ALPHA * colour
    return to_uint8(image)


def composite_owner(relevancy: Float[np.ndarray, "K H W"], threshold: float) -> np.ndarray:
    """[H, W]: the class of highest relevancy at each pixel where it exceeds ``threshold``, else -1."""
    best = np.argmax(relevancy, axis=0)
    return np.where(np.max(relevancy, axis=0) > threshold, best, -1)


def legend(names: Sequence[str], colours: Mapping[str, tuple[int, int, int]], width: int) -> np.ndarray:
    """Rows of a colour swatch and a class name, as wide as ``width``."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=13)
    swatch, space = 14, 12
    sizes = {name: swatch + 4 + int(font.getlength(name)) + space for name in names}
    rows, row, used = [], [], 0
    for name in names:
        if row and used + sizes[name] > width:
            rows.append(row)
            row, used = [], 0
        row.append(name)
        used += sizes[name]
    rows.append(row)
    strip = Image.new("RGB", (width, CAPTION_PX * len(rows)))
    draw = ImageDraw.Draw(strip)
    for r, names_in_row in enumerate(rows):
        x, y = 4, r * CAPTION_PX + 2
        for name in names_in_row:
            draw.rectangle((x, y, x + swatch - 1, y + swatch - 1), fill=colours[name])
            draw.text((x + swatch + 4, y), name, fill=(255, 255, 255), font=font)
            x += sizes[name]
    return np.asarray(strip)


def with_legend(
    image: UInt8[np.ndarray, "H W 3"], title: str, colours: Mapping[str, tuple[int, int, int]]
) -> np.ndarray:
    return np.concatenate([captioned(image, title), legend(list(colours), colours, image.shape[1])], axis=0)


def slug(name: str) -> str:
    return name.replace(" ", "_").replace("/", "_")


# -------------------------------------------------------------------------------------- the segment half


def write_method_pictures(
    scene,
    scene_dir: Path,
    class_names: Sequence[str],
    queries: Sequence[str],
    threshold: float,
    out: Path,
    min_width: int = MIN_WIDTH,
    max_views: int = MAX_VIEWS,
) -> dict:
    """The per-class pictures, the composite and the composite view's render of one loaded run (``LoadedScene``)
    under ``out/pictures``; returns the record the score half and the report read (file names relative to
    ``out``). ``class_names[k]`` is asked as ``queries[k]``."""
    from o3drf_eval.demo.eval2d import labelled_views

    method = scene.method
    images = [name for name in scene.image_names() if (Path(scene_dir) / "instances" / f"{name}.png").is_file()]
    if images:
        shares = class_shares([view.masks for view in labelled_views(Path(scene_dir), images)], class_names)
    else:
        images = scene.image_names()[:1]
        LOGGER.warning(
            "%s/instances has no map of the run's views: every class is pictured in the first view, %s",
            scene_dir,
            images[0],
        )
        shares = np.ones((1, len(class_names)))
    views = choose_views(shares, max_views=max_views)
    if not views:
        raise ValueError(f"no view of {scene_dir} shows any of {list(class_names)}: nothing to picture")
    colours = class_colours(class_names)
    folder = Path(out) / PICTURES
    folder.mkdir(parents=True, exist_ok=True)
    rendered = {}
    for v in views:
        camera = scene.camera_for_image(images[v])
        camera.rescale_output_resolution(upscale_factor(int(camera.width[0, 0]), min_width))
        rendered[v] = (camera, *scene.render_view(camera, list(queries)))
    per_class = {}
    for k, name in enumerate(class_names):
        v = max(views, key=lambda view: shares[view, k])
        if shares[v, k] <= 0.0:
            continue  # no chosen view shows it
        _, rgb, relevancy = rendered[v]
        path = folder / f"{method}_{slug(name)}.png"
        save_png(path, class_panel(rgb, relevancy[k], name))
        per_class[name] = {"file": f"{PICTURES}/{path.name}", "view": images[v], "share": float(shares[v, k])}
    camera, rgb, relevancy = rendered[views[0]]
    owner = composite_owner(relevancy, threshold)
    composite = paint(rgb, owner, list(colours.values()))
    title = f"o3drf-{method}: highest relevancy above {threshold}"
    save_png(folder / f"{method}_composite.png", with_legend(composite, title, colours))
    save_png(folder / f"{method}_view.png", to_uint8(rgb))
    return {
        "view": images[views[0]],
        "views": [images[v] for v in views],
        "camera": original_camera(scene, camera),
        "colours": {name: list(colour) for name, colour in colours.items()},
        "per_class": per_class,
        "composite": f"{PICTURES}/{method}_composite.png",
        "background": f"{PICTURES}/{method}_view.png",
        "threshold": threshold,
    }


def original_camera(scene, camera) -> dict:
    """A one-camera ``Cameras`` of the run as plain numbers in the dataset's frame (``camera_to_original``)."""
    c2w = scene.frame.camera_to_original(camera.camera_to_worlds[0].double().cpu().numpy())
    return {
        "camera_to_world": c2w.tolist(),
        **{key: float(getattr(camera, key)[0, 0]) for key in ("fx", "fy", "cx", "cy")},
        "width": int(camera.width[0, 0]),
        "height": int(camera.height[0, 0]),
    }


# ---------------------------------------------------------------------------------------- the score half


def mesh_owner(camera: Mapping, meshes: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """[H, W] the index of the first mesh each pixel's ray meets (-1: none) and [H, W] its shading: the cosine
    between the ray and the face's normal (either side), mapped to [0.35, 1]."""
    import torch
    import trimesh
    from nerfstudio.cameras.cameras import Cameras, CameraType

    from o3drf_eval.synthetic.exact_views import first_hits
    from o3drf_nerfstudio.view_surfaces import view_directions

    height, width = int(camera["height"]), int(camera["width"])
    owner = np.full(height * width, -1)
    shade = np.ones(height * width)
    present = [(i, mesh) for i, mesh in enumerate(meshes) if mesh is not None and len(mesh.faces)]
    if not present:
        return owner.reshape(height, width), shade.reshape(height, width)
    c2w = np.asarray(camera["camera_to_world"], dtype=np.float64)
    cameras = Cameras(
        camera_to_worlds=torch.as_tensor(c2w[None], dtype=torch.float32),
        fx=camera["fx"],
        fy=camera["fy"],
        cx=camera["cx"],
        cy=camera["cy"],
        width=width,
        height=height,
        camera_type=CameraType.PERSPECTIVE,
    )
    directions = view_directions(cameras).numpy()[0]
    combined = trimesh.util.concatenate([mesh for _, mesh in present])
    faces_owner = np.concatenate([np.full(len(mesh.faces), i) for i, mesh in present])
    rays, triangles, _ = first_hits(combined, c2w, directions)
    world = directions.reshape(-1, 3)[rays] @ c2w[:, :3].T
    world /= np.linalg.norm(world, axis=-1, keepdims=True)
    cosine = np.abs(np.sum(world * combined.face_normals[triangles], axis=-1))
    owner[rays] = faces_owner[triangles]
    shade[rays] = 0.35 + 0.65 * cosine
    return owner.reshape(height, width), shade.reshape(height, width)


def write_mesh_picture(
    record: Mapping,
    segments_dir: Path,
    meshes: Mapping[str, object],
    out: Path,
    name: str,
    title: str,
) -> str:
    """The meshes (class name -> trimesh or None) painted over the composite view's RGB render; the picture's
    path relative to ``out``."""
    from PIL import Image

    background = np.asarray(Image.open(Path(segments_dir) / record["background"]).convert("RGB")) / 255.0
    colours = {n: tuple(c) for n, c in record["colours"].items()}
    names = list(colours)
    owner, shade = mesh_owner(record["camera"], [meshes.get(n) for n in names])
    if owner.shape != background.shape[:2]:
        size = f"{background.shape[1]}x{background.shape[0]}"
        raise ValueError(f"{record['background']} is {size}, not its camera's size")
    picture = paint(background, owner, list(colours.values()), shade)
    folder = Path(out) / PICTURES
    folder.mkdir(parents=True, exist_ok=True)
    save_png(folder / name, with_legend(picture, title, colours))
    return f"{PICTURES}/{name}"


def relative(path: Path, start: Path) -> str:
    """``path`` as the report in ``start`` links it (POSIX separators)."""
    return Path(os.path.relpath(Path(path), Path(start))).as_posix()
