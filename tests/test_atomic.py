"""The project's one atomic writer: whole files or none, fsynced, named by their writer, shared by every package."""

import os
import stat

import pytest

import o3drf_eval.atomic as eval_atomic
from o3drf_nerfstudio import atomic
from o3drf_nerfstudio.targets import cache, lazy_backends


def test_every_package_writes_through_the_one_writer():
    assert eval_atomic.write_bytes_atomic is atomic.write_bytes_atomic
    assert eval_atomic.write_text_atomic is atomic.write_text_atomic
    assert cache.atomic_file is atomic.atomic_file and lazy_backends.atomic_file is atomic.atomic_file


def test_a_write_replaces_the_file_whole_and_fsyncs_before_the_rename(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "report.json"
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))[1])
    assert atomic.write_text_atomic(path, "first") == path
    atomic.write_bytes_atomic(path, b"second")
    assert path.read_bytes() == b"second" and events == ["fsync", "replace", "fsync", "replace"]
    assert [p.name for p in path.parent.iterdir()] == ["report.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "mesh.ply"
    atomic.write_bytes_atomic(path, b"old")
    with pytest.raises(RuntimeError, match="interrupted"), atomic.atomic_file(path) as file:
        file.write(b"half a new")
        raise RuntimeError("interrupted")
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["mesh.ply"]


def test_the_temp_file_names_its_writer_and_the_result_has_the_umask_permissions(tmp_path):
    path = tmp_path / "entry.npz"
    with atomic.atomic_file(path) as file:
        (temporary,) = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        match = atomic.TEMP_NAME.match(temporary.name)
        assert match and match["target"] == "entry.npz" and match["pid"] == str(os.getpid())
        assert match["host"] == atomic.HOST
        file.write(b"x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # mkstemp alone would leave 0600
