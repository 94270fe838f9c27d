"""An oracle `Denoiser`: it predicts, for every target patch it was shown, the exact v of that
patch's true albedo render, so fill and completion must reproduce the true texture wherever
their cameras, batching, back-projection and blending are right.

Patches are recognised by their normal render (bit for bit): `register` renders the given
cameras' patches from the true texture, and the pipeline under test renders the same cameras
again, from the same mesh, with the same functions.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import torch

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster
from stages.model.batch import Conditions
from stages.model.config import ModelConfig
from stages.model.denoiser import EncodedConditions
from stages.model.schedule import NoiseSchedule


class OracleDenoiser:
    """Implements the `stages.model.denoiser.Denoiser` protocol in pixel space."""

    latent_channels = 3
    latent_scale = 1

    def __init__(self, schedule: NoiseSchedule) -> None:
        self.schedule = schedule
        self.config = ModelConfig(
            patch_size=16,
            channels=(16, 32),
            attention_resolutions=(8,),
            heads=2,
            embed_dim=32,
            reference_size=16,
        )
        self.truth: dict[bytes, torch.Tensor] = {}
        self.calls = 0

    def register(
        self, mesh: Mesh, caster: RayCaster, cameras: Sequence[Camera], texture: np.ndarray
    ) -> None:
        """Remember the true renders of `texture` seen from `cameras`."""
        patches = render_patches(mesh, caster, cameras, texture)
        for normals, albedo in zip(patches.normals, patches.albedo, strict=True):
            key = _key(torch.from_numpy(np.ascontiguousarray(normals.transpose(2, 0, 1))))
            self.truth[key] = 2.0 * torch.from_numpy(albedo.transpose(2, 0, 1).copy()) - 1.0

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        return EncodedConditions(channels=conditions.normals, reference=conditions.reference)

    def __call__(
        self, z_t: torch.Tensor, t: torch.Tensor, conditions: EncodedConditions
    ) -> torch.Tensor:
        self.calls += 1
        v = torch.zeros_like(z_t)
        ab = self.schedule.alpha_bars[t.cpu()].to(z_t.dtype)
        for b in range(len(z_t)):
            if int(t[b]) <= 1:  # a clean reference: its output is discarded
                continue
            x0 = self.truth[_key(conditions.channels[b])]
            a, s = ab[b].sqrt(), (1.0 - ab[b]).sqrt()
            v[b] = (a * z_t[b] - x0) / s  # so that x0_from_v(z_t, v, t) = x0 exactly
        return v


def _key(normals: torch.Tensor) -> bytes:
    return hashlib.sha1(normals.contiguous().numpy().tobytes()).digest()
