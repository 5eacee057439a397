"""What each global-attention layer attends to: streamed statistics of its head-averaged
softmax over patch tokens, captured through forward hooks without changing the outputs."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import torch
from torch import nn

from ..adapters.base import FamilyAdapter
from ..adapters.registry import detect
from ..selection import Layout

MAX_FULL_TOKENS = 4096  # patch tokens up to which a full matrix may be kept (64 MiB in float32)
CHUNK_ELEMENTS = 1 << 24  # logits alive at once while streaming


@dataclass
class TopK:
    """The ``k`` largest entries of a layer's patch-to-patch attention, with where they are."""

    value: torch.Tensor  # [k]
    query: torch.Tensor  # [k] patch index in 0 .. S*n_h*n_w - 1
    key: torch.Tensor
    query_frame: torch.Tensor
    query_cell: torch.Tensor  # [k, 2] (row, column)
    key_frame: torch.Tensor
    key_cell: torch.Tensor


@dataclass
class LayerStats:
    """Statistics of global layer ``layer``. The four shares classify the top-k pairs:
    ``self`` (query = key), ``same_position`` (same grid cell, another frame),
    ``same_row`` (same grid row otherwise) and ``other``; they sum to 1."""

    layer: int
    peak: float
    entropy: float
    self_share: float
    same_position_share: float
    same_row_share: float
    other_share: float
    distinct_keys: int
    topk: TopK
    matrix: torch.Tensor | None = field(default=None, repr=False)


def patch_coordinates(index: torch.Tensor, layout: Layout) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame and ``(row, column)`` of patch indices (patch tokens numbered frame by frame)."""
    n_h, n_w = layout.grid
    frame, cell = index // (n_h * n_w), index % (n_h * n_w)
    return frame, torch.stack([cell // n_w, cell % n_w], dim=-1)


def classify(query: torch.Tensor, key: torch.Tensor, layout: Layout) -> dict[str, float]:
    """Shares of self / same-position / same-row / other pairs among ``(query, key)`` pairs."""
    q_frame, q_cell = patch_coordinates(query, layout)
    k_frame, k_cell = patch_coordinates(key, layout)
    is_self = query == key
    same_position = ~is_self & (q_cell == k_cell).all(-1)
    same_row = ~is_self & ~same_position & (q_cell[:, 0] == k_cell[:, 0])
    n = max(1, len(query))
    shares = {name: mask.sum().item() / n for name, mask in
              (("self_share", is_self), ("same_position_share", same_position), ("same_row_share", same_row))}
    shares["other_share"] = 1.0 - sum(shares.values())
    return shares


def attention_stats(
    q: torch.Tensor, k: torch.Tensor, layout: Layout, layer: int, topk: int = 50, scale: float | None = None, full: bool = False
) -> LayerStats:
    """:class:`LayerStats` of one scene's attention from ``q, k [heads, T, head_dim]``, chunk
    by chunk over queries: the ``T x T`` matrix is never held at once unless ``full``."""
    heads, T, dim = q.shape
    scale = dim**-0.5 if scale is None else scale
    token = torch.arange(T, device=q.device)
    patch_tokens = token[layout.is_patch(token)]
    n_patch = len(patch_tokens)
    if full and n_patch > MAX_FULL_TOKENS:
        raise ValueError(f"full=True keeps a {n_patch} x {n_patch} matrix; at most {MAX_FULL_TOKENS} patch tokens allowed")
    k_patch = k.float()
    best_value = torch.empty(0, device=q.device)
    best_index = torch.empty(0, dtype=torch.long, device=q.device)
    peak, entropy_sum = 0.0, 0.0
    matrix = torch.empty(n_patch, n_patch) if full else None
    chunk = max(1, CHUNK_ELEMENTS // (heads * T))
    for start in range(0, n_patch, chunk):
        rows = patch_tokens[start : start + chunk]
        probs = torch.softmax(q[:, rows].float() @ k_patch.transpose(-1, -2) * scale, dim=-1).mean(0)
        probs = probs[:, patch_tokens]  # [c, n_patch], head-averaged, patch keys only
        peak = max(peak, probs.max().item())
        rowwise = probs / probs.sum(-1, keepdim=True)
        entropy_sum += -(rowwise * rowwise.clamp_min(1e-30).log()).sum().item()
        if matrix is not None:
            matrix[start : start + len(rows)] = probs.cpu()
        values, flat = probs.reshape(-1).topk(min(topk, probs.numel()))
        best_value = torch.cat([best_value, values])
        best_index = torch.cat([best_index, flat + start * n_patch])
        best_value, order = best_value.topk(min(topk, len(best_value)))
        best_index = best_index[order]
    query, key = best_index // n_patch, best_index % n_patch
    q_frame, q_cell = patch_coordinates(query, layout)
    k_frame, k_cell = patch_coordinates(key, layout)
    return LayerStats(
        layer=layer, peak=peak, entropy=entropy_sum / n_patch, **classify(query, key, layout),
        distinct_keys=len(torch.unique(key)),
        topk=TopK(best_value.cpu(), query.cpu(), key.cpu(), q_frame.cpu(), q_cell.cpu(), k_frame.cpu(), k_cell.cpu()),
        matrix=matrix,
    )


def _as_scene(images: torch.Tensor) -> torch.Tensor:
    images = images.unsqueeze(0) if images.ndim == 4 else images
    if images.ndim != 5 or images.shape[0] != 1:
        raise ValueError(f"images must be one scene, [S, 3, H, W] or [1, S, 3, H, W]; got {tuple(images.shape)}")
    return images


def _layers(adapter: FamilyAdapter, layers: Iterable[int] | None) -> list[int]:
    count = len(adapter.global_blocks())
    chosen = list(range(count)) if layers is None else sorted(set(layers))
    if any(not 0 <= g < count for g in chosen):
        raise ValueError(f"layers must be global layer indices in 0..{count - 1}; got {chosen}")
    return chosen


def _global_layout(t: torch.Tensor, layout: Layout) -> torch.Tensor:
    """``[1, heads, T, D]`` (global) or ``[S, heads, P, D]`` (run per frame, without the
    scene's extra tokens, which are zero here) -> ``[heads, T, D]``."""
    if t.shape[0] == 1:
        return t[0]
    frames = t.transpose(0, 1).reshape(t.shape[1], layout.frames * layout.tokens_per_frame, t.shape[-1])
    return torch.cat([frames, frames.new_zeros(t.shape[1], layout.extra, t.shape[-1])], dim=1)


@torch.no_grad()
def capture(model: nn.Module, images: torch.Tensor, layers: Iterable[int] | None = None, topk: int = 50, full: bool = False) -> list[LayerStats]:
    """:class:`LayerStats` of each chosen global layer (all by default) of ``model`` (patched
    or not) on one scene ``[S, 3, H, W]``. Each layer's statistics are computed from the
    ``q, k`` its attention forms, in the global layout even where a patch runs it per frame,
    inside a forward hook, so the outputs are unchanged and only one layer's ``q, k`` is
    alive at a time. ``full=True`` also keeps each patch-to-patch matrix (small inputs only)."""
    adapter = detect(model)
    blocks = adapter.global_blocks()
    stats: list[LayerStats] = []

    def hook_for(g: int):
        def hook(attn, args, kwargs, output):
            layout = seen[-1]
            if layout.batch != 1:
                raise ValueError(f"capture analyses one scene; the model ran {layout.batch}")
            where = lambda: f"global layer {g}, analysed,"  # noqa: E731
            bound = adapter.bound(where, "attention", args[1:], kwargs)
            masked = [n for n in ("attn_mask", "past_key_values") if bound.get(n) is not None]
            if masked:
                raise ValueError(f"avggt: {where()} received {' and '.join(masked)}: the statistics are of an unmasked, "
                                 "uncached attention, so a causal model's (StreamVGGT's) would be wrong; it is not analysed")
            q, k, _ = adapter.attention_qkv(attn, args[0], bound.get(adapter.attention_pos()))
            stats.append(attention_stats(_global_layout(q, layout), _global_layout(k, layout), layout, g, topk, attn.scale, full))

        return hook

    handles = [blocks[g].attn.register_forward_hook(hook_for(g), with_kwargs=True) for g in _layers(adapter, layers)]
    try:
        with entry_layouts(adapter) as seen:
            model(_as_scene(images) if torch.is_tensor(images) else images)
    finally:
        for h in handles:
            h.remove()
    return stats


@contextmanager
def entry_layouts(adapter: FamilyAdapter) -> Iterator[list[Layout]]:
    """While active, every call of the model's entry method appends its layout to the
    yielded list (an instance attribute shadows the method, and is removed after)."""
    entry, name = adapter.entry(), adapter.entry_method
    method, seen = getattr(entry, name), []

    def observed(*args, **kwargs):
        seen.append(adapter.call_layout(args, kwargs)[0])
        return method(*args, **kwargs)

    setattr(entry, name, observed)
    try:
        yield seen
    finally:
        delattr(entry, name)
