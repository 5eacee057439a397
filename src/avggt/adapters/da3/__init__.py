"""Depth Anything 3 (ByteDance-Seed/Depth-Anything-3): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ...geometry import extrinsic_to_c2w, vggt_pose_to_cameras
from ..family import Family, Upstream
from ..parts.conventions import cameras, depth_to_world, imagenet_normalized
from .adapter import DA3Adapter
from .memory import DA3Memory

PRESETS = {384: "da3-small", 768: "da3-base", 1024: "da3-large", 1536: "da3-giant"}  # backbone width -> preset


def inputs(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` in [0, 1], normalised with ImageNet's mean and std as its
    input processor does, as ``[1, S, 3, H, W]``."""
    return (imagenet_normalized(images)[None],)


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """World-to-camera ``extrinsics`` and ``intrinsics`` (its stand-in: a VGGT-style
    ``pose_enc`` decoding to camera-to-world), depth unprojected to points."""
    depth = raw["depth"][0].float()
    if "extrinsics" in raw:
        extrinsic, intrinsic = raw["extrinsics"][0].float(), raw["intrinsics"][0].float()
    else:
        c2w_3x4, intrinsic = vggt_pose_to_cameras(raw["pose_enc"][0].float(), height, width)
        extrinsic = extrinsic_to_c2w(c2w_3x4)[:, :3]  # the inverse of the decoded camera-to-world
    return {**cameras(extrinsic, intrinsic), "depth": depth, "depth_conf": raw["depth_conf"][0].float(),
            "points": depth_to_world(depth, extrinsic, intrinsic), "conf": raw["depth_conf"][0].float()}


def construct(cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    """Upstream's net from the preset whose backbone width the checkpoint has (large for random weights)."""
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    width = None if state is None else state["backbone.pretrained.cls_token"].shape[-1]
    if width is not None and width not in PRESETS:
        raise ValueError(f"no Depth Anything 3 preset has a backbone {width} wide; known: {PRESETS}")
    return create_object(load_config(MODEL_REGISTRY[PRESETS.get(width, "da3-large")]))


FAMILY = Family(
    name="da3", adapter=DA3Adapter, memory=DA3Memory,
    upstream=Upstream("depth_anything_3.model.da3", "DepthAnything3Net",
                      "pip install --no-deps depth-anything-3 && pip install addict omegaconf", "depth-anything/DA3-LARGE"),
    key_marks=("backbone.pretrained.blocks.", "backbone.pretrained.camera_token"), inputs=inputs, outputs=outputs,
    stand_in="da3",
    # DA3-Large (its configs/da3-large.yaml: ViT-L, out_layers 11, 15, 19, 23, alt_start 8)
    stand_in_sizes=dict(embed_dim=1024, depth=24, num_heads=16, alt_start=8, out_layers=(11, 15, 19, 23)),
    stand_in_parts="its DINOv2-L backbone and a linear head in place of its DualDPT head", construct=construct,
    frame_chunk=8,  # its DualDPT head's chunk_size
    global_layers=14,  # DA3-Giant's (40 blocks from alt_start 13); DA3-Large has 8
)
