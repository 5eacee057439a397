"""WorldMirror 2.0 (Tencent-Hunyuan/HY-World-2.0): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch

from ..family import Family, Upstream
from ..parts.aggregator import VGGT_1B_SIZES
from ..parts.conventions import cameras
from .adapter import WorldMirrorAdapter
from .memory import WorldMirrorMemory

INSTALL = ("git clone https://github.com/Tencent-Hunyuan/HY-World-2.0 and put it on PYTHONPATH "
           "(its requirements: flash-attn and gsplat among them)")


def inputs(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` in [0, 1] as its views ``{"img": [1, S, 3, H, W]}`` (no priors:
    ``cond_flags`` stays upstream's default, none)."""
    return ({"img": images[None]},)


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Its camera-to-world ``camera_poses`` and ``camera_intrs``, depth with its confidence,
    world points ``pts3d`` with theirs, and the normals."""
    c2w = raw["camera_poses"][0].float()
    out = cameras(torch.linalg.inv(c2w)[:, :3], raw["camera_intrs"][0].float())
    return {**out, "depth": raw["depth"][0, ..., 0].float(), "depth_conf": raw["depth_conf"][0].float(),
            "points": raw["pts3d"][0].float(), "conf": raw["pts3d_conf"][0].float(), "normals": raw["normals"][0].float()}


FAMILY = Family(
    name="worldmirror", adapter=WorldMirrorAdapter, memory=WorldMirrorMemory,
    upstream=Upstream("hyworld2.worldrecon.hyworldmirror.models.models.worldmirror", "WorldMirror", INSTALL,
                      "tencent/HY-World-2.0"),  # the checkpoint in its HY-WorldMirror-2.0 folder
    key_marks=("visual_geometry_transformer.global_blocks.",), inputs=inputs, outputs=outputs, stand_in="worldmirror",
    # the released ("large") model: DINOv2 ViT-L with registers, 24 + 24 blocks of 1024, 16 heads, DPT heads of 256, a 4-block camera head
    stand_in_sizes=VGGT_1B_SIZES,
    stand_in_parts="a DINOv2-L-sized encoder, the camera, depth, point and normal heads (no Gaussian head)",
    image_tensor=False, frame_chunk=8,  # its DPT heads' frames_chunk_size
    global_layers=24,
)
