"""Saved maps: the keyframe database, pose graph and tracking state in a folder.

Layout of a map folder (format `kinect_slam.map`, version 1):
- `map.json`: format/version, a save token, the resolved config, keyframes (id, frame index,
  stamp, T_world_cam row-major, intrinsics), pose-graph edges (i, j, kind, active, T_i_j, 6x6
  information in GTSAM's right-perturbation, rotation-first convention), accepted loop closures,
  the odometry state needed to continue (reference keyframe, last relative pose, velocity, last
  stamp, RANSAC generator state), every processed frame's anchor (stamp, keyframe, T_kf_cam)
  and the counters.
- `keyframes.npz`: `save_token` (map.json's token: both files come from one save), per
  keyframe `k<id>_uv` (Nx2 px), `k<id>_descriptors`, `k<id>_points` (Nx3 m, optical frame),
  `k<id>_level_scale`, and its GICP cloud `k<id>_cloud` (Mx3 m) with
  `k<id>_covariances` (Mx3x3 m^2) and `k<id>_normals` (Mx3), when present, and the depth
  points the occupancy map was built from, `k<id>_map_points` (float32, optical frame).
- `vocabulary.npz`: the place-recognition words (`words`, `binary`) when one was trained.
All poses are 4x4 T_world_cam of the colour optical frame; world = first keyframe's camera.
"""
from __future__ import annotations

import json
import logging
import uuid
import zipfile
import zlib
from pathlib import Path

import numpy as np

from kinect_slam.config import Config
from kinect_slam.errors import ConfigError, DataError
from kinect_slam.features import Features
from kinect_slam.odometry import Keyframe
from kinect_slam.types import Intrinsics

log = logging.getLogger(__name__)

FORMAT, VERSION = 'kinect_slam.map', 1
TOKEN_KEY = 'save_token'  # in keyframes.npz, equal to map.json's `token`


def _matrix(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def save_map(slam, path: str | Path) -> Path:
    """Write `slam`'s map into the folder `path` (created); returns it."""
    if slam.config.odometry.keep_keyframes:
        raise ConfigError('a map cannot be saved with odometry.keep_keyframes set: older '
                          'keyframes keep their pose only')
    if slam.mapper is not None:
        slam.mapper.wait()  # T_map_world saved with the map it belongs to (after a levelling)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    odometry = slam.odometry
    arrays: dict[str, np.ndarray] = {}
    keyframes = []
    for k in odometry.keyframes:
        f = k.features
        arrays.update({f'k{k.id}_uv': f.uv, f'k{k.id}_descriptors': f.descriptors,
                       f'k{k.id}_points': f.points_cam, f'k{k.id}_level_scale': f.level_scale})
        if k.cloud is not None:
            arrays[f'k{k.id}_cloud'] = np.asarray(k.cloud.points)
            if k.cloud.has_covariances():
                arrays[f'k{k.id}_covariances'] = np.asarray(k.cloud.covariances)
            if k.cloud.has_normals():
                arrays[f'k{k.id}_normals'] = np.asarray(k.cloud.normals)
        if slam.mapper is not None and k.id in slam.mapper.points_cam:
            arrays[f'k{k.id}_map_points'] = slam.mapper.points_cam[k.id]
        i = k.intrinsics
        keyframes.append({'id': k.id, 'frame_index': k.frame_index, 'stamp': k.stamp,
                          'T_world_cam': k.T_world_cam.tolist(),
                          'intrinsics': [i.fx, i.fy, i.cx, i.cy, i.width, i.height]})
    # map.json and keyframes.npz carry the same token: a pair from two saves (one interrupted
    # between its renames) is refused when loading
    token = uuid.uuid4().hex
    arrays[TOKEN_KEY] = np.array(token)
    written: dict[str, Path] = {}
    try:
        written['keyframes.npz'] = _write_aside(out / 'keyframes.npz',
                                                lambda f: np.savez_compressed(f, **arrays))
        return _write_document(slam, out, keyframes, token, written)
    finally:  # after an error, no temporary file stays behind
        for aside in written.values():
            aside.unlink(missing_ok=True)


def _write_document(slam, out: Path, keyframes: list, token: str,
                    written: dict[str, Path]) -> Path:
    odometry = slam.odometry
    document = {
        'format': FORMAT, 'version': VERSION, 'token': token,
        'config': slam.config.to_dict(),
        'T_map_world': slam.mapper.T_map_world.tolist() if slam.mapper is not None else None,
        'descriptor': {'type': slam.config.features.type, 'binary': odometry.extractor.binary},
        'keyframes': keyframes,
        'odometry': {
            'reference': odometry.reference.id if odometry.reference is not None else None,
            'last_T_reference_cam': odometry.last_T_reference_cam.tolist(),
            'last_T_world_cam': (odometry.last_T_world_cam.tolist()
                                 if odometry.last_T_world_cam is not None else None),
            'velocity': odometry.velocity.tolist(),
            'last_stamp': odometry.last_stamp,
            'ransac_rng': odometry.ransac.rng.bit_generator.state,
        },
        'frames': [[stamp, key, T.tolist()] for stamp, (key, T) in zip(slam._stamps,
                                                                       slam._anchors)],
        'path_length': {str(k): v for k, v in slam._path_length.items()},
        'counters': {'frames': slam.counters.frames, 'lost': slam.counters.lost,
                     'recovered': slam.counters.recovered,
                     'loop_closures': slam.counters.loop_closures,
                     'skipped': slam.counters.skipped,
                     'skip_reasons': list(slam.counters.skip_reasons)},
        'edges': [], 'loops': [],
    }
    if slam.graph is not None:
        document['edges'] = [{'i': e.i, 'j': e.j, 'kind': e.kind, 'active': e.active,
                              'T_i_j': e.T_i_j.tolist(), 'information': e.information.tolist()}
                             for e in slam.graph.edges]
    closer = slam.loop_closer
    if closer is not None:
        document['loops'] = [_match_to_dict(m) for m in closer.accepted]
        document['pending_loops'] = [_match_to_dict(m) for m in closer._pending]
        document['vocabulary_trained_on'] = closer._trained_on
        if closer.index is not None:
            vocabulary = closer.index.vocabulary
            written['vocabulary.npz'] = _write_aside(
                out / 'vocabulary.npz',
                lambda f: np.savez_compressed(f, words=vocabulary.words, binary=vocabulary.binary))
    text = json.dumps(document)
    written['map.json'] = _write_aside(out / 'map.json', lambda f: f.write(text.encode()))
    # Every file is complete before any is replaced; map.json goes last, and a vocabulary of
    # an earlier save that this map does not have is removed.
    for name in ('keyframes.npz', 'vocabulary.npz', 'map.json'):
        if name in written:
            written[name].replace(out / name)
        else:
            (out / name).unlink(missing_ok=True)
    log.info('map with %d keyframes saved to %s', len(keyframes), out)
    return out


def _write_aside(path: Path, write) -> Path:
    """Run write(binary file) on a temporary file beside `path`; returns the temporary path."""
    aside = path.with_name(path.name + '.partial')
    try:
        with open(aside, 'wb') as handle:
            write(handle)
    except BaseException:
        aside.unlink(missing_ok=True)
        raise
    return aside


def _match_to_dict(m) -> dict:
    return {'query': m.query, 'match': m.match, 'T_match_query': m.T_match_query.tolist(),
            'information': m.information.tolist(), 'inliers': m.inliers, 'matches': m.matches}


def _match_from_dict(d: dict):
    from kinect_slam.loop_closure import Match
    return Match(d['query'], d['match'], _matrix(d['T_match_query']), _matrix(d['information']),
                 d['inliers'], d['matches'])


def read_map_document(path: str | Path) -> tuple[Path, dict]:
    """(map folder, parsed map.json); accepts the map folder or the run folder holding map/."""
    folder = Path(path)
    if (folder / 'map' / 'map.json').is_file():
        folder = folder / 'map'
    document_path = folder / 'map.json'
    if not document_path.is_file():
        raise DataError(f'{path}: no saved map (expected {document_path})')
    try:
        document = json.loads(document_path.read_text())
    except (OSError, ValueError) as error:
        raise DataError(f'{document_path}: unreadable map ({error})') from None
    if document.get('format') != FORMAT:
        raise DataError(f'{document_path}: not a kinect_slam map')
    if document.get('version') != VERSION:
        raise DataError(f'{document_path}: map format version {document.get("version")} is not '
                        f'supported (this build reads version {VERSION})')
    return folder, document


def load_keyframes(folder: Path, document: dict, with_clouds: bool = True) -> list[Keyframe]:
    import open3d as o3d
    with _open_arrays(folder / 'keyframes.npz') as arrays:
        if 'token' in document and (TOKEN_KEY not in arrays
                                    or str(arrays[TOKEN_KEY]) != document['token']):
            raise DataError(f'{folder}: keyframes.npz and map.json come from different saves '
                            f'(one was interrupted?)')
        binary = document['descriptor']['binary']
        keyframes = []
        for entry in document['keyframes']:
            key = entry['id']
            features = Features(arrays[f'k{key}_uv'], arrays[f'k{key}_descriptors'],
                                arrays[f'k{key}_points'], binary, arrays[f'k{key}_level_scale'])
            cloud = None
            if with_clouds and f'k{key}_cloud' in arrays:
                cloud = o3d.geometry.PointCloud(
                    o3d.utility.Vector3dVector(arrays[f'k{key}_cloud']))
                if f'k{key}_covariances' in arrays:
                    cloud.covariances = o3d.utility.Matrix3dVector(
                        arrays[f'k{key}_covariances'])
                if f'k{key}_normals' in arrays:
                    cloud.normals = o3d.utility.Vector3dVector(arrays[f'k{key}_normals'])
            fx, fy, cx, cy, width, height = entry['intrinsics']
            keyframes.append(Keyframe(key, entry['frame_index'], entry['stamp'],
                                      _matrix(entry['T_world_cam']), features, cloud,
                                      Intrinsics(fx, fy, cx, cy, int(width), int(height))))
    return keyframes


def _open_arrays(path: Path):
    try:
        return np.load(path)
    except (OSError, ValueError, zipfile.BadZipFile, zlib.error) as error:
        raise DataError(f'{path}: unreadable ({error})') from None


def load_map(path: str | Path, config: Config | None = None,
             T_map_world: np.ndarray | None = None):
    """A Slam restored from a saved map, ready to continue mapping or to localise against.

    Raises DataError naming the folder when the map cannot be read, ConfigError when `config`
    asks for other descriptors than the map holds."""
    folder, document = read_map_document(path)
    try:
        return _restore(folder, document, config, T_map_world)
    except (KeyError, IndexError, TypeError, ValueError, EOFError, zipfile.BadZipFile,
            zlib.error) as error:
        # a map.json or keyframes.npz that lacks a field, or holds one of the wrong shape
        raise DataError(f'{folder}: incomplete or corrupt map ({type(error).__name__}: '
                        f'{error})') from None


def _restore(folder: Path, document: dict, config: Config | None, T_map_world):
    from kinect_slam.place_recognition import PlaceIndex, Vocabulary
    from kinect_slam.pose_graph import Edge
    from kinect_slam.slam import Slam

    saved = document['descriptor']['type']
    if config is not None and config.features.type != saved:
        raise ConfigError(f'features.type is {config.features.type!r} but the map at {folder} '
                          f'holds {saved!r} descriptors')
    slam = Slam(config or Config.from_dict(document['config'], source=str(folder / 'map.json')),
                T_map_world if T_map_world is not None else document.get('T_map_world'))
    odometry = slam.odometry
    odometry.keyframes = load_keyframes(folder, document)
    state = document['odometry']
    if state['reference'] is not None:
        odometry.reference = odometry.keyframes[state['reference']]
    odometry.last_T_reference_cam = _matrix(state['last_T_reference_cam'])
    if state['last_T_world_cam'] is not None:
        odometry.last_T_world_cam = _matrix(state['last_T_world_cam'])
    odometry.velocity = _matrix(state['velocity'])
    odometry.last_stamp = state['last_stamp']
    odometry.ransac.rng.bit_generator.state = state['ransac_rng']
    slam._stamps.extend(f[0] for f in document['frames'])
    slam._anchors.extend((f[1], _matrix(f[2])) for f in document['frames'])
    slam._path_length = {int(k): v for k, v in document['path_length'].items()}
    counters = document['counters']
    slam.counters.frames, slam.counters.lost = counters['frames'], counters['lost']
    slam.counters.recovered = counters['recovered']
    slam.counters.loop_closures = counters['loop_closures']
    slam.counters.skipped = counters.get('skipped', 0)  # absent in maps saved before 2026-12
    slam.counters.skip_reasons.extend(counters.get('skip_reasons', []))
    if slam.graph is not None:
        for k in odometry.keyframes:
            slam.graph.poses[k.id] = k.T_world_cam.copy()
        slam.graph.edges = [Edge(e['i'], e['j'], _matrix(e['T_i_j']), _matrix(e['information']),
                                 e['kind'], e['active']) for e in document['edges']]
        if slam.graph.poses:
            slam.graph.rebuild()
    if slam.mapper is not None:
        with _open_arrays(folder / 'keyframes.npz') as arrays:
            for k in odometry.keyframes:
                if f'k{k.id}_map_points' in arrays:
                    slam.mapper.points_cam[k.id] = arrays[f'k{k.id}_map_points']
        slam.mapper.rebuild(odometry.keyframes, wait=True)
    closer = slam.loop_closer
    if closer is not None:
        closer.accepted = [_match_from_dict(d) for d in document.get('loops', [])]
        closer._pending = [_match_from_dict(d) for d in document.get('pending_loops', [])]
        closer._trained_on = document.get('vocabulary_trained_on', 0)
        if (folder / 'vocabulary.npz').is_file():
            with _open_arrays(folder / 'vocabulary.npz') as words:
                vocabulary = Vocabulary(words['words'], bool(words['binary']))
            closer.index = PlaceIndex(vocabulary)
            for k in odometry.keyframes:
                closer.index.add(k.id, k.features.descriptors)
    return slam
