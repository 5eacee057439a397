"""WorldMirror 2.0's memory plan."""

from __future__ import annotations

from ...memory.plan import MemoryPlan


class WorldMirrorMemory(MemoryPlan):
    """WorldMirror: ``"all"``, and ``"heads"``, which its trunk already is (it returns only the
    outputs its heads read, ``intermediate_idxs``): both run upstream's forward."""

    modes = ("all", "heads")
    why_not = ("its trunk runs its blocks under CUDA bf16 autocast in a loop of its own and embeds its priors with "
               "the images, and its DPT heads read the trunk's outputs by position: a block loop, prior embedding and "
               "heads a chunk of frames at a time are not built for it")
