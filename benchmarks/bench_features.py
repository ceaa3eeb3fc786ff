"""Feature benchmark: ORB, SIFT and kinect_slam's own SURF under known homographies.

Each base image (a few TUM teddy frames when ../shared/data is there, plus synthetic textured
images) is paired with a transformed copy whose homography H (image 1 -> image 2) is known:
rotation about the centre (0, 15, 30, 45, 90 degrees), scaling about the centre (0.5, 0.75,
1.5, 2), Gaussian blur, Gaussian noise and a brightness/contrast change. Every transformed
image also gets mild sensor noise (sigma 2 grey levels), so that even the 0 degree pair is a
second exposure rather than a copy; the 0 degree pair also shifts by a sub-pixel amount so
that it is resampled like the other geometric pairs.

Protocol (Mikolajczyk & Schmid, PAMI 2005; Mikolajczyk et al., IJCV 2005):
- Region of a keypoint: a circle about its location whose radius is proportional to the
  keypoint's own scale. The constant is each method's descriptor support, taken as the circle
  of the same area as the square window the descriptor is computed over, from the
  cv2.KeyPoint size convention of each method:
    ORB:  31 x 31 patch at the keypoint's level, size = 31 * 1.2^level -> r = size / sqrt(pi);
    SIFT: 4 x 4 cells of 3 sigma, size = 2 sigma (OpenCV)       -> r = 6 size / sqrt(pi);
    SURF: 20 s window, s = 1.2 size / 9                          -> r = (8 / 3) size / sqrt(pi).
- A region of image 1 is mapped into image 2 through H: its centre by H, its radius by the
  square root of |det| of H's local affine (Jacobian) at the centre, i.e. the mapped ellipse
  is replaced by the circle of equal area (exact here: every H of the benchmark is a
  similarity).
- Overlap error of two circles: 1 - area(intersection) / area(union), in closed form. Two
  regions correspond when it is below 40% (equal circles: centres within 0.40 r; concentric
  circles: radii within a factor 1.29).
- Only keypoints whose centres lie inside the common part (2 px margin) of the two images
  count, n1 and n2 of them.
- repeatability: min(regions of image 1 with a corresponding region in image 2, regions of
  image 2 with one in image 1) / min(n1, n2).
- matching score: nearest-neighbour descriptor matching (Hamming for ORB, L2 otherwise) with
  Lowe's ratio test 0.8 between the features in the common part; a match is correct when its
  two regions correspond (overlap error < 40%); correct / min(n1, n2).
- The same two measures with fixed pixel criteria (re-detected within 2.5 px, correct match
  within 3 px of the mapped location, scale ignored) are printed as a second table. They
  ignore the keypoint's scale, which the overlap criterion judges and which gives large
  regions a proportionally larger position tolerance.
  Differences from the papers: the regions are circles rather than affine ellipses (none of the
  three detectors is affine covariant), the regions are not normalized to a 30 px radius
  before the overlap is computed, and the 40% threshold of the detector comparison (IJCV 2005)
  is used for the matches too (the descriptor comparison, PAMI 2005, used 50%).
- time: median wall-clock and CPU milliseconds of detect + describe per 640x480 teddy frame
  (or synthetic frame) at 1000 features. The machine may be shared: the load average is
  printed with the table.
- odometry (skipped without the teddy frames): kinect_slam.pipeline.run on the teddy sequence
  with features.type orb / sift / surf, features.grid off and on, loop closure off (odometry
  only): ATE RMSE, lost frames, fps and the median feature-stage time per frame.

Usage: python benchmarks/bench_features.py [--grid] [--upright] [--paper-filters] [--frames 20]
                                           [--real 3] [--synthetic 2] [--no-odometry]
--grid spreads the features evenly (kinect_slam.frontend.features.select_grid, 8 x 6 cells): each
method
detects three times as many, then the grid keeps 1000 (SURF describes only those).
--upright adds upright SURF (no orientation) as a fourth method; --paper-filters adds SURF with
the paper's upright box filters alone (Surf(isotropic=False), the detector of OpenCV's SURF).
SIFT keeps fewer than 1000 on the teddy frames: its contrast threshold stops it first.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from scipy.spatial import cKDTree

try:
    from kinect_slam.frontend.features import select_grid
    from kinect_slam.frontend.surf import Surf
    from kinect_slam.progress import track
except ModuleNotFoundError:           # run from a source checkout that is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from kinect_slam.frontend.features import select_grid
    from kinect_slam.frontend.surf import Surf
    from kinect_slam.progress import track

TEDDY_SEQUENCE = (Path(__file__).resolve().parents[2] / 'shared' / 'data'
                  / 'rgbd_dataset_freiburg3_teddy_0-149')
TEDDY = TEDDY_SEQUENCE / 'rgb'
N_FEATURES = 1000
MAX_OVERLAP_ERROR = 0.4
REPEAT_RADIUS_PX = 2.5
MATCH_RADIUS_PX = 3.0
# Region radius per unit of cv2.KeyPoint.size: the circle with the area of the descriptor's
# square window (see the module docstring).
SUPPORT_RADIUS = {'ORB': 1.0 / np.sqrt(np.pi),
                  'SIFT': 6.0 / np.sqrt(np.pi),
                  'SURF': 20.0 * 1.2 / 9.0 / np.sqrt(np.pi)}
RATIO = 0.8
SENSOR_NOISE = 2.0


@dataclass
class Features:
    xy: np.ndarray            # (N, 2) pixels
    size: np.ndarray          # (N,) cv2.KeyPoint.size
    response: np.ndarray      # (N,)
    descriptors: np.ndarray   # (N, D)


@dataclass
class Method:
    name: str
    norm: int                 # cv2.NORM_HAMMING or cv2.NORM_L2
    extract: Callable[[np.ndarray], Features]
    support: float            # region radius / KeyPoint.size


def opencv_method(name: str, create, norm: int, grid: bool) -> Method:
    detector = create(N_FEATURES * 3 if grid else N_FEATURES)

    def extract(gray: np.ndarray) -> Features:
        keypoints, descriptors = detector.detectAndCompute(gray, None)
        xy = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
        size = np.array([kp.size for kp in keypoints], dtype=np.float64)
        response = np.array([kp.response for kp in keypoints], dtype=np.float64)
        if descriptors is None:
            descriptors = np.zeros((0, detector.descriptorSize()), np.uint8)
        return _limit(Features(xy, size, response, descriptors), gray.shape, grid)

    return Method(name, norm, extract, SUPPORT_RADIUS[name])


def surf_method(grid: bool, **options) -> Method:
    surf = Surf(max_features=N_FEATURES * 3 if grid else N_FEATURES, **options)

    def extract(gray: np.ndarray) -> Features:
        if grid:
            # Describe only what the grid keeps.
            keypoints = surf.detect(gray)
            keypoints = keypoints.subset(select_grid(keypoints.xy, keypoints.response,
                                                     gray.shape, N_FEATURES))
            keypoints, descriptors = surf.describe(gray, keypoints)
        else:
            keypoints, descriptors = surf.detect_and_compute_arrays(gray)
        return Features(keypoints.xy, keypoints.size, keypoints.response, descriptors)

    name = ('SURF' + ('-upright' if options.get('upright') else '')
            + ('-paper' if options.get('isotropic') is False else ''))
    return Method(name, cv2.NORM_L2, extract, SUPPORT_RADIUS['SURF'])


def _limit(features: Features, shape, grid: bool) -> Features:
    if not grid:
        return features
    keep = select_grid(features.xy, features.response, shape, N_FEATURES)
    return Features(features.xy[keep], features.size[keep], features.response[keep],
                    features.descriptors[keep])


# --- image pairs ------------------------------------------------------------------------------

def synthetic_image(seed: int, width: int = 640, height: int = 480) -> np.ndarray:
    """Textured grey image: shapes of random size and intensity over multi-scale noise."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width), np.float32)
    for cell in (64, 16, 4):
        noise = rng.normal(0, 1, (height // cell + 2, width // cell + 2)).astype(np.float32)
        image += cell ** 0.5 * cv2.resize(noise, (width + 2 * cell, height + 2 * cell),
                                          interpolation=cv2.INTER_CUBIC)[cell:cell + height,
                                                                         cell:cell + width]
    image = (image - image.min()) / (image.max() - image.min()) * 120 + 60
    canvas = image.astype(np.uint8)
    for _ in range(250):
        colour = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.integers(3, 40))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.circle(canvas, (x, y), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(canvas, (x, y), (x + size, y + int(rng.integers(3, 40))), colour, -1)
        else:
            points = np.array([(x, y)]) + rng.integers(-size, size + 1, (3, 2))
            cv2.fillPoly(canvas, [points.astype(np.int32)], colour, cv2.LINE_AA)
    return cv2.GaussianBlur(canvas, (0, 0), 0.8)


def about_centre(shape, angle_deg: float = 0.0, scale: float = 1.0,
                 shift=(0.0, 0.0)) -> np.ndarray:
    height, width = shape
    centre = ((width - 1) / 2, (height - 1) / 2)
    H = np.eye(3)
    H[:2] = cv2.getRotationMatrix2D(centre, angle_deg, scale)
    H[:2, 2] += shift
    return H


def transforms(shape):
    """(name, H image 1 -> image 2, photometric change of the warped image)."""
    identity = np.eye(3)
    pairs = [(f'rotation {a}', about_centre(shape, a, shift=(0.5, 0.25) if a == 0 else (0, 0)),
              None) for a in (0, 15, 30, 45, 90)]
    pairs += [(f'scale {s}', about_centre(shape, 0, s), None) for s in (0.5, 0.75, 1.5, 2)]
    pairs += [('blur sigma 2', identity, lambda im, rng: cv2.GaussianBlur(im, (0, 0), 2.0)),
              ('noise sigma 10', identity, lambda im, rng: im + rng.normal(0, 10, im.shape)),
              ('brightness 0.6x+60', identity, lambda im, rng: 0.6 * im + 60)]
    return pairs


def make_pair(image: np.ndarray, H: np.ndarray, photometric, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    height, width = image.shape
    source = image
    zoom = np.sqrt(abs(np.linalg.det(H[:2, :2])))
    if zoom < 1:
        # Anti-alias before shrinking, as a camera's pixels would integrate.
        source = cv2.GaussianBlur(image, (0, 0), 0.5 * np.sqrt(1 / zoom ** 2 - 1))
    warped = cv2.warpPerspective(source, H, (width, height), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    warped = warped.astype(np.float64)
    if photometric is not None:
        warped = photometric(warped, rng)
    warped = warped + rng.normal(0, SENSOR_NOISE, warped.shape)
    return np.clip(np.rint(warped), 0, 255).astype(np.uint8)


# --- measures ---------------------------------------------------------------------------------

def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    mapped = np.c_[xy, np.ones(len(xy))] @ H.T
    return mapped[:, :2] / mapped[:, 2:3]


def inside(xy: np.ndarray, shape, margin: float = 2.0) -> np.ndarray:
    height, width = shape
    return ((xy[:, 0] >= margin) & (xy[:, 0] <= width - 1 - margin)
            & (xy[:, 1] >= margin) & (xy[:, 1] <= height - 1 - margin))


def local_zoom(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """sqrt |det J| of the homography's Jacobian at each point: the radius factor of the circle
    with the area of the mapped (elliptical) region."""
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    w = p[:, 2]
    u = p[:, :2] / w[:, None]
    # J = (H[:2, :2] - u h^T) / w with h = H[2, :2].
    J = (H[None, :2, :2] - u[:, :, None] * H[2, :2][None, None, :]) / w[:, None, None]
    return np.sqrt(np.abs(np.linalg.det(J)))


def overlap_error(xy_1: np.ndarray, r_1: np.ndarray, xy_2: np.ndarray, r_2: np.ndarray
                  ) -> np.ndarray:
    """1 - intersection / union of circles (xy_1[i], r_1[i]) and (xy_2[j], r_2[j]): (N1, N2)."""
    d = np.linalg.norm(xy_1[:, None] - xy_2[None], axis=2)
    a, b = np.broadcast_arrays(r_1[:, None], r_2[None])
    intersection = np.zeros(d.shape)
    contained = d <= np.abs(a - b)
    intersection[contained] = np.pi * np.minimum(a, b)[contained] ** 2
    partial = (d < a + b) & ~contained
    d_, a_, b_ = d[partial], a[partial], b[partial]
    lens = (a_ ** 2 * np.arccos(np.clip((d_ ** 2 + a_ ** 2 - b_ ** 2) / (2 * d_ * a_), -1, 1))
            + b_ ** 2 * np.arccos(np.clip((d_ ** 2 + b_ ** 2 - a_ ** 2) / (2 * d_ * b_), -1, 1))
            - 0.5 * np.sqrt(np.maximum((-d_ + a_ + b_) * (d_ + a_ - b_) * (d_ - a_ + b_)
                                       * (d_ + a_ + b_), 0)))
    intersection[partial] = lens
    union = np.pi * (a ** 2 + b ** 2) - intersection
    return 1 - intersection / union


def evaluate(first: Features, second: Features, H: np.ndarray, shape, method: Method):
    """Repeatability and matching score of one image pair, features restricted to the common
    part: (overlap rep., overlap M.S., fixed-pixel rep., fixed-pixel M.S.)."""
    common_1 = inside(apply_homography(H, first.xy), shape)
    common_2 = inside(apply_homography(np.linalg.inv(H), second.xy), shape)
    xy_1 = apply_homography(H, first.xy[common_1])     # in image 2
    xy_2 = second.xy[common_2]
    n = min(len(xy_1), len(xy_2))
    if n == 0:
        return 0.0, 0.0, 0.0, 0.0
    r_1 = method.support * first.size[common_1] * local_zoom(H, first.xy[common_1])
    r_2 = method.support * second.size[common_2]
    corresponds = overlap_error(xy_1, r_1, xy_2, r_2) < MAX_OVERLAP_ERROR
    repeatability = min(corresponds.any(axis=1).sum(), corresponds.any(axis=0).sum()) / n

    tree_1, tree_2 = cKDTree(xy_1), cKDTree(xy_2)
    near_1 = np.isfinite(tree_2.query(xy_1, distance_upper_bound=REPEAT_RADIUS_PX)[0])
    near_2 = np.isfinite(tree_1.query(xy_2, distance_upper_bound=REPEAT_RADIUS_PX)[0])
    repeatability_px = min(near_1.sum(), near_2.sum()) / n

    descriptors_1 = first.descriptors[common_1]
    descriptors_2 = second.descriptors[common_2]
    if len(descriptors_2) < 2:
        return repeatability, 0.0, repeatability_px, 0.0
    matches = cv2.BFMatcher(method.norm).knnMatch(descriptors_1, descriptors_2, k=2)
    good = np.array([(pair[0].queryIdx, pair[0].trainIdx) for pair in matches
                     if len(pair) == 2 and pair[0].distance < RATIO * pair[1].distance],
                    dtype=np.intp).reshape(-1, 2)
    correct = corresponds[good[:, 0], good[:, 1]].sum()
    error_px = np.linalg.norm(xy_1[good[:, 0]] - xy_2[good[:, 1]], axis=1)
    correct_px = np.sum(error_px <= MATCH_RADIUS_PX)
    return repeatability, correct / n, repeatability_px, correct_px / n


def time_method(method: Method, images: list[np.ndarray]) -> tuple[float, float, float]:
    """Median wall-clock and CPU (all threads) milliseconds of detect + describe over the
    images, and the mean feature count. CPU time is less sensitive to other processes."""
    method.extract(images[0])                     # warm-up: allocations, OpenCV's threads
    wall, cpu, counts = [], [], []
    for image in images:
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        features = method.extract(image)
        wall.append((time.perf_counter() - start_wall) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
        counts.append(len(features.xy))
    return statistics.median(wall), statistics.median(cpu), float(np.mean(counts))


# --- main -------------------------------------------------------------------------------------

def load_bases(n_real: int, n_synthetic: int):
    bases = []
    frames = sorted(TEDDY.glob('*.png')) if TEDDY.is_dir() else []
    if frames and n_real:
        for index in np.linspace(0, len(frames) - 1, n_real).astype(int):
            bases.append((f'teddy {frames[index].stem}',
                          cv2.imread(str(frames[index]), cv2.IMREAD_GRAYSCALE)))
    for seed in range(n_synthetic):
        bases.append((f'synthetic {seed}', synthetic_image(seed)))
    return bases, frames


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '|'.join('---' for _ in header) + '|']
    lines += ['| ' + ' | '.join(row) + ' |' for row in rows]
    return '\n'.join(lines)


def score_table(names, methods, scores, offset: int) -> tuple[str, dict]:
    """Markdown table of (rep., M.S.) per pair and method from scores[..][offset:offset + 2],
    and the mean over the pairs per method."""
    header = ['pair'] + [f'{m.name} {what}' for m in methods for what in ('rep.', 'M.S.')]
    rows = []
    for name in names:
        row = [name]
        for method in methods:
            mean = np.mean(scores[(name, method.name)], axis=0)[offset:offset + 2]
            row += [f'{mean[0]:.3f}', f'{mean[1]:.3f}']
        rows.append(row)
    overall = {m.name: np.mean([np.mean(scores[(n, m.name)], axis=0)[offset:offset + 2]
                                for n in names], axis=0)
               for m in methods}
    rows.append(['**mean**'] + [f'**{overall[m.name][k]:.3f}**' for m in methods
                                for k in (0, 1)])
    return markdown(header, rows), overall


def odometry_table(config_overrides: dict | None = None) -> str | None:
    """ATE / lost / fps / feature ms of the pipeline on the teddy sequence, odometry only, for
    each feature type with and without grid bucketing; None without the data."""
    if not (TEDDY_SEQUENCE / 'rgb.txt').is_file():
        return None
    from kinect_slam.config import Config
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run

    rows = []
    for feature_type in ('orb', 'sift', 'surf'):
        for grid in (False, True):
            config = Config()
            config.set('features.type', feature_type)
            config.set('features.grid', grid)
            config.set('loop_closure.enabled', False)
            for key, value in (config_overrides or {}).items():
                config.set(key, value)
            metrics = run(open_sequence(TEDDY_SEQUENCE), config).metrics
            rows.append([feature_type, 'on' if grid else 'off',
                         f"{metrics.get('ate_rmse_m', float('nan')):.4f}",
                         f"{metrics['lost_frames']}", f"{metrics['frames']}",
                         f"{metrics['fps']:.1f}",
                         f"{metrics['stage_ms'].get('features', float('nan')):.1f}"])
    return markdown(['features', 'grid', 'ATE RMSE [m]', 'lost frames', 'frames', 'fps',
                     'features ms (median)'], rows)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--grid', action='store_true', help='spatially even features (8x6)')
    parser.add_argument('--frames', type=int, default=20, help='teddy frames for timing')
    parser.add_argument('--real', type=int, default=3, help='teddy frames as base images')
    parser.add_argument('--synthetic', type=int, default=2, help='synthetic base images')
    parser.add_argument('--upright', action='store_true', help='also run upright SURF')
    parser.add_argument('--paper-filters', action='store_true',
                        help="also run SURF with the paper's upright box filters alone "
                             '(isotropic=False)')
    parser.add_argument('--no-odometry', action='store_true', help='skip the odometry runs')
    args = parser.parse_args(argv)

    methods = [opencv_method('ORB', lambda n: cv2.ORB_create(nfeatures=n), cv2.NORM_HAMMING,
                             args.grid),
               opencv_method('SIFT', lambda n: cv2.SIFT_create(nfeatures=n), cv2.NORM_L2,
                             args.grid),
               surf_method(args.grid)]
    if args.upright:
        methods.append(surf_method(args.grid, upright=True))
    if args.paper_filters:
        methods.append(surf_method(args.grid, isotropic=False))
    bases, frames = load_bases(args.real, args.synthetic)
    if not frames:
        print(f'(no teddy frames at {TEDDY}: synthetic images only)\n')

    scores = {}          # (transform, method) -> list of evaluate() results
    names = []
    for base_index, (_, image) in enumerate(track(bases, 'base images', unit='image')):
        extracted_1 = {m.name: m.extract(image) for m in methods}
        for pair_index, (name, H, photometric) in enumerate(transforms(image.shape)):
            if name not in names:
                names.append(name)
            second = make_pair(image, H, photometric, seed=1000 * base_index + pair_index)
            for method in methods:
                result = evaluate(extracted_1[method.name], method.extract(second), H,
                                  image.shape, method)
                scores.setdefault((name, method.name), []).append(result)

    title = 'grid-bucketed (8x6), ' if args.grid else ''
    what = (f'{title}{N_FEATURES} features, {len(bases)} base images: '
            f'{", ".join(b[0] for b in bases)}')
    table, overall = score_table(names, methods, scores, 0)
    print(f'### Repeatability and matching score, region overlap error < '
          f'{MAX_OVERLAP_ERROR:.0%} ({what})\n')
    print(table)
    table_px, overall_px = score_table(names, methods, scores, 2)
    print(f'\n### The same with fixed pixel criteria (repeated within {REPEAT_RADIUS_PX} px, '
          f'correct match within {MATCH_RADIUS_PX} px; scale ignored)\n')
    print(table_px)

    timing_images = ([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                      for f in frames[:: max(1, len(frames) // args.frames)][:args.frames]]
                     or [synthetic_image(seed) for seed in range(5)])
    timing_rows = []
    for method in methods:
        wall_ms, cpu_ms, count = time_method(method, timing_images)
        timing_rows.append([method.name, f'{wall_ms:.1f}', f'{cpu_ms:.1f}', f'{count:.0f}'])
    source = 'teddy' if frames else 'synthetic'
    load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    print(f'\n### Time per 640x480 frame (median over {len(timing_images)} {source} frames, '
          f'OpenCV threads: {cv2.getNumThreads()}, load average {load:.1f} '
          f'on {os.cpu_count()} cores)\n')
    print(markdown(['method', 'wall ms / frame', 'CPU ms / frame', 'features'], timing_rows))

    print()
    for label, table_scores, offset in (('overlap', overall, 0), ('fixed px', overall_px, 2)):
        surf, sift = table_scores['SURF'][1], table_scores['SIFT'][1]
        rotation_0 = np.mean(scores[('rotation 0', 'SURF')], axis=0)[offset + 1]
        rotation_45 = np.mean(scores[('rotation 45', 'SURF')], axis=0)[offset + 1]
        print(f'{label}: SURF matching score / SIFT: {surf / sift:.2f} (target >= 0.80); '
              f'SURF at 45 deg / 0 deg: {rotation_45 / rotation_0:.2f} (target >= 0.70)')

    if args.no_odometry:
        return
    start = time.perf_counter()
    table = odometry_table()
    if table is None:
        print(f'\n(no teddy sequence at {TEDDY_SEQUENCE}: odometry section skipped)')
        return
    load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    print(f'\n### Odometry on fr3/teddy (kinect_slam.pipeline.run, loop closure off, '
          f'{N_FEATURES} features; load average {load:.1f}, '
          f'{time.perf_counter() - start:.0f} s)\n')
    print(table)
    print('\ntarget: surf ATE RMSE <= 0.035 m')


if __name__ == '__main__':
    main()
