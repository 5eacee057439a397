"""The aggregator of VGGT and StreamVGGT: ``frame_blocks`` and ``global_blocks`` alternating
in ``aa_order``, attentions that project ``q, k, v`` in one ``qkv`` layer, norm q and k, and
rotate them with the aggregator's RoPE."""

from __future__ import annotations

import torch
from torch import nn

from .aggregator import AggregatorAdapter


class AlternatingAggregator(AggregatorAdapter):
    """An aggregator whose frame and global blocks alternate (``aa_order``)."""

    aggregator_attributes = ("frame_blocks", "global_blocks", "patch_start_idx", "patch_size")
    layout = "an Aggregator whose frame_blocks and global_blocks alternate (aa_order ['frame', 'global'] or ['global', 'frame'])"

    def refusal(self) -> str | None:
        order = list(getattr(self.entry(), "aa_order", ["frame", "global"]))
        if sorted(order) != ["frame", "global"]:
            return f"its aggregator runs aa_order={order}, not frame and global blocks alternating; avggt supports {self.layout}"
        return super().refusal()

    def global_blocks(self) -> list[nn.Module]:
        return list(self.entry().global_blocks)

    def first_block(self) -> nn.Module:
        agg = self.entry()
        return {"frame": agg.frame_blocks[0], "global": agg.global_blocks[0]}[agg.aa_order[0]]

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, _ = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if attn.rope is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v
