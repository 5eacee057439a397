"""A small WorldMirror 2.0 written from scratch: the module tree and forward semantics of
upstream's ``WorldMirror`` / ``VisualGeometryTransformer`` / ``Block`` / ``Attention`` and its
normalised 2D RoPE, with camera, depth (with a mask), point and normal heads. Its 3D
Gaussian head and renderer (``gs_head``, ``gs_renderer``, upstream's ``splats``) are left out:
they read the same trunk outputs as the depth head and need ``gsplat``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import extrinsic_to_c2w, vggt_pose_to_cameras
from .layers import RESNET_MEAN, RESNET_STD, PatchEmbed, PatchEncoder, PositionGetter, RopeAttention, RopeBlock, per_frame
from .vggt import CameraHead, DenseHead

HEAD_LAYERS = (4, 11, 17, 23)


class NormalizedRotaryPositionEmbedding2D(nn.Module):
    """DINOv3-style 2D RoPE as upstream's: a token at grid cell ``(r, c)`` of an ``H x W``
    grid gets the coordinates ``2 (r + 1/2) / H - 1`` and ``2 (c + 1/2) / W - 1``; each
    quarter of a head turns by ``2 pi coordinate / period`` (rows, then columns, over the
    persistent ``periods`` buffer, ``base ** (2i / (head_dim / 2))``), the two halves of a
    head paired by rotate-half. ``forward`` reads ``H, W`` as ``positions.max() + 1`` on
    every call (a host read: ``torch.compile`` breaks there, as on the real class), so the
    special tokens at ``(0, 0)`` sit at a cell of their own and are rotated too."""

    def __init__(self, head_dim: int, base: float = 100.0) -> None:
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"head_dim must be a multiple of 4 for 2D RoPE; got {head_dim}")
        self.head_dim = head_dim
        self.base = base
        exponents = torch.arange(head_dim // 4, dtype=torch.float32) * 2 / (head_dim // 2)
        self.register_buffer("periods", base**exponents, persistent=True)

    def _get_sincos_for_grid(self, H: int, W: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``sin, cos [H * W, head_dim]`` of the grid's cells, row-major."""
        rows = torch.arange(0.5, H, device=device, dtype=dtype) / H
        cols = torch.arange(0.5, W, device=device, dtype=dtype) / W
        grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(H * W, 2) * 2 - 1
        turns = grid[:, :, None] * (2 * math.pi) / self.periods.to(device=device, dtype=dtype)
        angles = turns.reshape(H * W, -1).repeat(1, 2)
        return angles.sin(), angles.cos()

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """``tokens [B, heads, N, head_dim]`` at ``positions [B, N, 2]`` (row, column)."""
        B, _, N, D = tokens.shape
        H, W = int(positions[..., 0].max().item() + 1), int(positions[..., 1].max().item() + 1)
        sin, cos = self._get_sincos_for_grid(H, W, tokens.device, tokens.dtype)
        cell = (positions[..., 0] * W + positions[..., 1]).long().reshape(-1)
        half = D // 2
        turned = torch.cat([-tokens[..., half:], tokens[..., :half]], dim=-1)
        return tokens * cos[cell].view(B, 1, N, D) + turned * sin[cell].view(B, 1, N, D)


class Attention(RopeAttention):
    """``qkv -> (3, B, heads, N, head_dim)``, q/k norm cast to v's dtype, RoPE at ``pos``,
    SDPA (upstream: flash attention in bf16 / fp16), ``proj``."""

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, _ = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        return self._attend(self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype), v, pos)


class Block(RopeBlock):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float = 0.01, rope=None) -> None:
        super().__init__(dim, num_heads, Attention(dim, num_heads, rope), mlp_ratio, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        return self._run(x, pos=pos)


class DistBlock(Block):
    """Upstream's block for its Ulysses sequence parallel (``sp_size > 1``: q, k, v sent
    all-to-all over heads): its forward's signature; the stand-in has no such path."""

    def forward(self, x, pos=None, sp_size=1, sp_group=None, padding_tokens=0, block_type=None, token_shape=None):
        if sp_size > 1:
            raise NotImplementedError("the WorldMirror stand-in has no sequence-parallel path")
        return super().forward(x, pos=pos)


def _embed(dim_in: int, dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, dim), nn.SiLU(), nn.Linear(dim, dim))


class DepthEmbed(PatchEmbed):
    """The depth prior's patch embedding (upstream's ``PatchEmbed_Mlp`` on one channel): a
    conv, then an MLP, one token a patch."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__(patch_size, embed_dim)
        self.proj = nn.Conv2d(1, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.mlp = _embed(embed_dim, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(super().forward(x))


class VisualGeometryTransformer(nn.Module):
    """Frame and global attention over ``[B, S, 3, H, W]`` images in [0, 1], in a loop fixed
    in code (``frame_blocks[i]``, then ``global_blocks[i]``; no ``aa_order``). Each frame
    opens with a camera token and 4 registers (index 0 of ``cam_token`` / ``reg_token`` for
    frame 0), then, with ``enable_cond`` (WorldMirror's default), a pose-prior and a
    ray-prior token (zeros without the prior): ``patch_start_idx`` 7; a depth prior is
    embedded per patch and added to the patch tokens. The blocks run under CUDA bf16
    autocast unless ``enable_bf16`` (weights in bf16 already), as upstream's. Returns the
    ``[frame | global]`` outputs of ``intermediate_idxs`` only, and, as upstream's loop
    does, the last of them once more when it is the last layer (the camera head reads it)."""

    def __init__(self, patch_size: int = 14, embed_dim: int = 32, depth: int = 24, num_heads: int = 2,
                 mlp_ratio: float = 4.0, num_register_tokens: int = 4, block_fn: type = Block, rope_base: float = 100.0,
                 init_values: float = 0.01, enable_cond: bool = True, intermediate_idxs=HEAD_LAYERS,
                 encoder_depth: int = 0) -> None:
        super().__init__()
        self.enable_cond = enable_cond
        self.intermediate_idxs = list(intermediate_idxs)
        self.depth = depth
        self.patch_size = patch_size
        # upstream embeds with DINOv2 ViT-L with registers; a conv alone by default, ``encoder_depth`` blocks for planning
        self.patch_embed = PatchEncoder(patch_size, embed_dim, num_heads, encoder_depth) if encoder_depth else PatchEmbed(patch_size, embed_dim)
        if enable_cond:
            self.pose_embed = _embed(7, embed_dim)
            self.depth_embed = DepthEmbed(patch_size, embed_dim)
            self.ray_embed = _embed(4, embed_dim)
        self.rope = NormalizedRotaryPositionEmbedding2D(embed_dim // num_heads, rope_base)
        self.pos_getter = PositionGetter()
        make = lambda: block_fn(embed_dim, num_heads, mlp_ratio, init_values, rope=self.rope)  # noqa: E731
        self.frame_blocks = nn.ModuleList([make() for _ in range(depth)])
        self.global_blocks = nn.ModuleList([make() for _ in range(depth)])
        self.cam_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.reg_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)
        self.patch_start_idx = 1 + num_register_tokens + (2 if enable_cond else 0)
        self.register_buffer("_resnet_mean", torch.tensor(RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def _priors(self, priors, cond_flags, B: int, S: int, patches: torch.Tensor, H: int, W: int):
        """The pose and ray prior tokens ``[B*S, 1, C]`` and the depth prior's patch tokens
        ``[B*S, n, C]``; zeros for a prior not given or not flagged (``cond_flags``: pose, depth, rays)."""
        depth, rays, poses = priors if priors is not None else (None, None, None)
        zeros = lambda n: patches.new_zeros(B * S, n, patches.shape[-1])  # noqa: E731
        pose = self.pose_embed(poses.reshape(B * S, 1, 7)) if cond_flags[0] and poses is not None else zeros(1)
        dense = self.depth_embed(depth.reshape(B * S, 1, H, W)) if cond_flags[1] and depth is not None else zeros(patches.shape[1])
        ray = self.ray_embed(rays.reshape(B * S, 1, 4)) if cond_flags[2] and rays is not None else zeros(1)
        return pose.to(patches.dtype), dense.to(patches.dtype), ray.to(patches.dtype)

    def forward(self, images: torch.Tensor, priors=None, cond_flags=(0, 0, 0), ctx_frames=None, enable_bf16: bool = False,
                sp_size: int = 1, sp_group=None) -> tuple[list[torch.Tensor], int]:
        if sp_size > 1:
            raise NotImplementedError("the WorldMirror stand-in has no sequence-parallel path")
        B, S, _, H, W = images.shape
        autocast = torch.amp.autocast("cuda", enabled=not enable_bf16 and images.is_cuda, dtype=torch.bfloat16)
        with autocast:
            x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
            patches = self.patch_embed(x.to(self.cam_token.dtype))
            if isinstance(patches, dict):
                patches = patches["x_norm_patchtokens"]
        specials = [per_frame(self.cam_token, B, S), per_frame(self.reg_token, B, S)]
        if self.enable_cond:
            pose, dense, ray = self._priors(priors, cond_flags, B, S, patches, H, W)
            patches = patches + dense
            specials += [pose, ray]
        tokens = torch.cat([*specials, patches], dim=1)
        pos = self.pos_getter(B * S, H // self.patch_size, W // self.patch_size, images.device) + 1
        pos = torch.cat([pos.new_zeros(B * S, self.patch_start_idx, 2), pos], dim=1)
        P, C = tokens.shape[1:]
        outputs = []
        with autocast:
            for i in range(self.depth):
                tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C), pos=pos.reshape(B * S, P, 2))
                local = tokens.reshape(B, S, P, C)
                tokens = self.global_blocks[i](tokens.reshape(B, S * P, C), pos=pos.reshape(B, S * P, 2))
                if i in self.intermediate_idxs:
                    outputs.append(torch.cat([local, tokens.reshape(B, S, P, C)], dim=-1))
            if self.depth - 1 in self.intermediate_idxs:
                outputs.append(outputs[-1])
        return outputs, self.patch_start_idx


def _inverse_log(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


class DPTHead(DenseHead):
    """Upstream's DPT head: the four trunk outputs it is handed, in order (the trunk returns
    only those), to values and a confidence, ``activation`` applied to the values
    (``"inv_log"`` points, ``"exp"`` depth, ``"norm"`` normals); with ``enable_depth_mask``
    one more channel, the mask logits."""

    ACTIVATIONS = {"inv_log": _inverse_log, "exp": torch.exp, "norm": lambda x: F.normalize(x, dim=-1)}

    def __init__(self, dim_in: int, output_dim: int, patch_size: int, activation: str, enable_depth_mask: bool = False, **dense) -> None:
        super().__init__(dim_in, output_dim, patch_size, activation="linear", **dense)
        self.intermediate_layer_idx = [0, 1, 2, 3]  # positions in the trunk's list of outputs
        self.value_activation = activation
        self.enable_depth_mask = enable_depth_mask

    def forward(self, token_list, images: torch.Tensor, patch_start_idx: int, frames_chunk_size: int | None = 8):
        values, conf = super().forward(token_list, images, patch_start_idx, frames_chunk_size)
        if self.enable_depth_mask:
            return self.ACTIVATIONS[self.value_activation](values[..., :-1]), conf, values[..., -1]
        return self.ACTIVATIONS[self.value_activation](values), conf


def _rotation_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """(x, y, z, w) quaternions of rotations ``[..., 3, 3]`` (those with ``w > 0``; enough for priors)."""
    w = (1 + rotation.diagonal(dim1=-2, dim2=-1).sum(-1)).clamp(min=1e-12).sqrt() / 2
    x = (rotation[..., 2, 1] - rotation[..., 1, 2]) / (4 * w)
    y = (rotation[..., 0, 2] - rotation[..., 2, 0]) / (4 * w)
    z = (rotation[..., 1, 0] - rotation[..., 0, 1]) / (4 * w)
    return torch.stack([x, y, z, w], dim=-1)


class WorldMirror(nn.Module):
    """``visual_geometry_transformer`` plus camera, depth, point and normal heads;
    ``forward(views)`` with ``views["img"] [B, S, 3, H, W]`` in [0, 1] and, flagged by
    ``cond_flags`` (pose, depth, intrinsics), the priors ``views["camera_poses"]`` (world-to-camera ``[B, S, 4, 4]``),
    ``views["depthmap"] [B, S, H, W]`` and ``views["camera_intrs"] [B, S, 3, 3]``, each
    normalised over the scene (upstream: poses into a unit cube, depth by its scale) before
    the trunk. Returns ``camera_params`` (9 numbers a frame), ``camera_poses`` (camera to
    world, ``[B, S, 4, 4]``), ``camera_intrs``, ``depth [B, S, H, W, 1]`` with its
    confidence and mask, ``pts3d`` (world) and ``normals`` with their confidences. The
    heads run with CUDA autocast at float32, as upstream's; no Gaussian splats."""

    def __init__(self, patch_size: int = 14, embed_dim: int = 32, head_features: int = 8,
                 head_channels: tuple[int, ...] = (4, 8, 8, 8), head_hidden: int = 4, camera_depth: int = 1,
                 camera_heads: int = 2, sp_size: int = 1, **trunk_kwargs) -> None:
        super().__init__()
        block_fn = Block if sp_size == 1 else DistBlock
        self.sp_size = sp_size
        self.visual_geometry_transformer = VisualGeometryTransformer(patch_size, embed_dim, block_fn=block_fn, **trunk_kwargs)
        self.cam_head = CameraHead(2 * embed_dim, camera_heads, camera_depth)
        dense = dict(features=head_features, out_channels=tuple(head_channels), hidden=head_hidden)
        self.pts_head = DPTHead(2 * embed_dim, 4, patch_size, "inv_log", **dense)
        self.depth_head = DPTHead(2 * embed_dim, 3, patch_size, "exp", enable_depth_mask=True, **dense)
        self.norm_head = DPTHead(2 * embed_dim, 4, patch_size, "norm", **dense)

    def extract_priors(self, views: dict) -> tuple:
        """``(depth, rays, poses)``, each ``None`` where not given: depth over its scene's mean,
        ray priors ``(fx / W, fy / H, cx / W, cy / H)``, poses as translation (centred and
        scaled over the scene) and quaternion."""
        H, W = views["img"].shape[-2:]
        depth = rays = poses = None
        if "camera_poses" in views:
            w2c = views["camera_poses"][:, :, :3]
            t = w2c[..., 3]
            low, high = t.amin(1, keepdim=True), t.amax(1, keepdim=True)
            scale = (high - low).amax(-1, keepdim=True).clamp(min=1e-6)
            poses = torch.cat([(t - (low + high) / 2) / scale, _rotation_to_quaternion(w2c[..., :3])], dim=-1)
        if "depthmap" in views:
            d = views["depthmap"]
            depth = d / d.flatten(1).mean(1).clamp(min=1e-6).view(-1, *[1] * (d.ndim - 1))
        if "camera_intrs" in views:
            K = views["camera_intrs"]
            rays = torch.stack([K[..., 0, 0] / W, K[..., 1, 1] / H, K[..., 0, 2] / W, K[..., 1, 2] / H], dim=-1)
        return depth, rays, poses

    def forward(self, views: dict, cond_flags=(0, 0, 0), is_inference: bool = True, sp_size: int = 1, sp_group=None) -> dict:
        images = views["img"]
        priors = self.extract_priors(views) if sum(cond_flags) > 0 else None
        tokens, start = self.visual_geometry_transformer(images, priors, cond_flags=cond_flags, sp_size=sp_size, sp_group=sp_group)
        H, W = images.shape[-2:]
        with torch.amp.autocast("cuda", enabled=images.is_cuda, dtype=torch.float32):
            params = self.cam_head(tokens)[-1]
            extrinsic, intrinsic = vggt_pose_to_cameras(params, H, W)
            depth, depth_conf, mask = self.depth_head(tokens, images=images, patch_start_idx=start)
            points, points_conf = self.pts_head(tokens, images=images, patch_start_idx=start)
            normals, normals_conf = self.norm_head(tokens, images=images, patch_start_idx=start)
        return {
            "camera_params": params, "camera_poses": extrinsic_to_c2w(extrinsic), "camera_intrs": intrinsic,
            "depth": depth, "depth_conf": depth_conf, "depth_mask_logits": mask, "depth_mask": mask.sigmoid(),
            "pts3d": points, "pts3d_conf": points_conf, "normals": normals, "normals_conf": normals_conf,
        }
