"""The fast path: one fused call over the kept keys, then a closed-form merge of the
diagonal and mean columns (DESIGN.md section 2). Memory stays linear in the token count."""

from __future__ import annotations

from typing import Callable

import torch

from .terms import KeySet, accumulation_dtype, diagonal_logits, mean_logits

AttentionWithLSE = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


def fused_keys(keys: KeySet, dtype: torch.dtype, *, mean: bool, count: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The keys and values of the one fused call, made once a call (every chunk of queries
    attends to them): the kept ones and, an unweighted mean column being just one more key,
    the dropped tokens' mean key and value after them."""
    if not (mean and not count and keys.num_dropped > 0):
        return keys.keys, keys.values
    k_mean, v_mean = keys.means()
    return (torch.cat([keys.keys, k_mean.to(dtype).unsqueeze(2)], dim=2),
            torch.cat([keys.values, v_mean.to(dtype).unsqueeze(2)], dim=2))


def merged_attention(
    q: torch.Tensor,
    v: torch.Tensor,
    own_dots: torch.Tensor | None,
    dropped: torch.Tensor,
    keys: KeySet,
    fused: tuple[torch.Tensor, torch.Tensor],
    *,
    diagonal: bool,
    mean: bool,
    count: bool,
    scale: float,
    attend: AttentionWithLSE,
) -> torch.Tensor:
    """The queries ``q`` over the ``fused`` keys and values (:func:`fused_keys` of ``keys``)
    in one call, the diagonal and (count-weighted) mean columns merged in closed form."""
    diagonal = diagonal and keys.num_dropped > 0
    mean = mean and keys.num_dropped > 0
    if mean:
        k_mean, v_mean = keys.means()
    out_kept, lse = attend(q, *fused, scale)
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
