"""Masked losses ignore unknown pixels; min-pooling; VGG16 / LPIPS from local safetensors."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from stages.model.losses import (
    gradient_loss,
    masked_mse,
    masked_ssim,
    min_pool,
    structural_loss,
)
from stages.model.lpips import LPIPS
from stages.model.training import make_image_loss
from stages.model.vgg import LPIPS_TAP_CHANNELS, VGG16Features, load_vgg16_features


def _half_mask(b: int, size: int) -> torch.Tensor:
    mask = torch.zeros(b, 1, size, size)
    mask[..., : size // 2] = 1.0
    return mask


def test_min_pool_marks_a_block_unknown_if_any_pixel_is():
    mask = torch.ones(1, 1, 8, 8)
    mask[0, 0, 5, 2] = 0.0
    pooled = min_pool(mask, 4)
    assert pooled.shape == (1, 1, 2, 2)
    assert pooled.flatten().tolist() == [1.0, 1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="multiple of the pooling factor 3"):
        min_pool(mask, 3)


def test_masked_mse_value_and_ignores_unknown_pixels():
    g = torch.Generator().manual_seed(0)
    target = torch.randn(2, 3, 8, 8, generator=g)
    pred = target.clone()
    mask = _half_mask(2, 8)
    pred[..., :4] += 0.5  # error 0.5 on every known element
    assert float(masked_mse(pred, target, mask)) == pytest.approx(0.25, rel=1e-6)
    scrambled = pred.clone()
    scrambled[..., 4:] = torch.randn(2, 3, 8, 4, generator=g) * 100  # unknown pixels
    assert float(masked_mse(scrambled, target, mask)) == pytest.approx(0.25, rel=1e-6)
    assert float(masked_mse(pred, target, torch.zeros_like(mask))) == 0.0


def test_masked_mse_min_pools_a_pixel_mask_to_latent_size():
    target = torch.zeros(1, 4, 2, 2)
    pred = torch.ones(1, 4, 2, 2)
    mask = torch.ones(1, 1, 16, 16)
    mask[0, 0, 0, 0] = 0.0  # one unknown pixel removes the whole top-left latent
    pred[..., 0, 0] = 1000.0
    assert float(masked_mse(pred, target, mask)) == pytest.approx(1.0)


def test_structural_loss_ignores_unknown_pixels_and_grows_with_error():
    g = torch.Generator().manual_seed(1)
    target = torch.rand(2, 3, 32, 32, generator=g)
    mask = _half_mask(2, 32)
    assert float(structural_loss(target, target, mask)) == pytest.approx(0.0, abs=1e-6)
    assert float(masked_ssim(target, target, mask)) == pytest.approx(1.0, abs=1e-6)
    noise = torch.randn(2, 3, 32, 32, generator=g)
    losses = [float(structural_loss(target + s * noise, target, mask)) for s in (0.02, 0.1, 0.3)]
    assert losses[0] < losses[1] < losses[2]
    garbage = target + 0.1 * noise
    changed = garbage.clone()
    changed[..., 16:] = torch.rand(2, 3, 32, 16, generator=g)
    assert float(structural_loss(changed, target, mask)) == pytest.approx(
        float(structural_loss(garbage, target, mask)), abs=1e-6
    )
    assert float(gradient_loss(changed, target, mask)) == pytest.approx(
        float(gradient_loss(garbage, target, mask)), abs=1e-7
    )


def test_vgg16_layout_matches_torchvision_names(tmp_path):
    model = VGG16Features()
    names = [k for k in model.state_dict() if k.endswith("weight")]
    assert names[:3] == ["0.weight", "2.weight", "5.weight"] and names[-1] == "28.weight"
    assert len(names) == 13
    path = tmp_path / "vgg16.safetensors"
    save_file({f"features.{k}": v for k, v in model.state_dict().items()}, str(path))
    loaded = load_vgg16_features(path)
    x = torch.rand(1, 3, 32, 32)
    taps = loaded.taps(x)
    assert [t.shape[1] for t in taps] == list(LPIPS_TAP_CHANNELS)
    assert [t.shape[-1] for t in taps] == [32, 16, 8, 4, 2]
    torch.testing.assert_close(taps[-1], model.taps(x)[-1])
    with pytest.raises(FileNotFoundError, match="no VGG16 weights at"):
        load_vgg16_features(tmp_path / "missing.safetensors")


def test_lpips_with_random_weights_from_safetensors(tmp_path):
    torch.manual_seed(0)
    random = LPIPS()
    for k in range(5):
        head = getattr(random, f"lin{k}").model[1]
        head.weight.data = head.weight.data.abs()  # LPIPS heads are non-negative
    path = tmp_path / "lpips_vgg.safetensors"
    save_file(random.state_dict(), str(path))
    lpips = make_image_loss(path)
    assert isinstance(lpips, LPIPS)
    assert make_image_loss(None) is structural_loss
    with pytest.raises(FileNotFoundError, match="no LPIPS weights at"):
        make_image_loss(tmp_path / "absent.safetensors")
    assert "lin0.model.1.weight" in random.state_dict()
    g = torch.Generator().manual_seed(2)
    a = torch.rand(2, 3, 32, 32, generator=g)
    b = (a + 0.2 * torch.randn(2, 3, 32, 32, generator=g)).clamp(0, 1)
    mask = _half_mask(2, 32)
    assert float(lpips(a, a, mask)) == pytest.approx(0.0, abs=1e-7)
    distance = float(lpips(b, a, mask))
    assert distance > 0
    changed = b.clone()
    changed[..., 16:] = torch.rand(2, 3, 32, 16, generator=g)
    assert float(lpips(changed, a, mask)) == pytest.approx(distance, rel=1e-5)
    # gradients reach the prediction, not the frozen network
    pred = b.clone().requires_grad_(True)
    lpips(pred, a, mask).backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0
    assert all(p.grad is None for p in lpips.parameters())
    incomplete = {k: v for k, v in random.state_dict().items() if not k.startswith("lin4")}
    save_file(incomplete, str(tmp_path / "incomplete.safetensors"))
    with pytest.raises(ValueError, match=r"lacks 1 LPIPS keys, e.g. 'lin4.model.1.weight'"):
        LPIPS.from_safetensors(tmp_path / "incomplete.safetensors")
