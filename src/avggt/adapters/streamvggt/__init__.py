"""StreamVGGT (wzzheng/StreamVGGT): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..family import Family, Upstream
from ..parts.aggregator import VGGT_1B_SIZES
from ..parts.conventions import vggt_pose_and_depth
from .adapter import StreamVGGTAdapter
from .memory import StreamVGGTMemory


def inputs(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` as upstream's ``forward(views)`` takes it: a list of ``{"img": [1, 3, H, W]}``."""
    return ([{"img": frame[None]} for frame in images],)


def _as_vggt(ress: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Upstream's per-frame result dicts as VGGT's predictions ``[B, S, ...]``."""
    stack = lambda name: torch.stack([r[name] for r in ress], dim=1)  # noqa: E731
    return {"pose_enc": stack("camera_pose"), "depth": stack("depth"), "depth_conf": stack("depth_conf"),
            "world_points": stack("pts3d_in_other_view"), "world_points_conf": stack("conf")}


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Its cameras, depth and point maps (from ``ress``, one dict a frame; or VGGT-style predictions)."""
    raw = _as_vggt(raw.ress) if hasattr(raw, "ress") else raw
    out = vggt_pose_and_depth(raw, height, width)
    return {**out, "points": raw["world_points"][0].float(), "conf": raw["world_points_conf"][0].float()}


def stream_step(model: nn.Module, images: torch.Tensor, trunk: list, camera: list) -> tuple[dict[str, torch.Tensor], list, list]:
    """One frame ``images [B, 1, 3, H, W]`` as upstream's ``StreamVGGT.inference`` runs it: the
    aggregator with its cache ``trunk``, the camera head with its own ``camera``, the depth
    and point heads; returns VGGT-style predictions and the two caches."""
    frames = 0 if trunk[0] is None else trunk[0][0].shape[2]  # as upstream reads it
    tokens, start, trunk = model.aggregator(images, past_key_values=trunk, use_cache=True, past_frame_idx=frames)
    with torch.amp.autocast("cuda", enabled=False):
        poses, camera = model.camera_head(tokens, past_key_values_camera=camera, use_cache=True)
        depth, depth_conf = model.depth_head(tokens, images=images, patch_start_idx=start)
        points, points_conf = model.point_head(tokens, images=images, patch_start_idx=start)
    raw = {"pose_enc": poses[-1], "depth": depth, "depth_conf": depth_conf, "world_points": points, "world_points_conf": points_conf}
    return raw, trunk, camera



def stream_caches(model: nn.Module) -> tuple[list, list]:
    """The caches a stream of ``model`` starts from, as upstream's ``StreamVGGT.inference``
    makes them: one entry a global layer of the aggregator, one a block of the camera head's trunk."""
    return [None] * len(model.aggregator.global_blocks), [None] * model.camera_head.trunk_depth


FAMILY = Family(
    name="streamvggt", adapter=StreamVGGTAdapter, memory=StreamVGGTMemory,
    upstream=Upstream("streamvggt.models.streamvggt", "StreamVGGT",
                      "git clone https://github.com/wzzheng/StreamVGGT and put its src/ on PYTHONPATH", "lch01/StreamVGGT"),
    key_marks=("aggregator.global_blocks.",), inputs=inputs, outputs=outputs, stand_in="streamvggt",
    stand_in_sizes=VGGT_1B_SIZES,
    stand_in_parts="a DINOv2-L-sized encoder, DPT heads and a causal camera head of upstream's structure and size",
    image_tensor=False, stream_step=stream_step, stream_caches=stream_caches, frame_chunk=8,  # its DPT heads run frames_chunk_size 8 at once
    global_layers=24,
)
