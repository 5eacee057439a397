"""VGGT's memory plan."""

from __future__ import annotations

from torch import nn

from ...memory.pieces import FrameChunkedDenseHead, StoredSpecialsHead, block_swaps, heads_outside, reads_layers
from ...memory.plan import MemoryPlan
from ...modes import CHUNKED_MODES, MEMORY_MODES, STORING_MODES


class VGGTMemory(MemoryPlan):
    """VGGT: frame and global blocks, upstream's aggregator entry (normalisation, patch
    embedding, special tokens) per chunk of frames, each moved to the device as it is read
    (:meth:`.adapter.VGGTAdapter.run_entry`), the DPT heads (``intermediate_layer_idx``)
    per chunk of frames, the camera head on the specials of the last output."""

    modes = tuple(MEMORY_MODES)

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        agg = self.adapter.entry()
        swaps = block_swaps(self.adapter, [*agg.frame_blocks, *agg.global_blocks])
        swaps += [(h, FrameChunkedDenseHead) for h in heads_outside(self.adapter.model, agg, reads_layers)]
        camera = getattr(self.adapter.model, "camera_head", None)
        if memory in STORING_MODES and isinstance(camera, nn.Module):
            swaps.append((camera, StoredSpecialsHead))
        return swaps
