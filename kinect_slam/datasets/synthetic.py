"""Deterministic synthetic RGB-D sequences with exact ground truth.

A textured room (world frame: z up, floor at z = 0, metres) with boxes is ray-cast analytically, so
depth and colour are exact functions of the camera pose T_world_cam (optical frame: z forward,
x right, y down). A Kinect-like sensor model then degrades the depth. Everything follows from
the seed: frame i's noise from (seed, i), so render(i) gives the same frame however it is reached.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import statistics
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.tum import read_file_list
from kinect_slam.errors import ConfigError, DataError
from kinect_slam.files import prepare_output_folder
from kinect_slam.geometry import interpolate_pose, invert, make_pose, pose_to_tum, row_times
from kinect_slam.native import display
from kinect_slam.types import DEFAULT_INTRINSICS, Intrinsics, RgbdFrame, Trajectory

log = logging.getLogger(__name__)

FRAME_RATE_HZ = 30.0
ROLLING_BANDS = 24  # a rolling shutter's rows are rendered in this many bands of one pose each
START_STAMP = 1000.0          # s, stamp of frame 0
DEPTH_DELAY_S = 0.005         # depth stamps trail colour stamps in written TUM folders
TEXEL_M = 0.004               # texture resolution on every surface
_PAD = 2                      # texels of replicated border around each face in the atlas
ROOM_LO, ROOM_HI = np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 2.8])
CAMERA_ZONE = np.array([1.2, 0.9])   # |x|, |y| the trajectories stay within
CLEARANCE_M = 0.6                    # boxes keep at least this far from the camera zone
LIGHT_WORLD = np.array([0.4, -0.3, 2.5])

# Kinect v1 depth model (Khoshelham & Elberink 2012; Nguyen et al. 2012).
SENSOR_FOCAL_PX = 525.0       # at the sensor's native 640x480, whatever size is rendered
BASELINE_M = 0.075
DISPARITY_STEP_PX = 1.0 / 8.0
MIN_DEPTH_M, MAX_DEPTH_M = 0.5, 4.5
DROPOUT = 0.005               # fraction of pixels lost at random
EDGE_JUMP = 0.04              # relative depth jump across 2 native pixels that marks an edge
COLOUR_NOISE = 2.0            # grey levels, std
NEAR_M = 0.05                 # every surface is >= CLEARANCE_M away, so nothing nearer is seen

_CORNER_SIGNS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
_EDGES = [(i, i ^ bit) for i in range(8) for bit in (1, 2, 4) if not i & bit]


@dataclass(frozen=True)
class Box:
    """A box rotated by `yaw` (rad) about the world z axis; center and half extents in metres."""

    center: np.ndarray
    half: np.ndarray
    yaw: float = 0.0

    @property
    def R(self) -> np.ndarray:
        """R_world_box."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """8x3 world corners; corners i and i ^ 1, i ^ 2, i ^ 4 share an edge."""
        return self.center + (_CORNER_SIGNS * self.half) @ self.R.T

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of Nx3 world points to the box's surface."""
        q = np.abs((points - self.center) @ self.R) - self.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return np.where(np.all(q <= 0, axis=1), -q.max(axis=1), outside)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return np.all(np.abs((points - self.center) @ self.R) < self.half + margin, axis=1)


_ROOM = Box((ROOM_LO + ROOM_HI) / 2, (ROOM_HI - ROOM_LO) / 2)


@dataclass(frozen=True)
class Face:
    """The textured rectangle origin + u u_axis + v v_axis, 0 <= (u, v) <= size (m)."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    normal: np.ndarray          # unit, towards free space
    size: tuple[float, float]
    owner: int                  # -1 = room, else index into Scene.boxes
    visible: bool = True        # False when it lies on another surface (a box bottom, say)


class Scene:
    """The room (seen from inside) plus boxes, with a texture atlas painted as views show it.

    bounds: 2x3 room corners (m). boxes: list of Box. faces: every textured rectangle.
    patch_sites: where the repeated 0.8 m texture patch lies (rectangles on the walls; empty
    unless `repeated`). Colour is a function of the surface point only (albedo times Lambertian
    shading from a fixed point light, baked into the atlas), so every view of a point sees the
    same colour.
    """

    def __init__(self, boxes: list[Box], seed: int = 0, repeated: bool = False):
        self.boxes, self.bounds, self._seed = list(boxes), np.stack([ROOM_LO, ROOM_HI]), seed
        self._paint_lock, self._made = threading.Lock(), None
        if len(self.boxes) > 41:
            raise ConfigError(f'synthetic scene: face ids are uint8, so at most 41 boxes, '
                              f'got {len(self.boxes)}')
        self.faces: list[Face] = []
        # face_index[p, axis, side]: face of primitive p (0 = room, k + 1 = box k); side 1 = +half
        self.face_index = np.zeros((len(boxes) + 1, 3, 2), np.uint8)
        for p, box in enumerate([_ROOM] + self.boxes):
            for axis, side in itertools.product(range(3), range(2)):
                b, c = (axis + 1) % 3, (axis + 2) % 3
                local = -box.half.copy()
                local[axis] = (2 * side - 1) * box.half[axis]
                normal = box.R[:, axis] * (2 * side - 1) * (-1 if p == 0 else 1)
                centre = box.center + box.R @ np.where(np.arange(3) == axis, local, 0.0)
                visible = self._distance(centre[None], skip=p - 1)[0] > 1e-6
                self.face_index[p, axis, side] = len(self.faces)
                self.faces.append(Face(box.center + box.R @ local, box.R[:, b], box.R[:, c],
                                       normal, (2 * box.half[b], 2 * box.half[c]), p - 1, visible))
        rng = np.random.default_rng([seed, 4])
        self.patch_sites = []
        for f in self.faces if repeated else []:
            if f.owner == -1 and f.normal[2] == 0:  # the four walls
                u, v = np.round(rng.uniform(0.2, 0.8, 2) * (np.array(f.size) - 0.8) / TEXEL_M)
                corner = f.origin + TEXEL_M * (u * f.u_axis + v * f.v_axis)
                self.patch_sites.append(Face(corner, f.u_axis, f.v_axis, f.normal, (0.8, 0.8), -1))

    def _distance(self, points: np.ndarray, skip: int | None = None) -> np.ndarray:
        """Distance to the nearest surface, ignoring primitive `skip` (-1 = room, k = box k)."""
        d = [_ROOM.surface_distance(points)] if skip != -1 else []
        d += [b.surface_distance(points) for k, b in enumerate(self.boxes) if k != skip]
        return np.min(d, axis=0)

    @property
    def atlas(self) -> np.ndarray:
        """H x 4096 x 3 uint8 RGB texels (TEXEL_M) of every face, shading baked in (read-only)."""
        return self.painted(range(len(self.faces)))

    def painted(self, faces: Iterable[int]) -> np.ndarray:
        """The atlas (read-only) with at least `faces` painted. A face's texels are made when a
        view first shows it (half a second for the room's 66 faces; the default sweep's first
        view shows 9); they are the same whichever face comes first, since the random numbers
        of every face were drawn up front, in one order."""
        atlas = self._textures[0]
        with self._paint_lock:
            for k in faces:
                if self._unpainted[k] is not None:
                    self._paint(k, *self._unpainted[k])
                    self._unpainted[k] = None
        return atlas

    @property
    def _textures(self) -> tuple[np.ndarray, np.ndarray]:
        with self._paint_lock:  # one atlas, also when two threads render the first views
            if self._made is None:
                self._made = self._make_textures()
            return self._made

    def _make_textures(self) -> tuple[np.ndarray, np.ndarray]:
        """(atlas, lut), the atlas still unpainted: lut[:, k] maps a world point p on face k to
        the atlas pixel x = p . lut[0:3, k] + lut[3, k], y = p . lut[4:7, k] + lut[7, k]."""
        # a replicated border of `pad` texels: bilinear sampling never reads another face
        rng, pad, width = np.random.default_rng([self._seed, 3]), _PAD, 4096
        sizes = [(int(np.ceil(f.size[0] / TEXEL_M)), int(np.ceil(f.size[1] / TEXEL_M)))
                 for f in self.faces]
        offsets, x, y, shelf = [None] * len(sizes), 0, 0, 0
        for k in sorted(range(len(sizes)), key=lambda k: -sizes[k][1]):  # shelf packing
            w, h = sizes[k][0] + 2 * pad, sizes[k][1] + 2 * pad
            if x + w > width:
                x, y, shelf = 0, y + shelf, 0
            offsets[k], x, shelf = (x, y), x + w, max(shelf, h)
        self._atlas = np.zeros((y + shelf, width, 3), np.uint8)  # painted in place
        lut = np.zeros((8, 256), np.float32)
        self._patch = _TextureDraws(200, 200, rng)  # drawn even if unused: 'room' and 'repeated'
        self._unpainted = []                        # then agree
        for k, (face, (w, h), (x0, y0)) in enumerate(zip(self.faces, sizes, offsets)):
            self._unpainted.append((w, h, x0, y0, _TextureDraws(w, h, rng)))
            ax, ay = face.u_axis / TEXEL_M, face.v_axis / TEXEL_M  # texel i is centred on pixel i
            lut[:, k] = [*ax, x0 + pad - 0.5 - face.origin @ ax,
                         *ay, y0 + pad - 0.5 - face.origin @ ay]
        atlas = self._atlas.view()
        atlas.flags.writeable = False
        return atlas, lut

    def _paint(self, k: int, w: int, h: int, x0: int, y0: int, draws: '_TextureDraws') -> None:
        """Face k's texels (and its border) into the atlas."""
        face = self.faces[k]
        tex = draws.paint()
        for site in self.patch_sites:
            if face.owner == -1 and site.normal @ face.normal > 0.5:  # the wall it lies on
                if isinstance(self._patch, _TextureDraws):
                    self._patch = self._patch.paint()
                u0, v0 = np.round((site.origin - face.origin) @ np.stack(
                    [face.u_axis, face.v_axis], axis=1) / TEXEL_M).astype(int)
                tex[v0:v0 + 200, u0:u0 + 200] = self._patch
        tex = cv2.GaussianBlur(tex, (0, 0), 0.7)  # pre-filter against minification aliasing
        tex = cv2.multiply(tex, self._shading(face, w, h), dtype=cv2.CV_8U)
        self._atlas[y0:y0 + h + 2 * _PAD, x0:x0 + w + 2 * _PAD] = cv2.copyMakeBorder(
            tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)

    @staticmethod
    def _shading(face: Face, w: int, h: int, step: int = 16) -> np.ndarray:
        """Lambertian factor of the point light on a coarse grid, upsampled (it varies slowly)."""
        u, v = np.arange(0, w + step, step) * TEXEL_M, np.arange(0, h + step, step) * TEXEL_M
        to_light = LIGHT_WORLD - face.origin - (u[None, :, None] * face.u_axis
                                                + v[:, None, None] * face.v_axis)
        dist = np.linalg.norm(to_light, axis=-1)
        shade = 0.35 + 0.8 * np.clip(to_light @ face.normal / dist, 0, 1) / (1 + 0.04 * dist ** 2)
        fine = cv2.resize(np.repeat(shade[..., None], 3, axis=2).astype(np.float32),
                          (len(u) * step, len(v) * step))
        return fine[step // 2:step // 2 + h, step // 2:step // 2 + w]  # h x w x 3

    def atlas_coords(self, p: list[np.ndarray], face: np.ndarray):
        """float32 atlas pixel (x, y) of world points with coordinates p[0..2] on faces `face`.

        face: 2-D uint8 array; p: three arrays of its shape.
        """
        c = [cv2.LUT(face, row) for row in self._textures[1]]
        return (p[0] * c[0] + p[1] * c[1] + p[2] * c[2] + c[3],
                p[0] * c[4] + p[1] * c[5] + p[2] * c[6] + c[7])

    def cast(self, origin: np.ndarray, d: list[np.ndarray], windows: list | None = None):
        """Nearest hit of the rays origin + t d, origin inside the room and outside every box.

        d: three equal-shape float32 arrays (world direction components). windows: per box, the
        index region of the ray arrays that can hit it (None: no ray can); default all rays.
        Returns (t, face): float32 ray parameter (the depth when d is the optical ray with
        z = 1) and uint8 face index.
        """
        o = [float(v) for v in origin]
        with np.errstate(divide='ignore', invalid='ignore'):
            inv = [1.0 / c for c in d]
            exits = [np.maximum(float(ROOM_HI[a] - o[a]) * inv[a],
                                float(ROOM_LO[a] - o[a]) * inv[a]) for a in range(3)]
            t, face = exits[0], np.where(d[0] > 0, *self.face_index[0, 0, ::-1])
            for a in (1, 2):
                closer = exits[a] < t
                t = np.where(closer, exits[a], t)
                face = np.where(closer, np.where(d[a] > 0, *self.face_index[0, a, ::-1]), face)
            for k, win in enumerate(windows or [np.s_[...]] * len(self.boxes)):
                if win is not None:
                    self._hit_box(k, o, [c[win] for c in d], t[win], face[win])
        return t, face

    def _hit_box(self, k: int, o: list[float], d: list[np.ndarray], t, face) -> None:
        """Slab test of box k; writes nearer hits into the views t and face."""
        box = self.boxes[k]
        rel = (np.asarray(o) - box.center) @ box.R
        if box.yaw:  # ray directions into the box frame
            c, s = float(np.cos(box.yaw)), float(np.sin(box.yaw))
            d = [c * d[0] + s * d[1], c * d[1] - s * d[0], d[2]]
        near, far = [], []
        for a in range(3):
            t1, t2 = [float(sign * box.half[a] - rel[a]) / d[a] for sign in (-1, 1)]
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
        t_in = np.maximum(np.maximum(near[0], near[1]), near[2])
        hit = (t_in < np.minimum(np.minimum(far[0], far[1]), far[2])) & (t_in > 0) & (t_in < t)
        fi = self.face_index[k + 1]  # a ray enters through the +half face when d < 0
        entry = np.where(d[2] < 0, fi[2, 1], fi[2, 0])
        entry = np.where(near[1] >= near[2], np.where(d[1] < 0, fi[1, 1], fi[1, 0]), entry)
        entry = np.where((near[0] >= near[1]) & (near[0] >= near[2]),
                         np.where(d[0] < 0, fi[0, 1], fi[0, 0]), entry)
        np.copyto(t, t_in, where=hit)
        np.copyto(face, entry, where=hit)

    def raycast(self, origin: np.ndarray, directions: np.ndarray):
        """(t, face) of Nx3 world rays from `origin`: hits at origin + t * direction."""
        return self.cast(origin, [np.asarray(directions[:, a], np.float32) for a in range(3)])

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of Nx3 world points to the nearest true surface."""
        return self._distance(np.asarray(points, dtype=float))

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n x 3 world points uniform over the exposed surfaces (none inside or under a box)."""
        faces = [f for f in self.faces if f.visible]
        area = np.array([f.size[0] * f.size[1] for f in faces])
        out = []
        while sum(map(len, out)) < n:
            pick = rng.choice(len(faces), size=2 * n, p=area / area.sum())
            uv = rng.random((2 * n, 2))
            for k in np.unique(pick):
                f = faces[k]
                u, v = (uv[pick == k] * f.size).T
                p = f.origin + np.outer(u, f.u_axis) + np.outer(v, f.v_axis)
                covered = [b.contains(p, 1e-6) for j, b in enumerate(self.boxes) if j != f.owner]
                out.append(p[~np.any(covered, axis=0)])
        return np.concatenate(out)[:n]

    def colour_at(self, points: np.ndarray) -> np.ndarray:
        """Nx3 uint8 RGB of world points on the surface: the colour every view renders there."""
        points = np.asarray(points, dtype=float)
        best, face = np.full(len(points), np.inf), np.zeros(len(points), np.uint8)
        for k, f in enumerate(self.faces):
            rel = points - f.origin
            u, v, w = rel @ f.u_axis, rel @ f.v_axis, np.abs(rel @ f.normal)
            take = ((u > -1e-6) & (u < f.size[0] + 1e-6) & (v > -1e-6) & (v < f.size[1] + 1e-6)
                    & (w < best))
            best[take], face[take] = w[take], k
        rows = -(-len(points) // 1024)  # remap wants images under 32767 pixels a side
        grid = np.zeros((rows * 1024, 4), np.float32)
        grid[:len(points), :3], grid[:len(points), 3] = points, face
        grid = grid.reshape(rows, 1024, 4)
        map_x, map_y = self.atlas_coords([grid[..., a] for a in range(3)],
                                         grid[..., 3].astype(np.uint8))
        return cv2.remap(self.atlas, map_x, map_y, cv2.INTER_LINEAR).reshape(-1, 3)[:len(points)]


class _TextureDraws:
    """The random numbers of one h x w texture, drawn at once (`paint()` makes the texture
    from them later): every face's are drawn from the scene's generator in one order, so a face
    painted first or last gets the same texels."""

    def __init__(self, w: int, h: int, rng: np.random.Generator):
        self.w, self.h = w, h
        def grid(scale_m, channels):  # value noise of feature size scale_m  # noqa: E306
            return rng.uniform(-1, 1, (int(h * TEXEL_M / scale_m) + 2,
                                       int(w * TEXEL_M / scale_m) + 2, channels)).astype(
                                           np.float32)
        self.tint = rng.uniform(70, 190, 3)
        self.colour_grids = grid(0.6, 3), grid(0.15, 3)
        self.grain_grids = grid(0.04, 1), grid(0.012, 1)
        n = int(45 * w * h * TEXEL_M ** 2) + 3  # shapes per m^2
        self.size = np.exp(rng.uniform(np.log(0.015), np.log(0.25), n)) / TEXEL_M  # texels
        self.centre = rng.uniform(0, 1, (n, 2)) * (w, h)
        self.angle = rng.uniform(0, np.pi, n)
        self.width = rng.uniform(0.2, 1, (n, 1))
        self.kinds, self.colours = rng.integers(0, 4, n), rng.integers(0, 256, (n, 3)).tolist()
        self.letters = rng.choice(list('ABDEFGHKMNPRSTWXYZ2345789'), (n, 3))
        self.lengths = rng.integers(1, 4, n)

    def paint(self) -> np.ndarray:
        """h x w x 3 uint8 albedo: multi-scale value noise under random shapes and glyphs."""
        w, h = self.w, self.h
        def noise(grid, cells=(w, h)):  # noqa: E306
            return cv2.resize(grid, cells, interpolation=cv2.INTER_CUBIC).reshape(*cells[::-1],
                                                                                  -1)
        # colour varies slowly: build it on a 3 cm grid and upsample once
        coarse = (w // 8 + 1, h // 8 + 1)
        colour = (self.tint + 50 * noise(self.colour_grids[0], coarse)
                  + 35 * noise(self.colour_grids[1], coarse))
        colour = cv2.resize(colour.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        grain = noise(self.grain_grids[0])
        grain *= 30
        fine = noise(self.grain_grids[1])
        fine *= 18
        grain += fine
        colour += grain
        flat = colour.reshape(h, -1)  # one channel: cv2's scalars then apply to every value
        tex = cv2.min(cv2.max(flat, 0.0), 255.0).astype(np.uint8).reshape(h, w, 3)  # np.clip
        size, centre = self.size, self.centre
        axis = np.stack([np.cos(self.angle), np.sin(self.angle)], axis=1) * size[:, None] / 2
        across = axis[:, ::-1] * [-1, 1] * self.width
        rects = np.stack([centre + axis + across, centre + axis - across,
                          centre - axis - across, centre - axis + across], axis=1).astype(np.int32)
        ends = (centre + 2 * axis).astype(np.int32).tolist()
        kinds, colours = self.kinds, self.colours
        glyphs = [''.join(g[:m]) for g, m in zip(self.letters, self.lengths)]
        thick, points = np.maximum(1, size / 15).astype(int).tolist(), centre.astype(int).tolist()
        for k in range(len(size)):
            if kinds[k] == 0:
                cv2.fillConvexPoly(tex, rects[k], colours[k], cv2.LINE_AA)
            elif kinds[k] == 1:
                cv2.circle(tex, points[k], int(size[k] / 2) + 1, colours[k], -1, cv2.LINE_AA)
            elif kinds[k] == 2:
                cv2.line(tex, points[k], ends[k], colours[k], thick[k], cv2.LINE_AA)
            else:
                cv2.putText(tex, glyphs[k], points[k], cv2.FONT_HERSHEY_SIMPLEX, size[k] / 30,
                            colours[k], thick[k], cv2.LINE_AA)
        return tex


# (centre x, y, size x, y, z, yaw) of the floor boxes, all CLEARANCE_M from the camera zone
_BOX_LAYOUT = [(2.45, 1.30, 0.80, 0.60, 0.90, 0.0), (2.40, -0.90, 0.70, 0.90, 0.50, 0.3),
               (-2.40, 0.60, 0.90, 0.90, 0.75, 0.0), (-2.45, -1.70, 0.60, 0.60, 1.20, 0.5),
               (0.50, 2.05, 1.00, 0.55, 0.60, -0.2), (-1.20, 2.00, 0.50, 0.70, 0.40, 0.0),
               (0.20, -2.00, 1.20, 0.60, 0.80, 0.0)]


def _layout(rng: np.random.Generator) -> list[Box]:
    """Jittered floor boxes, one box stacked on another, a pillar and a wall cabinet."""
    boxes = []
    for cx, cy, sx, sy, sz, yaw in _BOX_LAYOUT:
        half = np.array([sx, sy, sz]) * rng.uniform(0.88, 1.12, 3) / 2
        yaw = yaw + rng.uniform(-0.1, 0.1) if yaw else 0.0
        foot = np.abs(Box(np.zeros(3), half, yaw).R[:2, :2]) @ half[:2]  # footprint half extents
        centre = np.array([cx, cy]) + rng.uniform(-0.07, 0.07, 2)
        keep_out = CAMERA_ZONE + CLEARANCE_M + foot + 0.05
        if np.all(np.abs(centre) < keep_out):  # push out along the axis of least penetration
            a = int(np.argmin(keep_out - np.abs(centre)))
            centre[a] = np.sign(centre[a]) * keep_out[a]
        centre = np.clip(centre, ROOM_LO[:2] + foot + 0.03, ROOM_HI[:2] - foot - 0.03)
        boxes.append(Box(np.array([*centre, half[2]]), half, yaw))
    base, top = boxes[-1], np.array([0.2, 0.2, 0.15]) * rng.uniform(0.9, 1.1, 3)
    boxes.append(Box(base.center + [-0.1, 0.0, base.half[2] + top[2]], top, 0.4))
    pillar = np.array([0.175, 0.175, ROOM_HI[2] / 2])
    boxes.append(Box(np.array([-2.1, rng.uniform(-0.5, -0.3), pillar[2]]), pillar))
    boxes.append(Box(np.array([rng.uniform(0.8, 1.2), 2.28, 2.2]), np.array([0.6, 0.175, 0.25])))
    return boxes


@functools.lru_cache(maxsize=4)
def make_scene(kind: str = 'room', seed: int = 0) -> Scene:
    """The scene of a seed (cached: its texture atlas takes most of a second to paint).

    kind 'room': every surface textured differently; 'repeated': besides, the same 0.8 m texture
    patch hangs on all four walls, to confuse place recognition.
    """
    if kind not in ('room', 'repeated'):
        raise ConfigError(f"synthetic scene: expected 'room' or 'repeated', got {kind!r}")
    return Scene(_layout(np.random.default_rng([seed, 0])), seed, repeated=kind == 'repeated')


def _camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_world_cam of an optical frame heading `yaw`, tilted up by `pitch`, rolled by `roll`."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    R = np.stack([right, np.cross(forward, right), forward], axis=1)  # columns x, y, z
    c, s = np.cos(roll), np.sin(roll)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_trajectory(kind: str, num_frames: int, seed: int = 0) -> np.ndarray:
    """(N, 4, 4) T_world_cam of a smooth trajectory, deterministic from the seed.

    'sweep': sums of sinusoids, at most ~2.3 cm and ~2 deg per frame at 30 Hz, panning slowly
    round the room. 'loop': one ~6 m circuit of an ellipse looking outward, spread over all
    frames, the last pose equal to the first (>= 300 frames give handheld-like speeds).
    'shake': turning on the spot, as fr1/rpy does: yaw, pitch and roll waves of 47 deg/s
    median and 70 at most, within a centimetre of one place.
    """
    rng = np.random.default_rng([seed, 1])
    phase = rng.uniform(0, 2 * np.pi, 16)
    if kind == 'sweep':
        t = np.arange(num_frames) / FRAME_RATE_HZ
        def wave(k, amp, rad_s): return amp * np.sin(rad_s * t + phase[k])  # noqa: E704
        x = wave(0, 0.55, 0.35) + wave(1, 0.25, 0.9) + wave(2, 0.04, 2.3)
        y = wave(3, 0.45, 0.3) + wave(4, 0.2, 1.1) + wave(5, 0.04, 2.7)
        z = 1.45 + wave(6, 0.12, 0.5) + wave(7, 0.03, 1.9)
        yaw = phase[8] + rng.choice([-0.4, 0.4]) * t + wave(9, 0.45, 0.8) + wave(10, 0.04, 3.1)
        pitch = -0.25 + wave(11, 0.12, 0.6) + wave(12, 0.02, 2.9)
        roll = wave(13, 0.05, 0.7) + wave(14, 0.01, 3.3)
    elif kind == 'shake':
        t = np.arange(num_frames) / FRAME_RATE_HZ
        def wave(k, amp, rad_s): return amp * np.sin(rad_s * t + phase[k])  # noqa: E704
        x, y, z = wave(0, 0.01, 1.3), wave(1, 0.01, 1.9), 1.45 + wave(2, 0.005, 0.7)
        yaw = phase[3] + wave(4, 0.4, 2.1)
        pitch, roll = -0.2 + wave(5, 0.28, 2.9), wave(6, 0.2, 1.7)
    elif kind == 'loop':
        s = 2 * np.pi * np.arange(num_frames) / (num_frames - 1)
        def wave(k, amp, cycles): return amp * np.sin(cycles * s + phase[k])  # noqa: E704
        angle, radius = s + phase[0], 1.0 + wave(1, 0.05, 3)
        x, y = 1.1 * radius * np.cos(angle), 0.8 * radius * np.sin(angle)
        z = 1.45 + wave(2, 0.1, 2)
        yaw, pitch, roll = angle + wave(3, 0.25, 2), -0.2 + wave(4, 0.06, 3), wave(5, 0.04, 2)
    else:
        raise ConfigError(f"synthetic trajectory: expected 'sweep', 'shake' or 'loop', "
                          f"got {kind!r}")
    poses = np.array([make_pose(_camera_rotation(*angles), p) for angles, p in
                      zip(zip(yaw, pitch, roll), np.stack([x, y, z], axis=1))])
    if kind == 'loop':
        poses[-1] = poses[0]  # exactly, not up to round-off
    return poses


def _box_window(box: Box, T_cam_world: np.ndarray, K: np.ndarray, width: int, height: int):
    """Index region of the image the box can cover (None: none of it)."""
    c = box.corners() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    front = c[:, 2] > NEAR_M
    if not front.any():
        return None
    # Clip at the near plane: the image of the clipped box spans its front corners and the
    # points where edges cross the plane.
    cut = [c[i] + (NEAR_M - c[i, 2]) / (c[j, 2] - c[i, 2]) * (c[j] - c[i])
           for i, j in _EDGES if front[i] != front[j]]
    p = np.vstack([c[front]] + cut)
    uv = p[:, :2] / p[:, 2:] @ K[:2, :2].T + K[:2, 2]
    lo = np.clip(np.floor(uv.min(axis=0)) - 1, 0, [width, height]).astype(int)
    hi = np.clip(np.ceil(uv.max(axis=0)) + 2, 0, [width, height]).astype(int)
    return np.s_[lo[1]:hi[1], lo[0]:hi[0]] if np.all(hi > lo) else None


def render_rolling(scene: Scene, band_poses: list[np.ndarray], intrinsics: Intrinsics):
    """render_view through a rolling shutter: the rows in len(band_poses) equal bands, top
    first, each seen from its own T_world_cam (the pose at its middle row's time)."""
    K, W, H = intrinsics.K, intrinsics.width, intrinsics.height
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    edges = np.linspace(0, H, len(band_poses) + 1).round().astype(int)
    points, depths, faces = [[], [], []], [], []
    for (top, bottom), T_world_cam in zip(zip(edges[:-1], edges[1:]), band_poses):
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        yn = ((np.arange(top, bottom) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
        d = [float(R[a, 0]) * xn + float(R[a, 1]) * yn + float(R[a, 2]) for a in range(3)]
        depth, face = scene.cast(o, d)
        for a in range(3):
            points[a].append(float(o[a]) + depth * d[a])
        depths.append(depth)
        faces.append(face)
    face = np.vstack(faces)
    map_x, map_y = scene.atlas_coords([np.vstack(p) for p in points], face)
    atlas = scene.painted(np.flatnonzero(np.bincount(face.ravel(), minlength=len(scene.faces))))
    return cv2.remap(atlas, map_x, map_y, cv2.INTER_LINEAR), np.vstack(depths)


def render_view(scene: Scene, T_world_cam: np.ndarray, intrinsics: Intrinsics):
    """Exact (rgb HxWx3 uint8 RGB, depth HxW float32 m, no range limit) seen from T_world_cam."""
    K, W, H = intrinsics.K, intrinsics.width, intrinsics.height
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
    # optical rays (xn, yn, 1) in world coordinates: the ray parameter is the depth
    d = [float(R[a, 0]) * xn + float(R[a, 1]) * yn + float(R[a, 2]) for a in range(3)]
    T_cam_world = invert(T_world_cam)
    windows = [_box_window(box, T_cam_world, K, W, H) for box in scene.boxes]
    depth, face = scene.cast(o, d, windows)
    map_x, map_y = scene.atlas_coords([float(o[a]) + depth * d[a] for a in range(3)], face)
    atlas = scene.painted(np.flatnonzero(np.bincount(face.ravel(), minlength=len(scene.faces))))
    return cv2.remap(atlas, map_x, map_y, cv2.INTER_LINEAR), depth


@functools.cache
def _normal_quantiles() -> np.ndarray:
    """Standard normal quantiles of 2^16 equally likely levels, scaled to unit variance."""
    dist = statistics.NormalDist()
    q = np.array([dist.inv_cdf((k + 0.5) / 65536) for k in range(65536)], np.float32)
    return q / q.std()


def _gaussian(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """float32 standard normal samples by table look-up (several times faster than
    Generator.standard_normal at image sizes)."""
    index = np.frombuffer(rng.bytes(2 * int(np.prod(shape))), np.uint16).reshape(shape)
    return _normal_quantiles()[index]


def depth_noise_sigma(z):
    """Axial noise std (m) of Kinect depth at depth z (m): 0.0012 + 0.0019 (z - 0.4)^2."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def depth_step(z):
    """Depth quantization step (m) at depth z (m): one disparity step, z^2 step_px / (f b)."""
    return z ** 2 * DISPARITY_STEP_PX / (SENSOR_FOCAL_PX * BASELINE_M)


def apply_kinect_depth_model(depth_true: np.ndarray, rng: np.random.Generator,
                             scale: float = 1.0, noise: bool = True) -> np.ndarray:
    """Kinect-like measured depth (HxW float32 m, 0 invalid) from exact depth (HxW m).

    Gaussian axial noise (depth_noise_sigma), quantization in disparity (together a std of about
    sqrt(sigma^2 + step^2 / 12)), loss within 1-2 px of depth discontinuities, random dropout,
    and 0 outside [MIN_DEPTH_M, MAX_DEPTH_M]. scale = image width / 640, so that edges are judged
    in native sensor pixels. noise=False keeps only the range limits.
    """
    z = depth_true = depth_true.astype(np.float32)
    valid = np.ones(z.shape, bool)
    if noise:
        fb = SENSOR_FOCAL_PX * BASELINE_M
        noisy = np.maximum(z + depth_noise_sigma(z) * _gaussian(rng, z.shape), 0.1)
        z = fb / (np.round(fb / DISPARITY_STEP_PX / noisy) * DISPARITY_STEP_PX)  # via disparity
        kernel = np.ones((3, 3), np.uint8)
        jump = cv2.dilate(depth_true, kernel) - cv2.erode(depth_true, kernel)
        edge = (jump > (EDGE_JUMP / scale) * depth_true).astype(np.uint8)
        u = rng.random(z.shape, np.float32)  # half the next ring out goes too, ragged like Kinect
        valid = (edge == 0) & ~((cv2.dilate(edge, kernel) > 0) & (u < 0.5)) & (u < 1 - DROPOUT)
    return np.where(valid & (z >= MIN_DEPTH_M) & (z <= MAX_DEPTH_M), z, np.float32(0.0))


class SyntheticSequence(Sequence):
    """Rendered RGB-D frames of the synthetic room, with exact ground truth T_world_cam.

    trajectory: 'sweep', 'shake' or 'loop' (see camera_trajectory); scene: 'room' or 'repeated'
    (see make_scene). Intrinsics are the ROS default Kinect's scaled to width x height. noise=False
    gives exact depth (still 0 outside the sensor range) and noise-free colour. Stamps start at
    START_STAMP, FRAME_RATE_HZ apart.
    depth_distortion: the systematic radial depth error of an uncalibrated Kinect (Herrera et
    al. 2012 measure about 1-2 % towards the corners): measured z = z (1 + k r^2), r the distance
    from the image centre over the half-diagonal. It biases every relative pose a little in the
    same way, which is what makes real odometry drift (random noise mostly averages out).
    lens_distortion: OpenCV's (k1, k2, p1, p2[, k3]) of the colour camera, as a Kinect v1 gives
    its images: the colour image distorted by the lens, the depth image registered to K's
    pinhole image; the intrinsics carry the coefficients.
    readout_s: a rolling shutter's readout (Intrinsics.readout_s, which the intrinsics carry):
    colour and depth rows are rendered in ROLLING_BANDS bands, each from the trajectory's pose
    at its time (interpolated between frames); the ground truth is the middle row's pose.
    """

    def __init__(self, num_frames: int = 120, seed: int = 0, trajectory: str = 'sweep',
                 scene: str = 'room', width: int = 640, height: int = 480, noise: bool = True,
                 depth_distortion: float = 0.0, lens_distortion: tuple[float, ...] = (),
                 readout_s: float = 0.0):
        super().__init__()
        self.depth_distortion = depth_distortion
        if num_frames < 2:
            raise ConfigError(f'synthetic num_frames: need at least 2, got {num_frames}')
        self.seed, self.noise, self.trajectory_kind = seed, noise, trajectory
        self.name = f'synthetic-{scene}-{trajectory}-{seed}'
        self.intrinsics = DEFAULT_INTRINSICS.scaled(width, height)
        self.intrinsics = dataclasses.replace(self.intrinsics, distortion=lens_distortion,
                                              readout_s=readout_s).validate('synthetic')
        self._lens_map = None
        poses = camera_trajectory(trajectory, num_frames, seed)
        self.groundtruth = Trajectory(START_STAMP + np.arange(num_frames) / FRAME_RATE_HZ, poses)
        self.scene = make_scene(scene, seed)

    def __len__(self) -> int:
        return self.limited(len(self.groundtruth))

    def _distortion_gain(self) -> np.ndarray:
        h, w = self.intrinsics.height, self.intrinsics.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        return 1.0 + np.float32(self.depth_distortion) * r2

    def _lens(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap's maps from the pinhole render to the raw colour image: each raw pixel
        shows what the pinhole image shows at its undistorted position."""
        if self._lens_map is None:
            camera = self.intrinsics
            v, u = np.mgrid[0:camera.height, 0:camera.width]
            pixels = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64).reshape(-1, 1, 2)
            source = cv2.undistortPoints(pixels, camera.K, np.array(camera.distortion),
                                         P=camera.K).reshape(camera.height, camera.width, 2)
            self._lens_map = (np.ascontiguousarray(source[..., 0], dtype=np.float32),
                              np.ascontiguousarray(source[..., 1], dtype=np.float32))
        return self._lens_map

    def __iter__(self) -> Iterator[RgbdFrame]:
        for i in range(len(self)):
            yield self.render(i)

    def _band_poses(self, i: int) -> list[np.ndarray]:
        """The poses of frame i's ROLLING_BANDS row bands: the trajectory at each band's
        middle row's time, geodesically between frame i and its neighbour on that side (beyond
        the first or last frame, extrapolated from the nearest pair)."""
        poses, height = self.groundtruth.poses, self.intrinsics.height
        centres = (np.arange(ROLLING_BANDS) + 0.5) * height / ROLLING_BANDS - 0.5
        out = []
        for offset in row_times(centres, height, self.intrinsics.readout_s) * FRAME_RATE_HZ:
            a = min(max(i + int(np.floor(offset)), 0), len(poses) - 2)  # frames a and a + 1
            out.append(interpolate_pose(poses[a], poses[a + 1], i + offset - a))
        return out

    def render(self, i: int) -> RgbdFrame:
        """Frame i (0 <= i < len(self)), the same on every call."""
        if not 0 <= i < len(self.groundtruth):
            raise IndexError(f'{self.name}: frame {i} outside 0..{len(self.groundtruth) - 1}')
        if self.intrinsics.readout_s:
            rgb, depth = render_rolling(self.scene, self._band_poses(i), self.intrinsics)
        else:
            rgb, depth = render_view(self.scene, self.groundtruth.poses[i], self.intrinsics)
        if self.intrinsics.distorted:
            rgb = cv2.remap(rgb, *self._lens(), cv2.INTER_LINEAR)
        rng = np.random.default_rng([self.seed, 2, i])
        if self.depth_distortion:
            depth = depth * self._distortion_gain()
        depth = apply_kinect_depth_model(depth, rng, self.intrinsics.width / 640.0, self.noise)
        if self.noise:
            rgb = cv2.add(rgb, COLOUR_NOISE * _gaussian(rng, rgb.shape), dtype=cv2.CV_8U)
        stamp = float(self.groundtruth.stamps[i])
        return RgbdFrame(stamp, rgb, depth, self.intrinsics, index=i,
                         source=f'synthetic frame {i}', depth_stamp=stamp)


# the second line of the lists write_tum_folder writes: it removes only the images of those
WRITTEN_BY = '# written by kinect_slam (a synthetic sequence)'


def _listed_images(out: Path) -> set[str]:
    """The rgb/ and depth/ images that rgb.txt and depth.txt in `out` name, when this module
    wrote them (WRITTEN_BY; a recorded TUM folder's lists name its recording) and the image
    folders are folders of their own (not links)."""
    names = set()
    for listing, folder in (('rgb.txt', 'rgb'), ('depth.txt', 'depth')):
        try:
            with open(out / listing, encoding='utf-8', errors='replace') as handle:
                handle.readline()  # '# color images' / '# depth maps'
                ours = handle.readline().rstrip('\n') == WRITTEN_BY
            listed = read_file_list(out / listing)[1] if ours else []
        except (OSError, DataError):  # none, or one damaged since: its images are left
            continue
        if (out / folder).is_symlink():
            continue
        for name in listed:
            parts = name.split('/')
            if len(parts) == 2 and parts[0] == folder and parts[1].endswith('.png') \
                    and parts[1] not in ('.', '..'):
                names.add(name)
    return names


def write_tum_folder(sequence: Sequence, out_dir, depth_scale: float = 5000.0,
                     on_frame: Callable[[RgbdFrame], None] | None = None) -> Path:
    """Write `sequence` in the TUM RGB-D benchmark layout into out_dir (created); returns it.
    on_frame is called after each frame is written (progress).

    rgb/<stamp>.png (8-bit colour), depth/<stamp>.png (16-bit, depth * depth_scale, 0 invalid)
    stamped DEPTH_DELAY_S after the colour, rgb.txt, depth.txt and groundtruth.txt (colour stamps).
    Over an earlier folder written here, the images its lists named and this one does not
    write are removed (the folder holds one sequence); other files are left alone, and so is
    every image of a folder these lists did not come from (a recorded sequence's).
    """
    out = prepare_output_folder(out_dir, files=('rgb.txt', 'depth.txt', 'groundtruth.txt'),
                                folders=('rgb', 'depth'), flag='')
    earlier = _listed_images(out)
    (out / 'rgb').mkdir(exist_ok=True)
    (out / 'depth').mkdir(exist_ok=True)
    header = [WRITTEN_BY, '# file: ' + sequence.name, '# timestamp filename']
    rgb_lines, depth_lines = ['# color images'] + header, ['# depth maps'] + header
    for frame in sequence:
        rgb_name, depth_stamp = f'rgb/{frame.stamp:.6f}.png', frame.stamp + DEPTH_DELAY_S
        depth_name = f'depth/{depth_stamp:.6f}.png'
        depth = np.clip(np.round(frame.depth_m * depth_scale), 0, 65535).astype(np.uint16)
        for name, image in ((rgb_name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)),
                            (depth_name, depth)):
            encoded, data = cv2.imencode('.png', image)
            if not encoded:
                raise DataError(f'{display(out / name)}: could not be encoded')
            (out / name).write_bytes(data.tobytes())  # any path the OS accepts
        rgb_lines.append(f'{frame.stamp:.6f} {rgb_name}')
        depth_lines.append(f'{depth_stamp:.6f} {depth_name}')
        if on_frame is not None:
            on_frame(frame)
    (out / 'rgb.txt').write_text('\n'.join(rgb_lines) + '\n')
    (out / 'depth.txt').write_text('\n'.join(depth_lines) + '\n')
    for name in earlier - {line.split()[1] for line in rgb_lines[4:] + depth_lines[4:]}:
        (out / name).unlink(missing_ok=True)
    if sequence.groundtruth is not None:
        rows = ['# ground truth trajectory', header[1], '# timestamp tx ty tz qx qy qz qw']
        rows += [f'{s:.6f} ' + ' '.join(f'{v:.9f}' for v in pose_to_tum(T))
                 for s, T in zip(sequence.groundtruth.stamps, sequence.groundtruth.poses)]
        (out / 'groundtruth.txt').write_text('\n'.join(rows) + '\n')
    log.info('wrote %d frames of %s to %s', len(rgb_lines) - 4, sequence.name, out)
    return out
