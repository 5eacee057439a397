"""What the queries of subsampled attention attend to, and its two extra softmax columns;
shared by every backend."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch

WIDEN_ELEMENTS = 1 << 22  # half-precision elements widened to float32 at a time (16 MiB)


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; everything narrower is merged in float32."""
    return torch.promote_types(dtype, torch.float32)


def no_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast off for the kernels' own work: their inputs are already in the compute dtype,
    and autocast would run their float32 sums and logits (matmuls) in half precision."""
    return torch.autocast(device.type, enabled=False) if torch.amp.is_autocast_available(device.type) else contextlib.nullcontext()


def _token_chunks(x: torch.Tensor) -> range:
    """Starts of the chunks of ``x``'s tokens (dim -2) of at most :data:`WIDEN_ELEMENTS` elements."""
    step = max(1, WIDEN_ELEMENTS // max(1, x.numel() // max(1, x.shape[-2])))
    return range(0, x.shape[-2], step)


def dropped_sum(dropped: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``[B, H, D]`` the sum of ``x [B, H, T, D]`` over the tokens where ``dropped [T]``, in
    :func:`accumulation_dtype`. A half-precision product's result would overflow (fp16 ends at
    65,504: 8,200 tokens of mean 8), so half inputs are widened a chunk of tokens at a time:
    no float32 copy of the whole ``x``."""
    acc = accumulation_dtype(x.dtype)
    if x.dtype == acc:
        return torch.matmul(dropped.to(acc), x)
    starts = _token_chunks(x)
    total = x.new_zeros((*x.shape[:-2], x.shape[-1]), dtype=acc)
    for start in starts:
        rows = slice(start, start + starts.step)
        total += torch.matmul(dropped[rows].to(acc), x[..., rows, :].to(acc))
    return total


GROWTH = 1.125  # a growing key set's capacity: its kept keys times this, so the bytes copied over S frames grow linearly


class Room:
    """The storage a growing key set's kept keys and values are views of: ``[B, H, capacity,
    D]`` each, of which the first ``filled`` are written. Appending writes past ``filled`` in
    place; a key set shorter than ``filled`` (an earlier state kept aside, as a stream step
    keeps its cache to undo a failure) is never written over: appending to it copies."""

    def __init__(self, keys: torch.Tensor, values: torch.Tensor, filled: int) -> None:
        self.keys, self.values, self.filled = keys, values, filled


@dataclass
class KeySet:
    """Everything a query attends to besides its own key: the kept keys and values
    ``[B, H, K, D]``, and the sums ``[B, H, D]`` (in :func:`accumulation_dtype`) and number
    of the dropped ones. One process builds it from its tokens (:func:`local_keys`); the
    frame-parallel mode combines the key sets of all processes into one. ``room``: where a
    causal model's growing key set keeps its keys (:func:`append_frame_keys`), or ``None``."""

    keys: torch.Tensor
    values: torch.Tensor
    num_dropped: int
    k_sum: torch.Tensor | None = None
    v_sum: torch.Tensor | None = None
    room: Room | None = None

    def means(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.k_sum / self.num_dropped, self.v_sum / self.num_dropped

    def tensors(self) -> list[torch.Tensor]:
        """The tensors it holds (the sums where it has them)."""
        return [t for t in (self.keys, self.values, self.k_sum, self.v_sum) if t is not None]


def join_key_sets(parts: list[KeySet]) -> KeySet:
    """The key set of several token ranges' key sets, in their order (the shards of a sequence,
    the frames of a window, a cache and its next frame): kept keys and values side by side,
    dropped sums and counts added; no sums where a part has none. One part is returned as it is."""
    if len(parts) == 1:
        return parts[0]
    sums = None if any(p.k_sum is None for p in parts) else (sum(p.k_sum for p in parts), sum(p.v_sum for p in parts))
    return KeySet(torch.cat([p.keys for p in parts], dim=2), torch.cat([p.values for p in parts], dim=2),
                  sum(p.num_dropped for p in parts), *(sums or (None, None)))


def local_keys(k: torch.Tensor, v: torch.Tensor, kept: torch.Tensor, dropped: torch.Tensor, sums: bool) -> KeySet:
    """The key set of one process's tokens; the dropped sums only when the mean column is
    used (``sums``), then zero where nothing is dropped here (other shards may drop some)."""
    num_dropped = k.shape[-2] - kept.numel()
    keys = KeySet(k, v, 0) if num_dropped == 0 else KeySet(k.index_select(2, kept), v.index_select(2, kept), num_dropped)
    if sums:
        acc = accumulation_dtype(k.dtype)
        if num_dropped == 0:
            keys.k_sum = keys.v_sum = k.new_zeros((*k.shape[:2], k.shape[-1]), dtype=acc)
        else:
            keys.k_sum, keys.v_sum = dropped_sum(dropped, k), dropped_sum(dropped, v)
    return keys


def append_frame_keys(past: KeySet | None, new: KeySet) -> KeySet:
    """The key set of earlier tokens ``past`` followed by ``new`` (a causal model's frames
    so far, then the next): kept keys and values appended, dropped sums and counts added.
    The result's tensors are its own (never views of the step's q / k / v). The kept keys
    are written in place into ``past``'s :class:`Room` beyond its length, which is grown by
    :data:`GROWTH` when full, so nothing held is copied but at a growth (linear bytes over a
    stream); ``past`` reads as before (its sums are not written, its keys are the same values,
    re-pointed to the new storage at a growth). The spare capacity is held memory: a cache's
    bytes (:func:`avggt.causal.cache_bytes`) are its storage's."""
    if past is None:
        return KeySet(new.keys.clone(), new.values.clone(), new.num_dropped, new.k_sum, new.v_sum)
    if past.keys.dtype != new.keys.dtype:
        raise ValueError(
            f"the cached keys are {past.keys.dtype} but this step computes in {new.keys.dtype}: "
            "keep one autocast setting for a whole stream, or reset it"
        )
    if torch.is_grad_enabled() and (past.keys.requires_grad or new.keys.requires_grad):  # autograd saved the old views: no writes
        return join_key_sets([past, new])
    sums = None if past.k_sum is None or new.k_sum is None else (past.k_sum + new.k_sum, past.v_sum + new.v_sum)
    n, total = past.keys.shape[2], past.keys.shape[2] + new.keys.shape[2]
    room = past.room
    if room is None or room.filled != n or room.keys.shape[2] < total:
        B, H, _, D = past.keys.shape
        shape = (B, H, math.ceil(total * GROWTH), D)
        room = Room(past.keys.new_empty(shape), past.values.new_empty(shape), n)
        room.keys[:, :, :n], room.values[:, :, :n] = past.keys, past.values
        # past now reads the same values from the new storage, so the old one is freed here (one
        # layer's held twice, only while it is copied), and past stays undoable for nothing
        past.keys, past.values, past.room = room.keys[:, :, :n], room.values[:, :, :n], room
    room.keys[:, :, n:total], room.values[:, :, n:total] = new.keys, new.values
    room.filled = total
    return KeySet(room.keys[:, :, :total], room.values[:, :, :total], past.num_dropped + new.num_dropped,
                  *(sums or (None, None)), room=room)


class KeyStream:
    """What subsampled attention reads of the keys of ``T`` tokens, for a caller that never
    holds them all (the memory modes compute q / k / v a chunk of tokens at a time): as each
    chunk comes (:meth:`add`), its kept keys and values are gathered into the
    :class:`KeySet`, its dropped ones added to the sums, and each token's dot product with
    its own key kept ``[B, H, T]`` (:func:`own_key_dots`; the diagonal column's only use of
    the keys). The same terms as :func:`local_keys`, the sums added in another order."""

    def __init__(self, num_kept: int, dropped: torch.Tensor, *, sums: bool, own: bool) -> None:
        self.num_kept, self.dropped, self.sums, self.own = num_kept, dropped, sums, own
        self._gathered: KeySet | None = None  # filled by add(); whole once every token is in
        self.own_dots: torch.Tensor | None = None
        self.filled = self.covered = 0  # kept keys gathered, tokens taken in

    def add(self, rows: slice, kept: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> None:
        """Take in the q / k / v ``[B, H, len(rows), D]`` of the tokens ``rows``, the next
        ones in order, of which ``kept`` (indices counted from ``rows.start``) are kept."""
        start, stop, _ = rows.indices(self.dropped.numel())
        if start != self.covered or stop != start + k.shape[2] or self.filled + kept.numel() > self.num_kept:
            raise ValueError(
                f"KeyStream.add takes the tokens in order: it has taken {self.covered} of {self.dropped.numel()} "
                f"and {self.filled} of {self.num_kept} kept keys, and was given tokens {start}:{stop} "
                f"({k.shape[2]} keys) with {kept.numel()} kept"
            )
        if self._gathered is None:
            B, H, _, D = k.shape
            acc = accumulation_dtype(k.dtype)
            kept_shape = (B, H, self.num_kept, D)
            self._gathered = KeySet(k.new_empty(kept_shape), v.new_empty(kept_shape), self.dropped.numel() - self.num_kept)
            if self.sums:
                self._gathered.k_sum, self._gathered.v_sum = (k.new_zeros((B, H, D), dtype=acc) for _ in range(2))
            if self.own:
                self.own_dots = k.new_empty((B, H, self.dropped.numel()), dtype=acc)
        here = slice(self.filled, self.filled + kept.numel())
        self._gathered.keys[:, :, here], self._gathered.values[:, :, here] = k.index_select(2, kept), v.index_select(2, kept)
        self.filled, self.covered = here.stop, stop
        with no_autocast(k.device):
            if self.sums and self._gathered.num_dropped:
                self._gathered.k_sum += dropped_sum(self.dropped[rows], k)
                self._gathered.v_sum += dropped_sum(self.dropped[rows], v)
            if self.own:
                self.own_dots[:, :, rows] = own_key_dots(q, k)

    def key_set(self) -> KeySet:
        """The key set, once every token has been taken in."""
        if self._gathered is None or self.covered != self.dropped.numel() or self.filled != self.num_kept:
            raise ValueError(
                f"k is a KeyStream that has taken in {self.covered} of its {self.dropped.numel()} tokens "
                f"and {self.filled} of its {self.num_kept} kept keys"
            )
        return self._gathered


def rowwise_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum(a * b, -1)`` in :func:`accumulation_dtype`: einsum (a batched GEMV, about 3x
    faster) where that is the input dtype, else the products, in the input dtype, summed in
    float32 (no float32 copies of ``a`` and ``b``: the fused backend's whole-sequence path)."""
    acc = accumulation_dtype(a.dtype)
    if a.dtype == acc:
        return torch.einsum("...d,...d->...", a, b)
    return (a * b).sum(-1, dtype=acc)


def own_key_dots(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``[B, H, T]`` each query's dot product with its own key, the products and their sum in
    :func:`accumulation_dtype` (exact products for half-precision inputs, as the reference
    backend's logits are)."""
    acc = accumulation_dtype(q.dtype)
    return rowwise_dot(q.to(acc), k.to(acc))


def diagonal_logits(own_dots: torch.Tensor, dropped: torch.Tensor, scale: float) -> torch.Tensor:
    """``[B, H, T]`` logit of each query for its own key, from their dot products
    (:func:`rowwise_dot`); ``-inf`` where the token is kept (its own key is then already
    among the kept keys)."""
    return (own_dots * scale).masked_fill(~dropped, float("-inf"))


def mean_logits(q: torch.Tensor, k_mean: torch.Tensor, scale: float, num_dropped: int, count: bool) -> torch.Tensor:
    """``[B, H, T]`` logit of each query for the mean key ``k_mean`` (in
    :func:`accumulation_dtype`), plus ``log|D|`` under count weighting; computed in that dtype
    (half-precision queries widened a chunk at a time: a logit of 300 rounded to fp16 would be
    off by 0.1)."""
    acc = accumulation_dtype(q.dtype)
    if q.dtype == acc:
        dots = torch.matmul(q, k_mean.to(acc).unsqueeze(-1)).squeeze(-1)
    else:
        starts = _token_chunks(q)
        dots = torch.cat([torch.matmul(q[..., start : start + starts.step, :].to(acc), k_mean.unsqueeze(-1)).squeeze(-1) for start in starts], dim=-1)
    logits = dots * scale
    return logits + math.log(num_dropped) if count else logits
