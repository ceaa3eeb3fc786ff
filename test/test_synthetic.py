"""Synthetic RGB-D sequences: exact geometry, view-consistent colour, Kinect depth, TUM export."""
import cv2
import numpy as np
import pytest

from kinect_slam.datasets.synthetic import (DEPTH_DELAY_S, MAX_DEPTH_M, MIN_DEPTH_M,
                                            SyntheticSequence, apply_kinect_depth_model,
                                            camera_trajectory, depth_noise_sigma, depth_step,
                                            make_scene, render_view, write_tum_folder)
from kinect_slam.errors import ConfigError
from kinect_slam.geometry import (backproject, invert, make_pose, pose_from_tum, project, relative,
                                  rotation_angle, transform_points)
from kinect_slam.types import Intrinsics


@pytest.fixture(scope='module')
def clean():
    return SyntheticSequence(30, seed=0, width=160, height=120, noise=False)


@pytest.fixture(scope='module')
def noisy():
    return SyntheticSequence(30, seed=0, width=160, height=120)


def pixel_rays(K, rows, cols):
    """Nx3 optical rays (z = 1) through the pixels of the grids rows, cols."""
    return np.stack([(cols.ravel() - K[0, 2]) / K[0, 0], (rows.ravel() - K[1, 2]) / K[1, 1],
                     np.ones(cols.size)], axis=1)


def world_points(frame, T_world_cam):
    """Nx3 world points of the frame's valid depth pixels, and their (row, col)."""
    v, u = np.nonzero(frame.depth_m > 0)
    cam = backproject(u, v, frame.depth_m[v, u], frame.intrinsics.K)
    return transform_points(T_world_cam, cam), (v, u)


def test_frames_are_deterministic_and_random_access(noisy):
    again = SyntheticSequence(30, seed=0, width=160, height=120)
    frames = list(again)
    assert len(frames) == len(again) == 30
    for i in (0, 17):
        a, b = noisy.render(i), frames[i]
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)
        assert a.index == i and a.source == f'synthetic frame {i}'
        a.validate()
    assert not np.array_equal(noisy.render(1).depth_m, noisy.render(2).depth_m)
    assert not np.allclose(camera_trajectory('sweep', 30, seed=1), noisy.groundtruth.poses)
    stamps = noisy.groundtruth.stamps
    assert stamps[0] == 1000.0 and np.allclose(np.diff(stamps), 1 / 30)
    assert noisy.intrinsics == Intrinsics(131.25, 131.25, 79.5, 59.5, 160, 120)


def test_a_face_looks_the_same_whichever_view_shows_it_first():
    """The texture atlas is painted face by face as views first show them (a one-frame run
    needs a few faces): the same texels, and so the same images, in any order."""
    from kinect_slam.datasets.synthetic import Scene
    boxes, camera = make_scene('room', 4).boxes, Intrinsics(131.25, 131.25, 79.5, 59.5, 160, 120)
    poses = camera_trajectory('loop', 40, 4)
    one, other = Scene(boxes, 4), Scene(boxes, 4)
    render_view(one, poses[0], camera)
    late, first = render_view(one, poses[20], camera)[0], render_view(other, poses[20], camera)[0]
    assert np.array_equal(late, first) and late.std() > 10
    assert np.array_equal(one.atlas, other.atlas) and one.atlas.any(axis=2).mean() > 0.5
    assert np.array_equal(one.atlas, make_scene('room', 4).atlas)


def test_noise_free_depth_lies_on_the_true_surfaces(clean):
    scene = clean.scene
    for i in (0, 29):
        points, _ = world_points(clean.render(i), clean.groundtruth.poses[i])
        assert len(points) > 0.8 * 160 * 120
        assert np.abs(scene.distance_to_surface(points)).max() < 1e-4
    sample = scene.sample_surface(2000, np.random.default_rng(0))
    assert sample.shape == (2000, 3) and scene.distance_to_surface(sample).max() < 1e-9
    assert not any(box.contains(sample, -1e-3).any() for box in scene.boxes)
    assert np.all(sample >= scene.bounds[0] - 1e-9) and np.all(sample <= scene.bounds[1] + 1e-9)


def test_colour_is_a_function_of_the_surface_point(clean):
    seq = SyntheticSequence(30, seed=0, width=320, height=240, noise=False)
    a, b = seq.render(0), seq.render(8)
    T_a, T_b = seq.groundtruth.poses[0], seq.groundtruth.poses[8]
    points, (v, u) = world_points(a, T_a)
    # exactly the colour the scene assigns to that point
    assert np.percentile(np.abs(seq.scene.colour_at(points).astype(int) - a.rgb[v, u]), 99) <= 2
    # and what the other view sees there, where it sees the same point
    in_b = transform_points(invert(T_b), points)
    uv = project(in_b, seq.intrinsics.K)
    inside = np.all((uv > 8) & (uv < [310, 230]), axis=1)
    cols, rows = np.round(uv).astype(int).clip(0, [319, 239]).T
    depth_b = b.depth_m[rows, cols]
    seen = inside & (np.abs(depth_b - in_b[:, 2]) < 0.02)
    assert seen.sum() > 20000

    def difference(offset):
        """Median colour difference to view b sampled bilinearly at the projections + offset."""
        x, y = (uv[seen] + offset).T
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        img = b.rgb.astype(float)
        sampled = ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x0 + 1])
                   + fy * ((1 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]))
        return np.median(np.abs(sampled - a.rgb[v[seen], u[seen]]))
    assert difference(0) <= 3 and difference(6) > 3 * difference(0)


def test_orb_features_match_across_views():
    seq = SyntheticSequence(30, seed=0, width=320, height=240)
    orb, (a, b) = cv2.ORB_create(500), (seq.render(0), seq.render(6))
    (keys_a, desc_a), (keys_b, desc_b) = (orb.detectAndCompute(f.gray, None) for f in (a, b))
    assert len(keys_a) > 400 and len(keys_b) > 400
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(desc_a, desc_b)
    uv_a = np.array([keys_a[m.queryIdx].pt for m in matches])
    uv_b = np.array([keys_b[m.trainIdx].pt for m in matches])
    cols, rows = np.round(uv_a).astype(int).T
    z = a.depth_m[rows, cols]
    in_b = transform_points(relative(seq.groundtruth.poses[6], seq.groundtruth.poses[0]),
                            backproject(uv_a[:, 0], uv_a[:, 1], z, seq.intrinsics.K))
    error = np.linalg.norm(project(in_b, seq.intrinsics.K) - uv_b, axis=1)[z > 0]
    assert len(error) > 150 and np.mean(error < 3.0) > 0.8  # matches agree with ground truth


@pytest.mark.parametrize('z', [1.0, 3.0])
def test_depth_noise_matches_the_kinect_model(z):
    truth = np.full((300, 300), z, np.float32)
    measured = apply_kinect_depth_model(truth, np.random.default_rng(1))
    valid = measured > 0
    assert 0.99 < valid.mean() < 1.0  # random dropout only
    error = measured[valid] - z
    model = np.sqrt(depth_noise_sigma(z) ** 2 + depth_step(z) ** 2 / 12)
    assert abs(error.std() / model - 1) < 0.1
    assert abs(error.mean()) < 0.1 * model
    steps = np.diff(np.unique(measured[valid]))
    assert np.allclose(steps[steps.size // 3:2 * steps.size // 3], depth_step(z), rtol=0.05)


def test_rendered_noise_follows_the_model(clean, noisy):
    near = []
    for i in (0, 10, 20):
        truth, measured = clean.render(i).depth_m, noisy.render(i).depth_m
        both = (truth > 2.5) & (truth < 3.5) & (measured > 0)
        near.append((measured - truth)[both] / np.sqrt(depth_noise_sigma(truth[both]) ** 2
                                                       + depth_step(truth[both]) ** 2 / 12))
    assert abs(np.concatenate(near).std() - 1) < 0.15


def test_depth_is_missing_out_of_range_and_at_edges():
    rng = np.random.default_rng(2)
    for z in (MIN_DEPTH_M - 0.05, MAX_DEPTH_M + 0.3):
        truth = np.full((50, 50), z, np.float32)
        assert not apply_kinect_depth_model(truth, rng).any()
        assert not apply_kinect_depth_model(truth, rng, noise=False).any()
    # look across the room into the far corner, past the box at its foot
    scene, K = make_scene('room', 0), Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
    eye, target = np.array([1.1, 0.8, 1.5]), np.array([-3.0, -2.5, 1.0])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    T_world_cam = make_pose(np.stack([right, np.cross(forward, right), forward], axis=1), eye)
    _, truth = render_view(scene, T_world_cam, K)
    measured = apply_kinect_depth_model(truth, rng, scale=0.5)
    far = truth > MAX_DEPTH_M + 0.2
    assert far.sum() > 1000 and not measured[far].any()
    assert (measured[truth < MAX_DEPTH_M - 0.3] > 0).mean() > 0.9
    step = np.abs(np.diff(truth, axis=1)) > 0.3  # a depth discontinuity between columns c, c + 1
    rows, cols = np.nonzero(step)
    assert len(rows) > 50
    assert not measured[rows, cols].any() and not measured[rows, cols + 1].any()


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_trajectories_are_smooth_and_keep_clear_of_surfaces(seed):
    scene = make_scene('room', seed)  # geometry only: the texture atlas is built on first render
    for kind, n in (('sweep', 600), ('loop', 300)):
        poses = camera_trajectory(kind, n, seed)
        steps = [relative(a, b) for a, b in zip(poses[:-1], poses[1:])]
        assert max(np.linalg.norm(T[:3, 3]) for T in steps) < 0.03
        assert max(np.degrees(rotation_angle(T[:3, :3])) for T in steps) < 2.0
        assert scene.distance_to_surface(poses[:, :3, 3]).min() > 0.6
        for R in poses[:, :3, :3]:
            assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # what the camera sees (a coarse grid of rays through the image) is neither too near nor far
    rays = pixel_rays(Intrinsics(525.0, 525.0, 319.5, 239.5).K, *np.mgrid[0:480:16, 0:640:16])
    for T in camera_trajectory('sweep', 600, seed)[::20]:
        depth, _ = scene.raycast(T[:3, 3], rays @ T[:3, :3].T)
        assert depth.min() > 0.6 and np.median(depth) < 4.0


def test_raycast_agrees_with_the_renderer(clean):
    T = clean.groundtruth.poses[5]
    rows, cols = np.mgrid[0:120:7, 0:160:7]
    rays = pixel_rays(clean.intrinsics.K, rows, cols) @ T[:3, :3].T
    depth, _ = clean.scene.raycast(T[:3, 3], rays)
    _, rendered = render_view(clean.scene, T, clean.intrinsics)
    assert np.allclose(depth, rendered[rows.ravel(), cols.ravel()], atol=1e-5)


def test_loop_returns_exactly_to_its_start():
    poses = camera_trajectory('loop', 300, seed=3)
    assert np.array_equal(poses[0], poses[-1])
    length = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert 6.0 < length < 10.0
    # and goes somewhere in between: the pose half-way round faces the other way
    assert np.degrees(rotation_angle(relative(poses[0], poses[150])[:3, :3])) > 150


def test_repeated_scene_shows_one_patch_on_every_wall():
    room, repeated = make_scene('room', 0), make_scene('repeated', 0)
    assert room.patch_sites == [] and len(repeated.patch_sites) == 4
    uv = np.random.default_rng(0).uniform(0.02, 0.78, (500, 2))
    colours = []
    for site in repeated.patch_sites:
        points = site.origin + uv[:, :1] * site.u_axis + uv[:, 1:] * site.v_axis
        assert repeated.distance_to_surface(points).max() < 1e-9
        colours.append(repeated.colour_at(points).astype(float).ravel())
    # the same texture under slightly different light: strongly correlated
    assert min(np.corrcoef(colours[0], c)[0, 1] for c in colours[1:]) > 0.95
    # the plain room, whose textures are otherwise the same, has something else there
    site = repeated.patch_sites[0]
    elsewhere = room.colour_at(site.origin + uv[:, :1] * site.u_axis + uv[:, 1:] * site.v_axis)
    assert np.corrcoef(colours[0], elsewhere.astype(float).ravel())[0, 1] < 0.5


def test_write_tum_folder_round_trip(tmp_path):
    seq = SyntheticSequence(4, seed=0, width=160, height=120)
    out = write_tum_folder(seq, tmp_path / 'rgbd_dataset_synthetic')

    def rows(name):
        return [r.split() for r in (out / name).read_text().splitlines() if not r.startswith('#')]
    rgb_rows, depth_rows, gt_rows = rows('rgb.txt'), rows('depth.txt'), rows('groundtruth.txt')
    assert len(rgb_rows) == len(depth_rows) == len(gt_rows) == 4
    header = (out / 'groundtruth.txt').read_text().splitlines()[2]
    assert header == '# timestamp tx ty tz qx qy qz qw'
    for i, frame in enumerate(seq):
        assert rgb_rows[i] == [f'{frame.stamp:.6f}', f'rgb/{frame.stamp:.6f}.png']
        assert float(depth_rows[i][0]) == pytest.approx(frame.stamp + DEPTH_DELAY_S, abs=1e-6)
        rgb = cv2.imread(str(out / rgb_rows[i][1]), cv2.IMREAD_COLOR)
        assert np.array_equal(cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB), frame.rgb)
        depth = cv2.imread(str(out / depth_rows[i][1]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert np.array_equal(depth == 0, frame.depth_m == 0)
        assert np.abs(depth / 5000.0 - frame.depth_m).max() <= 0.5 / 5000 + 1e-6
        values = [float(x) for x in gt_rows[i]]
        assert values[0] == pytest.approx(frame.stamp, abs=1e-6)
        assert np.allclose(pose_from_tum(values[1:]), seq.groundtruth.poses[i], atol=1e-8)


def test_bad_arguments_name_the_parameter():
    with pytest.raises(ConfigError, match='trajectory'):
        SyntheticSequence(10, trajectory='spiral')
    with pytest.raises(ConfigError, match='scene'):
        SyntheticSequence(10, scene='castle')
    with pytest.raises(ConfigError, match='num_frames'):
        SyntheticSequence(1)
    with pytest.raises(IndexError):
        SyntheticSequence(3, width=80, height=60).render(3)
