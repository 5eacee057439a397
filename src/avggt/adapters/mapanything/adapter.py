"""MapAnything (facebookresearch/map-anything): its trunk, UniCeption's
``MultiViewAlternatingAttentionTransformerIFR``, runs even layers as global attention."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ...selection import Layout
from ..base import SearchedEntryAdapter

ALTERNATING = "MultiViewAlternatingAttentionTransformer"  # the trunk class (and its IFR subclass) MapAnything builds


class MapAnythingAdapter(SearchedEntryAdapter):
    """Each view's own tokens come after its patches (``specials_last``); one scene scale
    token follows all views and only global layers see it (``extra``): it is always kept,
    attends like every query (to the kept keys, itself and the mean), and passes by G2F
    layers as it passes by upstream's per-view layers. The grid is the feature map's; there
    is no positional encoding, so a patched layer accepts only upstream's list of ``None``."""

    family = "mapanything"
    entry_method = "forward"
    pos_name = "xpos"
    block_params = ("xpos",)  # SelfAttentionBlock.forward(x, xpos=None)
    attention_params = ("xpos",)  # Attention.forward(x, xpos=None)
    entry_attributes = ("self_attention_blocks", "proj_embed", "distinguish_ref_and_non_ref_views")
    layout = f"UniCeption's {ALTERNATING}IFR trunk (even layers global, odd per view)"

    def global_blocks(self) -> list[nn.Module]:
        return list(self.entry().self_attention_blocks)[0::2]

    def refusal(self) -> str | None:
        trunk = type(self.entry())
        if not any(c.__name__.startswith(ALTERNATING) for c in trunk.__mro__):
            why = ("runs every layer as global attention, where the alternating layout avggt patches (even layers "
                   "global, t_early counted over those) would leave the odd ones dense"
                   if any(c.__name__.startswith("MultiViewGlobalAttentionTransformer") for c in trunk.__mro__)
                   else "is not the alternating-attention trunk whose layer layout avggt knows")
            return f"its trunk {trunk.__name__} ({trunk.__module__}) {why}; avggt supports {self.layout}"
        for g, block in enumerate(self.global_blocks()):
            attn = block.attn
            for flag in ("custom_positional_encoding", "use_scalable_softmax", "use_entropy_scaling"):
                if getattr(attn, flag, None):
                    return f"its global layer {g} uses {flag}, which avggt's patched layers do not implement"
        return super().refusal()

    def bind(self, where: Callable[[], str], kind: str, args: tuple, kwargs: dict[str, Any]) -> None:
        positions = super().bind(where, kind, args, kwargs)
        if isinstance(positions, (list, tuple)) and all(p is None for p in positions):
            return None
        if positions is not None:
            raise ValueError(f"avggt: {where()} received positions, which MapAnything's trunk never passes and it does not implement")
        return None

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        model_input = args[0] if args else kwargs["model_input"]
        features = model_input.features
        B, _, h, w = (int(n) for n in features[0].shape)
        per_view, scene = model_input.additional_input_tokens_per_view, model_input.additional_input_tokens
        layout = Layout(batch=B, frames=len(features), grid=(h, w), specials=0 if per_view is None else int(per_view[0].shape[2]),
                        specials_last=True, extra=0 if scene is None else int(scene.shape[2]))
        return layout, features[0].device

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: Any) -> tuple[torch.Tensor, ...]:
        B, N, _ = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        return attn.q_norm(q), attn.k_norm(k), v

    def frame_parallel_refusal(self) -> str:
        return ("its scene scale token takes part in every global layer of every view, and its inputs and outputs "
                "are per-view lists")
