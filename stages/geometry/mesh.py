"""The working triangle mesh: arrays plus derived per-face and per-vertex quantities."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with per-vertex UVs (seams split into separate vertices, as trimesh loads
    with ``process=False``).

    vertices   : (V, 3) float64, working frame (unit cube, centred, +Y up)
    faces      : (F, 3) int64, counter-clockwise seen from outside
    uv         : (V, 2) float64, OBJ convention (v = 0 is the bottom image row); may leave [0, 1]
    normal_map : optional (H, W, 3) float32 tangent-space normal map in [-1, 1] (+Z out of surface)
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normal_map: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        uv = np.asarray(self.uv, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3) triangles, got {f.shape}")
        if uv.shape != (len(v), 2):
            raise ValueError(f"uv must be (V, 2) = ({len(v)}, 2), got {uv.shape}")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "uv", uv)
        if self.normal_map is not None:
            nm = np.asarray(self.normal_map, dtype=np.float32)
            if nm.ndim != 3 or nm.shape[2] != 3:
                raise ValueError(f"normal_map must be (H, W, 3), got {nm.shape}")
            object.__setattr__(self, "normal_map", nm)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 corner positions."""
        return self.vertices[self.faces]

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit normals (zero for degenerate faces)."""
        t = self.triangles
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) float64 surface areas."""
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    @cached_property
    def uv_face_areas(self) -> np.ndarray:
        """(F,) float64 signed UV areas (negative for mirrored faces)."""
        t = self.uv[self.faces]
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 area-weighted unit vertex normals. Seam-split copies of a position get
        the same normal, so shading is smooth across UV seams."""
        # Weld by exact position so seam copies share one normal.
        _, weld = np.unique(self.vertices, axis=0, return_inverse=True)
        weld = weld.reshape(-1)
        area_n = self.face_normals * self.face_areas[:, None]
        acc = np.zeros((weld.max() + 1 if len(weld) else 0, 3))
        np.add.at(acc, weld[self.faces].reshape(-1), np.repeat(area_n, 3, axis=0))
        n = acc[weld]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)
