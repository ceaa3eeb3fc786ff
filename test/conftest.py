"""Shared fixtures: the real data folder (tests skip when absent) and small synthetic data."""
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
TEDDY = SHARED_DATA / 'rgbd_dataset_freiburg3_teddy_0-149'
TEDDY_BAG = SHARED_DATA / 'rgbd_dataset_freiburg3_teddy_0-39.bag'


@pytest.fixture(scope='session')
def teddy_folder() -> Path:
    if not (TEDDY / 'rgb.txt').is_file():
        pytest.skip(f'real data not present at {TEDDY}')
    return TEDDY


@pytest.fixture(scope='session')
def teddy_bag() -> Path:
    if not TEDDY_BAG.is_file():
        pytest.skip(f'real data not present at {TEDDY_BAG}')
    return TEDDY_BAG


@pytest.fixture(scope='session')
def small_synthetic_folder(tmp_path_factory) -> Path:
    """A 20-frame 320x240 synthetic sequence written as a TUM folder (exact ground truth)."""
    from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
    out = tmp_path_factory.mktemp('synthetic') / 'small'
    return write_tum_folder(SyntheticSequence(num_frames=20, width=320, height=240), out)


SMALL_INTRINSICS = '262.5,262.5,159.5,119.5'  # the 320x240 synthetic camera


@pytest.fixture(scope='session')
def small_run(tmp_path_factory, small_synthetic_folder) -> Path:
    """A run folder (with its saved map, octree and cloud) of the small synthetic sequence."""
    from kinect_slam.cli import main
    out = tmp_path_factory.mktemp('small_run')
    assert main(['run', str(small_synthetic_folder), '--out', str(out), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure']) == 0
    return out
