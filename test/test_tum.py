"""TUM folder reader: association, intrinsics presets, depth scale, bad input."""
import shutil

import cv2
import numpy as np
import pytest

from kinect_slam.datasets import open_sequence
from kinect_slam.datasets.tum import TumSequence, intrinsics_for_folder
from kinect_slam.errors import DataError
from kinect_slam.types import TUM_INTRINSICS, Intrinsics


def copy_folder(source, target):
    shutil.copytree(source, target)
    return target


def test_reads_synthetic_folder_exactly(small_synthetic_folder):
    from kinect_slam.datasets.synthetic import SyntheticSequence
    truth = SyntheticSequence(num_frames=20, width=320, height=240)
    sequence = TumSequence(small_synthetic_folder)
    assert len(sequence) == 20
    frames = list(sequence)
    assert [f.stamp for f in frames] == pytest.approx(list(truth.groundtruth.stamps), abs=1e-6)
    reference = truth.render(3)
    np.testing.assert_array_equal(frames[3].rgb, reference.rgb)
    # 16-bit PNG at 5000 units per metre: 0.1 mm quantization
    np.testing.assert_allclose(frames[3].depth_m, reference.depth_m, atol=1.01e-4)
    assert (frames[3].depth_m == 0).sum() == (reference.depth_m == 0).sum()
    assert sequence.groundtruth is not None and len(sequence.groundtruth) == 20
    # 320x240 images without a calibration: the 640x480 Kinect calibration scaled to them, the
    # synthetic camera exactly (the unscaled one put the principal point at the image's edge)
    assert sequence.intrinsics == truth.intrinsics


def test_association_window(small_synthetic_folder):
    # depth is written 5 ms after colour: a 1 ms window pairs nothing
    with pytest.raises(DataError, match='no colour/depth pair'):
        TumSequence(small_synthetic_folder, max_diff=0.001)


def test_intrinsics_presets_and_override(tmp_path, small_synthetic_folder):
    for sensor, expected in TUM_INTRINSICS.items():
        assert intrinsics_for_folder(tmp_path / f'rgbd_dataset_{sensor}_desk') == expected
    override = Intrinsics(300, 300, 160, 120)
    sequence = TumSequence(small_synthetic_folder, intrinsics=override)
    assert sequence.intrinsics.fx == 300 and sequence.intrinsics.width == 320
    with pytest.raises(DataError, match='principal point'):
        TumSequence(small_synthetic_folder, intrinsics=Intrinsics(300, 300, 900, 120))
    # fr1 and fr2 images are not undistorted: their presets carry the published distortion
    assert TUM_INTRINSICS['freiburg1'].distortion[0] == 0.2624
    assert TUM_INTRINSICS['freiburg2'].distorted and not TUM_INTRINSICS['freiburg3'].distorted
    assert TUM_INTRINSICS['freiburg1'].scaled(320, 240).distortion == \
        TUM_INTRINSICS['freiburg1'].distortion


def test_intrinsics_with_distortion_from_the_command_line():
    camera = Intrinsics.parse('517.3,516.5,318.6,255.3,0.2624,-0.9531,-0.0054,0.0026,1.1633')
    assert camera.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    assert Intrinsics.parse('500,500,320,240,0.1,0,0,0', 640, 480).distortion == (0.1, 0, 0, 0)
    assert Intrinsics.parse('500,500,320,240').distortion == ()
    for text in ('500,500,320,240,0.1', '500,500,320,240,0.1,0,0,nan', '500,500,320'):
        with pytest.raises(DataError, match='--intrinsics'):
            Intrinsics.parse(text)


def test_depth_scale_override(small_synthetic_folder):
    default = next(iter(TumSequence(small_synthetic_folder)))
    halved = next(iter(TumSequence(small_synthetic_folder, depth_scale=10000)))
    np.testing.assert_allclose(halved.depth_m, default.depth_m / 2, rtol=1e-6)


def test_bad_frames_are_skipped_and_counted(tmp_path, small_synthetic_folder):
    folder = copy_folder(small_synthetic_folder, tmp_path / 'broken')
    rgb_names = sorted((folder / 'rgb').iterdir())
    rgb_names[2].write_bytes(b'not a png')  # corrupt colour
    depth_names = sorted((folder / 'depth').iterdir())
    depth_names[5].unlink()  # missing depth
    cv2.imwrite(str(depth_names[7]), np.zeros((10, 10), np.uint16))  # size mismatch
    sequence = TumSequence(folder)
    frames = list(sequence)
    assert len(frames) == 17
    assert len(sequence.skipped) == 3
    assert rgb_names[2].name in sequence.skipped[0]
    assert depth_names[5].name in sequence.skipped[1]
    assert 'differs' in sequence.skipped[2]


def test_rows_out_of_order_are_sorted_and_repeated_stamps_dropped(tmp_path,
                                                                   small_synthetic_folder):
    reference = TumSequence(small_synthetic_folder)
    folder = copy_folder(small_synthetic_folder, tmp_path / 'shuffled')
    lines = [line for line in (folder / 'rgb.txt').read_text().splitlines()
             if not line.startswith('#')]
    lines[5], lines[6] = lines[6], lines[5]  # two rows swapped
    lines.insert(2, lines[15])  # one row far out of order (as from a clock jump)
    del lines[16]
    lines.append(lines[9].split()[0] + ' rgb/duplicate.png')  # a stamp seen before
    (folder / 'rgb.txt').write_text('\n'.join(lines) + '\n')
    sequence = TumSequence(folder)
    # only the repeated stamp costs a frame, and it is counted as a skip
    assert len(sequence) == len(reference) == 20
    assert [pair[1] for pair in sequence._pairs] == [pair[1] for pair in reference._pairs]
    assert len(sequence.skipped) == 1 and 'seen before' in sequence.skipped[0]


def test_float_depth_images_are_metres(tmp_path, small_synthetic_folder):
    """A 32-bit float depth image (TIFF) holds metres; NaN and negative depths become 0."""
    folder = copy_folder(small_synthetic_folder, tmp_path / 'float')
    reference = next(iter(TumSequence(small_synthetic_folder)))
    lines = (folder / 'depth.txt').read_text().splitlines()
    stamp, name = next(line.split() for line in lines if not line.startswith('#'))
    depth = reference.depth_m.copy()
    depth[0, :10], depth[1, :10] = np.nan, -1.0
    cv2.imwrite(str(folder / 'depth' / 'float.tiff'), depth)
    (folder / 'depth.txt').write_text('\n'.join(
        f'{stamp} depth/float.tiff' if line.split()[1:] == [name] else line for line in lines))
    frame = next(iter(TumSequence(folder)))
    expected = reference.depth_m.copy()
    expected[:2, :10] = 0
    np.testing.assert_array_equal(frame.depth_m, expected)


@pytest.mark.parametrize('damage, message', [
    (lambda f: (f / 'rgb.txt').unlink(), 'rgb.txt: missing'),
    (lambda f: (f / 'depth.txt').write_text('# only comments\n'), 'depth.txt: no entries'),
    (lambda f: (f / 'rgb.txt').write_text('abc rgb/x.png\n'), 'rgb.txt:1'),
])
def test_broken_folders_raise_one_clear_error(tmp_path, small_synthetic_folder, damage, message):
    folder = copy_folder(small_synthetic_folder, tmp_path / 'bad')
    damage(folder)
    with pytest.raises(DataError, match=message):
        TumSequence(folder)


def test_open_sequence_dispatch(tmp_path, small_synthetic_folder):
    assert isinstance(open_sequence(small_synthetic_folder), TumSequence)
    with pytest.raises(DataError, match='no such file'):
        open_sequence(tmp_path / 'nothing')
    (tmp_path / 'file.txt').write_text('x')
    with pytest.raises(DataError, match='not a TUM folder or a bag'):
        open_sequence(tmp_path / 'file.txt')
    with pytest.raises(DataError, match='unknown synthetic'):
        open_sequence('synthetic:spiral')


def test_real_teddy_folder(teddy_folder):
    sequence = TumSequence(teddy_folder)
    assert sequence.intrinsics == TUM_INTRINSICS['freiburg3']
    assert len(sequence) == 147
    frame = next(iter(sequence))
    assert frame.rgb.shape == (480, 640, 3) and frame.depth_m.dtype == np.float32
    assert 0.5 < np.median(frame.depth_m[frame.depth_m > 0]) < 4.0
