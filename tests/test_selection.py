"""The kept set of the grid rule against a token-by-token loop."""

import math

import pytest
import torch

from avggt import Layout, select_tokens
from oracle import kept_mask_loop


@pytest.mark.parametrize("grid", [(4, 4), (5, 7), (37, 28), (1, 3)])
@pytest.mark.parametrize("strides", [(1, 1), (1, 2), (2, 2), (2, 3), (3, 3), (3, 2)])
@pytest.mark.parametrize("frames,whole", [(1, ()), (3, (0,)), (4, ())])
def test_grid_rule_matches_loop(grid, strides, frames, whole):
    layout = Layout(batch=1, frames=frames, grid=grid, specials=5)
    sel = select_tokens(layout, strides, whole)
    keep = kept_mask_loop(frames, grid, 5, strides, whole)
    assert torch.equal(sel.dropped, ~keep)
    assert torch.equal(sel.kept, keep.nonzero().squeeze(1))
    per_frame = math.ceil(grid[0] / strides[0]) * math.ceil(grid[1] / strides[1])
    whole_count = len(whole) * grid[0] * grid[1] + (frames - len(whole)) * per_frame
    assert sel.kept.numel() == frames * 5 + whole_count
    assert sel.num_dropped == layout.num_tokens - sel.kept.numel()


def test_frame_offset_numbers_frames_in_the_whole_sequence():
    """A shard starting at frame 3 does not hold frame 0, so none of its frames stays whole."""
    shard = Layout(batch=1, frames=2, grid=(4, 4), specials=5, frame_offset=3)
    sel = select_tokens(shard, (2, 2), (0,))
    assert torch.equal(sel.dropped, ~kept_mask_loop(2, (4, 4), 5, (2, 2), (0,), frame_offset=3))
    first = select_tokens(Layout(batch=1, frames=2, grid=(4, 4), specials=5), (2, 2), (0,))
    assert first.num_dropped < sel.num_dropped


def test_selection_is_cached_per_layout():
    layout = Layout(batch=2, frames=3, grid=(5, 7), specials=5)
    assert select_tokens(layout, (2, 2), (0,)) is select_tokens(layout, (2, 2), (0,))
    assert select_tokens(layout, (2, 2), ()) is not select_tokens(layout, (2, 2), (0,))


def test_unknown_rule_is_named():
    with pytest.raises(ValueError, match="selection must be one of 'grid'"):
        select_tokens(Layout(1, 1, (2, 2), 5), (1, 1), (), "random")
