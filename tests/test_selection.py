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
    assert select_tokens(layout, (2, 2), (0,)).kept is select_tokens(layout, (2, 2), (0,)).kept
    assert select_tokens(layout, (2, 2), ()).kept is not select_tokens(layout, (2, 2), (0,)).kept


def test_unknown_rule_is_named():
    with pytest.raises(ValueError, match="selection must be one of 'grid', 'random', 'norm_high', 'norm_low', 'cell_mean'"):
        select_tokens(Layout(1, 1, (2, 2), 5), (1, 1), (), "voronoi")


# ---- the other selection rules ------------------------------------------------------------

from avggt import subsampled_attention  # noqa: E402
from avggt.selection import prepare_tokens, random_keep_mask  # noqa: E402
from oracle import dense_sga  # noqa: E402

VARIANT = Layout(batch=2, frames=3, grid=(5, 7), specials=5)
STRIDES = (2, 3)


def windows_loop(layout, strides):
    """(frame, [member token indices]) of every window, raster order inside."""
    n_h, n_w = layout.grid
    out = []
    for f in range(layout.frames):
        for wr in range(0, n_h, strides[0]):
            for wc in range(0, n_w, strides[1]):
                members = [f * layout.tokens_per_frame + layout.specials + r * n_w + c
                           for r in range(wr, min(wr + strides[0], n_h)) for c in range(wc, min(wc + strides[1], n_w))]
                out.append((f, members))
    return out


def test_random_rule_keeps_one_patch_per_window_reproducibly():
    a = random_keep_mask(VARIANT, STRIDES, (0,), torch.device("cpu"), seed=1)
    assert torch.equal(a, random_keep_mask(VARIANT, STRIDES, (0,), torch.device("cpu"), seed=1))
    assert not torch.equal(a, random_keep_mask(VARIANT, STRIDES, (0,), torch.device("cpu"), seed=2))
    flat = a.reshape(-1)
    for f, members in windows_loop(VARIANT, STRIDES):
        assert flat[members].sum() == (len(members) if f == 0 else 1)
    assert flat.reshape(3, -1)[:, :5].all()
    grid = select_tokens(VARIANT, STRIDES, (0,))
    assert select_tokens(VARIANT, STRIDES, (0,), "random", "cpu", 1).kept.numel() == grid.kept.numel()
    shard = random_keep_mask(Layout(2, 2, (5, 7), 5, frame_offset=1), STRIDES, (0,), torch.device("cpu"), seed=1)
    assert torch.equal(shard, a[1:])


def qkv(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(2, 2, VARIANT.num_tokens, 8, generator=gen, dtype=torch.float64) for _ in range(3)]


def run_rule(rule, q, k, v, whole=()):
    sel = select_tokens(VARIANT, STRIDES, whole, rule)
    q2, k2, v2, restore = prepare_tokens(rule, q, k, v, VARIANT, STRIDES, whole)
    return restore(subsampled_attention(q2, k2, v2, sel.kept, sel.dropped, mean_weight="count", backend="sdpa"))


@pytest.mark.parametrize("rule,pick", [("norm_high", max), ("norm_low", min)])
def test_norm_rules_keep_the_extreme_key_of_each_window(rule, pick):
    q, k, v = qkv()
    out = run_rule(rule, q, k, v, whole=(0,))
    for b in range(2):
        keep = torch.zeros(VARIANT.num_tokens, dtype=torch.bool)
        for f in range(VARIANT.frames):
            keep[f * VARIANT.tokens_per_frame : f * VARIANT.tokens_per_frame + 5] = True
        norms = k[b].pow(2).sum(dim=(0, 2))
        for f, members in windows_loop(VARIANT, STRIDES):
            chosen = members if f == 0 else [pick(members, key=lambda t: norms[t].item())]
            keep[chosen] = True
        want = dense_sga(q[b : b + 1], k[b : b + 1], v[b : b + 1], keep, count=True)
        torch.testing.assert_close(out[b : b + 1], want, atol=1e-12, rtol=1e-10)


def test_cell_mean_puts_each_windows_mean_at_its_grid_patch():
    q, k, v = qkv(1)
    out = run_rule("cell_mean", q, k, v)
    pooled_k, pooled_v = k.clone(), v.clone()
    for _, members in windows_loop(VARIANT, STRIDES):
        pooled_k[:, :, members[0]] = k[:, :, members].mean(2)
        pooled_v[:, :, members[0]] = v[:, :, members].mean(2)
    keep = ~select_tokens(VARIANT, STRIDES, ()).dropped
    torch.testing.assert_close(out, dense_sga(q, pooled_k, pooled_v, keep, count=True), atol=1e-12, rtol=1e-10)


def test_a_rule_registered_again_replaces_the_cached_split():
    from avggt import register_selection
    from avggt.selection import grid_keep_mask

    layout = Layout(batch=1, frames=2, grid=(3, 5), specials=1)
    register_selection("test_again")(grid_keep_mask)
    first = select_tokens(layout, (2, 2), (), "test_again")
    assert first.kept.numel() == 2 * (1 + 6) and sum(c.numel() for c in first.kept_in_chunks(7)) == 14
    keep_late = lambda layout, strides, whole, device, seed=0: torch.arange(layout.frames * layout.tokens_per_frame).reshape(layout.frames, -1) >= 18  # noqa: E731
    register_selection("test_again")(keep_late)  # as many kept (14), other ones: the chunks must follow
    again = select_tokens(layout, (2, 2), (), "test_again")
    assert again.kept.tolist() == list(range(18, 32))
    assert torch.cat([c + 7 * i for i, c in enumerate(again.kept_in_chunks(7))]).tolist() == again.kept.tolist()
