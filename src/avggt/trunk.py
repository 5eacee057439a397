"""A trunk's block loop run here rather than in upstream's code, so that the memory modes
hold each block output once and keep only what the heads read, where they keep it.

Upstream's own entry builds the trunk's inputs (its embedding, special tokens, position
grid); the first block, swapped to :class:`TrunkStart`, takes them and stops upstream
there (:func:`trunk_inputs`); the family's adapter then runs the blocks, each kept output
through a :class:`TrunkRun`.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable

import torch
from torch import nn

from .context import STATE
from .memory.offers import output_into
from .memory.storage import Store
from .modes import STORING_MODES


class _Captured(Exception):
    """Raised by the first trunk block once upstream's entry has built the trunk's inputs."""


class TrunkStart:
    """The first trunk block. In its own model's running call under :func:`trunk_inputs` it
    takes the tokens and positions upstream built and stops upstream's entry there (a class
    swap rather than a hook, since ``torch.compile`` cannot trace registering a hook inside
    a forward); any other call (another patched model run from inside that call, a hook)
    runs it as usual. ``_avggt_trunk_tokens`` may adjust the tokens first (given the index,
    in the call's frames, of the first frame upstream's entry was run on)."""

    def _avggt_trunk_tokens(self, x: torch.Tensor, first: int) -> torch.Tensor:
        return x

    def forward(self, x, *args, **kwargs):
        wanted = STATE.trunk_input
        if wanted is None or wanted[0] is not STATE.call or STATE.call.state is not self._avggt_state:
            return super().forward(x, *args, **kwargs)
        wanted[1]["tokens"] = self._avggt_trunk_tokens(x, wanted[1]["first"])
        wanted[1]["pos"] = kwargs.get(self._avggt_state.adapter.pos_name, args[0] if args else None)
        raise _Captured


_HOOKS = ("_forward_pre_hooks", "_forward_hooks")


def _hooks_aside(block: nn.Module) -> dict[str, Any]:
    """Set ``block``'s own forward hooks aside, returning them for :func:`_hooks_back`: the
    call that only takes its inputs is not one of its runs (the trunk loop runs it once
    after), so they fire once a forward."""
    saved = {name: getattr(block, name) for name in _HOOKS if getattr(block, name)}
    for name in saved:
        setattr(block, name, OrderedDict())
    return saved


def _hooks_back(block: nn.Module, saved: dict[str, Any]) -> None:
    for name, hooks in saved.items():
        setattr(block, name, hooks)


def trunk_inputs(
    method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], start: nn.Module, first: int = 0
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The tokens and positions upstream's entry ``method`` gives its first trunk block
    ``start`` (a :class:`TrunkStart`), without running the blocks. ``first``: the index in
    the call's frames of the first frame in ``args`` (upstream's entry run on a chunk of them)."""
    captured: dict[str, Any] = {"first": first}
    previous, STATE.trunk_input = STATE.trunk_input, (STATE.call, captured)
    hooks = _hooks_aside(start)
    try:
        method(*args, **kwargs)
    except _Captured:
        pass
    finally:
        STATE.trunk_input = previous
        _hooks_back(start, hooks)
    if "tokens" not in captured:
        raise RuntimeError(f"upstream's {getattr(method, '__name__', 'entry')} returned without running its first trunk block")
    return captured["tokens"], captured["pos"]


class TrunkRun:
    """A trimmed trunk's blocks, run in order, each offered a tensor for its output
    (:func:`avggt.memory.offers.output_into`; a chunked block writes there, any other ignores it):

    - a block whose output the heads read (:meth:`kept`) its half of the kept head input,
      where the memory mode keeps that on the device, so no output is held twice;
    - any other block its own input, where that input is this run's own (the tokens
      upstream's entry built for the first block, which it joins from its parts with a
      ``cat``, or an earlier block's output; not a kept output), so the residual stream is held once rather than
      as a block's input and output together. That is exact: a chunked block reads each row
      of its input (all of q / k / v first, on the global layout) before writing that row.
      In the storing modes a block waits for the host copy of its input to finish first.

    Under autograd nothing is offered (in-place writes would break the graph) and a kept
    output's halves are joined by a differentiable ``cat``."""

    def __init__(self, memory: str, store: Store) -> None:
        self.memory, self.store = memory, store
        self.grad = torch.is_grad_enabled()
        self.own = True  # the tokens the next block reads are this run's to overwrite

    def _own_input(self, tokens: torch.Tensor) -> torch.Tensor | None:
        if self.grad or not self.own:
            return None
        if self.memory in STORING_MODES:
            self.store.device_ready(tokens.device)  # a host copy of it may still be reading it
        return tokens

    def block(self, block: nn.Module, tokens: torch.Tensor, block_kwargs: dict[str, Any]) -> torch.Tensor:
        """``block(tokens, **block_kwargs)``, offered its own input for its output."""
        with output_into(block, self._own_input(tokens)):
            out = block(tokens, **block_kwargs)
        self.own = True
        return out

    def start(self) -> Any:
        """The ``kept`` to pass a kept output's first half."""
        return {} if self.grad else True

    def kept(
        self, block: nn.Module, tokens: torch.Tensor, block_kwargs: dict[str, Any], kept: Any, half: int, shape: tuple[int, ...]
    ) -> tuple[torch.Tensor, Any]:
        """Run a block whose output is half ``half`` (0: the first ``C`` channels, 1: the
        next) of a kept head input of ``shape`` with ``2 C`` channels and put it there as it
        is made; return the tokens the next block reads and ``kept``: :meth:`start` before
        either half exists, then the tensor (allocated where the mode keeps head inputs,
        :meth:`avggt.memory.storage.Store.empty`), or a dict of halves under autograd (see :meth:`joined`)."""
        C, memory = shape[-1], self.memory
        half_of = (lambda t: t[..., :C]) if half == 0 else (lambda t: t[..., C:])  # noqa: E731
        on_device = isinstance(kept, torch.Tensor) and memory not in STORING_MODES
        into = half_of(kept).view(tokens.shape) if on_device else self._own_input(tokens)
        with output_into(block, into):
            out = block(tokens, **block_kwargs)
        self.own = True
        if isinstance(kept, dict):
            kept[half] = out.reshape(shape)
            return out, kept
        if kept is True:
            kept = self.store.empty(out, (*shape[:-1], 2 * C))
        if on_device and out is into:
            self.own = False
            return out, kept
        part = half_of(kept)
        self.store.put(part, out.reshape(shape))
        if memory in STORING_MODES:
            return out, kept
        self.own = False
        return part.view(out.shape), kept

    def finish(self, device: torch.device) -> None:
        """After the last block: the device's stream, and the host, wait for the copies of
        what the heads read still in flight (the outputs may go straight to host code: a
        bare aggregator's caller reads them)."""
        self.store.device_ready(device)
        self.store.host_ready()

    @staticmethod
    def joined(kept: Any) -> Any:
        """The kept head input: the halves joined where :meth:`kept` kept them apart."""
        return torch.cat([kept[0], kept[1]], dim=-1) if isinstance(kept, dict) else kept
