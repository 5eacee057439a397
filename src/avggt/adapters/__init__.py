"""One adapter per model family; :func:`detect` picks the one that fits a model's structure."""

from __future__ import annotations

from torch import nn

from .base import FamilyAdapter
from .da3 import DA3Adapter
from .mapanything import MapAnythingAdapter
from .pi3 import Pi3Adapter
from .vggt import VGGTAdapter
from .vggt_omega import VGGTOmegaAdapter

ADAPTERS: tuple[type[FamilyAdapter], ...] = (VGGTAdapter, VGGTOmegaAdapter, Pi3Adapter, DA3Adapter, MapAnythingAdapter)

__all__ = [
    "ADAPTERS", "DA3Adapter", "FamilyAdapter", "MapAnythingAdapter", "Pi3Adapter", "VGGTAdapter", "VGGTOmegaAdapter", "detect",
]


SUPPORTED = "a VGGT (or its Aggregator), VGGT-Omega, Pi3, Pi3X, Depth Anything 3 or MapAnything model"


def detect(model: nn.Module) -> FamilyAdapter:
    """The adapter for ``model``, found by structure (duck typing), so no upstream package is imported."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, {SUPPORTED}; got {type(model).__name__}")
    for adapter in ADAPTERS:
        if adapter.matches(model):
            found = adapter(model)
            reason = found.refusal()
            if reason is not None:
                raise TypeError(f"{type(model).__name__} looks like a {found.family_of()} model but avggt refuses it: {reason}")
            return found
    raise TypeError(
        f"model must be {SUPPORTED}; got {type(model).__name__}, which has none of their structures "
        "('aggregator.global_blocks', 'aggregator.inter_frame_blocks', a 'decoder' with 'decode', a DINOv2 "
        "backbone with 'alt_start', 'self_attention_blocks')"
    )
