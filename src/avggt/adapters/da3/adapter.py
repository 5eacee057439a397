"""Depth Anything 3 (ByteDance-Seed/Depth-Anything-3): its DINOv2 backbone runs block ``i``
as global attention when ``i >= alt_start`` and ``i`` is odd, through ``process_attention``."""

from __future__ import annotations

import sys
from typing import Any, Callable

import torch
from torch import nn

from ...config import AVGGTConfig
from ...memory.storage import store_for
from ...modes import CHUNKED_MODES
from ...trunk import TrunkRun, TrunkStart, trunk_inputs
from ..base import SearchedEntryAdapter, first_module_with
from ..parts import Swap
from ..parts.first_frame import FirstFrameSpecials
from ..parts.rope import VGGT_ROPE, LayoutSizedRope

ENTRY_PARAMS = ("x", "n", "export_feat_layers")  # _get_intermediate_layers_not_chunked(x, n=1, export_feat_layers=[], **kwargs)


def _into_views(target: torch.Tensor, frames: torch.Tensor, order: torch.Tensor | None) -> None:
    """``target[:, order[b, k]] = frames[:, k]`` for each scene ``b``: tokens ``[B, S, N, C]``
    in the order the reference view leads put back in the views' own order (``order``:
    the view at each position; ``None``: the same order)."""
    if order is None:
        target.copy_(frames)
        return
    for b in range(frames.shape[0]):
        target[b].index_copy_(0, order[b], frames[b])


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

    def is_global(self, i: int) -> bool:
        """Whether backbone block ``i`` is a global one."""
        vit = self.entry()
        return vit.alt_start != -1 and i >= vit.alt_start and i % 2 == 1

    def global_blocks(self) -> list[nn.Module]:
        return [b for i, b in enumerate(self.entry().blocks) if self.is_global(i)]

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        B, N, C = x.shape
        q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, C // attn.num_heads).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        if attn.rope is not None and pos is not None:
            q, k = attn.rope(q, pos), attn.rope(k, pos)
        return q, k, v

    def later_frame_specials(self) -> torch.Tensor:
        return self.entry().camera_token[:, 1:]

    def _runs_blocks(self, memory: str) -> bool:
        """Whether the backbone's block loop runs here (:meth:`run_entry`): in the chunked modes,
        where its kept outputs join the per-frame and global tokens (``cat_token``)."""
        return memory in CHUNKED_MODES and bool(self.entry().cat_token)

    parts = (
        Swap(FirstFrameSpecials, lambda a: [a.entry().blocks[a.entry().alt_start]]),  # the camera tokens are written just before it
        LayoutSizedRope(VGGT_ROPE, lambda a: a.entry().rope),
        Swap(TrunkStart, lambda a: [a.entry().blocks[0]] if a.entry().cat_token else [],
             when=lambda config: config.memory in CHUNKED_MODES),  # run_entry's block loop
    )

    def _upstream(self, name: str) -> Any:
        """A name of the module that defines the backbone's class (its reference-view helpers)."""
        cls = type(self.entry())
        while "_avggt_parent" in vars(cls):  # a class avggt's patch made of it
            cls = cls._avggt_parent
        return getattr(sys.modules[cls.__module__], name)

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """The backbone's ``_get_intermediate_layers_not_chunked``; in the chunked modes its block
        loop runs here. Upstream's holds a block's input and output beside the last per-frame
        output (which a kept output reads), and at a kept layer both the concatenation of
        the two and its copy in the views' own order; here each block writes over its input
        and each kept output is written into one tensor, in the views' own order, as its
        two halves are made: the same operations on the same rows."""
        vit = self.entry()
        if not self._runs_blocks(memory):
            return method(*args, **kwargs)
        call = dict(zip(ENTRY_PARAMS, args), **kwargs)
        images, n, export = call["x"], call.get("n", 1), set(call.get("export_feat_layers", ()))
        B, S, _, H, W = images.shape
        tokens, _ = trunk_inputs(method, args, kwargs, vit.blocks[0])  # [B*S, N, C], the first block's (a per-frame one)
        N, C = tokens.shape[1:]
        pos, pos_nodiff = vit._prepare_rope(B, S, H, W, tokens.device)
        depth = len(vit.blocks)
        take = set(range(depth - n, depth)) if isinstance(n, int) else set(n)
        is_global = self.is_global
        order = None  # the view at each position, once the reference view leads
        trunk = TrunkRun(memory, store_for(self.model, memory))
        outputs, extra, pending = [], [], None
        for i, block in enumerate(vit.blocks):
            frames = tokens.view(B, S, N, C)
            if i == vit.alt_start - 1 and vit.alt_start != -1 and S >= self._upstream("THRESH_FOR_REF_SELECTION") and call.get("cam_token") is None:
                b_idx = self._upstream("select_reference_view")(frames, strategy=call.get("ref_view_strategy", "saddle_balanced"))
                order = self._upstream("reorder_by_reference")(torch.arange(S, device=tokens.device).expand(B, S), b_idx)
                frames = self._upstream("reorder_by_reference")(frames, b_idx)
            if i == vit.alt_start:
                cam = call.get("cam_token")
                if cam is None:
                    cam = torch.cat([vit.camera_token[:, :1].expand(B, -1, -1), vit.camera_token[:, 1:].expand(B, S - 1, -1)], dim=1)
                frames[:, :, 0] = cam
            shape, pos_of = ((B, S * N), pos_nodiff) if is_global(i) else ((B * S, N), pos)
            run = {"pos": None if pos_of is None or i < vit.rope_start else pos_of.reshape(*shape, 2)}
            if is_global(i):
                run["attn_mask"] = call.get("attn_mask")
            tokens = trunk.block(block, frames.reshape(*shape, C), run)
            frames = tokens.view(B, S, N, C)
            if not is_global(i) and i + 1 in take and is_global(i + 1):  # the per-frame half of the next layer's output
                pending = tokens.new_empty(B, S, N, 2 * C)
                _into_views(pending[..., :C], frames, order)
            if i in take:  # [the last per-frame output | this one]
                kept = pending if is_global(i) else tokens.new_empty(B, S, N, 2 * C)
                if not is_global(i):
                    _into_views(kept[..., :C], frames, order)
                _into_views(kept[..., C:], frames, order)
                outputs.append((kept[:, :, 0], kept))
            if i in export:
                extra.append(frames.clone())  # its tokens are written over by the next block
        return outputs, extra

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
