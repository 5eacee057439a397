"""StreamVGGT's memory plan: every output kept, or the heads' only."""

from __future__ import annotations

from ...memory.plan import MemoryPlan


class StreamVGGTMemory(MemoryPlan):
    """``"heads"`` keeps only the trunk outputs the heads read, in both paths (a step's 24
    outputs of one frame are its largest tensors beside the cache). The chunked modes would
    cut a step's one frame into pieces that are already small beside the cache the causal
    rule shrinks, so they are not implemented for it."""

    modes = ("all", "heads")
    why_not = ("the chunked modes are not implemented for a causal model, whether it runs the whole sequence at once or "
               "a frame a step with --stream (a step's pieces are small beside its cache, which AVGGT shrinks)")
