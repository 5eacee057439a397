"""MapAnything's memory plan."""

from __future__ import annotations

from torch import nn

from ...memory.pieces import block_swaps
from ...memory.plan import MemoryPlan


class MapAnythingMemory(MemoryPlan):
    """MapAnything: its trunk's blocks (even ones global, odd ones per view) in pieces;
    upstream's loop runs them and makes the outputs its heads read."""

    modes = ("all", "heads", "chunked")
    why_not = ("MapAnything's trunk loop (UniCeption's) normalises the outputs its heads read into per-view "
               "tensors as it makes them, on the device in its dtype (not built: a loop run by avggt)")

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        return block_swaps(self.adapter, self.adapter.entry().self_attention_blocks)
