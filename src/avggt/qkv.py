"""The q / k / v of a patched attention, and how many queries its output path takes at
once: whole, or in the chunked memory modes a chunk of tokens (of queries) at a time, with
the keys handed over as a :class:`~avggt.kernels.KeyStream` where the subsampled attention
needs only their kept rows and sums."""

from __future__ import annotations

import torch
from torch import nn

from .kernels import KeyStream
from .memory.chunks import row_chunks
from .memory.fallback import effective_memory
from .modes import CHUNKED_MODES
from .patch_state import PatchState
from .selection import Selection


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
