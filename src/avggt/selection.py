"""Token layout of one call and the choice of kept keys for subsampled global attention.

The kept set depends only on the layout (frames, patch grid, special tokens), the strides
and which frames stay whole, so it is built once, vectorised, and cached per device.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch._subclasses.fake_tensor import unset_fake_temporarily


@dataclass(frozen=True)
class Layout:
    """Tokens of one call: ``batch`` scenes, each ``frames`` rows of ``specials + n_h * n_w``
    tokens (the specials first, or after the patches with ``specials_last``), then ``extra``
    tokens of the whole scene that only global layers see (MapAnything's scale token).

    ``frame_offset`` is the index of the first frame when the call holds a contiguous shard
    of a longer sequence, so rules about particular frames (the first frame kept whole) hold
    in the numbering of the whole sequence.
    """

    batch: int
    frames: int
    grid: tuple[int, int]
    specials: int
    frame_offset: int = 0
    specials_last: bool = False
    extra: int = 0

    @property
    def tokens_per_frame(self) -> int:
        return self.specials + self.grid[0] * self.grid[1]

    @property
    def patch_start(self) -> int:
        """Index of a frame's first patch token within the frame."""
        return 0 if self.specials_last else self.specials

    @property
    def num_tokens(self) -> int:
        """Tokens per scene in a global layer (``S * P`` and the extra tokens)."""
        return self.frames * self.tokens_per_frame + self.extra

    def is_patch(self, token: torch.Tensor) -> torch.Tensor:
        """Which of the token indices (into one scene's global layout) are patch tokens."""
        in_frame = token % self.tokens_per_frame - self.patch_start
        return (token < self.frames * self.tokens_per_frame) & (in_frame >= 0) & (in_frame < self.grid[0] * self.grid[1])

    def describe(self) -> str:
        n_h, n_w = self.grid
        where = "after" if self.specials_last else "before"
        extra = f" + {self.extra} scene token(s)" if self.extra else ""
        return (
            f"{self.batch} scene(s) x {self.frames} frames x ({self.specials} special {where} {n_h}x{n_w} patch)"
            f"{extra} = {self.num_tokens} tokens per scene"
        )


@dataclass(frozen=True)
class Selection:
    """Kept key indices (sorted, into one scene's ``S * P`` tokens) and the dropped-token mask."""

    kept: torch.Tensor
    dropped: torch.Tensor
    split: tuple = ()  # what it was built from: (layout, strides, whole_frames, rule, seed, device)

    @property
    def num_dropped(self) -> int:
        return self.dropped.numel() - self.kept.numel()

    def kept_in_chunks(self, size: int) -> tuple[torch.Tensor, ...]:
        """For consecutive chunks of ``size`` tokens, the kept indices each holds, counted
        from its first token: a constant of the layout, as ``kept`` is, so a caller that
        gathers them a chunk at a time reads no count from the device."""
        if not self.split:
            raise ValueError("this Selection was not made by select_tokens, so the layout its chunks come from is unknown")
        layout, *rest, device = self.split
        return _kept_in_chunks(layout, *rest, size, device=device)


SelectionRule = Callable[..., torch.Tensor]
_RULES: dict[str, SelectionRule] = {}


def register_selection(name: str) -> Callable[[SelectionRule], SelectionRule]:
    """Register a rule ``(layout, strides, whole_frames, device, seed) -> [S, P]`` bool
    keep-mask (frames numbered from ``layout.frame_offset`` in the whole sequence); a rule
    registered again under a name replaces the old one (register before compiling: a
    compiled graph holds the split it was traced with)."""

    def add(rule: SelectionRule) -> SelectionRule:
        if name in _RULES:
            _split.cache_clear()
            _kept_in_chunks.cache_clear()
        _RULES[name] = rule
        return rule

    return add


def selection_rules() -> tuple[str, ...]:
    """Every accepted ``selection``: layout rules, then the data-dependent ones."""
    return tuple(_RULES) + tuple(_DATA_RULES)


def _whole_frames(layout: Layout, whole_frames: tuple[int, ...]) -> list[int]:
    return [f - layout.frame_offset for f in whole_frames if 0 <= f - layout.frame_offset < layout.frames]


def _with_specials(patch_keep: torch.Tensor, layout: Layout, whole_frames: tuple[int, ...]) -> torch.Tensor:
    """``[S, n_h*n_w]`` patch keep-mask -> ``[S, P]`` with the specials and whole frames kept."""
    specials = torch.ones(layout.frames, layout.specials, dtype=torch.bool, device=patch_keep.device)
    keep = torch.cat([patch_keep, specials] if layout.specials_last else [specials, patch_keep], dim=1)
    keep[_whole_frames(layout, whole_frames)] = True
    return keep


@register_selection("grid")
def grid_keep_mask(
    layout: Layout, strides: tuple[int, int], whole_frames: tuple[int, ...], device: torch.device, seed: int = 0
) -> torch.Tensor:
    """Keep all specials, the first patch of every ``s_h x s_w`` window, and whole frames."""
    n_h, n_w = layout.grid
    s_h, s_w = strides
    cell = torch.arange(n_h * n_w, device=device)
    patch_keep = ((cell // n_w) % s_h == 0) & ((cell % n_w) % s_w == 0)
    return _with_specials(patch_keep.expand(layout.frames, -1), layout, whole_frames)


@register_selection("random")
def random_keep_mask(
    layout: Layout, strides: tuple[int, int], whole_frames: tuple[int, ...], device: torch.device, seed: int = 0
) -> torch.Tensor:
    """Keep one patch drawn at random (generator seeded with ``seed``) in every window of
    every frame; frames are drawn in the numbering of the whole sequence."""
    n_h, n_w = layout.grid
    s_h, s_w = strides
    rows, cols = -(-n_h // s_h), -(-n_w // s_w)
    gen = torch.Generator().manual_seed(seed)
    draws = torch.rand(layout.frame_offset + layout.frames, rows, cols, 2, generator=gen)[layout.frame_offset :]
    heights = (n_h - torch.arange(rows) * s_h).clamp(max=s_h)
    widths = (n_w - torch.arange(cols) * s_w).clamp(max=s_w)
    r = torch.arange(rows)[:, None] * s_h + (draws[..., 0] * heights[:, None]).long()
    c = torch.arange(cols)[None, :] * s_w + (draws[..., 1] * widths[None, :]).long()
    patch_keep = torch.zeros(layout.frames, n_h * n_w, dtype=torch.bool)
    patch_keep.scatter_(1, (r * n_w + c).reshape(layout.frames, -1), True)
    return _with_specials(patch_keep.to(device), layout, whole_frames)


def layout_constant(build: Callable[..., tuple[torch.Tensor, ...]]) -> Callable[..., tuple[torch.Tensor, ...]]:
    """Make ``build(layout, *rest) -> tensors`` (a pure function of Python values) cached,
    built with real CPU tensors and moved to ``device``, so that it works on ``meta`` and
    under ``FakeTensorMode``, and ``torch.compile`` takes its result as constants of the
    graph instead of tracing (and breaking on) the ``nonzero`` and boolean indexing inside."""
    on_cpu = functools.lru_cache(maxsize=64)(build)

    @functools.lru_cache(maxsize=64)
    def on_device(layout: Layout, rest: tuple, device: torch.device) -> tuple[torch.Tensor, ...]:
        return tuple(t.to(device) for t in on_cpu(layout, *rest))

    @torch.compiler.assume_constant_result
    def constant(fields: tuple, rest: tuple, device: torch.device) -> tuple[torch.Tensor, ...]:
        # Plain values only: dynamo runs this at trace time and cannot rebuild a Layout for it.
        fake_mode = torch._guards.detect_fake_mode()
        with unset_fake_temporarily():
            out = on_device(Layout(*fields), rest, device)
        if fake_mode is not None and not torch.compiler.is_compiling():
            return tuple(fake_mode.from_tensor(t) for t in out)
        return out

    @functools.wraps(build)
    def call(layout: Layout, *rest: Any, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        fields = tuple(getattr(layout, f.name) for f in dataclasses.fields(layout))
        return constant(fields, rest, torch.device(device))

    def cache_clear() -> None:
        on_cpu.cache_clear()
        on_device.cache_clear()

    call.cache_clear = cache_clear
    return call


def select_tokens(
    layout: Layout,
    strides: tuple[int, int],
    whole_frames: tuple[int, ...] = (),
    rule: str = "grid",
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> Selection:
    """The kept/dropped split of ``layout`` under ``rule``, built once per layout and device
    (callers must not modify it). Data-dependent rules (:func:`prepare_tokens`) start from
    the grid split."""
    if rule not in selection_rules():
        raise ValueError(f"selection must be one of {', '.join(map(repr, selection_rules()))}; got {rule!r}")
    split = (layout, tuple(strides), tuple(whole_frames), rule, seed)
    kept, dropped = _split(*split, device=device)
    return Selection(kept=kept, dropped=dropped, split=(*split, torch.device(device)))


@layout_constant
def _split(layout: Layout, strides, whole_frames, rule, seed) -> tuple[torch.Tensor, torch.Tensor]:
    make = _RULES.get(rule, grid_keep_mask)
    keep = make(layout, strides, whole_frames, torch.device("cpu"), seed=seed).reshape(-1)
    keep = torch.cat([keep, torch.ones(layout.extra, dtype=torch.bool)])  # scene tokens: always kept
    return keep.nonzero().squeeze(1), ~keep


@layout_constant
def _kept_in_chunks(layout: Layout, strides, whole_frames, rule, seed, size: int) -> tuple[torch.Tensor, ...]:
    kept, _ = _split(layout, strides, whole_frames, rule, seed)
    starts = range(0, layout.num_tokens, size)
    bounds = torch.searchsorted(kept, torch.tensor([*starts, layout.num_tokens])).tolist()
    return tuple(kept[a:b] - start for start, a, b in zip(starts, bounds, bounds[1:]))


@layout_constant
def _windows(layout: Layout, strides: tuple[int, int], whole_frames: tuple[int, ...]):
    """For the patches of subsampled frames: token index ``[M]``, window id ``[M]``, the
    token index of each window's grid (first) patch ``[W]`` and its patch count ``[W]``."""
    n_h, n_w = layout.grid
    s_h, s_w = strides
    per_frame = layout.tokens_per_frame
    cols = -(-n_w // s_w)
    windows_per_frame = -(-n_h // s_h) * cols
    whole = set(_whole_frames(layout, whole_frames))
    frames = torch.tensor([f for f in range(layout.frames) if f not in whole], dtype=torch.long)
    cell = torch.arange(n_h * n_w)
    r, c = cell // n_w, cell % n_w
    window_in_frame = (r // s_h) * cols + c // s_w
    token = (frames[:, None] * per_frame + layout.patch_start + cell).reshape(-1)
    window = (torch.arange(len(frames))[:, None] * windows_per_frame + window_in_frame).reshape(-1)
    first = ((r % s_h == 0) & (c % s_w == 0)).expand(len(frames), -1).reshape(-1)
    grid_token = torch.empty(len(frames) * windows_per_frame, dtype=torch.long)
    grid_token[window[first]] = token[first]
    return token, window, grid_token, torch.bincount(window, minlength=len(grid_token))


def _norm_permutation(k: torch.Tensor, layout, strides, whole_frames, highest: bool):
    """Per scene, the permutation of tokens that swaps each window's highest- (lowest-) norm
    key into the window's grid position."""
    token, window, grid_token, _ = _windows(layout, tuple(strides), tuple(whole_frames), device=k.device)
    score = k[:, :, token].float().pow(2).sum(dim=(1, 3))  # [B, M]: squared key norm over heads
    score = score if highest else -score
    best = torch.full((k.shape[0], len(grid_token)), float("-inf"), device=k.device)
    best = best.scatter_reduce(1, window.expand_as(score), score, reduce="amax")
    is_best = score == best.gather(1, window.expand_as(score))
    # one winner per window: the first member reaching the maximum
    rank = torch.where(is_best, torch.arange(len(token), device=k.device), len(token))
    winner = torch.full_like(best, len(token), dtype=torch.long).scatter_reduce(1, window.expand_as(rank), rank, reduce="amin")
    chosen = token[winner]  # [B, W]
    perm = torch.arange(k.shape[2], device=k.device).expand(k.shape[0], -1).clone()
    targets = grid_token.expand_as(chosen)
    perm.scatter_(1, targets, chosen)
    perm.scatter_(1, chosen, targets)
    return perm


def _gather_tokens(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return t.gather(2, index[:, None, :, None].expand(-1, t.shape[1], -1, t.shape[3]))


def _norm_rule(highest: bool):
    def prepare(q, k, v, layout, strides, whole_frames):
        perm = _norm_permutation(k, layout, strides, whole_frames, highest)
        inverse = torch.argsort(perm, dim=1)
        moved = tuple(_gather_tokens(t, perm) for t in (q, k, v))
        return (*moved, lambda out: _gather_tokens(out, inverse))

    return prepare


def _cell_mean(q, k, v, layout, strides, whole_frames):
    """Each window's grid position holds the mean key and value of the window."""
    token, window, grid_token, counts = _windows(layout, tuple(strides), tuple(whole_frames), device=k.device)

    def pooled(t):
        sums = torch.zeros(t.shape[0], t.shape[1], len(grid_token), t.shape[3], dtype=t.dtype, device=t.device)
        out = t.clone()
        out[:, :, grid_token] = sums.index_add_(2, window, t[:, :, token]) / counts[:, None].to(t.dtype)
        return out

    return q, pooled(k), pooled(v), lambda out: out


_DATA_RULES = {"norm_high": _norm_rule(True), "norm_low": _norm_rule(False), "cell_mean": _cell_mean}


def is_data_rule(rule: str) -> bool:
    """Whether the selection ``rule`` depends on the tokens' values (then
    :func:`prepare_tokens` rearranges them and the output must be put back whole)."""
    return rule in _DATA_RULES


def prepare_tokens(
    rule: str, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, layout: Layout, strides: tuple[int, int], whole_frames: tuple[int, ...]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
    """For data-dependent rules, ``q, k, v`` rearranged so that the grid split keeps what the
    rule keeps, and a function mapping the attention output back; identity otherwise.

    ``norm_high`` / ``norm_low`` keep, per scene and window, the patch whose key (over all
    heads) has the highest / lowest norm: the tokens are permuted so that it sits at the
    window's grid position, which is exact for every term. ``cell_mean`` puts the window's
    mean key and value at the grid position (the grid patch's own key is then not kept).
    """
    if rule not in _DATA_RULES:
        return q, k, v, lambda out: out
    return _DATA_RULES[rule](q, k, v, layout, strides, whole_frames)
