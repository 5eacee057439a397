"""VGGT (facebookresearch/vggt): ``model.aggregator`` runs 24 frame/global block pairs."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..selection import Layout
from .base import FamilyAdapter


def _is_aggregator(module: nn.Module) -> bool:
    return all(hasattr(module, name) for name in ("frame_blocks", "global_blocks", "patch_start_idx", "patch_size"))


class VGGTAdapter(FamilyAdapter):
    family = "vggt"
    entry_method = "forward"
    pos_name = "pos"

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        aggregator = getattr(model, "aggregator", None)
        return _is_aggregator(model) or (isinstance(aggregator, nn.Module) and _is_aggregator(aggregator))

    def entry(self) -> nn.Module:
        return self.model if _is_aggregator(self.model) else self.model.aggregator

    def global_blocks(self) -> list[nn.Module]:
        return list(self.entry().global_blocks)

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        images = args[0] if args else kwargs["images"]
        if images.ndim != 5:
            raise ValueError(f"images must be [B, S, 3, H, W] at the aggregator; got shape {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        entry = self.entry()
        return self.grid_layout(B, S, H, W, entry.patch_start_idx, entry.patch_size), images.device

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, _ = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if attn.rope is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v
