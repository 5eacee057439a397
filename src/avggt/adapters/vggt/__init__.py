"""VGGT (facebookresearch/vggt): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch

from ..family import Family, Upstream
from ..parts.aggregator import VGGT_1B_SIZES
from ..parts.conventions import one_scene, vggt_pose_and_depth
from .adapter import VGGTAdapter
from .memory import VGGTMemory


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Its pose encoding, depth and point maps."""
    out = vggt_pose_and_depth(raw, height, width)
    return {**out, "points": raw["world_points"][0].float(), "conf": raw["world_points_conf"][0].float()}


FAMILY = Family(
    name="vggt", adapter=VGGTAdapter, memory=VGGTMemory,
    upstream=Upstream("vggt.models.vggt", "VGGT", "pip install git+https://github.com/facebookresearch/vggt", "facebook/VGGT-1B"),
    key_marks=("aggregator.global_blocks.",), inputs=one_scene, outputs=outputs, stand_in="vggt",
    # VGGT-1B: DINOv2 ViT-L encoder, 24 + 24 blocks of 1024 wide, 16 heads, DPT heads of 256 features, a 4-block camera trunk
    stand_in_sizes=VGGT_1B_SIZES,
    stand_in_parts="a DINOv2-L-sized encoder, DPT heads and a camera head of upstream's structure and size",
    frame_chunk=8,  # its DPT heads' frames_chunk_size
    global_layers=24,
)
