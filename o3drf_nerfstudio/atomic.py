"""Atomic file writes, the project's one writer: a reader (or a killed run) sees a whole file or none.

The data go to a temporary file in the destination's folder, are flushed and fsynced, and the file is renamed
over the destination (``os.replace`` is atomic on one file system; without the fsync a crash soon after the rename
could leave an empty file under the final name). On any error the temporary file is removed. Its name carries
this host and PID (``TEMP_NAME``) so that a folder's owner can tell a dead writer's leftovers from a live writer's
work in progress (``targets.cache.remove_stale_temp_files``). The file gets the permissions a plain ``open`` would
give it (``mkstemp`` creates it 0600).
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

HOST = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname()) or "host"
TEMP_NAME = re.compile(r"^\.(?P<target>.+)\.(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)\.[^.]+\.tmp$")
"""``.<target name>.<host>-<pid>.<random>.tmp``, as ``atomic_file`` names its temp files."""


def _default_file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file that appears at ``path`` complete or not at all (temp file beside it, fsync, ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}.{HOST}-{os.getpid()}."
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, _default_file_mode())
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_file(path) as file:
        file.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"))
