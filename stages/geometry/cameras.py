"""Pinhole cameras in the OpenGL convention: view and projection matrices, pixel rays, projection.

A `Camera` is a value: where it is, what it looks at, which way is up, its vertical field of view
and its image size. Frames (see `stages.geometry`):
- world: the working frame of the mesh (unit cube centred at the origin, +Y up);
- camera: origin at the camera, +X right, +Y up in the image, looking down -Z;
- pixels: continuous (x, y) with x to the right and y down, row 0 at the top; the centre of the
  pixel in row r, column c is (c + 0.5, r + 0.5). Pixels are square.

Depth is the camera-space distance along the viewing axis (-Z), not the distance to the camera.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

# |sin| of the angle between up and the viewing direction below which up counts as parallel.
_PARALLEL_TOL = 1e-6


class Rays(NamedTuple):
    """One ray per pixel centre, in the world frame.

    origins    : (H, W, 3) float32, the camera position (a broadcast view, read-only)
    directions : (H, W, 3) float32, unit length
    """

    origins: np.ndarray
    directions: np.ndarray


class Projection(NamedTuple):
    """Points seen by a camera.

    pixels : (n, 2) float64 continuous pixel coordinates (x right, y down, centres at c + 0.5)
    depth  : (n,) float64 camera-space depth along -Z; <= 0 for points behind the camera
    """

    pixels: np.ndarray
    depth: np.ndarray


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with square pixels.

    position : (3,) world position of the centre of projection
    look_at  : (3,) world point on the optical axis (the image centre)
    up       : (3,) world direction that appears as +Y in the image; need not be orthogonal to
               the viewing direction, but must not be parallel to it
    fov_y    : vertical field of view in radians, in (0, pi)
    width    : image width in pixels
    height   : image height in pixels
    """

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_y: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("position", "look_at", "up"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(
                    f"camera {name} must be 3 finite numbers, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, tuple(float(x) for x in value))
        fov = float(self.fov_y)
        if not 0.0 < fov < math.pi:
            raise ValueError(
                f"fov_y must be in (0, pi) radians, got {self.fov_y!r}: "
                f"pass radians (e.g. math.radians(40) = {math.radians(40):.4f})"
            )
        object.__setattr__(self, "fov_y", fov)
        for name in ("width", "height"):
            size = getattr(self, name)
            if isinstance(size, bool) or int(size) != size or size < 1:
                raise ValueError(f"camera {name} must be a positive integer, got {size!r}")
            object.__setattr__(self, name, int(size))
        view = np.subtract(self.look_at, self.position)
        distance = float(np.linalg.norm(view))
        if distance == 0.0:
            raise ValueError(
                f"camera position and look_at are the same point {self.position}: "
                "move the camera away from the point it looks at"
            )
        up = np.asarray(self.up)
        up_norm = float(np.linalg.norm(up))
        sin_angle = np.linalg.norm(_cross(view / distance, up / max(up_norm, 1e-300)))
        if up_norm == 0.0 or sin_angle < _PARALLEL_TOL:
            raise ValueError(
                f"camera up {self.up} is parallel to the viewing direction "
                f"{tuple(np.round(view / distance, 6))}: pick an up vector off the viewing axis "
                "(e.g. (0, 0, 1) for a camera looking straight down)"
            )

    # -- frames ----------------------------------------------------------------------------

    @cached_property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 world -> camera rotation; its rows are the camera's +X (right), +Y (up)
        and +Z (backwards, away from look_at) axes in world coordinates."""
        forward = np.subtract(self.look_at, self.position)
        forward /= np.linalg.norm(forward)
        right = _cross(forward, self.up)
        right /= np.linalg.norm(right)
        true_up = _cross(right, forward)
        return np.stack([right, true_up, -forward])

    @property
    def forward(self) -> np.ndarray:
        """(3,) float64 unit viewing direction (camera -Z) in the world frame."""
        return -self.rotation[2]

    @property
    def focal_px(self) -> float:
        """Focal length in pixels: height / (2 tan(fov_y / 2))."""
        return self.height / (2.0 * math.tan(self.fov_y / 2.0))

    @property
    def centre_pixel(self) -> tuple[int, int]:
        """(row, col) = (height // 2, width // 2): the pixel on the optical axis for odd sizes,
        the one just below-right of it for even sizes."""
        return self.height // 2, self.width // 2

    def view_matrix(self) -> np.ndarray:
        """(4, 4) float64 world -> camera transform (OpenGL view matrix): camera at the origin
        looking down -Z, +Y up."""
        view = np.eye(4)
        view[:3, :3] = self.rotation
        view[:3, 3] = -self.rotation @ np.asarray(self.position)
        return view

    def projection_matrix(self, near: float = 0.01, far: float = 100.0) -> np.ndarray:
        """(4, 4) float64 OpenGL perspective projection: camera space -> clip space, with depth
        `near` mapped to NDC z = -1 and `far` to +1, aspect = width / height."""
        if not 0.0 < near < far:
            raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
        f = 1.0 / math.tan(self.fov_y / 2.0)
        aspect = self.width / self.height
        return np.array(
            [
                [f / aspect, 0.0, 0.0, 0.0],
                [0.0, f, 0.0, 0.0],
                [0.0, 0.0, (far + near) / (near - far), 2.0 * far * near / (near - far)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )

    # -- rays and projection ---------------------------------------------------------------

    def rays(self, supersample: int = 1) -> Rays:
        """World-space rays through pixel centres, shaped (H, W, 3) with row 0 at the top.

        With `supersample` = s > 1 the grid is (s H, s W): s x s rays per pixel at the centres
        of an s x s subdivision of each pixel.
        """
        return stacked_rays([self], supersample)

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) -> camera-frame points (n, 3) float64."""
        p = _as_points(points)
        return (p - np.asarray(self.position)) @ self.rotation.T

    def project(self, points: np.ndarray) -> Projection:
        """Project world points (n, 3) to continuous pixel coordinates and depth.

        Points with depth <= 0 are behind the camera; their pixel coordinates are meaningless.
        """
        pc = self.to_camera(points)
        depth = -pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.width / 2 + self.focal_px * pc[:, 0] / depth
            y = self.height / 2 - self.focal_px * pc[:, 1] / depth
        return Projection(np.stack([x, y], axis=1), depth)

    def unproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Inverse of `project`: pixel coordinates (n, 2) and depths (n,) -> world points (n, 3)
        float64."""
        px = np.asarray(pixels, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64)
        if px.ndim != 2 or px.shape[1] != 2 or z.shape != (len(px),):
            raise ValueError(f"pixels must be (n, 2) with depth (n,), got {px.shape} and {z.shape}")
        pc = np.stack(
            [
                (px[:, 0] - self.width / 2) / self.focal_px * z,
                (self.height / 2 - px[:, 1]) / self.focal_px * z,
                -z,
            ],
            axis=1,
        )
        return pc @ self.rotation + np.asarray(self.position)

    # -- serialisation ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the six fields (lists for vectors, fov_y in radians)."""
        d = asdict(self)
        for name in ("position", "look_at", "up"):
            d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        """Inverse of `to_dict`."""
        fields = ("position", "look_at", "up", "fov_y", "width", "height")
        missing = [k for k in fields if k not in d]
        extra = sorted(set(d) - set(fields))
        if missing or extra:
            raise ValueError(
                f"camera dict needs exactly the keys {fields}; missing {missing}, unexpected "
                f"{extra}: pass the output of Camera.to_dict()"
            )
        return cls(**{k: d[k] for k in fields})


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3) world coordinates, got shape {p.shape}")
    return p


def _cross(a, b) -> np.ndarray:
    """(3,) float64 cross product of two 3-vectors: np.cross's arithmetic, without its
    per-call overhead (a camera makes three; a completion makes tens of thousands of cameras)."""
    a0, a1, a2 = (float(x) for x in a)
    b0, b1, b2 = (float(x) for x in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def stacked_rays(cameras: list[Camera], supersample: int = 1) -> Rays:
    """The rays of cameras of one size stacked into one tall image: (B s H, s W, 3), camera b's
    `Camera.rays` in rows b s H .. (b + 1) s H (origins a broadcast view for one camera)."""
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    h, w = cameras[0].height * s, cameras[0].width * s
    f = np.array([c.focal_px * s for c in cameras], dtype=np.float32)[:, None]
    x = (np.arange(w, dtype=np.float32) + 0.5 - w / 2) / f  # (B, w)
    y = (h / 2 - np.arange(h, dtype=np.float32) - 0.5) / f  # (B, h)
    inv_len = 1.0 / np.sqrt(x[:, None, :] ** 2 + y[:, :, None] ** 2 + 1.0)
    rot = np.stack([c.rotation for c in cameras]).astype(np.float32)[:, :, :, None, None]
    # direction = (x right + y up - back) / |(x, y, -1)|, built channel by channel
    d = np.empty((len(cameras), h, w, 3), dtype=np.float32)
    for c in range(3):
        d[..., c] = (x[:, None, :] * rot[:, 0, c] + y[:, :, None] * rot[:, 1, c]
                     - rot[:, 2, c]) * inv_len
    origins = np.stack([np.asarray(c.position, dtype=np.float32) for c in cameras])
    if len(cameras) == 1:
        origins = np.broadcast_to(origins[0], (h, w, 3))
    else:
        origins = np.repeat(origins, h * w, axis=0).reshape(len(cameras) * h, w, 3)
    return Rays(origins, d.reshape(len(cameras) * h, w, 3))
