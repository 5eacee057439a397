"""``patch_model`` / ``unpatch_model``: AVGGT in place, by swapping module classes.

As in tomesd, each touched module gets a generated subclass of its own class (remembering
the parent), so parameters, buffers and ``state_dict`` keys never change and unpatching
restores the original classes exactly. Three kinds of module are swapped:

- the *entry* module (VGGT's aggregator, pi3's top module), whose trunk-running method
  records the call's token layout in thread-local state (:mod:`avggt.context`), so
  concurrent calls of one model on different shapes (threads) never share layout state,
  and ``torch.compile`` traces it;
- global blocks with ``g < t_early`` or ``g > t_end`` (G2F): run per frame (or, with
  ``early="mean"``, their attention swapped for G2M's single mean key);
- the attention of every other global block (SGA): the same q/k/v and projection, with the
  softmax of :func:`avggt.kernels.subsampled_attention`.

Every patched forward takes exactly the arguments its family's adapter lists and refuses
any other (a mask, a bias, a cache) by name, since it would otherwise ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .adapters import FamilyAdapter, detect
from .config import AVGGTConfig, Sigma, get_preset
from .context import STATE
from .kernels import attention_dtype, subsampled_attention, subsampled_attention_chunks
from .memory import attention_qkv as memory_qkv
from .memory import memory_plan, row_chunks
from .memory import query_rows as memory_query_rows
from .selection import Layout, Selection, is_data_rule, prepare_tokens, select_tokens

_STATE = "_avggt_state"
_INDEX = "_avggt_global_index"
_NAME = "_avggt_name"


@dataclass
class PatchState:
    """One patch of one model: its resolved config, adapter and the classes it replaced."""

    config: AVGGTConfig
    adapter: FamilyAdapter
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


class _FrameBlock:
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


class _PatchedAttention:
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
        q, k, v = memory_qkv(call.state, self, x, pos, dtype=self._avggt_dtype(x))  # in token chunks in the chunked memory modes
        ((_, out),) = self._avggt_pieces(call, q, k, v, x.shape[1])
        return self._avggt_project(out)

    def _avggt_residual(self, x, norm: nn.Module, layer_scale: nn.Module, *args, out: torch.Tensor | None = None, **kwargs):
        """``x + layer_scale(self(norm(x)))``, a block's attention half, in pieces (the chunked
        memory modes): the norm and q / k / v a chunk of tokens at a time, the softmax,
        projection and residual add a chunk of queries at a time, written into ``out``
        where it is given and of the result's dtype (and returned)."""
        call, pos = self._avggt_begin(x, args, kwargs)
        q, k, v = memory_qkv(call.state, self, x, pos, norm=norm, dtype=self._avggt_dtype(x), selection=self._avggt_streamed_split(call))
        h = None
        for rows, piece in self._avggt_pieces(call, q, k, v, memory_query_rows(call.state, x.shape[1], x.shape[0])):
            piece = x[:, rows] + layer_scale(self._avggt_project(piece))
            if h is None:
                whole = rows.stop is None or rows.stop - rows.start == x.shape[1]
                if out is not None and out.dtype == piece.dtype and out.shape == (*x.shape[:2], *piece.shape[2:]):
                    h = out
                elif whole:
                    return piece
                else:
                    h = piece.new_empty((*x.shape[:2], *piece.shape[2:]))
            h[:, rows] = piece
        return h


class _SubsampledAttention(_PatchedAttention):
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


class _MeanAttention(_PatchedAttention):
    """G2M: every query attends to one key, the sequence's mean, so it receives the mean value."""

    _avggt_label = "mean attention (G2M)"

    def _avggt_dtype(self, x: torch.Tensor) -> None:
        return None

    def _avggt_pieces(self, call: _Call, q, k, v, chunk: int):
        mean = v.mean(dim=2, keepdim=True) if call.shard is None else call.shard.sequence_mean(v)
        for rows in row_chunks(v.shape[2], chunk):
            yield rows, mean.expand(-1, -1, rows.stop - rows.start, -1)


def _entry_mixin(method: str) -> type:
    def run(self, *args, **kwargs):
        state: PatchState = getattr(self, _STATE)
        layout, device = state.adapter.call_layout(args, kwargs)
        cfg = state.config
        shard = None if (own := STATE.shard_of(self)) is None else own.begin(layout)
        if shard is not None:
            state.adapter.check_frame_parallel(args, kwargs, sum(shard.shard.sizes))
            layout = shard.layout
        selection = select_tokens(layout, cfg.strides, state.whole_frames, cfg.selection, device, cfg.selection_seed)
        previous = STATE.call
        STATE.call = _Call(state, layout, selection, shard)
        try:
            return state.adapter.run_entry(getattr(super(mixin, self), method), args, kwargs, cfg)
        finally:
            STATE.call = previous

    run.__name__ = method
    mixin = type(f"Entry_{method}", (), {method: run})
    return mixin


_CLASSES: dict[tuple[type, type], type] = {}
_ENTRY_MIXINS: dict[str, type] = {}


def _swap(module: nn.Module, mixin: type, state: PatchState, index: int | None = None, name: str = "") -> None:
    parent = type(module)
    key = (parent, mixin)
    if key not in _CLASSES:
        # the name says what the swap made of the module: AVGGT<mixin>_<upstream class>
        _CLASSES[key] = type(f"AVGGT{mixin.__name__.lstrip('_')}_{parent.__name__}", (mixin, parent), {"_avggt_parent": parent})
    state.swapped.append((module, parent))
    module.__class__ = _CLASSES[key]
    setattr(module, _STATE, state)
    if index is not None:
        setattr(module, _INDEX, index)
        setattr(module, _NAME, name)


def _base_config(config: AVGGTConfig | str | Path | None, family: str) -> AVGGTConfig:
    if config is None:
        return get_preset(family)
    if isinstance(config, AVGGTConfig):
        return config
    if isinstance(config, (str, Path)):
        return AVGGTConfig.from_file(config)
    raise TypeError(f"config must be an AVGGTConfig, a config file path or a name in configs/; got {type(config).__name__}")


def patch_model(
    model: nn.Module,
    sigma: Sigma | None = None,
    *,
    config: AVGGTConfig | str | Path | None = None,
    t_early: int | None = None,
    t_end: int | None = None,
    keep_first_frame: bool | None = None,
    diagonal: bool | None = None,
    mean: bool | None = None,
    mean_weight: str | None = None,
    backend: str | None = None,
    selection: str | None = None,
    early: str | None = None,
    memory: str | None = None,
    chunk_tokens: int | None = None,
    chunk_frames: int | None = None,
    keep_intermediates: str | None = None,
) -> nn.Module:
    """Make ``model`` (VGGT or its Aggregator, Pi3, Pi3X) an AVGGT model in place and return it.

    Settings come from ``config`` (an :class:`AVGGTConfig`, a JSON path or a name in
    ``configs/``; by default the family's preset), then from the keywords that are not
    ``None``. ``memory`` picks a memory mode of :data:`avggt.memory.MEMORY_MODES` ("all",
    "heads", "chunked", "offload", "bf16"); ``sigma=1, t_early=0`` with a memory mode runs
    the original maths with its savings. ``keep_intermediates`` is the older name of
    ``memory`` ("all" / "heads"). A model patched before is unpatched first; bad settings
    raise before anything changes.
    """
    if keep_intermediates is not None:
        if memory is not None and memory != keep_intermediates:
            raise ValueError(f"keep_intermediates is the older name of memory; got both ({keep_intermediates!r}, {memory!r})")
        if keep_intermediates not in ("all", "heads"):
            raise ValueError(f"keep_intermediates must be one of 'all', 'heads' (or pass memory=); got {keep_intermediates!r}")
        memory = keep_intermediates
    adapter = detect(model)
    family = adapter.family_of()
    blocks = adapter.global_blocks()
    overrides = dict(
        sigma=sigma, t_early=t_early, t_end=t_end, keep_first_frame=keep_first_frame, diagonal=diagonal,
        mean=mean, mean_weight=mean_weight, backend=backend, selection=selection, early=early,
        memory=memory, chunk_tokens=chunk_tokens, chunk_frames=chunk_frames,
    )
    cfg = _base_config(config, family).replace(**{k: v for k, v in overrides.items() if v is not None})
    cfg = cfg.resolve(family, len(blocks))
    memory_swaps = memory_plan(adapter).swaps(cfg.memory)

    unpatch_model(model)
    names = {id(m): name for name, m in model.named_modules()}
    state = PatchState(cfg, adapter)
    for module, mixin in memory_swaps:  # first, so the AVGGT layers wrap the chunked blocks
        _swap(module, mixin, state)
    entry = adapter.entry()
    method = adapter.entry_method
    _swap(entry, _ENTRY_MIXINS.setdefault(method, _entry_mixin(method)), state)
    for g, block in enumerate(blocks):
        converted = g < cfg.t_early or (cfg.t_end is not None and g > cfg.t_end)
        if converted and cfg.early == "mean":
            _swap(block.attn, _MeanAttention, state, g, names[id(block.attn)])
        elif converted:
            _swap(block, _FrameBlock, state, g, names[id(block)])
        else:
            _swap(block.attn, _SubsampledAttention, state, g, names[id(block.attn)])
    for module, mixin in adapter.extra_swaps(cfg):
        _swap(module, mixin, state)
    return model


def unpatch_model(model: nn.Module) -> nn.Module:
    """Undo :func:`patch_model` on ``model`` (a no-op if it is not patched) and return it."""
    states = {id(s): s for m in model.modules() if (s := getattr(m, _STATE, None)) is not None}
    for state in states.values():
        for module, parent in reversed(state.swapped):
            module.__class__ = parent
            for attr in (_STATE, _INDEX, _NAME):
                module.__dict__.pop(attr, None)
    return model


def is_patched(model: nn.Module) -> bool:
    """Whether ``model`` or any of its submodules carries an avggt patch."""
    return any(getattr(m, _STATE, None) is not None for m in model.modules())


def patched_model(model: nn.Module) -> nn.Module | None:
    """The module ``patch_model`` was given for the patch on ``model`` (``model`` itself, or
    a part of it such as VGGT's aggregator); ``None`` if it is not patched."""
    for m in model.modules():
        if (state := getattr(m, _STATE, None)) is not None:
            return state.adapter.model
    return None


def patch_config(model: nn.Module) -> AVGGTConfig | None:
    """The resolved config of the patch on ``model``, or ``None`` if it is not patched."""
    for m in model.modules():
        if (state := getattr(m, _STATE, None)) is not None:
            return state.config
    return None
