"""The two extra softmax columns of subsampled attention, shared by every backend."""

from __future__ import annotations

import math

import torch


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; everything narrower is merged in float32."""
    return torch.promote_types(dtype, torch.float32)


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


def dropped_means(
    k: torch.Tensor, v: torch.Tensor, dropped: torch.Tensor, num_dropped: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per scene and head, the mean key and value of the dropped tokens, ``[B, H, D]`` each."""
    weights = dropped.to(k.dtype)
    acc = accumulation_dtype(k.dtype)
    k_mean = torch.matmul(weights, k).to(acc) / num_dropped
    v_mean = torch.matmul(weights, v).to(acc) / num_dropped
    return k_mean, v_mean


def mean_logits(q: torch.Tensor, k_mean: torch.Tensor, scale: float, num_dropped: int, count: bool) -> torch.Tensor:
    """``[B, H, T]`` logit of each query for the mean key, plus ``log|D|`` under count weighting."""
    logits = torch.matmul(q, k_mean.to(q.dtype).unsqueeze(-1)).squeeze(-1).to(accumulation_dtype(q.dtype)) * scale
    return logits + math.log(num_dropped) if count else logits
