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
    """The queries ``q`` over the kept keys and values of ``keys`` in one call, the diagonal
    and mean columns merged in closed form. The mean joins there, not as one more key of the
    call: appended to the kept keys it would copy them, a second set alive beside the first."""
    diagonal = diagonal and keys.num_dropped > 0
    mean = mean and keys.num_dropped > 0
    out_kept, lse = attend(q, keys.keys, keys.values, scale)
    extra: list[tuple[torch.Tensor, torch.Tensor]] = []  # (logit [B,H,T], value [B,H,T|1,D])
    if diagonal:
        extra.append((diagonal_logits(own_dots, dropped, scale), v))
    if mean:
        k_mean, v_mean = keys.means()
        extra.append((mean_logits(q, k_mean, scale, keys.num_dropped, count), v_mean.unsqueeze(-2)))
    if not extra:
        return out_kept
    lse = lse.to(accumulation_dtype(q.dtype))
    top = lse
    for logit, _ in extra:
        top = torch.maximum(top, logit)
    weights = [torch.exp(lse - top)] + [torch.exp(logit - top) for logit, _ in extra]
    total = weights[0]
    for weight in weights[1:]:
        total = total + weight
    B, H, T, D = out_kept.shape
    # laid out [B, T, H, D], as the output projection reads it (its transpose then a view, not a
    # copy), except under autograd, which takes no out=, and under Dynamo, which takes none into a
    # view (Inductor picks the layout itself)
    grad = torch.is_grad_enabled() and (out_kept.requires_grad or total.requires_grad)
    into = None if grad or torch.compiler.is_compiling() else out_kept.new_empty((B, T, H, D), dtype=torch.promote_types(out_kept.dtype, total.dtype)).transpose(1, 2)
    out = torch.mul(out_kept, (weights[0] / total).unsqueeze(-1), out=into)
    for weight, (_, value) in zip(weights[1:], extra):
        out.addcmul_((weight / total).unsqueeze(-1), value)
    return out.to(q.dtype)
