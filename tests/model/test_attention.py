"""Batch multi-attention: patches mix in batch mode, not in the per-patch ablation, at any B."""

from __future__ import annotations

import pytest
import torch

from stages.model.attention import BatchMultiAttention, multi_attention
from stages.model.batch import make_conditions
from stages.model.unet import PatchUNet
from tests.model.synthetic import synthetic_batch, tiny_config


def _reference_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int):
    """Plain softmax(QK^T / sqrt(d)) V over one sequence (N, C), heads split on channels."""
    n, c = q.shape
    d = c // heads
    qh, kh, vh = (x.reshape(n, heads, d).transpose(0, 1) for x in (q, k, v))
    weights = torch.softmax(qh @ kh.transpose(1, 2) / d**0.5, dim=-1)
    return (weights @ vh).transpose(0, 1).reshape(n, c)


def test_whole_batch_attention_is_one_sequence_of_all_tokens():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 5, 8, generator=g, dtype=torch.float64) for _ in range(3))
    out = multi_attention(q, k, v, heads=2, group_size=0)
    expected = _reference_attention(q.reshape(15, 8), k.reshape(15, 8), v.reshape(15, 8), 2)
    torch.testing.assert_close(out, expected.reshape(3, 5, 8), atol=1e-12, rtol=0)


def test_groups_and_trailing_partial_group():
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(5, 4, 8, generator=g, dtype=torch.float64) for _ in range(3))
    out = multi_attention(q, k, v, heads=4, group_size=2)  # groups {0,1} {2,3} {4}
    for members in ([0, 1], [2, 3], [4]):
        n = 4 * len(members)
        expected = _reference_attention(
            q[members].reshape(n, 8), k[members].reshape(n, 8), v[members].reshape(n, 8), 4
        )
        torch.testing.assert_close(out[members], expected.reshape(len(members), 4, 8))


def test_per_patch_attention_is_attention_within_each_patch():
    g = torch.Generator().manual_seed(2)
    q, k, v = (torch.randn(3, 6, 4, generator=g, dtype=torch.float64) for _ in range(3))
    out = multi_attention(q, k, v, heads=1, group_size=1)
    for i in range(3):
        torch.testing.assert_close(out[i], _reference_attention(q[i], k[i], v[i], 1))


@pytest.mark.parametrize("batch_size", [2, 3, 8, 11])
def test_changing_one_patch_changes_the_others_only_in_batch_mode(batch_size):
    torch.manual_seed(0)
    batch_attention = BatchMultiAttention(16, heads=2, group_size=0)
    per_patch = BatchMultiAttention(16, heads=2, group_size=1)
    per_patch.load_state_dict(batch_attention.state_dict())
    g = torch.Generator().manual_seed(3)
    x = torch.randn(batch_size, 16, 4, 4, generator=g)
    changed = x.clone()
    changed[-1] += torch.randn(16, 4, 4, generator=g)
    with torch.no_grad():
        mixed = (batch_attention(changed) - batch_attention(x))[:-1].abs().max()
        alone = (per_patch(changed) - per_patch(x))[:-1].abs().max()
    assert mixed > 1e-3
    assert alone == 0


def test_unet_patches_influence_each_other_through_batch_attention_only():
    batch = synthetic_batch(count=4, size=16)
    conditions = make_conditions(batch, batch.known)
    other = synthetic_batch(count=4, size=16, seed=7)
    changed = make_conditions(
        type(batch)(
            albedo=torch.cat([batch.albedo[:3], other.albedo[3:]]),
            known=torch.cat([batch.known[:3], other.known[3:]]),
            coverage=torch.cat([batch.coverage[:3], other.coverage[3:]]),
            normals=torch.cat([batch.normals[:3], other.normals[3:]]),
            positions=torch.cat([batch.positions[:3], other.positions[3:]]),
            reference=batch.reference,
        ),
        torch.cat([batch.known[:3], other.known[3:]]),
    )
    z_t = torch.randn(4, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([10, 500, 900, 1000])
    for mode, mixes in (("batch", True), ("per_patch", False)):
        torch.manual_seed(0)
        model = PatchUNet(tiny_config(attention=mode)).eval()
        with torch.no_grad():
            before = model(z_t, t, model.encode_conditions(conditions))[:3]
            after = model(z_t, t, model.encode_conditions(changed))[:3]
        difference = float((after - before).abs().max())
        assert (difference > 1e-4) if mixes else (difference < 1e-6), (mode, difference)


def test_unet_runs_at_other_batch_sizes_and_patch_sizes():
    torch.manual_seed(0)
    model = PatchUNet(tiny_config()).eval()
    for count, size in ((1, 16), (6, 16), (3, 32)):
        batch = synthetic_batch(count=count, size=size)
        z_t = torch.zeros(count, 3, size, size)
        with torch.no_grad():
            v = model(z_t, torch.full((count,), 500), model.encode_conditions(
                make_conditions(batch, batch.known)
            ))  # fmt: skip
        assert v.shape == (count, 3, size, size)
        assert torch.isfinite(v).all()


def test_multi_attention_rejects_mismatched_inputs():
    q = torch.zeros(2, 4, 8)
    with pytest.raises(ValueError, match=r"q, k, v must all be \(B, N, C\), got \(2, 4, 8\), "):
        multi_attention(q, torch.zeros(2, 4, 6), q, heads=2)
    with pytest.raises(ValueError, match="channels must be divisible by heads=3, got C=8"):
        multi_attention(q, q, q, heads=3)
