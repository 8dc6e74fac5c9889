"""The files ``o3drf-export`` writes: one name per exact query text, and a manifest of what a run wrote.

A query's files are ``<slug>_<hash>_points.ply`` and ``<slug>_<hash>_mesh.ply``: the slug (lower-case ASCII
words, at most 40 characters, ``query`` when the text has none, e.g. a non-Latin query) keeps them readable,
the first 8 hex digits of the SHA-256 of the exact query text keep them apart ("red box", "Red Box" and
"red-box" are three queries with three sets of files), and the bounded length keeps a 300-character query
under the file-name limit. ``manifest.json`` lists what the run wrote, per query.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

from o3drf_eval.atomic import write_text_atomic

MAX_SLUG_CHARS = 40
QUERY_HASH_CHARS = 8
MANIFEST_NAME = "manifest.json"


def query_slug(query: str) -> str:
    """Lower-case ASCII words of the query joined by ``_``, at most 40 characters (``query`` when none)."""
    slug = re.sub(r"[^a-z0-9]+", "_", query.strip().lower()).strip("_")
    return slug[:MAX_SLUG_CHARS].rstrip("_") or "query"


def export_stem(query: str) -> str:
    """``<slug>_<8 hex digits of sha256(query)>``: distinct for distinct query texts, at most 49 characters."""
    digest = hashlib.sha256(query.encode("utf-8")).hexdigest()[:QUERY_HASH_CHARS]
    return f"{query_slug(query)}_{digest}"


def points_path(folder: Path, query: str) -> Path:
    return Path(folder) / f"{export_stem(query)}_points.ply"


def mesh_path(folder: Path, query: str) -> Path:
    return Path(folder) / f"{export_stem(query)}_mesh.ply"


def write_manifest(folder: Path, run: dict[str, Any], queries: list[dict[str, Any]]) -> Path:
    """``<folder>/manifest.json`` (atomically): the run's settings and, per query, what was written (file
    names relative to the folder), replacing an earlier run's manifest."""
    record = {**run, "complete": all(entry.get("mesh") for entry in queries), "queries": queries}
    return write_text_atomic(Path(folder) / MANIFEST_NAME, json.dumps(record, indent=2, ensure_ascii=False) + "\n")
