"""A small Depth Anything 3 written from scratch: upstream's DINOv2 backbone with alternating
attention (``blocks[i]`` global for ``i >= alt_start`` and odd, through
``process_attention(x [B, S, N, C], block, attn_type, pos, attn_mask)``), one camera token
per view written into the class-token slot at ``alt_start``, the reference view moved to
the front before the first global layer, ``pos_nodiff`` positions in global layers, and
light depth / camera heads."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LayerScale, Mlp, PatchEmbed, PositionGetter, RoPE2D

REFERENCE_STRATEGIES = ("first", "middle", "saddle_balanced")
THRESH_FOR_REF_SELECTION = 3  # views from which a reference view is chosen and moved to the front


class Attention(nn.Module):
    """``forward(x, pos=None, attn_mask=None)``: qkv, q/k norm, RoPE where both ``rope`` and
    ``pos`` are given, SDPA with ``attn_mask [B, N, N]`` repeated over heads."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool, rope: RoPE2D | None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.fused_attn = True
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(dim // num_heads) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(dim // num_heads) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        mask = None if attn_mask is None else attn_mask[:, None].expand(-1, self.num_heads, -1, -1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, C)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool, rope: RoPE2D | None, init_values: float = 1.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads, qk_norm, rope)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask))
        return x + self.ls2(self.mlp(self.norm2(x)))


def select_reference_view(x: torch.Tensor, strategy: str) -> torch.Tensor:
    """Per scene, the index of the reference view from the views' first tokens ``x [B, S, N, C]``:
    "first", "middle", or "saddle_balanced" (here: the view whose first token is most
    similar, on average, to the others'; upstream balances three such statistics)."""
    B, S = x.shape[:2]
    if strategy == "first":
        return torch.zeros(B, dtype=torch.long, device=x.device)
    if strategy == "middle":
        return torch.full((B,), S // 2, dtype=torch.long, device=x.device)
    if strategy == "saddle_balanced":
        first = F.normalize(x[:, :, 0].float(), dim=-1)
        similarity = (first @ first.transpose(1, 2)).sum(-1) - 1
        return similarity.argmax(-1)
    raise ValueError(f"ref_view_strategy must be one of {', '.join(map(repr, REFERENCE_STRATEGIES))}; got {strategy!r}")


def _reference_order(b_idx: torch.Tensor, S: int) -> torch.Tensor:
    """``[B, S]``: the view at each position once each scene's reference view ``b_idx`` leads
    and the views before it move up by one."""
    views = torch.arange(S, device=b_idx.device).expand(len(b_idx), S)
    ref = b_idx[:, None]
    return torch.where(views == 0, ref, torch.where(views <= ref, views - 1, views))


def _gather_views(x: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    return torch.gather(x, 1, order.reshape(*order.shape, *([1] * (x.ndim - 2))).expand(-1, -1, *x.shape[2:]))


def reorder_by_reference(x: torch.Tensor, b_idx: torch.Tensor) -> torch.Tensor:
    """``x [B, S, ...]`` with each scene's reference view first (upstream's name and signature)."""
    return _gather_views(x, _reference_order(b_idx, x.shape[1]))


def restore_original_order(x: torch.Tensor, b_idx: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`reorder_by_reference`."""
    return _gather_views(x, torch.argsort(_reference_order(b_idx, x.shape[1]), dim=1))


class DinoVisionTransformer(nn.Module):
    """The backbone: ``_get_intermediate_layers_not_chunked(x [B, S, 3, H, W], n, export_feat_layers=[], **kwargs)``."""

    def __init__(
        self, embed_dim: int = 32, depth: int = 12, num_heads: int = 2, alt_start: int = 4, qknorm_start: int = 4,
        rope_start: int = 4, cat_token: bool = True, init_values: float = 1.0,
    ) -> None:
        super().__init__()
        self.patch_start_idx = 1
        self.embed_dim, self.n_blocks, self.num_heads, self.num_tokens = embed_dim, depth, num_heads, 1
        self.alt_start, self.qknorm_start, self.rope_start, self.cat_token = alt_start, qknorm_start, rope_start, cat_token
        self.patch_size = 14
        self.num_register_tokens = 0
        self.patch_embed = PatchEmbed(14, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        if alt_start != -1:
            self.camera_token = nn.Parameter(torch.randn(1, 2, embed_dim))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + 8 * 8, embed_dim) * 0.02)
        self.rope = RoPE2D(100.0) if rope_start != -1 else None
        self.position_getter = PositionGetter() if self.rope is not None else None
        self.blocks = nn.ModuleList([
            Block(embed_dim, num_heads, qk_norm=i >= qknorm_start, rope=self.rope if i >= rope_start else None, init_values=init_values)
            for i in range(depth)
        ])
        self.norm = nn.LayerNorm(embed_dim)

    def prepare_tokens_with_masks(self, x: torch.Tensor) -> torch.Tensor:
        B, S, _, H, W = x.shape
        tokens = self.patch_embed(x.reshape(B * S, 3, H, W))
        h, w = H // 14, W // 14
        grid = self.pos_embed[:, 1:].reshape(1, 8, 8, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False).permute(0, 2, 3, 1).reshape(1, h * w, -1)
        tokens = torch.cat([self.cls_token.expand(B * S, -1, -1) + self.pos_embed[:, :1], tokens + grid], dim=1)
        return tokens.reshape(B, S, 1 + h * w, -1)

    def _prepare_rope(self, B: int, S: int, H: int, W: int, device: torch.device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if self.rope is None:
            return None, None
        grid = self.position_getter(B * S, H // 14, W // 14, device).reshape(B, S, -1, 2) + 1
        special = torch.zeros(B, S, 1, 2, dtype=grid.dtype, device=device)
        return torch.cat([special, grid], dim=2), torch.cat([special, torch.ones_like(grid)], dim=2)

    def process_attention(self, x: torch.Tensor, block: nn.Module, attn_type: str = "global", pos=None, attn_mask=None) -> torch.Tensor:
        B, S, N, C = x.shape
        shape = {"local": (B * S, N), "global": (B, S * N)}.get(attn_type)
        if shape is None:
            raise ValueError(f"attn_type must be 'local' or 'global'; got {attn_type!r}")
        pos = None if pos is None else pos.reshape(*shape, 2)
        return block(x.reshape(*shape, C), pos=pos, attn_mask=attn_mask).reshape(B, S, N, C)

    def _get_intermediate_layers_not_chunked(self, x: torch.Tensor, n=1, export_feat_layers=(), **kwargs):
        B, S, _, H, W = x.shape
        x = self.prepare_tokens_with_masks(x)
        pos, pos_nodiff = self._prepare_rope(B, S, H, W, x.device)
        take = set(range(len(self.blocks) - n, len(self.blocks))) if isinstance(n, int) else set(n)
        b_idx = None
        output, aux, local_x = [], [], x
        for i, blk in enumerate(self.blocks):
            g_pos, l_pos = (None, None) if self.rope is None or i < self.rope_start else (pos_nodiff, pos)
            if i == self.alt_start - 1 and self.alt_start != -1 and S >= THRESH_FOR_REF_SELECTION and kwargs.get("cam_token") is None:
                b_idx = select_reference_view(x, kwargs.get("ref_view_strategy", "saddle_balanced"))
                x, local_x = reorder_by_reference(x, b_idx), reorder_by_reference(local_x, b_idx)
            if i == self.alt_start:
                cam = kwargs.get("cam_token")
                if cam is None:
                    token = self.camera_token[0]
                    cam = torch.cat([token[:1], token[1:].expand(S - 1, -1)], dim=0)[None].expand(B, -1, -1)
                x = torch.cat([cam[:, :, None].to(x.dtype), x[:, :, 1:]], dim=2)
            if self.alt_start != -1 and i >= self.alt_start and i % 2 == 1:
                x = self.process_attention(x, blk, "global", pos=g_pos, attn_mask=kwargs.get("attn_mask"))
            else:
                x = self.process_attention(x, blk, "local", pos=l_pos)
                local_x = x
            if i in take:
                out_x = torch.cat([local_x, x], dim=-1) if self.cat_token else x
                if b_idx is not None:
                    out_x = restore_original_order(out_x, b_idx)
                output.append((out_x[:, :, 0], out_x))
            if i in export_feat_layers:
                aux.append(x)
        return output, aux

    def get_intermediate_layers(self, x: torch.Tensor, n=1, export_feat_layers=(), **kwargs):
        output, aux = self._get_intermediate_layers_not_chunked(x, n, export_feat_layers, **kwargs)
        C = self.embed_dim
        feats = []
        for camera, out in output:
            out = torch.cat([out[..., :C], self.norm(out[..., C:])], dim=-1) if out.shape[-1] == 2 * C else self.norm(out)
            feats.append((out[:, :, 1 + self.num_register_tokens :], camera))
        return tuple(feats), [self.norm(t)[:, :, 1 + self.num_register_tokens :] for t in aux]


class DinoV2(nn.Module):
    def __init__(self, out_layers: tuple[int, ...] = (5, 7, 9, 11), **kwargs) -> None:
        super().__init__()
        self.out_layers = list(out_layers)
        self.pretrained = DinoVisionTransformer(**kwargs)

    def forward(self, x: torch.Tensor, **kwargs):
        return self.pretrained.get_intermediate_layers(x, self.out_layers, **kwargs)


class Head(nn.Linear):
    """Depth and confidence a pixel, and with ``use_sky_head`` (upstream's DPT option, which
    the metric and mono models use) a sky score."""

    def __init__(self, dim_in: int, use_sky_head: bool) -> None:
        super().__init__(dim_in, (3 if use_sky_head else 2) * 14 * 14)
        self.use_sky_head = use_sky_head


class DepthAnything3Net(nn.Module):
    """``forward(x [B, S, 3, H, W], ref_view_strategy=...)`` -> depth, depth_conf, pose_enc
    (and sky); with a sky head, sky pixels get the 0.99 quantile of the non-sky depth of all
    views, as upstream's ``_process_mono_sky_estimation``."""

    def __init__(self, embed_dim: int = 32, depth: int = 12, num_heads: int = 2, alt_start: int = 4,
                 out_layers: tuple[int, ...] = (5, 7, 9, 11), init_values: float = 1.0, use_sky_head: bool = False) -> None:
        super().__init__()
        self.backbone = DinoV2(out_layers, embed_dim=embed_dim, depth=depth, num_heads=num_heads, alt_start=alt_start,
                               qknorm_start=alt_start, rope_start=alt_start, init_values=init_values)
        self.head = Head(len(out_layers) * 2 * embed_dim, use_sky_head)
        self.cam_dec = nn.Linear(2 * embed_dim, 9)

    def forward(self, x: torch.Tensor, ref_view_strategy: str = "saddle_balanced", infer_gs: bool = False) -> dict[str, torch.Tensor]:
        if infer_gs:
            raise NotImplementedError("the DA3 stand-in models no Gaussian-splatting head")
        B, S, _, H, W = x.shape
        feats, _ = self.backbone(x, ref_view_strategy=ref_view_strategy)
        h, w = H // 14, W // 14
        out = self.head(torch.cat([f for f, _ in feats], dim=-1))
        n = out.shape[-1] // (14 * 14)
        out = out.reshape(B, S, h, w, 14, 14, n).permute(0, 1, 2, 4, 3, 5, 6).reshape(B, S, H, W, n)
        output = {"depth": out[..., 0].exp(), "depth_conf": 1 + out[..., 1].exp(), "pose_enc": self.cam_dec(feats[-1][1])}
        if self.head.use_sky_head:
            output["sky"] = out[..., 2].sigmoid()
        return self._process_mono_sky_estimation(output)

    def _process_mono_sky_estimation(self, output: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if "sky" not in output:
            return output
        non_sky = output["sky"] < 0.3
        if non_sky.sum() > 10 and (~non_sky).sum() > 10:
            output["depth"] = torch.where(non_sky, output["depth"], torch.quantile(output["depth"][non_sky], 0.99))
        return output


class NestedDepthAnything3Net(nn.Module):
    """The nested (giant + metric) model: an any-view branch, a metric branch with a mono
    backbone (``alt_start=-1``) and a sky head, and one least-squares scale over all views
    that aligns the first to the second (upstream's ``_apply_depth_alignment``)."""

    def __init__(self, **kwargs) -> None:
        super().__init__()
        self.da3 = DepthAnything3Net(**kwargs)
        self.da3_metric = DepthAnything3Net(**{**kwargs, "alt_start": -1, "use_sky_head": True})

    def forward(self, x: torch.Tensor, ref_view_strategy: str = "saddle_balanced") -> dict[str, torch.Tensor]:
        output = self.da3(x, ref_view_strategy=ref_view_strategy)
        return self._apply_depth_alignment(output, self.da3_metric(x))

    def _apply_depth_alignment(self, output: dict[str, torch.Tensor], metric: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        keep = metric["sky"] < 0.3
        depth, target = output["depth"][keep], metric["depth"][keep]
        return {**output, "depth": output["depth"] * (depth * target).sum() / (depth * depth).sum().clamp_min(1e-12)}
