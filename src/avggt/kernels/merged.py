"""The fast path: one fused call over the kept keys, then a closed-form merge of the
diagonal and mean columns (DESIGN.md section 2). Memory stays linear in the token count."""

from __future__ import annotations

from typing import Callable

import torch

from .terms import KeySet, accumulation_dtype, diagonal_logits, mean_logits

AttentionWithLSE = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


def merged_attention(
    q: torch.Tensor,
    v: torch.Tensor,
    own_dots: torch.Tensor | None,
    dropped: torch.Tensor,
    keys: KeySet,
    *,
    diagonal: bool,
    mean: bool,
    count: bool,
    scale: float,
    attend: AttentionWithLSE,
) -> torch.Tensor:
    diagonal = diagonal and keys.num_dropped > 0
    mean = mean and keys.num_dropped > 0
    k_kept, v_kept = keys.keys, keys.values
    if mean:
        k_mean, v_mean = keys.means()
    if mean and not count:
        # An unweighted mean column is just one more key of the fused call.
        k_kept = torch.cat([k_kept, k_mean.to(q.dtype).unsqueeze(2)], dim=2)
        v_kept = torch.cat([v_kept, v_mean.to(v.dtype).unsqueeze(2)], dim=2)
    out_kept, lse = attend(q, k_kept, v_kept, scale)
    extra: list[tuple[torch.Tensor, torch.Tensor]] = []  # (logit [B,H,T], value [B,H,T|1,D])
    if diagonal:
        extra.append((diagonal_logits(own_dots, dropped, scale), v))
    if mean and count:
        extra.append((mean_logits(q, k_mean, scale, keys.num_dropped, count), v_mean.unsqueeze(-2)))
    if not extra:
        return out_kept
    lse = lse.to(accumulation_dtype(q.dtype))
    top = lse
    for logit, _ in extra:
        top = torch.maximum(top, logit)
    weights = [torch.exp(lse - top)] + [torch.exp(logit - top) for logit, _ in extra]
    total = sum(weights)
    out = out_kept * (weights[0] / total).unsqueeze(-1)
    for weight, (_, value) in zip(weights[1:], extra):
        out = out.addcmul_((weight / total).unsqueeze(-1), value)
    return out.to(q.dtype)
