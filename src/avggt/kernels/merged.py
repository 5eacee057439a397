"""The fast path: one fused call over the kept keys, then a closed-form merge of the
diagonal and mean columns (DESIGN.md section 2). Memory stays linear in the token count."""

from __future__ import annotations

from typing import Callable

import torch

from .terms import accumulation_dtype, diagonal_logits, dropped_means, mean_logits

AttentionWithLSE = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


def merged_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    kept: torch.Tensor,
    dropped: torch.Tensor,
    *,
    diagonal: bool,
    mean: bool,
    count: bool,
    scale: float,
    attend: AttentionWithLSE,
) -> torch.Tensor:
    num_dropped = q.shape[-2] - kept.numel()
    out_kept, lse = attend(q, k.index_select(2, kept), v.index_select(2, kept), scale)
    diagonal = diagonal and num_dropped > 0
    mean = mean and num_dropped > 0
    if not (diagonal or mean):
        return out_kept
    acc = accumulation_dtype(q.dtype)
    lse = lse.to(acc)
    extra: list[tuple[torch.Tensor, torch.Tensor]] = []  # (logit [B,H,T], value [B,H,T|1,D])
    if diagonal:
        extra.append((diagonal_logits(q, k, dropped, scale), v))
    if mean:
        k_mean, v_mean = dropped_means(k, v, dropped, num_dropped)
        extra.append((mean_logits(q, k_mean, scale, num_dropped, count), v_mean.unsqueeze(-2)))
    top = lse
    for logit, _ in extra:
        top = torch.maximum(top, logit)
    weight = torch.exp(lse - top)
    out = out_kept * weight.unsqueeze(-1)
    total = weight
    for logit, value in extra:
        weight = torch.exp(logit - top)
        out = out.addcmul_(weight.unsqueeze(-1), value)
        total = total + weight
    return out.div_(total.unsqueeze(-1)).to(q.dtype)
