"""StreamVGGT (wzzheng/StreamVGGT): VGGT's aggregator with every global layer causal, run
whole under a block-causal mask or one frame a call with a key/value cache."""

from __future__ import annotations

import inspect
from typing import Any, Callable

import torch
from torch import nn

from ...causal import CAUSAL_LAYERS, BlockCausal, StreamOwner, stream_frames
from ...config import AVGGTConfig
from ...kernels import attention_dtype
from ...memory.devices import model_device
from ...patch_state import state_of
from ...selection import Layout
from ...trunk import trunk_inputs
from ..parts import Swap
from ..parts.alternating import AlternatingAggregator
from ..parts.first_frame import FirstFrameTrunkStart
from ..parts.rope import VGGT_ROPE, LayoutSizedRope

CAUSAL_PARAMS = ("pos", "attn_mask", "past_key_values", "use_cache")  # Block.forward and Attention.forward, after x
ENTRY_PARAMS = ("images", "past_key_values", "use_cache", "past_frame_idx")  # Aggregator.forward


class StreamVGGTAdapter(AlternatingAggregator):
    family = "streamvggt"
    pos_name = "pos"
    block_params = CAUSAL_PARAMS
    attention_params = CAUSAL_PARAMS
    patched_layers = CAUSAL_LAYERS
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),  # a cached step's frame is not frame 0
        LayoutSizedRope(VGGT_ROPE, lambda a: getattr(a.entry(), "rope", None)),
    )

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        """An alternating aggregator whose global blocks and attentions take upstream's mask and cache."""
        if not super().matches(model):
            return False
        agg = model if cls.is_aggregator(model) else model.aggregator
        blocks = list(agg.global_blocks)
        def takes(module: nn.Module) -> bool:  # upstream's forward, also under a patch's swapped class
            cls = getattr(type(module), "_avggt_parent", type(module))
            return all(p in inspect.signature(cls.forward).parameters for p in CAUSAL_PARAMS)

        return bool(blocks) and takes(blocks[0]) and takes(blocks[0].attn)

    def refusal(self) -> str | None:
        """Also refused: an aggregator whose block loop is not upstream's released one (one
        frame block, then one global block, each pair in turn), which avggt's cached loop runs."""
        agg = self.entry()
        if getattr(agg, "aa_block_size", 1) != 1 or list(getattr(agg, "aa_order", ["frame", "global"])) != ["frame", "global"]:
            return (f"its aggregator runs aa_order={list(agg.aa_order)} with aa_block_size={agg.aa_block_size}; avggt's "
                    "causal block loop runs StreamVGGT's released order (aa_order ['frame', 'global'], aa_block_size 1)")
        return super().refusal()

    def frame_parallel_refusal(self) -> str:
        return ("its global layers are causal: a frame attends to the frames before it, which a frame-parallel split "
                "would have to pass on shard by shard; avggt implements that for no causal model")

    def _entry_args(self, args: tuple, kwargs: dict[str, Any]) -> dict[str, Any]:
        bound = dict(zip(ENTRY_PARAMS, args), **kwargs)
        return {"images": bound.get("images"), "past_key_values": bound.get("past_key_values"),
                "use_cache": bool(bound.get("use_cache", False))}

    def runs_entry(self, args: tuple, kwargs: dict[str, Any]) -> bool:
        return self._entry_args(args, kwargs)["use_cache"]

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        """The whole sequence's layout; for a cached step, one frame numbered after the frames
        its cache holds (checked: another model's or setting's cache, or a frame of another
        size, is refused here, before any work)."""
        layout, device = super().call_layout(args, kwargs)
        call = self._entry_args(args, kwargs)
        past = call["past_key_values"]
        if not call["use_cache"]:
            if past is not None and any(entry is not None for entry in past):
                raise ValueError("past_key_values was given without use_cache=True, which would ignore it; "
                                 "pass use_cache=True to continue the stream")
            return layout, device
        if layout.frames != 1:
            raise ValueError(f"use_cache=True takes one frame a call (images [B, 1, 3, H, W]); got {layout.frames} frames")
        entry = self.entry()
        owner = StreamOwner.make(entry, state_of(entry).config, layout.batch, layout.grid)
        on = model_device(entry, device)
        dtype = attention_dtype(on) or self.global_blocks()[0].attn.qkv.weight.dtype  # what the kernel computes in
        frames = stream_frames(past, owner, len(self.global_blocks()), on, dtype)
        return Layout(layout.batch, 1, layout.grid, layout.specials, frame_offset=frames), device

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """A cached step, or the whole sequence under ``"heads"``: upstream's entry builds the
        tokens and positions (on a cached step, its special tokens made the later frames' by
        the first block, :class:`FirstFrameTrunkStart`), then the block loop runs here. Each
        global block gets the block-causal mask by name (:class:`avggt.causal.BlockCausal`,
        no dense ``[S*P, S*P]`` tensor) or its cache entry, whose successor is written into
        the list, as upstream's loop does.
        Under ``"heads"`` only the outputs the heads read are kept (``None`` elsewhere)."""
        call = self._entry_args(args, kwargs)
        images, past, cached = call["images"], call["past_key_values"], call["use_cache"]
        agg = self.entry()
        tokens, pos = trunk_inputs(method, (images,), {}, self.first_block())
        B, S = images.shape[:2]
        P, C = tokens.shape[-2:]
        keep = self.head_layers() if memory == "heads" else range(len(agg.global_blocks))
        step = dict(use_cache=True) if cached else dict(attn_mask=BlockCausal(S, P))  # the causal layers need no dense mask
        outputs: list[torch.Tensor | None] = []
        for g in range(len(agg.global_blocks)):
            out = {}
            for kind in agg.aa_order:
                if kind == "frame":
                    tokens = agg.frame_blocks[g](tokens.reshape(B * S, P, C), pos=pos.reshape(B * S, P, 2))
                elif cached:
                    tokens, past[g] = agg.global_blocks[g](tokens.reshape(B, P, C), pos=pos.reshape(B, P, 2), past_key_values=past[g], **step)
                else:
                    tokens = agg.global_blocks[g](tokens.reshape(B, S * P, C), pos=pos.reshape(B, S * P, 2), **step)
                out[kind] = tokens.reshape(B, S, P, C)
            outputs.append(torch.cat([out["frame"], out["global"]], dim=-1) if g in keep else None)
        return (outputs, agg.patch_start_idx, past) if cached else (outputs, agg.patch_start_idx)

