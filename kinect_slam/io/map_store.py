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

import json
import logging
import uuid
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinect_slam.errors import DataError

log = logging.getLogger(__name__)

FORMAT, VERSION = 'kinect_slam.map', 2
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
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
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
    aside = path.with_name(path.name + '.partial')
    try:
        with open(aside, 'wb') as handle:
            write(handle)
    except BaseException:
        aside.unlink(missing_ok=True)
        raise
    return aside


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
        document = json.loads(document_path.read_text())
    except (OSError, ValueError) as error:
        raise DataError(f'{document_path}: unreadable map ({error})') from None
    if document.get('format') != FORMAT:
        raise DataError(f'{document_path}: not a kinect_slam map')
    if document.get('version') != VERSION:
        raise DataError(f'{document_path}: map format version {document.get("version")} is not '
                        f'supported (this build reads version {VERSION}; run again to save it)')
    return folder, document


def load_map(path: str | Path) -> MapState:
    """The MapState saved in a map folder (or the run folder holding map/). DataError names the
    file when it is missing, unreadable, of another format or version, or from another save."""
    folder, document = read_document(path)
    arrays = _read_arrays(folder / ARRAYS)
    token = arrays.pop(TOKEN_KEY, None)
    if token is None or str(token) != document.get('token'):
        raise DataError(f'{folder}: {ARRAYS} and {DOCUMENT} come from different saves (one was '
                        f'interrupted?)')
    vocabulary = None
    if (folder / VOCABULARY).is_file():
        vocabulary = _read_arrays(folder / VOCABULARY)
    return MapState(document, arrays, vocabulary, folder)


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as arrays:
            return {name: arrays[name] for name in arrays.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        raise DataError(f'{path}: unreadable ({error})') from None
