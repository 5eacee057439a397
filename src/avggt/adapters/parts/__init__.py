"""Capabilities that only some families have, each a small piece an adapter is composed
with (``FamilyAdapter.parts``): it names the modules it swaps and the mixin it swaps in.

- :mod:`.rope`: RoPE with its table sized from the call's layout (no host sync);
- :mod:`.first_frame`: frame 0's own special tokens, right on a shard or chunk of frames;
- :mod:`.cross_frame`: heads and attentions across frames, gathered in the frame-parallel mode;
- :mod:`.aggregator`: the entry of an aggregator (VGGT's, VGGT-Omega's) run a chunk of frames at a time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

from torch import nn


@dataclass(frozen=True)
class Swap:
    """The class swap ``mixin`` on each module ``where(adapter)`` names that is a module
    (a family without one, say a model without a camera head, swaps nothing), when
    ``when(config)`` holds."""

    mixin: type
    where: Callable[[Any], Iterable[Any]]
    when: Callable[[Any], bool] = lambda config: True

    def swaps(self, adapter: Any, config: Any) -> list[tuple[nn.Module, type]]:
        if not self.when(config):
            return []
        return [(m, self.mixin) for m in self.where(adapter) if isinstance(m, nn.Module)]
