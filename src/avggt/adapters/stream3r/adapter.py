"""STream3R (NIRVANALAN/STream3R): VGGT's aggregator whose global layers run in one of three
modes, ``"full"`` (no mask), ``"causal"`` or ``"window"`` (a float mask over frames), or a
frame a call with a key/value cache (``kv_cache`` entries, appended inside the attention)."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ...causal import CAUSAL_LAYERS, BlockCausal, CausalCalls, FrameWindow, LayerCache, StreamStart
from ...config import AVGGTConfig
from ...selection import Layout
from ...trunk import trunk_inputs
from ..parts import Swap
from ..parts.causal import CausalAggregator
from ..parts.first_frame import FirstFrameTrunkStart
from ..parts.rope import VGGT_ROPE, LayoutSizedRope

CALL_PARAMS = ("pos", "attn_mask", "kv_cache")  # Block.forward and Attention.forward, after x
ENTRY_PARAMS = ("images", "mode", "kv_cache_list")  # STreamAggregator.forward
MODES = ("causal", "window", "full")
CAUSAL = FrameWindow()
MASK_WINDOW = FrameWindow(anchors=1, recent=4)  # the "window" mask: frame 0, frames max(1, t-4)..t
CACHE_WINDOW = FrameWindow(anchors=1, recent=5)  # StreamSession's trimmed cache: frame 0 and the last 5 frames, then this one
CALLS = CausalCalls(cache="kv_cache", flag=None, windows=(CAUSAL, MASK_WINDOW), full_without_mask=True)


def is_empty(entry: Any) -> bool:
    """Whether a cache entry is upstream's empty one (``[None, None]``, or ``None``)."""
    return entry is None or (isinstance(entry, list) and len(entry) == 2 and entry[0] is None and entry[1] is None)


class STream3RAdapter(CausalAggregator):
    family = "stream3r"
    pos_name = "pos"
    block_params = CALL_PARAMS
    attention_params = CALL_PARAMS
    patched_layers = CAUSAL_LAYERS
    causal_calls = CALLS
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),  # a cached step's frame is frame 0 only while the cache is empty
        LayoutSizedRope(VGGT_ROPE, lambda a: getattr(a.entry(), "rope", None)),
    )

    def _entry_args(self, args: tuple, kwargs: dict[str, Any]) -> tuple[torch.Tensor, str, list | None]:
        bound = dict(zip(ENTRY_PARAMS, args), **kwargs)
        mode = bound.get("mode", "causal")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(map(repr, MODES))}; got {mode!r}")
        return bound.get("images"), mode, bound.get("kv_cache_list")

    def runs_entry(self, args: tuple, kwargs: dict[str, Any]) -> bool:
        return self._entry_args(args, kwargs)[2] is not None

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        """The whole sequence's layout; for a cached step, one frame numbered after the frames
        its cache has seen (checked: another model's, setting's or mode's cache, or a frame of
        another size, is refused here, before any work)."""
        layout, device = super().call_layout(args, kwargs)
        _, mode, past = self._entry_args(args, kwargs)
        if past is None:
            return layout, device
        if mode == "full":
            raise ValueError("mode='full' lets every frame see every other, which a cache of the frames so far cannot "
                             "give; a cached step runs mode 'causal' or 'window' (as upstream's StreamSession)")
        entries = [None if is_empty(e) else e for e in past] if isinstance(past, list) else past
        start = f"[[None, None]] * {len(self.global_blocks())}"
        return self.stream_layout(layout, device, entries, self.cache_window(mode), "kv_cache_list", start), device

    @staticmethod
    def cache_window(mode: str) -> FrameWindow:
        """The earlier frames a cached step of ``mode`` sees (StreamSession's trim in ``"window"``)."""
        return CACHE_WINDOW if mode == "window" else CAUSAL

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """A cached step, or the whole sequence under ``"heads"``: upstream's entry builds the
        tokens and positions (asked in mode ``"full"``, so it builds no mask), then the block
        loop runs here. Each global block gets its mode's mask by name
        (:class:`avggt.causal.BlockCausal`, no dense ``[S*P, S*P]`` tensor) or its cache entry
        (on frame 0, :class:`avggt.causal.StreamStart` with the mode's window), whose
        successor is written into the list, as upstream's loop does. Under ``"heads"`` only
        the outputs the heads read are kept (``None`` elsewhere)."""
        images, mode, past = self._entry_args(args, kwargs)
        agg = self.entry()
        tokens, pos = trunk_inputs(method, (images,), {"mode": "full"}, self.first_block())
        B, S = images.shape[:2]
        mask = None if mode == "full" else BlockCausal(S, tokens.shape[-2], MASK_WINDOW if mode == "window" else CAUSAL)

        def run_global(g: int, block: nn.Module, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
            if past is None:
                return block(x, pos=p, attn_mask=mask)
            entry = past[g] if isinstance(past[g], LayerCache) else StreamStart(self.cache_window(mode))
            out, past[g] = block(x, pos=p, kv_cache=entry)
            return out

        outputs = self.causal_blocks(tokens, pos, B, S, memory, run_global)
        return (outputs, agg.patch_start_idx) if past is None else (outputs, agg.patch_start_idx, past)
