"""The oracle: explicit logits and one softmax per query chunk, in any dtype."""

from __future__ import annotations

import torch

from .terms import KeySet, accumulation_dtype, diagonal_logits, mean_logits

DEFAULT_MAX_LOGITS = 1 << 24


def reference_attention(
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
    max_logits: int = DEFAULT_MAX_LOGITS,
) -> torch.Tensor:
    """Subsampled attention with the logits of at most ``max_logits`` entries alive at once;
    ``own_dots`` ``[B, H, T]``: each query's dot product with its own key (read only for
    the diagonal column)."""
    B, H, T, _ = q.shape
    acc = accumulation_dtype(q.dtype)
    diagonal = diagonal and keys.num_dropped > 0
    mean = mean and keys.num_dropped > 0
    k_kept, v_kept = keys.keys.to(acc), keys.values.to(acc)
    num_kept = k_kept.shape[-2]
    if mean:
        k_mean, v_mean = keys.means()
    out = torch.full_like(q, float("nan"))  # an element the loop misses stays NaN
    chunk = max(1, max_logits // max(1, B * H * (num_kept + 2)))
    for start in range(0, T, chunk):
        rows = slice(start, min(T, start + chunk))
        q_c = q[:, :, rows].to(acc)
        columns = [torch.matmul(q_c, k_kept.transpose(-1, -2)) * scale]
        if diagonal:
            columns.append(diagonal_logits(own_dots[:, :, rows], dropped[rows], scale).unsqueeze(-1))
        if mean:
            columns.append(mean_logits(q_c, k_mean, scale, keys.num_dropped, count).unsqueeze(-1))
        probs = torch.softmax(torch.cat(columns, dim=-1), dim=-1)
        o = torch.matmul(probs[..., :num_kept], v_kept)
        if diagonal:
            o = o + probs[..., num_kept, None] * v[:, :, rows].to(acc)
        if mean:
            o = o + probs[..., -1:] * v_mean.unsqueeze(-2)
        out[:, :, rows] = o.to(q.dtype)
    return out
