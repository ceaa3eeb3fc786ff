"""Tests of kinect_slam.frontend.surf on synthetic images with known truth, plus one real frame."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from kinect_slam.errors import ConfigError, FrameError
from kinect_slam.frontend.features import select_grid
from kinect_slam.frontend.surf import (RESPONSE_SCALE, Surf, SurfKeypoints, _centred_integral,
                                       _DiagonalHessian, _descriptor, _hessian_determinant,
                                       _integral, _orientation, create_surf, filter_size)

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
TEDDY_RGB = DATA / 'rgbd_dataset_freiburg3_teddy_0-149' / 'rgb'


def opencv_has_surf() -> bool:
    try:
        cv2.xfeatures2d.SURF_create()
    except (cv2.error, AttributeError):
        return False
    return True


def gaussian_blob(shape, centre, sigma, amplitude=150.0, background=50.0) -> np.ndarray:
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    r2 = (x - centre[0]) ** 2 + (y - centre[1]) ** 2
    return (background + amplitude * np.exp(-r2 / (2 * sigma ** 2))).astype(np.float32)


def textured_image(size=256, seed=0) -> np.ndarray:
    """Smooth random texture with blobs: many keypoints, none near the border."""
    rng = np.random.default_rng(seed)
    image = np.full((size, size), 110.0, np.float32)
    y, x = np.mgrid[0:size, 0:size]
    for _ in range(60):
        cx, cy = rng.uniform(0.15 * size, 0.85 * size, 2)
        sigma = rng.uniform(2.5, 7.0)
        amplitude = rng.choice([-1, 1]) * rng.uniform(40, 90)
        image += amplitude * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
    noise = cv2.GaussianBlur(rng.normal(0, 25, (size, size)).astype(np.float32), (0, 0), 1.5)
    return np.clip(image + noise, 0, 255).astype(np.float32)


def rotate(image: np.ndarray, angle_deg: float):
    """Image rotated about its centre (counter-clockwise on screen for angle > 0), and the 2x3
    map from the original's pixels to the rotated image's."""
    height, width = image.shape
    M = cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), angle_deg, 1.0)
    rotated = cv2.warpAffine(image, M, (width, height), flags=cv2.INTER_CUBIC,
                             borderMode=cv2.BORDER_REFLECT)
    return rotated, M


def map_points(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ M[:, :2].T + M[:, 2]


def box_kernels(size: int):
    """Dense Dxx, Dyy, Dxy box kernels of filter size L (Bay et al., fig. 1)."""
    lobe, half = size // 3, (size - 1) // 2
    dyy = np.zeros((size, size))
    columns = slice(half - lobe + 1, half + lobe)              # 2l - 1 wide
    dyy[:lobe, columns] = 1
    dyy[lobe:2 * lobe, columns] = -2
    dyy[2 * lobe:, columns] = 1
    dxy = np.zeros((size, size))
    dxy[half - lobe:half, half - lobe:half] = 1
    dxy[half + 1:half + lobe + 1, half + 1:half + lobe + 1] = 1
    dxy[half - lobe:half, half + 1:half + lobe + 1] = -1
    dxy[half + 1:half + lobe + 1, half - lobe:half] = -1
    return dyy.T, dyy, dxy


# --- detector -----------------------------------------------------------------------------------

def test_filter_sizes_follow_the_paper():
    assert [filter_size(0, i) for i in range(4)] == [9, 15, 21, 27]
    assert [filter_size(1, i) for i in range(4)] == [15, 27, 39, 51]
    assert [filter_size(2, i) for i in range(4)] == [27, 51, 75, 99]
    assert [filter_size(3, i) for i in range(4)] == [51, 99, 147, 195]


@pytest.mark.parametrize('size, step', [(9, 1), (15, 1), (27, 2), (51, 4)])
def test_hessian_determinant_equals_dense_box_filters(size, step):
    rng = np.random.default_rng(size)
    image = rng.integers(0, 256, (70, 83)).astype(np.uint8)
    det = _hessian_determinant(_integral(image), size, step, image.shape)
    kernel_xx, kernel_yy, kernel_xy = box_kernels(size)
    half = (size - 1) // 2
    area = float(size * size)
    checked = 0
    for row in range(det.shape[0]):
        for col in range(det.shape[1]):
            y, x = row * step, col * step
            window = image[y - half:y + half + 1, x - half:x + half + 1].astype(float)
            if y < half or x < half or window.shape != (size, size):
                assert det[row, col] == 0
                continue
            dxx = (kernel_xx * window).sum() / area
            dyy = (kernel_yy * window).sum() / area
            dxy = (kernel_xy * window).sum() / area
            expected = RESPONSE_SCALE * (dxx * dyy - (0.9 * dxy) ** 2)
            assert det[row, col] == pytest.approx(expected, rel=1e-4, abs=1e-2)
            checked += 1
    assert checked > 0


@pytest.mark.parametrize('sigma, centre', [(4.0, (70.3, 64.6)), (6.0, (80.0, 75.5)),
                                           (9.0, (100.7, 96.2))])
@pytest.mark.parametrize('polarity', [1.0, -1.0])
def test_blob_found_at_its_centre_and_scale(sigma, centre, polarity):
    image = gaussian_blob((200, 200), centre, sigma, amplitude=polarity * 120.0,
                          background=130.0)
    keypoints = Surf(hessian_threshold=50.0, max_features=1).detect(image)
    assert len(keypoints) == 1
    np.testing.assert_allclose(keypoints.xy[0], centre, atol=0.25)
    # Scale-normalized box-filter det(H) of a Gaussian blob peaks at s ~ 0.72 sigma with
    # s = 1.2 L / 9 (Gaussian derivatives would peak at s = sigma; the box shapes differ).
    assert 0.62 * sigma < keypoints.scale[0] < 0.82 * sigma
    assert keypoints.size[0] == pytest.approx(keypoints.scale[0] * 9 / 1.2)


def test_blob_scale_is_covariant():
    scales = []
    for sigma in (4.0, 8.0):
        image = gaussian_blob((240, 240), (120.0, 120.0), sigma)
        scales.append(Surf(hessian_threshold=50.0, max_features=1).detect(image).scale[0])
    assert scales[1] / scales[0] == pytest.approx(2.0, rel=0.1)


def test_no_keypoints_in_flat_image():
    keypoints, descriptors = Surf().detect_and_compute(np.full((120, 160), 90, np.uint8))
    assert keypoints == []
    assert descriptors.shape == (0, 64) and descriptors.dtype == np.float32


def test_image_smaller_than_the_filters():
    keypoints, descriptors = Surf().detect_and_compute(np.zeros((12, 12), np.uint8))
    assert keypoints == [] and descriptors.shape == (0, 64)


# --- keypoint fields, options ----------------------------------------------------------------

def test_keypoint_fields_and_descriptor_norm():
    image = textured_image()
    keypoints, descriptors = Surf(hessian_threshold=100.0).detect_and_compute(image)
    assert len(keypoints) > 20
    assert descriptors.shape == (len(keypoints), 64) and descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    responses = [kp.response for kp in keypoints]
    assert responses == sorted(responses, reverse=True)
    assert min(responses) > 100.0
    for kp in keypoints:
        assert 0 <= kp.pt[0] <= 255 and 0 <= kp.pt[1] <= 255
        assert 0 <= kp.angle < 360
        assert kp.size >= 9 and kp.octave in (0, 1, 2, 3)


def test_max_features_keeps_the_strongest():
    image = textured_image()
    everything = Surf(hessian_threshold=100.0, max_features=0).detect(image)
    assert len(everything) > 30
    strongest = Surf(hessian_threshold=100.0, max_features=25).detect(image)
    assert len(strongest) == 25
    np.testing.assert_array_equal(strongest.response, np.sort(everything.response)[::-1][:25])


def test_mask_is_honoured():
    image = textured_image()
    mask = np.zeros(image.shape, np.uint8)
    mask[:, :128] = 255
    keypoints = Surf(hessian_threshold=100.0, max_features=0).detect(image, mask)
    everything = Surf(hessian_threshold=100.0, max_features=0).detect(image)
    assert len(keypoints) > 5
    assert np.all(np.rint(keypoints.xy[:, 0]) < 128)
    assert len(keypoints) == np.sum(np.rint(everything.xy[:, 0]) < 128)


def test_extended_descriptor_sums_to_the_standard_one():
    image = textured_image()
    keypoints, standard = Surf(hessian_threshold=100.0).detect_and_compute_arrays(image)
    _, extended = Surf(hessian_threshold=100.0, extended=True).detect_and_compute_arrays(image)
    assert extended.shape == (len(keypoints), 128)
    np.testing.assert_allclose(np.linalg.norm(extended, axis=1), 1.0, atol=1e-5)
    # Per sub-region: (dx, |dx|) for dy >= 0 and dy < 0, then (dy, |dy|) for dx >= 0 and < 0.
    parts = extended.reshape(-1, 16, 8)
    folded = np.stack([parts[..., 0] + parts[..., 2], parts[..., 4] + parts[..., 6],
                       parts[..., 1] + parts[..., 3], parts[..., 5] + parts[..., 7]], axis=2)
    folded = folded.reshape(-1, 64)
    folded /= np.linalg.norm(folded, axis=1, keepdims=True)
    np.testing.assert_allclose(folded, standard, atol=1e-5)


def test_upright_descriptor_is_the_descriptor_at_angle_zero():
    image = textured_image()
    keypoints, upright = Surf(hessian_threshold=100.0, upright=True).detect_and_compute(image)
    assert all(kp.angle == 0 for kp in keypoints)
    arrays, _ = Surf(hessian_threshold=100.0, upright=True).detect_and_compute_arrays(image)
    at_zero = _descriptor(_centred_integral(image), arrays.xy, arrays.scale,
                          np.zeros(len(arrays)), extended=False)
    np.testing.assert_allclose(upright, at_zero, atol=1e-6)
    _, oriented = Surf(hessian_threshold=100.0).detect_and_compute(image)
    assert np.median(np.linalg.norm(oriented - upright, axis=1)) > 0.1


def test_upright_is_not_rotation_invariant_but_oriented_is():
    image = textured_image(seed=3)
    rotated, M = rotate(image, 90)
    distances = {}
    for upright in (True, False):
        surf = Surf(hessian_threshold=100.0, upright=upright)
        first, descriptors_1 = surf.detect_and_compute_arrays(image)
        second, descriptors_2 = surf.detect_and_compute_arrays(rotated)
        pairs = corresponding(first, second, M)
        distances[upright] = np.median(
            np.linalg.norm(descriptors_1[pairs[:, 0]] - descriptors_2[pairs[:, 1]], axis=1))
    assert distances[False] < 0.1
    assert distances[True] > 3 * distances[False]


def test_invalid_arguments_raise_domain_errors():
    with pytest.raises(ConfigError, match='n_scales'):
        Surf(n_scales=2)
    with pytest.raises(ConfigError, match='hessian_threshold'):
        Surf(hessian_threshold=-1)
    with pytest.raises(FrameError, match='grayscale'):
        Surf().detect_and_compute(np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(FrameError, match='mask'):
        Surf().detect_and_compute(np.zeros((40, 40), np.uint8), np.zeros((20, 20), np.uint8))


# --- invariance ---------------------------------------------------------------------------------

def corresponding(first: SurfKeypoints, second: SurfKeypoints, M: np.ndarray,
                  radius_px: float = 1.5) -> np.ndarray:
    """(K, 2) index pairs of keypoints at the same place and scale in the two images."""
    mapped = map_points(M, first.xy)
    distance = np.linalg.norm(mapped[:, None] - second.xy[None], axis=2)
    scale_ratio = np.abs(np.log(second.scale[None] / first.scale[:, None]))
    distance[scale_ratio > np.log(1.25)] = np.inf
    nearest = np.argmin(distance, axis=1)
    close = distance[np.arange(len(first)), nearest] < radius_px
    return np.stack([np.flatnonzero(close), nearest[close]], axis=1)


@pytest.mark.parametrize('angle_deg, max_turn_error_deg, max_distance',
                         [(30, 4.5, 0.12), (45, 4.5, 0.12), (90, 0.5, 0.02)])
def test_rotation_invariance(angle_deg, max_turn_error_deg, max_distance):
    image = textured_image(seed=1)
    rotated, M = rotate(image, angle_deg)
    surf = Surf(hessian_threshold=100.0)
    first, descriptors_1 = surf.detect_and_compute_arrays(image)
    second, descriptors_2 = surf.detect_and_compute_arrays(rotated)
    pairs = corresponding(first, second, M)
    assert len(pairs) >= 0.5 * len(first)
    # The angle turns with the image: content turned counter-clockwise on screen by a lowers
    # atan2(dy, dx) (y down) by a. Off the pixel grid's symmetries the box filters are not
    # isotropic, so at 30 and 45 degrees the Haar-wavelet orientation is a few degrees off
    # (median ~3 degrees here with 2s wavelets at s/2 spacing; ~5-6.5 with the paper's 4s at s).
    turn = (second.angle_deg[pairs[:, 1]] - first.angle_deg[pairs[:, 0]] + angle_deg) % 360
    turn_error = np.minimum(turn, 360 - turn)
    assert np.median(turn_error) < max_turn_error_deg
    distance = np.linalg.norm(descriptors_1[pairs[:, 0]] - descriptors_2[pairs[:, 1]], axis=1)
    unrelated = np.linalg.norm(descriptors_1[pairs[:, 0]]
                               - np.roll(descriptors_2[pairs[:, 1]], 1, axis=0), axis=1)
    assert np.median(distance) < max_distance
    assert np.median(unrelated) > 3 * np.median(distance)
    # Nearest-neighbour matching finds the corresponding keypoint for most of them.
    nearest = np.argmin(np.linalg.norm(descriptors_1[pairs[:, 0], None]
                                       - descriptors_2[None], axis=2), axis=1)
    assert np.mean(nearest == pairs[:, 1]) > 0.7


@pytest.mark.parametrize('seed', [1, 2])
@pytest.mark.parametrize('angle_deg', [30, 45])
def test_isotropic_keypoints_stay_put_when_the_image_turns(angle_deg, seed):
    """The upright box filters alone are 4-fold symmetric: off 0 and 90 degrees their maxima
    move relative to the content. With the Hessian of the image turned by 45 degrees averaged
    in, keypoints land where the rotation puts them (positions relative to the keypoint scale;
    measured here: within 0.25 s for ~0.6 of them with the upright filters, ~0.85 isotropic)."""
    image = textured_image(seed=seed)
    rotated, M = rotate(image, angle_deg)

    def near_fraction(isotropic: bool) -> tuple[float, float]:
        surf = Surf(hessian_threshold=100.0, max_features=0, isotropic=isotropic)
        first, second = surf.detect(image), surf.detect(rotated)
        central = np.linalg.norm(first.xy - 127.5, axis=1) < 90
        mapped = map_points(M, first.xy[central])
        error = (np.linalg.norm(mapped[:, None] - second.xy[None], axis=2).min(axis=1)
                 / first.scale[central])
        assert len(error) > 80
        return float(np.mean(error < 0.25)), float(np.median(error))

    upright_fraction, _ = near_fraction(False)
    fraction, median = near_fraction(True)
    assert fraction > 0.75 and median < 0.13
    assert fraction > upright_fraction + 0.1


@pytest.mark.parametrize('size', [9, 27])
def test_isotropic_response_turns_exactly_at_right_angles(size):
    """A quarter turn maps the pixel grid, and the turned canvas's samples, onto themselves:
    the averaged det(H) turns with the image exactly, as the upright filters' does."""
    image = textured_image(seed=3).astype(np.uint8)
    turned = np.ascontiguousarray(np.rot90(image))
    maps = [_hessian_determinant(_integral(im), size, 1, im.shape,
                                 diagonal=_DiagonalHessian(im, coarsest_step=8))
            for im in (image, turned)]
    inner = slice(size, image.shape[0] - size)
    expected = np.rot90(maps[0])[inner, inner]
    assert np.abs(expected).max() > 100
    assert np.abs(maps[1][inner, inner] - expected).max() < 1e-5 * np.abs(expected).max()


@pytest.mark.parametrize('angle_deg', [30, 45])
def test_orientation_turns_with_the_image_at_the_true_keypoints(angle_deg):
    """Orientation alone, at the exactly mapped position and scale of each keypoint.

    Separates the orientation's anisotropy from the detector's: the estimate turns by the image
    rotation up to a few degrees (the box wavelets are not isotropic), and by exactly the
    rotation at 90 degrees, where the sample lattice maps onto itself.
    """
    image = textured_image(seed=5)
    rotated, M = rotate(image, angle_deg)
    keypoints = Surf(hessian_threshold=100.0).detect(image)
    central = np.linalg.norm(keypoints.xy - 127.5, axis=1) < 80
    xy, scale = keypoints.xy[central], keypoints.scale[central]
    assert len(xy) > 50
    before = _orientation(_centred_integral(image), xy, scale)
    after = _orientation(_centred_integral(rotated), map_points(M, xy), scale)
    error = np.degrees(np.abs(np.angle(np.exp(1j * (after - before + np.radians(angle_deg))))))
    assert np.median(error) < 4.5
    assert np.mean(error < 15) > 0.8


def test_descriptor_is_rotation_invariant_given_the_angle():
    """With position, scale and angle carried over exactly, the descriptor turns with the image.

    This separates the descriptor (sampling on a lattice rotated with the keypoint) from the
    detector's and the orientation's own errors.
    """
    image = textured_image(seed=2)
    rotated, M = rotate(image, 45)
    first, descriptors_1 = Surf(hessian_threshold=100.0).detect_and_compute_arrays(image)
    centre = np.linalg.norm(first.xy - 127.5, axis=1) < 80
    angle = np.radians(first.angle_deg[centre] - 45)
    descriptors_2 = _descriptor(_centred_integral(rotated), map_points(M, first.xy[centre]),
                                first.scale[centre], angle, extended=False)
    distance = np.linalg.norm(descriptors_1[centre] - descriptors_2, axis=1)
    assert np.median(distance) < 0.05


def test_descriptor_invariant_to_affine_brightness_change():
    image = textured_image(seed=2)
    changed = 0.5 * image + 60.0
    surf = Surf(hessian_threshold=20.0)
    first, descriptors_1 = surf.detect_and_compute_arrays(image)
    second, descriptors_2 = surf.detect_and_compute_arrays(changed)
    # det(H) scales with the contrast squared; the places, scales and angles do not change.
    pairs = corresponding(first, second, np.eye(3)[:2], radius_px=0.05)
    assert len(pairs) >= 0.9 * min(len(first), len(second))
    np.testing.assert_allclose(second.response[pairs[:, 1]], 0.25 * first.response[pairs[:, 0]],
                               rtol=1e-3)
    # Exactly invariant in exact arithmetic; float32 rounding can move a Haar sample across a
    # 5 degree bin edge of the orientation window, or tip a near tie between two windows, so
    # a rare keypoint turns by a degree or a few.
    turn = np.abs((second.angle_deg[pairs[:, 1]] - first.angle_deg[pairs[:, 0]] + 180) % 360
                  - 180)
    assert np.median(turn) < 1e-3 and np.mean(turn < 1.5) > 0.98
    distance = np.linalg.norm(descriptors_1[pairs[:, 0]] - descriptors_2[pairs[:, 1]], axis=1)
    assert np.median(distance) < 1e-3 and np.max(distance[turn < 1.5]) < 0.03


# --- helpers, factory, OpenCV -------------------------------------------------------------------

def test_select_grid_spreads_features():
    rng = np.random.default_rng(0)
    crowded = rng.uniform(0, 80, (900, 2))                    # one corner of a 640x480 image
    spread = rng.uniform(0, 1, (100, 2)) * [640, 480]
    xy = np.vstack([crowded, spread])
    responses = np.r_[rng.uniform(10, 20, 900), rng.uniform(0, 1, 100)]
    keep = select_grid(xy, responses, (480, 640), max_features=200)
    assert len(keep) == 200 and len(np.unique(keep)) == 200
    assert np.sum(keep >= 900) >= 80                         # the weak but lonely ones survive
    np.testing.assert_array_equal(np.sort(responses[keep])[::-1], responses[keep])
    # Fewer keypoints than places: all of them, strongest first.
    few = select_grid(xy[:50], responses[:50], (480, 640), max_features=200)
    np.testing.assert_array_equal(few, np.argsort(-responses[:50], kind='stable'))


def test_select_grid_accepts_cv_keypoints():
    keypoints = [cv2.KeyPoint(float(x), 10.0, 9.0) for x in range(0, 640, 10)]
    keep = select_grid(keypoints, np.arange(len(keypoints)), (480, 640), max_features=8,
                       cells=(8, 1))
    columns = {int(keypoints[i].pt[0] // 80) for i in keep}
    assert columns == set(range(8))


def test_create_surf_offers_detect_and_compute():
    detector = create_surf(hessian_threshold=100.0, max_features=50)
    if not opencv_has_surf():
        assert isinstance(detector, Surf)
    keypoints, descriptors = detector.detect_and_compute(textured_image().astype(np.uint8))
    assert 0 < len(keypoints) <= 50
    assert descriptors.shape == (len(keypoints), 64) and descriptors.dtype == np.float32


@pytest.mark.skipif(not opencv_has_surf(),
                    reason='this OpenCV build has no non-free SURF (xfeatures2d.SURF_create '
                           'raises); nothing to compare with')
def test_agrees_with_opencv_surf():
    image = textured_image(size=320, seed=4).astype(np.uint8)
    # isotropic=False: the paper's (and OpenCV's) upright box filters alone.
    ours, our_descriptors = Surf(hessian_threshold=200.0, max_features=0, isotropic=False
                                 ).detect_and_compute_arrays(image)
    opencv = cv2.xfeatures2d.SURF_create(hessianThreshold=200.0, nOctaves=4, nOctaveLayers=2)
    their_keypoints, their_descriptors = opencv.detectAndCompute(image, None)
    strongest = np.argsort([-kp.response for kp in their_keypoints])[:100]
    theirs = [their_keypoints[i] for i in strongest]
    their_descriptors = their_descriptors[strongest]
    their_xy = np.array([kp.pt for kp in theirs])
    their_size = np.array([kp.size for kp in theirs])
    distance = np.linalg.norm(their_xy[:, None] - ours.xy[None], axis=2)
    nearest = np.argmin(distance, axis=1)
    found = distance[np.arange(len(theirs)), nearest] < 2.0
    # OpenCV's second octave uses filters 18, 30, 42, 54 rather than 15, 27, 39, 51, so only
    # most, not all, of its strongest keypoints have a twin here.
    assert np.mean(found) > 0.6
    size_ratio = ours.size[nearest[found]] / their_size[found]
    assert np.median(np.abs(np.log(size_ratio))) < np.log(1.3)
    # Orientations differ also because this module samples finer (2s wavelets at s/2, OpenCV
    # 4s at s, rounded to whole pixels): on this texture the two samplings agree within 10
    # degrees for about two thirds of the keypoints.
    same_angle = np.abs((np.array([kp.angle for kp in theirs])[found]
                         - ours.angle_deg[nearest[found]] + 180) % 360 - 180) < 10
    assert np.mean(same_angle) > 0.5
    # The samplings differ (OpenCV resamples a 20x20 patch) and its patch axes may run the
    # other way, so compare a signature that ignores signs and component order: the sorted
    # magnitudes of the unit descriptor.
    def signature(descriptors):
        return np.sort(np.abs(descriptors), axis=1)

    difference = np.linalg.norm(signature(their_descriptors[found][same_angle])
                                - signature(our_descriptors[nearest[found]][same_angle]), axis=1)
    assert np.median(difference) < 0.15


# --- real data ----------------------------------------------------------------------------------

@pytest.mark.skipif(not TEDDY_RGB.is_dir(), reason=f'real frames not found at {TEDDY_RGB}')
def test_real_teddy_frames():
    frames = sorted(TEDDY_RGB.glob('*.png'))[:2]
    images = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in frames]
    surf = Surf()
    (keypoints_1, descriptors_1), (keypoints_2, descriptors_2) = (surf.detect_and_compute(im)
                                                                  for im in images)
    assert len(keypoints_1) == 1000 and len(keypoints_2) == 1000
    assert np.isfinite(descriptors_1).all()
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(descriptors_1, descriptors_2, k=2)
    good = [m for m, n in matches if m.distance < 0.8 * n.distance]
    assert len(good) > 300
    # Consecutive frames 1/30 s apart: nearly all good matches move only a few pixels.
    motion = [np.hypot(*np.subtract(keypoints_1[m.queryIdx].pt, keypoints_2[m.trainIdx].pt))
              for m in good]
    assert np.mean(np.array(motion) < 20.0) > 0.9


def test_concurrent_callers_get_the_serial_results():
    """Two threads detecting at once share the module's thread pool: each gets exactly what a
    lone serial call gives."""
    import threading

    import kinect_slam.frontend.surf as surf_module
    images = [textured_image(size=200, seed=seed).astype(np.uint8) for seed in (6, 7)]
    surf = Surf(hessian_threshold=100.0)
    workers = surf_module._WORKERS
    surf_module._WORKERS = 1
    try:
        expected = [surf.detect_and_compute_arrays(image) for image in images]
    finally:
        surf_module._WORKERS = workers
    results = [None, None]

    def work(index):
        results[index] = [surf.detect_and_compute_arrays(images[index]) for _ in range(3)]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for (keypoints, descriptors), runs in zip(expected, results):
        for got_keypoints, got_descriptors in runs:
            np.testing.assert_array_equal(got_keypoints.xy, keypoints.xy)
            np.testing.assert_array_equal(got_keypoints.angle_deg, keypoints.angle_deg)
            np.testing.assert_array_equal(got_descriptors, descriptors)
