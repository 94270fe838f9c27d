"""Training: overfitting, exact resume from a checkpoint, EMA warm-up, losses on known pixels."""

from __future__ import annotations

import json

import pytest
import torch

from stages.model.augment import ColourAugment
from stages.model.batch import PatchBatch
from stages.model.checkpoint import (
    latest_checkpoint,
    read_checkpoint,
    restore_checkpoint,
    save_checkpoint,
)
from stages.model.ema import EMA
from stages.model.objective import OBJECTIVES, make_objective
from stages.model.training import (
    TrainSettings,
    build_model,
    compute_losses,
    make_optimizer,
    preview,
    step_generator,
    training_step,
    validate,
)
from tests.model.synthetic import synthetic_batch, tiny_config

OBJECTIVE = make_objective("diffusion")


def _fresh(config, settings, seed=0):
    torch.manual_seed(seed)
    model = build_model(config)
    return model, make_optimizer(model, settings), EMA(model, settings.ema_decay)


def _run(model, optimizer, ema, settings, steps, seed=0):
    """The stage's loop: the batch and everything random at a step come from its generator."""
    for step in steps:
        g = step_generator(seed, step)
        batch = synthetic_batch(4, 16, seed=int(torch.randint(0, 3, (), generator=g)))
        training_step(model, optimizer, ema, batch, OBJECTIVE, g, settings)


def test_step_generator_depends_on_seed_and_step_only():
    a = torch.rand(3, generator=step_generator(7, 10))
    assert torch.equal(a, torch.rand(3, generator=step_generator(7, 10)))
    assert not torch.equal(a, torch.rand(3, generator=step_generator(7, 11)))
    assert not torch.equal(a, torch.rand(3, generator=step_generator(8, 10)))


@pytest.mark.parametrize("name", OBJECTIVES)
def test_overfitting_a_fixed_batch_halves_the_loss(name):
    objective = make_objective(name)
    settings = TrainSettings(lr=3e-3, colour=ColourAugment(probability=0.0))
    model, optimizer, ema = _fresh(tiny_config(), settings)
    batch = synthetic_batch(4, 16)
    before = validate(model, [batch] * 4, objective, settings)["target_loss"]
    for step in range(60):
        training_step(model, optimizer, ema, batch, objective, step_generator(0, step), settings)
    after = validate(model, [batch] * 4, objective, settings)["target_loss"]
    assert after < 0.5 * before, (before, after)
    with ema.applied(model):
        assert validate(model, [batch] * 4, objective, settings)["target_loss"] < 0.6 * before


def test_resume_from_checkpoint_equals_uninterrupted_training(tmp_path):
    config, settings, seed = tiny_config(), TrainSettings(lr=1e-3), 11
    straight = _fresh(config, settings)
    _run(*straight, settings, range(6), seed)

    first = _fresh(config, settings)
    _run(*first, settings, range(3), seed)
    model, optimizer, ema = first
    save_checkpoint(
        tmp_path, model=model, ema=ema, optimizer=optimizer, config=config, step=3, seed=seed,
        extra={"history": [[1, 0.5]]},
    )  # fmt: skip
    del first, model, optimizer, ema  # the run is killed

    path = latest_checkpoint(tmp_path)
    info = read_checkpoint(path)
    assert (info.step, info.seed, info.config, info.extra) == (
        3,
        seed,
        config,
        {"history": [[1, 0.5]]},
    )
    resumed = _fresh(info.config, settings, seed=123)  # different init: everything comes from disk
    restore_checkpoint(path, model=resumed[0], ema=resumed[2], optimizer=resumed[1])
    _run(*resumed, settings, range(info.step, 6), seed)

    resumed_state = resumed[0].state_dict()
    for name, a in straight[0].state_dict().items():
        torch.testing.assert_close(a, resumed_state[name], atol=1e-6, rtol=0, msg=name)
    for name, a in straight[2].shadow.items():
        torch.testing.assert_close(a, resumed[2].shadow[name], atol=1e-6, rtol=0, msg=name)
    assert resumed[2].num_updates == straight[2].num_updates == 6


def test_checkpoint_files_and_pruning(tmp_path):
    config, settings = tiny_config(), TrainSettings()
    model, optimizer, ema = _fresh(config, settings)
    _run(model, optimizer, ema, settings, range(1))
    for step in (1, 2):
        save_checkpoint(
            tmp_path, model=model, ema=ema, optimizer=optimizer, config=config, step=step, seed=0
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "step-000000002.json", "step-000000002.safetensors",
    ]  # fmt: skip
    meta = json.loads((tmp_path / "step-000000002.json").read_text())
    assert meta["config"]["channels"] == [16, 32]
    assert {"python", "torch", "safetensors"} <= set(meta["versions"])
    # an orphan tensor file (killed before its JSON was written) is not a checkpoint
    (tmp_path / "step-000000009.safetensors").write_bytes(b"partial")
    assert latest_checkpoint(tmp_path).name == "step-000000002.json"
    save_checkpoint(
        tmp_path, model=model, ema=ema, optimizer=optimizer, config=config, step=3, seed=0, keep=2
    )
    assert len(list(tmp_path.iterdir())) == 4  # steps 2 and 3; the orphan is gone
    assert latest_checkpoint(tmp_path / "absent") is None
    other = build_model(tiny_config(channels=(16, 48)))
    with pytest.raises(ValueError, match="does not fit the model"):
        restore_checkpoint(
            latest_checkpoint(tmp_path), model=other, ema=EMA(other), optimizer=make_optimizer(
                other, settings
            ),
        )  # fmt: skip


def test_ema_warm_up_moves_the_average_off_the_initial_weights():
    settings = TrainSettings(lr=1e-3)
    model, optimizer, ema = _fresh(tiny_config(), settings)
    initial = {n: p.detach().clone() for n, p in model.named_parameters()}
    _run(model, optimizer, ema, settings, range(12))

    def distance(weights):
        return sum(float((weights[n].detach() - initial[n]).norm() ** 2) for n in initial) ** 0.5

    raw = distance(dict(model.named_parameters()))
    averaged = distance(ema.shadow)
    assert averaged > 0.4 * raw  # a plain 0.999 average would sit at ~1% of the way
    assert ema.current_decay() == pytest.approx(13 / 22)
    with ema.applied(model):
        assert distance(dict(model.named_parameters())) == pytest.approx(averaged, rel=1e-6)
    assert distance(dict(model.named_parameters())) == pytest.approx(raw, rel=1e-6)


def test_losses_ignore_albedo_where_there_is_no_ground_truth():
    settings = TrainSettings(image_loss_max_t=1001)  # every patch also gets the image loss
    torch.manual_seed(0)
    model = build_model(tiny_config())
    batch = synthetic_batch(4, 16)
    scrambled = PatchBatch(
        **{**batch.__dict__, "albedo": torch.where(batch.known > 0, batch.albedo, torch.rand(1))}
    )
    a = compute_losses(model, batch, OBJECTIVE, step_generator(0, 0), settings)
    b = compute_losses(model, scrambled, OBJECTIVE, step_generator(0, 0), settings)
    assert a.image_patches == 4
    assert float(a.image_loss.detach()) > 0
    assert float(a.total.detach()) == pytest.approx(float(b.total.detach()), abs=1e-6)


def test_validate_is_repeatable_and_bf16_trains():
    settings = TrainSettings(precision="bf16")
    model, optimizer, ema = _fresh(tiny_config(), settings)
    batches = [synthetic_batch(4, 16, seed=s) for s in range(2)]
    first = validate(model, batches, OBJECTIVE, settings)
    assert first == validate(model, batches, OBJECTIVE, settings)
    assert first["batches"] == 2
    logs = training_step(
        model, optimizer, ema, batches[0], OBJECTIVE, step_generator(0, 0), settings
    )
    assert set(logs) == {"loss", "target_loss", "image_loss", "image_patches", "grad_norm"}
    assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    with pytest.raises(ValueError, match="validate got no batches"):
        validate(model, [], OBJECTIVE, settings)


def test_preview_rows():
    settings = TrainSettings()
    model, _, _ = _fresh(tiny_config(), settings)
    rows = preview(
        model, synthetic_batch(3, 16), OBJECTIVE, step_generator(0, 0), settings, steps=2
    )
    for row in rows:
        assert row.shape == (3, 3, 16, 16)
        assert float(row.min()) >= 0 and float(row.max()) <= 1
