"""One batch of the applications: target patches and brush references through the model, and
the predictions back into texels.

Per batch (paper 4.1-4.2): render the targets from the texture as completed so far (its known
texels are the targets' given pixels), choose references from the brush for these targets (and,
for a model trained with a geometry prior, the targets' prior: the brush's patches of nearest
geometry, or the render of the pool's prior texture), run targets and references through the
model in one batch with synchronised diffusion, keep the targets' predictions, optionally
correct their colours against the batch's known colours (`stages.apps.colour`: Reinhard
statistics of the predicted pixels matched to the references' and targets' known pixels; or a
polynomial map fitted on the targets' kept pixels, predicted vs given, which needs the kept
pixels unanchored), and fuse them into texels by back-projection weight. What to do with the
fused texels (write into empty ones, blend) is the caller's.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from stages.apps.brush import Brush
from stages.apps.coverage import TexelProjection
from stages.apps.references import (
    Descriptor,
    Features,
    mean_known_colours,
    normal_statistics,
    select_references,
)
from stages.apps.sync import (
    DiffusionSettings,
    TexelValues,
    UVFusion,
    fuse_patches,
    synchronised_sample,
)
from stages.baselines.geometry_nn import PriorSources, geometry_prior, prior_sources
from stages.dataset.shards import torch_nchw
from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import Patches, render_patches, to_patch_batch
from stages.geometry.raycast import RayCaster
from stages.geometry.texture import render_materials

if TYPE_CHECKING:
    import torch

    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective

CHANNELS = ("albedo", "material")


@dataclass(frozen=True)
class ReferencePool:
    """A brush ready for reference selection (descriptors and colours computed once).

    brush    : the brush
    channel  : "albedo" or "material", the brush channel the references show
    features : descriptors of all brush patches
    colours  : (N, 3) float64 mean known colour of each patch in that channel
    describe : the descriptor used (targets are described the same way)
    prior_texture : (T', T', 3) float texture of this mesh whose render the targets' holes show
                    instead of the brush's geometry prior (`complete`'s `prior: surface`), or
                    None
    """

    brush: Brush
    channel: str
    features: Features
    colours: np.ndarray
    describe: Descriptor
    prior_texture: np.ndarray | None = None

    @cached_property
    def prior(self) -> PriorSources:
        """The patches as sources of the geometry prior, made on first use (only models that
        take a prior need them)."""
        b = self.brush
        colour = b.albedo if self.channel == "albedo" else b.material
        return prior_sources(colour, b.known, b.normals, b.coverage)


class BatchOutput(NamedTuple):
    """Result of `inpaint_batch`.

    targets    : the rendered target patches (with their gbuffers)
    albedo     : (n, H, W, 3) float32 predictions in [0, 1] (albedo or material)
    values     : the predictions fused into texels
    references : (k,) int64 brush patches used as references
    seconds    : wall time of "render" (targets, references, batch), "diffusion" (model calls
                 and sampler), "sync" (UV fusion of the synchronised steps) and
                 "backprojection" (predictions into texels)
    """

    targets: Patches
    albedo: np.ndarray
    values: TexelValues
    references: np.ndarray
    seconds: dict[str, float]


def reference_pool(
    brush: Brush, channel: str = "albedo", describe: Descriptor = normal_statistics,
    prior_texture: np.ndarray | None = None,
) -> ReferencePool:
    """Describe a brush's patches once for all batches of a fill or completion
    (`prior_texture`: see `ReferencePool`)."""
    if channel not in CHANNELS:
        raise ValueError(f"channel must be one of {CHANNELS}, got {channel!r}")
    if channel == "material" and brush.material is None:
        raise ValueError(
            f"the brush (from a {brush.source}) has no material channel: make a material brush "
            "from a folder with roughness and/or metallic maps, or fill albedo"
        )
    colour = brush.albedo if channel == "albedo" else brush.material
    return ReferencePool(
        brush,
        channel,
        describe(brush.normals, brush.coverage),
        mean_known_colours(colour, brush.known),
        describe,
        prior_texture,
    )


def inpaint_batch(
    model: Denoiser,
    objective: Objective,
    mesh: Mesh,
    caster: RayCaster,
    cameras: Sequence[Camera],
    projections: Sequence[TexelProjection],
    texture: np.ndarray,
    known: np.ndarray,
    pool: ReferencePool,
    references: int,
    settings: DiffusionSettings,
    generator: torch.Generator,
    device: str = "cpu",
    colour_correction: str = "none",
    features: np.ndarray | None = None,
) -> BatchOutput:
    """Inpaint the patches of `cameras` and fuse the predictions into texels.

    cameras, projections : the n targets' cameras and their texel projections
    texture              : (T, T, 3) float texture being completed (albedo or packed material)
    known                : (T, T) float {0, 1}, its texels the targets are given
    pool                 : the brush's references (`reference_pool`)
    references           : references per batch (at most the brush's size)
    device               : torch device of `model`
    colour_correction    : "none", "reinhard" or "polynomial" (see the module docstring)
    features             : (V, 5) `conditioning_features(mesh)`, needed by a model with
                           `surface_features` (the brush then needs them too)
    """
    import torch

    from stages.model.batch import PatchBatch, make_conditions

    if pool.brush.resolution != cameras[0].height:
        raise ValueError(
            f"brush patches are {pool.brush.resolution} px but the target cameras render "
            f"{cameras[0].height} px: make the brush with resolution={cameras[0].height}"
        )
    fields = ("albedo", "known", "coverage", "normals", "positions")
    if model.config.surface_features:
        if features is None or pool.brush.features is None:
            missing = "the mesh's" if features is None else "the brush's"
            raise ValueError(
                f"the model is conditioned on surface features and {missing} are not given: "
                "pass features=conditioning_features(mesh), and make the brush again "
                "(make_brush stores them)"
            )
        fields += ("features",)
    else:
        features = None
    start = time.perf_counter()
    # 1. Targets from the texture as far as it is known.
    targets = render_patches(mesh, caster, cameras, texture, known, features=features)
    # 2. References for these targets: geometry by NNFM, colour by the targets' known albedo.
    described = pool.describe(targets.normals, targets.coverage)
    chosen = select_references(
        described,
        pool.features,
        references,
        mean_known_colours(targets.albedo, targets.known),
        pool.colours,
    )
    # 3. Targets and references in one batch; only targets are denoised.
    reference_image = pool.brush.reference
    parts = [
        to_patch_batch(targets, reference_image),
        to_patch_batch(pool.brush.patches(chosen), reference_image, pool.channel),
    ]
    prior = {}
    if k := model.config.geometry_prior:  # targets' holes show a texture made for them
        if pool.prior_texture is not None:
            colour = np.stack([m.albedo for m in render_materials(targets.gbuffers,
                                                                  pool.prior_texture)])
            weight = targets.coverage
        else:  # the brush's patches of nearest geometry
            same = pool.describe is normal_statistics  # the prior's descriptor, at its grid
            features = described if same else normal_statistics(targets.normals,
                                                                targets.coverage)
            colour, weight = geometry_prior(features, pool.prior, k)
        rest = (len(chosen), *weight.shape[1:])
        prior = {"prior": torch_nchw(np.concatenate([colour, np.zeros((*rest, 3))])),
                 "prior_weight": torch_nchw(np.concatenate([weight, np.zeros(rest)]))}
    batch = PatchBatch(
        **{name: torch.cat([getattr(p, name) for p in parts]) for name in fields},
        reference=parts[0].reference, **prior,
    ).to(device)
    is_target = torch.zeros(batch.batch_size, dtype=torch.bool)
    is_target[: len(cameras)] = True
    fusion = UVFusion(projections, targets.gbuffers, texture, known)
    conditions = make_conditions(batch, batch.known)
    seconds = {"render": time.perf_counter() - start}
    start = time.perf_counter()
    albedo = synchronised_sample(
        model, conditions, objective, generator, is_target, settings, fusion
    )
    images = albedo.permute(0, 2, 3, 1).cpu().numpy().astype(np.float32)
    images = _correct(colour_correction, images, targets, batch, len(cameras),
                      settings.anchor_known)
    seconds["diffusion"] = time.perf_counter() - start - fusion.seconds
    seconds["sync"] = fusion.seconds
    # 4. Predictions back into texels.
    start = time.perf_counter()
    values = fuse_patches(images, projections)
    seconds["backprojection"] = time.perf_counter() - start
    return BatchOutput(targets, images, values, chosen, seconds)


def _correct(method: str, images: np.ndarray, targets: Patches, batch, n: int,
             anchored: bool) -> np.ndarray:
    """The targets' predictions with colour correction applied to their predicted pixels."""
    from stages.apps.colour import correct_colours

    if method == "none":
        return images
    kept = targets.known > 0
    predicted = (targets.coverage > 0) & ~kept
    if not predicted.any():
        return images
    if method == "polynomial":
        if anchored:
            raise ValueError(
                "colour_correction 'polynomial' fits predicted to given colours on the kept "
                "pixels, which anchor_known pins to the given ones: set anchor_known false, or "
                "use 'reinhard'"
            )
        if not kept.any():
            return images
        corrected = correct_colours(method, images, pred_pairs=images[kept],
                                    target_pairs=targets.albedo[kept])
    else:
        known = batch.albedo.permute(0, 2, 3, 1).cpu().numpy()
        corrected = correct_colours(method, images, source_mask=predicted, reference=known,
                                    reference_mask=batch.known[:, 0].cpu().numpy() > 0)
    return np.where(predicted[..., None], corrected, images).astype(np.float32)
