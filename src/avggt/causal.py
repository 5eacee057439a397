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
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from .config import AVGGTConfig
from .kernels import KeySet, causal_subsampled_attention
from .layers import FrameBlock, GlobalLayers, MeanAttention, SubsampledAttention
from .patch_state import Call, current_call, layer_name
from .qkv import attention_qkv
from .selection import Layout, is_data_rule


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


class LayerCache(tuple):
    """One global layer's cache after ``frames`` frames of a stream, made by a patched causal
    model: ``key_set`` (a :class:`~avggt.kernels.KeySet`: the kept keys and values of every
    frame so far, the sums and count of the dropped ones) for a subsampled layer, ``None``
    for a converted one. It unpacks into two :class:`CacheSide` as upstream's ``(k, v)`` does."""

    owner: StreamOwner
    frames: int
    key_set: KeySet | None

    def __new__(cls, owner: StreamOwner, frames: int, key_set: KeySet | None, heads: int, head_dim: int) -> "LayerCache":
        tokens = 0 if key_set is None else key_set.keys.shape[2]
        side = CacheSide((owner.batch, heads, frames, tokens, head_dim))
        self = super().__new__(cls, (side, side))
        self.owner, self.frames, self.key_set = owner, frames, key_set
        return self

    def tensors(self) -> list[torch.Tensor]:
        """The tensors this entry holds."""
        if self.key_set is None:
            return []
        k = self.key_set
        return [t for t in (k.keys, k.values, k.k_sum, k.v_sum) if t is not None]

    def nbytes(self) -> int:
        """Bytes of the storage its tensors hold (measured, not computed from a formula)."""
        return sum(t.untyped_storage().nbytes() for t in self.tensors())

    def __repr__(self) -> str:
        return f"LayerCache(frames={self.frames}, tokens={self[0].shape[3]}, bytes={self.nbytes()})"


def cache_bytes(cache: Any) -> int:
    """Bytes held by the tensors of a cache: a list of :class:`LayerCache` (avggt's), or of
    upstream's ``(k, v)`` pairs, each storage counted once."""
    seen: dict[int, int] = {}

    def visit(item: Any) -> None:
        if isinstance(item, LayerCache):
            for t in item.tensors():
                visit(t)
        elif isinstance(item, torch.Tensor):
            storage = item.untyped_storage()
            seen[storage._cdata] = storage.nbytes()  # the storage itself (fake tensors have no data pointer)
        elif isinstance(item, (list, tuple)):
            for part in item:
                visit(part)

    visit(cache)
    return sum(seen.values())


def stream_frames(past: Any, owner: StreamOwner, depth: int, device: torch.device, dtype: torch.dtype) -> int:
    """The number of frames a stream's cache ``past_key_values`` (one entry a global layer)
    holds, checked against the call that reads it (``owner``, computing in ``dtype`` on
    ``device``): ``0`` for upstream's fresh ``[None] * depth``; a clear error for anything
    else, before any layer runs (so the cache is left as it was)."""
    if not isinstance(past, list) or len(past) != depth:
        got = f"a {type(past).__name__} of {len(past)}" if isinstance(past, (list, tuple)) else type(past).__name__
        raise ValueError(f"past_key_values must be a list of one entry a global layer ({depth}), as [None] * {depth} "
                         f"starts a stream (each step writes its layers' entries into it); got {got}")
    if all(entry is None for entry in past):
        return 0
    for g, entry in enumerate(past):
        if not isinstance(entry, LayerCache):
            what = ("upstream's own (k, v) cache, made by the unpatched model" if isinstance(entry, tuple)
                    else "None" if entry is None else type(entry).__name__)
            raise ValueError(f"past_key_values[{g}] is {what}, not a cache of this patched model: start the stream "
                             f"again from [None] * {depth} (avggt's cache holds different tensors)")
        if (why := entry.owner.mismatch(owner)) is not None:
            raise ValueError(f"past_key_values[{g}] cannot continue this stream: {why}; start it again from [None] * {depth}")
        held = entry.tensors()
        if held and held[0].device != device:
            raise ValueError(f"past_key_values[{g}] is on {held[0].device} but the model runs on {device}")
        if held and held[0].dtype != dtype:
            raise ValueError(f"past_key_values[{g}] holds {held[0].dtype} keys but this step computes in {dtype}: keep one "
                             "autocast setting (and model dtype) for a whole stream, or start it again")
    counts = {entry.frames for entry in past}
    if len(counts) != 1:
        raise ValueError(f"past_key_values holds different numbers of frames per layer ({sorted(counts)}): "
                         "a step that failed part way left it so; start the stream again")
    return counts.pop()


def block_causal_mask(frames: int, tokens_per_frame: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The additive block-causal mask ``[S*P, S*P]`` a causal model gives its global layers (as
    StreamVGGT builds it): 0 where the key's frame is not later than the query's, the dtype's
    lowest value where it is; what :func:`check_block_causal` accepts."""
    frame = torch.arange(frames * tokens_per_frame, device=device) // tokens_per_frame
    return (frame[:, None] < frame[None, :]).to(dtype) * torch.finfo(dtype).min


@dataclass(frozen=True)
class BlockCausal:
    """The block-causal mask of ``frames`` frames of ``tokens_per_frame`` tokens, named rather
    than built: what avggt's own block loop hands the causal layers (which compute the rule
    without a mask), instead of a dense ``[S*P, S*P]`` tensor."""

    frames: int
    tokens_per_frame: int

    def dense(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        return block_causal_mask(self.frames, self.tokens_per_frame, dtype, device)


def check_block_causal(mask: Any, layout: Layout, where: Callable[[], str]) -> None:
    """Raise unless ``mask`` is upstream's block-causal mask of ``layout``: additive, ``[N, N]``
    (leading sizes of 1 allowed), ``0`` where the key's frame is not later than the query's
    and the dtype's lowest value (or ``-inf``) where it is. Read block by block, so the
    check holds nothing of the mask's size."""
    if mask is None:
        raise ValueError(
            f"avggt: {where()} received no attn_mask and no cache: a causal model's global layer runs either "
            "under upstream's block-causal mask (the whole sequence) or with use_cache=True (a frame a call); "
            "refusing rather than guessing which"
        )
    n, S, P = layout.num_tokens, layout.frames, layout.tokens_per_frame
    if isinstance(mask, BlockCausal):
        if (mask.frames, mask.tokens_per_frame) != (S, P) or layout.extra:
            raise ValueError(f"avggt: {where()} received {mask}, but this call's layout is {layout.describe()}")
        return
    what = f"attn_mask of shape {tuple(mask.shape)}, {mask.dtype}" if torch.is_tensor(mask) else f"attn_mask={type(mask).__name__}"
    if not (torch.is_tensor(mask) and mask.is_floating_point() and mask.shape[-2:] == (n, n)
            and all(d == 1 for d in mask.shape[:-2]) and layout.extra == 0):
        raise ValueError(f"avggt: {where()} received {what}; it implements only upstream's block-causal mask, "
                         f"a float [{n}, {n}] for {layout.describe()}")
    blocks = mask.reshape(S, P, S, P)
    low, high = blocks.amin(dim=(1, 3)), blocks.amax(dim=(1, 3))
    future = torch.ones(S, S, dtype=torch.bool, device=mask.device).triu(1)
    causal = torch.equal(low, high) and bool(torch.where(future, low <= torch.finfo(mask.dtype).min, low == 0).all())
    if not causal:
        raise ValueError(f"avggt: {where()} received an {what} that is not upstream's block-causal mask (0 up to the "
                         "query's frame, the lowest value after it); refusing rather than treating it as causal")


def _stream_args(module: nn.Module, call: Call, kind: str, label: str, args: tuple, kwargs: dict) -> tuple[dict, Callable[[], str]]:
    where = lambda: f"{layer_name(module)}, patched as {label},"  # noqa: E731
    bound = call.state.adapter.bound(where, kind, args, kwargs)
    if bound.get("use_cache"):
        if bound.get("attn_mask") is not None:
            raise ValueError(f"avggt: {where()} received an attn_mask with use_cache=True; a cached step takes none")
    else:
        if bound.get("past_key_values") is not None:
            raise ValueError(f"avggt: {where()} received past_key_values without use_cache=True; refusing rather than ignoring it")
        check_block_causal(bound.get("attn_mask"), call.layout, where)
    return bound, where


def _past(module: nn.Module, call: Call, bound: dict, where: Callable[[], str]) -> LayerCache | None:
    """This layer's cache entry of a cached step, checked; ``None`` for a stream's first frame."""
    entry = bound.get("past_key_values")
    if entry is None:
        if call.layout.frame_offset:
            raise ValueError(f"avggt: {where()} received no cache on frame {call.layout.frame_offset} of a stream")
        return None
    if not isinstance(entry, LayerCache) or entry.owner.mismatch(StreamOwner.of(call)) or entry.frames != call.layout.frame_offset:
        raise ValueError(f"avggt: {where()} received a cache that is not this stream's, at frame {call.layout.frame_offset}")
    return entry


class CausalFrameBlock(FrameBlock):
    """G2F of a causal model: each frame attends to itself (frame attention), in both paths;
    its cache holds only the frame count."""

    def forward(self, x, *args, **kwargs):
        call = current_call(self)
        bound, where = _stream_args(self, call, "block", "frame attention (G2F)", args, kwargs)
        out = super().forward(x, **{call.state.adapter.pos_name: bound.get(call.state.adapter.pos_name)})
        if not bound.get("use_cache"):
            return out
        _past(self, call, bound, where)
        attn = self.attn
        return out, LayerCache(StreamOwner.of(call), call.layout.frame_offset + call.layout.frames, None, attn.num_heads, attn.head_dim)


class CausalSubsampledAttention(SubsampledAttention):
    """SGA of a causal model: frame ``t``'s queries attend to the kept keys of frames
    ``0..t``, their own key where dropped, and the mean of every dropped key so far."""

    _avggt_label = "causal subsampled global attention (SGA)"

    def forward(self, x, *args, **kwargs):
        call, pos = self._avggt_begin(x, args, kwargs)
        bound, where = _stream_args(self, call, "attention", self._avggt_label, args, kwargs)
        if not bound.get("use_cache") and call.selection.num_dropped == 0:  # nothing dropped: upstream's masked attention, which the rule equals
            mask = bound.get("attn_mask")
            mask = mask.dense(x.dtype, x.device) if isinstance(mask, BlockCausal) else mask
            return self._avggt_parent.forward(self, x, pos=pos, attn_mask=mask)
        entry = _past(self, call, bound, where) if bound.get("use_cache") else None
        past = None if entry is None else entry.key_set
        cfg, layout = call.state.config, call.layout
        q, k, v = attention_qkv(call.state, self, x, pos, dtype=self._avggt_dtype(x))
        P = layout.tokens_per_frame
        options = dict(diagonal=cfg.diagonal, mean=cfg.mean, mean_weight=cfg.mean_weight, scale=self.scale, backend=cfg.backend)
        kept = call.selection.kept_in_chunks(P)  # each frame's kept tokens, counted from its first: constants of the layout
        outs = []
        for f in range(layout.frames):
            rows = slice(f * P, (f + 1) * P)
            out, past = causal_subsampled_attention(q[:, :, rows], k[:, :, rows], v[:, :, rows], kept[f], call.selection.dropped[rows],
                                                    past, **options)
            outs.append(out)
        out = self._avggt_project(outs[0] if len(outs) == 1 else torch.cat(outs, dim=2))
        if not bound.get("use_cache"):
            return out
        return out, LayerCache(StreamOwner.of(call), layout.frame_offset + layout.frames, past, self.num_heads, self.head_dim)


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

__all__ = ["CAUSAL_LAYERS", "BlockCausal", "CacheSide", "LayerCache", "StreamOwner", "block_causal_mask", "cache_bytes", "check_block_causal",
           "stream_frames"]
