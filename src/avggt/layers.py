"""The patched layers: what a global block or its attention computes once patched.

- :class:`FrameBlock` (G2F): a global block run on the per-frame layout;
- :class:`SubsampledAttention` (SGA): the attention's own q / k / v and projection around
  the softmax of :func:`avggt.kernels.subsampled_attention`;
- :class:`MeanAttention` (G2M): every query attends to the sequence's mean key;
- :func:`entry_mixin`: the entry method, which records the call's layout and selection in
  thread-local state (:mod:`avggt.context`) for the layers above to read.

Every patched forward takes exactly the arguments its family's adapter lists and refuses
any other (a mask, a bias, a cache) by name, since it would otherwise ignore it. In the
chunked memory modes q / k / v are computed a chunk of tokens at a time and the output
path a chunk of queries at a time (:func:`attention_qkv`, :func:`query_rows`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .config import AVGGTConfig
from .context import STATE
from .kernels import KeyStream, attention_dtype, subsampled_attention, subsampled_attention_chunks
from .memory.chunks import row_chunks
from .memory.fallback import effective_memory, warn_fallback
from .memory.plan import MemoryPlan
from .modes import CHUNKED_MODES
from .selection import Layout, Selection, is_data_rule, prepare_tokens, select_tokens

_STATE = "_avggt_state"
_INDEX = "_avggt_global_index"
_NAME = "_avggt_name"


@dataclass
class PatchState:
    """One patch of one model: its resolved config, adapter (:mod:`avggt.adapters`), memory
    plan and the classes it replaced."""

    config: AVGGTConfig
    adapter: Any
    plan: MemoryPlan
    swapped: list[tuple[nn.Module, type]] = field(default_factory=list)

    @property
    def whole_frames(self) -> tuple[int, ...]:
        return (0,) if self.config.keep_first_frame else ()


@dataclass(frozen=True)
class _Call:
    state: PatchState
    layout: Layout
    selection: Selection
    shard: Any = None
    checked: set[str] = field(default_factory=set, compare=False)  # the checks made once a call (RoPE positions)


def _where(module: nn.Module) -> str:
    return f"global layer {getattr(module, _INDEX)} ({getattr(module, _NAME)})"


def _current_call(module: nn.Module) -> _Call:
    call = STATE.call
    if call is None or call.state is not getattr(module, _STATE):
        raise RuntimeError(
            f"avggt: {_where(module)} was called outside a forward of the model it was "
            f"patched in, so its token layout is unknown; call the model (or its "
            f"'{getattr(module, _STATE).adapter.entry_method}' method) instead"
        )
    return call


def _check_tokens(module: nn.Module, x: Any, layout: Layout) -> None:
    if x.ndim != 3 or x.shape[0] != layout.batch or x.shape[1] != layout.num_tokens:
        raise ValueError(
            f"avggt: {_where(module)} received tokens of shape {tuple(x.shape)}, but this "
            f"call's layout is {layout.describe()}, so it expects [{layout.batch}, {layout.num_tokens}, C]"
        )


class FrameBlock:
    """G2F: the block's own forward, run on the per-frame layout ``(B*S, P, C)``; a scene's
    extra tokens pass by, as they pass by the family's own per-frame layers."""

    def forward(self, x, *args, **kwargs):
        call = _current_call(self)
        adapter = call.state.adapter
        pos = adapter.bind(lambda: f"{_where(self)}, patched as frame attention (G2F),", "block", args, kwargs)
        layout = call.layout
        _check_tokens(self, x, layout)
        frames, per_frame = layout.batch * layout.frames, layout.tokens_per_frame
        in_frames = layout.frames * per_frame
        frame_pos = None if pos is None else pos[:, :in_frames].reshape(frames, per_frame, pos.shape[-1])
        out = super().forward(x[:, :in_frames].reshape(frames, per_frame, x.shape[-1]), **{adapter.pos_name: frame_pos})
        out = out.reshape(layout.batch, in_frames, x.shape[-1])
        return torch.cat([out, x[:, in_frames:]], dim=1) if layout.extra else out


class PatchedAttention:
    """The attention's own q/k/v and output projection around a replaced softmax."""

    _avggt_label = ""

    def _avggt_begin(self, x, args: tuple, kwargs: dict) -> tuple[_Call, Any]:
        call = _current_call(self)
        where = lambda: f"{_where(self)}, patched as {self._avggt_label},"  # noqa: E731
        pos = call.state.adapter.bind(where, "attention", args, kwargs)
        if self.training and getattr(getattr(self, "attn_drop", None), "p", 0.0) > 0:
            raise ValueError(f"avggt: {where()} runs in training mode with attention dropout, which it does not implement; call model.eval()")
        _check_tokens(self, x, call.layout)
        return call, pos

    def _avggt_streamed_split(self, call: _Call) -> Selection | None:
        """The split by which q / k / v computed in pieces hand k over as a stream; none: k whole."""
        return None

    def _avggt_project(self, out: torch.Tensor) -> torch.Tensor:
        B, H, rows, D = out.shape
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, rows, H * D)))

    def forward(self, x, *args, **kwargs):
        call, pos = self._avggt_begin(x, args, kwargs)
        q, k, v = attention_qkv(call.state, self, x, pos, dtype=self._avggt_dtype(x))  # in token chunks in the chunked memory modes
        ((_, out),) = self._avggt_pieces(call, q, k, v, x.shape[1])
        return self._avggt_project(out)

    def _avggt_residual(self, x, norm: nn.Module, layer_scale: nn.Module, *args, out: torch.Tensor | None = None, **kwargs):
        """``x + layer_scale(self(norm(x)))``, a block's attention half, in pieces (the chunked
        memory modes): the norm and q / k / v a chunk of tokens at a time, the softmax,
        projection and residual add a chunk of queries at a time, written into ``out``
        where it is given and of the result's dtype (and returned)."""
        call, pos = self._avggt_begin(x, args, kwargs)
        q, k, v = attention_qkv(call.state, self, x, pos, norm=norm, dtype=self._avggt_dtype(x), selection=self._avggt_streamed_split(call))
        h = None
        for rows, piece in self._avggt_pieces(call, q, k, v, query_rows(call.state, x.shape[1], x.shape[0])):
            update = layer_scale(self._avggt_project(piece))
            if h is None:
                dtype, shape = torch.promote_types(x.dtype, update.dtype), (*x.shape[:2], *update.shape[2:])
                if out is not None and out.dtype == dtype and out.shape == shape:
                    h = out
                elif rows.stop is None or rows.stop - rows.start == x.shape[1]:
                    return x + update
                else:
                    h = update.new_empty(shape, dtype=dtype)
            if torch.compiler.is_compiling():  # Dynamo takes no out= into a view; Inductor fuses the add and the copy
                h[:, rows] = x[:, rows] + update
            else:  # the residual add written in place, not a piece copied in
                torch.add(x[:, rows], update, out=h[:, rows])
        return h


class SubsampledAttention(PatchedAttention):
    """SGA: the subsampled softmax of :func:`avggt.kernels.subsampled_attention`."""

    _avggt_label = "subsampled global attention (SGA)"

    def _avggt_dtype(self, x: torch.Tensor) -> torch.dtype | None:
        return attention_dtype(x.device)  # the kernel casts to it: storing q / k / v in it saves the copies

    def _avggt_streamed_split(self, call: _Call) -> Selection | None:
        """The kept / dropped split by which q / k / v computed in pieces hand k over as a
        stream (the keys of every token never held); none for a data-dependent rule, which
        rearranges the tokens first."""
        return None if is_data_rule(call.state.config.selection) else call.selection

    def _avggt_pieces(self, call: _Call, q, k, v, chunk: int):
        cfg = call.state.config
        options = dict(
            diagonal=cfg.diagonal, mean=cfg.mean, mean_weight=cfg.mean_weight, scale=self.scale, backend=cfg.backend,
            combine=None if call.shard is None else call.shard.combine_keys,
        )
        if is_data_rule(cfg.selection):  # tokens rearranged: the output is put back in order whole
            q, k, v, restore = prepare_tokens(cfg.selection, q, k, v, call.layout, cfg.strides, call.state.whole_frames)
            yield slice(None), restore(subsampled_attention(q, k, v, call.selection.kept, call.selection.dropped, **options))
            return
        yield from subsampled_attention_chunks(q, k, v, call.selection.kept, call.selection.dropped, chunk=chunk, **options)


class MeanAttention(PatchedAttention):
    """G2M: every query attends to one key, the sequence's mean, so it receives the mean value."""

    _avggt_label = "mean attention (G2M)"

    def _avggt_dtype(self, x: torch.Tensor) -> None:
        return None

    def _avggt_pieces(self, call: _Call, q, k, v, chunk: int):
        mean = v.mean(dim=2, keepdim=True) if call.shard is None else call.shard.sequence_mean(v)
        for rows in row_chunks(v.shape[2], chunk):
            yield rows, mean.expand(-1, -1, rows.stop - rows.start, -1)


def entry_mixin(method: str) -> type:
    """The mixin of an entry module whose ``method`` runs the trunk: it records the call."""
    def run(self, *args, **kwargs):
        state: PatchState = getattr(self, _STATE)
        layout, device = state.adapter.call_layout(args, kwargs)
        cfg = state.config
        shard = None if (own := STATE.shard_of(self)) is None else own.begin(layout)
        if shard is not None:
            state.adapter.check_frame_parallel(args, kwargs, sum(shard.shard.sizes))
            layout = shard.layout
        selection = select_tokens(layout, cfg.strides, state.whole_frames, cfg.selection, device, cfg.selection_seed)
        memory = effective_memory(self, cfg.memory)
        if memory != cfg.memory:
            warn_fallback(self, cfg.memory)
        previous = STATE.call
        STATE.call = _Call(state, layout, selection, shard)
        try:
            upstream = getattr(super(mixin, self), method)
            if memory == "all" and not state.adapter.runs_entry(args, kwargs):
                return upstream(*args, **kwargs)
            return state.adapter.run_entry(upstream, args, kwargs, cfg, memory)
        finally:
            STATE.call = previous

    run.__name__ = method
    mixin = type(f"Entry_{method}", (), {method: run})
    return mixin


def _chunking(state: PatchState) -> bool:
    """Whether a patched attention of the patch ``state`` computes in pieces: in the chunked
    modes, as :func:`avggt.memory.fallback.effective_memory` runs them."""
    return effective_memory(state.adapter.entry(), state.config.memory) in CHUNKED_MODES


def attention_qkv(
    state: PatchState,
    attn: nn.Module,
    x: torch.Tensor,
    pos: torch.Tensor | None,
    norm: nn.Module | None = None,
    dtype: torch.dtype | None = None,
    selection: Selection | None = None,
) -> tuple[torch.Tensor | KeyStream, ...]:
    """``state.adapter.attention_qkv`` of a patched attention on ``norm(x)`` (``x`` when
    ``norm`` is ``None``); in the chunked modes computed a chunk of ``chunk_tokens`` tokens
    at a time into the full ``q, k, v``, stored in ``dtype`` (the dtype the attention casts
    them to; their own by default). The norm, the projection, q/k norms and RoPE act on each
    token alone, so this is exact, and it leaves out their full-sequence transients (the
    norm's output, the ``3C``-wide projection, the q/k norms' and RoPE's outputs).

    Given the subsampled attention's ``selection`` (kept indices, dropped mask), ``k`` comes
    back as a :class:`~avggt.kernels.KeyStream` instead, so the keys of every token are
    never held: each chunk's keys give up their kept rows, the dropped sums and the own-key
    dots, then go (k whole would hold those kept rows twice: the kernel gathers them). With
    nothing dropped k comes back as a tensor: the kept keys are all of it."""
    cfg = state.config
    B, N = x.shape[:2]
    if not _chunking(state) or B * N <= cfg.chunk_tokens:
        parts = state.adapter.attention_qkv(attn, x if norm is None else norm(x), pos)
        return parts if dtype is None else tuple(t.to(dtype) for t in parts)

    step = max(1, cfg.chunk_tokens // B)
    stream = None
    if selection is not None and selection.num_dropped > 0:
        stream = KeyStream(selection.kept.numel(), selection.dropped, sums=cfg.mean, own=cfg.diagonal)
        kept_in_chunks = selection.kept_in_chunks(step)
    out = None
    for i, rows in enumerate(row_chunks(N, step)):
        part_x = x[:, rows] if norm is None else norm(x[:, rows])
        parts = state.adapter.attention_qkv(attn, part_x, None if pos is None else pos[:, rows])
        q, k, v = (t if dtype is None else t.to(dtype) for t in parts)
        if stream is not None:
            stream.add(rows, kept_in_chunks[i], q, k, v)
        held = [q, k, v] if stream is None else [q, v]
        if out is None:
            out = [t.new_empty((*t.shape[:2], N, *t.shape[3:])) for t in held]
        for target, part in zip(out, held):
            target[:, :, rows].copy_(part)
    return tuple(out) if stream is None else (out[0], stream, out[1])




def query_rows(state: PatchState, tokens: int, batch: int) -> int:
    """How many queries a patched attention's output path (softmax, projection, residual
    add) handles at once: all of them outside the chunked modes, else ``chunk_tokens``."""
    return max(1, state.config.chunk_tokens // batch) if _chunking(state) else tokens


@dataclass(frozen=True)
class GlobalLayers:
    """What a family's global layers become once patched: the converted block (G2F), the
    subsampled attention (SGA) and the mean attention (G2M); ``refusal(config)`` says why a
    setting cannot run on them (``None`` if it can), before anything is patched."""

    frame: type
    subsampled: type
    mean: type
    refusal: Any = lambda config: None


OFFLINE_LAYERS = GlobalLayers(FrameBlock, SubsampledAttention, MeanAttention)
