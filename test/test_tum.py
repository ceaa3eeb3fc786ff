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


def test_one_odd_sized_first_image_is_skipped_not_the_sequence(tmp_path,
                                                               small_synthetic_folder):
    """The sequence's size is the one most of its first colour images have. Before, it was
    the first readable image's: a 160x120 frame 0 (and its depth) made every other frame
    'differs from the sequence', and the run tracked that one frame."""
    folder = copy_folder(small_synthetic_folder, tmp_path / 'odd')
    rgb_names = sorted((folder / 'rgb').iterdir())
    depth_names = sorted((folder / 'depth').iterdir())
    for path in (rgb_names[0], depth_names[0]):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), cv2.resize(image, (160, 120), interpolation=cv2.INTER_NEAREST))
    sequence = TumSequence(folder, intrinsics=Intrinsics(262.5, 262.5, 159.5, 119.5))
    frames = list(sequence)
    assert (sequence.intrinsics.width, sequence.intrinsics.height) == (320, 240)
    assert len(frames) == 19 and len(sequence.skipped) == 1
    assert rgb_names[0].name in sequence.skipped[0] and '160x120' in sequence.skipped[0]


def test_a_fifo_or_an_impossible_png_header_is_a_skipped_frame(tmp_path,
                                                               small_synthetic_folder):
    """A named pipe where a PNG should be was opened and read for ever (Ctrl-C could not
    end the run); a header claiming 16384x16384 in a few kB had the decoder allocate 768 MB
    first. Both are now refused before any read or allocation, one line naming the file."""
    import os
    import zlib
    folder = copy_folder(small_synthetic_folder, tmp_path / 'hostile')
    rgb_names = sorted((folder / 'rgb').iterdir())
    rgb_names[3].unlink()
    os.mkfifo(rgb_names[3])
    chunks = png_chunks(rgb_names[5].read_bytes())
    ihdr = (16384).to_bytes(4, 'big') * 2 + chunks[0][1][8:]
    rgb_names[5].write_bytes(png_file([(b'IHDR', ihdr)] + chunks[1:]))
    assert zlib.crc32(b'IHDR' + ihdr) == int.from_bytes(rgb_names[5].read_bytes()[29:33], 'big')
    sequence = TumSequence(folder, intrinsics=Intrinsics(262.5, 262.5, 159.5, 119.5))
    frames = list(sequence)  # returns: the FIFO is not opened
    assert len(frames) == 18 and len(sequence.skipped) == 2
    assert sequence.skipped[0].endswith(f'{rgb_names[3].name}: not a regular file')
    assert ('PNG header says 16384x16384, more than its' in sequence.skipped[1]
            and rgb_names[5].name in sequence.skipped[1])


def test_no_readable_first_colour_image_names_the_first_and_why(tmp_path,
                                                                small_synthetic_folder):
    folder = copy_folder(small_synthetic_folder, tmp_path / 'unreadable')
    rgb_names = sorted((folder / 'rgb').iterdir())
    for path in rgb_names:
        path.write_bytes(b'not a png')
    with pytest.raises(DataError, match=rf'none of the first 20 colour images can be read '
                                        rf'\(the first: .*{rgb_names[0].name}: not a readable'):
        TumSequence(folder)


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


# --- the native PNG decoder (io/png_native) ------------------------------------------------

def png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    """(type, body) of each chunk of a PNG file."""
    chunks, at = [], 8
    while at < len(data):
        length = int.from_bytes(data[at:at + 4], 'big')
        chunks.append((data[at + 4:at + 8], data[at + 8:at + 8 + length]))
        at += 12 + length
    return chunks


def png_file(chunks, bad_crc: bytes = b'') -> bytes:
    """A PNG file of these chunks, each with its CRC (wrong for the chunk type bad_crc)."""
    import zlib
    out = b'\x89PNG\r\n\x1a\n'
    for kind, body in chunks:
        crc = zlib.crc32(kind + body) ^ (1 if kind == bad_crc else 0)
        out += len(body).to_bytes(4, 'big') + kind + body + crc.to_bytes(4, 'big')
    return out


def opencv_image(data: bytes, colour: bool):
    flags = cv2.IMREAD_COLOR_RGB if colour else cv2.IMREAD_UNCHANGED
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def test_the_png_helper_decodes_as_opencv_does(tmp_path):
    """The native decoder gives OpenCV's pixels: the real colour and depth PNGs of teddy and
    fr1/rpy (OpenCV's own PNGs without ../shared/data), and images of 1x1 to 67x41 pixels
    written with each row filter and mixes of them (OpenCV writes the sub filter alone),
    with the image data split over several IDAT chunks and text chunks around them."""
    from conftest import SHARED_DATA
    from kinect_slam.io import png_native
    from kinect_slam.io.images import read_color, read_raw_depth
    assert png_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    decoder = png_native.helper()
    assert decoder is not None, 'libdeflate.so.0 missing? (./run.sh setup installs libdeflate0)'
    files = sorted(SHARED_DATA.glob('*/rgb/*.png'))[::40] + sorted(
        SHARED_DATA.glob('*/depth/*.png'))[::40]
    if not files:  # OpenCV's PNGs of a synthetic frame
        from kinect_slam.datasets.synthetic import SyntheticSequence
        frame = SyntheticSequence(num_frames=2, noise=True, width=160, height=120).render(1)
        cv2.imwrite(str(tmp_path / 'rgb.png'), frame.rgb[:, :, ::-1])
        cv2.imwrite(str(tmp_path / 'depth.png'), (frame.depth_m * 5000).astype(np.uint16))
        files = [tmp_path / 'rgb.png', tmp_path / 'depth.png']
    assert len(files) >= 2
    for path in files:
        data = path.read_bytes()
        colour = 'depth' not in path.name and 'depth' not in path.parent.name
        found = decoder.decode(np.frombuffer(data, np.uint8))
        expected = opencv_image(data, colour)
        assert found is not None and found.dtype == expected.dtype
        np.testing.assert_array_equal(found, expected)
        read = read_color(path) if colour else read_raw_depth(path)
        np.testing.assert_array_equal(read, expected)
    rng = np.random.default_rng(7)
    for height, width in ((1, 1), (1, 9), (13, 1), (41, 67), (32, 32)):
        smooth = np.add.outer(np.arange(height) * 5, np.arange(width) * 3)
        colour = np.stack([smooth % 256, rng.integers(0, 256, smooth.shape),
                           smooth * 7 % 256], axis=2).astype(np.uint8)
        depth = (smooth * 211 + rng.integers(0, 3000, smooth.shape)).astype(np.uint16)
        depth[::3, ::2] = 0
        for image in (colour, depth):
            for filters in ((0,), (1,), (2,), (3,), (4,), (4, 3, 2, 1, 0), (2, 4, 4, 3, 1)):
                data = png_native.encode_png(image, filters)
                found = decoder.decode(np.frombuffer(data, np.uint8))
                assert found is not None, (image.shape, filters)
                np.testing.assert_array_equal(found, image)
                np.testing.assert_array_equal(found, opencv_image(data, image.ndim == 3))
    chunks = png_chunks(png_native.encode_png(colour, (4, 1, 3)))
    stream = chunks[1][1]
    stamp = (2026).to_bytes(2, 'big') + bytes([12, 24, 4, 0, 0])
    split = [chunks[0], (b'tEXt', b'Comment\x00split'), (b'IDAT', stream[:5]),
             (b'IDAT', stream[5:300]), (b'IDAT', stream[300:]), (b'tIME', stamp), chunks[2]]
    data = png_file(split)
    np.testing.assert_array_equal(decoder.decode(np.frombuffer(data, np.uint8)), colour)
    np.testing.assert_array_equal(opencv_image(data, True), colour)


@pytest.mark.parametrize('damage', [
    'crc', 'truncated', 'filter 5', 'short data', 'long data', 'no IEND', 'interlaced',
    'palette', 'rgba', 'grey 8', 'rgb 16', 'tRNS', 'gAMA', 'unknown chunk', 'split IDAT',
    'not a png'])
def test_the_png_helper_leaves_other_and_damaged_files_to_opencv(tmp_path, damage):
    """Files the decoder does not take (other formats, chunks that change the pixels) and
    damaged ones it declines, and read_color / read_raw_depth then give what OpenCV gives: its
    image, or its error naming the file."""
    import zlib

    from kinect_slam.io import png_native
    from kinect_slam.io.images import read_color, read_raw_depth
    decoder = png_native.helper()
    assert decoder is not None
    rng = np.random.default_rng(3)
    colour = rng.integers(0, 256, (12, 10, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (12, 10)).astype(np.uint16)
    chunks = png_chunks(png_native.encode_png(colour, (1, 4)))
    header = bytearray(chunks[0][1])
    raw = zlib.decompress(chunks[1][1])
    crc, data = b'', None
    if damage == 'crc':
        crc = b'IDAT'
    elif damage == 'truncated':
        chunks[1] = (b'IDAT', chunks[1][1][:-9])
    elif damage == 'filter 5':
        chunks[1] = (b'IDAT', zlib.compress(b'\x05' + raw[1:]))
    elif damage in ('short data', 'long data'):
        chunks[1] = (b'IDAT', zlib.compress(raw[:-4] if damage == 'short data' else raw + raw))
    elif damage == 'no IEND':
        chunks = chunks[:2]
    elif damage == 'interlaced':
        header[12] = 1
    elif damage == 'palette':  # 8-bit indices into 256 grey entries
        header[9] = 3
        rows = b''.join(b'\x00' + row.tobytes() for row in colour[:, :, 0])
        chunks[1:2] = [(b'PLTE', bytes(np.repeat(np.arange(256, dtype=np.uint8), 3))),
                       (b'IDAT', zlib.compress(rows))]
    elif damage in ('rgba', 'grey 8', 'rgb 16'):  # valid files of other formats
        other = {'rgba': np.dstack([colour, colour[:, :, :1]]), 'grey 8': colour[:, :, 0],
                 'rgb 16': np.dstack([depth] * 3)}[damage]
        data = cv2.imencode('.png', other)[1].tobytes()
    elif damage == 'tRNS':
        chunks.insert(1, (b'tRNS', bytes(6)))
    elif damage == 'gAMA':
        chunks.insert(1, (b'gAMA', (45455).to_bytes(4, 'big')))
    elif damage == 'unknown chunk':
        chunks.insert(1, (b'abCd', b'data'))
    elif damage == 'split IDAT':  # IDAT chunks that are not consecutive
        stream = chunks[1][1]
        chunks[1:2] = [(b'IDAT', stream[:20]), (b'tEXt', b'a\x00b'), (b'IDAT', stream[20:])]
    elif damage == 'not a png':
        data = cv2.imencode('.bmp', colour)[1].tobytes()
    chunks[0] = (b'IHDR', bytes(header))
    if data is None:
        data = png_file(chunks, crc)
    assert decoder.decode(np.frombuffer(data, np.uint8)) is None
    path = tmp_path / 'image.png'
    path.write_bytes(data)
    for read, colour_read in ((read_color, True), (read_raw_depth, False)):
        expected = opencv_image(data, colour_read)
        if expected is not None and (colour_read or (expected.ndim == 2 and expected.dtype in (
                np.uint16, np.float32))):
            np.testing.assert_array_equal(read(path), expected)
        else:
            with pytest.raises(DataError, match='image.png'):
                read(path)


def test_without_the_png_helper_opencv_decodes(monkeypatch, caplog, small_synthetic_folder):
    """A helper built from another interface version is refused with one warning; OpenCV
    decodes the same frames."""
    import logging

    from kinect_slam.io import png_native
    from kinect_slam.native import loaded_once
    expected = [frame for _, frame in zip(range(2), TumSequence(small_synthetic_folder))]
    monkeypatch.setattr(png_native, 'helper', loaded_once(
        png_native._load, 'PNG decoding: native helper unavailable (%s)'))
    monkeypatch.setattr(png_native, 'ABI', png_native.ABI + 1)
    with caplog.at_level(logging.WARNING, logger='kinect_slam.io.png_native'):
        found = [frame for _, frame in zip(range(2), TumSequence(small_synthetic_folder))]
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and 'another version of its source' in warnings[0]
    for a, b in zip(found, expected):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
