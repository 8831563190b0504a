"""``telepick fuse`` and ``telepick bench registration`` end to end on the living room."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from telepick.cli import main
from telepick.datasets import read_trajectory

LIVINGROOM = "rgbd_aicl_livingroom1_open3d"


def test_fuse_writes_trajectory_cloud_and_mesh(shared_data: Path, tmp_path: Path, capsys) -> None:
    trajectory, cloud, mesh = tmp_path / "t.txt", tmp_path / "c.ply", tmp_path / "m.ply"
    code = main(
        [
            "fuse", str(shared_data / LIVINGROOM), "--max-frames", "3", "--stride", "2",
            "--trajectory", str(trajectory), "--cloud", str(cloud), "--mesh", str(mesh), "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_ok"] == 3 and summary["registered_to"] == "model"
    assert summary["rpe"]["pairs"] == 2 and summary["rpe"]["translation_rmse_m"] < 2e-3
    stamps, poses = read_trajectory(trajectory)
    np.testing.assert_allclose(stamps, [0.0, 2 / 30, 4 / 30], atol=1e-6)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    assert cloud.stat().st_size > 1000 and mesh.stat().st_size > 1000


def test_bench_registration_json(shared_data: Path, capsys) -> None:
    assert main(["bench", "registration", str(shared_data / LIVINGROOM), "--max-pairs", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    (sequence,) = report["sequences"]
    methods = {m["method"]: m for m in sequence["methods"]}
    assert set(methods) == {"telepick", "o3d-point-to-point", "o3d-point-to-plane", "o3d-colored"}
    assert sequence["pairs"] == 1 and methods["telepick"]["translation_rmse_m"] < 2e-3
    assert set(sequence["ours_over_o3d_colored"]) == {"translation_rmse", "rotation_rmse", "time"}
