"""Atomic file writes for ``o3drf_eval``: the project's one writer, ``o3drf_nerfstudio.atomic`` (fsynced)."""

from o3drf_nerfstudio.atomic import atomic_file, write_bytes_atomic, write_text_atomic

__all__ = ["atomic_file", "write_bytes_atomic", "write_text_atomic"]
