"""Interactive texture fill (paper 4.2): regenerate selected faces from a reference brush.

1. Selection: the texels of a face list (`selection_from_faces`) or of a UV-space mask image
   (`selection_from_mask`), and a blend margin of `blend_margin` texels around it.
2. Plan (`plan_fill`): local cameras on the faces of the selection and its margin, extra closer
   cameras on those faces that none of them sees; greedy batches of up to `batch_targets`
   cameras, each adding the most texels of the selection and margin not covered yet (targets of
   a batch may overlap: synchronised diffusion makes them agree); extra rounds on faces whose
   texels are still uncovered.
3. Run (`fill_texture`): the texture outside the selection is the targets' given context; per
   batch, targets and brush references through the model with synchronised diffusion, and the
   predictions back into the selection (and into margin texels that had no texture), where they
   become context for later batches. Selected texels no camera reached are dilated into and
   hole-filled. In the margin, the new texture is blended with the texture already there, by a
   weight falling linearly from 1 at the selection to 0 beyond the margin.

Every texel outside the selection and its margin comes back bit-identical, with its alpha.
Albedo and packed PBR material (with a material brush) are filled the same way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from stages.apps.brush import check_faces
from stages.apps.complete import EMPTY, MODEL, Progress, coverage_report, seal_texture
from stages.apps.coverage import (
    CameraSet,
    CameraSettings,
    TexelMap,
    camera_set,
    candidate_cameras,
    extra_cameras,
    greedy_batches,
    merge,
    unseen_faces,
)
from stages.apps.inpaint import ReferencePool, inpaint_batch
from stages.apps.sync import DiffusionSettings
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster
from stages.views.features import conditioning_features

if TYPE_CHECKING:
    import torch

    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective


@dataclass(frozen=True)
class FillSettings:
    """Interactive fill (paper defaults where it gives them)."""

    cameras: CameraSettings = field(default_factory=CameraSettings)  # local cameras
    diffusion: DiffusionSettings = field(default_factory=DiffusionSettings)  # sampling
    batch_targets: int = 8  # target patches per batch
    batch_references: int = 8  # reference patches per batch
    colour_correction: str = "none"  # of predictions: "none", "reinhard", "polynomial"
    blend_margin: int = 4  # texels around the selection blended with the old texture
    min_new_fraction: float = 0.05  # a camera must add this fraction of its texels
    dilation: int = 2  # texel rings of dilation inside the selection at the end

    def __post_init__(self) -> None:
        from stages.apps.colour import check_correction

        check_correction(self.colour_correction)
        if self.batch_targets < 1 or self.batch_references < 1:
            raise ValueError(
                f"batch_targets and batch_references must be >= 1, got {self.batch_targets}, "
                f"{self.batch_references}"
            )
        if self.blend_margin < 0 or self.dilation < 0:
            raise ValueError(
                f"blend_margin and dilation must be >= 0 texels, got {self.blend_margin}, "
                f"{self.dilation}"
            )


class FillPlan(NamedTuple):
    """Cameras and batches of a fill.

    texels    : the texture's texel map
    selection : (T, T) bool texels to regenerate
    blend     : (T, T) float32 weight of the new texture: 1 in the selection, falling to 0 over
                the margin, 0 beyond (the texels with blend > 0 are the only ones that change)
    cameras   : candidate and extra cameras with projections and visibility
    batches   : camera indices per batch, in the order they run
    """

    texels: TexelMap
    selection: np.ndarray
    blend: np.ndarray
    cameras: CameraSet
    batches: list[np.ndarray]


class FillResult(NamedTuple):
    """Output of `fill_texture`.

    texture  : (T, T, 3) float32, bit-identical to the input where plan.blend == 0
    alpha    : (T, T) float32 {0, 1}, the input's, plus every texel the fill wrote
    source   : (T, T) uint8 sources of the selected texels (MODEL, DILATION, HOLE_FILL; EMPTY
               elsewhere)
    coverage : fractions of the selected texels by source (model, dilation, hole_fill, empty)
               and "texels", their number
    seconds  : wall time per phase (render, diffusion, sync, backprojection, seal)
    """

    texture: np.ndarray
    alpha: np.ndarray
    source: np.ndarray
    coverage: dict[str, float]
    seconds: dict[str, float]


def selection_from_faces(texels: TexelMap, faces: np.ndarray) -> np.ndarray:
    """(T, T) bool texels owned by the faces ((k,) int indices of the working mesh)."""
    chosen = check_faces(faces, len(texels.raster.faces))
    flag = np.zeros(len(texels.raster.faces) + 1, dtype=bool)
    flag[chosen] = True
    selection = flag[texels.raster.face_id]  # face -1 reads the extra False entry
    return _non_empty(selection, f"the {len(chosen)} selected faces cover")


def selection_from_mask(texels: TexelMap, mask: np.ndarray) -> np.ndarray:
    """(T, T) bool mapped texels under a UV-space mask image.

    mask : (H, W) float or bool image over the UV square (row 0 at the top, v = 1), any size;
           selected where > 0.5 (nearest-neighbour resampled to T x T)
    """
    m = np.asarray(mask, dtype=np.float32)
    if m.ndim == 3:
        m = m[..., 0]
    if m.ndim != 2:
        raise ValueError(f"mask must be an (H, W) image, got {np.shape(mask)}")
    t = texels.size
    resized = cv2.resize(m, (t, t), interpolation=cv2.INTER_NEAREST) > 0.5
    return _non_empty(resized & texels.mapped, "the mask covers")


def plan_fill(
    mesh: Mesh,
    caster: RayCaster,
    texels: TexelMap,
    selection: np.ndarray,
    rng: np.random.Generator,
    settings: FillSettings,
) -> FillPlan:
    """Cameras and batches covering the selection (step 2 of the module docstring).

    selection : (T, T) bool texels to regenerate (`selection_from_faces` / `_from_mask`)
    """
    t = texels.size
    sel = np.asarray(selection, dtype=bool)
    if sel.shape != (t, t):
        raise ValueError(f"selection must be (T, T) = ({t}, {t}), got {sel.shape}")
    texel_face = texels.raster.face_id.reshape(-1)
    blend = blend_weights(sel, settings.blend_margin)
    # the margin needs new texture too, to blend it with the old
    wanted = (blend.reshape(-1) > 0) & texels.mapped.reshape(-1)
    faces = np.unique(texel_face[wanted])
    cams = camera_set(mesh, caster, texels, candidate_cameras(mesh, rng, settings.cameras, faces))
    missed = unseen_faces(cams.visibility, faces)
    if len(missed):
        cams = merge(
            cams,
            camera_set(mesh, caster, texels, extra_cameras(mesh, missed, rng, settings.cameras)),
        )
    done = np.zeros(t * t, dtype=bool)
    batches: list[np.ndarray] = []
    used = np.zeros(0, dtype=bool)
    for round_ in range(settings.cameras.extra_rounds + 1):
        used = np.concatenate([used, np.zeros(len(cams.cameras) - len(used), dtype=bool)])
        g = greedy_batches(
            cams.projections,
            done,
            wanted,
            settings.batch_targets,
            min_new_fraction=settings.min_new_fraction,
            used=used,
        )
        batches += g.batches
        done = g.done
        holes = wanted & ~done
        if round_ == settings.cameras.extra_rounds or not holes.any():
            break
        extra = extra_cameras(mesh, texel_face[holes], rng, settings.cameras)
        if not extra:
            break
        cams = merge(cams, camera_set(mesh, caster, texels, extra))
    return FillPlan(texels, sel, blend, cams, batches)


def fill_texture(
    plan: FillPlan,
    mesh: Mesh,
    caster: RayCaster,
    texture: np.ndarray,
    alpha: np.ndarray,
    pool: ReferencePool,
    model: Denoiser,
    objective: Objective,
    generator: torch.Generator,
    settings: FillSettings,
    device: str = "cpu",
    progress: Progress | None = None,
) -> FillResult:
    """Run a fill plan (step 3 of the module docstring).

    texture : (T, T, 3) float current texture (zeros for none); alpha : (T, T) float {0, 1}
    pool    : references from the brush (`reference_pool`, channel albedo or material)
    model   : any trained denoiser (it may have been trained on another mesh: transfer)
    """
    t = plan.texels.size
    old = np.asarray(texture, dtype=np.float32)
    old_alpha = np.asarray(alpha, dtype=np.float32)
    if old.shape != (t, t, 3) or old_alpha.shape != (t, t):
        raise ValueError(
            f"texture and alpha must be ({t}, {t}, 3) and ({t}, {t}) like the plan, got "
            f"{old.shape} and {old_alpha.shape}: resample the texture or plan at its size"
        )
    selection = plan.selection.reshape(-1)
    margin = (plan.blend.reshape(-1) > 0) & ~selection
    had = old_alpha.reshape(-1) > 0
    open_ = selection | (margin & ~had)  # texels written outright (and then given as context)
    known = had & ~selection
    work = np.where(known[:, None], old.reshape(t * t, 3), 0.0).astype(np.float32)
    new = np.zeros((t * t, 3), dtype=np.float32)
    written = np.zeros(t * t, dtype=bool)
    source = np.full(t * t, EMPTY, dtype=np.uint8)
    seconds = {"render": 0.0, "diffusion": 0.0, "sync": 0.0, "backprojection": 0.0, "seal": 0.0}
    features = conditioning_features(mesh) if model.config.surface_features else None
    if progress is not None:  # the bar opens with its total before the first batch
        progress(0, len(plan.batches))
    for i, batch in enumerate(plan.batches):
        out = inpaint_batch(
            model,
            objective,
            mesh,
            caster,
            [plan.cameras.cameras[c] for c in batch],
            [plan.cameras.projections[c] for c in batch],
            work.reshape(t, t, 3),
            known.reshape(t, t).astype(np.float32),
            pool,
            settings.batch_references,
            settings.diffusion,
            generator,
            device,
            settings.colour_correction,
            features,
        )
        start = time.perf_counter()
        texel = out.values.texels
        first = (selection[texel] | margin[texel]) & ~written[texel]
        write = texel[first]
        new[write] = out.values.colour[first]
        written[write] = True
        context = write[open_[write]]
        work[context] = new[context]
        known[context] = True
        source[write[selection[write]]] = MODEL
        for phase, value in out.seconds.items():
            seconds[phase] += value
        seconds["backprojection"] += time.perf_counter() - start
        if progress is not None:
            progress(i + 1, len(plan.batches))

    # Selected texels no camera reached: dilation, then hole fill, inside the selection.
    start = time.perf_counter()
    sealed = seal_texture(
        work.reshape(t, t, 3),
        known.reshape(t, t),
        source.reshape(t, t),
        plan.texels.mapped,
        plan.selection,
        settings.dilation,
    )
    new[selection] = sealed.texture.reshape(t * t, 3)[selection]
    written |= selection & sealed.filled.reshape(-1)
    # Compose: selection and no-texture margin outright, the rest of the margin blended.
    out_texture = old.reshape(t * t, 3).copy()
    out_alpha = old_alpha.reshape(-1).copy()
    outright = written & open_
    out_texture[outright] = new[outright]
    out_alpha[outright] = 1.0
    blended = written & margin & had
    w = plan.blend.reshape(-1)[blended][:, None]
    out_texture[blended] = w * new[blended] + (1.0 - w) * old.reshape(t * t, 3)[blended]
    seconds["seal"] = time.perf_counter() - start
    source = np.where(plan.selection, sealed.source, EMPTY).astype(np.uint8)
    return FillResult(
        out_texture.reshape(t, t, 3),
        out_alpha.reshape(t, t),
        source,
        coverage_report(source, plan.selection),
        seconds,
    )


def blend_weights(selection: np.ndarray, margin: int) -> np.ndarray:
    """(T, T) float32: 1 in the selection, 1 - d / (margin + 1) at Euclidean texel distance
    1 <= d <= margin from it, 0 beyond."""
    sel = np.asarray(selection, dtype=bool)
    if margin == 0:
        return sel.astype(np.float32)
    distance = cv2.distanceTransform((~sel).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    weight = np.where(distance <= margin, 1.0 - distance / (margin + 1.0), 0.0)
    return np.where(sel, 1.0, weight).astype(np.float32)


def _non_empty(selection: np.ndarray, what: str) -> np.ndarray:
    if not selection.any():
        raise ValueError(
            f"{what} no texel of the {selection.shape[0]}^2 texture: select larger faces "
            "or use a larger texture_size"
        )
    return selection
