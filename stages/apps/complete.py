"""Automatic texture completion (paper 4.4) from one view's partial texture.

1. Plan (`plan_completion`, no model involved): candidate local cameras over the whole surface,
   extra closer cameras on faces none of them sees; then greedy batches: each camera overlaps the
   texture completed so far by at least `min_overlap` (paper: 20%) and adds the most new texture,
   no two targets of a batch share a texel, and a batch holds at most `batch_targets` (paper: 8).
   When the candidates stop adding texture, extra cameras go to the faces that still have empty
   texels, for a few rounds. The plan depends on the geometry and the known region only, so it
   is made once and can be inspected (or tested) before any model call.
2. Run (`complete_texture`): per batch, targets rendered from the texture as completed so far,
   with `batch_references` (paper: 8) references from the brush, sampled with synchronised
   diffusion; the predictions are back-projected into still-empty texels only.
3. Seal (`seal_texture`): seams dilated by a few texels, remaining holes filled from the nearest
   filled texel. A coverage report counts texels by source: known, model, dilation, hole fill,
   empty (fractions of the UV-mapped texels).
4. Average (`average_completions`, optional): several completions of one partial texture, each
   with its own brush, plan and noise, averaged per texel. Each completion is a posterior mean
   given one placement of cameras and references; their average is closer to the posterior mean
   given the partial texture alone (lower error, less detail).

The texture may be of any resolution (`resample_partial` brings the partial texture to it), and
of any 3-channel quantity: albedo, or packed PBR material completed with a material brush.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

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
from stages.geometry.patches import KNOWN_THRESHOLD
from stages.geometry.raycast import RayCaster
from stages.geometry.texture import sample_texture
from stages.geometry.uvraster import dilate
from stages.views.features import conditioning_features

if TYPE_CHECKING:
    import torch

    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective

Progress = Callable[[int, int], None]
"""(batches done, batches in all), called with 0 before the first batch and after each."""


# Texel sources in `CompletionResult.source` (and `FillResult.source`).
EMPTY, KNOWN, MODEL, DILATION, HOLE_FILL = 0, 1, 2, 3, 4
SOURCE_NAMES = {KNOWN: "known", MODEL: "model", DILATION: "dilation", HOLE_FILL: "hole_fill"}


@dataclass(frozen=True)
class CompletionSettings:
    """Automatic completion (paper defaults)."""

    cameras: CameraSettings = field(default_factory=CameraSettings)  # local cameras
    diffusion: DiffusionSettings = field(default_factory=DiffusionSettings)  # sampling
    batch_targets: int = 8  # target patches per batch (paper: 8)
    batch_references: int = 8  # reference patches per batch (paper: 8)
    colour_correction: str = "none"  # of predictions: "none", "reinhard", "polynomial"
    min_overlap: float = 0.2  # least overlap of a camera with completed texture (paper: 20%)
    min_new_fraction: float = 0.05  # a camera must add this fraction of its texels
    dilation: int = 2  # texel rings of seam dilation at the end

    def __post_init__(self) -> None:
        from stages.apps.colour import check_correction

        check_correction(self.colour_correction)
        if self.batch_targets < 1 or self.batch_references < 1:
            raise ValueError(
                f"batch_targets and batch_references must be >= 1, got {self.batch_targets}, "
                f"{self.batch_references}"
            )
        if not 0.0 <= self.min_overlap <= 1.0 or not 0.0 <= self.min_new_fraction <= 1.0:
            raise ValueError(
                f"min_overlap and min_new_fraction are fractions, got {self.min_overlap}, "
                f"{self.min_new_fraction}"
            )
        if self.dilation < 0:
            raise ValueError(f"dilation must be >= 0 texel rings, got {self.dilation}")


class CompletionPlan(NamedTuple):
    """Which cameras run in which batch (see the module docstring).

    texels   : the texture's texel map
    cameras  : every candidate and extra camera with its projection and visibility
    batches  : camera indices per batch, in the order they run
    overlaps : per batch, each camera's overlap with completed texture when it was chosen
    relaxed  : cameras chosen below min_overlap because none reached it
    known    : (T * T,) bool texels known from the start
    """

    texels: TexelMap
    cameras: CameraSet
    batches: list[np.ndarray]
    overlaps: list[np.ndarray]
    relaxed: int
    known: np.ndarray


class SealedTexture(NamedTuple):
    """Output of `seal_texture`.

    texture : (T, T, C) float32
    filled  : (T, T) bool, texels with a value
    source  : (T, T) uint8 texel sources (EMPTY, KNOWN, MODEL, DILATION, HOLE_FILL)
    """

    texture: np.ndarray
    filled: np.ndarray
    source: np.ndarray


class CompletionResult(NamedTuple):
    """Output of `complete_texture`.

    texture  : (T, T, 3) float32 completed texture (known texels unchanged)
    alpha    : (T, T) float32 {0, 1}, texels with a value (mapped ones and dilated padding)
    source   : (T, T) uint8 texel sources
    coverage : fractions of the UV-mapped texels by source: known, model, dilation, hole_fill,
               empty; and "texels", their number
    seconds  : wall time per phase: render (targets and references), diffusion (model calls),
               sync (UV fusion of the synchronised steps), backprojection, seal
    """

    texture: np.ndarray
    alpha: np.ndarray
    source: np.ndarray
    coverage: dict[str, float]
    seconds: dict[str, float]


def plan_completion(
    mesh: Mesh,
    caster: RayCaster,
    texels: TexelMap,
    known: np.ndarray,
    rng: np.random.Generator,
    settings: CompletionSettings,
    wanted: np.ndarray | None = None,
) -> CompletionPlan:
    """Cameras and batches of a completion (step 1 of the module docstring).

    texels : `texel_map(mesh, T)`
    known  : (T, T) float or bool, texels of the partial texture (alpha > 0)
    rng    : randomness of the camera placement
    wanted : optional (T, T) bool, the texels to complete (default: every mapped texel not
             known); the batches stop when these are done, and write every empty texel their
             cameras reach
    """
    t = texels.size
    known_flat = _mask(known, t, "known").reshape(-1)
    mapped = texels.mapped.reshape(-1)
    region = mapped if wanted is None else mapped & _mask(wanted, t, "wanted").reshape(-1)
    wanted = region & ~known_flat
    texel_face = texels.raster.face_id.reshape(-1)
    cams = camera_set(mesh, caster, texels, candidate_cameras(mesh, rng, settings.cameras))
    missed = unseen_faces(cams.visibility, np.unique(texels.faces))
    if len(missed):
        cams = merge(
            cams,
            camera_set(mesh, caster, texels, extra_cameras(mesh, missed, rng, settings.cameras)),
        )
    done = known_flat
    batches: list[np.ndarray] = []
    overlaps: list[np.ndarray] = []
    relaxed = 0
    used = np.zeros(0, dtype=bool)
    for round_ in range(settings.cameras.extra_rounds + 1):
        used = np.concatenate([used, np.zeros(len(cams.cameras) - len(used), dtype=bool)])
        g = greedy_batches(
            cams.projections,
            done,
            wanted,
            settings.batch_targets,
            min_overlap=settings.min_overlap,
            disjoint=True,
            min_new_fraction=settings.min_new_fraction,
            used=used,
        )
        batches += g.batches
        overlaps += g.overlaps
        relaxed += g.relaxed
        done = g.done
        holes = wanted & ~done
        if round_ == settings.cameras.extra_rounds or not holes.any():
            break
        extra = extra_cameras(mesh, texel_face[holes], rng, settings.cameras)
        if not extra:
            break
        cams = merge(cams, camera_set(mesh, caster, texels, extra))
    return CompletionPlan(texels, cams, batches, overlaps, relaxed, known_flat)


def complete_texture(
    plan: CompletionPlan,
    mesh: Mesh,
    caster: RayCaster,
    texture: np.ndarray,
    pool: ReferencePool,
    model: Denoiser,
    objective: Objective,
    generator: torch.Generator,
    settings: CompletionSettings,
    device: str = "cpu",
    progress: Progress | None = None,
) -> CompletionResult:
    """Run a completion plan (steps 2-3 of the module docstring).

    texture   : (T, T, 3) float partial texture (its values count only at the plan's known texels)
    pool      : references from the brush (`reference_pool`; the view's own brush for automatic
                completion)
    model     : any trained denoiser: the mesh it was trained on need not be this one (transfer)
    generator : CPU torch generator, all the sampling noise
    """
    t = plan.texels.size
    tex = np.asarray(texture, dtype=np.float32)
    if tex.shape != (t, t, 3):
        raise ValueError(
            f"texture must be (T, T, 3) = ({t}, {t}, 3) like the plan, got {tex.shape}"
        )
    filled = plan.known.copy()
    flat = np.where(filled[:, None], tex.reshape(t * t, 3), 0.0).astype(np.float32)
    source = np.where(filled, KNOWN, EMPTY).astype(np.uint8)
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
            flat.reshape(t, t, 3),
            filled.reshape(t, t).astype(np.float32),
            pool,
            settings.batch_references,
            settings.diffusion,
            generator,
            device,
            settings.colour_correction,
            features,
        )
        start = time.perf_counter()
        # back-projection into still-empty texels only
        open_ = ~filled[out.values.texels]
        write = out.values.texels[open_]
        flat[write] = out.values.colour[open_]
        filled[write] = True
        source[write] = MODEL
        for phase, value in out.seconds.items():
            seconds[phase] += value
        seconds["backprojection"] += time.perf_counter() - start
        if progress is not None:
            progress(i + 1, len(plan.batches))
    start = time.perf_counter()
    mapped = plan.texels.mapped
    sealed = seal_texture(
        flat.reshape(t, t, 3),
        filled.reshape(t, t),
        source.reshape(t, t),
        mapped,
        mapped,
        settings.dilation,
    )
    seconds["seal"] = time.perf_counter() - start
    return CompletionResult(
        sealed.texture,
        sealed.filled.astype(np.float32),
        sealed.source,
        coverage_report(sealed.source, mapped),
        seconds,
    )


def average_completions(results: Sequence[CompletionResult],
                        mapped: np.ndarray) -> CompletionResult:
    """Completions of one partial texture (step 4 of the module docstring) as one.

    results : completions of the same plan's texture size and known texels
    mapped  : (T, T) bool UV-mapped texels (the coverage report's region)
    returns : the per-texel mean over the completions that gave the texel a value (known
              texels, the same in each, unchanged; elsewhere the first completion's); alpha
              where any did; a texel's source is the most informed any completion gave it
              (known, then model, dilation, hole fill); the seconds summed
    """
    if not results:
        raise ValueError("average_completions needs at least one completion, got none")
    shapes = {r.texture.shape for r in results}
    if len(shapes) > 1:
        raise ValueError(f"completions differ in texture size ({sorted(shapes)}): complete "
                         "every one at one texture_size")
    alpha = np.stack([r.alpha for r in results])  # (n, T, T)
    total = sum(r.texture.astype(np.float64) * r.alpha[..., None] for r in results)
    count = alpha.sum(axis=0)[..., None]
    texture = np.where(count > 0, total / np.maximum(count, 1.0), results[0].texture)
    rank = np.array([0, 4, 3, 2, 1], dtype=np.uint8)  # by source code: EMPTY .. HOLE_FILL
    best = rank[np.stack([r.source for r in results])].max(axis=0)
    source = np.argsort(rank)[best].astype(np.uint8)
    seconds = {phase: sum(r.seconds[phase] for r in results) for phase in results[0].seconds}
    return CompletionResult(texture.astype(np.float32), alpha.max(axis=0), source,
                            coverage_report(source, mapped), seconds)


def seal_texture(
    texture: np.ndarray,
    filled: np.ndarray,
    source: np.ndarray,
    mapped: np.ndarray,
    region: np.ndarray,
    dilation: int,
) -> SealedTexture:
    """Dilate seams, then fill the holes left in `region` from the nearest filled texel.

    texture  : (T, T, C) float, values at `filled` texels
    filled   : (T, T) bool
    source   : (T, T) uint8 texel sources so far
    mapped   : (T, T) bool UV-mapped texels
    region   : (T, T) bool texels that may change (completion: all mapped; fill: the selection);
               dilation also pads unmapped texels next to the region, hole fill only mapped ones
    dilation : texel rings
    """
    from stages.baselines.uv_inpaint import nearest_known

    tex = np.asarray(texture, dtype=np.float32)
    filled = np.asarray(filled, dtype=bool)
    source = np.asarray(source, dtype=np.uint8).copy()
    region = np.asarray(region, dtype=bool)
    mapped = np.asarray(mapped, dtype=bool)
    # 1. Seam dilation into empty texels of the region and into unmapped padding next to it.
    grown = dilate(tex, filled, dilation)
    may_pad = region | (~mapped & _near(region, dilation))
    take = (grown.alpha > 0) & ~filled & may_pad
    out = np.where(take[..., None], grown.texture, tex)
    source[take & mapped] = DILATION
    filled = filled | take
    # 2. Holes: mapped texels of the region still empty.
    holes = region & mapped & ~filled
    if holes.any() and filled.any():
        nearest = nearest_known(out, filled)
        out = np.where(holes[..., None], nearest, out)
        source[holes] = HOLE_FILL
        filled = filled | holes
    return SealedTexture(out.astype(np.float32), filled, source)


def coverage_report(source: np.ndarray, region: np.ndarray) -> dict[str, float]:
    """Fractions of the `region` texels ((T, T) bool) by source, and "texels", their count."""
    src = np.asarray(source)[np.asarray(region, dtype=bool)]
    n = max(len(src), 1)
    report = {name: float(np.count_nonzero(src == code)) / n for code, name in SOURCE_NAMES.items()}
    report["empty"] = float(np.count_nonzero(src == EMPTY)) / n
    report["texels"] = float(len(src))
    return report


def batch_progress(start: Callable[[int], Any]) -> Progress:
    """A `Progress` callback over a progress bar: `start(total)` opens the bar on the first call
    (e.g. `lambda n: ctx.progress(n, "batches")`), each call advances it to `done`."""
    bar = None

    def report(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = start(total)
        bar.advance(done - bar.done)

    return report


def resample_partial(
    texture: np.ndarray, alpha: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """A partial texture at another resolution (same UV layout).

    texture : (T, T, C) float, values where alpha > 0; alpha : (T, T) float {0, 1}
    returns (texture (size, size, C) float32, alpha (size, size) float32 {0, 1}): a texel is
    known when every input texel its bilinear lookup reads is known
    """
    tex = np.asarray(texture, dtype=np.float32)
    a = (np.asarray(alpha) > 0).astype(np.float32)
    if tex.ndim != 3 or a.shape != tex.shape[:2]:
        raise ValueError(f"need texture (T, T, C) and alpha (T, T), got {tex.shape}, {a.shape}")
    if tex.shape[0] == size and tex.shape[1] == size:
        return tex * a[..., None], a
    centres = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(centres, 1.0 - centres)
    uv = np.stack([u, v], axis=2)
    weight = sample_texture(a, uv)
    premultiplied = sample_texture(tex * a[..., None], uv)
    known = weight >= KNOWN_THRESHOLD
    out = np.where(known[..., None], premultiplied / np.maximum(weight, 1e-6)[..., None], 0.0)
    return out.astype(np.float32), known.astype(np.float32)


def _mask(mask: np.ndarray, t: int, name: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != (t, t):
        raise ValueError(f"{name} must be (T, T) = ({t}, {t}) like the texel map, got {m.shape}")
    return m > 0


def _near(region: np.ndarray, rings: int) -> np.ndarray:
    """Texels within `rings` 8-neighbour steps of `region`."""
    import cv2

    if rings == 0:
        return region
    kernel = np.ones((3, 3), dtype=np.uint8)
    return cv2.dilate(region.astype(np.uint8), kernel, iterations=rings).astype(bool)
