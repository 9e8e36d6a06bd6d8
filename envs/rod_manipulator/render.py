"""Pictures of RodManipulator: a 3-D view of the fingers, the bar and the floor as RGB arrays, and episodes as GIFs.

A small numpy ray caster, headless and without a GUI: one ray per pixel from a pinhole camera, intersected
analytically with every collision capsule of the fingers, the bar (an oriented box), the finger mounts and the floor
(a checkered square); Lambert shading under one light, the nearest hit wins. The goal is drawn on the floor as the
bar axis it asks for (green), and the simulated finger-bar contact centroids as red balls. Its cost:
docs/envs/rod_manipulator.md#rendering.

Example:
    >>> from cgraph_envs.rod_manipulator.env import RodManipulatorEnv
    >>> env = RodManipulatorEnv(1, seed=0)  # doctest: +SKIP
    >>> env.render(0).shape  # doctest: +SKIP
    (360, 480, 3)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Camera", "SceneGeometry", "render_frame", "write_episode"]

_BACKGROUND = np.array([246.0, 246.0, 242.0])
_FLOOR = (np.array([214.0, 214.0, 208.0]), np.array([192.0, 192.0, 186.0]))
_FINGERS = (np.array([31.0, 119.0, 180.0]), np.array([255.0, 127.0, 14.0]))
_MOUNT = np.array([90.0, 90.0, 90.0])
_BAR = np.array([150.0, 110.0, 80.0])
_GOAL = np.array([44.0, 160.0, 44.0])
_CONTACT = np.array([214.0, 39.0, 40.0])
_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
_FLOOR_HALF_WIDTH = 100.0
"""The authors' code's floor is a 200 x 200 mm plate."""


@dataclass(frozen=True)
class SceneGeometry:
    """What the renderer draws besides the poses, in millimetres (from :meth:`RodManipulatorSim.scene_geometry`).

    Attributes:
        capsule_body: Local body index of each finger capsule, int [C].
        capsule_centre: Capsule centre in its body frame, [C, 3].
        capsule_axis: Unit capsule axis in its body frame, [C, 3].
        capsule_half_height: Half length of each capsule's axis, [C].
        capsule_radius: Radius of each capsule, [C].
        capsule_finger: 0 or 1, the finger of each capsule, [C].
        base_body: Local index of each finger's base body, (2,).
        bar_body: Local index of the bar.
        bar_half_extents: Bar half lengths (x, y, z).
        floor_z: Height of the floor's top face.
    """

    capsule_body: np.ndarray
    capsule_centre: np.ndarray
    capsule_axis: np.ndarray
    capsule_half_height: np.ndarray
    capsule_radius: np.ndarray
    capsule_finger: np.ndarray
    base_body: tuple[int, int]
    bar_body: int
    bar_half_extents: tuple[float, float, float]
    floor_z: float


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking at ``target`` from ``azimuth`` / ``elevation`` [deg] at ``distance`` [mm]."""

    target: tuple[float, float, float] = (0.0, 0.0, -105.0)
    azimuth: float = -60.0
    elevation: float = 22.0
    distance: float = 420.0
    field_of_view: float = 34.0

    def rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """(origin [3], unit directions [height * width, 3]) of the pixel rays, row-major from the top left."""
        azimuth, elevation = np.radians(self.azimuth), np.radians(self.elevation)
        back = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        origin = np.asarray(self.target, dtype=float) + self.distance * back
        forward = -back
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        scale = np.tan(np.radians(self.field_of_view) / 2.0)
        aspect = width / height
        u = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * scale * aspect
        v = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * scale
        directions = forward + u[None, :, None] * right + v[:, None, None] * up
        directions = directions.reshape(-1, 3)
        return origin, directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _rotate(quaternion: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate vectors [..., 3] by a unit quaternion (x, y, z, w)."""
    q, w = np.asarray(quaternion[:3], dtype=float), float(quaternion[3])
    t = 2.0 * np.cross(q, vectors)
    return vectors + w * t + np.cross(q, t)


class _Hits:
    """Nearest hit so far per ray: distance, normal and colour."""

    def __init__(self, count: int) -> None:
        self.t = np.full(count, np.inf)
        self.normal = np.zeros((count, 3))
        self.color = np.tile(_BACKGROUND, (count, 1))

    def keep(self, t: np.ndarray, normal: np.ndarray, color: np.ndarray) -> None:
        closer = t < self.t
        self.t[closer] = t[closer]
        self.normal[closer] = normal[closer] if normal.ndim == 2 else normal
        self.color[closer] = color[closer] if color.ndim == 2 else color


def _sphere(origin, directions, centre, radius) -> np.ndarray:
    """Distance to a sphere along each ray (inf on a miss)."""
    oc = origin - centre
    b = directions @ oc
    h = b * b - (oc @ oc - radius * radius)
    t = np.full(len(directions), np.inf)
    hit = h >= 0.0
    t[hit] = -b[hit] - np.sqrt(h[hit])
    t[t <= 0.0] = np.inf
    return t


def _capsule(hits: _Hits, origin, directions, a, b, radius, color) -> None:
    """Ray-capsule intersection (the cylinder, then the two end spheres), nearest hits kept in ``hits``."""
    ba, oa = b - a, origin - a
    baba, baoa, oaoa = ba @ ba, ba @ oa, oa @ oa
    bard, rdoa = directions @ ba, directions @ oa
    k2 = baba - bard * bard
    k1 = baba * rdoa - baoa * bard
    k0 = baba * oaoa - baoa * baoa - radius * radius * baba
    h = k1 * k1 - k2 * k0
    t = np.full(len(directions), np.inf)
    side = (h >= 0.0) & (k2 > 1e-12)
    t_side = np.where(side, (-k1 - np.sqrt(np.maximum(h, 0.0))) / np.where(k2 > 1e-12, k2, 1.0), np.inf)
    y = baoa + t_side * bard
    on_side = side & (y > 0.0) & (y < baba) & (t_side > 0.0)
    t[on_side] = t_side[on_side]
    for end in (a, b):
        t = np.minimum(t, _sphere(origin, directions, end, radius))
    finite = np.isfinite(t)
    points = origin + t[finite, None] * directions[finite]
    s = np.clip((points - a) @ ba / max(baba, 1e-12), 0.0, 1.0)
    normal = np.zeros_like(directions)
    normal[finite] = (points - (a + s[:, None] * ba)) / radius
    hits.keep(np.where(finite, t, np.inf), normal, color)


def _box(hits: _Hits, origin, directions, centre, quaternion, half, color) -> None:
    """Ray-box intersection by slabs in the box frame, nearest hits kept in ``hits``."""
    local_origin = _rotate(np.array([-quaternion[0], -quaternion[1], -quaternion[2], quaternion[3]]), origin - centre)
    local_dirs = _rotate(np.array([-quaternion[0], -quaternion[1], -quaternion[2], quaternion[3]]), directions)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / np.where(np.abs(local_dirs) < 1e-12, 1e-12, local_dirs)
        t1 = (-np.asarray(half) - local_origin) * inverse
        t2 = (np.asarray(half) - local_origin) * inverse
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    t_near, t_far = near.max(axis=1), far.min(axis=1)
    hit = (t_near < t_far) & (t_near > 0.0)
    axis = near.argmax(axis=1)
    local_normal = np.zeros_like(directions)
    local_normal[np.arange(len(directions)), axis] = -np.sign(local_dirs[np.arange(len(directions)), axis])
    hits.keep(np.where(hit, t_near, np.inf), _rotate(quaternion, local_normal), color)


def render_frame(
    poses: np.ndarray,
    geometry: SceneGeometry,
    *,
    goal: float | None = None,
    contacts: np.ndarray | None = None,
    width: int = 480,
    height: int = 360,
    camera: Camera | None = None,
) -> np.ndarray:
    """Draw one RodManipulator world.

    Args:
        poses: Body poses of the world, [bodies_per_world, 7] (position [mm], quaternion x, y, z, w), as
            :meth:`RodManipulatorSim.body_poses` returns them.
        geometry: The scene's shapes (:meth:`RodManipulatorSim.scene_geometry`).

    Keyword Args:
        goal: Goal angle [deg]; drawn as the bar axis it asks for (tot_ang grows clockwise seen from above).
        contacts: Finger-bar contact centroids [mm], [P, 3]; each is a red ball. None draws none.
        width: Image width [px].
        height: Image height [px].
        camera: The view; the default looks down at the bar from the front left.

    Returns:
        RGB image, uint8, shape [height, width, 3].

    Raises:
        ValueError: ``poses`` has the wrong shape or is not finite.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses must have shape [bodies, 7], got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("render_frame needs finite poses")
    origin, directions = (camera or Camera()).rays(width, height)
    hits = _Hits(len(directions))

    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = (geometry.floor_z - origin[2]) / directions[:, 2]
    t_floor = np.where(t_floor > 0.0, t_floor, np.inf)
    floor_points = origin + np.where(np.isfinite(t_floor), t_floor, 0.0)[:, None] * directions
    on_plate = (np.abs(floor_points[:, :2]) <= _FLOOR_HALF_WIDTH).all(axis=1)
    checker = ((np.floor(floor_points[:, 0] / 20.0) + np.floor(floor_points[:, 1] / 20.0)) % 2).astype(int)
    floor_color = np.where(checker[:, None] == 0, _FLOOR[0], _FLOOR[1])
    if goal is not None:
        heading = np.radians(-goal)
        along = floor_points[:, 0] * np.cos(heading) + floor_points[:, 1] * np.sin(heading)
        across = -floor_points[:, 0] * np.sin(heading) + floor_points[:, 1] * np.cos(heading)
        floor_color = np.where(((np.abs(along) < 60.0) & (np.abs(across) < 1.5))[:, None], _GOAL, floor_color)
    hits.keep(np.where(on_plate, t_floor, np.inf), np.array([0.0, 0.0, 1.0]), floor_color)

    bar = poses[geometry.bar_body]
    _box(hits, origin, directions, bar[:3], bar[3:], geometry.bar_half_extents, _BAR)
    for base in geometry.base_body:
        mount = poses[base]
        _box(hits, origin, directions, mount[:3] + np.array([0.0, 0.0, 4.5]), np.array([0.0, 0.0, 0.0, 1.0]),
             (14.0, 14.0, 3.0), _MOUNT)
    for i in range(len(geometry.capsule_body)):
        pose = poses[geometry.capsule_body[i]]
        centre = pose[:3] + _rotate(pose[3:], geometry.capsule_centre[i])
        axis = _rotate(pose[3:], geometry.capsule_axis[i]) * geometry.capsule_half_height[i]
        _capsule(hits, origin, directions, centre - axis, centre + axis, geometry.capsule_radius[i],
                 _FINGERS[geometry.capsule_finger[i]])
    if contacts is not None:
        for point in np.asarray(contacts, dtype=float).reshape(-1, 3):
            t = _sphere(origin, directions, point, 3.0)
            finite = np.isfinite(t)
            normal = np.zeros_like(directions)
            normal[finite] = (origin + t[finite, None] * directions[finite] - point) / 3.0
            hits.keep(t, normal, _CONTACT)

    lit = np.isfinite(hits.t)
    shade = np.ones(len(directions))
    shade[lit] = 0.35 + 0.65 * np.abs(hits.normal[lit] @ _LIGHT)
    image = hits.color * shade[:, None]
    return np.clip(np.rint(image), 0, 255).astype(np.uint8).reshape(height, width, 3)


def write_episode(frames: Sequence[np.ndarray], path: str | Path, *, fps: float = 10.0) -> Path:
    """Write frames as a looping GIF (imageio's Pillow plugin).

    Args:
        frames: RGB frames, each uint8 [H, W, 3], all the same size.
        path: Output file, ``.gif``; parent folders are created.

    Keyword Args:
        fps: Frames per second.

    Returns:
        The path written.

    Raises:
        ValueError: No frames, frames of different shapes, or a suffix other than ``.gif``.
    """
    path = Path(path)
    if len(frames) == 0:
        raise ValueError("write_episode needs at least one frame")
    if len({np.shape(frame) for frame in frames}) != 1:
        raise ValueError("all frames must have the same shape")
    if path.suffix.lower() != ".gif":
        raise ValueError(f"write_episode writes .gif files, got {path.name!r}")
    import imageio.v3 as iio  # imported here: only writing an episode needs it

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack([np.asarray(frame, dtype=np.uint8) for frame in frames]), extension=".gif",
                duration=1000.0 / fps, loop=0)
    return path
