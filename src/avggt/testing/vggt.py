"""A small VGGT written from scratch: the module tree and forward semantics of upstream's
``Aggregator`` / ``Block`` / ``Attention`` / ``VGGT``, with light stand-in heads."""

from __future__ import annotations

import torch
from torch import nn

from .layers import EncoderBlock, PatchEmbed, PatchEncoder, PositionGetter, RoPE2D, RopeAttention, RopeBlock, special_positions

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)
HEAD_LAYERS = (4, 11, 17, 23)


class Attention(RopeAttention):
    """``qkv -> (3, B, heads, N, head_dim)``, q/k norm, RoPE at ``pos``, SDPA, ``proj``."""

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, _ = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return self._attend(self.q_norm(q), self.k_norm(k), v, pos)


class Block(RopeBlock):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float = 0.01, rope=None) -> None:
        super().__init__(dim, num_heads, Attention(dim, num_heads, rope), mlp_ratio, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        return self._run(x, pos=pos)


def _per_frame(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """``(1, 2, n, C)`` -> ``(B*S, n, C)``: index 0 for frame 0, index 1 for every later frame."""
    first = token[:, :1].expand(B, 1, -1, -1)
    rest = token[:, 1:].expand(B, S - 1, -1, -1)
    return torch.cat([first, rest], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating frame / global attention over ``[B, S, 3, H, W]`` images."""

    def __init__(
        self,
        patch_size: int = 14,
        embed_dim: int = 32,
        depth: int = 24,
        num_heads: int = 2,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        aa_order: tuple[str, ...] = ("frame", "global"),
        aa_block_size: int = 1,
        rope_freq: float = 100.0,
        init_values: float = 0.01,
        encoder_depth: int = 0,
    ) -> None:
        super().__init__()
        # Upstream embeds with DINOv2 ViT-L; a conv alone by default, ``encoder_depth`` blocks for planning.
        self.patch_embed = PatchEncoder(patch_size, embed_dim, num_heads, encoder_depth) if encoder_depth else PatchEmbed(patch_size, embed_dim)
        self.rope = RoPE2D(rope_freq)
        self.position_getter = PositionGetter()
        make = lambda: Block(embed_dim, num_heads, mlp_ratio, init_values, rope=self.rope)  # noqa: E731
        self.frame_blocks = nn.ModuleList([make() for _ in range(depth)])
        self.global_blocks = nn.ModuleList([make() for _ in range(depth)])
        self.depth = depth
        self.aa_order = list(aa_order)
        self.patch_size = patch_size
        self.aa_block_size = aa_block_size
        self.aa_block_num = depth // aa_block_size
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)
        self.patch_start_idx = 1 + num_register_tokens
        self.register_buffer("_resnet_mean", torch.tensor(_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], int]:
        """Returns one ``[B, S, P, 2C]`` tensor per frame/global pair and ``patch_start_idx``."""
        B, S, _, H, W = images.shape
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x.to(self.camera_token.dtype))
        if isinstance(patches, dict):
            patches = patches["x_norm_patchtokens"]
        tokens = torch.cat([_per_frame(self.camera_token, B, S), _per_frame(self.register_token, B, S), patches], dim=1)
        grid = self.position_getter(B * S, H // self.patch_size, W // self.patch_size, images.device)
        pos = special_positions(grid, self.patch_start_idx)
        P, C = tokens.shape[1:]
        layouts = {"frame": (B * S, P), "global": (B, S * P)}
        blocks = {"frame": self.frame_blocks, "global": self.global_blocks}
        used = {"frame": 0, "global": 0}
        outputs = []
        for _ in range(self.aa_block_num):
            stage: dict[str, list[torch.Tensor]] = {}
            for kind in self.aa_order:
                tokens = tokens.reshape(*layouts[kind], C)
                kind_pos = pos.reshape(*layouts[kind], 2)
                stage[kind] = []
                for _ in range(self.aa_block_size):
                    tokens = blocks[kind][used[kind]](tokens, pos=kind_pos)
                    used[kind] += 1
                    stage[kind].append(tokens.reshape(B, S, P, C))
            outputs += [torch.cat(pair, dim=-1) for pair in zip(stage["frame"], stage["global"])]
        return outputs, self.patch_start_idx


class CameraHead(nn.Module):
    """Pose encoding (9 numbers a frame) from the camera tokens of the last layer, which
    attend to each other across frames first, as in upstream's camera head trunk."""

    def __init__(self, dim_in: int, num_heads: int = 2) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim_in)
        self.trunk = EncoderBlock(dim_in, num_heads)
        self.fc = nn.Linear(dim_in, 9)

    def forward(self, tokens_list: list[torch.Tensor]) -> list[torch.Tensor]:
        return [self.fc(self.trunk(self.norm(tokens_list[-1][:, :, 0])))]


class DenseHead(nn.Module):
    """Per-pixel maps from the patch tokens of layers 4, 11, 17, 23: values and a confidence."""

    def __init__(self, dim_in: int, output_dim: int, patch_size: int, activation: str) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.output_dim = output_dim
        self.activation = activation
        self.intermediate_layer_idx = list(HEAD_LAYERS)
        self.fc = nn.Linear(len(HEAD_LAYERS) * dim_in, output_dim * patch_size * patch_size)

    def forward(self, tokens_list, images: torch.Tensor, patch_start_idx: int):
        B, S, _, H, W = images.shape
        feats = torch.cat([tokens_list[i][:, :, patch_start_idx:] for i in HEAD_LAYERS], dim=-1)
        p, h, w = self.patch_size, H // self.patch_size, W // self.patch_size
        out = self.fc(feats).reshape(B, S, h, w, p, p, self.output_dim).permute(0, 1, 2, 4, 3, 5, 6)
        out = out.reshape(B, S, H, W, self.output_dim)
        values, conf = out[..., :-1], 1 + out[..., -1].exp()
        return (values.exp() if self.activation == "exp" else values), conf


class VGGT(nn.Module):
    """``aggregator`` plus camera, depth and point heads; ``forward([S|B,S, 3, H, W])`` -> dict."""

    def __init__(self, patch_size: int = 14, embed_dim: int = 32, **aggregator_kwargs) -> None:
        super().__init__()
        self.aggregator = Aggregator(patch_size=patch_size, embed_dim=embed_dim, **aggregator_kwargs)
        self.camera_head = CameraHead(2 * embed_dim)
        self.point_head = DenseHead(2 * embed_dim, 4, patch_size, activation="linear")
        self.depth_head = DenseHead(2 * embed_dim, 2, patch_size, activation="exp")
        self.track_head = None

    def forward(self, images: torch.Tensor, query_points: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if query_points is not None:
            raise NotImplementedError("the VGGT stand-in has no track head")
        if images.ndim == 4:
            images = images.unsqueeze(0)
        tokens_list, patch_start_idx = self.aggregator(images)
        pose_enc_list = self.camera_head(tokens_list)
        depth, depth_conf = self.depth_head(tokens_list, images=images, patch_start_idx=patch_start_idx)
        points, points_conf = self.point_head(tokens_list, images=images, patch_start_idx=patch_start_idx)
        return {
            "pose_enc": pose_enc_list[-1],
            "pose_enc_list": pose_enc_list,
            "depth": depth,
            "depth_conf": depth_conf,
            "world_points": points,
            "world_points_conf": points_conf,
            "images": images,
        }
