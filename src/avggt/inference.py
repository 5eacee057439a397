"""Running a (patched) VGGT / pi3 model on images and putting its outputs in one convention."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import nn

from .geometry import extrinsic_to_c2w, quaternion_to_matrix, vggt_pose_to_cameras
from .memory import check_memory, memory_mode, model_device, takes_host_images

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


@torch.no_grad()
def predict(
    model: nn.Module, family: str, images: torch.Tensor, dtype: str = "fp32", frame_parallel: bool = False,
    memory: str | None = None,
) -> dict[str, torch.Tensor] | None:
    """Run ``model`` on ``images [S, 3, H, W]`` (one scene) under autocast for bf16 / fp16 and
    return one scene's outputs: ``extrinsic [S,3,4]`` (world-to-camera), ``camera_to_world
    [S,4,4]``, ``intrinsic [S,3,3]`` (VGGT only), ``depth [S,H,W]`` (VGGT only), ``points
    [S,H,W,3]`` (world), ``conf [S,H,W]`` and, for pi3, ``local_points``. With
    ``frame_parallel`` the frames are split over the ``torch.distributed`` processes
    (:func:`avggt.distributed.run`) and the outputs come back on rank 0, ``None`` elsewhere.
    ``memory`` runs this call in that memory mode (:data:`avggt.memory.MEMORY_MODES`; an
    unpatched model with its original maths), the model's own patch put back after it.

    ``images`` may be in host memory while the model is on a GPU: they are moved to the
    model's device, or, where the model reads them a chunk of frames at a time and moves
    each chunk itself (:func:`avggt.memory.takes_host_images`: VGGT and pi3 in the chunked
    modes), left where they are, so they never take device memory whole. Autocast runs
    for the model's device."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}; got {dtype!r}")
    if memory is not None:
        check_memory(memory)
    device = model_device(model, images.device)
    amp = torch.autocast(device.type, dtype=DTYPES[dtype]) if dtype != "fp32" else contextlib.nullcontext()
    mode = contextlib.nullcontext() if memory is None else memory_mode(model, memory)
    with amp, mode:
        if not takes_host_images(model):
            images = images.to(device)
        if frame_parallel:
            from .distributed import run

            raw = run(model, *model_inputs(family, images))
        else:
            raw = model(*model_inputs(family, images))
    return None if raw is None else standardize(family, raw, images.shape[-2], images.shape[-1])


IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def model_inputs(family: str, images: torch.Tensor) -> tuple[Any, ...]:
    """The positional arguments of ``family``'s forward for one scene ``images [S, 3, H, W]``
    in [0, 1]: the images as ``[1, S, 3, H, W]`` (VGGT, VGGT-Omega, pi3 take them in [0, 1],
    Depth Anything 3 normalised with ImageNet's mean and std, as its input processor does),
    or MapAnything's list of views ``{"img": [1, 3, H, W], "data_norm_type": ["dinov2"]}``
    (ImageNet-normalised, DINOv2's convention)."""
    if family in ("da3", "mapanything"):
        mean = images.new_tensor(IMAGENET_MEAN)[:, None, None]
        std = images.new_tensor(IMAGENET_STD)[:, None, None]
        images = (images - mean) / std
    if family == "mapanything":
        return ([{"img": view[None], "data_norm_type": ["dinov2"]} for view in images],)
    return (images[None],)


def _depth_to_world(depth: torch.Tensor, extrinsic: torch.Tensor, intrinsic: torch.Tensor) -> torch.Tensor:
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


def _cameras(extrinsic: torch.Tensor, intrinsic: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    out = {"extrinsic": extrinsic, "camera_to_world": extrinsic_to_c2w(extrinsic)}
    if intrinsic is not None:
        out["intrinsic"] = intrinsic
    return out


def standardize(family: str, raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Upstream outputs (batch of one) -> the common names above, in float32.

    VGGT: its pose encoding, depth and point maps. VGGT-Omega: the same pose encoding and
    depth, and no point head, so ``points`` are its depth unprojected by its cameras, with
    the depth confidence. pi3 / Pi3X: camera-to-world poses, world and local points,
    confidence logits (sigmoid). Depth Anything 3: world-to-camera ``extrinsics`` and
    ``intrinsics`` (its stand-in: a VGGT-style ``pose_enc`` decoding to camera-to-world),
    depth unprojected to points. MapAnything: one dict a view with world ``pts3d``, ``conf``
    and, upstream, camera-frame ``pts3d_cam`` (as ``local_points``) and the camera-to-world
    ``cam_trans`` / ``cam_quats`` (xyzw)."""
    if family in ("vggt", "vggt_omega"):
        pose = raw["pose_enc"][-1] if isinstance(raw["pose_enc"], (list, tuple)) else raw["pose_enc"]
        extrinsic, intrinsic = vggt_pose_to_cameras(pose[0].float(), height, width)
        depth = raw["depth"][0, ..., 0].float()
        out = {**_cameras(extrinsic, intrinsic), "depth": depth, "depth_conf": raw["depth_conf"][0].float()}
        if family == "vggt":
            return {**out, "points": raw["world_points"][0].float(), "conf": raw["world_points_conf"][0].float()}
        return {**out, "points": _depth_to_world(depth, extrinsic, intrinsic), "conf": out["depth_conf"]}
    if family in ("pi3", "pi3x"):
        c2w = raw["camera_poses"][0].float()
        return {
            "extrinsic": torch.linalg.inv(c2w)[:, :3],
            "camera_to_world": c2w,
            "points": raw["points"][0].float(),
            "local_points": raw["local_points"][0].float(),
            "conf": torch.sigmoid(raw["conf"][0, ..., 0].float()),
        }
    if family == "da3":
        depth = raw["depth"][0].float()
        if "extrinsics" in raw:
            extrinsic, intrinsic = raw["extrinsics"][0].float(), raw["intrinsics"][0].float()
        else:
            c2w_3x4, intrinsic = vggt_pose_to_cameras(raw["pose_enc"][0].float(), height, width)
            extrinsic = extrinsic_to_c2w(c2w_3x4)[:, :3]  # the inverse of the decoded camera-to-world
        cams = _cameras(extrinsic, intrinsic)
        return {**cams, "depth": depth, "depth_conf": raw["depth_conf"][0].float(),
                "points": _depth_to_world(depth, extrinsic, intrinsic), "conf": raw["depth_conf"][0].float()}
    if family == "mapanything":
        out = {"points": torch.cat([v["pts3d"] for v in raw]).float(), "conf": torch.cat([v["conf"] for v in raw]).float()}
        if all("pts3d_cam" in v for v in raw):
            out["local_points"] = torch.cat([v["pts3d_cam"] for v in raw]).float()
        if all("cam_trans" in v and "cam_quats" in v for v in raw):
            c2w = torch.eye(4).repeat(len(raw), 1, 1)
            c2w[:, :3, :3] = quaternion_to_matrix(torch.cat([v["cam_quats"] for v in raw]).float())
            c2w[:, :3, 3] = torch.cat([v["cam_trans"] for v in raw]).float()
            out.update(extrinsic=torch.linalg.inv(c2w)[:, :3], camera_to_world=c2w)
        return out
    raise ValueError(f"family must be one of vggt, vggt_omega, pi3, pi3x, da3, mapanything; got {family!r}")
