"""The evaluation protocol of one completed test view (paper appendix D, network-free metrics).

For a test view with partial texture P (known where alpha A), and a method's completed texture
C, with ground truth G when it is known:
- swd            : patch-distribution distance (sliced Wasserstein over Laplacian-pyramid
                   patches, the FID/CMMD analogue) between patches of C rendered at cameras over
                   *unseen* faces and reference patches of P rendered over its known region;
- swd_gt         : the same between C and G at the unseen cameras (when G is known);
- ssim_unseen, psnr_unseen : texture space, C vs G over mapped texels not in A;
- ssim_opposite, psnr_opposite : renders of C and G from the camera opposite the test view;
- truth_swd      : the ground truth's own swd (G rendered at the unseen cameras against the same
                   reference patches): what a perfect completion scores. The unseen region's true
                   texture need not look like the known region's, so a method can score below it;
                   that one copies known patches more closely than the truth resembles them;
- known_error    : mean absolute error between renders of C and P at cameras on the known
                   region, over known pixels (the LPIPS analogue: a method must not damage what
                   was given).
Patch cameras follow the paper's evaluation: a fixed distance (0.25) along the normal and a
field of view in 0.4-0.8 rad, faces drawn by area among unseen (or known) faces.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_local_cameras
from stages.geometry.texture import render_material
from stages.geometry.uvraster import UVRaster
from stages.metrics.image import masked_mae, psnr, ssim
from stages.metrics.swd import swd


class EvalCameras(NamedTuple):
    """unseen / known : patch cameras over unseen and known faces; opposite : the global camera
    on the other side of the object from the test view."""

    unseen: list[Camera]
    known: list[Camera]
    opposite: Camera


def opposite_camera(camera: Camera) -> Camera:
    """The camera mirrored through the look-at point (same distance, fov and size)."""
    centre = np.asarray(camera.look_at)
    position = 2 * centre - np.asarray(camera.position)
    return Camera(tuple(position), camera.look_at, camera.up, camera.fov_y, camera.width,
                  camera.height)


def face_known_fraction(mesh: Mesh, raster: UVRaster, alpha: np.ndarray) -> np.ndarray:
    """(F,) fraction of each face's texels that are known (NaN for faces with no texel)."""
    ids = raster.face_id[raster.mask]
    known = np.asarray(alpha)[raster.mask] > 0.5
    total = np.bincount(ids, minlength=len(mesh.faces)).astype(np.float64)
    hits = np.bincount(ids, weights=known, minlength=len(mesh.faces))
    with np.errstate(invalid="ignore", divide="ignore"):
        return hits / total


def evaluation_cameras(mesh: Mesh, raster: UVRaster, alpha: np.ndarray, test_camera: Camera,
                       rng: np.random.Generator, n_patches: int = 100, resolution: int = 256,
                       distance: float = 0.25, fov: tuple[float, float] = (0.4, 0.8)
                       ) -> EvalCameras:
    fraction = face_known_fraction(mesh, raster, alpha)
    area = mesh.face_areas
    unseen = np.where(np.nan_to_num(fraction, nan=1.0) == 0.0, area, 0.0)
    known = np.where(np.nan_to_num(fraction) == 1.0, area, 0.0)
    sample = lambda w: [] if w.sum() <= 0 else sample_local_cameras(  # noqa: E731
        mesh, w / w.sum(), n_patches, rng, (distance, distance), fov, resolution).cameras
    return EvalCameras(sample(unseen), sample(known), opposite_camera(test_camera))


class Reference(NamedTuple):
    """What every method is compared with, rendered once."""

    unseen_truth: np.ndarray | None  # (N, H, W, 3) G at the unseen cameras
    unseen_mask: np.ndarray  # (N, H, W) coverage
    known_patches: np.ndarray  # (M, H, W, 3) P at the known cameras
    known_mask: np.ndarray  # (M, H, W) known pixels
    opposite_truth: np.ndarray | None  # (H, W, 3)
    opposite_mask: np.ndarray  # (H, W)


def reference_renders(mesh: Mesh, caster: RayCaster, cams: EvalCameras, partial: np.ndarray,
                      alpha: np.ndarray, truth: np.ndarray | None) -> Reference:
    un = render_patches(mesh, caster, cams.unseen, truth) if cams.unseen else None
    kn = render_patches(mesh, caster, cams.known, partial, alpha)
    g = render_gbuffer(mesh, cams.opposite, caster)
    return Reference(
        unseen_truth=None if truth is None or un is None else un.albedo,
        unseen_mask=np.zeros((0, 1, 1)) if un is None else un.coverage > 0,
        known_patches=kn.albedo, known_mask=kn.known > 0,
        opposite_truth=None if truth is None else render_material(g, truth).albedo,
        opposite_mask=g.mask)


class MethodRenders(NamedTuple):
    """A method's renders at the evaluation cameras (for network metrics and the report)."""

    unseen: np.ndarray | None  # (N, H, W, 3) at the unseen patch cameras
    known: np.ndarray | None  # (M, H, W, 3) at the known patch cameras
    opposite: np.ndarray  # (H, W, 3) from the opposite camera


def method_renders(mesh: Mesh, caster: RayCaster, cams: EvalCameras,
                   textures: Mapping[str, np.ndarray]) -> dict[str, MethodRenders]:
    """Each method's albedo renders at the evaluation cameras, by name: every camera is ray cast
    once and its G-buffer texture-mapped with each texture, giving the images `render_patches`
    gives each texture alone.

    textures : method name -> (T, T, 3) float completed texture, linear colour
    """

    def albedo(cameras: list[Camera]) -> dict[str, np.ndarray]:
        images: dict[str, list[np.ndarray]] = {name: [] for name in textures}
        for camera in cameras:
            g = render_gbuffer(mesh, camera, caster)
            for name, texture in textures.items():
                images[name].append(render_material(g, texture).albedo)
        return {name: np.stack(stack) for name, stack in images.items()}

    unseen = albedo(cams.unseen) if cams.unseen else None
    known = albedo(cams.known) if cams.known else None
    opposite = render_gbuffer(mesh, cams.opposite, caster)
    return {name: MethodRenders(None if unseen is None else unseen[name],
                                None if known is None else known[name],
                                render_material(opposite, texture).albedo)
            for name, texture in textures.items()}


def truth_swd(ref: Reference, rng: np.random.Generator) -> float:
    """The ground truth's swd against the known patches (with the projections `rng` draws, as
    `evaluate_method`'s), NaN without a truth or unseen cameras."""
    if ref.unseen_truth is None:
        return float("nan")
    return swd(ref.unseen_truth, ref.known_patches, ref.unseen_mask, ref.known_mask,
               rng=rng).distance


def evaluate_method(ref: Reference, renders: MethodRenders, completed: np.ndarray,
                    mapped: np.ndarray, alpha: np.ndarray, truth: np.ndarray | None,
                    rng: np.random.Generator) -> dict[str, float]:
    """The metrics of one method's completed texture from its renders (`method_renders`), NaN
    where a metric is not defined."""
    nan = float("nan")
    out: dict[str, float] = dict.fromkeys(
        ("swd", "swd_gt", "ssim_unseen", "psnr_unseen", "ssim_opposite", "psnr_opposite",
         "known_error"), nan)
    # 1. Patch distributions over unseen faces, against the reference and the truth.
    gen = renders.unseen
    if gen is not None:
        out["swd"] = swd(gen, ref.known_patches, ref.unseen_mask, ref.known_mask,
                         rng=rng).distance
        if ref.unseen_truth is not None:
            out["swd_gt"] = swd(gen, ref.unseen_truth, ref.unseen_mask, ref.unseen_mask,
                                rng=rng).distance
    # 2. Texture space over unseen texels, and the opposite side.
    unseen_texels = mapped & (np.asarray(alpha) <= 0.5)
    if truth is not None and unseen_texels.any():
        out["ssim_unseen"] = ssim(completed, truth, unseen_texels)
        out["psnr_unseen"] = psnr(completed, truth, unseen_texels)
    if ref.opposite_truth is not None:
        out["ssim_opposite"] = ssim(renders.opposite, ref.opposite_truth, ref.opposite_mask)
        out["psnr_opposite"] = psnr(renders.opposite, ref.opposite_truth, ref.opposite_mask)
    # 3. What was given must survive: renders of the known region.
    known = renders.known
    if known is not None:
        side = known.shape[2]
        out["known_error"] = masked_mae(known.reshape(-1, side, 3),
                                        ref.known_patches.reshape(-1, side, 3),
                                        ref.known_mask.reshape(-1, side))
    return out
