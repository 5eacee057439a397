"""Parts shared by the stand-in models: written here, mirroring the upstream interfaces."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LayerScale(nn.Module):
    """Per-channel residual gain ``gamma`` (upstream initialises it at 0.01)."""

    def __init__(self, dim: int, init_values: float = 0.01) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, in_features: int, hidden_features: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _rope_table(frequency: float, dim: int, length: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos, sin [length, dim]`` of ``p * frequency ** (-2i / dim)``, cast to ``dtype`` before the cos / sin."""
    inv_freq = frequency ** (-torch.arange(0, dim, 2, device=device).float() / dim)
    angles = torch.outer(torch.arange(length, device=device, dtype=inv_freq.dtype), inv_freq).to(dtype)
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos(), angles.sin()


def _rope_rotate(tokens: torch.Tensor, positions: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate-half RoPE of ``tokens [B, heads, N, D]`` at ``positions [B, N]`` (rows of the table)."""
    cos, sin = F.embedding(positions, cos)[:, None], F.embedding(positions, sin)[:, None]
    first, second = tokens.chunk(2, dim=-1)
    return tokens * cos + torch.cat([-second, first], dim=-1) * sin


class RoPE2D(nn.Module):
    """2D rotary embedding as VGGT's (and DA3's) ``RotaryPositionEmbedding2D``: the first half
    of each head rotated by the row index, the second by the column index, from a cos/sin
    table cached per length. Like upstream, ``forward`` sizes the table with
    ``int(positions.max()) + 1``: a host read of a device tensor, so ``torch.compile``
    breaks the graph there, as it does on the real class; its parts carry upstream's names
    (``_compute_frequency_components``, ``_apply_1d_rope``), which avggt calls instead."""

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        self.frequency = frequency
        self.frequency_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _compute_frequency_components(self, dim: int, seq_len: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        key = (dim, seq_len, device, dtype)
        if key not in self.frequency_cache:
            self.frequency_cache[key] = _rope_table(self.frequency, dim, seq_len, device, dtype)
        return self.frequency_cache[key]

    def _apply_1d_rope(self, tokens: torch.Tensor, positions: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        return _rope_rotate(tokens, positions, cos, sin)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """``tokens [B, heads, N, D]``, ``positions [B, N, 2]`` as (row, column)."""
        cos, sin = self._compute_frequency_components(tokens.size(-1) // 2, int(positions.max()) + 1, tokens.device, tokens.dtype)
        rows, cols = tokens.chunk(2, dim=-1)
        return torch.cat([self._apply_1d_rope(rows, positions[..., 0], cos, sin), self._apply_1d_rope(cols, positions[..., 1], cos, sin)], dim=-1)


class Pi3RoPE2D(nn.Module):
    """pi3's PyTorch ``RoPE2D`` (``pos_embed.py``): the same rotation as :class:`RoPE2D`
    under pi3's names (``get_cos_sin``, ``apply_rope1d``), and the same
    ``int(positions.max()) + 1`` in ``forward``."""

    def __init__(self, freq: float = 100.0) -> None:
        super().__init__()
        self.base = freq
        self.cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def get_cos_sin(self, D: int, seq_len: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        if (D, seq_len, device, dtype) not in self.cache:
            self.cache[D, seq_len, device, dtype] = _rope_table(self.base, D, seq_len, device, dtype)
        return self.cache[D, seq_len, device, dtype]

    def apply_rope1d(self, tokens: torch.Tensor, pos1d: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        return _rope_rotate(tokens, pos1d, cos, sin)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        cos, sin = self.get_cos_sin(tokens.size(3) // 2, int(positions.max()) + 1, tokens.device, tokens.dtype)
        rows, cols = tokens.chunk(2, dim=-1)
        return torch.cat([self.apply_rope1d(rows, positions[:, :, 0], cos, sin), self.apply_rope1d(cols, positions[:, :, 1], cos, sin)], dim=-1)


class PositionGetter:
    """``(row, column)`` grid index of every patch, ``[batch, h * w, 2]``."""

    def __call__(self, batch: int, height: int, width: int, device: torch.device) -> torch.Tensor:
        grid = torch.stack(torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij"), dim=-1)
        return grid.reshape(1, height * width, 2).to(device).expand(batch, -1, -1).clone()


RESNET_MEAN = (0.485, 0.456, 0.406)  # the image normalisation of the VGGT-style trunks
RESNET_STD = (0.229, 0.224, 0.225)


def per_frame(token: torch.Tensor, B: int, S: int, first: bool = True) -> torch.Tensor:
    """``(1, 2, n, C)`` -> ``(B*S, n, C)``: slot 0 for the call's first frame where it is the
    sequence's frame 0 (``first``; a cached step's later frame is not), slot 1 for every other frame."""
    opening = token[:, :1] if first else token[:, 1:]
    return torch.cat([opening.expand(B, 1, -1, -1), token[:, 1:].expand(B, S - 1, -1, -1)], dim=1).reshape(B * S, *token.shape[2:])


def special_positions(patch_pos: torch.Tensor, specials: int) -> torch.Tensor:
    """Patch positions shifted by one, with ``(0, 0)`` for the special tokens in front."""
    zeros = torch.zeros(patch_pos.shape[0], specials, 2, dtype=patch_pos.dtype, device=patch_pos.device)
    return torch.cat([zeros, patch_pos + 1], dim=1)


class PatchEmbed(nn.Module):
    """Conv patch embedding ``[N, 3, H, W] -> [N, h * w, C]``; sides must be multiples of the patch."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


class RopeAttention(nn.Module):
    """Multi-head self-attention with q/k LayerNorm and 2D RoPE, fed to fused SDPA."""

    def __init__(self, dim: int, num_heads: int, rope: nn.Module | None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim)
        self.k_norm = nn.LayerNorm(self.head_dim)
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)
        self.rope = rope

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        B, _, N, _ = out.shape
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, -1)))


class RopeBlock(nn.Module):
    """Pre-norm transformer block with layer scale: ``x + ls1(attn(norm1 x)) + ls2(mlp(norm2 x))``."""

    pos_name = "pos"

    def __init__(self, dim: int, num_heads: int, attn: nn.Module, mlp_ratio: float, init_values: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = attn
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def _run(self, x: torch.Tensor, **attn_kwargs) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), **attn_kwargs))
        return x + self.ls2(self.mlp(self.norm2(x)))


class EncoderAttention(RopeAttention):
    """Plain self-attention with q/k norm and no RoPE, as in the DINOv2 encoders."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return self._attend(self.q_norm(q), self.k_norm(k), v, None)


class EncoderBlock(RopeBlock):
    def __init__(self, dim: int, num_heads: int, init_values: float = 1.0) -> None:
        super().__init__(dim, num_heads, EncoderAttention(dim, num_heads, None), 4.0, init_values)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._run(x)


class PatchEncoder(nn.Module):
    """Stands in for DINOv2: conv patches and ``depth`` plain blocks (24 at ViT-L's size for
    planning); a dict when ``is_training``, as upstream's encoders return."""

    def __init__(self, patch_size: int, embed_dim: int, num_heads: int, depth: int = 1) -> None:
        super().__init__()
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.blocks = nn.ModuleList([EncoderBlock(embed_dim, num_heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim)

    def forward(self, x: torch.Tensor, is_training: bool = False):
        tokens = self.patch_embed(x)
        for blk in self.blocks:
            tokens = blk(tokens)
        tokens = self.norm(tokens)
        return {"x_norm_patchtokens": tokens} if is_training else tokens
