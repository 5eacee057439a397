"""StreamVGGT (wzzheng/StreamVGGT): VGGT's aggregator with every global layer causal, run
whole under a block-causal mask or one frame a call with a key/value cache."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ...causal import CAUSAL_LAYERS, BlockCausal
from ...config import AVGGTConfig
from ...selection import Layout
from ...trunk import trunk_inputs
from ..parts import Swap
from ..parts.causal import CausalAggregator
from ..parts.first_frame import FirstFrameTrunkStart
from ..parts.rope import VGGT_ROPE, LayoutSizedRope

CAUSAL_PARAMS = ("pos", "attn_mask", "past_key_values", "use_cache")  # Block.forward and Attention.forward, after x
ENTRY_PARAMS = ("images", "past_key_values", "use_cache", "past_frame_idx")  # Aggregator.forward


class StreamVGGTAdapter(CausalAggregator):
    family = "streamvggt"
    pos_name = "pos"
    block_params = CAUSAL_PARAMS
    attention_params = CAUSAL_PARAMS
    patched_layers = CAUSAL_LAYERS
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),  # a cached step's frame is not frame 0
        LayoutSizedRope(VGGT_ROPE, lambda a: getattr(a.entry(), "rope", None)),
    )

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
        return self.stream_layout(layout, device, past), device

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
        mask = BlockCausal(S, tokens.shape[-2])  # the causal layers need no dense mask

        def run_global(g: int, block: nn.Module, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
            if not cached:
                return block(x, pos=p, attn_mask=mask)
            out, past[g] = block(x, pos=p, past_key_values=past[g], use_cache=True)
            return out

        outputs = self.causal_blocks(tokens, pos, B, S, memory, run_global)
        return (outputs, agg.patch_start_idx, past) if cached else (outputs, agg.patch_start_idx)

