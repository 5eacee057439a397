"""VGGT (facebookresearch/vggt): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch

from ...geometry import vggt_pose_to_cameras
from ..family import Family, Upstream
from ..parts.conventions import cameras
from .adapter import VGGTAdapter
from .memory import VGGTMemory


def inputs(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` in [0, 1] as ``[1, S, 3, H, W]``, as VGGT takes it."""
    return (images[None],)


def pose_and_depth(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """The cameras of VGGT's last pose encoding and its depth with confidence (VGGT, VGGT-Omega)."""
    pose = raw["pose_enc"][-1] if isinstance(raw["pose_enc"], (list, tuple)) else raw["pose_enc"]
    extrinsic, intrinsic = vggt_pose_to_cameras(pose[0].float(), height, width)
    return {**cameras(extrinsic, intrinsic), "depth": raw["depth"][0, ..., 0].float(), "depth_conf": raw["depth_conf"][0].float()}


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Its pose encoding, depth and point maps."""
    out = pose_and_depth(raw, height, width)
    return {**out, "points": raw["world_points"][0].float(), "conf": raw["world_points_conf"][0].float()}


FAMILY = Family(
    name="vggt", adapter=VGGTAdapter, memory=VGGTMemory,
    upstream=Upstream("vggt.models.vggt", "VGGT", "pip install git+https://github.com/facebookresearch/vggt", "facebook/VGGT-1B"),
    key_marks=("aggregator.global_blocks.",), inputs=inputs, outputs=outputs, stand_in="vggt",
    # VGGT-1B: DINOv2 ViT-L encoder, 24 + 24 blocks of 1024 wide, 16 heads, DPT heads of 256 features, a 4-block camera trunk
    stand_in_sizes=dict(embed_dim=1024, num_heads=16, encoder_depth=24, head_features=256,
                        head_channels=(256, 512, 1024, 1024), head_hidden=32, camera_depth=4, camera_heads=16),
    stand_in_parts="a DINOv2-L-sized encoder, DPT heads and a camera head of upstream's structure and size",
)
