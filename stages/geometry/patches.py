"""Local patches: the renders of one mesh from a set of (local) cameras that the model works on.

`render_patches` is R_g and R_mat together for a list of cameras: per camera, the geometry buffer
(camera-frame normals, positions relative to the anchor pixel) and the texture-mapped albedo,
known-mask and material. `to_patch_batch` turns patches into the model's `PatchBatch`. Training
data generation, reference brushes, interactive fill and automatic completion all render patches
through these two functions, so what the model sees at inference is what it saw in training.

Frames are those of `stages.geometry`: normals in the camera frame (facing the camera = +Z),
positions in world units rotated into the camera frame, images row-major with row 0 at the top.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import GBuffer, RayCaster, render_gbuffers
from stages.geometry.texture import render_materials

if TYPE_CHECKING:  # torch is imported only by `to_patch_batch`
    from stages.model.batch import PatchBatch

# A pixel counts as known only when every texel its bilinear lookup reads is known: a partly
# known lookup mixes in the zeros of unknown texels.
KNOWN_THRESHOLD = 1.0 - 1e-3


class Patches(NamedTuple):
    """Renders of B square patches (all arrays float32, zero off the mesh).

    albedo    : (B, H, W, 3) linear colour from the albedo texture (zeros when none was given)
    known     : (B, H, W) {0, 1}: the pixel is covered and its albedo lookup reads only known
                texels (alpha texture >= KNOWN_THRESHOLD); all covered pixels when no alpha
                texture was given, none when no albedo texture was given
    coverage  : (B, H, W) {0, 1}: the pixel centre hits the mesh
    normals   : (B, H, W, 3) unit shading normals, camera frame
    positions : (B, H, W, 3) positions relative to the anchor pixel's point, camera frame
    material  : (B, H, W, C) texture-mapped material channels, or None without a material texture
    gbuffers  : the B geometry buffers (face ids, UVs, depth: what back-projection needs)
    cameras   : the B cameras
    features  : (B, H, W, F) per-vertex features interpolated to each pixel's hit point, or None
                when none were given
    """

    albedo: np.ndarray
    known: np.ndarray
    coverage: np.ndarray
    normals: np.ndarray
    positions: np.ndarray
    material: np.ndarray | None
    gbuffers: list[GBuffer]
    cameras: list[Camera]
    features: np.ndarray | None = None


def render_patches(
    mesh: Mesh,
    caster: RayCaster,
    cameras: Sequence[Camera],
    albedo_texture: np.ndarray | None = None,
    alpha_texture: np.ndarray | None = None,
    material_texture: np.ndarray | None = None,
    features: np.ndarray | None = None,
) -> Patches:
    """Render patches of `mesh` from `cameras` (all of one square size).

    mesh             : working mesh (world frame)
    caster           : `RayCaster(mesh)`
    cameras          : B >= 1 cameras with equal width = height
    albedo_texture   : (T, T, 3) float linear albedo (or any 3-channel texture), or None
    alpha_texture    : (T, T) float in [0, 1] known-mask of the albedo texture, or None (all known)
    material_texture : (T', T', C) float material texture (metallic, roughness, 0 packed as RGB),
                       or None; it shares the albedo's known-mask
    features         : (V, F) float per-vertex values (e.g. `conditioning_features`),
                       interpolated to the pixel-centre hits, or None
    """
    cams = list(cameras)
    if not cams:
        raise ValueError("render_patches needs at least one camera, got none")
    sizes = {(c.height, c.width) for c in cams}
    if len(sizes) != 1 or cams[0].height != cams[0].width:
        raise ValueError(
            f"patch cameras must all be square and of one size, got sizes {sorted(sizes)}: "
            "sample them with one `resolution`"
        )
    if alpha_texture is not None and albedo_texture is None:
        raise ValueError(
            "alpha_texture was given without albedo_texture: the known-mask belongs to a texture"
        )
    if features is not None and (np.ndim(features) != 2 or len(features) != len(mesh.vertices)):
        raise ValueError(
            f"features must be (V, F) with V = {len(mesh.vertices)} vertices of the mesh, got "
            f"{np.shape(features)}: compute them on this mesh"
        )
    if albedo_texture is None:
        albedo_texture = np.zeros((1, 1, 3), dtype=np.float32)
        alpha_texture = np.zeros((1, 1), dtype=np.float32)

    albedo, known, coverage, normals, positions, material = [], [], [], [], [], []
    gbuffers = render_gbuffers(mesh, cams, caster)
    materials = render_materials(gbuffers, albedo_texture, alpha_texture, material_texture)
    for g, images in zip(gbuffers, materials, strict=True):
        albedo.append(images.albedo)
        known.append((images.alpha >= KNOWN_THRESHOLD) & g.mask)
        coverage.append(g.mask)
        normals.append(g.normal_cam)
        positions.append(g.rel_position)
        material.append(images.material)
    f32 = np.float32
    return Patches(
        albedo=np.stack(albedo).astype(f32, copy=False),
        known=np.stack(known).astype(f32),
        coverage=np.stack(coverage).astype(f32),
        normals=np.stack(normals),
        positions=np.stack(positions),
        material=None if material_texture is None else np.stack(material),
        gbuffers=gbuffers,
        cameras=cams,
        features=None if features is None else vertex_values(gbuffers, mesh.faces, features),
    )


def vertex_values(gbuffers: Sequence[GBuffer], faces: np.ndarray,
                  values: np.ndarray) -> np.ndarray:
    """(B, H, W, F) float32 per-vertex `values` (V, F) interpolated at each pixel's hit of each
    of B geometry buffers of one size, by its barycentrics (the pixel-centre hit; 0 off the
    mesh)."""
    face_id = np.stack([g.face_id for g in gbuffers])
    bary = np.stack([g.bary for g in gbuffers])
    # Corner values per face and a zero row F that misses (face -1, zero barycentrics) read:
    # a gather of every pixel, ~4x faster than selecting the hits with a boolean mask.
    values = np.asarray(values)
    table = np.zeros((len(faces) + 1, 3, values.shape[1]), dtype=np.result_type(values, bary))
    table[:-1] = values[faces]
    corners = np.take(table, face_id, axis=0, mode="wrap")  # (B, H, W, 3, F)
    return np.einsum("...j,...jf->...f", bary, corners).astype(np.float32, copy=False)


def to_patch_batch(patches: Patches, reference: np.ndarray, channel: str = "albedo") -> PatchBatch:
    """The model's `PatchBatch` of `patches`.

    reference : (h, w, 3) float linear [0, 1] full reference view shared by the batch
    channel   : "albedo" (the albedo render) or "material" (the material render, which must
                have 3 channels): the model inpaints either the same way
    """
    import torch

    from stages.model.batch import PatchBatch

    if channel == "albedo":
        colour = patches.albedo
    elif channel == "material":
        if patches.material is None or patches.material.shape[-1] != 3:
            got = None if patches.material is None else patches.material.shape
            raise ValueError(
                f"channel 'material' needs a 3-channel material render, got {got}: render the "
                "patches with a packed (metallic, roughness, 0) material_texture"
            )
        colour = patches.material
    else:
        raise ValueError(f"channel must be 'albedo' or 'material', got {channel!r}")
    ref = np.asarray(reference, dtype=np.float32)
    if ref.ndim != 3 or ref.shape[2] != 3:
        raise ValueError(f"reference must be one (h, w, 3) image, got {ref.shape}")

    def nchw(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a.transpose(0, 3, 1, 2)))

    return PatchBatch(
        albedo=nchw(colour),
        known=torch.from_numpy(patches.known[:, None].copy()),
        coverage=torch.from_numpy(patches.coverage[:, None].copy()),
        normals=nchw(patches.normals),
        positions=nchw(patches.positions),
        features=None if patches.features is None else nchw(patches.features),
        reference=torch.from_numpy(np.ascontiguousarray(ref.transpose(2, 0, 1))),
    )
