"""Saved maps on disk: a folder of three files, written so that a reader never mixes two saves.

What is saved comes from `Slam.state()` as a MapState and goes back through `Slam.restore()`;
this module only writes and reads the files and checks their format:
- `map.json`: format `kinect_slam.map`, version, a save token, and the JSON document (config,
  keyframes, odometry and loop-closure state, pose-graph edges, frames, counters; see
  Slam.state()).
- `keyframes.npz`: the arrays by name (per keyframe `k<id>_<name>`) and `save_token`, equal to
  map.json's `token`.
- `vocabulary.npz`: the place-recognition words (`words`, `binary`) when one was trained.
All poses are 4x4 T_world_cam of the colour optical frame; world = first keyframe's camera.
"""
from __future__ import annotations

import contextlib
import json
import logging
import uuid
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinect_slam.errors import DataError, first_line
from kinect_slam.files import prepare_output_folder, require_regular_file, temporary_name
from kinect_slam.io.trajectory import MAX_POSITION_M

log = logging.getLogger(__name__)

# version 3: keyframes may carry `distortion` (their keypoints are undistorted); a build that
# reads only 2 would ignore it. Version 2 maps are read as maps without distortion.
FORMAT, VERSION = 'kinect_slam.map', 3
BINARY_DESCRIPTORS = {'orb': True, 'sift': False, 'surf': False}  # features.type: binary?
ORB_BYTES = 32  # an ORB descriptor's width
READABLE_VERSIONS = (2, 3)
TOKEN_KEY = 'save_token'  # in keyframes.npz, equal to map.json's `token`
DOCUMENT, ARRAYS, VOCABULARY = 'map.json', 'keyframes.npz', 'vocabulary.npz'


@dataclass
class MapState:
    """A map's content: `document` (JSON-able), `arrays` (numpy arrays by name) and the
    place-recognition vocabulary's arrays (None when there is none). `folder`: where it was
    read from (None for a state not read from disk)."""

    document: dict
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    vocabulary: dict[str, np.ndarray] | None = None
    folder: Path | None = None


def save_map(path: str | Path, state: MapState) -> Path:
    """Write `state` into the folder `path` (created); returns it.

    Every file is written aside first and complete before any is replaced; map.json goes last,
    and a vocabulary of an earlier save that this state does not have is removed. No temporary
    file outlives an error.
    """
    out = prepare_output_folder(path, (ARRAYS, VOCABULARY, DOCUMENT), flag='')  # or one line
    # map.json and keyframes.npz carry the same token: a pair from two saves (one interrupted
    # between its renames) is refused when loading
    token = uuid.uuid4().hex
    arrays = dict(state.arrays, **{TOKEN_KEY: np.array(token)})
    document = dict(state.document, format=FORMAT, version=VERSION, token=token)
    written: dict[str, Path] = {}
    try:
        written[ARRAYS] = _write_aside(out / ARRAYS, lambda f: np.savez_compressed(f, **arrays))
        if state.vocabulary is not None:
            written[VOCABULARY] = _write_aside(
                out / VOCABULARY, lambda f: np.savez_compressed(f, **state.vocabulary))
        text = json.dumps(document)
        written[DOCUMENT] = _write_aside(out / DOCUMENT, lambda f: f.write(text.encode()))
        for name in (ARRAYS, VOCABULARY, DOCUMENT):
            if name in written:
                written.pop(name).replace(out / name)
            else:
                (out / name).unlink(missing_ok=True)
    finally:  # after an error, no temporary file stays behind
        for aside in written.values():
            aside.unlink(missing_ok=True)
    log.info('map with %d keyframes saved to %s', len(state.document.get('keyframes', [])), out)
    return out


def _write_aside(path: Path, write) -> Path:
    """Run write(binary file) on a temporary file beside `path`; returns the temporary path."""
    aside = temporary_name(path)
    try:
        with open(aside, 'wb') as handle:
            write(handle)
    except BaseException:
        aside.unlink(missing_ok=True)
        raise
    return aside


def remove_map(path: str | Path) -> None:
    """Remove the files of a saved map in the folder `path` (and the folder once empty)."""
    folder = Path(path)
    for name in (DOCUMENT, ARRAYS, VOCABULARY):
        (folder / name).unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # absent, or holding other files
        folder.rmdir()


def map_folder(path: str | Path) -> Path:
    """The map folder of `path`: the folder itself or the run folder's map/."""
    folder = Path(path)
    if (folder / 'map' / DOCUMENT).is_file():
        folder = folder / 'map'
    return folder


def read_document(path: str | Path) -> tuple[Path, dict]:
    """(map folder, parsed map.json) of a map folder or of the run folder holding map/."""
    folder = map_folder(path)
    document_path = folder / DOCUMENT
    if not document_path.is_file():
        raise DataError(f'{path}: no saved map (expected {document_path})')
    try:
        document = json.loads(document_path.read_bytes())
    except OSError as error:
        raise DataError(f'{document_path}: unreadable map ({error.strerror or error})') from None
    except (ValueError, RecursionError) as error:  # not JSON (UnicodeDecodeError included)
        raise DataError(f'{document_path}: unreadable map (not JSON: {first_line(error)})'
                        ) from None
    if not isinstance(document, dict) or document.get('format') != FORMAT:
        raise DataError(f'{document_path}: not a kinect_slam map')
    if document.get('version') not in READABLE_VERSIONS:
        # (repr: a version written as text, "3", would read as the 3 it is not)
        raise DataError(f'{document_path}: map format version {document.get("version")!r} is '
                        f'not supported (this build reads versions '
                        f'{", ".join(map(str, READABLE_VERSIONS))}; run again to save it)')
    return folder, document


def load_map(path: str | Path) -> MapState:
    """The MapState saved in a map folder (or the run folder holding map/), checked before use
    (check_document, check_arrays). DataError names the file (and the field) when it is
    missing, unreadable, damaged, of another format or version, or from another save."""
    folder, document = read_document(path)
    check_document(document, folder / DOCUMENT)
    arrays = _read_arrays(folder / ARRAYS)
    token = arrays.pop(TOKEN_KEY, None)
    if token is None or str(token) != document.get('token'):
        raise DataError(f'{folder}: {ARRAYS} and {DOCUMENT} come from different saves (one was '
                        f'interrupted?)')
    check_arrays(arrays, document, folder / ARRAYS)
    vocabulary = None
    if (folder / VOCABULARY).is_file():
        vocabulary = _read_arrays(folder / VOCABULARY)
        check_vocabulary(vocabulary, arrays, folder / VOCABULARY)
    return MapState(document, arrays, vocabulary, folder)


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    require_regular_file(path)
    try:
        with np.load(path) as arrays:
            return {name: arrays[name] for name in arrays.files}
    except ValueError as error:
        if 'allow_pickle' in str(error):  # an object array: not what a save writes
            raise DataError(f'{path}: damaged or not a kinect_slam map file (it holds Python '
                            f'objects, not numeric arrays)') from None
        raise DataError(f'{path}: unreadable ({first_line(error)})') from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as error:
        raise DataError(f'{path}: unreadable ({first_line(error) or type(error).__name__})'
                        ) from None


# --- checks of a loaded map: every field Slam.restore reads, with its type, shape and range --

class _Checker:
    """Raises DataError naming the file and the field path (`keyframes[3].T_world_cam`)."""

    def __init__(self, file: Path):
        self.file = file

    def fail(self, where: str, wanted: str, value=None, show: bool = True):
        got = f', got {_shown(value)}' if show else ''
        raise DataError(f'{self.file}: {where}: expected {wanted}{got}')

    def mapping(self, value, where: str, keys: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            self.fail(where, f'an object with {", ".join(keys)}', value)
        for key in keys:
            if key not in value:
                self.fail(where, f'the field {key!r}', show=False)
        return value

    def sequence(self, value, where: str) -> list:
        if not isinstance(value, list):
            self.fail(where, 'a list', value)
        return value

    def integer(self, value, where: str, low: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            self.fail(where, f'an integer >= {low}', value)
        return value

    def number(self, value, where: str, optional: bool = False) -> float | None:
        if value is None and optional:
            return None
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not np.isfinite(value)):
            self.fail(where, 'a finite number', value)
        return float(value)

    def matrix(self, value, where: str, shape: tuple[int, ...], optional: bool = False):
        if value is None and optional:
            return None
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            array = None
        if array is None or array.shape != shape or not np.all(np.isfinite(array)):
            self.fail(where, f'a {"x".join(map(str, shape))} matrix of finite numbers', value)
        return array

    def pose(self, value, where: str, optional: bool = False):
        T = self.matrix(value, where, (4, 4), optional)
        if T is not None:
            R = T[:3, :3]
            if (np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9
                    or np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0
                    or np.abs(T[:3, 3]).max() > MAX_POSITION_M):
                self.fail(where, f'a rigid transform (rotation and translation, within '
                          f'{MAX_POSITION_M:g} m)', value)
        return T

    def keyframe_id(self, value, where: str, ids: int, optional: bool = False):
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < ids:
            self.fail(where, f'a keyframe id (0 to {ids - 1})', value)
        return value


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + '...'


def check_document(document, file: Path) -> None:
    """DataError naming `file` and the field when map.json lacks a field Slam.restore reads,
    holds one of the wrong type or shape, a non-finite number, a pose that is not rigid, or a
    keyframe id that is not one of the map's."""
    check = _Checker(file)
    check.mapping(document, 'the document', ('config', 'T_map_world', 'descriptor', 'keyframes',
                                             'odometry', 'frames', 'path_length', 'counters',
                                             'edges', 'loop_closure'))
    if not isinstance(document['config'], dict):
        check.fail('config', 'an object of config sections', document['config'])
    check.pose(document['T_map_world'], 'T_map_world', optional=True)
    descriptor = check.mapping(document['descriptor'], 'descriptor', ('type', 'binary'))
    if (descriptor['type'] not in BINARY_DESCRIPTORS
            or descriptor['binary'] is not BINARY_DESCRIPTORS[descriptor['type']]):
        check.fail('descriptor', 'a type (' + ', '.join(BINARY_DESCRIPTORS) + ') and its binary '
                   'flag', descriptor)
    features = document['config'].get('features')
    if isinstance(features, dict) and features.get('type', descriptor['type']) != descriptor[
            'type']:  # the map's own config must describe its descriptors
        check.fail('config.features.type', f'{descriptor["type"]!r}, the descriptors\' type',
                   features.get('type'))
    keyframes = check.sequence(document['keyframes'], 'keyframes')
    if not keyframes:
        check.fail('keyframes', 'at least one keyframe', show=False)
    ids = len(keyframes)
    for index, entry in enumerate(keyframes):
        where = f'keyframes[{index}]'
        check.mapping(entry, where, ('id', 'frame_index', 'stamp', 'T_world_cam', 'intrinsics'))
        if entry['id'] != index or isinstance(entry['id'], bool):
            check.fail(f'{where}.id', f'{index} (keyframes are numbered in order)', entry['id'])
        check.integer(entry['frame_index'], f'{where}.frame_index')
        check.number(entry['stamp'], f'{where}.stamp')
        check.pose(entry['T_world_cam'], f'{where}.T_world_cam')
        intrinsics = entry['intrinsics']
        if (not isinstance(intrinsics, list) or len(intrinsics) != 6
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and np.isfinite(v) and v > 0 for v in intrinsics)
                or not all(isinstance(v, int) for v in intrinsics[4:])):
            check.fail(f'{where}.intrinsics', 'fx, fy, cx, cy (positive) and an image width and '
                       'height (integers)', intrinsics)
        distortion = entry.get('distortion', [])
        if (not isinstance(distortion, list) or len(distortion) not in (0, 4, 5)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and np.isfinite(v) for v in distortion)):
            check.fail(f'{where}.distortion', '4 or 5 finite coefficients (k1, k2, p1, p2[, k3])',
                       distortion)
    odometry = check.mapping(document['odometry'], 'odometry',
                             ('reference', 'last_T_reference_cam', 'last_T_world_cam',
                              'velocity', 'last_stamp', 'ransac_rng'))
    check.keyframe_id(odometry['reference'], 'odometry.reference', ids, optional=True)
    check.pose(odometry['last_T_reference_cam'], 'odometry.last_T_reference_cam')
    check.pose(odometry['last_T_world_cam'], 'odometry.last_T_world_cam', optional=True)
    check.pose(odometry['velocity'], 'odometry.velocity')
    check.number(odometry['last_stamp'], 'odometry.last_stamp', optional=True)
    rng = check.mapping(odometry['ransac_rng'], 'odometry.ransac_rng', ('bit_generator', 'state'))
    try:  # the generator's own check of its state
        np.random.default_rng().bit_generator.state = rng
    except (TypeError, ValueError, KeyError, OverflowError):
        check.fail('odometry.ransac_rng', 'a PCG64 generator state', rng)
    if 'lever' in odometry:  # gicp.lever's normal equations (maps saved before it have none)
        lever = check.mapping(odometry['lever'], 'odometry.lever', ('normal', 'rhs'))
        normal = check.matrix(lever['normal'], 'odometry.lever.normal', (3, 3))
        check.matrix(lever['rhs'], 'odometry.lever.rhs', (3,))
        if not (np.allclose(normal, normal.T) and np.linalg.eigvalsh(normal).min() > 0):
            check.fail('odometry.lever.normal', 'a symmetric positive definite 3x3 matrix',
                       lever['normal'])
    for index, entry in enumerate(check.sequence(document['frames'], 'frames')):
        where = f'frames[{index}]'
        if not isinstance(entry, list) or len(entry) != 3:
            check.fail(where, '[stamp, keyframe id, T_keyframe_cam]', entry)
        check.number(entry[0], f'{where} stamp')
        check.keyframe_id(entry[1], f'{where} keyframe', ids)
        check.pose(entry[2], f'{where} T_keyframe_cam')
    path_length = document['path_length']
    if not isinstance(path_length, dict):
        check.fail('path_length', 'an object of keyframe id: metres', path_length)
    for key, value in path_length.items():
        if not (isinstance(key, str) and key.isdigit() and int(key) < ids):
            check.fail('path_length', 'keyframe ids as keys', key)
        check.number(value, f'path_length[{key}]')
    counters = check.mapping(document['counters'], 'counters',
                             ('frames', 'lost', 'recovered', 'loop_closures', 'skipped',
                              'skip_reasons'))
    for name in ('frames', 'lost', 'recovered', 'loop_closures', 'skipped'):
        check.integer(counters[name], f'counters.{name}')
    reasons = check.sequence(counters['skip_reasons'], 'counters.skip_reasons')
    if not all(isinstance(reason, str) for reason in reasons):
        check.fail('counters.skip_reasons', 'a list of texts', reasons)
    for index, edge in enumerate(check.sequence(document['edges'], 'edges')):
        where = f'edges[{index}]'
        check.mapping(edge, where, ('i', 'j', 'kind', 'active', 'T_i_j', 'information'))
        check.keyframe_id(edge['i'], f'{where}.i', ids)
        check.keyframe_id(edge['j'], f'{where}.j', ids)
        if not isinstance(edge['kind'], str) or not isinstance(edge['active'], bool):
            check.fail(where, 'a kind (text) and an active flag', edge)
        check.pose(edge['T_i_j'], f'{where}.T_i_j')
        check.matrix(edge['information'], f'{where}.information', (6, 6))
    loop_closure = document['loop_closure']
    if loop_closure is not None:
        check.mapping(loop_closure, 'loop_closure',
                      ('loops', 'pending_loops', 'vocabulary_trained_on'))
        check.integer(loop_closure['vocabulary_trained_on'], 'loop_closure.vocabulary_trained_on')
        training_on = loop_closure.get('vocabulary_training_on')  # optional: since 2026-12-25
        if training_on is not None and not 1 <= check.integer(
                training_on, 'loop_closure.vocabulary_training_on') <= ids:
            check.fail('loop_closure.vocabulary_training_on', f'1 to {ids} (keyframes)',
                       training_on)
        for name in ('loops', 'pending_loops'):
            for index, loop in enumerate(check.sequence(loop_closure[name],
                                                        f'loop_closure.{name}')):
                where = f'loop_closure.{name}[{index}]'
                check.mapping(loop, where, ('query', 'match', 'T_match_query', 'information',
                                            'inliers', 'matches'))
                check.keyframe_id(loop['query'], f'{where}.query', ids)
                check.keyframe_id(loop['match'], f'{where}.match', ids)
                check.pose(loop['T_match_query'], f'{where}.T_match_query')
                check.matrix(loop['information'], f'{where}.information', (6, 6))
                check.integer(loop['inliers'], f'{where}.inliers')
                check.integer(loop['matches'], f'{where}.matches')


def check_arrays(arrays: dict[str, np.ndarray], document: dict, file: Path) -> None:
    """DataError naming `file` and the array when a keyframe's features (uv, descriptors,
    points, level_scale) or its optional cloud (cloud, covariances, normals) and map points are
    missing, of the wrong shape or type, or hold non-finite numbers."""
    check = _Checker(file)
    layout = None  # (width, dtype) of every keyframe's descriptors: the first one's
    dtype = np.uint8 if document['descriptor']['binary'] else np.float32
    if document['descriptor']['type'] == 'orb':
        layout = (ORB_BYTES, np.dtype(np.uint8))
    features = 0
    for entry in document['keyframes']:
        prefix = f'k{entry["id"]}_'
        for name in ('uv', 'descriptors', 'points', 'level_scale'):
            if prefix + name not in arrays:
                check.fail(prefix + name, "the array (the keyframe's features)", show=False)
        count = len(arrays[prefix + 'uv']) if arrays[prefix + 'uv'].ndim else -1
        descriptors = arrays[prefix + 'descriptors']
        if descriptors.ndim == 2 and layout is None:
            layout = (descriptors.shape[1], descriptors.dtype)
        if (descriptors.ndim != 2 or len(descriptors) != count or descriptors.dtype != dtype
                or descriptors.shape[1] == 0
                or (descriptors.shape[1], descriptors.dtype) != layout):
            check.fail(prefix + 'descriptors', f'{count} rows of {np.dtype(dtype).name} with '
                       f'the columns of every keyframe\'s ({layout[0] if layout else "?"})',
                       f'{descriptors.shape} {descriptors.dtype}')
        features += max(count, 0)
        shapes = {'uv': (count, 2), 'points': (count, 3), 'level_scale': (count,)}
        cloud = arrays.get(prefix + 'cloud')
        if cloud is not None:
            size = len(cloud) if cloud.ndim else -1
            shapes.update(cloud=(size, 3), covariances=(size, 3, 3), normals=(size, 3))
        if prefix + 'map_points' in arrays:
            points = arrays[prefix + 'map_points']
            shapes['map_points'] = (len(points) if points.ndim else -1, 3)
        for name, shape in shapes.items():
            array = arrays.get(prefix + name)
            if array is None:
                if name in ('covariances', 'normals'):
                    continue
                check.fail(prefix + name, 'the array', show=False)
            if (array.shape != shape or array.dtype.kind != 'f'
                    or not np.all(np.isfinite(array))):
                check.fail(prefix + name, f'a {shape} array of finite numbers',
                           f'{array.shape} {array.dtype}')
    if not features:  # nothing to match a frame or an image against
        check.fail('k*_descriptors', 'the features of at least one keyframe', 'none', show=False)


def check_vocabulary(vocabulary: dict[str, np.ndarray], arrays: dict[str, np.ndarray],
                     file: Path) -> None:
    """DataError naming `file` when the words are missing or do not fit the descriptors."""
    check = _Checker(file)
    words, binary = vocabulary.get('words'), vocabulary.get('binary')
    if words is None or binary is None or binary.shape != () or binary.dtype != bool:
        check.fail('words and binary', 'both arrays', sorted(vocabulary), show=True)
    descriptors = arrays['k0_descriptors']
    if (words.ndim != 2 or len(words) == 0 or words.shape[1] != descriptors.shape[1]
            or words.dtype != descriptors.dtype):
        check.fail('words', f'rows like the descriptors ({descriptors.shape[1]} '
                   f'{descriptors.dtype})', f'{words.shape} {words.dtype}')
