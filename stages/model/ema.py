"""Exponential moving average of the trainable weights, with a warm-up.

After n updates the decay is d_n = min(decay, (1 + n) / (10 + n)): 0.1 at the first update, 0.5
after 8, 0.9 after 80, `decay` (0.999) after ~9000. A short CPU run therefore leaves the average
close to the recent weights instead of near their random start, while a long run gets the full
0.999 average of the paper.

Only parameters with requires_grad are averaged (frozen encoders such as SD's VAE are not
copied); buffers are not averaged (the backbones here keep only constants in buffers). Use the
averaged weights with `with ema.applied(model): ...` or copy them over with `copy_to`. Build the
EMA after moving the model to its device: the averages live where the parameters were.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class EMA:
    """Averaged copies of a model's trainable parameters, keyed by parameter name."""

    def __init__(self, model: nn.Module, decay: float = 0.999):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.num_updates = 0
        self.shadow = {
            name: p.detach().clone() for name, p in model.named_parameters() if p.requires_grad
        }

    def current_decay(self) -> float:
        """The decay the next `update` applies."""
        return min(self.decay, (1.0 + self.num_updates) / (10.0 + self.num_updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """shadow <- d shadow + (1 - d) weights, d = `current_decay()`."""
        d = self.current_decay()
        for name, p in self._parameters(model):
            self.shadow[name].lerp_(p.detach(), 1.0 - d)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Overwrite the model's trainable parameters with the averages."""
        for name, p in self._parameters(model):
            p.copy_(self.shadow[name])

    @contextmanager
    def applied(self, model: nn.Module) -> Iterator[nn.Module]:
        """The model with averaged weights inside the block, its own weights restored after."""
        with torch.no_grad():
            own = {name: p.detach().clone() for name, p in self._parameters(model)}
        self.copy_to(model)
        try:
            yield model
        finally:
            with torch.no_grad():
                for name, p in self._parameters(model):
                    p.copy_(own[name])

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averages by parameter name, plus "num_updates" (an int64 scalar tensor)."""
        return {**self.shadow, "num_updates": torch.tensor(self.num_updates, dtype=torch.int64)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Inverse of `state_dict`; the names must match this EMA's parameters."""
        state = dict(state)
        num_updates = int(state.pop("num_updates"))
        if set(state) != set(self.shadow):
            diff = sorted(set(state) ^ set(self.shadow))
            raise ValueError(
                f"EMA state does not match the model: {len(diff)} names differ, e.g. {diff[0]!r}"
            )
        with torch.no_grad():
            for name, value in state.items():
                self.shadow[name].copy_(value)
        self.num_updates = num_updates

    def _parameters(self, model: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
        """The model's parameters this EMA averages (raises if the model does not match)."""
        named = dict(model.named_parameters())
        missing = set(self.shadow) - set(named)
        if missing:
            raise ValueError(
                f"model lacks {len(missing)} averaged parameters, e.g. {sorted(missing)[0]!r}: "
                "pass the model this EMA was built from"
            )
        return ((name, named[name]) for name in self.shadow)
