"""VGGT-Omega (facebookresearch/vggt-omega): ``model.aggregator`` runs 24 frame blocks and 24
inter-frame blocks; the inter-frame blocks of type "global" (19 of them) are the global
layers, those of type "register" (only special tokens attend across frames) stay as they are."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ...config import AVGGTConfig
from ...memory.offers import offered
from ...memory.storage import store_for
from ...modes import CHUNKED_MODES
from ...trunk import TrunkRun
from ..parts import Swap
from ..parts.aggregator import AggregatorAdapter
from ..parts.cross_frame import CrossFrameAttention, GatheredSpecialsHead
from ..parts.first_frame import FirstFrameTrunkStart


class _RegisterStep:
    """A "register" inter-frame layer as upstream's aggregator runs it on ``[B, S*P, C]``:
    the block on the camera and register tokens of every frame, the patches passed by;
    written into the tensor :class:`avggt.trunk.TrunkRun` offers (its own input, or its
    half of a kept output) where there is one."""

    def __init__(self, block: nn.Module, batch: int, frames: int, specials: int) -> None:
        self.block, self.batch, self.frames, self.specials = block, batch, frames, specials

    def __call__(self, tokens: torch.Tensor, **block_kwargs: Any) -> torch.Tensor:
        B, S, n = self.batch, self.frames, self.specials
        frames = tokens.view(B, S, -1, tokens.shape[-1])
        specials = self.block(frames[:, :, :n].reshape(B, S * n, -1), None).view(B, S, n, -1)
        out = offered(self, tokens)
        if out is None:
            out = torch.empty_like(tokens)
        into = out.view(frames.shape)
        if out is not tokens:
            into[:, :, n:] = frames[:, :, n:]
        into[:, :, :n] = specials
        return out


class VGGTOmegaAdapter(AggregatorAdapter):
    """VGGT's sibling (an aggregator entry, frame 0's own camera and register tokens, a
    camera head across frames) with its own blocks: ``SelfAttentionBlock.forward(x_or_x_list,
    rope_or_rope_list=None)`` and ``SelfAttention.forward(x, attn_bias=None, rope=None)``,
    called with no positions at all in inter-frame layers; a key projection without bias
    (its ``qkv`` applies that, so q/k/v come from calling it); no RoPE there; patch size 16;
    upstream already keeps only the outputs its heads read."""

    family = "vggt_omega"
    pos_name = "rope_or_rope_list"
    block_params = ("rope_or_rope_list",)
    attention_params = ("attn_bias", "rope")
    none_params = ("rope_or_rope_list", "attn_bias", "rope")
    attention_pos_name = "rope"
    positions_per_frame = False  # one RoPE table (sin, cos) for every frame
    aggregator_attributes = ("frame_blocks", "inter_frame_blocks", "inter_frame_attention_types", "patch_token_start", "patch_size")
    layout = "an Aggregator whose inter_frame_attention_types are 'global' (at least one) or 'register'"
    inter_frame_types = ("global", "register")
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),
        Swap(GatheredSpecialsHead, lambda a: [getattr(a.model, "camera_head", None)]),  # the camera head reads every frame
        Swap(CrossFrameAttention, lambda a: [b.attn for b in a.register_blocks()]),  # only special tokens attend across frames
    )

    def refusal(self) -> str | None:
        unknown = sorted(set(self.entry().inter_frame_attention_types) - set(self.inter_frame_types))
        if unknown:
            return f"its aggregator has inter-frame blocks of type {', '.join(map(repr, unknown))}, which avggt does not know; it supports {self.layout}"
        return super().refusal()

    def global_blocks(self) -> list[nn.Module]:
        agg = self.entry()
        return [b for b, kind in zip(agg.inter_frame_blocks, agg.inter_frame_attention_types) if kind == "global"]

    def register_blocks(self) -> list[nn.Module]:
        agg = self.entry()
        return [b for b, kind in zip(agg.inter_frame_blocks, agg.inter_frame_attention_types) if kind == "register"]

    def specials(self) -> int:
        return self.entry().patch_token_start

    def first_block(self) -> nn.Module:
        return self.entry().frame_blocks[0]

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: Any) -> tuple[torch.Tensor, ...]:
        B, N, C = x.shape
        q, k, v = (t.transpose(1, 2) for t in attn.qkv(x).reshape(B, N, 3, attn.num_heads, C // attn.num_heads).unbind(2))
        if attn.use_qk_norm:
            q, k = attn.q_norm(q), attn.k_norm(k)
        return q, k.to(q.dtype), v.to(q.dtype)

    def frame_parallel_refusal(self) -> str | None:
        if isinstance(getattr(self.model, "text_alignment_head", None), nn.Module):
            return ("its text-alignment head (enable_alignment=True) attends across the camera and register tokens of "
                    "every frame and returns one embedding a scene, with no frame axis to split; run it frame-parallel "
                    "without that head (enable_alignment=False, or model.text_alignment_head = None), or in one process")
        return None

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """Upstream's aggregator, which keeps only the outputs its heads read anyway; in the
        chunked modes its loop runs here, each output its heads read (``[frame |
        inter-frame]``, its ``cached_layer_indices``) written where the memory mode keeps it
        as its halves are made (:class:`avggt.trunk.TrunkRun`), each block writing over its
        input otherwise. Upstream's entry builds the tokens and RoPE tables a chunk of frames at a time."""
        if memory not in CHUNKED_MODES:
            return method(*args, **kwargs)
        agg = self.entry()
        keep = set(agg.cached_layer_indices)
        images = args[0] if args else kwargs["images"]
        tokens, rope = self.inputs_in_chunks(method, images, config.chunk_frames, memory)
        B, S = images.shape[:2]
        P, C = tokens.shape[1:]
        trunk = TrunkRun(memory, store_for(self.model, memory))
        outputs: list[torch.Tensor | None] = []
        for i, (frame, inter, kind) in enumerate(zip(agg.frame_blocks, agg.inter_frame_blocks, agg.inter_frame_attention_types)):
            kept = trunk.start() if i in keep else None
            across = inter if kind == "global" else _RegisterStep(inter, B, S, self.specials())
            for half, (block, shape, pos) in enumerate(((frame, (B * S, P), rope), (across, (B, S * P), None))):
                tokens, run = tokens.reshape(*shape, C), {self.pos_name: pos}
                if kept is None:
                    tokens = trunk.block(block, tokens, run)
                else:
                    tokens, kept = trunk.kept(block, tokens, run, kept, half, (B, S, P, C))
            outputs.append(None if kept is None else trunk.joined(kept))
        trunk.finish(tokens.device)
        return outputs, agg.patch_token_start
