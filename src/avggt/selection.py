"""Token layout of one call and the choice of kept keys for subsampled global attention.

The kept set depends only on the layout (frames, patch grid, special tokens), the strides
and which frames stay whole, so it is built once, vectorised on the device, and cached.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import torch


@dataclass(frozen=True)
class Layout:
    """Tokens of one call: ``batch`` scenes, each ``frames`` rows of ``specials + n_h * n_w`` tokens.

    ``frame_offset`` is the index of the first frame when the call holds a contiguous shard
    of a longer sequence, so rules about particular frames (the first frame kept whole) hold
    in the numbering of the whole sequence.
    """

    batch: int
    frames: int
    grid: tuple[int, int]
    specials: int
    frame_offset: int = 0

    @property
    def tokens_per_frame(self) -> int:
        return self.specials + self.grid[0] * self.grid[1]

    @property
    def num_tokens(self) -> int:
        """Tokens per scene in a global layer (``S * P``)."""
        return self.frames * self.tokens_per_frame

    def describe(self) -> str:
        n_h, n_w = self.grid
        return (
            f"{self.batch} scene(s) x {self.frames} frames x ({self.specials} special + "
            f"{n_h}x{n_w} patch) = {self.num_tokens} tokens per scene"
        )


@dataclass(frozen=True)
class Selection:
    """Kept key indices (sorted, into one scene's ``S * P`` tokens) and the dropped-token mask."""

    kept: torch.Tensor
    dropped: torch.Tensor

    @property
    def num_dropped(self) -> int:
        return self.dropped.numel() - self.kept.numel()


SelectionRule = Callable[[Layout, tuple[int, int], tuple[int, ...], torch.device], torch.Tensor]
_RULES: dict[str, SelectionRule] = {}


def register_selection(name: str) -> Callable[[SelectionRule], SelectionRule]:
    """Register a rule that returns the ``[S, P]`` bool keep-mask of a layout."""

    def add(rule: SelectionRule) -> SelectionRule:
        _RULES[name] = rule
        return rule

    return add


def selection_rules() -> tuple[str, ...]:
    return tuple(_RULES)


@register_selection("grid")
def grid_keep_mask(
    layout: Layout, strides: tuple[int, int], whole_frames: tuple[int, ...], device: torch.device
) -> torch.Tensor:
    """Keep all specials, the first patch of every ``s_h x s_w`` window, and whole frames."""
    n_h, n_w = layout.grid
    s_h, s_w = strides
    cell = torch.arange(n_h * n_w, device=device)
    patch_keep = ((cell // n_w) % s_h == 0) & ((cell % n_w) % s_w == 0)
    frame_keep = torch.cat([torch.ones(layout.specials, dtype=torch.bool, device=device), patch_keep])
    keep = frame_keep.expand(layout.frames, -1).clone()
    local = [f - layout.frame_offset for f in whole_frames if 0 <= f - layout.frame_offset < layout.frames]
    keep[local] = True
    return keep


@functools.lru_cache(maxsize=64)
def select_tokens(
    layout: Layout,
    strides: tuple[int, int],
    whole_frames: tuple[int, ...] = (),
    rule: str = "grid",
    device: torch.device | str = "cpu",
) -> Selection:
    """The kept/dropped split of ``layout`` under ``rule``; cached, so callers must not modify it."""
    if rule not in _RULES:
        raise ValueError(f"selection must be one of {', '.join(map(repr, _RULES))}; got {rule!r}")
    keep = _RULES[rule](layout, strides, whole_frames, torch.device(device)).reshape(-1)
    return Selection(kept=keep.nonzero().squeeze(1), dropped=~keep)
