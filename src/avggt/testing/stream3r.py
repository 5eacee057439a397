"""A small STream3R written from scratch: VGGT's layout with causal or windowed global
attention and a key/value cache, mirroring upstream's (NIRVANALAN/STream3R) where avggt meets it.

- ``STreamAggregator.forward(images, mode, kv_cache_list=None)``: without a cache, every
  global block gets a float ``attn_mask`` ``[S*P, S*P]`` built for the call (``-inf`` where a
  query's frame must not see a key's): ``"causal"`` (frames ``0..t``), ``"window"`` (frame 0
  and frames ``max(1, t-4)..t``) or ``"full"`` (no mask). With one (a list of ``[k, v]`` a
  global layer, ``[None, None]`` to start), no mask: each attention appends this call's keys
  and values, after q/k norm and RoPE, flat ``[B, heads, T*P, head_dim]``, and attends to
  all of it. The special tokens take their frame-0 slot only while the cache is empty.
- The camera head's trunk attends across frames under the same modes, with its own cache
  (``[iterations][blocks]`` of ``[k, v]``, one token a frame).
- :class:`StreamSession` drives a stream as upstream's ``stream_session.py``: in
  ``"window"`` mode it trims both caches after each step to frame 0 and the last 5 frames.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import streamvggt
from .layers import RopeAttention, RopeBlock, per_frame, special_positions
from .vggt import VGGT
from .vggt import Aggregator as VGGTAggregator

MODES = ("causal", "window", "full")
WINDOW = 5  # the mask's window (this frame and 4 before it, besides frame 0); StreamSession keeps 5 cached frames


def attention_mask(frames: int, tokens_per_frame: int, mode: str, dtype: torch.dtype, device) -> torch.Tensor | None:
    """Upstream's mask of ``mode`` for ``frames`` frames of ``tokens_per_frame`` tokens: ``0``
    where the query's frame sees the key's, ``-inf`` elsewhere; ``None`` for ``"full"``."""
    if mode not in MODES:
        raise NotImplementedError(f"Unknown attention mode: {mode}")
    if mode == "full":
        return None
    frame = torch.arange(frames * tokens_per_frame, device=device) // tokens_per_frame
    query, key = frame[:, None], frame[None, :]
    sees = key <= query if mode == "causal" else (key == 0) | ((key >= query - WINDOW + 1) & (key <= query))
    return torch.zeros(sees.shape, dtype=dtype, device=device).masked_fill(~sees, float("-inf"))


class Attention(RopeAttention):
    """Upstream's attention: a float mask, or a cache of ``[k, v]`` after norm and RoPE, appended to."""

    def __init__(self, dim: int, num_heads: int, rope=None, qk_norm: bool = True) -> None:
        super().__init__(dim, num_heads, rope)
        if not qk_norm:
            self.q_norm, self.k_norm = nn.Identity(), nn.Identity()

    def forward(self, x, pos=None, attn_mask=None, kv_cache=None):
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        if kv_cache is not None:
            if kv_cache[0] is not None:
                k, v = torch.cat([kv_cache[0], k], dim=2), torch.cat([kv_cache[1], v], dim=2)
            kv_cache = [k, v]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        out = self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, C)))
        return out if kv_cache is None else (out, kv_cache)


class Block(RopeBlock):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float = 0.01, rope=None,
                 qk_norm: bool = True) -> None:
        super().__init__(dim, num_heads, Attention(dim, num_heads, rope, qk_norm), mlp_ratio, init_values)

    def forward(self, x, pos=None, attn_mask=None, kv_cache=None):
        if kv_cache is None:
            return self._run(x, pos=pos, attn_mask=attn_mask)
        out, kv_cache = self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask, kv_cache=kv_cache)
        x = x + self.ls1(out)
        return x + self.ls2(self.mlp(self.norm2(x))), kv_cache


class STreamAggregator(VGGTAggregator):
    """VGGT's aggregator with upstream's masked or cached global blocks."""

    block_class = Block

    def forward(self, images: torch.Tensor, mode: str = "causal", kv_cache_list=None):
        B, S, _, H, W = images.shape
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x.to(self.camera_token.dtype))
        if isinstance(patches, dict):
            patches = patches["x_norm_patchtokens"]
        first = kv_cache_list is None or kv_cache_list[0][0] is None
        tokens = torch.cat([per_frame(self.camera_token, B, S, first), per_frame(self.register_token, B, S, first), patches], dim=1)
        pos = special_positions(self.position_getter(B * S, H // self.patch_size, W // self.patch_size, images.device), self.patch_start_idx)
        P, C = tokens.shape[1:]
        mask = attention_mask(S, P, mode, tokens.dtype, tokens.device) if kv_cache_list is None else None
        outputs = []
        for g in range(self.depth):  # blocks called with positional arguments, as upstream's checkpoint calls them
            tokens = self.frame_blocks[g](tokens.reshape(B * S, P, C), pos.reshape(B * S, P, 2))
            frame_out = tokens.reshape(B, S, P, C)
            args = (tokens.reshape(B, S * P, C), pos.reshape(B, S * P, 2), mask)
            if kv_cache_list is None:
                tokens = self.global_blocks[g](*args)
            else:
                tokens, kv_cache_list[g] = self.global_blocks[g](*args, kv_cache_list[g])
            outputs.append(torch.cat([frame_out, tokens.reshape(B, S, P, C)], dim=-1))
        if kv_cache_list is None:
            return outputs, self.patch_start_idx
        return outputs, self.patch_start_idx, kv_cache_list


class CameraHead(streamvggt.CameraHead):
    """Pose encoding (9 numbers a frame) from the camera tokens of the last layer, refined
    ``num_iterations`` times through a trunk across frames under the mode's mask, or with its
    own cache (upstream's structure, as StreamVGGT's: adaptive-norm modulation, ``trunk_depth``
    blocks, here without q / k norm as upstream's)."""

    def __init__(self, dim_in: int, num_heads: int = 2, trunk_depth: int = 1) -> None:
        super().__init__(dim_in, num_heads, trunk_depth)
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads, qk_norm=False) for _ in range(trunk_depth)])

    def forward(self, tokens_list: list[torch.Tensor], num_iterations: int = 4, mode: str = "causal", kv_cache_list=None):
        def run_trunk(x: torch.Tensor, it: int, tokens: torch.Tensor) -> torch.Tensor:
            mask = attention_mask(tokens.shape[1], 1, mode, tokens.dtype, tokens.device) if kv_cache_list is None else None
            for i, block in enumerate(self.trunk):
                if kv_cache_list is None:
                    x = block(x, attn_mask=mask)
                else:
                    x, kv_cache_list[it][i] = block(x, attn_mask=mask, kv_cache=kv_cache_list[it][i])
            return x

        poses = self.refine(tokens_list, num_iterations, run_trunk)
        return poses if kv_cache_list is None else (poses, kv_cache_list)


class STream3R(VGGT):
    """VGGT's stand-in with the STream3R aggregator and camera head; ``forward(images, mode,
    aggregator_kv_cache_list, camera_head_kv_cache_list)`` returns upstream's predictions,
    and the caches when given."""

    aggregator_class = STreamAggregator
    camera_class = CameraHead

    def forward(self, images: torch.Tensor, mode: str = "causal", aggregator_kv_cache_list=None, camera_head_kv_cache_list=None):
        if images.ndim == 4:
            images = images.unsqueeze(0)
        if aggregator_kv_cache_list is None:
            tokens, start = self.aggregator(images, mode=mode)
        else:
            tokens, start, aggregator_kv_cache_list = self.aggregator(images, mode=mode, kv_cache_list=aggregator_kv_cache_list)
        with torch.amp.autocast(images.device.type, enabled=False):  # upstream asks autocast for float32 here, which turns it off
            if camera_head_kv_cache_list is None:
                poses = self.camera_head(tokens, mode=mode)
            else:
                poses, camera_head_kv_cache_list = self.camera_head(tokens, mode=mode, kv_cache_list=camera_head_kv_cache_list)
            points, points_conf = self.point_head(tokens, images=images, patch_start_idx=start)
            depth, depth_conf = self.depth_head(tokens, images=images, patch_start_idx=start)
        out = {"pose_enc": poses[-1], "world_points": points, "world_points_conf": points_conf, "depth": depth,
               "depth_conf": depth_conf, "images": images}
        if aggregator_kv_cache_list is not None:
            out["aggregator_kv_cache_list"] = aggregator_kv_cache_list
        if camera_head_kv_cache_list is not None:
            out["camera_head_kv_cache_list"] = camera_head_kv_cache_list
        return out


def _keep_window(cached: torch.Tensor, tokens_per_frame: int) -> torch.Tensor:
    """Frame 0's tokens and the last :data:`WINDOW` frames' of a flat ``[B, H, T*P, D]`` cache."""
    recent = max(tokens_per_frame, cached.shape[2] - WINDOW * tokens_per_frame)
    return torch.cat([cached[:, :, :tokens_per_frame], cached[:, :, recent:]], dim=2)


class StreamSession:
    """Upstream's ``StreamSession(model, mode)``: one frame a :meth:`forward_stream` call with
    both caches, every prediction so far concatenated along frames; ``"window"`` trims the
    caches after each step."""

    def __init__(self, model: STream3R, mode: str, iterations: int = 4) -> None:
        if mode not in ("causal", "window"):
            raise ValueError(f"Unsupported attention mode when using kv_cache: {mode}")
        self.model, self.mode, self.iterations = model, mode, iterations
        self.clear()

    def clear(self) -> None:
        self.predictions: dict[str, torch.Tensor] = {}
        self.aggregator_kv_cache_list = [[None, None] for _ in range(self.model.aggregator.depth)]
        self.camera_head_kv_cache_list = [[[None, None] for _ in range(self.model.camera_head.trunk_depth)]
                                          for _ in range(self.iterations)]

    def forward_stream(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.model(images, mode=self.mode, aggregator_kv_cache_list=self.aggregator_kv_cache_list,
                         camera_head_kv_cache_list=self.camera_head_kv_cache_list)
        for name in ("pose_enc", "world_points", "world_points_conf", "depth", "depth_conf", "images"):
            self.predictions[name] = torch.cat([self.predictions[name], out[name]], dim=1) if name in self.predictions else out[name]
        trunk, camera = out["aggregator_kv_cache_list"], out["camera_head_kv_cache_list"]
        if self.mode == "window":
            agg = self.model.aggregator
            H, W = images.shape[-2:]
            P = (H // agg.patch_size) * (W // agg.patch_size) + agg.patch_start_idx
            trunk = [[_keep_window(t, P) for t in entry] for entry in trunk]
            camera = [[[_keep_window(t, 1) for t in entry] for entry in blocks] for blocks in camera]
        self.aggregator_kv_cache_list, self.camera_head_kv_cache_list = trunk, camera
        return self.predictions
