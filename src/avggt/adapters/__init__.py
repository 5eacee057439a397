"""One adapter per model family; :func:`detect` picks the one that fits a model's structure."""

from __future__ import annotations

from torch import nn

from .base import FamilyAdapter
from .pi3 import Pi3Adapter
from .vggt import VGGTAdapter

ADAPTERS: tuple[type[FamilyAdapter], ...] = (VGGTAdapter, Pi3Adapter)

__all__ = ["ADAPTERS", "FamilyAdapter", "Pi3Adapter", "VGGTAdapter", "detect"]


def detect(model: nn.Module) -> FamilyAdapter:
    """The adapter for ``model``, found by structure (duck typing), so neither vggt nor pi3 is imported."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module (VGGT, its Aggregator, Pi3 or Pi3X); got {type(model).__name__}")
    for adapter in ADAPTERS:
        if adapter.matches(model):
            found = adapter(model)
            reason = found.refusal()
            if reason is not None:
                raise TypeError(f"{type(model).__name__} looks like a {found.family_of()} model but avggt refuses it: {reason}")
            return found
    raise TypeError(
        f"model must be a VGGT model (or its Aggregator), a Pi3 or a Pi3X model; got {type(model).__name__}, "
        "which has neither 'aggregator.global_blocks' / 'global_blocks' nor a 'decoder' with 'decode'"
    )
