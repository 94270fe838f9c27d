"""The contract every completion baseline keeps, and the mesh data it gets.

A baseline is one function `fill(texture, known, surface, **options) -> completed`:

texture   : (T, T, 3) float32 or float64, linear colour in [0, 1]; values at unknown texels are
            ignored (they may be anything, NaN included)
known     : (T, T) bool, texels that received a back-projection (T'_alpha); at least one
surface   : `SurfaceData` of the mesh the texture belongs to; `surface.mapped` are the texels
            some face maps to, the ones the evaluation scores
options   : keywords of that method only (FSR's `max_size`, geometry_nn's `rng`, ...)
completed : (T, T, 3), the texture's dtype; every known texel bit-identical to the input, every
            other mapped texel filled from known texels only, and unmapped texels filled too, as
            padding that bilinear lookups across UV-island borders can read

`check_inputs` checks all of it at the top of a baseline and `keep_known` assembles the result.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.geometry.mesh import Mesh
from stages.geometry.uvraster import UVRaster, rasterize_uv


class SurfaceData(NamedTuple):
    """The mesh a texture belongs to.

    mesh   : working mesh (world frame, unit cube)
    raster : `rasterize_uv(mesh, T)` of the texture's size T
    """

    mesh: Mesh
    raster: UVRaster

    @property
    def mapped(self) -> np.ndarray:
        """(T, T) bool, texels some face maps to."""
        return self.raster.mask


def surface_data(mesh: Mesh, size: int) -> SurfaceData:
    """`SurfaceData` of `mesh` for a (size, size) texture."""
    return SurfaceData(mesh, rasterize_uv(mesh, size))


def check_inputs(
    texture: np.ndarray, known: np.ndarray, surface: SurfaceData
) -> tuple[np.ndarray, np.ndarray]:
    """Check the baseline contract; returns the float texture and the (T, T) bool known mask."""
    texture = np.asarray(texture)
    if not np.issubdtype(texture.dtype, np.floating):
        raise ValueError(
            f"texture must be float linear colour in [0, 1], got {texture.dtype}: "
            "decode 8-bit textures to float first"
        )
    if texture.ndim != 3 or texture.shape[2] != 3:
        raise ValueError(f"texture must be (T, T, 3) RGB, got {texture.shape}")
    known = np.asarray(known)
    if known.shape != texture.shape[:2] or known.dtype != bool:
        raise ValueError(
            f"known must be (T, T) = {texture.shape[:2]} bool, got {known.shape} {known.dtype}: "
            "pass alpha > 0.5 of the partial texture"
        )
    if not isinstance(surface, SurfaceData):
        raise ValueError(
            f"surface must be SurfaceData(mesh, raster), got {type(surface).__name__}: build it "
            "with surface_data(mesh, T)"
        )
    mapped = np.asarray(surface.raster.mask)
    if mapped.shape != texture.shape[:2]:
        raise ValueError(
            f"surface.raster is {mapped.shape} but the texture is {texture.shape[:2]}: pass "
            f"surface_data(mesh, {texture.shape[0]}) for this texture's size"
        )
    if not known.any():
        raise ValueError(
            "known has no texel: a baseline fills from known texels, so it needs at least one "
            "(check the back-projection that produced the partial texture)"
        )
    return texture, known


def keep_known(texture: np.ndarray, known: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """The fill at unknown texels, the input (bit for bit) at known ones, in the input's dtype.

    texture : (T, T, 3) float input; known : (T, T) bool; filled : (T, T, 3) float, finite at
    every unknown texel
    """
    out = np.asarray(filled, dtype=texture.dtype).copy()
    out[known] = texture[known]
    assert np.isfinite(out[~known]).all(), "a baseline left a non-finite texel"
    return out
