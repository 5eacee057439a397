"""A trunk's block loop run here rather than in upstream's code, so that the memory modes
hold each block output once and keep only what the heads read, where they keep it.

Upstream's own entry builds the trunk's inputs (its embedding, special tokens, position
grid); the first block, swapped to :class:`TrunkStart`, takes them and stops upstream
there (:func:`trunk_inputs`); the family's adapter then runs the blocks, each kept output
through :func:`run_kept`.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from .context import STATE
from .memory import STORING_MODES, output_into, store_into, stored_like


class _Captured(Exception):
    """Raised by the first trunk block once upstream's entry has built the trunk's inputs."""


class TrunkStart:
    """The first trunk block. In its own model's running call under :func:`trunk_inputs` it
    takes the tokens and positions upstream built and stops upstream's entry there (a class
    swap rather than a hook, since ``torch.compile`` cannot trace registering a hook inside
    a forward); any other call (another patched model run from inside that call, a hook)
    runs it as usual. ``_avggt_trunk_tokens`` may adjust the tokens first."""

    def _avggt_trunk_tokens(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def forward(self, x, *args, **kwargs):
        wanted = STATE.trunk_input
        if wanted is None or wanted[0] is not STATE.call or STATE.call.state is not self._avggt_state:
            return super().forward(x, *args, **kwargs)
        wanted[1]["tokens"] = self._avggt_trunk_tokens(x)
        wanted[1]["pos"] = kwargs.get(self._avggt_state.adapter.pos_name, args[0] if args else None)
        raise _Captured


def trunk_inputs(method: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The tokens and positions upstream's entry ``method`` gives its first trunk block
    (a :class:`TrunkStart`), without running the blocks."""
    captured: dict[str, Any] = {}
    previous, STATE.trunk_input = STATE.trunk_input, (STATE.call, captured)
    try:
        method(*args, **kwargs)
    except _Captured:
        pass
    finally:
        STATE.trunk_input = previous
    if "tokens" not in captured:
        raise RuntimeError(f"upstream's {getattr(method, '__name__', 'entry')} returned without running its first trunk block")
    return captured["tokens"], captured["pos"]


def run_kept(
    block: nn.Module, tokens: torch.Tensor, block_kwargs: dict[str, Any], kept: Any, half: int, shape: tuple[int, ...], memory: str
) -> tuple[torch.Tensor, Any]:
    """Run one trunk block (``block(tokens, **block_kwargs)``) whose output is half ``half`` (0: the first ``C`` channels, 1: the
    next) of a kept head input of ``shape`` with ``2 C`` channels, and put it there as soon
    as it is made; return the tokens the next block reads and ``kept``. ``kept`` is
    ``True`` before either half exists, then the tensor (allocated where ``memory`` keeps
    head inputs, :func:`avggt.memory.stored_like`), a dict of halves under autograd (join
    them with :func:`joined`). Where ``memory`` keeps it on the device, the block is
    offered its half to write into (:func:`avggt.memory.output_into`) and the next block
    reads it there, so no block output is held twice; the storing modes copy it out."""
    C = shape[-1]
    half_of = (lambda t: t[..., :C]) if half == 0 else (lambda t: t[..., C:])  # noqa: E731
    into = half_of(kept).view(tokens.shape) if isinstance(kept, torch.Tensor) and memory not in STORING_MODES else None
    with output_into(block, into):
        out = block(tokens, **block_kwargs)
    if isinstance(kept, dict):
        kept[half] = out.reshape(shape)
        return out, kept
    if kept is True:
        kept = stored_like(out, (*shape[:-1], 2 * C), memory)
    if into is not None and out is into:
        return out, kept
    part = half_of(kept)
    store_into(part, out.reshape(shape))
    return (out if memory in STORING_MODES else part.view(out.shape)), kept


def unkept() -> Any:
    """The ``kept`` to start :func:`run_kept` with: a dict of halves under autograd (the
    halves are joined by a differentiable ``cat``), else ``True``."""
    return {} if torch.is_grad_enabled() else True


def joined(kept: Any) -> Any:
    """The kept head input: the halves joined where :func:`run_kept` kept them apart."""
    return torch.cat([kept[0], kept[1]], dim=-1) if isinstance(kept, dict) else kept
