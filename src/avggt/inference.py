"""Running a (patched) VGGT / pi3 model on images and putting its outputs in one convention."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import nn

from .geometry import extrinsic_to_c2w, vggt_pose_to_cameras

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


@torch.no_grad()
def predict(
    model: nn.Module, family: str, images: torch.Tensor, dtype: str = "fp32", frame_parallel: bool = False
) -> dict[str, torch.Tensor] | None:
    """Run ``model`` on ``images [S, 3, H, W]`` (one scene) under autocast for bf16 / fp16 and
    return one scene's outputs: ``extrinsic [S,3,4]`` (world-to-camera), ``camera_to_world
    [S,4,4]``, ``intrinsic [S,3,3]`` (VGGT only), ``depth [S,H,W]`` (VGGT only), ``points
    [S,H,W,3]`` (world), ``conf [S,H,W]`` and, for pi3, ``local_points``. With
    ``frame_parallel`` the frames are split over the ``torch.distributed`` processes
    (:func:`avggt.distributed.run`) and the outputs come back on rank 0, ``None`` elsewhere."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}; got {dtype!r}")
    device_type = images.device.type
    amp = torch.autocast(device_type, dtype=DTYPES[dtype]) if dtype != "fp32" else contextlib.nullcontext()
    with amp:
        if frame_parallel:
            from .distributed import run

            raw = run(model, images[None])
        else:
            raw = model(images[None])
    return None if raw is None else standardize(family, raw, images.shape[-2], images.shape[-1])


def standardize(family: str, raw: dict[str, Any], height: int, width: int) -> dict[str, torch.Tensor]:
    """Upstream output dicts (batch of one) -> the common names above, in float32."""
    if family == "vggt":
        extrinsic, intrinsic = vggt_pose_to_cameras(raw["pose_enc"][0].float(), height, width)
        return {
            "extrinsic": extrinsic,
            "camera_to_world": extrinsic_to_c2w(extrinsic),
            "intrinsic": intrinsic,
            "depth": raw["depth"][0, ..., 0].float(),
            "depth_conf": raw["depth_conf"][0].float(),
            "points": raw["world_points"][0].float(),
            "conf": raw["world_points_conf"][0].float(),
        }
    c2w = raw["camera_poses"][0].float()
    return {
        "extrinsic": torch.linalg.inv(c2w)[:, :3],
        "camera_to_world": c2w,
        "points": raw["points"][0].float(),
        "local_points": raw["local_points"][0].float(),
        "conf": torch.sigmoid(raw["conf"][0, ..., 0].float()),
    }
