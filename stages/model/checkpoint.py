"""Training checkpoints on disk (this module does the file I/O of stages/model).

A checkpoint of step k is two files in one folder:
    step-<k>.safetensors  tensors: "model.<name>" (raw weights and buffers, frozen parameters
                          such as SD's VAE left out), "ema.<name>" (averaged weights and
                          "ema.num_updates"), "optimizer.<param index>.<name>" (AdamW state)
    step-<k>.json         {"step", "seed", "config" (ModelConfig.to_dict), "optimizer" (param
                          groups and non-tensor state), "versions", "extra" (the caller's, e.g.
                          the loss history)}
The tensors are written first and the JSON last, each to a temporary name and renamed, so the JSON
marks a complete checkpoint; `latest_checkpoint` only returns complete ones and a killed run
leaves at worst an orphan tensor file. Older checkpoints are pruned after a save.
"""

from __future__ import annotations

import json
import os
import platform
import re
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import torch

from stages.model.config import ModelConfig
from stages.model.ema import EMA

_NAME = re.compile(r"^step-(\d+)\.json$")


class CheckpointInfo(NamedTuple):
    """The JSON half of a checkpoint."""

    path: Path  # the step-<k>.json file
    step: int  # optimisation steps done (the next step to run)
    seed: int
    config: ModelConfig
    versions: dict[str, str]
    extra: dict[str, Any]


def save_checkpoint(
    folder: str | Path,
    *,
    model: torch.nn.Module,
    ema: EMA,
    optimizer: torch.optim.Optimizer,
    config: ModelConfig,
    step: int,
    seed: int,
    extra: dict[str, Any] | None = None,
    keep: int = 1,
) -> Path:
    """Write the checkpoint of `step` into `folder`; then delete all but the newest `keep` (>= 1)
    checkpoints and any orphan tensor file of an interrupted save.

    returns the path of its JSON file
    """
    from safetensors.torch import save_file

    if keep < 1:
        raise ValueError(f"keep must be >= 1 (checkpoints to keep), got {keep}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frozen = _frozen_names(model)
    tensors = {f"model.{k}": v for k, v in model.state_dict().items() if k not in frozen}
    tensors |= {f"ema.{k}": v for k, v in ema.state_dict().items()}
    opt_state = optimizer.state_dict()
    scalars: dict[str, dict[str, Any]] = {}
    for index, state in opt_state["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{index}.{name}"] = value
            else:
                scalars.setdefault(str(index), {})[name] = value
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    meta = {
        "step": int(step),
        "seed": int(seed),
        "config": config.to_dict(),
        "optimizer": {"param_groups": opt_state["param_groups"], "scalars": scalars},
        "versions": _versions(),
        "extra": extra or {},
    }
    stem = folder / f"step-{int(step):09d}"
    _write_atomic(stem.with_suffix(".safetensors"), lambda p: save_file(tensors, str(p)))
    json_path = stem.with_suffix(".json")
    _write_atomic(json_path, lambda p: p.write_text(json.dumps(meta, indent=1, sort_keys=True)))
    for old in _complete_checkpoints(folder)[:-keep]:
        old.with_suffix(".safetensors").unlink()
        old.unlink()
    for orphan in folder.glob("step-*.safetensors"):
        if not orphan.with_suffix(".json").is_file():
            orphan.unlink()
    return json_path


def latest_checkpoint(folder: str | Path) -> Path | None:
    """The JSON file of the newest complete checkpoint in `folder`, or None."""
    folder = Path(folder)
    found = _complete_checkpoints(folder) if folder.is_dir() else []
    return found[-1] if found else None


def read_checkpoint(path: str | Path) -> CheckpointInfo:
    """The JSON half of a checkpoint (enough to build the model before restoring it)."""
    path = Path(path)
    meta = json.loads(path.read_text())
    return CheckpointInfo(
        path=path,
        step=int(meta["step"]),
        seed=int(meta["seed"]),
        config=ModelConfig.from_dict(meta["config"]),
        versions=meta["versions"],
        extra=meta["extra"],
    )


def restore_checkpoint(
    path: str | Path, *, model: torch.nn.Module, ema: EMA, optimizer: torch.optim.Optimizer
) -> CheckpointInfo:
    """Load weights, EMA and optimizer state of the checkpoint `path` (its JSON file) in place.

    `model` must be built from the checkpoint's config (`read_checkpoint(path).config`; frozen
    parameters come from the model's own source, e.g. SD's local folder), `ema` and `optimizer`
    over it as for a fresh run.
    """
    from safetensors.torch import load_file

    info = read_checkpoint(path)
    tensors_path = info.path.with_suffix(".safetensors")
    if not tensors_path.is_file():
        raise FileNotFoundError(f"{info.path} has no tensor file {tensors_path.name} beside it")
    tensors = load_file(str(tensors_path))
    meta = json.loads(info.path.read_text())
    device = next(model.parameters()).device

    def part(prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix) :]: v.to(device) for k, v in tensors.items() if k.startswith(prefix)}

    weights = part("model.")
    frozen = _frozen_names(model)
    expected = {k: v.shape for k, v in model.state_dict().items() if k not in frozen}
    stored = {k: v.shape for k, v in weights.items()}
    stray = sorted(k for k in expected.keys() | stored.keys() if expected.get(k) != stored.get(k))
    if stray:
        raise ValueError(
            f"{tensors_path} does not fit the model ({len(stray)} names or shapes differ, e.g. "
            f"{stray[0]!r}): build the model from read_checkpoint(path).config"
        )
    model.load_state_dict(weights, strict=False)  # only the frozen parameters are absent
    ema.load_state_dict(part("ema."))
    state: dict[int, dict[str, Any]] = {}
    for key, value in part("optimizer.").items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    for index, values in meta["optimizer"]["scalars"].items():
        state.setdefault(int(index), {}).update(values)
    optimizer.load_state_dict({"state": state, "param_groups": meta["optimizer"]["param_groups"]})
    return info


def _frozen_names(model: torch.nn.Module) -> set[str]:
    """Names of parameters without gradients: loaded from their own source, never saved."""
    return {name for name, p in model.named_parameters() if not p.requires_grad}


def _complete_checkpoints(folder: Path) -> list[Path]:
    """JSON files of complete checkpoints, oldest first."""
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found) if p.with_suffix(".safetensors").is_file()]


def _write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """Call write(temp_path), then rename the temporary file to `path`."""
    temp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write(temp)
    os.replace(temp, path)


def _versions() -> dict[str, str]:
    """Versions of Python and the packages that shape the weights."""
    versions = {"python": platform.python_version(), "torch": torch.__version__}
    for package in ("gloss-pipeline", "numpy", "safetensors", "diffusers"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    return versions

