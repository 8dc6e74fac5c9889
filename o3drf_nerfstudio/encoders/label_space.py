"""The label backends' embedding space, and the CLIP-like version of it that the realistic supervision uses.

Every direction here is a ``seeded_unit``: a standard-normal vector seeded by the sha256 of a text, so a name
means the same vector on every machine. The clean label vectors (``labels.label_vector``) are
``normalize(g + r_name)``: class vectors nearly orthogonal apart from the shared direction ``g``. CLIP is not
like that: texts that share a word ("red box" / "red ball") or a concept ("sphere" / "marble") are closer to
each other than unrelated texts, every text sits in a narrow cone around a generic direction, and an image
region's embedding is not its name's text embedding (a modality gap, plus view-to-view variation). The
realistic space imitates those three properties:

- text of a class: ``normalize(s g + w mean_words u_word + o r_name) `` where each word's direction
  ``u_word = normalize(r_word + c sum_concepts r_concept)`` (concepts from a small hand-written lexicon,
  ``--pipeline.backends.label-encoder.word-concepts``);
- a generic phrase (LERF's canonical phrases): ``normalize(g + offset r_phrase)``;
- a region of a class in one view: ``normalize(t_name + gap m_name + sigma n_view + beta_view g)``, with
  ``m_name`` a fixed per-class direction (the same in every view: the modality gap), ``n_view`` a fresh
  Gaussian of norm ~1 and ``beta_view >= 0`` a per-view pull towards the generic direction (a crop that shows
  less of its object looks more like "object");
- a region holding several objects (a merged mask): ``normalize(sum_i a_i e_i)`` over their embeddings,
  weighted by area share; a part of an object: ``normalize(e + sigma_part n)``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, UInt8

GENERIC_SEED_NAME = "<o3drf generic direction>"
"""Seeds the direction every label vector shares (not a class name: it has no normalised form)."""


def seeded_unit(seed_text: str, embedding_dim: int) -> Float[np.ndarray, " D"]:
    """``sha256(seed_text)`` as a big-endian integer seeds ``numpy.random.default_rng``; standard normal, unit norm."""
    digest = hashlib.sha256(seed_text.encode("utf-8")).digest()
    vector = np.random.default_rng(int.from_bytes(digest, "big")).standard_normal(embedding_dim)
    return vector / np.linalg.norm(vector)


def image_rng(seed: int, image: UInt8[np.ndarray, "H W 3"], stream: str) -> np.random.Generator:
    """A generator fixed by a config seed, the image's pixels and a stream name (never by global RNG state).

    Seeding by content rather than by file name keeps the draws of a copied or renamed dataset; ``stream``
    keeps the segmenter's and the encoder's draws independent of each other.
    """
    content = stream.encode("utf-8") + repr(image.shape).encode() + np.ascontiguousarray(image).tobytes()
    words = np.frombuffer(hashlib.sha256(content).digest(), dtype=np.uint32)
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *map(int, words)]))


def parse_word_concepts(entries: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """Word concepts from ``word=concept`` entries.

    ``("sphere=round", "marble=round", "marble=glass")`` -> ``{"sphere": ("round",), "marble": ("round", "glass")}``.
    """
    concepts: dict[str, list] = {}
    for entry in entries:
        word, separator, concept = entry.partition("=")
        word, concept = word.strip().lower(), concept.strip().lower()
        if not separator or not word or not concept or " " in word:
            raise ValueError(
                f"word concept {entry!r} is not of the form 'word=concept' (one word, e.g. 'marble=round')"
            )
        concepts.setdefault(word, []).append(concept)
    return {word: tuple(sorted(set(found))) for word, found in concepts.items()}


@dataclass(frozen=True)
class TextSpace:
    """The weights of the realistic text vectors (see the module docstring)."""

    embedding_dim: int
    shared_weight: float
    word_weight: float
    own_weight: float
    concept_weight: float
    generic_phrase_offset: float
    word_concepts: Mapping[str, tuple[str, ...]]

    def word_direction(self, word: str) -> Float[np.ndarray, " D"]:
        vector = seeded_unit(f"word:{word}", self.embedding_dim)
        for concept in self.word_concepts.get(word, ()):
            vector = vector + self.concept_weight * seeded_unit(f"concept:{concept}", self.embedding_dim)
        return vector / np.linalg.norm(vector)

    def text_vector(self, normalised_name: str, generic: bool) -> Float[np.ndarray, " D"]:
        """The unit text vector of an already-normalised name; ``generic`` for a canonical phrase."""
        shared = seeded_unit(GENERIC_SEED_NAME, self.embedding_dim)
        own = seeded_unit(normalised_name, self.embedding_dim)
        if generic:
            vector = shared + self.generic_phrase_offset * own
        else:
            words = normalised_name.split(" ")
            word_sum = np.sum([self.word_direction(word) for word in words], axis=0) / np.sqrt(len(words))
            vector = self.shared_weight * shared + self.word_weight * word_sum + self.own_weight * own
        return vector / np.linalg.norm(vector)


@dataclass(frozen=True)
class RegionNoise:
    """How far a region's embedding strays from its class's text vector (see the module docstring)."""

    seed: int
    object_gap: float
    """Norm of the fixed per-class offset ``m_name`` (the same in every view)."""
    view_noise: float
    """Norm (in expectation) of the per-view Gaussian offset."""
    view_generic: float
    """Scale of the per-view pull towards the generic direction: ``beta = view_generic * |N(0, 1)|``."""
    part_noise: float
    """Norm (in expectation) of the extra offset of a part mask's embedding from its object's."""


def gaussian_offset(rng: np.random.Generator, embedding_dim: int, norm: float) -> Float[np.ndarray, " D"]:
    """An isotropic Gaussian vector whose expected squared norm is ``norm ** 2``."""
    return rng.standard_normal(embedding_dim) * (norm / np.sqrt(embedding_dim))


def object_region_embedding(
    text: Float[np.ndarray, " D"], name: str, noise: RegionNoise, rng: np.random.Generator
) -> Float[np.ndarray, " D"]:
    """One view's embedding of a whole object of class ``name``; draws from ``rng`` in a fixed order."""
    dim = text.shape[0]
    gap = noise.object_gap * seeded_unit(f"gap:{noise.seed}:{name}", dim)
    view = gaussian_offset(rng, dim, noise.view_noise)
    beta = noise.view_generic * abs(float(rng.standard_normal()))
    vector = text + gap + view + beta * seeded_unit(GENERIC_SEED_NAME, dim)
    return vector / np.linalg.norm(vector)


def mixed_embedding(embeddings: Sequence[Float[np.ndarray, " D"]], shares: Sequence[float]) -> Float[np.ndarray, " D"]:
    """``normalize(sum_i a_i e_i)``: a crop holding several objects, each weighted by its share of the area."""
    vector = np.sum([share * embedding for share, embedding in zip(shares, embeddings, strict=True)], axis=0)
    return vector / np.linalg.norm(vector)


def part_embedding(
    whole: Float[np.ndarray, " D"], noise: RegionNoise, rng: np.random.Generator
) -> Float[np.ndarray, " D"]:
    vector = whole + gaussian_offset(rng, whole.shape[0], noise.part_noise)
    return vector / np.linalg.norm(vector)
