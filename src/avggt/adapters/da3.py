"""Depth Anything 3 (ByteDance-Seed/Depth-Anything-3): its DINOv2 backbone runs block ``i``
as global attention when ``i >= alt_start`` and ``i`` is odd, through ``process_attention``."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..config import AVGGTConfig
from .base import FirstFrameSpecials, SearchedEntryAdapter, first_module_with
from .rope import VGGT_ROPE, rope_swaps

class DA3Adapter(SearchedEntryAdapter):
    """One camera token per view in the class-token slot (specials 1, before the patches),
    patch 14; global layers see ``pos_nodiff`` positions (every patch at (1, 1)), which G2F
    keeps; the view upstream chose as reference is frame 0 of every global layer."""

    family = "da3"
    entry_method = "_get_intermediate_layers_not_chunked"
    pos_name = "pos"
    block_params = ("pos", "attn_mask")  # Block.forward(x, pos=None, attn_mask=None)
    attention_params = ("pos", "attn_mask")  # Attention.forward(x, pos=None, attn_mask=None)
    none_params = ("attn_mask",)
    images_name = "x"
    entry_attributes = ("blocks", "alt_start", "patch_start_idx", "camera_token", "process_attention",
                        "_get_intermediate_layers_not_chunked")
    layout = "a DINOv2 backbone with alternating attention from alt_start on (blocks[i] global for i >= alt_start and odd)"

    @classmethod
    def accepts(cls, module: nn.Module) -> bool:
        return module.alt_start != -1  # a backbone with global layers (not DA3's metric / mono ones)

    @classmethod
    def find_entry(cls, model: nn.Module) -> nn.Module | None:
        """A backbone with global layers (the any-view one of a nested model); else a mono or
        metric one (``alt_start=-1``, no camera token), found so that it is refused by name."""
        mono = tuple(a for a in cls.entry_attributes if a != "camera_token")
        return super().find_entry(model) or first_module_with(model, mono, lambda m: m.alt_start == -1)

    def global_blocks(self) -> list[nn.Module]:
        vit = self.entry()
        return [b for i, b in enumerate(vit.blocks) if vit.alt_start != -1 and i >= vit.alt_start and i % 2 == 1]

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, C = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, C // attn.num_heads).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if attn.rope is not None and pos is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v

    def later_frame_specials(self) -> torch.Tensor:
        return self.entry().camera_token[:, 1:]

    def extra_swaps(self, config: AVGGTConfig) -> list[tuple[nn.Module, type]]:
        vit = self.entry()
        # the camera tokens are written just before the first global block
        return [(vit.blocks[vit.alt_start], FirstFrameSpecials), *rope_swaps(vit.rope, VGGT_ROPE)]

    frame_parallel_unsupported = ("infer_gs",)  # the Gaussians of all views come as one set, with no frame axis

    def frame_parallel_refusal(self) -> str | None:
        """DA3's steps after the backbone that read every view at once, which a shard would
        take over its own views only."""
        if callable(getattr(self.model, "_apply_depth_alignment", None)):
            return (f"{type(self.model).__name__} (the nested any-view + metric model) fits one metric scale and one "
                    "sky depth over all views after its branches (_apply_depth_alignment, _handle_sky_regions); run "
                    "its any-view branch (model.da3) frame-parallel and align in one process, or run it in one process")
        if any(getattr(m, "use_sky_head", False) for m in self.model.modules()):
            return ("its head predicts sky, and upstream's _process_mono_sky_estimation sets sky depth to the 0.99 "
                    "quantile of the non-sky depth of all views; run it frame-parallel with a head without sky "
                    "(DualDPT, as the released any-view models have), or in one process")
        return None

    def check_frame_parallel(self, args: tuple, kwargs: dict[str, Any], frames: int) -> None:
        if kwargs.get("cam_token") is not None:
            raise ValueError("avggt.distributed: Depth Anything 3 with given camera tokens (cam_token, from extrinsics) "
                             "is not supported in the frame-parallel mode")
        strategy = kwargs.get("ref_view_strategy", "saddle_balanced")
        if frames >= 3 and strategy != "first":
            raise ValueError(
                f"avggt.distributed: Depth Anything 3 chooses its reference view from all {frames} views "
                f"(ref_view_strategy={strategy!r}) and moves it to the front, across shards; run it frame-parallel "
                "with ref_view_strategy='first' (the first view as reference)"
            )
