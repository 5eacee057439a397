"""Small random-weight stand-ins for every family (VGGT, pi3, Pi3X, VGGT-Omega, Depth
Anything 3, MapAnything, StreamVGGT, STream3R, WorldMirror 2.0), for tests, benchmarks, the demo and the planner.

They mirror the upstream module trees and forward semantics (so ``patch_model`` treats
them as it treats the real classes) and are written here; no upstream code is used.
"""

from __future__ import annotations

import torch
from torch import nn

from . import da3, mapanything, stream3r, streamvggt, vggt_omega, worldmirror
from .da3 import DepthAnything3Net
from .mapanything import MapAnything
from .pi3 import Pi3, Pi3X
from .stream3r import STream3R
from .streamvggt import StreamVGGT
from .vggt import VGGT, Aggregator
from .vggt_omega import VGGTOmega
from .worldmirror import WorldMirror

__all__ = [
    "Aggregator", "DepthAnything3Net", "MapAnything", "Pi3", "Pi3X", "STream3R", "StreamVGGT", "VGGT", "VGGTOmega", "WorldMirror", "build",
    "make_sensitive", "random_images",
]

CLASSES = {
    "vggt": VGGT, "vggt_aggregator": Aggregator, "pi3": Pi3, "pi3x": Pi3X,
    "vggt_omega": VGGTOmega, "vggt_omega_aggregator": vggt_omega.Aggregator,
    "da3": DepthAnything3Net, "da3_backbone": da3.DinoVisionTransformer,
    "mapanything": MapAnything, "mapanything_trunk": mapanything.MultiViewAlternatingAttentionTransformerIFR,
    "streamvggt": StreamVGGT, "streamvggt_aggregator": streamvggt.Aggregator,
    "worldmirror": WorldMirror, "worldmirror_trunk": worldmirror.VisualGeometryTransformer,
    "stream3r": STream3R, "stream3r_aggregator": stream3r.STreamAggregator,
}


def build(family: str, **kwargs) -> nn.Module:
    """A stand-in model of ``family`` (one of :data:`CLASSES`) in eval mode, with what
    upstream leaves to a checkpoint (VGGT-Omega's key-bias masks) set."""
    if family not in CLASSES:
        raise ValueError(f"family must be one of {sorted(CLASSES)}; got {family!r}")
    return vggt_omega.init_bias_masks(CLASSES[family](**kwargs)).eval()


@torch.no_grad()
def make_sensitive(model: nn.Module, gamma: float = 0.5, special_std: float = 1.0) -> nn.Module:
    """Raise every layer-scale gain to ``gamma`` and give special tokens unit scale, so every
    layer (and the first-frame tokens) visibly changes the output; upstream's 0.01 gains make
    a random model nearly the identity and hide attention bugs."""
    for name, param in model.named_parameters():
        if name.endswith(("ls1.gamma", "ls2.gamma")):
            param.fill_(gamma)
        elif name.split(".")[-1] in ("camera_token", "register_token", "cam_token", "reg_token"):
            param.normal_(std=special_std)
    return model


def random_images(batch: int, frames: int, height: int, width: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    """Images in [0, 1], ``[batch, frames, 3, height, width]``."""
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, frames, 3, height, width, generator=gen).to(dtype)
