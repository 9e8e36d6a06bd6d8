"""Pictures of CartStemContact: one RGB frame per state (cgraph_trl.views writes episodes as GIF or MP4).

Pure numpy, no GUI and no font: each shape is painted from its signed distance with a one-pixel anti-aliased edge,
inside its own bounding box, so a frame costs milliseconds and looks the same everywhere (README, TensorBoard).
The picture is the x-z plane in cm: the two diamond obstacles, the beam at its contact radius (0.3 cm) from the
cart box to the tip, the goal as a dashed vertical line with a ring at beam height, and contact points in red.

Example:
    >>> import numpy as np
    >>> nodes = np.stack([np.zeros(21), np.linspace(0.0, 30.0, 21)], axis=-1)
    >>> render_frame(nodes, np.array([-5.0, 5.0]), 1.0).shape
    (480, 480, 3)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .mdp import OBSTACLE_HALF_DIAGONAL, OBSTACLE_Z

__all__ = ["DEFAULT_VIEW", "render_frame"]

DEFAULT_VIEW: tuple[float, float, float, float] = (-17.5, 17.5, -2.5, 32.5)
"""World window (x_min, x_max, z_min, z_max) in cm: both obstacles, the cart box and a fully bent beam."""

_BEAM_RADIUS = 0.3
"""Drawn beam radius (cm): the contact radius 0.2 plus the contact distance 0.1, so the drawn beam just touches a
corner it is in contact with (the mechanical radius 0.5 would seem to cut into the obstacle)."""
_CART_HALF_EXTENTS = (5.0, 2.0)
_BACKGROUND = (250, 250, 247)
_GRID = (232, 232, 228)
_AXIS = (205, 205, 200)
_OBSTACLE = (150, 160, 175)
_OBSTACLE_EDGE = (90, 100, 115)
_TOUCHED_EDGE = (214, 39, 40)
_BEAM = (31, 119, 180)
_CART = (70, 70, 70)
_GOAL = (44, 160, 44)
_TIP = (255, 127, 14)
_CONTACT = (214, 39, 40)

SignedDistance = Callable[[np.ndarray, np.ndarray], np.ndarray]


class _Canvas:
    """An RGB image with a world-to-pixel map, painting shapes given by signed distances in cm."""

    def __init__(self, width: int, height: int, view: tuple[float, float, float, float]) -> None:
        self.image = np.empty((height, width, 3), dtype=np.float32)
        self.image[:] = _BACKGROUND
        x_min, x_max, z_min, z_max = view
        self.x_min, self.z_max = x_min, z_max
        self.scale = min(width / (x_max - x_min), height / (z_max - z_min))  # px per cm, isotropic

    def paint(self, bounds: tuple[float, float, float, float], distance: SignedDistance, color: Sequence[int]) -> None:
        """Blend ``color`` where ``distance(x, z) < 0`` inside the world box ``bounds`` = (x0, x1, z0, z1) in cm."""
        height, width, _ = self.image.shape
        col0 = max(int(np.floor((bounds[0] - self.x_min) * self.scale)) - 1, 0)
        col1 = min(int(np.ceil((bounds[1] - self.x_min) * self.scale)) + 2, width)
        row0 = max(int(np.floor((self.z_max - bounds[3]) * self.scale)) - 1, 0)
        row1 = min(int(np.ceil((self.z_max - bounds[2]) * self.scale)) + 2, height)
        if col0 >= col1 or row0 >= row1:
            return
        x = self.x_min + (np.arange(col0, col1, dtype=np.float32) + 0.5) / self.scale
        z = self.z_max - (np.arange(row0, row1, dtype=np.float32) + 0.5) / self.scale
        coverage = np.clip(0.5 - distance(x[None, :], z[:, None]) * self.scale, 0.0, 1.0)[..., None]
        crop = self.image[row0:row1, col0:col1]
        crop += coverage * (np.asarray(color, dtype=np.float32) - crop)

    def disc(self, centre: Sequence[float], radius: float, color: Sequence[int]) -> None:
        cx, cz = float(centre[0]), float(centre[1])
        bounds = (cx - radius, cx + radius, cz - radius, cz + radius)
        self.paint(bounds, lambda x, z: np.hypot(x - cx, z - cz) - radius, color)

    def ring(self, centre: Sequence[float], radius: float, width: float, color: Sequence[int]) -> None:
        cx, cz = float(centre[0]), float(centre[1])
        outer = radius + width / 2
        bounds = (cx - outer, cx + outer, cz - outer, cz + outer)
        self.paint(bounds, lambda x, z: np.abs(np.hypot(x - cx, z - cz) - radius) - width / 2, color)

    def capsule(self, start: np.ndarray, end: np.ndarray, radius: float, color: Sequence[int]) -> None:
        (ax, az), (bx, bz) = (float(v) for v in start), (float(v) for v in end)
        dx, dz = bx - ax, bz - az
        length2 = max(dx * dx + dz * dz, 1e-12)

        def distance(x: np.ndarray, z: np.ndarray) -> np.ndarray:
            t = np.clip(((x - ax) * dx + (z - az) * dz) / length2, 0.0, 1.0)
            return np.hypot(x - ax - t * dx, z - az - t * dz) - radius

        bounds = (min(ax, bx) - radius, max(ax, bx) + radius, min(az, bz) - radius, max(az, bz) + radius)
        self.paint(bounds, distance, color)

    def diamond(self, centre_x: float, half_diagonal: float, color: Sequence[int], *, inset: float = 0.0) -> None:
        h = half_diagonal - inset
        bounds = (centre_x - h, centre_x + h, OBSTACLE_Z - h, OBSTACLE_Z + h)
        # |dx| + |dz| = h is the diamond's boundary; dividing by sqrt(2) makes it a distance along the edge normals.
        self.paint(bounds, lambda x, z: (np.abs(x - centre_x) + np.abs(z - OBSTACLE_Z) - h) / np.sqrt(2.0), color)

    def box(self, centre: Sequence[float], half_extents: Sequence[float], color: Sequence[int]) -> None:
        cx, cz = float(centre[0]), float(centre[1])
        hx, hz = float(half_extents[0]), float(half_extents[1])

        def distance(x: np.ndarray, z: np.ndarray) -> np.ndarray:
            qx, qz = np.abs(x - cx) - hx, np.abs(z - cz) - hz
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qz, 0.0))
            return outside + np.minimum(np.maximum(qx, qz), 0.0)

        self.paint((cx - hx, cx + hx, cz - hz, cz + hz), distance, color)

    def vertical_dashes(self, x0: float, z0: float, z1: float, width: float, dash: float, color: Sequence[int]) -> None:
        def distance(x: np.ndarray, z: np.ndarray) -> np.ndarray:
            gap = (np.floor((z - z0) / dash) % 2 == 1) * 1e3  # every other dash is pushed far outside
            return np.abs(x - x0) - width / 2 + gap

        self.paint((x0 - width / 2, x0 + width / 2, z0, z1), distance, color)

    def grid(self, spacing: float) -> None:
        """Faint vertical lines every ``spacing`` cm (the cart axis), x = 0 a little darker."""
        height, width, _ = self.image.shape
        x_max = self.x_min + width / self.scale
        for x in np.arange(np.ceil(self.x_min / spacing) * spacing, x_max, spacing):
            column = int((x - self.x_min) * self.scale)
            if 0 <= column < width:
                self.image[:, column] = _AXIS if abs(x) < 1e-9 else _GRID

    def to_uint8(self) -> np.ndarray:
        return np.clip(np.rint(self.image), 0, 255).astype(np.uint8)


def render_frame(
    nodes: np.ndarray,
    obstacle_x: np.ndarray,
    x_goal: float,
    *,
    contacts: np.ndarray | None = None,
    width: int = 480,
    height: int = 480,
    view: tuple[float, float, float, float] = DEFAULT_VIEW,
) -> np.ndarray:
    """Draw one CartStemContact state.

    Args:
        nodes: Beam centreline [cm], shape [K, 2] as (x, z), from the base (row 0, on the cart) to the tip.
        obstacle_x: Diamond centres (x_left, x_right) [cm], shape [2]; both at z = 12.
        x_goal: Goal x [cm].

    Keyword Args:
        contacts: Contact points [cm], shape [P, 2] as (x, z); each is marked red, and an obstacle whose inner
            corner is within 1 cm of a contact point gets a red outline. ``None`` draws none.
        width: Image width [px].
        height: Image height [px].
        view: World window (x_min, x_max, z_min, z_max) [cm]; the scale is isotropic.

    Returns:
        RGB image, uint8, shape [height, width, 3].

    Raises:
        ValueError: ``nodes`` is not [K, 2] with K >= 2, ``obstacle_x`` has not 2 entries, or a value is not finite.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    obstacle_x = np.asarray(obstacle_x, dtype=np.float64).reshape(-1)
    contact_points = np.zeros((0, 2)) if contacts is None else np.asarray(contacts, dtype=np.float64).reshape(-1, 2)
    if nodes.ndim != 2 or nodes.shape[1] != 2 or nodes.shape[0] < 2:
        raise ValueError(f"nodes must have shape [K, 2] with K >= 2, got {nodes.shape}")
    if obstacle_x.shape != (2,):
        raise ValueError(f"obstacle_x must hold (x_left, x_right), got shape {obstacle_x.shape}")
    if not (np.isfinite(nodes).all() and np.isfinite(obstacle_x).all() and np.isfinite(x_goal)):
        raise ValueError("render_frame needs finite nodes, obstacle_x and x_goal")
    canvas = _Canvas(width, height, view)
    canvas.grid(5.0)
    inner_corners = np.array([[obstacle_x[0] + OBSTACLE_HALF_DIAGONAL, OBSTACLE_Z],
                              [obstacle_x[1] - OBSTACLE_HALF_DIAGONAL, OBSTACLE_Z]])
    for centre_x, corner in zip(obstacle_x, inner_corners, strict=True):
        touched = bool(len(contact_points)) and np.hypot(*(contact_points - corner).T).min() < 1.0
        canvas.diamond(centre_x, OBSTACLE_HALF_DIAGONAL, _TOUCHED_EDGE if touched else _OBSTACLE_EDGE)
        canvas.diamond(centre_x, OBSTACLE_HALF_DIAGONAL, _OBSTACLE, inset=0.12)
    beam_height = float(np.sum(np.hypot(*np.diff(nodes, axis=0).T)))
    canvas.vertical_dashes(float(x_goal), view[2], view[3], 0.12, 0.6, _GOAL)
    canvas.ring((x_goal, beam_height), 0.7, 0.18, _GOAL)
    canvas.box((nodes[0, 0], nodes[0, 1]), _CART_HALF_EXTENTS, _CART)
    for start, end in zip(nodes[:-1], nodes[1:], strict=True):
        canvas.capsule(start, end, _BEAM_RADIUS, _BEAM)
    canvas.disc(nodes[-1], 0.45, _TIP)
    for point in contact_points:
        canvas.disc(point, 0.35, _CONTACT)
    return canvas.to_uint8()
