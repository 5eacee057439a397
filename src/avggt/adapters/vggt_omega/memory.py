"""VGGT-Omega's memory plan, and its forward's own output of the specials in the storing modes."""

from __future__ import annotations

import torch
from torch import nn

from ...memory.pieces import FrameChunkedDenseHead, StoredSpecialsHead, block_swaps, chunking, heads_outside, module_store, reads_layers
from ...memory.plan import MemoryPlan
from ...modes import CHUNKED_MODES, MEMORY_MODES, STORING_MODES

OMEGA_SPECIALS = "camera_and_register_tokens"


class StoredSpecialsOutput:
    """VGGT-Omega's forward in the storing modes: it returns the camera and register tokens
    of the last trunk output (``camera_and_register_tokens``), read where the mode keeps
    that output; they come back on the device."""

    def forward(self, *args, **kwargs):
        out = super().forward(*args, **kwargs)
        memory = chunking(self)
        if memory is not None and isinstance(out.get(OMEGA_SPECIALS), torch.Tensor):
            out[OMEGA_SPECIALS] = module_store(self, memory).restore(out[OMEGA_SPECIALS], self.aggregator)
        return out


class VGGTOmegaMemory(MemoryPlan):
    """VGGT-Omega: frame blocks and global inter-frame blocks ("register" ones run on a few
    special tokens a frame), upstream's aggregator entry (normalisation, its DINOv3 patch
    embedding, special tokens) per chunk of frames, each moved to the device as it is read,
    and its block loop run by avggt (:meth:`.adapter.VGGTOmegaAdapter.run_entry`); the
    dense heads per chunk of frames; the camera and text-alignment heads, and the forward's
    own output of them, on the specials of the last output."""

    modes = tuple(MEMORY_MODES)

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        model, agg = self.adapter.model, self.adapter.entry()
        swaps = block_swaps(self.adapter, [*agg.frame_blocks, *self.adapter.global_blocks()])  # "register" layers stay
        swaps += [(h, FrameChunkedDenseHead) for h in heads_outside(model, agg, reads_layers)]
        if memory in STORING_MODES:
            readers = [getattr(model, name, None) for name in ("camera_head", "text_alignment_head")]
            swaps += [(h, StoredSpecialsHead) for h in readers if isinstance(h, nn.Module)]
            if model is not agg:
                swaps.append((model, StoredSpecialsOutput))
        return swaps
