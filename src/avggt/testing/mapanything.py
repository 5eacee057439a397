"""A small MapAnything written from scratch: the module tree and forward semantics of its
trunk, UniCeption's ``MultiViewAlternatingAttentionTransformerIFR`` (even layers global,
odd per view; each view's patches followed by its own tokens; one scene "scale" token after
all views, which only global layers update; no positional encoding; a reference-view
embedding added once to view 0), with a light encoder and heads around it; and its all-global
look-alike, ``MultiViewGlobalAttentionTransformerIFR``, which avggt refuses."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LayerScale, Mlp, PatchEmbed


@dataclass
class MultiViewTransformerInput:
    features: list[torch.Tensor]  # V x [B, C, h, w]
    additional_input_tokens_per_view: list[torch.Tensor] | None = None  # V x [B, C, T], after each view's patches
    additional_input_tokens: torch.Tensor | None = None  # [B, C, T_g], after all views


@dataclass
class MultiViewTransformerOutput:
    features: list[torch.Tensor]
    additional_token_features: torch.Tensor | None = None
    additional_token_features_per_view: list[torch.Tensor] | None = None


class Attention(nn.Module):
    """``forward(x, xpos=None)``: qkv, identity q/k norms, no positional encoding, SDPA."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.fused_attn = True
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm, self.k_norm = nn.Identity(), nn.Identity()
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)
        self.custom_positional_encoding = None
        self.use_scalable_softmax = False
        self.use_entropy_scaling = False

    def forward(self, x: torch.Tensor, xpos=None) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(self.q_norm(q), self.k_norm(k), v, scale=self.scale)
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, C)))


class SelfAttentionBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, xpos=None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), xpos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _MultiViewTransformer(nn.Module):
    """``forward(MultiViewTransformerInput) -> (final, intermediates at indices)``, outputs
    normalised; layer ``i`` is global where :meth:`_global` says, else per view."""

    def __init__(self, input_embed_dim: int = 32, dim: int = 32, depth: int = 16, num_heads: int = 2,
                 indices: tuple[int, ...] = (7, 11), init_values: float = 1e-5) -> None:
        super().__init__()
        self.input_embed_dim, self.dim, self.depth, self.indices = input_embed_dim, dim, depth, list(indices)
        self.proj_embed = nn.Identity() if input_embed_dim == dim else nn.Linear(input_embed_dim, dim)
        self.self_attention_blocks = nn.ModuleList([SelfAttentionBlock(dim, num_heads, init_values) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)
        self.distinguish_ref_and_non_ref_views = True
        view_pos = torch.zeros(dim)
        view_pos[1::2] = 1.0  # the sinusoidal table's row 0: sin(0) = 0, cos(0) = 1
        self.register_buffer("view_pos_table", view_pos[None], persistent=False)

    def _output(self, tokens: torch.Tensor, V: int, h: int, w: int, T: int, T_g: int) -> MultiViewTransformerOutput:
        B, _, C = tokens.shape
        scene = tokens[:, V * (h * w + T) :].transpose(1, 2) if T_g else None
        views = tokens[:, : V * (h * w + T)].reshape(B, V, h * w + T, C)
        features = [views[:, v, : h * w].transpose(1, 2).reshape(B, C, h, w) for v in range(V)]
        per_view = [views[:, v, h * w :].transpose(1, 2) for v in range(V)] if T else None
        return MultiViewTransformerOutput(features, scene, per_view)

    def forward(self, model_input: MultiViewTransformerInput):
        features = model_input.features
        V, (B, _, h, w) = len(features), features[0].shape
        per_view = model_input.additional_input_tokens_per_view
        T = 0 if per_view is None else per_view[0].shape[2]
        views = [f.flatten(2) if per_view is None else torch.cat([f.flatten(2), t], dim=2) for f, t in zip(features, per_view or features)]
        tokens = torch.stack(views, dim=1).permute(0, 1, 3, 2).reshape(B, V * (h * w + T), -1)
        scene = model_input.additional_input_tokens
        T_g = 0 if scene is None else scene.shape[2]
        if scene is not None:
            tokens = torch.cat([tokens, scene.transpose(1, 2)], dim=1)
        tokens = self.proj_embed(tokens)
        if self.distinguish_ref_and_non_ref_views:
            mark = torch.zeros_like(tokens)
            mark[:, : h * w + T] = self.view_pos_table
            tokens = tokens + mark
        positions = [None] * (V + T_g)
        per = h * w + T
        intermediates = []
        for i, block in enumerate(self.self_attention_blocks):
            if self._global(i):
                tokens = block(tokens, positions)
            else:  # per view; the scene tokens pass by
                head, tail = tokens[:, : V * per], tokens[:, V * per :]
                head = block(head.reshape(B * V, per, -1), positions).reshape(B, V * per, -1)
                tokens = torch.cat([head, tail], dim=1)
            if i in self.indices:
                intermediates.append(self._output(self.norm(tokens), V, h, w, T, T_g))
        return self._output(self.norm(tokens), V, h, w, T, T_g), intermediates


class MultiViewAlternatingAttentionTransformerIFR(_MultiViewTransformer):
    """MapAnything's trunk: even layers global, odd per view."""

    @staticmethod
    def _global(i: int) -> bool:
        return i % 2 == 0


class MultiViewGlobalAttentionTransformerIFR(_MultiViewTransformer):
    """UniCeption's all-global look-alike (``global_attention_transformer.py``): the same
    attributes and module tree, every layer global. avggt refuses it."""

    @staticmethod
    def _global(i: int) -> bool:
        return True


class Encoder(nn.Module):
    """Stands in for the DINOv2 encoder: patch features ``[B, C, h, w]`` and its class token ``[B, C, 1]``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.patch_embed = PatchEmbed(14, dim)
        self.cls_token = nn.Parameter(torch.randn(1, dim, 1))

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, H, W = img.shape
        features = self.patch_embed(img).transpose(1, 2).reshape(B, -1, H // 14, W // 14)
        return features, self.cls_token.expand(B, -1, -1) + features.mean((2, 3))[..., None]


class MapAnything(nn.Module):
    """``forward(views: list of {"img": [B, 3, H, W]})`` -> one dict a view: ``pts3d``,
    ``conf`` and the scene's ``metric_scaling_factor`` (from the scale token)."""

    def __init__(self, dim: int = 32, depth: int = 16, num_heads: int = 2, indices: tuple[int, ...] = (7, 11),
                 use_register_tokens_from_encoder: bool = True, init_values: float = 1e-5) -> None:
        super().__init__()
        self.encoder = Encoder(dim)
        self.info_sharing = MultiViewAlternatingAttentionTransformerIFR(dim, dim, depth, num_heads, indices, init_values)
        self.scale_token = nn.Parameter(torch.randn(dim) * 0.02)
        self.use_register_tokens_from_encoder = use_register_tokens_from_encoder
        self.dense_head = nn.Linear((len(indices) + 1) * dim, 4 * 14 * 14)
        self.scale_head = nn.Linear(dim, 1)

    def forward(self, views: list[dict[str, torch.Tensor]]) -> list[dict[str, torch.Tensor]]:
        encoded = [self.encoder(v["img"]) for v in views]
        B, _, H, W = views[0]["img"].shape
        model_input = MultiViewTransformerInput(
            features=[f for f, _ in encoded],
            additional_input_tokens_per_view=[t for _, t in encoded] if self.use_register_tokens_from_encoder else None,
            additional_input_tokens=self.scale_token[None, :, None].expand(B, -1, 1),
        )
        final, intermediates = self.info_sharing(model_input)
        scale = self.scale_head(final.additional_token_features[..., 0]).exp()
        results = []
        for v in range(len(views)):
            feats = torch.cat([o.features[v] for o in (*intermediates, final)], dim=1).flatten(2).transpose(1, 2)
            out = self.dense_head(feats).reshape(B, H // 14, W // 14, 14, 14, 4).permute(0, 1, 3, 2, 4, 5).reshape(B, H, W, 4)
            results.append({"pts3d": out[..., :3] * scale[:, None, None], "conf": 1 + out[..., 3].exp(), "metric_scaling_factor": scale})
        return results
