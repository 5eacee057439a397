"""WorldMirror 2.0 (Tencent-Hunyuan/HY-World-2.0): ``model.visual_geometry_transformer`` runs
``frame_blocks[i]`` then ``global_blocks[i]`` in a loop fixed in code (no ``aa_order``), with
seven special tokens a frame when priors are enabled and a normalised 2D RoPE."""

from __future__ import annotations

import inspect
from typing import Any

import torch
from torch import nn

from ...selection import Layout
from ..parts import Swap
from ..parts.alternating import AlternatingAggregator
from ..parts.first_frame import FirstFrameTrunkStart
from ..parts.rope import NORMALIZED_ROPE, VGGT_ROPE, GridSizedRope, LayoutSizedRope

ENTRY_PARAMS = ("images", "priors", "cond_flags", "ctx_frames", "enable_bf16", "sp_size", "sp_group")  # its forward
TRUNK_PARTS = ("cam_token", "reg_token", "intermediate_idxs")  # what upstream's loop reads besides the blocks
SEQUENCE_PARALLEL = ("its trunk's Ulysses sequence parallel (sp_size > 1: q, k and v sent all-to-all over the heads "
                     "of every global layer) is not what avggt's patched layers compute; build and run it with sp_size=1 "
                     "and split the frames with avggt.distributed (frame-parallel) instead")


class WorldMirrorAdapter(AlternatingAggregator):
    """VGGT's layout under other names (``cam_token``, ``reg_token``, frame 0 its own slot of
    each; the prior tokens after them are no frame's own), a fixed frame-then-global loop,
    attentions that cast the normed q / k to v's dtype before RoPE, and upstream already
    keeping only the outputs its heads read (``intermediate_idxs``), so ``memory="heads"``
    runs upstream's own forward."""

    family = "worldmirror"
    entry_name = "visual_geometry_transformer"
    aggregator_attributes = ("frame_blocks", "global_blocks", "patch_start_idx", "patch_size")
    fixed_order = ("frame", "global")
    special_tokens = ("cam_token", "reg_token")
    qk_in_v_dtype = True
    pos_name = "pos"
    block_params = ("pos",)  # Block.forward(x, pos=None)
    attention_params = ("pos",)  # Attention.forward(x, pos=None)
    layout = ("a VisualGeometryTransformer whose frame_blocks[i] and global_blocks[i] run in turn in a loop of its own "
              "(no aa_order), with cam_token, reg_token and intermediate_idxs")
    frame_parallel_unsupported = ("priors",)  # per-frame priors, normalised over the whole scene before the trunk
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),
        GridSizedRope(NORMALIZED_ROPE, lambda a: getattr(a.entry(), "rope", None)),
        LayoutSizedRope(VGGT_ROPE, lambda a: getattr(a.entry(), "rope", None)),  # built with normalized_rope=False
    )

    @classmethod
    def is_aggregator(cls, module: nn.Module) -> bool:
        """Frame and global blocks with no ``aa_order``: the loop is the module's own code."""
        return super().is_aggregator(module) and not hasattr(module, "aa_order")

    def refusal(self) -> str | None:
        entry = self.entry()
        missing = [name for name in TRUNK_PARTS if not hasattr(entry, name)]
        if missing:
            return (f"its {type(entry).__name__} has frame_blocks and global_blocks but no aa_order, so its block loop is "
                    f"its own code, and it lacks {', '.join(missing)} of WorldMirror's; avggt supports {self.layout}, "
                    "or VGGT's Aggregator with aa_order")
        blocks = self.global_blocks()
        if blocks and "sp_size" in inspect.signature(type(blocks[0]).forward).parameters:
            return f"its blocks are {type(blocks[0]).__name__} (built with sp_size > 1): {SEQUENCE_PARALLEL}"
        return super().refusal()

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        """The call's layout; a call with ``sp_size > 1`` is refused here, before any work."""
        sp_size = dict(zip(ENTRY_PARAMS, args), **kwargs).get("sp_size", 1)
        if sp_size is not None and sp_size > 1:
            raise ValueError(f"avggt: {type(self.entry()).__name__} was called with sp_size={sp_size}: {SEQUENCE_PARALLEL}")
        return super().call_layout(args, kwargs)

    def frame_parallel_refusal(self) -> str | None:
        if self.model is not self.entry():
            return (f"{type(self.model).__name__}'s forward takes a dict of views (the images and their priors), which "
                    "avggt.distributed.run does not split; run its trunk frame-parallel "
                    f"(avggt.distributed.run(model.{self.entry_name}, images)) and its heads on the gathered outputs")
        return None
