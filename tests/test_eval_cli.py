"""The ``o3drf-eval`` CLI: ``f1`` agrees with the library, bad input exits non-zero with a message."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from o3drf_eval.cli import entrypoint
from o3drf_eval.volume import volume_f1


@pytest.fixture()
def box_and_half(tmp_path):
    box = tmp_path / "box.ply"
    half = tmp_path / "half.ply"
    trimesh.creation.box(bounds=np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.0]])).export(box)
    trimesh.creation.box(bounds=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])).export(half)
    return half, box


def _run_in_process(monkeypatch, *args: str) -> int:
    monkeypatch.setattr(sys, "argv", ["o3drf-eval", *args])
    with pytest.raises(SystemExit) as exit_info:
        entrypoint()
    return exit_info.value.code


def test_f1_json_equals_the_library_call(monkeypatch, capsys, tmp_path, box_and_half):
    pred, gt = box_and_half
    out = tmp_path / "results" / "f1.json"
    arguments = ["--pred", str(pred), "--gt", str(gt), "--pitch", "0.1", "--radius", "0.05", "--json", str(out)]
    code = _run_in_process(monkeypatch, "f1", *arguments)
    assert code == 0
    record = json.loads(out.read_text())
    expected = volume_f1(pred, gt, pitch=0.1, radius=0.05)
    assert {key: record[key] for key in expected._fields} == expected._asdict()
    # And the numbers themselves: the half box against the box (see test_volume_f1).
    assert (record["precision"], record["recall"], record["num_pred"], record["num_gt"]) == (1.0, 0.5, 1000, 2000)
    assert (record["pred"], record["gt"], record["pitch"], record["radius"]) == (str(pred), str(gt), 0.1, 0.05)
    printed = capsys.readouterr().out
    assert "precision" in printed and "0.6667" in printed


def test_missing_file_exits_non_zero_naming_it(monkeypatch, capsys, box_and_half, tmp_path):
    _, gt = box_and_half
    missing = tmp_path / "no_such_prediction.ply"
    code = _run_in_process(monkeypatch, "f1", "--pred", str(missing), "--gt", str(gt))
    assert code != 0
    err = capsys.readouterr().err
    assert str(missing) in err and "not found" in err


def test_point_cloud_and_bad_pitch_exit_non_zero(monkeypatch, capsys, box_and_half, tmp_path):
    pred, gt = box_and_half
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).uniform(size=(20, 3))).export(cloud)
    assert _run_in_process(monkeypatch, "f1", "--pred", str(cloud), "--gt", str(gt)) != 0
    assert "point cloud" in capsys.readouterr().err
    assert _run_in_process(monkeypatch, "f1", "--pred", str(pred), "--gt", str(gt), "--pitch", "0") != 0
    assert "--pitch" in capsys.readouterr().err


def test_missing_file_in_a_real_process_prints_no_traceback(box_and_half, tmp_path):
    _, gt = box_and_half
    missing = tmp_path / "absent.ply"
    completed = subprocess.run(
        [sys.executable, "-m", "o3drf_eval.cli", "f1", "--pred", str(missing), "--gt", str(gt)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode != 0
    assert str(missing) in completed.stderr
    assert "Traceback" not in completed.stderr + completed.stdout
