"""A small StreamVGGT written from scratch: VGGT with causal global attention, mirroring
upstream's (wzzheng/StreamVGGT) where avggt meets it.

- The whole sequence (``Aggregator.forward(images)``, ``StreamVGGT.forward(views)``): every
  global block gets an additive block-causal ``attn_mask`` ``[S*P, S*P]``, the dtype's lowest
  value where the key's frame is later than the query's, built per block.
- One frame a call (``forward(images[:, t:t+1], past_key_values=list, use_cache=True,
  past_frame_idx=t)``; ``StreamVGGT.inference(frames)`` drives it): each global attention
  keeps ``(k, v)`` of every past frame *before* q/k norm and RoPE, ``[B, heads, frames, P,
  head_dim]``, concatenates the new frame's, and norms and rotates the whole cache again at
  every step. The aggregator reads the number of past frames from
  ``past_key_values[0][0].shape[2]`` (frame 0's special tokens differ), and takes its special
  tokens with ``[-1:]`` of every frame's, as upstream does (so one scene a stream).
- The camera head's trunk is causal across frames too, with a cache of its own (one token a
  frame, appended at each of its refinement iterations, as upstream's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from .layers import RopeAttention, RopeBlock, special_positions
from .layers import per_frame
from .vggt import VGGT
from .vggt import Aggregator as VGGTAggregator


def block_causal_mask(frames: int, tokens_per_frame: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Upstream's ``attn_mask`` for ``S`` frames of ``P`` tokens: the frame ids of queries and keys compared."""
    frame_ids = torch.arange(frames * tokens_per_frame, device=device) // tokens_per_frame
    future_frame = frame_ids.unsqueeze(1) < frame_ids.unsqueeze(0)
    return future_frame.to(dtype) * torch.finfo(dtype).min


class Attention(RopeAttention):
    """Upstream's causal attention: a mask, or a cache of raw ``(k, v)`` per past frame."""

    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        pos_k = pos
        if use_cache:
            k, v = k.unsqueeze(2), v.unsqueeze(2)
            if past_key_values is not None:
                past_k, past_v = past_key_values
                k, v = torch.cat([past_k, k], dim=2), torch.cat([past_v, v], dim=2)
            new_kv = (k, v)
            b, h, frames, n, d = k.shape
            k, v = k.reshape(b, h, frames * n, d), v.reshape(b, h, frames * n, d)
            if pos_k is not None:
                pos_k = pos_k.repeat(1, frames, 1)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos_k)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        out = self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, C)))
        return (out, new_kv) if use_cache else out


class Block(RopeBlock):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float = 0.01, rope=None) -> None:
        super().__init__(dim, num_heads, Attention(dim, num_heads, rope), mlp_ratio, init_values)

    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if use_cache:
            out, new_kv = self.attn(self.norm1(x), pos=pos, past_key_values=past_key_values, use_cache=True)
            x = x + self.ls1(out)
            return x + self.ls2(self.mlp(self.norm2(x))), new_kv
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask))
        return x + self.ls2(self.mlp(self.norm2(x)))


class Aggregator(VGGTAggregator):
    """VGGT's aggregator with causal global blocks, and upstream's streaming path."""

    block_class = Block

    def forward(self, images: torch.Tensor, past_key_values=None, use_cache: bool = False, past_frame_idx: int = 0):
        B, S, _, H, W = images.shape
        frames = past_key_values[0][0].shape[2] + 1 if use_cache and past_key_values[0] is not None else S
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x.to(self.camera_token.dtype))
        if isinstance(patches, dict):
            patches = patches["x_norm_patchtokens"]
        if use_cache:
            camera, register = per_frame(self.camera_token, B, frames)[-1:], per_frame(self.register_token, B, frames)[-1:]
        else:
            camera, register = per_frame(self.camera_token, B, S), per_frame(self.register_token, B, S)
        tokens = torch.cat([camera, register, patches], dim=1)
        pos = special_positions(self.position_getter(B * S, H // self.patch_size, W // self.patch_size, images.device), self.patch_start_idx)
        P, C = tokens.shape[1:]
        outputs = []
        for g in range(self.depth):
            tokens = self.frame_blocks[g](tokens.reshape(B * S, P, C), pos=pos.reshape(B * S, P, 2))
            frame_out = tokens.reshape(B, S, P, C)
            global_pos = pos.reshape(B, S * P, 2)
            if use_cache:
                tokens, past_key_values[g] = self.global_blocks[g](
                    tokens.reshape(B, S * P, C), pos=global_pos, past_key_values=past_key_values[g], use_cache=True)
            else:
                mask = block_causal_mask(S, P, tokens.dtype, tokens.device)
                tokens = self.global_blocks[g](tokens.reshape(B, S * P, C), pos=global_pos, attn_mask=mask)
            outputs.append(torch.cat([frame_out, tokens.reshape(B, S, P, C)], dim=-1))
        if use_cache:
            return outputs, self.patch_start_idx, past_key_values
        return outputs, self.patch_start_idx


class CameraHead(nn.Module):
    """Pose encoding (9 numbers a frame) from the camera tokens of the last layer, refined
    ``num_iterations`` times through a causal trunk across frames (upstream's structure:
    adaptive-norm modulation by the current estimate, ``trunk_depth`` blocks, a pose MLP)."""

    def __init__(self, dim_in: int, num_heads: int = 2, trunk_depth: int = 1) -> None:
        super().__init__()
        self.trunk_depth = trunk_depth
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads) for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9))
        self.embed_pose = nn.Linear(9, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = nn.Linear(dim_in, 9)

    def refine(self, tokens_list: list[torch.Tensor], num_iterations: int,
               run_trunk: Callable[[torch.Tensor, int, torch.Tensor], torch.Tensor]) -> list[torch.Tensor]:
        """The pose encodings of ``num_iterations`` refinements; ``run_trunk(x, iteration,
        camera_tokens)`` runs the trunk once (under its mask, or with its cache)."""
        tokens = self.token_norm(tokens_list[-1][:, :, 0])
        B, S, _ = tokens.shape
        pose, poses = None, []
        for it in range(num_iterations):
            embedded = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1) if pose is None else pose.detach())
            shift, scale, gate = self.poseLN_modulation(embedded).chunk(3, dim=-1)
            x = run_trunk(gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens, it, tokens)
            delta = self.pose_branch(self.trunk_norm(x))
            pose = delta if pose is None else pose + delta
            poses.append(pose)
        return poses

    def forward(self, tokens_list: list[torch.Tensor], num_iterations: int = 4, past_key_values_camera=None, use_cache: bool = False):
        def run_trunk(x: torch.Tensor, _: int, tokens: torch.Tensor) -> torch.Tensor:
            mask = None if use_cache else block_causal_mask(tokens.shape[1], 1, tokens.dtype, tokens.device)
            for i, block in enumerate(self.trunk):
                if use_cache:
                    x, past_key_values_camera[i] = block(x, past_key_values=past_key_values_camera[i], use_cache=True)
                else:
                    x = block(x, attn_mask=mask)
            return x

        poses = self.refine(tokens_list, num_iterations, run_trunk)
        return (poses, past_key_values_camera) if use_cache else poses


@dataclass
class StreamOutput:
    """Upstream's ``StreamVGGTOutput``: one dict of predictions a frame (``ress``) and the views."""

    ress: list[dict[str, torch.Tensor]]
    views: Any


class StreamVGGT(VGGT):
    """VGGT's stand-in with the causal aggregator and camera head, and upstream's two entry
    points: ``forward(views)`` (a list of ``{"img": [B, 3, H, W]}``, the whole sequence,
    causal) and ``inference(frames)`` (one frame a call, with the caches)."""

    aggregator_class = Aggregator
    camera_class = CameraHead

    def _heads(self, tokens, images, start, camera=None):
        with torch.amp.autocast("cuda", enabled=False):
            if camera is None:
                poses = self.camera_head(tokens)
            else:
                poses, camera = self.camera_head(tokens, past_key_values_camera=camera, use_cache=True)
            depth, depth_conf = self.depth_head(tokens, images=images, patch_start_idx=start)
            points, points_conf = self.point_head(tokens, images=images, patch_start_idx=start)
        return poses[-1], depth, depth_conf, points, points_conf, camera

    @staticmethod
    def _res(pose, depth, depth_conf, points, points_conf, s: int) -> dict[str, torch.Tensor]:
        return {"pts3d_in_other_view": points[:, s], "conf": points_conf[:, s], "depth": depth[:, s],
                "depth_conf": depth_conf[:, s], "camera_pose": pose[:, s]}

    def forward(self, views: list[dict[str, torch.Tensor]]) -> StreamOutput:
        images = torch.stack([view["img"] for view in views], dim=0).permute(1, 0, 2, 3, 4)
        tokens, start = self.aggregator(images)
        *preds, _ = self._heads(tokens, images, start)
        return StreamOutput([self._res(*preds, s) for s in range(images.shape[1])], views)

    def inference(self, frames: list[dict[str, torch.Tensor]]) -> StreamOutput:
        past = [None] * self.aggregator.depth
        camera = [None] * self.camera_head.trunk_depth
        ress = []
        for i, frame in enumerate(frames):
            images = frame["img"].unsqueeze(0)
            tokens, start, past = self.aggregator(images, past_key_values=past, use_cache=True, past_frame_idx=i)
            *preds, camera = self._heads(tokens, images, start, camera)
            ress.append(self._res(*preds, 0))
        return StreamOutput(ress, frames)
