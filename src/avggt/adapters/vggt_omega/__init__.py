"""VGGT-Omega (facebookresearch/vggt-omega): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..family import Family, Upstream
from ..parts.conventions import depth_to_world, one_scene, vggt_pose_and_depth
from .adapter import VGGTOmegaAdapter
from .memory import VGGTOmegaMemory


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """VGGT's pose encoding and depth; no point head, so ``points`` are its depth
    unprojected by its cameras, with the depth confidence."""
    out = vggt_pose_and_depth(raw, height, width)
    return {**out, "points": depth_to_world(out["depth"], out["extrinsic"], out["intrinsic"]), "conf": out["depth_conf"]}


def construct(cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    """Upstream's class; with random weights (``state`` None) drawn by upstream's own ViT
    init: its ``__init__`` leaves the layer scales and the key-bias masks (DINOv3's) to the
    checkpoint, in ``torch.empty`` memory (NaN masks: every output NaN)."""
    model = cls()
    if state is None:
        from vggt_omega.models.layers.vision_transformer import init_weights_vit

        model.apply(init_weights_vit)
    return model


FAMILY = Family(
    name="vggt_omega", adapter=VGGTOmegaAdapter, memory=VGGTOmegaMemory,
    upstream=Upstream("vggt_omega.models", "VGGTOmega", "pip install git+https://github.com/facebookresearch/vggt-omega",
                      "facebook/VGGT-Omega"),
    key_marks=("aggregator.inter_frame_blocks.",), inputs=one_scene, outputs=outputs, stand_in="vggt_omega",
    stand_in_sizes=dict(embed_dim=1024, num_heads=16),  # 24 + 24 blocks of 1024 (its encoder a conv patch embedding here)
    stand_in_parts="a conv patch embedding and linear heads", patch=16, width=512, construct=construct,
    frame_chunk=8,  # its dense heads' frames_chunk_size
    global_layers=19,
)
