"""VGGT (facebookresearch/vggt): ``model.aggregator`` runs 24 frame/global block pairs."""

from __future__ import annotations

from typing import Any, Callable

import torch

from ...config import AVGGTConfig
from ...memory.storage import store_for
from ...modes import CHUNKED_MODES
from ...trunk import TrunkRun, trunk_inputs
from ..parts import Swap
from ..parts.alternating import AlternatingAggregator
from ..parts.cross_frame import GatheredSpecialsHead
from ..parts.first_frame import FirstFrameTrunkStart
from ..parts.rope import VGGT_ROPE, LayoutSizedRope

class VGGTAdapter(AlternatingAggregator):
    family = "vggt"
    pos_name = "pos"
    block_params = ("pos",)  # Block.forward(x, pos=None)
    attention_params = ("pos",)  # Attention.forward(x, pos=None)
    frame_parallel_unsupported = ("query_points",)  # the track head follows frame 0's queries into every frame
    lookalikes = {
        "streamvggt": "StreamVGGT's global layers are causal, and these do not take upstream's (pos, attn_mask, "
        "past_key_values, use_cache), which avggt's StreamVGGT adapter implements",
    }
    parts = (
        Swap(FirstFrameTrunkStart, lambda a: [a.first_block()]),
        LayoutSizedRope(VGGT_ROPE, lambda a: getattr(a.entry(), "rope", None)),
        Swap(GatheredSpecialsHead, lambda a: [getattr(a.model, "camera_head", None)]),  # the camera head reads every frame
    )

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """Upstream's aggregator, keeping only the outputs in :meth:`head_layers` (``None``
        elsewhere), each ``[frame | global]`` written where the memory mode keeps it as its
        halves are made (:class:`avggt.trunk.TrunkRun`). Upstream's own forward builds the
        tokens and positions (:func:`avggt.trunk.trunk_inputs`; in the chunked modes a chunk
        of frames at a time); the block loop runs here."""
        agg = self.entry()
        images = args[0] if args else kwargs["images"]
        if memory in CHUNKED_MODES:
            tokens, pos = self.inputs_in_chunks(method, images, config.chunk_frames, memory)
        else:
            tokens, pos = trunk_inputs(method, args, kwargs, self.first_block())
        keep = self.head_layers()
        B, S = images.shape[:2]
        C = tokens.shape[-1]
        P = tokens.numel() // (B * S * C)  # the first block may be a global one: [B, S*P, C]
        shapes = {"frame": (B * S, P), "global": (B, S * P)}
        blocks = {"frame": iter(agg.frame_blocks), "global": iter(agg.global_blocks)}
        trunk = TrunkRun(memory, store_for(self.model, memory))
        outputs: list[torch.Tensor | None] = []
        for _ in range(len(agg.global_blocks) // agg.aa_block_size):
            stage = [trunk.start() if len(outputs) + j in keep else None for j in range(agg.aa_block_size)]
            for kind in agg.aa_order:
                tokens = tokens.reshape(*shapes[kind], C)
                run = {"pos": None if pos is None else pos.reshape(*shapes[kind], 2)}
                for j in range(agg.aa_block_size):
                    block = next(blocks[kind])
                    if stage[j] is None:
                        tokens = trunk.block(block, tokens, run)
                    else:
                        tokens, stage[j] = trunk.kept(block, tokens, run, stage[j], ("frame", "global").index(kind), (B, S, P, C))
            outputs += [trunk.joined(s) for s in stage]
        trunk.finish(tokens.device)
        return outputs, agg.patch_start_idx
