"""STream3R's memory plan: every output kept, or the heads' only."""

from __future__ import annotations

from ...memory.plan import MemoryPlan


class STream3RMemory(MemoryPlan):
    """``"heads"`` keeps only the trunk outputs the heads read, in both paths and every mode.
    The chunked modes would cut a step's one frame into pieces already small beside the
    cache, so they are not implemented for it."""

    modes = ("all", "heads")
    why_not = ("a stream runs one frame a step, whose pieces are small beside its cache (which AVGGT shrinks); "
               "the chunked modes are not implemented for a causal model")
