"""STream3R (NIRVANALAN/STream3R): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..family import Family, Upstream
from ..parts.aggregator import VGGT_1B_SIZES
from ..parts.conventions import one_scene, vggt_pose_and_depth
from .adapter import CACHE_WINDOW, STream3RAdapter, is_empty
from .memory import STream3RMemory

ITERATIONS = 4  # the camera head's refinement iterations, each with its own cache (StreamSession's camera_head_iterations)


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Its pose encoding, depth and point maps (VGGT's names)."""
    out = vggt_pose_and_depth(raw, height, width)
    return {**out, "points": raw["world_points"][0].float(), "conf": raw["world_points_conf"][0].float()}


def _trimmed(cached: torch.Tensor, tokens_per_frame: int) -> torch.Tensor:
    """Upstream's window trim of a flat ``[B, H, T*P, D]`` cache: frame 0's tokens and the last frames' of the window."""
    recent = max(tokens_per_frame, cached.shape[2] - CACHE_WINDOW.recent * tokens_per_frame)
    return torch.cat([cached[:, :, :tokens_per_frame], cached[:, :, recent:]], dim=2)


def stream_step(model: nn.Module, images: torch.Tensor, trunk: list, camera: list,
                mode: str = "causal") -> tuple[dict[str, torch.Tensor], list, list]:
    """One frame ``images [B, 1, 3, H, W]`` as upstream's ``StreamSession(model, mode)`` runs it:
    the model with the aggregator's cache ``trunk`` and the camera head's ``camera`` (as
    :func:`stream_caches` starts them), then, in ``"window"`` mode, upstream's tensors trimmed to frame 0
    and the last 5 frames (a patched trunk's cache lets go of them itself)."""
    out = model(images, mode=mode, aggregator_kv_cache_list=trunk, camera_head_kv_cache_list=camera)
    trunk, camera = out["aggregator_kv_cache_list"], out["camera_head_kv_cache_list"]
    if mode == "window":
        agg = model.aggregator
        P = (images.shape[-2] // agg.patch_size) * (images.shape[-1] // agg.patch_size) + agg.patch_start_idx
        trunk = [[_trimmed(t, P) for t in e] if isinstance(e, list) and not is_empty(e) else e for e in trunk]
        camera = [[[_trimmed(t, 1) for t in e] for e in blocks] for blocks in camera]
    raw = {name: out[name] for name in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")}
    return raw, trunk, camera


def stream_caches(model: nn.Module) -> tuple[list, list]:
    """The caches a stream of ``model`` starts from, as upstream's ``StreamSession`` makes them:
    an empty ``[k, v]`` a global layer, and one a camera-head block for each refinement iteration."""
    return ([[None, None] for _ in model.aggregator.global_blocks],
            [[[None, None] for _ in range(model.camera_head.trunk_depth)] for _ in range(ITERATIONS)])


FAMILY = Family(
    name="stream3r", adapter=STream3RAdapter, memory=STream3RMemory,
    upstream=Upstream("stream3r.models.stream3r", "STream3R",
                      "git clone https://github.com/NIRVANALAN/STream3R and put it on PYTHONPATH", "yslan/STream3R"),
    key_marks=("aggregator.global_blocks.",), inputs=one_scene, outputs=outputs,
    stand_in="stream3r", stand_in_sizes=VGGT_1B_SIZES,
    stand_in_parts="a DINOv2-L-sized encoder, DPT heads and a camera head with its own cache, of upstream's structure and size",
    from_folder=True, global_layers=24, frame_chunk=8,  # DPT heads: frames_chunk_size 8
    stream_step=stream_step, stream_caches=stream_caches,
    stream_modes={"causal": None, "window": CACHE_WINDOW.anchors + CACHE_WINDOW.recent},  # the earlier frames each cache keeps at most
)
