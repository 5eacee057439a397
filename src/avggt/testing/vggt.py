"""A small VGGT written from scratch: the module tree and forward semantics of upstream's
``Aggregator`` / ``Block`` / ``Attention`` / ``VGGT``, with a camera head and DPT heads of upstream's structure and cost."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import (RESNET_MEAN, RESNET_STD, EncoderBlock, PatchEmbed, PatchEncoder, PositionGetter, RoPE2D, RopeAttention,
                     RopeBlock, per_frame, special_positions)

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


class Aggregator(nn.Module):
    """Alternating frame / global attention over ``[B, S, 3, H, W]`` images.

    ``__init__`` takes one Python number per block from a tensor (``drop_path_rates``, via
    ``.item()``) as DINOv2's does in upstream's encoder: a data-dependent step that
    ``FakeTensorMode`` cannot run, so the planner's way of building a model without
    allocating it is tested on this stand-in (the rates are unused in eval)."""

    block_class = Block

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
        drop_path_rate: float = 0.0,
    ) -> None:
        super().__init__()
        self.drop_path_rates = [x.item() for x in torch.linspace(0, drop_path_rate, depth)]
        # Upstream embeds with DINOv2 ViT-L; a conv alone by default, ``encoder_depth`` blocks for planning.
        self.patch_embed = PatchEncoder(patch_size, embed_dim, num_heads, encoder_depth) if encoder_depth else PatchEmbed(patch_size, embed_dim)
        self.rope = RoPE2D(rope_freq)
        self.position_getter = PositionGetter()
        make = lambda: self.block_class(embed_dim, num_heads, mlp_ratio, init_values, rope=self.rope)  # noqa: E731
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
        self.register_buffer("_resnet_mean", torch.tensor(RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], int]:
        """Returns one ``[B, S, P, 2C]`` tensor per frame/global pair and ``patch_start_idx``."""
        B, S, _, H, W = images.shape
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x.to(self.camera_token.dtype))
        if isinstance(patches, dict):
            patches = patches["x_norm_patchtokens"]
        tokens = torch.cat([per_frame(self.camera_token, B, S), per_frame(self.register_token, B, S), patches], dim=1)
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
    attend to each other across frames first, as in upstream's camera head trunk (4 blocks
    of the trunk's output width in the released model)."""

    def __init__(self, dim_in: int, num_heads: int = 2, depth: int = 1) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim_in)
        self.trunk = nn.Sequential(*[EncoderBlock(dim_in, num_heads) for _ in range(depth)])
        self.fc = nn.Linear(dim_in, 9)

    def forward(self, tokens_list: list[torch.Tensor]) -> list[torch.Tensor]:
        return [self.fc(self.trunk(self.norm(tokens_list[-1][:, :, 0])))]


def _uv_embedding(channels: int, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """``[channels, h, w]``: sines and cosines of the pixel grid (x then y) at a few
    frequencies, added to the head's feature maps as upstream's DPT does (``0.1`` of them)."""
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=like.device), torch.linspace(-1, 1, w, device=like.device), indexing="ij")
    freq = torch.arange(1, channels // 4 + 1, device=like.device, dtype=xs.dtype)
    angles = torch.cat([xs[..., None] * freq, ys[..., None] * freq], dim=-1)
    emb = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return 0.1 * F.pad(emb, (0, channels - emb.shape[-1])).permute(2, 0, 1).to(like.dtype)


class ResidualConvUnit(nn.Module):
    """``x + conv(relu(conv(relu(x))))`` with 3x3 convolutions."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """DPT's feature fusion: add the refined skip map (if any), refine, upsample bilinearly
    (to ``size``, or 2x), then a 1x1 convolution."""

    def __init__(self, features: int, skip: bool = True) -> None:
        super().__init__()
        self.skip_unit = ResidualConvUnit(features) if skip else None
        self.unit = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.skip_unit(skip)
        x = self.unit(x)
        x = F.interpolate(x, size=size, scale_factor=None if size else 2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DenseHead(nn.Module):
    """A DPT head with the structure and cost of upstream's: per read layer (the patch tokens
    of aggregator outputs 4, 11, 17, 23) a layer norm and a 1x1 projection to
    ``out_channels[i]``, resized to 4x, 2x, 1x and 1/2x the patch grid, a 3x3 convolution to
    ``features``; four fusion blocks from the coarsest map up; a 3x3 convolution to
    ``features // 2``, bilinear to the image size, 3x3 to ``hidden``, ReLU, 1x1 to
    ``output_dim`` (values, then a confidence). Runs ``frames_chunk_size`` frames at a time,
    as upstream's. The released model: ``features=256, out_channels=(256, 512, 1024, 1024),
    hidden=32``; the defaults are small, for fast tests."""

    def __init__(self, dim_in: int, output_dim: int, patch_size: int, activation: str, features: int = 8,
                 out_channels: tuple[int, ...] = (4, 8, 8, 8), hidden: int = 4) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.output_dim = output_dim
        self.activation = activation
        self.intermediate_layer_idx = list(HEAD_LAYERS)
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, c, 1) for c in out_channels])
        c = out_channels
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(c[0], c[0], 4, stride=4), nn.ConvTranspose2d(c[1], c[1], 2, stride=2),
            nn.Identity(), nn.Conv2d(c[3], c[3], 3, stride=2, padding=1),
        ])
        self.layers_rn = nn.ModuleList([nn.Conv2d(ci, features, 3, padding=1, bias=False) for ci in out_channels])
        self.refinenets = nn.ModuleList([FusionBlock(features) for _ in range(3)] + [FusionBlock(features, skip=False)])
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(nn.Conv2d(features // 2, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, output_dim, 1))

    def forward(self, tokens_list, images: torch.Tensor, patch_start_idx: int, frames_chunk_size: int | None = 8):
        S = images.shape[1]
        if frames_chunk_size is None or frames_chunk_size >= S:
            return self._forward_frames(tokens_list, images, patch_start_idx, slice(0, S))
        pieces = [self._forward_frames(tokens_list, images, patch_start_idx, slice(s, min(s + frames_chunk_size, S)))
                  for s in range(0, S, frames_chunk_size)]
        return tuple(torch.cat(parts, dim=1) for parts in zip(*pieces))

    def _forward_frames(self, tokens_list, images: torch.Tensor, patch_start_idx: int, frames: slice):
        B, _, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        maps = []
        for i, layer in enumerate(self.intermediate_layer_idx):
            x = self.norm(tokens_list[layer][:, frames, patch_start_idx:])
            S = x.shape[1]
            x = x.reshape(B * S, h, w, -1).permute(0, 3, 1, 2)
            x = self.projects[i](x)
            x = self.resize_layers[i](x + _uv_embedding(x.shape[1], h, w, x))
            maps.append(self.layers_rn[i](x))
        out = self.refinenets[3](maps[3], size=maps[2].shape[2:])
        out = self.refinenets[2](out, maps[2], size=maps[1].shape[2:])
        out = self.refinenets[1](out, maps[1], size=maps[0].shape[2:])
        out = self.output_conv1(self.refinenets[0](out, maps[0]))
        out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=True)
        out = self.output_conv2(out + _uv_embedding(out.shape[1], H, W, out))
        out = out.permute(0, 2, 3, 1).reshape(B, S, H, W, self.output_dim)
        values, conf = out[..., :-1], 1 + out[..., -1].exp()
        return (values.exp() if self.activation == "exp" else values), conf


class VGGT(nn.Module):
    """``aggregator`` plus camera, depth and point heads; ``forward([S|B,S, 3, H, W])`` -> dict.
    The heads run with CUDA autocast off (float32 on a GPU), as upstream's (which leaves
    CPU autocast on). ``head_features`` /
    ``head_channels`` size the DPT heads, ``camera_depth`` / ``camera_heads`` the camera
    head's trunk (released: 256, (256, 512, 1024, 1024), 4, 16; the DPT's last hidden width
    is 32 there, ``head_hidden``)."""

    aggregator_class = Aggregator
    camera_class = CameraHead

    def __init__(self, patch_size: int = 14, embed_dim: int = 32, head_features: int = 8,
                 head_channels: tuple[int, ...] = (4, 8, 8, 8), head_hidden: int = 4, camera_depth: int = 1,
                 camera_heads: int = 2, **aggregator_kwargs) -> None:
        super().__init__()
        self.aggregator = self.aggregator_class(patch_size=patch_size, embed_dim=embed_dim, **aggregator_kwargs)
        self.camera_head = self.camera_class(2 * embed_dim, camera_heads, camera_depth)
        dense = dict(patch_size=patch_size, features=head_features, out_channels=tuple(head_channels), hidden=head_hidden)
        self.point_head = DenseHead(2 * embed_dim, 4, activation="linear", **dense)
        self.depth_head = DenseHead(2 * embed_dim, 2, activation="exp", **dense)
        self.track_head = None

    def forward(self, images: torch.Tensor, query_points: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if query_points is not None:
            raise NotImplementedError("the VGGT stand-in has no track head")
        if images.ndim == 4:
            images = images.unsqueeze(0)
        tokens_list, patch_start_idx = self.aggregator(images)
        with torch.amp.autocast("cuda", enabled=False):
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
