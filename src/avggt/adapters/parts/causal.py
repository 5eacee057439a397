"""The aggregator of a causal family (StreamVGGT, STream3R): VGGT's alternating aggregator
whose global blocks and attentions take upstream's mask and cache (``causal_calls``), its
block loop run by avggt on a cached step in upstream's released order, and a cached step's
layout: one frame, numbered after the frames its cache holds, checked before any work."""

from __future__ import annotations

import inspect
from typing import Any, Callable

import torch
from torch import nn

from ...causal import CausalCalls, FrameWindow, StreamOwner, stream_frames
from ...kernels import attention_dtype
from ...memory.devices import model_device
from ...patch_state import state_of
from ...selection import Layout
from .alternating import AlternatingAggregator


class CausalAggregator(AlternatingAggregator):
    """An alternating aggregator whose global blocks' and attentions' ``forward`` take its
    ``block_params`` and ``attention_params`` (upstream's mask and cache among them), in the
    way its ``causal_calls`` says (StreamVGGT's by default)."""

    causal_calls: CausalCalls = CausalCalls()

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        if not super().matches(model):
            return False
        agg = model if cls.is_aggregator(model) else model.aggregator
        blocks = list(agg.global_blocks)

        def takes(module: nn.Module, params: tuple[str, ...]) -> bool:  # upstream's forward, also under a patch's swapped class
            own = getattr(type(module), "_avggt_parent", type(module))
            return all(p in inspect.signature(own.forward).parameters for p in params)

        return bool(blocks) and takes(blocks[0], cls.block_params) and takes(blocks[0].attn, cls.attention_params)

    def refusal(self) -> str | None:
        """Also refused: a block loop other than the released one (one frame block, then one
        global block, each pair in turn), which avggt's cached loop runs."""
        agg = self.entry()
        if getattr(agg, "aa_block_size", 1) != 1 or list(getattr(agg, "aa_order", ["frame", "global"])) != ["frame", "global"]:
            return (f"its aggregator runs aa_order={list(agg.aa_order)} with aa_block_size={agg.aa_block_size}; avggt's "
                    "causal block loop runs the released order (aa_order ['frame', 'global'], aa_block_size 1)")
        return super().refusal()

    def causal_blocks(self, tokens: torch.Tensor, pos: torch.Tensor, B: int, S: int, memory: str,
                      run_global: Callable[[int, nn.Module, torch.Tensor, torch.Tensor], torch.Tensor]) -> list[torch.Tensor | None]:
        """The released block loop, which :meth:`refusal` admits alone: frame block ``g`` on
        ``tokens [B*S, P, C]`` (positions ``pos``), then ``run_global(g, block, x, pos)``, the
        family's call of global block ``g`` on ``x [B, S*P, C]`` with its mask or cache entry
        (a cached step's one frame: ``S`` is 1). Returns each pair's outputs side by side;
        under ``"heads"`` only those the heads read (``None`` elsewhere)."""
        agg = self.entry()
        P, C = tokens.shape[-2:]
        keep = self.head_layers() if memory == "heads" else range(len(agg.global_blocks))
        outputs: list[torch.Tensor | None] = []
        for g in range(len(agg.global_blocks)):
            tokens = agg.frame_blocks[g](tokens.reshape(B * S, P, C), pos=pos.reshape(B * S, P, 2))
            frame_out = tokens.reshape(B, S, P, C)
            tokens = run_global(g, agg.global_blocks[g], tokens.reshape(B, S * P, C), pos.reshape(B, S * P, 2))
            outputs.append(torch.cat([frame_out, tokens.reshape(B, S, P, C)], dim=-1) if g in keep else None)
        return outputs

    def frame_parallel_refusal(self) -> str:
        return ("its global layers are causal: a frame attends to the frames before it, which a frame-parallel split "
                "would have to pass on shard by shard; avggt implements that for no causal model")

    def stream_layout(self, layout: Layout, device: torch.device, past: Any, window: FrameWindow = FrameWindow(),
                      name: str = "past_key_values", start: str = "") -> Layout:
        """The layout of a cached step on ``layout``'s images: one frame, numbered after the
        frames the cache ``past`` (the argument ``name``) holds, as :func:`avggt.causal.stream_frames` checks it."""
        if layout.frames != 1:
            raise ValueError(f"a cached step takes one frame a call (images [B, 1, 3, H, W]); got {layout.frames} frames")
        entry = self.entry()
        owner = StreamOwner.make(entry, state_of(entry).config, layout.batch, layout.grid)
        on = model_device(entry, device)
        dtype = attention_dtype(on) or self.global_blocks()[0].attn.qkv.weight.dtype  # what the kernel computes in
        frames = stream_frames(past, owner, len(self.global_blocks()), on, dtype, window, name, start)
        return Layout(layout.batch, 1, layout.grid, layout.specials, frame_offset=frames)
