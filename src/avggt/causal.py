"""Causal AVGGT (DESIGN.md section 8): the patched global layers of a model whose global
attention is causal (StreamVGGT), in both of upstream's paths.

- The whole sequence at once: the layer receives upstream's block-causal ``attn_mask``,
  which it checks (any other mask is refused by name) and then computes the causal rule
  itself, frame by frame, without the mask.
- One frame a call with a cache (``use_cache=True``): the layer receives its
  :class:`LayerCache` of the frames so far and returns the next one. A subsampled layer's
  cache holds the kept keys and values after norm and RoPE (their positions never change)
  and the running sums and count of the dropped ones; a converted layer's holds nothing but
  the frame count.

Both paths run :func:`avggt.kernels.causal_subsampled_attention` one frame at a time, so
they compute the same numbers; with ``sigma=1, t_early=0`` they equal the unpatched model.

A windowed model (DESIGN.md section 9) lets frame ``t`` see only some earlier frames, a
:class:`FrameWindow` its family gives for each mask upstream builds and for its cached path;
such a layer's cache keeps each window frame's own kept keys and dropped sums
(:class:`FrameKeys`), so a frame that leaves the window is let go. How a family's layers take
their mask and cache (the keywords) is its adapter's :class:`CausalCalls`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from .config import AVGGTConfig
from .kernels import KeySet, append_frame_keys, causal_subsampled_attention, join_key_sets, subsampled_attention
from .layers import FrameBlock, GlobalLayers, MeanAttention, SubsampledAttention
from .patch_state import Call, current_call, layer_name
from .qkv import attention_qkv
from .selection import Layout, is_data_rule


@dataclass(frozen=True)
class FrameWindow:
    """Which earlier frames frame ``t`` sees: the first ``anchors`` frames and the ``recent``
    frames just before ``t``; every earlier frame when ``recent`` is ``None`` (the causal rule
    of DESIGN.md section 8). A frame that leaves a window never comes back to it."""

    anchors: int = 0
    recent: int | None = None

    @property
    def bounded(self) -> bool:
        return self.recent is not None

    def seen(self, t: int) -> tuple[int, ...]:
        """The earlier frames frame ``t`` sees, in order."""
        if self.recent is None:
            return tuple(range(t))
        return tuple(range(min(self.anchors, t))) + tuple(range(max(self.anchors, t - self.recent), t))

    def visibility(self, frames: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """Bool ``[frames, frames]``: whether frame ``t`` (row) sees frame ``u`` (column), itself included."""
        t, u = torch.arange(frames, device=device)[:, None], torch.arange(frames, device=device)[None]
        seen = u <= t
        return seen if self.recent is None else seen & ((u < self.anchors) | (u >= t - self.recent))


class FrameKeys(dict):
    """A windowed layer's cache: each window frame's own :class:`~avggt.kernels.KeySet`
    (its kept keys and values, its dropped sums and count), by frame index, in order."""

    def tensors(self) -> list[torch.Tensor]:
        return [t for keys in self.values() for t in keys.tensors()]

    def num_kept(self) -> int:
        return sum(keys.keys.shape[2] for keys in self.values())


@dataclass(frozen=True)
class CausalCalls:
    """How a causal family's global blocks and attentions take their mask and cache: the
    keywords of the cache entry (``cache``), of the flag that asks for the cached path
    (``flag``; ``None`` where a cache given asks for it) and of the mask; the windows of the
    masks upstream builds (a mask of any other is refused); ``full_without_mask``: a call with
    neither mask nor cache is the offline method (every frame sees every frame), not refused."""

    cache: str = "past_key_values"
    flag: str | None = "use_cache"
    mask: str = "attn_mask"
    windows: tuple[FrameWindow, ...] = (FrameWindow(),)
    full_without_mask: bool = False

    def cached(self, bound: dict[str, Any]) -> bool:
        return bool(bound.get(self.flag)) if self.flag else bound.get(self.cache) is not None


@dataclass(frozen=True)
class StreamStart:
    """The cache entry a family's cached loop gives a global layer on a stream's first frame,
    in place of upstream's empty one: the window of frames the stream's cache keeps."""

    window: FrameWindow = FrameWindow()


@dataclass(frozen=True)
class StreamOwner:
    """Who made a cache: the patched entry module (weakly), the patch's settings and the
    stream's scenes and patch grid; a cache is only read by a call with the same owner."""

    entry: Any  # weakref.ref to the entry module
    config: AVGGTConfig
    batch: int
    grid: tuple[int, int]

    @classmethod
    def make(cls, entry: nn.Module, config: AVGGTConfig, batch: int, grid: tuple[int, int]) -> "StreamOwner":
        return cls(weakref.ref(entry), config, batch, grid)

    @classmethod
    def of(cls, call: Call) -> "StreamOwner":
        return cls.make(call.state.adapter.entry(), call.state.config, call.layout.batch, call.layout.grid)

    def mismatch(self, other: "StreamOwner") -> str | None:
        """What differs from ``other`` (the call reading the cache), or ``None``."""
        if self.entry() is not other.entry():
            return "it was made by another model"
        if self.config != other.config:
            mine, theirs = self.config.to_dict(), other.config.to_dict()
            changed = ", ".join(f"{k}={mine[k]!r} there, {theirs[k]!r} here" for k in mine if mine[k] != theirs.get(k))
            return f"it was made with another setting ({changed})"
        if self.batch != other.batch:
            return f"it holds {self.batch} scene(s) but this call has {other.batch}"
        if self.grid != other.grid:
            return (f"its frames are {self.grid[0]}x{self.grid[1]} patches but this frame is "
                    f"{other.grid[0]}x{other.grid[1]}: every frame of a stream must have one size")
        return None


class CacheSide:
    """What upstream's streaming loop reads of a cache entry, which it unpacks as ``k, v``:
    its ``shape``, ``[B, heads, past frames, cached tokens, head_dim]`` (upstream reads the
    number of past frames from ``past_key_values[0][0].shape[2]``)."""

    __slots__ = ("shape",)

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = torch.Size(shape)

    def __repr__(self) -> str:
        return f"CacheSide(shape={tuple(self.shape)})"

    def __getitem__(self, index: Any) -> None:
        raise TypeError("avggt: a patched causal model's cache holds kept keys and dropped sums, not upstream's key "
                        "tensors, so it cannot be sliced; a windowed cache lets go of the frames that leave its window "
                        "itself: drive the stream with avggt.stream (or the model alone), not with code that trims it")


class LayerCache(tuple):
    """One global layer's cache after ``frames`` frames of a stream, made by a patched causal
    model: ``key_set`` (a :class:`~avggt.kernels.KeySet`: the kept keys and values of every
    frame so far, the sums and count of the dropped ones) for a subsampled layer, ``None``
    for a converted one. It unpacks into two :class:`CacheSide` as upstream's ``(k, v)`` does."""

    owner: StreamOwner
    frames: int
    key_set: KeySet | FrameKeys | None
    window: FrameWindow

    def __new__(cls, owner: StreamOwner, frames: int, key_set: KeySet | FrameKeys | None, heads: int, head_dim: int,
                window: FrameWindow = FrameWindow()) -> "LayerCache":
        tokens = (0 if key_set is None else key_set.num_kept() if isinstance(key_set, FrameKeys)
                  else key_set.keys.shape[2])
        side = CacheSide((owner.batch, heads, frames, tokens, head_dim))
        self = super().__new__(cls, (side, side))
        self.owner, self.frames, self.key_set, self.window = owner, frames, key_set, window
        return self

    def tensors(self) -> list[torch.Tensor]:
        """The tensors this entry holds."""
        if self.key_set is None:
            return []
        if isinstance(self.key_set, FrameKeys):
            return self.key_set.tensors()
        return self.key_set.tensors()

    def nbytes(self) -> int:
        """Bytes of the storage its tensors hold (measured, not computed from a formula)."""
        return sum(t.untyped_storage().nbytes() for t in self.tensors())

    def __repr__(self) -> str:
        return f"LayerCache(frames={self.frames}, tokens={self[0].shape[3]}, bytes={self.nbytes()})"


def cache_bytes(cache: Any, used: bool = False) -> int:
    """Bytes held by the tensors of a cache: a list of :class:`LayerCache` (avggt's), or of
    upstream's ``(k, v)`` pairs, each storage counted once; ``used``: the bytes of the tensors
    themselves, what the frames left (DESIGN.md section 8), without the spare capacity a
    growing key set's storage keeps for the next frames."""
    seen: dict[int, int] = {}

    def visit(item: Any) -> None:
        if isinstance(item, LayerCache):
            for t in item.tensors():
                visit(t)
        elif isinstance(item, torch.Tensor) and used:
            seen[id(item)] = item.numel() * item.element_size()
        elif isinstance(item, torch.Tensor):
            storage = item.untyped_storage()
            seen[storage._cdata] = storage.nbytes()  # the storage itself (fake tensors have no data pointer)
        elif isinstance(item, (list, tuple)):
            for part in item:
                visit(part)

    visit(cache)
    return sum(seen.values())


def stream_frames(past: Any, owner: StreamOwner, depth: int, device: torch.device, dtype: torch.dtype,
                  window: FrameWindow = FrameWindow(), name: str = "past_key_values", start: str = "") -> int:
    """The number of frames a stream's cache ``past`` (the argument ``name``, one entry a
    global layer) holds, checked against the call that reads it (``owner``, computing in
    ``dtype`` on ``device``, keeping ``window``): ``0`` for upstream's fresh one (``start``,
    ``[None] * depth`` by default); a clear error for anything else, before any layer runs
    (so the cache is left as it was)."""
    start = start or f"[None] * {depth}"
    if not isinstance(past, list) or len(past) != depth:
        got = f"a {type(past).__name__} of {len(past)}" if isinstance(past, (list, tuple)) else type(past).__name__
        raise ValueError(f"{name} must be a list of one entry a global layer ({depth}), as {start} "
                         f"starts a stream (each step writes its layers' entries into it); got {got}")
    if all(entry is None for entry in past):
        return 0
    for g, entry in enumerate(past):
        if not isinstance(entry, LayerCache):
            what = ("upstream's own (k, v) cache, made by the unpatched model" if isinstance(entry, (tuple, list))
                    else "None" if entry is None else type(entry).__name__)
            raise ValueError(f"{name}[{g}] is {what}, not a cache of this patched model: start the stream "
                             f"again from {start} (avggt's cache holds different tensors)")
        if (why := entry.owner.mismatch(owner)) is not None:
            raise ValueError(f"{name}[{g}] cannot continue this stream: {why}; start it again from {start}")
        if entry.window != window:
            raise ValueError(f"{name}[{g}] cannot continue this stream: it keeps {entry.window} but this call keeps "
                             f"{window} (another mode); start it again from {start}")
        held = entry.tensors()
        if held and held[0].device != device:
            raise ValueError(f"{name}[{g}] is on {held[0].device} but the model runs on {device}")
        if held and held[0].dtype != dtype:
            raise ValueError(f"{name}[{g}] holds {held[0].dtype} keys but this step computes in {dtype}: keep one "
                             "autocast setting (and model dtype) for a whole stream, or start it again")
    counts = {entry.frames for entry in past}
    if len(counts) != 1:
        raise ValueError(f"{name} holds different numbers of frames per layer ({sorted(counts)}): "
                         "a step that failed part way left it so; start the stream again")
    return counts.pop()


def block_causal_mask(frames: int, tokens_per_frame: int, dtype: torch.dtype, device: torch.device,
                      window: FrameWindow = FrameWindow()) -> torch.Tensor:
    """The additive block mask ``[S*P, S*P]`` a causal model gives its global layers (as
    StreamVGGT builds it, for the default ``window``): 0 where the query's frame sees the
    key's (its own, and the earlier ones of ``window``), the dtype's lowest value elsewhere;
    what :func:`check_block_causal` accepts."""
    frame = torch.arange(frames * tokens_per_frame, device=device) // tokens_per_frame
    seen = window.visibility(frames, device)
    return (~seen[frame][:, frame]).to(dtype) * torch.finfo(dtype).min


@dataclass(frozen=True)
class BlockCausal:
    """The block mask of ``frames`` frames of ``tokens_per_frame`` tokens under ``window``,
    named rather than built: what avggt's own block loop hands the causal layers (which
    compute the rule without a mask), instead of a dense ``[S*P, S*P]`` tensor."""

    frames: int
    tokens_per_frame: int
    window: FrameWindow = FrameWindow()

    def dense(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        return block_causal_mask(self.frames, self.tokens_per_frame, dtype, device, self.window)


def check_block_causal(mask: Any, layout: Layout, where: Callable[[], str],
                       windows: tuple[FrameWindow, ...] = (FrameWindow(),)) -> FrameWindow:
    """The window of ``mask``, one of ``windows`` (the masks upstream builds; by default the
    block-causal one); raise unless it is one: additive, ``[N, N]`` (leading sizes of 1
    allowed), ``0`` where the query's frame sees the key's and the dtype's lowest value (or
    ``-inf``) elsewhere. Read block by block, so the check holds nothing of the mask's size."""
    if mask is None:
        raise ValueError(
            f"avggt: {where()} received no attn_mask and no cache: a causal model's global layer runs either "
            "under upstream's block-causal mask (the whole sequence) or with use_cache=True (a frame a call); "
            "refusing rather than guessing which"
        )
    n, S, P = layout.num_tokens, layout.frames, layout.tokens_per_frame
    if isinstance(mask, BlockCausal):
        if (mask.frames, mask.tokens_per_frame) != (S, P) or layout.extra or mask.window not in windows:
            raise ValueError(f"avggt: {where()} received {mask}, but this call's layout is {layout.describe()}")
        return mask.window
    what = f"attn_mask of shape {tuple(mask.shape)}, {mask.dtype}" if torch.is_tensor(mask) else f"attn_mask={type(mask).__name__}"
    if not (torch.is_tensor(mask) and mask.is_floating_point() and mask.shape[-2:] == (n, n)
            and all(d == 1 for d in mask.shape[:-2]) and layout.extra == 0):
        raise ValueError(f"avggt: {where()} received {what}; it implements only upstream's block-causal mask, "
                         f"a float [{n}, {n}] for {layout.describe()}")
    blocks = mask.reshape(S, P, S, P)
    low, high = blocks.amin(dim=(1, 3)), blocks.amax(dim=(1, 3))
    blocked = low <= torch.finfo(mask.dtype).min
    if torch.equal(low, high) and bool((blocked | (low == 0)).all()):
        for window in windows:
            if torch.equal(~blocked, window.visibility(S, mask.device)):
                return window
    raise ValueError(f"avggt: {where()} received an {what} that is not upstream's block-causal mask (0 up to the "
                     "query's frame, the lowest value after it)" + (" nor one of its windows" if len(windows) > 1 else "")
                     + "; refusing rather than treating it as causal")


def _stream_args(module: nn.Module, call: Call, kind: str, label: str, args: tuple,
                 kwargs: dict) -> tuple[dict, Callable[[], str], bool, FrameWindow | None]:
    """The call's arguments by name, its layer's name for messages, whether it is a cached
    step, and the window of its mask (``None``: the offline method, no mask where the family
    takes that for every frame seeing every frame; a cached step's window is its cache's)."""
    where = lambda: f"{layer_name(module)}, patched as {label},"  # noqa: E731
    calls = call.state.adapter.causal_calls
    bound = call.state.adapter.bound(where, kind, args, kwargs)
    if calls.cached(bound):
        if bound.get(calls.mask) is not None:
            raise ValueError(f"avggt: {where()} received an {calls.mask} with a cache; a cached step takes none")
        return bound, where, True, None
    if bound.get(calls.cache) is not None:
        raise ValueError(f"avggt: {where()} received {calls.cache} without {calls.flag}=True; refusing rather than ignoring it")
    if bound.get(calls.mask) is None and calls.full_without_mask:
        return bound, where, False, None
    return bound, where, False, check_block_causal(bound.get(calls.mask), call.layout, where, calls.windows)


def _past(module: nn.Module, call: Call, bound: dict, where: Callable[[], str]) -> tuple[KeySet | FrameKeys | None, FrameWindow]:
    """This layer's cache of a cached step, checked, and the window it keeps; no keys on a stream's first frame."""
    entry = bound.get(call.state.adapter.causal_calls.cache)
    if entry is None or isinstance(entry, StreamStart):
        if call.layout.frame_offset:
            raise ValueError(f"avggt: {where()} received no cache on frame {call.layout.frame_offset} of a stream")
        return None, FrameWindow() if entry is None else entry.window
    if not isinstance(entry, LayerCache) or entry.owner.mismatch(StreamOwner.of(call)) or entry.frames != call.layout.frame_offset:
        raise ValueError(f"avggt: {where()} received a cache that is not this stream's, at frame {call.layout.frame_offset}")
    return entry.key_set, entry.window


class CausalFrameBlock(FrameBlock):
    """G2F of a causal model: each frame attends to itself (frame attention), in both paths;
    its cache holds only the frame count."""

    def forward(self, x, *args, **kwargs):
        call = current_call(self)
        bound, where, cached, _ = _stream_args(self, call, "block", "frame attention (G2F)", args, kwargs)
        out = super().forward(x, **{call.state.adapter.pos_name: bound.get(call.state.adapter.pos_name)})
        if not cached:
            return out
        _, window = _past(self, call, bound, where)
        attn = self.attn
        return out, LayerCache(StreamOwner.of(call), call.layout.frame_offset + call.layout.frames, None, attn.num_heads, attn.head_dim, window)


def _attend_window(q, k, v, kept, dropped, seen: list[KeySet], options: dict) -> tuple[torch.Tensor, KeySet]:
    """One frame's queries over the key sets ``seen`` of the earlier frames they see and this
    frame's own, joined once; returns the output and this frame's own key set (its own
    tensors, for a cache)."""
    own: list[KeySet] = []

    def with_seen(new: KeySet) -> KeySet:
        own.append(append_frame_keys(None, new))
        return join_key_sets([*seen, new])

    out = subsampled_attention(q, k, v, kept, dropped, combine=with_seen, **options)
    return out, own[0]


class CausalSubsampledAttention(SubsampledAttention):
    """SGA of a causal model: frame ``t``'s queries attend to the kept keys of the frames it
    sees (``0..t``, or its window's and its own), their own key where dropped, and the mean of
    the dropped keys of those frames."""

    _avggt_label = "causal subsampled global attention (SGA)"

    def forward(self, x, *args, **kwargs):
        call, pos = self._avggt_begin(x, args, kwargs)
        bound, where, cached, window = _stream_args(self, call, "attention", self._avggt_label, args, kwargs)
        if not cached and window is None:  # no mask, where the family means every frame: the offline method
            return super().forward(x, *args, **kwargs)
        if not cached and call.selection.num_dropped == 0:  # nothing dropped: upstream's masked attention, which the rule equals
            mask = bound.get(call.state.adapter.causal_calls.mask)
            mask = mask.dense(x.dtype, x.device) if isinstance(mask, BlockCausal) else mask
            return self._avggt_parent.forward(self, x, pos=pos, attn_mask=mask)
        past, window = _past(self, call, bound, where) if cached else (None, window)
        cfg, layout = call.state.config, call.layout
        q, k, v = attention_qkv(call.state, self, x, pos, dtype=self._avggt_dtype(x))
        P = layout.tokens_per_frame
        options = dict(diagonal=cfg.diagonal, mean=cfg.mean, mean_weight=cfg.mean_weight, scale=self.scale, backend=cfg.backend)
        kept = call.selection.kept_in_chunks(P)  # each frame's kept tokens, counted from its first: constants of the layout
        outs = []
        sets = FrameKeys(past if window.bounded and past is not None else {})  # a copy: the cache given is never written
        for f in range(layout.frames):
            rows = slice(f * P, (f + 1) * P)
            frame = (q[:, :, rows], k[:, :, rows], v[:, :, rows], kept[f], call.selection.dropped[rows])
            if not window.bounded:  # every earlier frame: one key set, carried over
                out, past = causal_subsampled_attention(*frame, past, **options)
            else:  # the window's frames, each its own key set; a frame that leaves the window is let go
                t = layout.frame_offset + f
                out, sets[t] = _attend_window(*frame, [sets[u] for u in window.seen(t)], options)
                sets = FrameKeys({u: sets[u] for u in window.seen(t + 1)})
            outs.append(out)
        out = self._avggt_project(outs[0] if len(outs) == 1 else torch.cat(outs, dim=2))
        if not cached:
            return out
        keys = sets if window.bounded else past
        return out, LayerCache(StreamOwner.of(call), layout.frame_offset + layout.frames, keys, self.num_heads, self.head_dim, window)


def _causal_refusal(config: AVGGTConfig) -> str | None:
    if config.early == "mean":
        return ("early='mean' (G2M) has no causal rule: a converted layer of a causal model runs as frame attention "
                "(DESIGN.md section 8); use early='frame'")
    if is_data_rule(config.selection):
        return (f"selection={config.selection!r} chooses the kept keys from the tokens of every frame at once, which a "
                "stream has not seen yet; use a layout rule ('grid' or 'random')")
    return None


# G2M stays listed but never runs: the refusal above turns early="mean" away first.
CAUSAL_LAYERS = GlobalLayers(CausalFrameBlock, CausalSubsampledAttention, MeanAttention, refusal=_causal_refusal)

__all__ = ["CAUSAL_LAYERS", "BlockCausal", "CacheSide", "CausalCalls", "FrameKeys", "FrameWindow", "LayerCache", "StreamOwner", "StreamStart",
           "block_causal_mask", "cache_bytes", "check_block_causal", "stream_frames"]
