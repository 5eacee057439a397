"""Depth Anything 3's memory plan: its backbone's kept outputs normalised in place, its DPT
heads a chunk of frames at a time."""

from __future__ import annotations

import inspect

from torch import nn

from ...memory.chunks import row_chunks
from ...memory.pieces import block_swaps, chunking, heads_outside
from ...memory.plan import MemoryPlan

class DA3Features:
    """Depth Anything 3's backbone ``get_intermediate_layers`` in the chunked modes. Upstream's
    normalises each kept trunk output into a new tensor while the camera tokens it returns,
    views of the outputs before the norm, keep those alive: every kept output twice, through
    the heads. Here the camera tokens are copied out (one token a frame) and each output is
    normalised where it lies (its global half, where it holds both), a chunk of frames at a
    time: the same operations on the same rows."""

    def get_intermediate_layers(self, x, n=1, export_feat_layers=(), **kwargs):
        if chunking(self) is None:
            return super().get_intermediate_layers(x, n, export_feat_layers=export_feat_layers, **kwargs)
        outputs, extra = self._get_intermediate_layers_not_chunked(x, n, export_feat_layers=export_feat_layers, **kwargs)
        C, start = self.embed_dim, 1 + self.num_register_tokens
        feats = []
        for camera, out in outputs:
            if out.shape[-1] not in (C, 2 * C):
                raise ValueError(f"avggt: a kept backbone output is {out.shape[-1]} wide; expected {C} or {2 * C}")
            camera, normed = camera.clone(), out[..., -C:]
            for rows in row_chunks(out.shape[1], self._avggt_state.config.chunk_frames):
                normed[:, rows] = self.norm(normed[:, rows])
            feats.append((out[:, :, start:], camera))
        return tuple(feats), [self.norm(t)[:, :, start:] for t in extra]


class ChunkSizedHead:
    """A per-frame head that takes its frame chunk as ``chunk_size`` (DA3's DualDPT, 8 by
    default): in the chunked modes ``chunk_frames``, unless the caller gives one."""

    def forward(self, *args, **kwargs):
        if chunking(self) is not None and "chunk_size" not in inspect.signature(super().forward).bind_partial(*args, **kwargs).arguments:
            kwargs["chunk_size"] = self._avggt_state.config.chunk_frames
        return super().forward(*args, **kwargs)


class DA3Memory(MemoryPlan):
    """Depth Anything 3: every backbone block (per frame, or global from ``alt_start`` on, odd
    ones) in pieces, its block loop run by avggt
    (:meth:`.adapter.DA3Adapter.run_entry`), the kept outputs normalised in place
    (:class:`DA3Features`); its DPT heads ``chunk_frames`` frames at a time (:class:`ChunkSizedHead`)."""

    modes = ("all", "heads", "chunked")
    why_not = ("DA3's DPT head and camera decoder read the kept backbone outputs of every frame as upstream's "
               "forward hands them over (not built: heads that read them back a chunk at a time)")

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        vit = self.adapter.entry()
        heads = heads_outside(self.adapter.model, vit, lambda m: "chunk_size" in inspect.signature(type(m).forward).parameters)
        return block_swaps(self.adapter, vit.blocks) + [(vit, DA3Features)] + [(h, ChunkSizedHead) for h in heads]
