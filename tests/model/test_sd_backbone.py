"""SD 2.1 unCLIP backend with a tiny randomly initialised diffusers UNet and VAE (no weights)."""

from __future__ import annotations

import copy

import pytest
import torch

from stages.model.batch import make_conditions
from stages.model.checkpoint import latest_checkpoint, restore_checkpoint, save_checkpoint
from stages.model.config import ModelConfig
from stages.model.ema import EMA
from stages.model.objective import make_objective
from stages.model.sampler import sample
from stages.model.training import (
    TrainSettings,
    build_model,
    make_optimizer,
    step_generator,
    training_step,
)
from tests.model.synthetic import synthetic_batch

diffusers = pytest.importorskip("diffusers")
from stages.model.sd_backbone import SDBackbone  # noqa: E402


def _tiny_unet(class_embed_type: str | None = "projection"):
    torch.manual_seed(0)
    return diffusers.UNet2DConditionModel(
        sample_size=8, in_channels=4, out_channels=4, layers_per_block=1,
        block_out_channels=(16, 32), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=16,
        attention_head_dim=4, norm_num_groups=8, class_embed_type=class_embed_type,
        projection_class_embeddings_input_dim=32,
    )  # fmt: skip


def _tiny_vae():
    torch.manual_seed(1)
    return diffusers.AutoencoderKL(
        in_channels=3, out_channels=3, block_out_channels=(8, 16),
        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
        latent_channels=4, norm_num_groups=8, sample_size=16,
    )  # fmt: skip


def _config(**overrides):
    return ModelConfig(**{"backbone": "sd", "sd_path": "unused", "reference_size": 16, **overrides})


def test_zero_initialised_channels_leave_the_output_of_the_unmodified_unet():
    unet = _tiny_unet()
    original = copy.deepcopy(unet)
    model = SDBackbone(unet, _tiny_vae(), _config(attention="per_patch"))
    assert model.unet.conv_in.in_channels == 4 + 4 + 1 + 4 + 4
    assert model.latent_scale == 2 and model.latent_channels == 4
    batch = synthetic_batch(3, 16)
    encoded = model.encode_conditions(make_conditions(batch, batch.known))
    assert encoded.channels.shape == (3, 13, 8, 8)
    z_t = torch.randn(3, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([1, 500, 1000])
    with torch.no_grad():
        v = model(z_t, t, encoded)
        labels = model.class_labels(encoded.reference).expand(3, -1)
        expected = original(
            z_t, t - 1, encoder_hidden_states=torch.zeros(3, 1, 16), class_labels=labels
        ).sample
    torch.testing.assert_close(v, expected, atol=1e-6, rtol=0)
    # the keep mask was min-pooled to latent size
    torch.testing.assert_close(encoded.channels[:, 4:5], -torch.nn.functional.max_pool2d(
        -batch.known, 2
    ))  # fmt: skip


def test_batch_attention_mixes_patches_and_the_ablation_does_not():
    batch = synthetic_batch(4, 16)
    g = torch.Generator().manual_seed(2)
    z_t = torch.randn(4, 4, 8, 8, generator=g)
    changed = z_t.clone()
    changed[3] = torch.randn(4, 8, 8, generator=g)
    t = torch.full((4,), 300)
    for mode, mixes in (("batch", True), ("per_patch", False)):
        model = SDBackbone(_tiny_unet(), _tiny_vae(), _config(attention=mode))
        encoded = model.encode_conditions(make_conditions(batch, batch.known))
        with torch.no_grad():
            difference = float(
                (model(changed, t, encoded) - model(z_t, t, encoded))[:3].abs().max()
            )
        assert (difference > 1e-5) if mixes else (difference < 1e-6), (mode, difference)


def test_sd_backbone_trains_samples_and_checkpoints_without_its_frozen_parts(tmp_path):
    model = SDBackbone(_tiny_unet(), _tiny_vae(), _config())
    settings = TrainSettings(lr=1e-3, image_loss_max_t=1001)  # image loss through the decoder
    optimizer, ema = make_optimizer(model, settings), EMA(model)
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    assert not any(id(p) in trainable for p in model.vae.parameters())
    assert not any(name.startswith("vae.") for name in ema.shadow)
    objective = make_objective("diffusion")
    batch = synthetic_batch(2, 16)
    before = model.unet.conv_in.weight.detach().clone()
    logs = training_step(model, optimizer, ema, batch, objective, step_generator(0, 0), settings)
    assert logs["image_patches"] == 2 and logs["image_loss"] > 0
    # the new condition channels of conv_in learn
    assert float((model.unet.conv_in.weight.detach() - before)[:, 4:].abs().max()) > 0
    save_checkpoint(
        tmp_path, model=model, ema=ema, optimizer=optimizer, config=model.config, step=1, seed=0
    )
    from safetensors import safe_open

    path = latest_checkpoint(tmp_path)
    with safe_open(str(path.with_suffix(".safetensors")), "pt") as f:
        assert not any(k.startswith("model.vae.") for k in f.keys())  # noqa: SIM118
    fresh = SDBackbone(_tiny_unet(), _tiny_vae(), _config())
    restore_checkpoint(path, model=fresh, ema=EMA(fresh), optimizer=make_optimizer(fresh, settings))
    torch.testing.assert_close(fresh.unet.conv_in.weight, model.unet.conv_in.weight)

    conditions = make_conditions(batch, batch.known)
    targets = torch.tensor([True, False])
    result = sample(
        model, conditions, objective, torch.Generator().manual_seed(0), steps=2, targets=targets
    )
    assert result.albedo.shape == (1, 3, 16, 16) and result.z0.shape == (1, 4, 8, 8)


def test_from_local_loads_saved_components_and_explains_a_missing_folder(tmp_path):
    _tiny_unet().save_pretrained(tmp_path / "unet")
    _tiny_vae().save_pretrained(tmp_path / "vae")
    model = build_model(_config(sd_path=str(tmp_path)))
    assert isinstance(model, SDBackbone)
    assert model.unet.conv_in.in_channels == 17
    with pytest.raises(FileNotFoundError, match=r"unet not found: sd_path must be a local"):
        build_model(_config(sd_path=str(tmp_path / "absent")))
    with pytest.raises(ValueError, match="needs an unCLIP UNet"):
        SDBackbone(_tiny_unet(class_embed_type=None), _tiny_vae(), _config())
