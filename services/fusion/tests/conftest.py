"""Fixtures for fusion's tests: real frames with ground truth from ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

KITCHEN = "rgbd_7scenes_redkitchen_seq01_f000-149"
LIVINGROOM = "rgbd_aicl_livingroom1_open3d"


@pytest.fixture(scope="session")
def kitchen(shared_data: Path):
    from telepick.datasets import read_dataset

    return read_dataset(shared_data / KITCHEN)


@pytest.fixture(scope="session")
def livingroom(shared_data: Path):
    from telepick.datasets import read_dataset

    return read_dataset(shared_data / LIVINGROOM)
