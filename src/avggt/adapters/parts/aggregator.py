"""The shared base of the families whose trunk is an aggregator (VGGT's, VGGT-Omega's):
``model.aggregator`` (or the aggregator itself) is the entry, frame 0 has its own camera
and register tokens, and upstream's entry can be run a chunk of frames at a time."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ...memory.chunks import Pieces, row_chunks
from ...memory.storage import store_for
from ...trunk import trunk_inputs
from ..base import FamilyAdapter

# The stand-in keywords (avggt.testing.vggt's) of a model built as VGGT-1B: DINOv2-L-sized
# encoder, 1024 wide and 16 heads, DPT heads of 256, a 4-block camera head; its released size.
VGGT_1B_SIZES = dict(embed_dim=1024, num_heads=16, encoder_depth=24, head_features=256,
                     head_channels=(256, 512, 1024, 1024), head_hidden=32, camera_depth=4, camera_heads=16)


class AggregatorAdapter(FamilyAdapter):
    """An aggregator entry, found by ``aggregator_attributes`` on the model or its
    ``entry_name`` attribute (``aggregator``). ``positions_per_frame``: whether the entry
    builds the first block's positions a frame at a time (``[B*S, P, 2]``) rather than one
    table for every frame. ``special_tokens``: the entry's parameters ``(1, 2, n, C)`` that
    give frame 0 its own special tokens (index 0) and every later frame the others, in the
    order they open a frame."""

    entry_method = "forward"
    entry_name = "aggregator"
    aggregator_attributes: tuple[str, ...]
    positions_per_frame = True
    special_tokens = ("camera_token", "register_token")

    @classmethod
    def is_aggregator(cls, module: nn.Module) -> bool:
        return all(hasattr(module, name) for name in cls.aggregator_attributes)

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        aggregator = getattr(model, cls.entry_name, None)
        return cls.is_aggregator(model) or (isinstance(aggregator, nn.Module) and cls.is_aggregator(aggregator))

    def entry(self) -> nn.Module:
        return self.model if self.is_aggregator(self.model) else getattr(self.model, self.entry_name)

    def first_block(self) -> nn.Module:
        """The block upstream's entry runs first (where the trunk's inputs are taken)."""
        raise NotImplementedError

    def later_frame_specials(self) -> torch.Tensor:
        """``[1, n, C]``: the first ``n`` special tokens of every frame but frame 0 (the camera
        and register tokens; special tokens after them, such as prior tokens, are not frame 0's own)."""
        agg = self.entry()
        return torch.cat([getattr(agg, name)[:, 1] for name in self.special_tokens], dim=1)

    def inputs_in_chunks(self, method, images: torch.Tensor, size: int, memory: str) -> tuple[torch.Tensor, Any]:
        """The trunk's tokens ``[B*S, P, C]`` and positions from upstream's entry run on
        ``size`` frames at a time, each chunk moved to the device as it is read, so the
        images may stay in host memory and only a chunk's normalised copy and patch
        embedding exist at once. Exact: the entry works on each frame alone but for frame
        0's special tokens, which the first block's :class:`~.first_frame.FirstFrameTrunkStart`
        puts right on a chunk that does not start at frame 0. Positions the entry builds for
        every frame alike (not ``positions_per_frame``) are any chunk's."""
        B, S = images.shape[:2]
        entry, start = self.entry(), self.first_block()
        store = store_for(self.model, memory)
        pieces, pos = Pieces(S, 1), None
        for rows in row_chunks(S, size):
            tokens, part_pos = trunk_inputs(method, (store.to_device(images[:, rows], entry),), {}, start, first=rows.start)
            frames = [tokens, part_pos] if self.positions_per_frame else [tokens]
            n = rows.stop - rows.start
            pieces.add(rows, [t if t is None else t.reshape(B, n, -1, t.shape[-1]) for t in frames])
            if not self.positions_per_frame:
                pos = part_pos  # the same for every chunk
        tokens, *frame_pos = pieces.result()
        if frame_pos and frame_pos[0] is not None:
            pos = frame_pos[0].reshape(B * S, -1, frame_pos[0].shape[-1])
        return tokens.reshape(B * S, -1, tokens.shape[-1]), pos
