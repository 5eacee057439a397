"""VGGT (facebookresearch/vggt): ``model.aggregator`` runs 24 frame/global block pairs."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from ..config import AVGGTConfig
from ..context import STATE
from ..memory import CHUNKED_MODES, Pieces, frames_to_device, heads_outside, reads_layers, row_chunks, stored_done
from ..trunk import TrunkRun, TrunkStart, trunk_inputs
from .base import FamilyAdapter, FirstFrameSpecials
from .rope import VGGT_ROPE, rope_swaps

DPT_LAYERS = (4, 11, 17, 23)


class _TrunkStart(TrunkStart, FirstFrameSpecials):
    """The first trunk block: it hands a trimmed forward the tokens upstream built
    (:class:`avggt.trunk.TrunkStart`); on a shard or a chunk of the frames, with the first
    frame's special tokens as :class:`FirstFrameSpecials` makes them."""

    def _avggt_trunk_tokens(self, x: torch.Tensor, first: int) -> torch.Tensor:
        return self._avggt_first_frame(x, first)


class _GatheredCameraHead:
    """VGGT's camera head attends across frames: in the frame-parallel mode it runs on the
    camera and register tokens of the whole sequence, gathered from every process (a few
    tokens a frame), and returns this process's frames."""

    def forward(self, aggregated_tokens_list, *args, **kwargs):
        shard = STATE.shard_of(self._avggt_state.adapter.entry())
        if shard is None:
            return super().forward(aggregated_tokens_list, *args, **kwargs)
        specials = self._avggt_state.adapter.specials()
        last = shard.gather_frames(aggregated_tokens_list[-1][:, :, :specials].contiguous())
        out = super().forward([None] * (len(aggregated_tokens_list) - 1) + [last], *args, **kwargs)
        return shard.local_frames(out)


class VGGTAdapter(FamilyAdapter):
    family = "vggt"
    entry_method = "forward"
    pos_name = "pos"
    block_params = ("pos",)  # Block.forward(x, pos=None)
    attention_params = ("pos",)  # Attention.forward(x, pos=None)
    frame_parallel_unsupported = ("query_points",)  # the track head follows frame 0's queries into every frame
    lookalikes = {
        "streamvggt": "StreamVGGT's global layers are causal (a block-causal attn_mask, or a key/value "
        "cache when streaming), which avggt's subsampled attention does not implement",
    }

    aggregator_attributes = ("frame_blocks", "global_blocks", "patch_start_idx", "patch_size")
    layout = "an Aggregator whose frame_blocks and global_blocks alternate (aa_order ['frame', 'global'] or ['global', 'frame'])"

    def refusal(self) -> str | None:
        order = list(getattr(self.entry(), "aa_order", ["frame", "global"]))
        if sorted(order) != ["frame", "global"]:
            return f"its aggregator runs aa_order={order}, not frame and global blocks alternating; avggt supports {self.layout}"
        return super().refusal()

    @classmethod
    def is_aggregator(cls, module: nn.Module) -> bool:
        return all(hasattr(module, name) for name in cls.aggregator_attributes)

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        aggregator = getattr(model, "aggregator", None)
        return cls.is_aggregator(model) or (isinstance(aggregator, nn.Module) and cls.is_aggregator(aggregator))

    def entry(self) -> nn.Module:
        return self.model if self.is_aggregator(self.model) else self.model.aggregator

    def global_blocks(self) -> list[nn.Module]:
        return list(self.entry().global_blocks)

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, _ = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if attn.rope is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v

    def head_layers(self) -> set[int]:
        """Aggregator outputs the heads read: each DPT head's ``intermediate_layer_idx``
        (upstream's default 4, 11, 17, 23 when no head says) and the last (camera head)."""
        entry = self.entry()
        read = [set(m.intermediate_layer_idx) for m in heads_outside(self.model, entry, reads_layers)]
        return (set().union(*read) if read else set(DPT_LAYERS)) | {len(entry.global_blocks) - 1}

    def later_frame_specials(self) -> torch.Tensor:
        """``[1, specials, C]``: the camera and register tokens of every frame but frame 0."""
        agg = self.entry()
        return torch.cat([agg.camera_token[:, 1], agg.register_token[:, 1]], dim=1)

    def first_block(self) -> nn.Module:
        agg = self.entry()
        return {"frame": agg.frame_blocks[0], "global": agg.global_blocks[0]}[agg.aa_order[0]]

    def extra_swaps(self, config: AVGGTConfig) -> list[tuple[nn.Module, type]]:
        swaps = [(self.first_block(), _TrunkStart), *rope_swaps(getattr(self.entry(), "rope", None), VGGT_ROPE)]
        if isinstance(getattr(self.model, "camera_head", None), nn.Module):
            swaps.append((self.model.camera_head, _GatheredCameraHead))
        return swaps

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig) -> Any:
        entry = self.entry()
        if config.memory == "all" or entry.training:
            return method(*args, **kwargs)
        return self._trimmed_forward(method, args, kwargs, self.head_layers(), config)

    positions_per_frame = True  # the entry builds the first block's positions a frame at a time, [B*S, P, 2]

    def _inputs_in_chunks(self, method, images: torch.Tensor, size: int) -> tuple[torch.Tensor, Any]:
        """The trunk's tokens ``[B*S, P, C]`` and positions from upstream's entry run on
        ``size`` frames at a time, each chunk moved to the device as it is read, so the
        images may stay in host memory and only a chunk's normalised copy and patch
        embedding exist at once. Exact: the entry works on each frame alone but for frame
        0's special tokens, which :class:`_TrunkStart` puts right on a chunk that does not
        start at frame 0. Positions the entry builds for every frame alike (not
        ``positions_per_frame``, VGGT-Omega's RoPE tables) are any chunk's."""
        B, S = images.shape[:2]
        pieces, pos = Pieces(S, 1), None
        for rows in row_chunks(S, size):
            tokens, part_pos = trunk_inputs(method, (frames_to_device(images[:, rows], self.entry()),), {}, first=rows.start)
            frames = [tokens, part_pos] if self.positions_per_frame else [tokens]
            n = rows.stop - rows.start
            pieces.add(rows, [t if t is None else t.reshape(B, n, -1, t.shape[-1]) for t in frames])
            if not self.positions_per_frame:
                pos = part_pos  # the same for every chunk
        tokens, *frame_pos = pieces.result()
        if frame_pos and frame_pos[0] is not None:
            pos = frame_pos[0].reshape(B * S, -1, frame_pos[0].shape[-1])
        return tokens.reshape(B * S, -1, tokens.shape[-1]), pos

    def _trimmed_forward(self, method, args, kwargs, keep: set[int], config: AVGGTConfig) -> tuple[list[torch.Tensor | None], int]:
        """Upstream's aggregator, keeping only the outputs in ``keep`` (``None`` elsewhere),
        each ``[frame | global]`` written where the memory mode keeps it as its halves are
        made (:class:`avggt.trunk.TrunkRun`). Upstream's own forward builds the tokens and
        positions (:func:`avggt.trunk.trunk_inputs`; in the chunked modes a chunk of frames
        at a time); the block loop runs here."""
        agg = self.entry()
        memory = config.memory
        images = args[0] if args else kwargs["images"]
        if memory in CHUNKED_MODES:
            tokens, pos = self._inputs_in_chunks(method, images, config.chunk_frames)
        else:
            tokens, pos = trunk_inputs(method, args, kwargs)
        B, S = images.shape[:2]
        C = tokens.shape[-1]
        P = tokens.numel() // (B * S * C)  # the first block may be a global one: [B, S*P, C]
        shapes = {"frame": (B * S, P), "global": (B, S * P)}
        blocks = {"frame": iter(agg.frame_blocks), "global": iter(agg.global_blocks)}
        trunk = TrunkRun(memory)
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
        stored_done(tokens.device)
        return outputs, agg.patch_start_idx
