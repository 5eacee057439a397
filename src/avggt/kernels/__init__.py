"""Subsampled global attention: one public function, several backends behind it.

``reference`` (explicit logits, any dtype, chunked) is the oracle; ``sdpa`` and
``flash_attn`` run one fused attention call over the kept keys and merge the diagonal and
mean columns in closed form; ``auto`` picks the fastest that can run on the tensors.
"""

from __future__ import annotations

import warnings
from typing import Callable, Iterator

import torch
import torch.nn.functional as F

from .lse import BackendUnavailable, flash_attn_support, flash_attn_with_lse, sdpa_support, sdpa_with_lse
from .merged import merged_attention
from .reference import reference_attention
from .terms import KeySet, KeyStream, append_frame_keys, join_key_sets, local_keys, no_autocast, own_key_dots, rowwise_dot

__all__ = [
    "BACKENDS", "MEAN_WEIGHTS", "BackendUnavailable", "KeySet", "KeyStream", "attention_dtype", "available_backends",
    "causal_subsampled_attention", "resolve_backend", "subsampled_attention", "subsampled_attention_chunks",
]

BACKENDS = ("auto", "reference", "sdpa", "flash_attn")
MEAN_WEIGHTS = ("single", "count")  # the mean column's logit as it is, or plus log|D|

_SUPPORT = {"sdpa": sdpa_support, "flash_attn": flash_attn_support}
_ATTEND = {"sdpa": sdpa_with_lse, "flash_attn": flash_attn_with_lse}


def available_backends(device: torch.device | str, dtype: torch.dtype, head_dim: int | None = None) -> list[str]:
    """Backends that can run on tensors of this device and dtype (and head dim, where given:
    the fused CUDA kernels take only some), fastest first."""
    device = torch.device(device)
    fused = [name for name in ("flash_attn", "sdpa") if _SUPPORT[name](device, dtype, head_dim) is None]
    return fused + ["reference"]


def resolve_backend(backend: str, device: torch.device | str, dtype: torch.dtype, head_dim: int | None = None) -> str:
    """The concrete backend that ``backend`` stands for; raises if it cannot run here."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, BACKENDS))}; got {backend!r}")
    device = torch.device(device)
    if backend == "auto":
        choice = available_backends(device, dtype, head_dim)[0]
        if choice == "reference" and dtype != torch.float64:
            warnings.warn(
                f"avggt: no fused attention with log-sum-exp for {device.type} {dtype} "
                f"({sdpa_support(device, dtype, head_dim)}); using the slower reference backend",
                stacklevel=3,
            )
        return choice
    if backend != "reference":
        reason = _SUPPORT[backend](device, dtype, head_dim)
        if reason is not None:
            raise BackendUnavailable(
                f"backend {backend!r} cannot run on {device.type} {dtype}: {reason}; "
                f"available here: {available_backends(device, dtype, head_dim)}"
            )
    return backend


def _check_inputs(q: torch.Tensor, k: torch.Tensor | KeyStream, v: torch.Tensor, kept: torch.Tensor, dropped: torch.Tensor) -> None:
    streamed = isinstance(k, KeyStream)
    keys = k.key_set().keys if streamed else k
    if q.ndim != 4 or v.shape != q.shape or (not streamed and k.shape != q.shape):
        raise ValueError(
            f"q, k, v must share one shape [B, heads, T, head_dim]; got {tuple(q.shape)}, "
            f"{'a KeyStream of kept keys ' if streamed else ''}{tuple(keys.shape)}, {tuple(v.shape)}"
        )
    if streamed and (keys.shape[:2] != q.shape[:2] or keys.shape[-1] != q.shape[-1] or k.dropped.shape != dropped.shape):
        raise ValueError(f"k is a KeyStream of kept keys {tuple(keys.shape)} and {k.dropped.numel()} tokens, but q is {tuple(q.shape)}")
    if not q.is_floating_point() or keys.dtype != q.dtype or v.dtype != q.dtype:
        also = " (a KeyStream is built in the dtype q / v are cast to: the autocast dtype under autocast)" if streamed else ""
        raise ValueError(f"q, k, v must share one floating dtype; got {q.dtype}, {keys.dtype}, {v.dtype}{also}")
    for name, t in (("k", keys), ("v", v), ("kept", kept), ("dropped", dropped)):
        if t.device != q.device:
            raise ValueError(f"{name} is on {t.device} but q is on {q.device}; move them to one device")
    if kept.ndim != 1 or kept.dtype != torch.long or kept.numel() == 0:
        raise ValueError(f"kept must be a non-empty 1-D int64 index; got shape {tuple(kept.shape)}, {kept.dtype}")
    if dropped.dtype != torch.bool or dropped.shape != (q.shape[-2],):
        raise ValueError(f"dropped must be a bool mask of shape ({q.shape[-2]},); got {tuple(dropped.shape)}, {dropped.dtype}")
    if kept.numel() > q.shape[-2]:
        raise ValueError(f"kept holds {kept.numel()} indices but there are only {q.shape[-2]} tokens")
    if streamed and keys.shape[-2] != kept.numel():
        raise ValueError(f"k is a KeyStream of {keys.shape[-2]} kept keys, but kept holds {kept.numel()} indices")


def attention_dtype(device: torch.device | str) -> torch.dtype | None:
    """The dtype :func:`subsampled_attention` casts q / k / v to on ``device`` under the
    current autocast (``None`` without autocast): a caller that stores q / k / v in it
    saves the cast's copies and gets the same result."""
    device_type = torch.device(device).type
    if torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return None


def _prepared(q, k, v, kept, dropped, diagonal, mean, mean_weight, scale, backend, combine):
    """The checks, the autocast cast and the key set shared by every query of one call;
    returns ``attend(rows)``, the output ``[B, heads, len(rows), head_dim]`` of the queries ``rows``."""
    dtype = attention_dtype(q.device)
    streamed = isinstance(k, KeyStream)
    if dtype is not None:
        q, v = q.to(dtype), v.to(dtype)
        k = k if streamed else k.to(dtype)  # a stream's caller computed it in that dtype
    _check_inputs(q, k, v, kept, dropped)
    if streamed and ((diagonal and not k.own) or (mean and not k.sums)):
        raise ValueError("k is a KeyStream built without the own-key dots or dropped sums that diagonal / mean need")
    if mean_weight not in MEAN_WEIGHTS:
        raise ValueError(f"mean_weight must be one of {', '.join(map(repr, MEAN_WEIGHTS))}; got {mean_weight!r}")
    name = resolve_backend(backend, q.device, q.dtype, head_dim=q.shape[-1])
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    with no_autocast(q.device):  # cast already: the float32 sums and merges stay float32
        keys = k.key_set() if streamed else local_keys(k, v, kept, dropped, sums=mean)
        if combine is not None:
            keys = combine(keys)
    options = dict(diagonal=diagonal, mean=mean, count=mean_weight == "count", scale=scale)

    def attend(rows: slice) -> torch.Tensor:
        q_r, v_r, dropped_r = q[:, :, rows], v[:, :, rows], dropped[rows]
        with no_autocast(q.device):
            if keys.num_dropped == 0 and name != "reference":
                return F.scaled_dot_product_attention(q_r, keys.keys, keys.values, scale=scale)
            own = None
            if diagonal and keys.num_dropped > 0:  # the oracle's products exact; the fused path's in the input dtype
                own = k.own_dots[:, :, rows] if streamed else (own_key_dots if name == "reference" else rowwise_dot)(q_r, k[:, :, rows])
            if name == "reference":
                return reference_attention(q_r, v_r, own, dropped_r, keys, **options)
            return merged_attention(q_r, v_r, own, dropped_r, keys, attend=_ATTEND[name], **options)

    return attend


def subsampled_attention(
    q: torch.Tensor,
    k: torch.Tensor | KeyStream,
    v: torch.Tensor,
    kept: torch.Tensor,
    dropped: torch.Tensor,
    *,
    diagonal: bool = True,
    mean: bool = True,
    mean_weight: str = "single",
    scale: float | None = None,
    backend: str = "auto",
    combine: Callable[[KeySet], KeySet] | None = None,
) -> torch.Tensor:
    """Every query attends, under one softmax, to the kept keys, to its own key if it is
    dropped (``diagonal``), and to the mean key/value of the dropped tokens (``mean``).

    ``q, k, v``: ``[B, heads, T, head_dim]``, or ``k`` a :class:`KeyStream` of them (what
    the memory modes build a chunk of tokens at a time: the keys of every token never held);
    ``kept``: sorted int64 indices into ``T``;
    ``dropped``: bool ``[T]``, the complement of ``kept``. The mean is taken per scene
    (batch element) and head; ``mean_weight="count"`` adds ``log|D|`` to its logit.
    With nothing dropped this is exactly ``F.scaled_dot_product_attention``. Under
    ``torch.autocast`` the inputs are cast to the autocast dtype, as SDPA's are.
    ``combine`` turns the :class:`KeySet` of these tokens into the one the queries attend
    to (the frame-parallel mode joins those of all processes there).
    """
    attend = _prepared(q, k, v, kept, dropped, diagonal, mean, mean_weight, scale, backend, combine)
    return attend(slice(None))


def subsampled_attention_chunks(
    q: torch.Tensor,
    k: torch.Tensor | KeyStream,
    v: torch.Tensor,
    kept: torch.Tensor,
    dropped: torch.Tensor,
    *,
    chunk: int,
    diagonal: bool = True,
    mean: bool = True,
    mean_weight: str = "single",
    scale: float | None = None,
    backend: str = "auto",
    combine: Callable[[KeySet], KeySet] | None = None,
) -> Iterator[tuple[slice, torch.Tensor]]:
    """:func:`subsampled_attention`, ``chunk`` queries at a time: yields ``(rows, out)``
    with ``out`` the output of the queries ``rows``, so a caller can use each piece (an
    output projection, a residual add) before the next is computed and the whole output
    is never alive at once. Each query's terms depend only on it, its own key and value
    and the shared key set, so the pieces equal the rows of the whole output."""
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive number of queries; got {chunk!r}")
    attend = _prepared(q, k, v, kept, dropped, diagonal, mean, mean_weight, scale, backend, combine)
    T = q.shape[-2]
    for start in range(0, T, chunk):
        rows = slice(start, min(T, start + chunk))
        yield rows, attend(rows)


def causal_subsampled_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    kept: torch.Tensor,
    dropped: torch.Tensor,
    past: KeySet | None,
    *,
    diagonal: bool = True,
    mean: bool = True,
    mean_weight: str = "single",
    scale: float | None = None,
    backend: str = "auto",
) -> tuple[torch.Tensor, KeySet]:
    """One frame of a causal model (DESIGN.md section 8): the frame's queries attend, under
    one softmax, to the kept keys of the earlier frames (``past``, a :class:`KeySet`, or
    ``None`` for the first frame) and of this one, to their own key where it is dropped, and
    to the mean of every dropped key so far (with ``"count"`` weighting, ``+ log`` of their
    number). Returns the output and the key set of the frames so far, the next frame's
    ``past``. ``q, k, v, kept, dropped``: this frame's, as in :func:`subsampled_attention`."""
    joined: list[KeySet] = []

    def after_past(new: KeySet) -> KeySet:
        joined.append(append_frame_keys(past, new))
        return joined[0]

    out = subsampled_attention(q, k, v, kept, dropped, diagonal=diagonal, mean=mean, mean_weight=mean_weight,
                               scale=scale, backend=backend, combine=after_past)
    return out, joined[0]
