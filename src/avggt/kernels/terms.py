"""The two extra softmax columns of subsampled attention, shared by every backend."""

from __future__ import annotations

import math

import torch


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; everything narrower is merged in float32."""
    return torch.promote_types(dtype, torch.float32)


def rowwise_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum(a * b, -1)`` accumulated in :func:`accumulation_dtype`."""
    return (a * b).sum(-1, dtype=accumulation_dtype(a.dtype))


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
    logits = rowwise_dot(q, k_mean.to(q.dtype).unsqueeze(-2)) * scale
    return logits + math.log(num_dropped) if count else logits
