"""A small VGGT-Omega written from scratch: the module tree and forward semantics of
upstream's ``VGGTOmega`` / ``Aggregator`` (``frame_blocks`` + ``inter_frame_blocks``,
"global" and "register" inter-frame layers, 1 camera + 16 register tokens a frame, patch
size 16, DINOv3-style RoPE in frame layers only, outputs kept at 4, 11, 17, 23), with a
light patch encoder and heads."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LayerScale, Mlp, PatchEmbed, per_frame

CACHED_LAYERS = (4, 11, 17, 23)
REGISTER_LAYERS = (2, 6, 9, 14, 20)


class LinearKMaskedBias(nn.Linear):
    """A qkv projection whose key part has no bias: the bias is multiplied by ``bias_mask``,
    a buffer upstream leaves NaN until ``init_weights`` (or a checkpoint) sets it."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__(in_features, out_features)
        self.register_buffer("bias_mask", torch.full_like(self.bias, float("nan")))

    def reset_bias_mask(self) -> None:
        third = self.out_features // 3
        with torch.no_grad():
            self.bias_mask.fill_(1.0)
            self.bias_mask[third : 2 * third] = 0.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias * self.bias_mask)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat([-second, first], dim=-1)


class SelfAttention(nn.Module):
    """``forward(x, attn_bias=None, rope=None)``: qkv (masked key bias), optional q/k norm,
    RoPE on all but the leading special tokens when ``rope = (sin, cos)`` is given, SDPA."""

    def __init__(self, dim: int, num_heads: int, use_qk_norm: bool = True) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.use_qk_norm = use_qk_norm
        self.q_norm = nn.LayerNorm(dim // num_heads) if use_qk_norm else None
        self.k_norm = nn.LayerNorm(dim // num_heads) if use_qk_norm else None
        self.qkv = LinearKMaskedBias(dim, 3 * dim)
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)

    def apply_rope(self, q: torch.Tensor, k: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]):
        sin, cos = rope
        prefix = q.shape[-2] - sin.shape[-2]

        def turn(t: torch.Tensor) -> torch.Tensor:
            work = t.float()
            head, tail = work[..., :prefix, :], work[..., prefix:, :]
            return torch.cat([head, tail * cos + _rotate_half(tail) * sin], dim=-2).to(t.dtype)

        return turn(q), turn(k)

    def compute_attention(self, qkv: torch.Tensor, attn_bias=None, rope=None) -> torch.Tensor:
        B, N, C3 = qkv.shape
        q, k, v = (t.transpose(1, 2) for t in qkv.reshape(B, N, 3, self.num_heads, C3 // (3 * self.num_heads)).unbind(2))
        if self.use_qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = self.apply_rope(q, k, rope)
        out = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype))
        return out.transpose(1, 2).reshape(B, N, -1)

    def forward(self, x: torch.Tensor, attn_bias=None, rope=None) -> torch.Tensor:
        return self.proj_drop(self.proj(self.compute_attention(self.qkv(x), attn_bias, rope)))


class SelfAttentionBlock(nn.Module):
    """``forward(x_or_x_list, rope_or_rope_list=None)`` with the rope (or ``None``) positional."""

    def __init__(self, dim: int, num_heads: int, init_values: float = 1e-5, use_qk_norm: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, num_heads, use_qk_norm)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x_or_x_list, rope_or_rope_list=None):
        if isinstance(x_or_x_list, list):
            return [self.forward(x, rope) for x, rope in zip(x_or_x_list, rope_or_rope_list or [None] * len(x_or_x_list))]
        x = x_or_x_list + self.ls1(self.attn(self.norm1(x_or_x_list), rope=rope_or_rope_list))
        return x + self.ls2(self.mlp(self.norm2(x)))


class RopePositionEmbedding(nn.Module):
    """DINOv3-style 2D RoPE: ``forward(*, H, W) -> (sin, cos)``, each ``[H*W, head_dim]``,
    from patch-centre coordinates normalised by the longer side to [-1, 1]."""

    def __init__(self, embed_dim: int, num_heads: int, base: float = 100.0) -> None:
        super().__init__()
        head_dim = embed_dim // num_heads
        self.register_buffer("periods", base ** (2 * torch.arange(head_dim // 4, dtype=torch.float32) / (head_dim // 2)))

    def forward(self, *, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
        side = max(H, W)
        rows = (torch.arange(H, device=self.periods.device, dtype=torch.float32) + 0.5) / side * 2 - 1
        cols = (torch.arange(W, device=self.periods.device, dtype=torch.float32) + 0.5) / side * 2 - 1
        coords = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(H * W, 2)
        angles = 2 * math.pi * coords[:, :, None] / self.periods  # [HW, 2, D/4]
        angles = angles.reshape(H * W, -1).repeat(1, 2)
        return angles.sin(), angles.cos()


class Aggregator(nn.Module):
    """``forward(images [B, S, 3, H, W]) -> (24 outputs, None except at 4, 11, 17, 23; 17)``."""

    def __init__(
        self, patch_size: int = 16, embed_dim: int = 32, depth: int = 24, num_heads: int = 2, num_register_tokens: int = 16,
        register_attention_block_indices: tuple[int, ...] = REGISTER_LAYERS, cached_layer_indices: tuple[int, ...] = CACHED_LAYERS,
        init_values: float = 1e-5,
    ) -> None:
        super().__init__()
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.rope_embed = RopePositionEmbedding(embed_dim, num_heads)
        self.frame_blocks = nn.ModuleList([SelfAttentionBlock(embed_dim, num_heads, init_values) for _ in range(depth)])
        self.inter_frame_blocks = nn.ModuleList([SelfAttentionBlock(embed_dim, num_heads, init_values) for _ in range(depth)])
        self.depth = depth
        self.patch_size = patch_size
        self.cached_layer_indices = set(cached_layer_indices)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-3)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-3)
        self.patch_token_start = 1 + num_register_tokens
        self.inter_frame_attention_types = ["register" if i in register_attention_block_indices else "global" for i in range(depth)]
        self.register_buffer("_resnet_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor | None], int]:
        B, S, _, H, W = images.shape
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        tokens = torch.cat([per_frame(self.camera_token, B, S), per_frame(self.register_token, B, S), self.patch_embed(x)], dim=1)
        P, C = tokens.shape[1:]
        h, w = H // self.patch_size, W // self.patch_size
        with torch.no_grad():
            frame_rope = tuple(t.to(tokens.device, torch.float32) for t in self.rope_embed(H=h, W=w))
        n = self.patch_token_start
        outputs: list[torch.Tensor | None] = []
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C), frame_rope)
            frame_tokens = tokens.reshape(B, S, P, C)
            if self.inter_frame_attention_types[i] == "global":
                tokens = self.inter_frame_blocks[i](tokens.reshape(B, S * P, C), None).reshape(B, S, P, C)
            else:  # only the special tokens attend across frames; the patches pass by
                frames = tokens.reshape(B, S, P, C)
                specials = self.inter_frame_blocks[i](frames[:, :, :n].reshape(B, S * n, C), None).reshape(B, S, n, C)
                tokens = torch.cat([specials, frames[:, :, n:]], dim=2)
            outputs.append(torch.cat([frame_tokens, tokens], dim=-1) if i in self.cached_layer_indices else None)
        return outputs, self.patch_token_start


def init_bias_masks(model: nn.Module) -> nn.Module:
    """Set what upstream leaves NaN for a checkpoint to fill: every key-bias mask."""
    for m in model.modules():
        if isinstance(m, LinearKMaskedBias):
            m.reset_bias_mask()
    return model


class CameraHead(nn.Module):
    """The special tokens of the last output attend to each other across frames, then the
    camera token of each frame is decoded to 9 numbers."""

    def __init__(self, dim_in: int, num_heads: int = 2) -> None:
        super().__init__()
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk = nn.ModuleList([SelfAttentionBlock(dim_in, num_heads, init_values=1.0, use_qk_norm=False)])
        self.fc = nn.Linear(dim_in, 9)

    def forward(self, aggregated_tokens_list, patch_token_start: int) -> list[torch.Tensor]:
        tokens = aggregated_tokens_list[-1][:, :, :patch_token_start]
        B, S, n, C = tokens.shape
        x = self.token_norm(tokens).reshape(B, S * n, C)
        for blk in self.trunk:
            x = blk(x, None)
        return [self.fc(x.reshape(B, S, n, C)[:, :, 0])]


class DenseHead(nn.Module):
    """Per-pixel points (3) and depth (1) with confidences from the patches of outputs 4, 11, 17, 23."""

    def __init__(self, dim_in: int, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.intermediate_layer_idx = list(CACHED_LAYERS)
        self.fc = nn.Linear(len(CACHED_LAYERS) * dim_in, 6 * patch_size * patch_size)

    def forward(self, aggregated_tokens_list, images: torch.Tensor, patch_token_start: int, frames_chunk_size: int = 8):
        B, S, _, H, W = images.shape
        layers = [aggregated_tokens_list[i] for i in self.intermediate_layer_idx]
        if any(t is None for t in layers):
            raise ValueError("DenseHead needs outputs 4, 11, 17 and 23 of the aggregator")
        feats = torch.cat([t[:, :, patch_token_start:] for t in layers], dim=-1)
        p, h, w = self.patch_size, H // self.patch_size, W // self.patch_size
        out = self.fc(feats).reshape(B, S, h, w, p, p, 6).permute(0, 1, 2, 4, 3, 5, 6).reshape(B, S, H, W, 6)
        return out[..., :3], 1 + out[..., 3].exp(), out[..., 4:5].exp(), 1 + out[..., 5].exp()


class TextAlignmentHead(nn.Module):
    """One learned sequence token and the special tokens of every frame of the last output
    attend to each other; the sequence token gives one language-aligned embedding a scene."""

    def __init__(self, dim_in: int, num_heads: int = 2) -> None:
        super().__init__()
        self.token_norm = nn.LayerNorm(dim_in)
        self.sequence_token = nn.Parameter(torch.randn(1, 1, dim_in) * 0.02)
        self.trunk = nn.ModuleList([SelfAttentionBlock(dim_in, num_heads, init_values=1.0, use_qk_norm=False)])
        self.projector = nn.Linear(dim_in, dim_in)

    def forward(self, aggregated_tokens_list, patch_token_start: int) -> dict[str, torch.Tensor]:
        tokens = self.token_norm(aggregated_tokens_list[-1][:, :, :patch_token_start])
        B, S, n, C = tokens.shape
        x = torch.cat([self.sequence_token.expand(B, -1, -1), tokens.reshape(B, S * n, C)], dim=1)
        for blk in self.trunk:
            x = blk(x, None)
        return {"alignment_student_embedding": F.normalize(self.projector(x[:, 0]), dim=-1), "alignment_student_token": x[:, 0]}


class VGGTOmega(nn.Module):
    """``aggregator`` plus camera and dense heads (and with ``enable_alignment`` the text
    alignment head); ``forward([S|B,S, 3, H, W])`` -> dict."""

    def __init__(self, patch_size: int = 16, embed_dim: int = 32, enable_alignment: bool = False, **aggregator_kwargs) -> None:
        super().__init__()
        self.aggregator = Aggregator(patch_size=patch_size, embed_dim=embed_dim, **aggregator_kwargs)
        self.camera_head = CameraHead(2 * embed_dim)
        self.dense_head = DenseHead(2 * embed_dim, patch_size)
        self.text_alignment_head = TextAlignmentHead(2 * embed_dim) if enable_alignment else None

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        if images.ndim == 4:
            images = images.unsqueeze(0)
        tokens_list, start = self.aggregator(images)
        pose_enc_list = self.camera_head(tokens_list, start)
        points, points_conf, depth, depth_conf = self.dense_head(tokens_list, images, start)
        out = {"camera_and_register_tokens": tokens_list[-1][:, :, :start].contiguous(),
               "pose_enc": pose_enc_list[-1], "pose_enc_list": pose_enc_list, "world_points": points,
               "world_points_conf": points_conf, "depth": depth, "depth_conf": depth_conf, "images": images}
        if self.text_alignment_head is not None:
            out.update(self.text_alignment_head(tokens_list, start))
        return out
