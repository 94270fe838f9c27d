"""The geometry retrieval layer reads colours out of the batch's kept cells: convex combinations
of them (so it follows any palette), by geometry, within attention groups."""

from __future__ import annotations

import torch

from stages.model.batch import make_conditions
from stages.model.retrieval import CellRetrieval as GeometryRetrieval
from stages.model.retrieval import PatchRetrieval
from stages.model.unet import PatchUNet
from tests.model.synthetic import synthetic_batch, tiny_config


def _channels(batch, keep, geometry=True):
    model = PatchUNet(tiny_config(geometry=geometry))
    return model.encode_conditions(make_conditions(batch, keep)).channels


def test_output_layout_and_a_one_colour_batch_comes_back_as_that_colour():
    torch.manual_seed(0)
    layer = GeometryRetrieval(tiny_config())
    batch = synthetic_batch(4, 16)
    full = batch.__class__(**{**batch.__dict__, "albedo": torch.full_like(batch.albedo, 0.25)})
    out = layer(_channels(full, full.known))
    assert out.shape == (4, 3 * 4 + 1, 16, 16)
    torch.testing.assert_close(out[:, :12], torch.full_like(out[:, :12], -0.5))  # 2 x 0.25 - 1
    assert torch.equal(out[:, 12], torch.ones_like(out[:, 12]))


def test_retrieved_colours_follow_an_affine_recolouring_of_the_batch():
    torch.manual_seed(0)
    layer = GeometryRetrieval(tiny_config())
    batch = synthetic_batch(4, 16)
    keep = batch.known
    channels = _channels(batch, keep)
    recoloured = channels.clone()
    gain, offset = torch.tensor([0.5, -0.3, 0.8]), torch.tensor([0.2, 0.1, -0.4])
    recoloured[:, :3] = channels[:, :3] * gain[:, None, None] + offset[:, None, None]
    a, b = layer(channels), layer(recoloured)
    expected = a[:, :12].reshape(4, 4, 3, 16, 16) * gain[:, None, None] + offset[:, None, None]
    torch.testing.assert_close(b[:, :12].reshape(4, 4, 3, 16, 16), expected, atol=1e-5, rtol=0)


def test_per_patch_retrieval_sees_only_its_own_patch():
    torch.manual_seed(0)
    batch = synthetic_batch(3, 16)
    keep = batch.known.clone()
    keep[0] = 0  # patch 0 keeps nothing
    joint = GeometryRetrieval(tiny_config())
    alone = GeometryRetrieval(tiny_config(attention="per_patch"))
    alone.load_state_dict(joint.state_dict())
    channels = _channels(batch, keep)
    out_joint, out_alone = joint(channels).detach(), alone(channels).detach()
    assert float(out_joint[0, 12].min()) == 1.0 and float(out_joint[0, :12].abs().max()) > 0
    assert float(out_alone[0].abs().max()) == 0.0  # no support, no colour
    assert float(out_alone[1:, 12].min()) == 1.0


def test_without_geometry_every_head_returns_the_mean_kept_colour():
    torch.manual_seed(0)
    layer = GeometryRetrieval(tiny_config(geometry=False))
    assert layer.encoder is None
    batch = synthetic_batch(2, 16)
    full = batch.__class__(**{**batch.__dict__, "known": batch.coverage})
    channels = _channels(full, full.coverage, geometry=False)
    out = layer(channels)
    # the mean colour of the fully kept cells, the same for every cell and head
    pool = torch.nn.functional.adaptive_avg_pool2d
    cells = pool(channels[:, 3:4], layer.size) >= 0.999
    colour = pool(channels[:, :3], layer.size).permute(0, 2, 3, 1)[cells[:, 0]].mean(0)
    torch.testing.assert_close(out[:, :3].mean((2, 3)), colour.expand(2, 3), atol=1e-5, rtol=0)
    assert float(out[:, :12].detach().std((0, 2, 3)).max()) < 1e-5


def _turned(batch, index: int, turns: int):
    """Patch `index` of the batch turned by quarter turns, as (albedo, known, normals)."""
    n = torch.rot90(batch.normals[index], turns, dims=(1, 2))
    for _ in range(turns):
        n = torch.stack([-n[1], n[0], n[2]])
    return (torch.rot90(batch.albedo[index], turns, dims=(1, 2)),
            torch.rot90(batch.known[index], turns, dims=(1, 2)), n)


def test_patch_retrieval_finds_a_turned_copy_of_a_hidden_patch():
    torch.manual_seed(0)
    layer = PatchRetrieval(tiny_config())
    with torch.no_grad():
        layer.log_scale.fill_(14.0)  # sharp: the nearest candidate takes the weight
    batch = synthetic_batch(3, 16, seed=4)
    full = batch.__class__(**{**batch.__dict__, "known": batch.coverage})
    albedo, known, normals = _turned(full, 0, 1)
    fields = {k: getattr(full, k).clone() for k in ("albedo", "known", "coverage", "normals",
                                                     "positions")}
    fields["albedo"][1], fields["known"][1], fields["normals"][1] = albedo, known, normals
    fields["coverage"][1] = known
    copy = full.__class__(**fields, reference=full.reference)
    keep = copy.known.clone()
    keep[0] = 0  # patch 0 is hidden; patch 1 is patch 0 turned a quarter
    out = layer(_channels(copy, keep)).detach()
    assert out.shape == (3, 4, 16, 16)
    seen = copy.coverage[0, 0] > 0
    truth = 2 * copy.albedo[0] - 1
    assert float((out[0, :3] - truth)[:, seen].abs().max()) < 1e-3
    assert float(out[0, 3][seen].min()) > 0.99


def test_patch_retrieval_ablations():
    batch = synthetic_batch(3, 16)
    torch.manual_seed(0)
    alone = PatchRetrieval(tiny_config(attention="per_patch"))
    assert float(alone(_channels(batch, batch.known)).detach().abs().max()) == 0.0
    blind = PatchRetrieval(tiny_config(geometry=False))
    channels = _channels(batch, batch.known, geometry=False)
    assert channels.shape[1] == 4  # masked albedo and keep only
    out = blind(channels).detach()
    # without geometry every other patch and turn weighs the same: patch 0 gets the others'
    # kept colour averaged over turns
    values = torch.stack([torch.rot90(channels[1:, :3] * channels[1:, 3:4], r, dims=(2, 3))
                          for r in range(4)])
    kept = torch.stack([torch.rot90(channels[1:, 3:4], r, dims=(2, 3)) for r in range(4)])
    expected = values.sum((0, 1)) / kept.sum((0, 1)).clamp(min=1e-6)
    torch.testing.assert_close(out[0, :3], expected, atol=1e-5, rtol=0)


def test_the_unet_runs_with_every_ablation_setting():
    batch = synthetic_batch(4, 16)
    for settings in ({}, {"geometry": False}, {"attention": "per_patch"},
                     {"retrieval_heads": 0, "patch_retrieval": False}):
        torch.manual_seed(0)
        model = PatchUNet(tiny_config(**settings))
        encoded = model.encode_conditions(make_conditions(batch, batch.known))
        out = model(torch.zeros(4, 3, 16, 16), torch.full((4,), 500.0), encoded)
        assert out.shape == (4, 3, 16, 16) and bool(torch.isfinite(out).all()), settings
