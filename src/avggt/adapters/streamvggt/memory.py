"""StreamVGGT's memory plan: upstream's forward only."""

from __future__ import annotations

from ...memory.plan import MemoryPlan


class StreamVGGTMemory(MemoryPlan):
    """A stream runs one frame a step, whose trunk is small beside the cache that the causal
    rule already shrinks, so ``"all"`` is its mode; the whole-sequence path is quadratic in
    frames under upstream's mask whatever is kept."""

    modes = ("all",)
    why_not = ("a stream runs one frame a step, whose trunk is small beside its cache (which AVGGT shrinks); "
               "the other modes are not implemented for a causal model")
