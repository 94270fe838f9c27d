"""ModelConfig round trips and checks; PatchBatch validation; conditions and hole filling."""

from __future__ import annotations

import json

import pytest
import torch

from stages.model.batch import PatchBatch, clean_target, fill_unknown, make_conditions
from stages.model.config import ModelConfig
from tests.model.synthetic import synthetic_batch


def test_config_round_trips_through_json():
    config = ModelConfig(channels=(16, 32, 64), attention="per_patch", geometry=False)
    again = ModelConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config
    assert again.channels == (16, 32, 64)


def test_default_config_layout():
    config = ModelConfig()
    assert config.attention_levels == (2, 3)  # 16^2 and 8^2 at 64^2 patches
    assert config.condition_channels == (
        ("masked_albedo", 3), ("keep", 1), ("normals", 3), ("positions", 3),
    )  # fmt: skip
    assert ModelConfig(geometry=False).condition_channels == (("masked_albedo", 3), ("keep", 1))
    assert ModelConfig(attention="per_patch").attention_group_size == 1
    assert ModelConfig(attention_group=4).attention_group_size == 4


def test_config_errors_say_what_to_do():
    with pytest.raises(ValueError, match=r"unknown ModelConfig keys \['widths'\]"):
        ModelConfig.from_dict({"widths": [1]})
    with pytest.raises(ValueError, match=r"divisible by norm_groups=8, got \[12\]"):
        ModelConfig(channels=(12, 32))
    with pytest.raises(ValueError, match="backbone 'sd' needs sd_path"):
        ModelConfig(backbone="sd")
    with pytest.raises(ValueError, match=r"patch_size must be divisible by 2\^\(levels - 1\) = 8"):
        ModelConfig(patch_size=20)
    with pytest.raises(ValueError, match="attention must be one of"):
        ModelConfig(attention="global")
    with pytest.raises(ValueError, match=r"attention levels must be divisible by heads=5"):
        ModelConfig(heads=5)


def test_patch_batch_checks_shapes():
    batch = synthetic_batch(2, 16)
    with pytest.raises(ValueError, match=r"known must be \(B, 1, H, W\) = \(2, 1, 16, 16\)"):
        PatchBatch(
            albedo=batch.albedo, known=batch.known[:, :, :8], coverage=batch.coverage,
            normals=batch.normals, positions=batch.positions, reference=batch.reference,
        )  # fmt: skip
    with pytest.raises(ValueError, match="patches must be square, got H x W = 16 x 8"):
        PatchBatch(**{k: v[..., :8] if k != "reference" and v is not None else v
                      for k, v in batch.__dict__.items()})
    with pytest.raises(ValueError, match=r"reference must be one \(3, h, w\) view"):
        PatchBatch(
            albedo=batch.albedo, known=batch.known, coverage=batch.coverage,
            normals=batch.normals, positions=batch.positions, reference=batch.albedo,
        )  # fmt: skip
    assert PatchBatch(**{**batch.__dict__, "albedo": batch.albedo.double()}).albedo.dtype == (
        torch.float32
    )


def test_fill_unknown_uses_the_mean_known_colour():
    x = torch.zeros(2, 3, 2, 2)
    x[0, :, 0, 0], x[0, :, 0, 1] = 1.0, 3.0
    mask = torch.zeros(2, 1, 2, 2)
    mask[0, :, 0, :2] = 1.0  # patch 0 knows two pixels, patch 1 none
    filled = fill_unknown(x, mask)
    assert torch.equal(filled[0, :, 0, 0], torch.ones(3))  # known pixels kept
    assert torch.equal(filled[0, :, 1, 1], torch.full((3,), 2.0))  # patch mean
    assert torch.equal(filled[1], torch.full((3, 2, 2), 2.0))  # batch mean for an empty patch
    assert torch.equal(fill_unknown(x, torch.zeros_like(mask)), torch.zeros_like(x))


def test_conditions_never_show_hidden_or_unknown_albedo():
    batch = synthetic_batch(3, 16)
    keep = batch.known.clone()
    keep[:, :, :8] = 0
    noisy = PatchBatch(**{**batch.__dict__, "albedo": torch.where(keep > 0, batch.albedo, 0.77)})
    a, b = make_conditions(batch, keep), make_conditions(noisy, keep)
    assert torch.equal(a.masked_albedo, b.masked_albedo)
    assert a.masked_albedo.min() >= -1 and a.masked_albedo.max() <= 1
    # the target only depends on known pixels too
    unknown = PatchBatch(
        **{**batch.__dict__, "albedo": torch.where(batch.known > 0, batch.albedo, 5.0)}
    )
    assert torch.equal(clean_target(batch), clean_target(unknown))
    with pytest.raises(ValueError, match=r"keep marks pixels without ground truth"):
        make_conditions(batch, batch.coverage)
