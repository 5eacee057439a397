"""A small pi3 / Pi3X written from scratch: upstream's decoder layout (36 ``BlockRope``,
frame attention at even indices, global at odd), register tokens and ``decode`` /
``forward`` semantics, with a light patch encoder and heads standing in for DINOv2 and the
point / confidence / camera decoders."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import PatchEncoder, Pi3RoPE2D, PositionGetter, RopeAttention, RopeBlock, special_positions


class FlashAttentionRope(RopeAttention):
    """``qkv -> (B, heads, 3, N, head_dim)``, q/k norm cast to v's dtype, RoPE at ``xpos``."""

    def forward(self, x: torch.Tensor, attn_bias=None, xpos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).transpose(1, 3)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        return self._attend(self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype), v, xpos)


class BlockRope(RopeBlock):
    """pi3's block; ``init_values=None`` and ``qk_norm=False`` as upstream's head decoders
    build it: no layer scale (so its residual stream stays in the dtype its layers give it
    under autocast) and no q / k norms."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float | None = 0.01, rope=None,
                 qk_norm: bool = True) -> None:
        super().__init__(dim, num_heads, FlashAttentionRope(dim, num_heads, rope), mlp_ratio, 1.0 if init_values is None else init_values)
        if init_values is None:
            self.ls1, self.ls2 = nn.Identity(), nn.Identity()
        if not qk_norm:
            self.attn.q_norm, self.attn.k_norm = nn.Identity(), nn.Identity()

    def forward(self, x: torch.Tensor, xpos: torch.Tensor | None = None) -> torch.Tensor:
        return self._run(x, xpos=xpos)


class TransformerDecoder(nn.Module):
    """A per-frame head decoder as pi3's: project, ``depth`` RoPE blocks, project out."""

    def __init__(self, in_dim: int, dim: int, num_heads: int, depth: int, out_dim: int, rope: Pi3RoPE2D) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([BlockRope(dim, num_heads, init_values=None, rope=rope, qk_norm=False) for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, hidden: torch.Tensor, xpos: torch.Tensor | None = None) -> torch.Tensor:
        hidden = self.projects(hidden)
        for blk in self.blocks:
            hidden = blk(hidden, xpos=xpos)
        return self.linear_out(hidden)


class LinearPts3d(nn.Module):
    """pi3's point / confidence head: each patch token to its ``patch x patch`` pixels of
    ``out`` channels; ``forward([tokens], (H, W))`` -> ``[B*N, H, W, out]``."""

    def __init__(self, patch_size: int, dim: int, out: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Linear(dim, out * patch_size**2)

    def forward(self, decout: list[torch.Tensor], img_shape: tuple[int, int]) -> torch.Tensor:
        (H, W), p = img_shape, self.patch_size
        feat = self.proj(decout[-1])
        feat = feat.transpose(-1, -2).reshape(feat.shape[0], -1, H // p, W // p)
        return F.pixel_shuffle(feat, p).permute(0, 2, 3, 1)


def _widened(t: torch.Tensor) -> torch.Tensor:
    """Half precision to float32, as upstream's ``.float()``; float32 / float64 as they are."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


class CameraHead(nn.Module):
    """Pose from a frame's tokens as pi3's camera head computes it: two per-token residual
    MLP blocks on all the frame's patch tokens, their mean, an MLP, 9 numbers."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv = nn.ModuleList([nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim)) for _ in range(2)])
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU())
        self.fc = nn.Linear(dim, 9)

    def forward(self, feat: torch.Tensor, patch_h: int, patch_w: int) -> torch.Tensor:
        for block in self.res_conv:
            feat = feat + block(feat)
        return _pose_from_vector(_widened(self.fc(self.more_mlps(feat.mean(1)))))


def _pose_from_vector(vec: torch.Tensor) -> torch.Tensor:
    """9 numbers -> camera-to-world ``[..., 4, 4]``: 6D rotation (Gram-Schmidt) + translation."""
    a, b, t = vec[..., 0:3], vec[..., 3:6], vec[..., 6:9]
    x = F.normalize(a + torch.tensor([1.0, 0, 0], dtype=vec.dtype, device=vec.device), dim=-1)
    y = F.normalize(b + torch.tensor([0, 1.0, 0], dtype=vec.dtype, device=vec.device) - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    rot = torch.stack([x, y, torch.cross(x, y, dim=-1)], dim=-1)
    pose = torch.zeros(*vec.shape[:-1], 4, 4, dtype=vec.dtype, device=vec.device)
    pose[..., :3, :3], pose[..., :3, 3], pose[..., 3, 3] = rot, t, 1
    return pose


class Pi3(nn.Module):
    """``forward(imgs [B, N, 3, H, W])`` -> points, local_points, conf, camera_poses.

    ``enc_depth`` encoder blocks; ``head_depth > 0`` adds upstream's point / confidence /
    camera decoders of that many blocks (5 in the released model; the camera decoder's
    output half as wide, 512 there) and its camera head, all run before the linear point
    and confidence heads; the heads run with CUDA autocast off, each decoder's output
    widened to float32 as its head comes, as upstream's forward holds them."""

    def __init__(
        self, embed_dim: int = 32, num_heads: int = 2, dec_depth: int = 36, init_values: float = 0.01,
        enc_depth: int = 1, head_depth: int = 0,
    ) -> None:
        super().__init__()
        self.encoder = PatchEncoder(14, embed_dim, num_heads, enc_depth)
        self.patch_size = 14
        self.pos_type = "rope100"
        self.rope = Pi3RoPE2D(100.0)
        self.position_getter = PositionGetter()
        self.decoder = nn.ModuleList(
            [BlockRope(embed_dim, num_heads, init_values=init_values, rope=self.rope) for _ in range(dec_depth)]
        )
        self.dec_embed_dim = embed_dim
        self.patch_start_idx = 5
        self.register_token = nn.Parameter(torch.randn(1, 1, 5, embed_dim) * 1e-6)
        head_in = 2 * embed_dim
        self.point_head = LinearPts3d(self.patch_size, embed_dim if head_depth else head_in, 3)
        self.conf_head = LinearPts3d(self.patch_size, embed_dim if head_depth else head_in, 1)
        if head_depth:
            for name, out in (("point_decoder", embed_dim), ("conf_decoder", embed_dim), ("camera_decoder", embed_dim // 2)):
                setattr(self, name, TransformerDecoder(head_in, embed_dim, num_heads, head_depth, out, self.rope))
            self.camera_head = CameraHead(embed_dim // 2)
        else:
            self.camera_head = nn.Linear(head_in, 9)
        self.register_buffer("image_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def decode(self, hidden: torch.Tensor, N: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder trunk: returns the last two blocks' tokens side by side, ``[B*N, hw, 2C]``, and positions."""
        B = hidden.shape[0] // N
        registers = self.register_token.repeat(B, N, 1, 1).reshape(B * N, *self.register_token.shape[-2:])
        hidden = torch.cat([registers, hidden.reshape(B * N, -1, hidden.shape[-1])], dim=1)
        hw = hidden.shape[1]
        grid = self.position_getter(B * N, H // self.patch_size, W // self.patch_size, hidden.device)
        pos = special_positions(grid, self.patch_start_idx)
        final = []
        for i, blk in enumerate(self.decoder):
            shape = (B * N, hw) if i % 2 == 0 else (B, N * hw)
            hidden = blk(hidden.reshape(*shape, -1), xpos=pos.reshape(*shape, -1))
            if i + 1 >= len(self.decoder) - 1:
                final.append(hidden.reshape(B * N, hw, -1))
        return torch.cat(final, dim=-1), pos.reshape(B * N, hw, -1)

    def _heads(self, hidden: torch.Tensor, pos: torch.Tensor, B: int, N: int, H: int, W: int) -> dict[str, torch.Tensor]:
        h, w = H // self.patch_size, W // self.patch_size
        # as upstream: every decoder runs before any head; then, with CUDA autocast off, each
        # output is widened to float32 (the half-precision one let go) as its head comes, and held
        decoded = {}
        for name in ("point", "conf", "camera"):
            decoder = getattr(self, f"{name}_decoder", None)
            decoded[name] = hidden if decoder is None else decoder(hidden, xpos=pos)

        def widened(name: str) -> torch.Tensor:
            decoded[name] = _widened(decoded[name])
            return decoded[name][:, self.patch_start_idx :]

        with torch.amp.autocast("cuda", enabled=False):
            xy, z = self.point_head([widened("point")], (H, W)).reshape(B, N, H, W, 3).split([2, 1], dim=-1)
            z = z.exp()
            local_points = torch.cat([xy * z, z], dim=-1)
            conf = self.conf_head([widened("conf")], (H, W)).reshape(B, N, H, W, 1)
            if isinstance(self.camera_head, CameraHead):
                camera_poses = self.camera_head(widened("camera"), h, w)
            else:
                camera_poses = _pose_from_vector(self.camera_head(widened("camera").mean(1)))
            camera_poses = camera_poses.reshape(B, N, 4, 4)
            homogeneous = torch.cat([local_points, torch.ones_like(z)], dim=-1)
            points = torch.einsum("bnij,bnhwj->bnhwi", camera_poses, homogeneous)[..., :3]
        return dict(points=points, local_points=local_points, conf=conf, camera_poses=camera_poses)

    def forward(self, imgs: torch.Tensor) -> dict[str, torch.Tensor]:
        B, N, _, H, W = imgs.shape
        x = ((imgs.reshape(B * N, 3, H, W) - self.image_mean) / self.image_std).to(self.image_mean.dtype)
        hidden = self.encoder(x, is_training=True)["x_norm_patchtokens"]
        hidden, pos = self.decode(hidden, N, H, W)
        return self._heads(hidden, pos, B, N, H, W)


class Pi3X(Pi3):
    """Pi3X's decoder pattern and call signature; the multimodal conditions are not modelled."""

    def decode(self, hidden, N, H, W, poses=None, use_pose_mask=None):  # noqa: D102
        return super().decode(hidden, N, H, W)

    def forward(self, imgs, depths=None, intrinsics=None, rays=None, poses=None, with_prior=True, **masks):
        if any(c is not None for c in (depths, intrinsics, rays, poses)):
            raise NotImplementedError("the Pi3X stand-in models no depth / ray / pose conditions")
        return super().forward(imgs)
