"""Two offers a trunk's loop makes to the blocks it runs, through per-thread state that
belongs to the offering call (saved and restored, checked for its owner): a tensor to write
a block's output into, and a tensor its caller may free once the trunk has read it."""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch import nn

from ..context import STATE


@contextlib.contextmanager
def output_into(block: nn.Module, into: torch.Tensor | None) -> Iterator[None]:
    """While the block runs, offer it ``into`` for its output (a chunked block (:class:`avggt.memory.pieces.ChunkedBlock`)
    writes there when the shape and dtype match, and returns ``into`` itself; any other
    block ignores it). ``None`` offers nothing."""
    if into is None:
        yield
        return
    previous, STATE.block_output = STATE.block_output, (block, into)
    try:
        yield
    finally:
        STATE.block_output = previous


@contextlib.contextmanager
def disposable(owner: nn.Module, t: torch.Tensor) -> Iterator[None]:
    """While the block runs, ``t``, which ``owner``'s own forward made as its trunk's input
    and holds nowhere else, may be freed by the trunk once it has read it (:func:`dispose`):
    the arguments of the calls in between would otherwise keep it alive to the end."""
    previous, STATE.disposable = STATE.disposable, (owner, t)
    try:
        yield
    finally:
        STATE.disposable = previous


def dispose(owner: nn.Module, t: Any, kept: torch.Tensor) -> None:
    """Free ``t``'s memory if ``owner`` made it :func:`disposable` and ``kept``, which the
    trunk goes on with, is not a view of it (the tensor becomes empty)."""
    offer = STATE.disposable
    if offer is None or offer[0] is not owner or offer[1] is not t or torch.is_grad_enabled():
        return
    if t.untyped_storage() is not kept.untyped_storage():
        t.set_()


def offered(block: Any, like: torch.Tensor) -> torch.Tensor | None:
    """The tensor :func:`output_into` offers ``block`` for an output shaped like ``like``; ``None`` if none."""
    offer = STATE.block_output
    if offer is None or offer[0] is not block or offer[1].shape != like.shape:
        return None
    return offer[1]
