"""The random draws of a reset, for the envs that finish, in one of two ways.

An env resets the envs where `done` is true, and draws their new starts (an angle, a friction,
the mismatch's factors) from its generator:
- `GatheredDraws` (the default, the project's draws since its start): as many numbers as envs
  reset, written where `done` is true (`target[done] = values`). Counting them reads `done` on
  the host: a synchronization per reset on a GPU.
- `MaskedDraws` (`graph_safe=True`): a number for every env, kept where `done` is true
  (`torch.where`). No host synchronization and fixed shapes, so the step can be captured in a
  CUDA graph; it takes other numbers from the generator than the gathered draws do.

Values that are not drawn (a fixed angle, zeros) are written with masks in both ways: the same
numbers either way.
"""

from __future__ import annotations

import torch


class GatheredDraws:
    """Draws for the envs where `done`, written where `done`."""

    def __init__(self, done: torch.Tensor):
        self.done = done
        self.count = int(done.sum())

    @property
    def empty(self) -> bool:
        return self.count == 0

    def rand(self, *shape, generator: torch.Generator, dtype=None) -> torch.Tensor:
        """Uniform numbers in [0, 1), (count, *shape)."""
        return torch.rand(self.count, *shape, generator=generator, device=self.done.device, dtype=dtype)

    def put(self, target: torch.Tensor, values) -> None:
        """target[done] = values (values: one row per drawn env, or one value for all)."""
        target[self.done] = values

    def take(self, source: torch.Tensor) -> torch.Tensor:
        """The rows of the drawn envs (what `put` takes back)."""
        return source[self.done]


class MaskedDraws:
    """Draws for every env, kept where `done` (graph-safe)."""

    empty = False

    def __init__(self, done: torch.Tensor):
        self.done = done
        self.count = done.shape[0]

    def rand(self, *shape, generator: torch.Generator, dtype=None) -> torch.Tensor:
        return torch.rand(self.count, *shape, generator=generator, device=self.done.device, dtype=dtype)

    def put(self, target: torch.Tensor, values) -> None:
        mask = self.done.reshape(-1, *([1] * (target.dim() - 1)))
        if isinstance(values, torch.Tensor):  # a Python number stays one: no host-to-device copy
            values = values.to(target.dtype)
        target.copy_(torch.where(mask, values, target))

    def take(self, source: torch.Tensor) -> torch.Tensor:
        return source


def reset_draws(done: torch.Tensor, graph_safe: bool):
    """The draws of a reset of the envs where `done`."""
    return MaskedDraws(done) if graph_safe else GatheredDraws(done)
