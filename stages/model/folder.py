"""The `train.model` artifact: a trained denoiser and its objective (this module's file I/O).

A folder with two files:
    model.safetensors  the weights to sample with (the EMA weights), under the backbone's own
                       state-dict names; frozen parameters (SD's VAE and image encoder) are left
                       out and come from the backbone's local source
    config.json        {"format": "gloss.model", "version": 2,
                        "model": ModelConfig.to_dict(),
                        "objective": Objective.to_dict() ({"name": "diffusion" | "flow" |
                                     "posterior_flow", ...its settings}),
                        "training": {...} free-form training info (steps, seed, losses)}
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective

FORMAT = "gloss.model"
VERSION = 2


def save_denoiser(
    folder: str | os.PathLike,
    model: nn.Module,
    objective: Objective,
    *,
    training: dict[str, Any] | None = None,
) -> None:
    """Write `model` (a backbone from `stages.model.training.build_model`, with the weights to
    sample with already in place, e.g. inside `ema.applied(model)`) and the objective it was
    trained with."""
    from safetensors.torch import save_file

    from stages.io.artifacts import write_json
    from stages.io.atomic import atomic_path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frozen = {name for name, p in model.named_parameters() if not p.requires_grad}
    tensors = {
        k: v.detach().cpu().contiguous() for k, v in model.state_dict().items() if k not in frozen
    }
    with atomic_path(folder / "model.safetensors") as tmp:
        save_file(tensors, str(tmp))
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "model": model.config.to_dict(),
        "objective": objective.to_dict(),
        "training": training or {},
    }
    write_json(folder / "config.json", meta)


def load_denoiser(folder: str | os.PathLike, device: str = "cpu") -> Denoiser:
    """The denoiser of a model folder, in eval mode on `device`."""
    from safetensors.torch import load_file

    from stages.model.config import ModelConfig
    from stages.model.training import build_model

    folder = Path(folder)
    meta = _read_config(folder)
    weights_path = folder / "model.safetensors"
    if not weights_path.is_file():
        raise FileNotFoundError(f"{folder} has no model.safetensors: re-run the train stage")
    model = build_model(ModelConfig.from_dict(meta["model"]))
    weights = load_file(str(weights_path))
    frozen = {name for name, p in model.named_parameters() if not p.requires_grad}
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items() if k not in frozen}
    stored = {k: tuple(v.shape) for k, v in weights.items()}
    stray = sorted(k for k in expected.keys() | stored.keys() if expected.get(k) != stored.get(k))
    if stray:
        raise ValueError(
            f"{weights_path} does not fit its config.json ({len(stray)} names or shapes differ, "
            f"e.g. {stray[0]!r}): the folder mixes two models; re-run the train stage"
        )
    model.load_state_dict(weights, strict=False)  # only frozen parameters are absent
    return model.to(device).eval()


def load_objective(folder: str | os.PathLike) -> Objective:
    """The objective a model folder was trained with (its sampler samples it)."""
    from stages.model.objective import objective_from_dict

    return objective_from_dict(_read_config(Path(folder))["objective"])


def _read_config(folder: Path) -> dict[str, Any]:
    from stages.io.artifacts import read_versioned_json

    return read_versioned_json(folder / "config.json", FORMAT, VERSION, "model", "train")
