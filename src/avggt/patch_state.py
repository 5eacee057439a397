"""A patch's state and the record of one patched call.

:class:`PatchState` is what :func:`avggt.patch_model` leaves on each module it swaps (under
:data:`STATE_ATTR`; a global layer also carries its index and name); :func:`entry_mixin`
makes the entry method that records each forward's :class:`Call` (layout, kept-token
selection, frame-parallel shard) in thread-local state (:mod:`avggt.context`), which the
patched layers read back with :func:`current_call`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torch import nn

from .config import AVGGTConfig
from .context import STATE
from .memory.fallback import effective_memory, warn_fallback
from .memory.plan import MemoryPlan
from .selection import Layout, Selection, select_tokens

STATE_ATTR = "_avggt_state"
INDEX_ATTR = "_avggt_global_index"
NAME_ATTR = "_avggt_name"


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
class Call:
    """One forward of a patched model, as its entry recorded it: the patch, the call's token
    layout and kept-token selection, and its frame-parallel shard (``None`` when whole)."""

    state: PatchState
    layout: Layout
    selection: Selection
    shard: Any = None
    checked: set[str] = field(default_factory=set, compare=False)  # the checks made once a call (RoPE positions)


def layer_name(module: nn.Module) -> str:
    """How errors name a patched global layer: its index and name in the model."""
    return f"global layer {getattr(module, INDEX_ATTR)} ({getattr(module, NAME_ATTR)})"


def current_call(module: nn.Module) -> Call:
    """The call a patched layer runs in: the one its own model's entry recorded (a clear
    error when it runs outside one, whose layout it cannot know)."""
    call = STATE.call
    if call is None or call.state is not getattr(module, STATE_ATTR):
        raise RuntimeError(
            f"avggt: {layer_name(module)} was called outside a forward of the model it was "
            f"patched in, so its token layout is unknown; call the model (or its "
            f"'{getattr(module, STATE_ATTR).adapter.entry_method}' method) instead"
        )
    return call


def state_of(module: nn.Module) -> PatchState | None:
    """The patch state a swapped ``module`` carries, ``None`` on a module no patch swapped."""
    return getattr(module, STATE_ATTR, None)


def entry_mixin(method: str) -> type:
    """The mixin of an entry module whose ``method`` runs the trunk: it records the call."""
    def run(self, *args, **kwargs):
        state: PatchState = getattr(self, STATE_ATTR)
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
        STATE.call = Call(state, layout, selection, shard)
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
