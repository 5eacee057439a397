"""StreamVGGT's memory plan: every output kept, or the heads' only."""

from __future__ import annotations

from ...memory.plan import MemoryPlan


class StreamVGGTMemory(MemoryPlan):
    """``"heads"`` keeps only the trunk outputs the heads read, in both paths (a step's 24
    outputs of one frame are its largest tensors beside the cache). The chunked modes would
    cut a step's one frame into pieces that are already small beside the cache the causal
    rule shrinks, so they are not implemented for it."""

    modes = ("all", "heads")
    why_not = ("a stream runs one frame a step, whose pieces are small beside its cache (which AVGGT shrinks); "
               "the chunked modes are not implemented for a causal model")
