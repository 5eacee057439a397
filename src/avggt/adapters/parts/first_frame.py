"""Frame 0's own special tokens: families whose first frame gets special tokens of its own
(VGGT's camera and register tokens, DA3's camera token) give the later frames' to the first
frame of a shard or chunk that does not start at the sequence's first frame."""

from __future__ import annotations

import torch

from ...context import STATE
from ...trunk import TrunkStart

class FirstFrameSpecials:
    """On the block where a family's frame-0 special tokens first take effect: where upstream
    ran on frames that do not start at the sequence's first frame (a shard of the frames,
    or a chunk of them, ``first`` frames into the call's), give the first of them the
    special tokens of the later frames (``adapter.later_frame_specials()``), as upstream
    gives them to every frame but frame 0."""

    def _avggt_first_frame(self, x: torch.Tensor, first: int = 0) -> torch.Tensor:
        call = STATE.call
        if call is None or call.layout.frame_offset + first == 0:
            return x
        layout = call.layout
        B, P = layout.batch, layout.tokens_per_frame
        frames = x.reshape(B, -1, P, x.shape[-1])
        later = call.state.adapter.later_frame_specials().to(x.dtype)  # [1, n, C], the later frames' first n specials
        opening = torch.cat([later.expand(B, -1, -1)[:, None], frames[:, :1, later.shape[1] :]], dim=2)
        return torch.cat([opening, frames[:, 1:]], dim=1).reshape(x.shape)

    def forward(self, x, *args, **kwargs):
        return super().forward(self._avggt_first_frame(x), *args, **kwargs)


class FirstFrameTrunkStart(TrunkStart, FirstFrameSpecials):
    """The first trunk block: it hands a trimmed forward the tokens upstream built
    (:class:`avggt.trunk.TrunkStart`); on a shard or a chunk of the frames, with the first
    frame's special tokens as :class:`FirstFrameSpecials` makes them."""

    def _avggt_trunk_tokens(self, x: torch.Tensor, first: int) -> torch.Tensor:
        return self._avggt_first_frame(x, first)
