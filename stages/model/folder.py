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

import dataclasses
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from stages.model.config import ModelConfig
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


BASE_FOLDER = Path(__file__).resolve().parent / "base"
"""The shipped base models (package data), one model folder per ablation setting: `base`,
`base_no_geometry`, `base_per_patch`; each with `provenance.json` (how it was made)."""


def shipped_base(geometry: bool = True, attention: str = "batch") -> Path:
    """The shipped base model folder for a geometry / attention setting (the ablations have
    their own bases, pretrained the same way)."""
    if not geometry and attention != "batch":
        raise ValueError(
            "no base model is shipped for geometry off and per-patch attention together: set "
            "init: scratch, or fine-tune one ablation at a time"
        )
    name = "base" + ("" if geometry else "_no_geometry") + (
        "" if attention == "batch" else "_per_patch")
    folder = BASE_FOLDER / name
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"no shipped base model {name!r} in {BASE_FOLDER}: regenerate the base models with "
            "`make base-model`, name a model folder in base_model, or set init: scratch"
        )
    return folder


def base_identity(folder: str | os.PathLike | None) -> dict[str, str]:
    """How a model folder's training info names the base it was fine-tuned from, the same on
    every machine: `init` is "scratch" (None), "shipped:<name>" for a shipped base (not its path
    on the machine that trained), or the folder as given; `init_blake3` is the blake3 digest of
    the base's weights file (a shipped base's is its `provenance.json` `weights_blake3`)."""
    import blake3

    if folder is None:
        return {"init": "scratch"}
    folder = Path(folder)
    shipped = folder.resolve().parent == BASE_FOLDER.resolve()
    weights = folder / "model.safetensors"
    return {"init": f"shipped:{folder.name}" if shipped else str(folder),
            "init_blake3": blake3.blake3(weights.read_bytes()).hexdigest()}


def fine_tune_config(
    folder: str | os.PathLike,
    patch_size: int,
    runtime: dict[str, Any],
    **requested: Any,
) -> ModelConfig:
    """The config to fine-tune the model in `folder` at `patch_size`: its architecture, with
    attention at the same levels (sides scaled with the patch size) and the runtime settings
    (`attention`, `attention_group`) given. `requested` are the caller's architecture settings
    (None: not set); one that differs from the base's is an error naming it, except
    `surface_features` turned on over a base without them: `load_weights` then adds their input
    weights at zero, so the fine-tune starts as the base and learns to use them."""
    from stages.model.config import ModelConfig

    folder = Path(folder)
    base = ModelConfig.from_dict(_read_config(folder)["model"])
    ratio = math.log2(patch_size / base.patch_size)
    scaled = [r * patch_size / base.patch_size for r in base.attention_resolutions]
    if ratio != round(ratio) or any(r != int(r) for r in scaled):
        raise ValueError(
            f"the base model {folder} was trained at {base.patch_size} px patches; "
            f"{patch_size} px does not keep its attention levels: build patches at a power-of-2 "
            f"multiple of {base.patch_size} px, or set init: scratch"
        )
    config = dataclasses.replace(base, patch_size=patch_size,
                                 attention_resolutions=tuple(int(r) for r in scaled), **runtime)
    if requested.get("surface_features") and not base.surface_features:
        config = dataclasses.replace(config, surface_features=True)
    for name, want in requested.items():
        if want is None:
            continue
        have = getattr(config, name)
        if name == "attention_resolutions":
            want_levels = dataclasses.replace(config, attention_resolutions=want).attention_levels
            differs = want_levels != config.attention_levels
        else:
            differs = (tuple(want) if isinstance(want, list | tuple) else want) != have
        if differs:
            raise ValueError(
                f"{name} {want!r} differs from the base model's {have!r} ({folder}): leave it "
                "unset to fine-tune the base, or set init: scratch to train another architecture"
            )
    return config


def load_weights(model: nn.Module, folder: str | os.PathLike, objective: Objective) -> None:
    """Load a model folder's weights into `model` (built from `fine_tune_config`), checking the
    folder was trained with the same objective; fp16 weights are cast to the model's dtype."""
    from safetensors.torch import load_file

    folder = Path(folder)
    theirs = _read_config(folder)["objective"]["name"]
    if theirs != objective.name:
        raise ValueError(
            f"{folder} was trained with objective {theirs!r}, not {objective.name!r}: train with "
            f"objective: {theirs}, or set init: scratch"
        )
    weights = load_file(str(folder / "model.safetensors"))
    if model.config.surface_features and not _read_config(folder)["model"].get(
            "surface_features", False):
        weights = _add_feature_inputs(weights, model.config)
    _check_fit(model, weights, folder / "model.safetensors")
    model.load_state_dict(weights, strict=False)  # only frozen parameters are absent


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
    _check_fit(model, weights, weights_path)
    model.load_state_dict(weights, strict=False)  # only frozen parameters are absent
    return model.to(device).eval()


def _add_feature_inputs(weights: dict, config: ModelConfig) -> dict:
    """The weights of a model without surface features, widened for `config` (which has them):
    zero input weights for the feature channels of `conv_in` (after the other conditions,
    before the retrieved colours) and of the cell retrieval's geometry encoder (after normals
    and positions), so the widened model computes exactly what the base did."""
    import torch

    from stages.model.config import FEATURE_CHANNELS

    def widen(name: str, at: int) -> None:
        w = weights[name]
        zeros = w.new_zeros((w.shape[0], FEATURE_CHANNELS, *w.shape[2:]))
        weights[name] = torch.cat([w[:, :at], zeros, w[:, at:]], dim=1)

    weights = dict(weights)
    others = sum(c for name, c in config.condition_channels if name != "features")
    widen("conv_in.weight", 3 + others)
    if "retrieval.encoder.0.weight" in weights:
        widen("retrieval.encoder.0.weight", 6)
    return weights


def _check_fit(model: nn.Module, weights: dict, path: Path) -> None:
    """Every trainable name and shape of `model` is in `weights` and nothing else is."""
    frozen = {name for name, p in model.named_parameters() if not p.requires_grad}
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items() if k not in frozen}
    stored = {k: tuple(v.shape) for k, v in weights.items()}
    stray = sorted(k for k in expected.keys() | stored.keys() if expected.get(k) != stored.get(k))
    if stray:
        raise ValueError(
            f"{path} does not fit its config.json ({len(stray)} names or shapes differ, "
            f"e.g. {stray[0]!r}): the folder mixes two models; re-run the train stage"
        )


def load_objective(folder: str | os.PathLike) -> Objective:
    """The objective a model folder was trained with (its sampler samples it)."""
    from stages.model.objective import objective_from_dict

    return objective_from_dict(_read_config(Path(folder))["objective"])


def _read_config(folder: Path) -> dict[str, Any]:
    from stages.io.artifacts import read_versioned_json

    return read_versioned_json(folder / "config.json", FORMAT, VERSION, "model", "train")
