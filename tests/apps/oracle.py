"""An oracle `Denoiser`: it predicts, for every target patch it was shown, the objective's exact
target for that patch's true albedo render, so fill and completion must reproduce the true
texture wherever their cameras, batching, back-projection and blending are right.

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
from stages.model.objective import NETWORK_TIME_SCALE, Objective


class OracleDenoiser:
    """Implements the `stages.model.denoiser.Denoiser` protocol in pixel space."""

    latent_channels = 3
    latent_scale = 1

    def __init__(self, objective: Objective) -> None:
        self.objective = objective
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
        self, z_t: torch.Tensor, time: torch.Tensor, conditions: EncodedConditions
    ) -> torch.Tensor:
        self.calls += 1
        out = torch.zeros_like(z_t)
        t = time.double().cpu() / NETWORK_TIME_SCALE
        for b in range(len(z_t)):
            if float(t[b]) <= self.objective.clean_time:  # a reference: output discarded
                continue
            x0 = self.truth[_key(conditions.channels[b])]
            eps = self.objective.with_x0(z_t[b : b + 1], x0[None], float(t[b])).eps
            out[b] = self.objective.loss_target(x0[None], eps, float(t[b]))[0]
        return out


def _key(normals: torch.Tensor) -> bytes:
    return hashlib.sha1(normals.contiguous().numpy().tobytes()).digest()
