"""Patch batches (the data pipeline's contract with the model) and the conditions built from them.

A `PatchBatch` holds the local renders of one view of one mesh: albedo with its known mask and
coverage, camera-frame normals and positions relative to the centre pixel, plus the downsampled
full reference view shared by the batch. The model works in model space x = 2 rho - 1.

`Conditions` is what the denoiser is conditioned on. Its masked albedo shows the kept pixels and
replaces every other pixel by the mean kept colour of the patch (paper 3.4, "Masking Details"),
so the colour of holes never reaches the network; where the batch carries a geometry prior (the
mean known albedo of the patches of nearest geometry elsewhere on the surface,
`stages.baselines.geometry_nn.geometry_prior`), its holes show that prior instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class PatchBatch:
    """Square patches of one view of one mesh, float32 torch tensors (converted on construction).

    albedo    : (B, 3, H, W) linear [0, 1] ground truth, meaningful only where `known` is 1
    known     : (B, 1, H, W) {0, 1}, ground truth exists (partial-texture alpha x coverage)
    coverage  : (B, 1, H, W) {0, 1}, the pixel hits the mesh
    normals   : (B, 3, H, W) camera-frame unit normals (facing the camera = +Z), 0 off the mesh
    positions : (B, 3, H, W) positions relative to the centre pixel's point, camera frame, units of
                the unit-cube-normalised mesh (patch extents ~0.05-0.3), 0 off the mesh
    reference : (3, h, w) linear [0, 1] downsampled full reference albedo view (e.g. 64 x 64)
    prior     : (B, 3, H, W) linear [0, 1] geometry prior of the patches' holes, or None
    prior_weight : (B, 1, H, W) [0, 1] where the prior holds (0: none), given with `prior`
    features  : (B, F, H, W) surface features of the pixels' points in [-1, 1]
                (`stages.views.features.conditioning_features`, F = 5), 0 off the mesh, or
                None (needed only by a model with `surface_features`)
    """

    albedo: torch.Tensor
    known: torch.Tensor
    coverage: torch.Tensor
    normals: torch.Tensor
    positions: torch.Tensor
    reference: torch.Tensor
    prior: torch.Tensor | None = None
    prior_weight: torch.Tensor | None = None
    features: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if (self.prior is None) != (self.prior_weight is None):
            raise ValueError("prior and prior_weight come together: give both or neither")
        fields = {
            name: torch.as_tensor(getattr(self, name), dtype=torch.float32)
            for name in ("albedo", "known", "coverage", "normals", "positions", "reference")
            + (("prior", "prior_weight") if self.prior is not None else ())
            + (("features",) if self.features is not None else ())
        }
        albedo = fields["albedo"]
        if albedo.ndim != 4 or albedo.shape[1] != 3 or 0 in albedo.shape:
            raise ValueError(
                f"albedo must be (B, 3, H, W) with B, H, W >= 1, got {tuple(albedo.shape)}"
            )
        b, _, h, w = albedo.shape
        if h != w:
            raise ValueError(f"patches must be square, got H x W = {h} x {w}")
        for name, c in (("known", 1), ("coverage", 1), ("normals", 3), ("positions", 3),
                        ("prior", 3), ("prior_weight", 1)):
            if name in fields and tuple(fields[name].shape) != (b, c, h, w):
                raise ValueError(
                    f"{name} must be (B, {c}, H, W) = ({b}, {c}, {h}, {w}) like albedo, "
                    f"got {tuple(fields[name].shape)}"
                )
        if "features" in fields and (fields["features"].ndim != 4 or
                                     fields["features"].shape[0] != b or
                                     fields["features"].shape[2:] != (h, w)):
            raise ValueError(
                f"features must be (B, F, H, W) = ({b}, F, {h}, {w}) like albedo, "
                f"got {tuple(fields['features'].shape)}"
            )
        ref = fields["reference"]
        if ref.ndim != 3 or ref.shape[0] != 3:
            raise ValueError(
                f"reference must be one (3, h, w) view shared by the batch, got {tuple(ref.shape)}"
            )
        devices = {t.device for t in fields.values()}
        if len(devices) > 1:
            raise ValueError(f"all PatchBatch tensors must be on one device, got {devices}")
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @property
    def batch_size(self) -> int:
        """B, the number of patches."""
        return self.albedo.shape[0]

    def to(self, device: torch.device | str) -> PatchBatch:
        """The same batch on `device`."""
        return PatchBatch(**{name: None if value is None else value.to(device)
                             for name, value in self.__dict__.items()})


@dataclass(frozen=True, eq=False)
class Conditions:
    """Per-patch conditions of the denoiser, in model space (pixel resolution).

    masked_albedo : (B, 3, H, W) float in [-1, 1], 2 rho - 1 where `keep`, elsewhere the
                    batch's geometry prior where it holds, else the patch's mean kept colour
                    (see `fill_unknown`)
    keep          : (B, 1, H, W) {0, 1}, 1 = given to the model, 0 = to inpaint
    normals       : (B, 3, H, W) camera-frame unit normals, 0 off the mesh
    positions     : (B, 3, H, W) relative positions in world units (the model rescales them)
    reference     : (3, h, w) float in [-1, 1], the reference view in model space
    features      : (B, F, H, W) surface features in [-1, 1], or None (`PatchBatch.features`)
    """

    masked_albedo: torch.Tensor
    keep: torch.Tensor
    normals: torch.Tensor
    positions: torch.Tensor
    reference: torch.Tensor
    features: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """B, the number of patches."""
        return self.keep.shape[0]


def to_model_space(albedo: torch.Tensor) -> torch.Tensor:
    """x = 2 rho - 1: albedo in [0, 1] to model space [-1, 1]."""
    return 2.0 * albedo - 1.0


def to_albedo(x: torch.Tensor) -> torch.Tensor:
    """rho = (x + 1) / 2 clamped to [0, 1]: model space back to albedo."""
    return ((x + 1.0) / 2.0).clamp(0.0, 1.0)


def fill_unknown(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Keep `x` where `mask` is 1 and put the patch's mean masked colour everywhere else.

    x    : (B, C, H, W) float
    mask : (B, 1, H, W) {0, 1}
    A patch with no masked pixel gets the mean over all masked pixels of the batch, and a batch
    with none at all gets 0 (mid grey in model space).
    returns (B, C, H, W)
    """
    if mask.ndim != 4 or mask.shape[1] != 1 or mask.shape[0] != x.shape[0]:
        raise ValueError(
            f"mask must be (B, 1, H, W) with B = {x.shape[0]}, got {tuple(mask.shape)}"
        )
    count = mask.sum(dim=(2, 3))  # (B, 1)
    total = (x * mask).sum(dim=(2, 3))  # (B, C)
    batch_mean = total.sum(0) / count.sum().clamp(min=1.0)  # (C,), 0 when nothing is masked
    mean = torch.where(count > 0, total / count.clamp(min=1.0), batch_mean)
    return torch.where(mask > 0, x, mean[:, :, None, None])


def clean_target(batch: PatchBatch) -> torch.Tensor:
    """The training target z_0: albedo in model space where known, the mean known colour of the
    patch elsewhere (so the noisy input carries no hole colour). (B, 3, H, W) float32."""
    return fill_unknown(to_model_space(batch.albedo), batch.known)


def make_conditions(batch: PatchBatch, keep: torch.Tensor) -> Conditions:
    """The model's conditions for `batch` when the pixels `keep` are given.

    keep : (B, 1, H, W) {0, 1}, a subset of `batch.known`: in training known x (1 - hidden) with
           the hidden mask from `masks.sample_hidden_masks`; at inference `batch.known` itself
           (references are given fully known: known = coverage).
    """
    keep = torch.as_tensor(keep, dtype=torch.float32, device=batch.known.device)
    if keep.shape != batch.known.shape:
        raise ValueError(
            f"keep must be (B, 1, H, W) = {tuple(batch.known.shape)} like batch.known, "
            f"got {tuple(keep.shape)}"
        )
    if bool((keep > batch.known).any()):
        raise ValueError(
            "keep marks pixels without ground truth (keep > known): "
            "pass keep = known * (1 - hidden)"
        )
    masked = fill_unknown(to_model_space(batch.albedo), keep)
    if batch.prior is not None:
        masked = torch.where((keep == 0) & (batch.prior_weight > 0),
                             to_model_space(batch.prior), masked)
    return Conditions(
        masked_albedo=masked,
        keep=keep,
        normals=batch.normals,
        positions=batch.positions,
        reference=to_model_space(batch.reference),
        features=batch.features,
    )
