"""From attention statistics to settings: the rotation test and a suggested schedule."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch
from torch import nn

from ..selection import Layout
from .stats import LayerStats, TopK, capture


@dataclass
class RotationResult:
    """Of a layer's top-k pairs on 180-degree-rotated inputs, mapped back to the original
    orientation: the share that are also top-k pairs of the original run (``pair_share``) and
    the share whose key is among the original top-k keys (``key_share``). Content-driven
    layers keep their pairs (shares near 1); position-driven ones do not."""

    layer: int
    pair_share: float
    key_share: float


def rotate_back(index: torch.Tensor, layout: Layout) -> torch.Tensor:
    """Patch indices in a 180-degree-rotated frame -> the same patches' indices in the original."""
    n_h, n_w = layout.grid
    per_frame = n_h * n_w
    frame, cell = index // per_frame, index % per_frame
    row, col = cell // n_w, cell % n_w
    return frame * per_frame + (n_h - 1 - row) * n_w + (n_w - 1 - col)


def stay_shares(original: TopK, rotated: TopK, layout: Layout) -> tuple[float, float]:
    """``(pair_share, key_share)`` of :class:`RotationResult` for one layer."""
    n = max(1, len(rotated.query))
    query, key = rotate_back(rotated.query, layout), rotate_back(rotated.key, layout)
    pairs = set(zip(original.query.tolist(), original.key.tolist()))
    keys = set(original.key.tolist())
    pair_share = sum((q, k) in pairs for q, k in zip(query.tolist(), key.tolist())) / n
    key_share = sum(k in keys for k in key.tolist()) / n
    return pair_share, key_share


def rotation_test(model: nn.Module, images: torch.Tensor, layers: Iterable[int] | None = None, topk: int = 50) -> list[RotationResult]:
    """Capture the top-k pairs on ``images`` and on the images rotated by 180 degrees, and
    report per layer how many keep their place once mapped back."""
    from ..adapters.registry import detect

    if not torch.is_tensor(images):
        raise ValueError(f"rotation_test rotates images: it needs an image tensor [S, 3, H, W]; got {type(images).__name__}")
    scene = images.unsqueeze(0) if images.ndim == 4 else images
    layout = detect(model).image_layout(scene)
    original = capture(model, scene, layers, topk)
    rotated = capture(model, scene.flip(-1).flip(-2), layers, topk)
    return [RotationResult(a.layer, *stay_shares(a.topk, b.topk, layout)) for a, b in zip(original, rotated)]


def alignment_score(stats: LayerStats) -> float:
    """How much a layer looks like cross-view alignment: the share of its top-k pairs that
    are not self, same-row or same-position pairs (the positional and hub patterns of early layers)."""
    return stats.other_share


def suggest_schedule(stats: list[LayerStats], threshold: float = 0.5, hub_fraction: float = 0.2) -> dict:
    """A ``t_early`` / ``t_end`` proposal from :func:`capture` statistics.

    Rule: a layer *aligns* when its :func:`alignment_score` is at least ``threshold`` and its
    top-k pairs reach at least ``hub_fraction * k`` distinct keys (not a few hub keys).
    ``t_early`` is the first aligning layer: the ones before it are turned into frame
    attention. ``t_end`` is the last aligning layer when later layers stop aligning (they
    can be turned into frame attention too), else ``None``. Returns
    ``dict(t_early=, t_end=, reasons=[...])``.
    """
    if not stats:
        raise ValueError("suggest_schedule needs the statistics of at least one layer")
    stats = sorted(stats, key=lambda s: s.layer)
    aligns = {s.layer: alignment_score(s) >= threshold and s.distinct_keys >= hub_fraction * len(s.topk.key) for s in stats}
    reasons = []
    for s in stats:
        verdict = "aligns" if aligns[s.layer] else "does not align"
        reasons.append(
            f"layer {s.layer}: {verdict} (other {s.other_share:.2f}, self {s.self_share:.2f}, same row "
            f"{s.same_row_share:.2f}, same position {s.same_position_share:.2f}, {s.distinct_keys} distinct keys)"
        )
    aligned = [g for g, ok in aligns.items() if ok]
    last = stats[-1].layer
    if not aligned:
        reasons.append(f"no layer aligns at threshold {threshold}: every layer could run as frame attention")
        return {"t_early": last + 1, "t_end": None, "reasons": reasons}
    t_early, t_end = aligned[0], aligned[-1] if aligned[-1] < last else None
    early = f"layers 0..{t_early - 1} can run per frame" if t_early > 1 else "layer 0 can run per frame" if t_early else "no early layer can run per frame"
    reasons.append(f"t_early = {t_early}: the first layer that aligns; {early}")
    if t_end is not None:
        reasons.append(f"t_end = {t_end}: no layer after it aligns; layers {t_end + 1}..{last} can run per frame")
    return {"t_early": t_early, "t_end": t_end, "reasons": reasons}
