"""VGGT-Omega (facebookresearch/vggt-omega): ``model.aggregator`` runs 24 frame blocks and 24
inter-frame blocks; the inter-frame blocks of type "global" (19 of them) are the global
layers, those of type "register" (only special tokens attend across frames) stay as they are."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ..config import AVGGTConfig
from .base import CrossFrameAttention, FamilyAdapter
from .vggt import VGGTAdapter


class VGGTOmegaAdapter(VGGTAdapter):
    """As VGGT (an aggregator entry, frame 0's own camera and register tokens, a camera head
    across frames) but for its blocks: ``SelfAttentionBlock.forward(x_or_x_list,
    rope_or_rope_list=None)`` and ``SelfAttention.forward(x, attn_bias=None, rope=None)``,
    called with no positions at all in inter-frame layers; a key projection without bias
    (its ``qkv`` applies that, so q/k/v come from calling it); no RoPE there; patch size 16;
    upstream already keeps only the outputs its heads read."""

    family = "vggt_omega"
    pos_name = "rope_or_rope_list"
    block_params = ("rope_or_rope_list",)
    attention_params = ("attn_bias", "rope")
    none_params = ("rope_or_rope_list", "attn_bias", "rope")
    lookalikes: dict[str, str] = {}
    aggregator_attributes = ("frame_blocks", "inter_frame_blocks", "inter_frame_attention_types", "patch_token_start", "patch_size")
    layout = "an Aggregator whose inter_frame_attention_types are 'global' (at least one) or 'register'"
    inter_frame_types = ("global", "register")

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

    def extra_swaps(self, config: AVGGTConfig) -> list[tuple[nn.Module, type]]:
        return super().extra_swaps(config) + [(b.attn, CrossFrameAttention) for b in self.register_blocks()]

    def frame_parallel_refusal(self) -> str | None:
        if isinstance(getattr(self.model, "text_alignment_head", None), nn.Module):
            return ("its text-alignment head (enable_alignment=True) attends across the camera and register tokens of "
                    "every frame and returns one embedding a scene, with no frame axis to split; run it frame-parallel "
                    "without that head (enable_alignment=False, or model.text_alignment_head = None), or in one process")
        return None

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig) -> Any:
        return FamilyAdapter.run_entry(self, method, args, kwargs, config)
