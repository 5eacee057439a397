"""pi3 and Pi3X (yyfz/Pi3): everything avggt knows about the two families."""

from __future__ import annotations

from typing import Any

import torch

from ..family import Family, Upstream
from ..parts.conventions import one_scene
from .adapter import Pi3Adapter, Pi3XAdapter
from .memory import Pi3Memory, Pi3XMemory

INSTALL = "pip install git+https://github.com/yyfz/Pi3"
# The same encoder as VGGT-1B (DINOv2 ViT-L), 36 decoder blocks of 1024, three head decoders of 5 blocks
SIZES = dict(embed_dim=1024, num_heads=16, enc_depth=24, head_depth=5)
PARTS = ("a DINOv2-L-sized encoder, pi3's point / confidence / camera decoders and camera head, with its linear "
         "point and confidence heads")


def outputs(raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Camera-to-world poses, world and local points, confidence logits (as a sigmoid)."""
    c2w = raw["camera_poses"][0].float()
    return {
        "extrinsic": torch.linalg.inv(c2w)[:, :3],
        "camera_to_world": c2w,
        "points": raw["points"][0].float(),
        "local_points": raw["local_points"][0].float(),
        "conf": torch.sigmoid(raw["conf"][0, ..., 0].float()),
    }


PI3 = Family(
    name="pi3", adapter=Pi3Adapter, memory=Pi3Memory, upstream=Upstream("pi3.models.pi3", "Pi3", INSTALL, "yyfz233/Pi3"),
    key_marks=("decoder.", "register_token"), inputs=one_scene, outputs=outputs, stand_in="pi3",
    stand_in_sizes=SIZES, stand_in_parts=PARTS, group="pi3", global_layers=18,
)
PI3X = Family(
    name="pi3x", adapter=Pi3XAdapter, memory=Pi3XMemory, upstream=Upstream("pi3.models.pi3x", "Pi3X", INSTALL, "yyfz233/Pi3X"),
    key_marks=("decoder.", "register_token", "metric_token"), inputs=one_scene, outputs=outputs, stand_in="pi3x",
    stand_in_sizes=SIZES, stand_in_parts=PARTS, group="pi3", global_layers=18,
    frame_chunk=64,  # its _chunked_conv_head's chunk_size
)
