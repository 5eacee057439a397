"""The aggregator of VGGT and StreamVGGT: ``frame_blocks`` and ``global_blocks`` alternating
in ``aa_order`` (or, for a trunk whose loop fixes the order in code, ``fixed_order``), attentions that project ``q, k, v`` in one ``qkv`` layer, norm q and k, and
rotate them with the aggregator's RoPE; and the heads both put on it (DPT heads that read
some of its outputs, a camera head that reads the last)."""

from __future__ import annotations

import torch
from torch import nn

from ...memory.pieces import heads_outside, reads_layers
from .aggregator import AggregatorAdapter

DPT_LAYERS = (4, 11, 17, 23)


class AlternatingAggregator(AggregatorAdapter):
    """An aggregator whose frame and global blocks alternate (``aa_order``). A trunk whose
    loop runs them in an order fixed in code, with no ``aa_order``, sets ``fixed_order`` and
    its own ``aggregator_attributes`` (without ``aa_order``). ``qk_in_v_dtype``: the
    attention casts the normed q and k to v's dtype before RoPE (as under autocast, where
    the norms run in float32)."""

    aggregator_attributes = ("frame_blocks", "global_blocks", "aa_order", "patch_start_idx", "patch_size")
    layout = "an Aggregator whose frame_blocks and global_blocks alternate (aa_order ['frame', 'global'] or ['global', 'frame'])"
    fixed_order: tuple[str, ...] = ()
    qk_in_v_dtype = False

    def block_order(self) -> list[str]:
        """The kinds of block one step of the trunk's loop runs, in order."""
        return list(self.fixed_order or self.entry().aa_order)

    def refusal(self) -> str | None:
        order = self.block_order()
        if sorted(order) != ["frame", "global"]:
            return f"its aggregator runs aa_order={order}, not frame and global blocks alternating; avggt supports {self.layout}"
        return super().refusal()

    def global_blocks(self) -> list[nn.Module]:
        return list(self.entry().global_blocks)

    def first_block(self) -> nn.Module:
        agg = self.entry()
        return {"frame": agg.frame_blocks[0], "global": agg.global_blocks[0]}[self.block_order()[0]]

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, _ = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if self.qk_in_v_dtype:
            q, k = q.to(v.dtype), k.to(v.dtype)
        if attn.rope is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v

    def head_layers(self) -> set[int]:
        """Aggregator outputs the heads read: each DPT head's ``intermediate_layer_idx``
        (upstream's default 4, 11, 17, 23 when no head says) and the last (camera head)."""
        entry = self.entry()
        read = [set(m.intermediate_layer_idx) for m in heads_outside(self.model, entry, reads_layers)]
        return (set().union(*read) if read else set(DPT_LAYERS)) | {len(entry.global_blocks) - 1}
