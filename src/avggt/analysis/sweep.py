"""Ablation sweeps: one setting varied, the deviation from the unpatched model, time and FLOPs."""

from __future__ import annotations

from typing import Any, Iterable

import torch
from torch import nn

from ..adapters.registry import detect, get_preset
from ..config import AVGGTConfig
from ..eval import compare


def parse_sweep(spec: str) -> tuple[str, list[Any]]:
    """``"t_early=0..12"`` or ``"sigma=1,2,4,6,9"`` (or ``"diagonal=true,false"``) -> name and values."""
    name, sep, values = spec.partition("=")
    if not sep or not values:
        raise ValueError(f"a sweep looks like 'param=0..12' or 'param=a,b,c'; got {spec!r}")
    if ".." in values:
        low, high = values.split("..")
        return name, list(range(int(low), int(high) + 1))

    def value(text: str) -> Any:
        lowered = text.lower()
        if lowered in ("true", "false"):
            return lowered == "true"
        if lowered in ("none", "null"):
            return None
        try:
            return int(text)
        except ValueError:
            return text

    return name, [value(v) for v in values.split(",")]


@torch.no_grad()
def sweep(
    model: nn.Module,
    images: torch.Tensor,
    param: str = "t_early",
    values: Iterable[Any] = range(13),
    base: AVGGTConfig | None = None,
    repeats: int = 1,
    dtype: str = "fp32",
) -> list[dict[str, Any]]:
    """Patch ``model`` with ``base`` (its family's preset by default) and ``param`` set to each
    of ``values`` in turn; one row per value with the deviation of the outputs (poses, depth,
    points, confidence; see :func:`avggt.eval.agreement`) from the unpatched model, time,
    FLOPs and speedup. The model is left unpatched."""
    base = get_preset(detect(model).family_of()) if base is None else base
    values = list(values)
    configs = [base.replace(**{param: v}) for v in values]
    rows = compare(model, images[0] if images.ndim == 5 else images, configs, dtype=dtype, repeats=repeats)
    rows[0][param] = "original"
    for row, v in zip(rows[1:], values):
        row["config"] = f"{param}={v}"
        row[param] = v
    return rows
