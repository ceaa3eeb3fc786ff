"""ROS map_server files: a trinary PGM image and the YAML file that describes it.

Cells carry nav_msgs/OccupancyGrid's values (FREE 0, OCCUPIED 100, UNKNOWN -1) in its row order:
row 0 is the minimum y. The PGM image has row 0 at the top (maximum y), so it is the grid
flipped upside down.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from kinect_slam.config import read_yaml
from kinect_slam.errors import DataError
from kinect_slam.files import write_bytes_atomic, write_text_atomic
from kinect_slam.io.images import read_image
from kinect_slam.native import display

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205  # map_server's trinary pixel values
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196  # map_server's defaults


def to_image(cells: np.ndarray) -> np.ndarray:
    """(rows, cols) uint8 map_server trinary image of grid cells, row 0 at the top (maximum y)."""
    image = np.full(cells.shape, PGM_UNKNOWN, dtype=np.uint8)
    image[cells == FREE] = PGM_FREE
    image[cells == OCCUPIED] = PGM_OCCUPIED
    return image[::-1].copy()


# finer cells make a robot's footprint kernel of millions of cells (1e-300: a numpy error)
MIN_RESOLUTION_M = 1e-4


def write_map_server(directory: str | Path, name: str, cells: np.ndarray, resolution: float,
                     origin: np.ndarray) -> dict[str, Path]:
    """Write `<name>.pgm` (P5), `<name>.yaml` (trinary) and `<name>.png` of grid cells.

    resolution: cell edge, metres; origin: world (x, y) of the minimum corner of cell (0, 0).
    Returns {'pgm': path, 'yaml': path, 'png': path}.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    image = to_image(cells)
    rows, cols = image.shape
    paths = {'pgm': directory / f'{name}.pgm', 'yaml': directory / f'{name}.yaml',
             'png': directory / f'{name}.png'}
    header = f'P5\n# CREATOR: kinect_slam {resolution:.3f} m/pix\n{cols} {rows}\n255\n'
    write_bytes_atomic(paths['pgm'], header.encode('ascii') + image.tobytes())
    meta = {'image': paths['pgm'].name, 'mode': 'trinary', 'resolution': float(resolution),
            'origin': [float(origin[0]), float(origin[1]), 0.0], 'negate': 0,
            'occupied_thresh': OCCUPIED_THRESH, 'free_thresh': FREE_THRESH}
    write_text_atomic(paths['yaml'], yaml.safe_dump(meta, sort_keys=False,
                                                    default_flow_style=None))
    encoded, png = cv2.imencode('.png', image)
    if not encoded:
        raise DataError(f'{display(paths["png"])}: cannot encode the map image')
    write_bytes_atomic(paths['png'], png.tobytes())
    return paths


def read_map_server(yaml_path: str | Path) -> tuple[np.ndarray, float, np.ndarray]:
    """(cells, resolution m, origin (x, y) m) of a map_server `map.yaml` and its image, with
    map_server's thresholds. DataError names the file at fault."""
    yaml_path = Path(yaml_path)
    meta = read_yaml(yaml_path, DataError, 'map')
    if not isinstance(meta, dict):
        raise DataError(f'{yaml_path}: expected a mapping of map_server keys')
    for key in ('image', 'resolution', 'origin'):
        if key not in meta:
            raise DataError(f'{yaml_path}: missing key {key!r}')
    try:
        origin = [float(v) for v in meta['origin']]
        resolution = float(meta['resolution'])
        thresholds = (float(meta.get('occupied_thresh', OCCUPIED_THRESH)),
                      float(meta.get('free_thresh', FREE_THRESH)))
        negate = int(meta.get('negate', 0))
    except (TypeError, ValueError):
        raise DataError(f'{yaml_path}: resolution, origin [x, y, yaw], negate and the '
                        f'thresholds must be numbers') from None
    if not (np.isfinite(resolution) and resolution >= MIN_RESOLUTION_M):
        raise DataError(f'{yaml_path}: resolution must be positive (at least '
                        f'{MIN_RESOLUTION_M:g} m), got {resolution}')
    if len(origin) != 3 or abs(origin[2]) > 1e-9:
        raise DataError(f'{yaml_path}: origin must be [x, y, 0] (rotated maps are not '
                        f'supported), got {meta["origin"]}')
    image_path = Path(meta['image'])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    try:
        image = read_image(image_path, cv2.IMREAD_GRAYSCALE)
    except DataError:
        raise DataError(f'{yaml_path}: cannot read map image {image_path}') from None
    occupancy = image.astype(float) / 255.0
    if not negate:
        occupancy = 1.0 - occupancy
    cells = np.full(image.shape, UNKNOWN, dtype=np.int8)
    cells[occupancy > thresholds[0]] = OCCUPIED
    cells[occupancy < thresholds[1]] = FREE
    return cells[::-1].copy(), resolution, np.array(origin[:2])
