"""What the queries of subsampled attention attend to, and its two extra softmax columns;
shared by every backend."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; everything narrower is merged in float32."""
    return torch.promote_types(dtype, torch.float32)


@dataclass
class KeySet:
    """Everything a query attends to besides its own key: the kept keys and values
    ``[B, H, K, D]``, and the sums ``[B, H, D]`` (in :func:`accumulation_dtype`) and number
    of the dropped ones. One process builds it from its tokens (:func:`local_keys`); the
    frame-parallel mode combines the key sets of all processes into one."""

    keys: torch.Tensor
    values: torch.Tensor
    num_dropped: int
    k_sum: torch.Tensor | None = None
    v_sum: torch.Tensor | None = None

    def means(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.k_sum / self.num_dropped, self.v_sum / self.num_dropped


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
            weights = dropped.to(k.dtype)
            keys.k_sum, keys.v_sum = torch.matmul(weights, k).to(acc), torch.matmul(weights, v).to(acc)
    return keys


def rowwise_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum(a * b, -1)`` in :func:`accumulation_dtype`: einsum (a batched GEMV, about 3x
    faster) where that is the input dtype, else products summed in float32 so half-precision
    logits are not rounded."""
    acc = accumulation_dtype(a.dtype)
    if a.dtype == acc:
        return torch.einsum("...d,...d->...", a, b)
    return (a * b).sum(-1, dtype=acc)


def diagonal_logits(q: torch.Tensor, k: torch.Tensor, dropped: torch.Tensor, scale: float) -> torch.Tensor:
    """``[B, H, T]`` logit of each query for its own key; ``-inf`` where the token is kept
    (its own key is then already among the kept keys)."""
    logits = rowwise_dot(q, k) * scale
    return logits.masked_fill(~dropped, float("-inf"))


def mean_logits(q: torch.Tensor, k_mean: torch.Tensor, scale: float, num_dropped: int, count: bool) -> torch.Tensor:
    """``[B, H, T]`` logit of each query for the mean key, plus ``log|D|`` under count weighting."""
    logits = torch.matmul(q, k_mean.to(q.dtype).unsqueeze(-1)).squeeze(-1).to(accumulation_dtype(q.dtype)) * scale
    return logits + math.log(num_dropped) if count else logits
