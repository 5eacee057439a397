"""Input and output conventions several families share: ImageNet normalisation, cameras
from world-to-camera matrices, depth maps unprojected to world points."""

from __future__ import annotations

from typing import Any

import torch

from ...geometry import extrinsic_to_c2w, vggt_pose_to_cameras

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def one_scene(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` in [0, 1] as the forward's one argument ``[1, S, 3, H, W]``."""
    return (images[None],)


def imagenet_normalized(images: torch.Tensor) -> torch.Tensor:
    """Images ``[..., 3, H, W]`` in [0, 1] normalised with ImageNet's mean and std."""
    mean = images.new_tensor(IMAGENET_MEAN)[:, None, None]
    std = images.new_tensor(IMAGENET_STD)[:, None, None]
    return (images - mean) / std


def depth_to_world(depth: torch.Tensor, extrinsic: torch.Tensor, intrinsic: torch.Tensor) -> torch.Tensor:
    """World points ``[S, H, W, 3]`` of z-depth maps ``[S, H, W]`` seen by world-to-camera
    ``extrinsic [S, 3, 4]`` pinhole cameras ``intrinsic [S, 3, 3]`` (pixel ``(v, u)`` at ``(u, v)``)."""
    S, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    fx, fy = intrinsic[:, 0, 0, None, None], intrinsic[:, 1, 1, None, None]
    cx, cy = intrinsic[:, 0, 2, None, None], intrinsic[:, 1, 2, None, None]
    camera = torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)
    c2w = extrinsic_to_c2w(extrinsic)
    return camera @ c2w[:, None, :3, :3].transpose(-1, -2) + c2w[:, None, None, :3, 3]


def cameras(extrinsic: torch.Tensor, intrinsic: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``extrinsic`` (world-to-camera), its ``camera_to_world`` and, where given, ``intrinsic``."""
    out = {"extrinsic": extrinsic, "camera_to_world": extrinsic_to_c2w(extrinsic)}
    if intrinsic is not None:
        out["intrinsic"] = intrinsic
    return out


def vggt_pose_and_depth(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """The cameras of a VGGT-style last pose encoding (``pose_enc``), and the depth with its
    confidence (VGGT's and VGGT-Omega's heads)."""
    pose = raw["pose_enc"][-1] if isinstance(raw["pose_enc"], (list, tuple)) else raw["pose_enc"]
    extrinsic, intrinsic = vggt_pose_to_cameras(pose[0].float(), height, width)
    return {**cameras(extrinsic, intrinsic), "depth": raw["depth"][0, ..., 0].float(), "depth_conf": raw["depth_conf"][0].float()}
