"""pi3 and Pi3X (yyfz/Pi3): ``decode`` runs 36 decoder blocks, odd ones global (g = i // 2)."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ...config import AVGGTConfig
from ...context import STATE
from ...memory.offers import dispose
from ...memory.storage import store_for
from ...modes import CHUNKED_MODES
from ...selection import Layout
from ...trunk import TrunkRun, TrunkStart, trunk_inputs
from ..base import FamilyAdapter
from ..parts import Swap
from ..parts.rope import PI3_ROPE, LayoutSizedRope


class Pi3Adapter(FamilyAdapter):
    family = "pi3"
    entry_method = "decode"
    pos_name = "xpos"
    block_params = ("xpos",)  # BlockRope.forward(x, xpos=None)
    attention_params = ("attn_bias", "xpos")  # FlashAttentionRope.forward(x, attn_bias=None, xpos=None)
    none_params = ("attn_bias",)
    layout = "a decoder whose odd blocks are global (decode alternates frame and global blocks)"
    parts = (
        LayoutSizedRope(PI3_ROPE, lambda a: getattr(a.model, "rope", None)),
        Swap(TrunkStart, lambda a: [a.model.decoder[0]], when=lambda config: config.memory in CHUNKED_MODES),  # run_entry's loop
    )

    @classmethod
    def is_pi3(cls, model: nn.Module) -> bool:
        """pi3's structure: a decoder ModuleList run by ``decode``, register tokens, a patch size."""
        return all(hasattr(model, n) for n in ("decoder", "register_token", "patch_start_idx", "patch_size", "decode")) and isinstance(
            model.decoder, nn.ModuleList
        )

    @staticmethod
    def is_pi3x(model: nn.Module) -> bool:
        return any(c.__name__.startswith("Pi3X") for c in type(model).__mro__)

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        return cls.is_pi3(model) and not cls.is_pi3x(model)

    def entry(self) -> nn.Module:
        return self.model

    def global_blocks(self) -> list[nn.Module]:
        return list(self.model.decoder)[1::2]

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        names = ("hidden", "N", "H", "W")
        values = dict(zip(names, args))
        values.update({n: kwargs[n] for n in names if n in kwargs})
        hidden, N, H, W = (values[n] for n in names)
        B = hidden.shape[0] if hidden.ndim == 4 else hidden.shape[0] // N
        return self.grid_layout(B, N, H, W, self.model.patch_start_idx, self.model.patch_size), hidden.device

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """``decode``; in the chunked modes its block loop runs here, the last two blocks'
        outputs (what the heads read) written into their halves of the one output as they
        are made, where the mode keeps it (upstream holds both outputs and their ``cat``)."""
        if memory not in CHUNKED_MODES:
            return method(*args, **kwargs)
        start = self.model.decoder[0]
        tokens, pos = trunk_inputs(method, args, kwargs, start)
        dispose(self.model, args[0] if args else kwargs["hidden"], tokens)  # upstream's decode has copied it into tokens
        BN, P, C = tokens.shape
        shapes = ((BN, P), (STATE.call.layout.batch, -1))  # even blocks per frame, odd ones global
        blocks = list(self.model.decoder)
        trunk = TrunkRun(memory, store_for(self.model, memory))
        kept, last = trunk.start(), len(blocks) - 2
        for i, block in enumerate(blocks):
            tokens = tokens.reshape(*shapes[i % 2], C)
            run = {"xpos": None if pos is None else pos.reshape(*tokens.shape[:2], -1)}
            if i < last:
                tokens = trunk.block(block, tokens, run)
            else:
                tokens, kept = trunk.kept(block, tokens, run, kept, i - last, (BN, P, C))
        trunk.finish(tokens.device)
        return trunk.joined(kept), None if pos is None else pos.reshape(BN, P, -1)

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, C = x.shape
        qkv = attn.qkv(x).reshape(B, N, 3, attn.num_heads, C // attn.num_heads).transpose(1, 3)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        q, k = attn.q_norm(q).to(v.dtype), attn.k_norm(k).to(v.dtype)
        if attn.rope is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v


class Pi3XAdapter(Pi3Adapter):
    """Pi3X: pi3's decoder, and Pi3X's own ``decode``, which adds its pose conditions between
    blocks, runs in every mode (no loop of avggt's)."""

    family = "pi3x"
    parts = Pi3Adapter.parts[:1]  # its own decode runs: no trunk start to take

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        return cls.is_pi3(model) and cls.is_pi3x(model)

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        return method(*args, **kwargs)

    def frame_parallel_refusal(self) -> str | None:
        if isinstance(getattr(self.model, "metric_decoder", None), nn.Module):
            return ("Pi3X's metric decoder reads the tokens of every view for one metric scale a scene, which scales "
                    "all its points and poses; a shard would take its own; run it in one process")
        return None
