"""Shared fixtures: the real data folder (tests skip when absent) and small synthetic data."""
import logging
import os
import sys
from importlib.machinery import PathFinder
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _test_the_installed_package() -> None:
    """Under `colcon test` pytest runs in the source folder, so `import kinect_slam` would find
    the source tree, which colcon does not build: its native octree helper is compiled into the
    install space. When the source tree has no helper and a sourced workspace (AMENT_PREFIX_PATH)
    installed this package, the suite tests that install, which is what colcon built."""
    if any((REPO / 'kinect_slam' / 'mapping').glob('_octree_native*.so')):
        return
    prefixes = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if not any((prefix / 'share' / 'kinect_slam' / 'package.xml').is_file()
               for prefix in prefixes):
        return
    others = [entry for entry in sys.path
              if not (Path(entry or '.').resolve() == REPO)]
    spec = PathFinder.find_spec('kinect_slam', others)
    if spec is None or not spec.origin:
        return
    installed = Path(spec.origin).resolve()
    if any(installed.is_relative_to(prefix.resolve()) for prefix in prefixes):
        sys.path[:] = others


_test_the_installed_package()


ROOT_LEVEL = logging.getLogger().level  # before any test or fixture ran a command line


@pytest.fixture(autouse=True)
def _root_logging_as_it_was():
    """A command line run in a test (main() with -q, say) sets the root logger's level for the
    process: set it back, so that the next test's caplog sees warnings. To the level of before
    the session, not of before the test: a module fixture's command line runs before this
    fixture starts (small_run's -q left the level at ERROR for the rest of test_report's
    module, and the tests after it that read warnings from caplog saw none)."""
    root = logging.getLogger()
    root.setLevel(ROOT_LEVEL)
    yield
    root.setLevel(ROOT_LEVEL)


SHARED_DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
TEDDY = SHARED_DATA / 'rgbd_dataset_freiburg3_teddy_0-149'
TEDDY_BAG = SHARED_DATA / 'rgbd_dataset_freiburg3_teddy_0-39.bag'
RPY = SHARED_DATA / 'rgbd_dataset_freiburg1_rpy_0-199'


@pytest.fixture(scope='session')
def teddy_folder() -> Path:
    if not (TEDDY / 'rgb.txt').is_file():
        pytest.skip(f'real data not present at {TEDDY}')
    return TEDDY


@pytest.fixture(scope='session')
def rpy_folder() -> Path:
    if not (RPY / 'rgb.txt').is_file():
        pytest.skip(f'real data not present at {RPY}')
    return RPY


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
