"""The map outputs of a run folder: map.bt (OctoMap), map.pgm / map.yaml / map.png (the 2D grid
in ROS map_server format), cloud.ply and mesh.ply (keyframes at their latest poses), all in the
map frame."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from kinect_slam.mapping import dense
from kinect_slam.mapping.mapper import Mapper


def write_map_outputs(out: Path, mapper: Mapper, keyframes,
                      stop: Callable[[], bool] = lambda: False) -> dict[str, Path]:
    """Write the map files of `mapper` into out (after its pending work), each atomically;
    returns them by kind ('octree', 'pgm', 'yaml', 'png', 'cloud', 'mesh'). stop() is asked
    between files: when it says so, the rest are not written."""
    octree = mapper.octree  # waits for pending insertions and rebuilds
    written = {'octree': octree.save(out / 'map.bt')}
    if octree.bounds() is not None and not stop():
        written.update(mapper.grid().save_map_server(out, 'map'))
    parts = mapper.cloud_parts(keyframes) if not stop() else []
    if parts:
        cfg = mapper.config.mapping
        points, colours = dense.cloud_from_parts(parts, voxel=cfg.cloud_voxel_m)
        written['cloud'] = dense.write_cloud_ply(out / 'cloud.ply', points, colours)
        if cfg.mesh and len(points) > 100 and not stop():
            cameras = np.array([part[2][:3, 3] for part in parts])
            mesh = dense.build_mesh(
                dense.open3d_cloud(*dense.voxel_down_sample(points, colours, cfg.mesh_voxel_m)),
                cameras, depth=cfg.poisson_depth, density_quantile=cfg.density_quantile)
            written['mesh'] = dense.write_ply(out / 'mesh.ply', mesh)
    return written
