"""RoPE without upstream's host sync: a capability for families whose 2D RoPE sizes its
cos/sin table with ``int(positions.max()) + 1``.

That ``int()`` reads a device tensor on the host (a CUDA sync, and a ``torch.compile``
graph break on every call: ``Tensor.item()`` is not traced). Inside a patched model's
forward the call's layout bounds every position: patches sit at their grid index (+1 where
special tokens take position 0), so ``max(n_h, n_w) + 1`` table rows cover them. The
table's rows do not depend on its length (row ``p`` is ``cos/sin(p * inv_freq)`` whatever
the length), so the module's own table and 1D rotation, called with that length, give the
same numbers as its forward; a position past the bound fails the table lookup rather than
being rotated wrongly. Outside its model's forward the module runs as upstream's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any, Callable

import torch
from torch import nn

from ...context import STATE


@dataclass(frozen=True)
class RopeTable:
    """The names of a RoPE module's two parts: ``table(dim, length, device, dtype) -> (cos,
    sin)`` and ``rotate(tokens, positions_1d, cos, sin) -> tokens``, applied to each half of
    a head (rows, then columns)."""

    table: str
    rotate: str
    cache: str  # the attribute of the table's cache

    def lookup(self, rope: nn.Module, dim: int, length: int, device: torch.device, dtype: torch.dtype):
        """``rope``'s table of ``length`` rows. Compiled, the table is built in the graph with
        a fresh cache: a lookup in the module's own would guard on its keys, and the first
        call, which fills it, would make the second compile again."""
        if not torch.compiler.is_compiling():
            return getattr(rope, self.table)(dim, length, device, dtype)
        return getattr(type(rope), self.table)(_FreshCache(rope, self.cache), dim, length, device, dtype)

    def fits(self, rope: object) -> bool:
        return isinstance(rope, nn.Module) and all(callable(getattr(rope, name, None)) for name in (self.table, self.rotate))


VGGT_ROPE = RopeTable("_compute_frequency_components", "_apply_1d_rope", "frequency_cache")  # vggt/layers/rope.py, DA3's DINOv2
PI3_ROPE = RopeTable("get_cos_sin", "apply_rope1d", "cache")  # pi3/models/layers/pos_embed.py (the PyTorch RoPE2D)


@cache
def layout_sized(parts: RopeTable) -> type:
    """The mixin that runs a ``parts``-shaped RoPE with its table sized from the call's layout."""

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        call = STATE.call
        if call is None or call.state is not self._avggt_state:
            return super(mixin, self).forward(tokens, positions)
        cos, sin = parts.lookup(self, tokens.size(-1) // 2, max(call.layout.grid) + 1, tokens.device, tokens.dtype)
        rotate = getattr(self, parts.rotate)
        rows, cols = tokens.chunk(2, dim=-1)
        return torch.cat([rotate(rows, positions[..., 0], cos, sin), rotate(cols, positions[..., 1], cos, sin)], dim=-1)

    doc = "RoPE with its cos/sin table sized from the patched call's layout, not from int(positions.max())."
    mixin = type("LayoutSizedRope", (), {"forward": forward, "__doc__": doc})
    return mixin


class _FreshCache:
    """A RoPE module seen through an empty cache: every other attribute is the module's."""

    def __init__(self, module: nn.Module, cache: str) -> None:
        self.module = module
        setattr(self, cache, {})

    def __getattr__(self, name: str):
        return getattr(self.module, name)


def rope_swaps(rope: object, parts: RopeTable) -> list[tuple[nn.Module, type]]:
    """The swap that makes ``rope`` layout-sized, if it has ``parts``; none otherwise (a
    compiled CUDA RoPE, say, which has no host sync to remove)."""
    return [(rope, layout_sized(parts))] if parts.fits(rope) else []


@dataclass(frozen=True)
class LayoutSizedRope:
    """The part that makes the RoPE module ``where(adapter)`` names layout-sized, where it has ``parts``."""

    parts: RopeTable
    where: Callable[[Any], object]

    def swaps(self, adapter: Any, config: Any) -> list[tuple[nn.Module, type]]:
        return rope_swaps(self.where(adapter), self.parts)
