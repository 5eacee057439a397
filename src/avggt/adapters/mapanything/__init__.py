"""MapAnything (facebookresearch/map-anything): everything avggt knows about the family."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ...geometry import quaternion_to_matrix
from ..family import Family, Upstream
from ..parts.conventions import imagenet_normalized
from .adapter import MapAnythingAdapter
from .memory import MapAnythingMemory


def inputs(images: torch.Tensor) -> tuple[Any, ...]:
    """One scene ``[S, 3, H, W]`` in [0, 1] as MapAnything's list of views ``{"img": [1, 3, H,
    W], "data_norm_type": ["dinov2"]}`` (ImageNet-normalised, DINOv2's convention)."""
    return ([{"img": view[None], "data_norm_type": ["dinov2"]} for view in imagenet_normalized(images)],)


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """One dict a view with world ``pts3d``, ``conf`` and, upstream, camera-frame
    ``pts3d_cam`` (as ``local_points``) and the camera-to-world ``cam_trans`` / ``cam_quats``
    (xyzw); the cameras on the device of the points."""
    out = {"points": torch.cat([v["pts3d"] for v in raw]).float(), "conf": torch.cat([v["conf"] for v in raw]).float()}
    if all("pts3d_cam" in v for v in raw):
        out["local_points"] = torch.cat([v["pts3d_cam"] for v in raw]).float()
    if all("cam_trans" in v and "cam_quats" in v for v in raw):
        quats = torch.cat([v["cam_quats"] for v in raw]).float()
        c2w = torch.eye(4, device=quats.device).repeat(len(raw), 1, 1)
        c2w[:, :3, :3] = quaternion_to_matrix(quats)
        c2w[:, :3, 3] = torch.cat([v["cam_trans"] for v in raw]).float()
        out.update(extrinsic=torch.linalg.inv(c2w)[:, :3], camera_to_world=c2w)
    return out


def construct(cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    raise ValueError("MapAnything is built from its hub configuration: give --weights as its Hugging Face id "
                     "(facebook/map-anything) or a folder holding config.json and model.safetensors")


FAMILY = Family(
    name="mapanything", adapter=MapAnythingAdapter, memory=MapAnythingMemory,
    upstream=Upstream("mapanything.models", "MapAnything", "pip install git+https://github.com/facebookresearch/map-anything",
                      "facebook/map-anything"),
    key_marks=("info_sharing.self_attention_blocks.",), inputs=inputs, outputs=outputs, stand_in="mapanything",
    stand_in_sizes=dict(dim=1024, depth=16, num_heads=16, indices=(7, 11)),  # V1.1: a 16-layer trunk of 1024, heads read 7 and 11
    stand_in_parts="a conv patch encoder and a linear head in place of DINOv2 and its DPT head", construct=construct,
    random_stand_in="upstream MapAnything needs its hub configuration to be built", from_folder=True, image_tensor=False,
    global_layers=12,  # V1's (V1.1 has 8)
)
