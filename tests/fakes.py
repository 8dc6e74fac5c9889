"""Keeping the tests honest: fakes that take the real methods' parameters, scores checked against their parts."""

import inspect

import torch
from nerfstudio.cameras.cameras import Cameras, CameraType


def assert_same_parameters(fake: type, real: type, *methods: str) -> None:
    """Each of ``methods`` has the same parameter names, kinds and defaults on ``fake`` as on ``real``."""
    for name in methods:
        expected = [(p.name, p.kind, p.default) for p in inspect.signature(getattr(real, name)).parameters.values()]
        actual = [(p.name, p.kind, p.default) for p in inspect.signature(getattr(fake, name)).parameters.values()]
        assert actual == expected, f"{fake.__name__}.{name} drifted from {real.__name__}.{name}"


def harmonic_mean(precision: float, recall: float) -> float:
    """F1 worked from a report's own precision and recall (0 when both are 0), to check the F1 it reports."""
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def camera_at_origin() -> Cameras:
    """One 32 x 24 pinhole camera at the origin looking down -z (nerfstudio's OpenGL convention), focal length 20,
    principal point at the image centre: pixel (y, x)'s ray has direction (x + 0.5 - 16, 12 - y - 0.5, -20)."""
    return Cameras(
        camera_to_worlds=torch.eye(4)[None, :3, :],
        fx=20.0,
        fy=20.0,
        cx=16.0,
        cy=12.0,
        width=32,
        height=24,
        camera_type=CameraType.PERSPECTIVE,
    )


class FakeNerfModel:
    """What ``surface_query.surface_points`` reads of a nerfacto model, less the renders: a subclass gives
    ``get_outputs`` (the ``depth``, ``accumulation`` and ``rgb`` of each ray). Rays need no collider here."""

    device = torch.device("cpu")
    training = True

    def eval(self):
        self.training = False

    def train(self, mode: bool = True):
        self.training = mode

    def collider(self, ray_bundle):
        return ray_bundle


class SegmentManyFake:
    """``LoadedScene.segment_many`` with the real parameters (``assert_same_parameters`` keeps them so), for fakes of
    a loaded run: it records each call as (queries, threshold, num_points, num_rays, seed, cleanup) in ``calls``,
    the last ``crop`` and ``volume``, and answers from the subclass's ``answer``."""

    calls: list
    crop = None
    volume = None

    def segment_many(
        self,
        queries,
        threshold=None,
        num_points=30000,
        num_rays=1 << 20,
        seed=0,
        mesh=True,
        cleanup=True,
        crop=None,
        volume=None,
    ):
        self.calls.append((list(queries), threshold, num_points, num_rays, seed, cleanup))
        self.crop, self.volume = crop, volume
        return {query: self.answer(query, threshold) for query in queries}

    def answer(self, query: str, threshold):
        raise NotImplementedError
