"""The demo's pictures: which views, what each pixel shows, and the meshes cast from the camera (worked by hand)."""

import json

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from o3drf_eval.demo import pictures
from o3drf_eval.export.frames import DataparserTransform
from o3drf_eval.protocols.relevancy_pictures import turbo
from tests.fakes import camera_at_origin


def test_views_cover_the_classes_greedily():
    # Best shares per class: 0.10, 0.05, 0.03; a view shows a class at half of that or more.
    shares = np.array([[0.10, 0.00, 0.02], [0.08, 0.05, 0.00], [0.00, 0.04, 0.03], [0.0, 0.0, 0.0]])
    # Every view shows two classes; view 1's share of them is the largest (0.13); class 2 is left, shown by views 0
    # (0.02) and 2 (0.03).
    assert pictures.choose_views(shares) == [1, 2]
    assert pictures.choose_views(shares, max_views=1) == [1]
    assert pictures.choose_views(np.zeros((2, 3))) == []  # a class no view shows asks for no view


def test_upscale_factor_reaches_the_width():
    assert [pictures.upscale_factor(w, 320) for w in (32, 160, 161, 320, 640)] == [10, 2, 2, 1, 1]


def test_composite_takes_the_most_relevant_class_above_the_threshold():
    relevancy = np.array([[[0.7, 0.2, 0.5]], [[0.6, 0.9, 0.4]]])  # 2 classes, 1 x 3 pixels
    assert pictures.composite_owner(relevancy, 0.55).tolist() == [[0, 1, -1]]
    rgb = np.full((1, 3, 3), 0.5)
    painted = pictures.paint(rgb, np.array([[0, 1, -1]]), [(255, 0, 0), (0, 0, 255)])
    # 0.3 of the grey and 0.7 of the colour: 0.15 + 0.7 = 0.85 -> 217, 0.15 -> 38; the unpainted pixel stays 128.
    assert painted.tolist() == [[[217, 38, 38], [38, 38, 217], [128, 128, 128]]]


def square(z: float, low: tuple[float, float], high: tuple[float, float]) -> trimesh.Trimesh:
    (x0, y0), (x1, y1) = low, high
    vertices = [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]
    return trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False)


def camera_record() -> dict:
    camera = camera_at_origin()
    return {
        "camera_to_world": camera.camera_to_worlds[0].double().numpy().tolist(),
        **{key: float(getattr(camera, key)[0, 0]) for key in ("fx", "fy", "cx", "cy")},
        "width": 32,
        "height": 24,
    }


def test_mesh_owner_is_the_nearest_mesh_and_its_shading_the_viewing_angle():
    # camera_at_origin: pixel (y, x) looks along (x - 15.5, 11.5 - y, -20). The far square (z = -2, |x|, |y| < 0.5)
    # meets it where |x - 15.5| / 10 < 0.5 and |11.5 - y| / 10 < 0.5: columns 11-20, rows 7-16. The near one
    # (z = -1, 0 < x, y < 0.5): (x - 15.5) / 20 and (11.5 - y) / 20 in (0, 0.5): columns 16-25, rows 2-11.
    far, near = square(-2.0, (-0.5, -0.5), (0.5, 0.5)), square(-1.0, (0.0, 0.0), (0.5, 0.5))
    owner, shade = pictures.mesh_owner(camera_record(), [far, None, near])
    expected = np.full((24, 32), -1)
    expected[7:17, 11:21] = 0
    expected[2:12, 16:26] = 2
    assert np.array_equal(owner, expected)
    rows, cols = np.mgrid[0:24, 0:32]
    direction = np.stack([cols - 15.5, 11.5 - rows, np.full((24, 32), -20.0)], axis=-1)
    cosine = 20.0 / np.linalg.norm(direction, axis=-1)  # both squares face the camera (normal along z)
    np.testing.assert_allclose(shade[owner >= 0], (0.35 + 0.65 * cosine)[owner >= 0], atol=1e-6)
    assert np.all(shade[owner < 0] == 1.0)


def test_a_camera_back_in_the_original_frame():
    rng = np.random.default_rng(0)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation *= np.sign(np.linalg.det(rotation))
    transform = np.concatenate([rotation, rng.normal(size=(3, 1))], axis=1)
    frame = DataparserTransform(transform, 0.37)
    pose_rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    original = np.concatenate([pose_rotation, rng.normal(size=(3, 1))], axis=1)
    # nerfstudio's dataparsers: poses = transform @ poses, then the centres times the scale.
    model = transform @ np.concatenate([original, [[0.0, 0.0, 0.0, 1.0]]])
    model[:, 3] *= 0.37
    np.testing.assert_allclose(frame.camera_to_original(model), original, atol=1e-12)
    # A point sits where the camera sees it in both frames (the model's frame is scaled by 0.37).
    point = rng.normal(size=3)
    seen_original = original[:, :3].T @ (point - original[:, 3])
    seen_model = model[:, :3].T @ (frame.to_dataparser(point[None])[0] - model[:, 3])
    np.testing.assert_allclose(seen_model, 0.37 * seen_original, atol=1e-12)


class FakeScene:
    """What ``write_method_pictures`` reads of a ``LoadedScene``: two views of one camera, fixed renders."""

    method = "nerf"
    frame = DataparserTransform(np.eye(4)[:3], 1.0)

    def __init__(self, relevancy: dict[str, np.ndarray]) -> None:
        self.relevancy = relevancy
        self.rendered: list[tuple[str, int]] = []
        self.asked = ""

    def image_names(self) -> list[str]:
        return ["a", "b"]

    def camera_for_image(self, name: str):
        self.asked = name  # the pictures render each view right after asking for its camera
        return camera_at_origin()

    def render_view(self, camera, queries):
        width, height = int(camera.width[0, 0]), int(camera.height[0, 0])
        self.rendered.append((self.asked, width))
        rgb = np.full((height, width, 3), 0.5)
        maps = np.stack([np.kron(self.relevancy[self.asked][q], np.ones((height // 2, width // 2))) for q in queries])
        return rgb, maps


def test_pictures_of_each_class_and_the_composite(tmp_path):
    scene_dir = tmp_path / "scene"
    (scene_dir / "instances").mkdir(parents=True)
    labels = [
        {"id": 1, "name": "floor", "evaluate": False},
        {"id": 2, "name": "box", "evaluate": True},
        {"id": 3, "name": "ball", "evaluate": True},
    ]
    (scene_dir / "labels.json").write_text(json.dumps({"classes": labels}))
    a = np.zeros((24, 32), np.uint16)
    a[:12, :16] = 2  # view a: the box fills a quarter, the ball 1 pixel
    a[23, 31] = 3
    b = np.zeros((24, 32), np.uint16)
    b[:6, :8] = 2  # view b: the box is smaller, the ball fills 48 pixels
    b[18:, 24:] = 3
    for name, instance in (("a", a), ("b", b)):
        cv2.imwrite(str(scene_dir / "instances" / f"{name}.png"), instance)
    # 2 x 2 blocks of relevancy per view and class, upsampled to the picture.
    relevancy = {
        "a": {"box": np.array([[0.9, 0.1], [0.1, 0.1]]), "ball": np.array([[0.2, 0.1], [0.1, 0.7]])},
        "b": {"box": np.array([[0.8, 0.1], [0.1, 0.1]]), "ball": np.array([[0.1, 0.1], [0.1, 0.6]])},
    }
    scene = FakeScene(relevancy)
    record = pictures.write_method_pictures(scene, scene_dir, ["box", "ball"], ["box", "ball"], 0.5, tmp_path, 64)
    # Each class is largest in one view (box: a, ball: b); a shows only the box at half its best share: both views.
    assert record["views"] == ["a", "b"] and record["view"] == "a"
    assert scene.rendered == [("a", 64), ("b", 64)]  # 32 px wide, twice: at least 64
    assert {name: entry["view"] for name, entry in record["per_class"].items()} == {"box": "a", "ball": "b"}
    box = np.asarray(Image.open(tmp_path / record["per_class"]["box"]["file"]))
    assert box.shape == (pictures.CAPTION_PX + 48, 64 + 2 + 64, 3)
    right = box[pictures.CAPTION_PX :, 66:]
    np.testing.assert_array_equal(right, turbo(np.kron(relevancy["a"]["box"], np.ones((24, 32)))))
    np.testing.assert_array_equal(box[pictures.CAPTION_PX :, :64], np.full((48, 64, 3), 128))
    # The composite (view a, threshold 0.5): the box's quarter top left, the ball's bottom right, grey elsewhere.
    composite = np.asarray(Image.open(tmp_path / record["composite"]))[pictures.CAPTION_PX : pictures.CAPTION_PX + 48]
    box_colour, ball_colour = (np.asarray(c) for c in record["colours"].values())
    np.testing.assert_array_equal(composite[5, 5], np.round(0.15 * 255 + 0.7 * box_colour))
    np.testing.assert_array_equal(composite[40, 60], np.round(0.15 * 255 + 0.7 * ball_colour))
    np.testing.assert_array_equal(composite[5, 60], [128, 128, 128])
    assert np.asarray(Image.open(tmp_path / record["background"])).shape == (48, 64, 3)
    assert record["camera"]["width"] == 64 and record["camera"]["fx"] == pytest.approx(40.0)


def test_the_meshes_over_the_view(tmp_path):
    record = {
        "camera": camera_record(),
        "colours": {"box": [255, 0, 0], "ball": [0, 0, 255]},
        "background": "view.png",
    }
    Image.fromarray(np.full((24, 32, 3), 128, np.uint8)).save(tmp_path / "view.png")
    meshes = {"box": square(-2.0, (-0.5, -0.5), (0.5, 0.5)), "ball": None}
    link = pictures.write_mesh_picture(record, tmp_path, meshes, tmp_path / "out", "m.png", "meshes")
    image = np.asarray(Image.open(tmp_path / "out" / link))[pictures.CAPTION_PX : pictures.CAPTION_PX + 24]
    # Pixel (11, 15) looks along (-0.5, 0.5, -20) at the box: shade 0.35 + 0.65 * 20 / |d|, red at 0.7 over grey.
    shade = 0.35 + 0.65 * 20 / np.sqrt(0.5**2 + 0.5**2 + 20**2)
    expected = np.round(255 * (0.3 * 128 / 255 + 0.7 * np.array([shade, 0.0, 0.0])))
    np.testing.assert_array_equal(image[11, 15], expected)
    np.testing.assert_array_equal(image[0, 0], [128, 128, 128])
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(tmp_path / "view.png")
    with pytest.raises(ValueError, match="not its camera's size"):
        pictures.write_mesh_picture(record, tmp_path, meshes, tmp_path / "out", "m.png", "meshes")
