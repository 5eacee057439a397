"""What avggt needs to know about a model family, in one object per family."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ..config import AVGGTConfig
from ..selection import Layout


class FamilyAdapter:
    """Where a family's global blocks are, how its layers read positions, how its attention
    builds ``q, k, v``, and how a call's token layout follows from the entry method's inputs.

    Subclasses set ``family`` (default preset name), ``entry_method`` (the method of the
    entry module that runs the trunk) and ``pos_name`` (the keyword that carries positions).
    """

    family: str
    entry_method: str
    pos_name: str

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        raise NotImplementedError

    def __init__(self, model: nn.Module) -> None:
        self.model = model

    def family_of(self) -> str:
        return self.family

    def entry(self) -> nn.Module:
        """The module whose ``entry_method`` runs the whole trunk."""
        raise NotImplementedError

    def global_blocks(self) -> list[nn.Module]:
        """The global-attention blocks in depth order (global index ``g``)."""
        raise NotImplementedError

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        """The layout and device of one call of the entry method."""
        raise NotImplementedError

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig) -> Any:
        """Run the entry method; a family may run a leaner equivalent (see ``keep_intermediates``)."""
        return method(*args, **kwargs)

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        """``q, k, v`` as ``[B, heads, N, head_dim]``, exactly as the family's attention feeds its softmax."""
        raise NotImplementedError

    def block_pos(self, args: tuple, kwargs: dict[str, Any]) -> torch.Tensor | None:
        """Positions passed to a block's ``forward(x, <pos>)``."""
        return kwargs[self.pos_name] if self.pos_name in kwargs else (args[0] if args else None)

    def attention_pos(self, args: tuple, kwargs: dict[str, Any]) -> torch.Tensor | None:
        """Positions passed to an attention's ``forward``; by default as for blocks."""
        return self.block_pos(args, kwargs)

    def image_layout(self, images: torch.Tensor) -> Layout:
        """The layout of a call on ``images [B, S, 3, H, W]`` (or ``[S, 3, H, W]``)."""
        if images.ndim == 4:
            images = images.unsqueeze(0)
        B, S, _, H, W = images.shape
        entry = self.entry()
        return self.grid_layout(B, S, H, W, entry.patch_start_idx, entry.patch_size)

    def grid_layout(self, batch: int, frames: int, height: int, width: int, specials: int, patch: int) -> Layout:
        if height % patch or width % patch:
            raise ValueError(
                f"image size {height}x{width} is not a multiple of the patch size {patch}; "
                f"resize the images so both sides are multiples of {patch} (for example 518x392)"
            )
        return Layout(batch=batch, frames=frames, grid=(height // patch, width // patch), specials=specials)
