"""Pieces the benchmark scripts share: stand-in trunks at a chosen size and named methods."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable

import torch

import avggt
from avggt.testing import Aggregator, Pi3, da3, mapanything, random_images, vggt_omega

METHOD_HELP = (
    "methods: original, g2f (early global layers as frame attention only), sigmaN (AVGGT(N), the family preset), "
    "sigmaN-reference (the reference kernel, which materialises the [T x |K|] logits), and, for VGGT, a '-heads' "
    "suffix (keep_intermediates='heads')"
)


@dataclass(frozen=True)
class Method:
    name: str
    sigma: int | None  # None: the unpatched model
    backend: str = "auto"
    heads_only: bool = False

    @classmethod
    def parse(cls, name: str) -> "Method":
        match = re.fullmatch(r"(original|g2f|sigma(\d+))(-reference)?(-heads)?", name)
        if match is None or (match.group(1) == "original" and match.group(3)):
            raise SystemExit(f"unknown method {name!r}; {METHOD_HELP}")
        sigma = None if match.group(1) == "original" else (1 if match.group(1) == "g2f" else int(match.group(2)))
        return cls(name, sigma, "reference" if match.group(3) else "auto", bool(match.group(4)))

    def apply(self, model: torch.nn.Module) -> None:
        avggt.unpatch_model(model)
        keep = "heads" if self.heads_only else "all"
        if self.sigma is not None:
            avggt.patch_model(model, sigma=self.sigma, backend=self.backend, keep_intermediates=keep)
        elif self.heads_only:
            avggt.patch_model(model, sigma=1, t_early=0, keep_intermediates=keep)


TRUNKS = {  # the trunk of each family at its released depth (the width is a parameter)
    "vggt": lambda w, h: Aggregator(embed_dim=w, num_heads=h),  # 24 frame + 24 global blocks
    "pi3": lambda w, h: Pi3(embed_dim=w, num_heads=h),  # 36 decoder blocks, 18 global
    "vggt_omega": lambda w, h: vggt_omega.Aggregator(embed_dim=w, num_heads=h),  # 24 + 24, 19 global
    "da3": lambda w, h: da3.DinoVisionTransformer(embed_dim=w, depth=24, num_heads=h, alt_start=8, qknorm_start=8, rope_start=8),  # large: 8 global
    "mapanything": lambda w, h: mapanything.MultiViewAlternatingAttentionTransformerIFR(w, w, depth=16, num_heads=h),  # V1.1: 8 global
}


UPSTREAM_TRUNKS = {  # the part of each upstream class that trunk_call runs
    "vggt": lambda model: model.aggregator,
    "pi3": lambda model: model,
}


def build_trunk(
    family: str, width: int, heads: int, dtype: torch.dtype = torch.float32, device: str = "cpu", upstream: bool = False
) -> torch.nn.Module:
    """A random-weight trunk of ``family`` (see :data:`TRUNKS`) of ``width``; with
    ``upstream``, that of the family's installed upstream class at its own size instead
    (:data:`UPSTREAM_TRUNKS`; ``width`` and ``heads`` unused)."""
    torch.manual_seed(0)
    if upstream:
        from avggt.adapters import registry
        from avggt.weights import model_class

        if family not in UPSTREAM_TRUNKS:
            raise SystemExit(f"--upstream measures {', '.join(UPSTREAM_TRUNKS)}; not {family!r}")
        model = UPSTREAM_TRUNKS[family](registry.family(family).construct(model_class(family), None))
    else:
        model = vggt_omega.init_bias_masks(TRUNKS[family](width, heads))
    return model.eval().requires_grad_(False).to(device=device, dtype=dtype)


def trunk_call(model: torch.nn.Module, family: str, frames: int, height: int, width: int) -> Callable[[], torch.Tensor]:
    """A call that runs only the trunk: the aggregators and DA3's backbone on images, pi3's
    ``decode`` on random encoder tokens, MapAnything's trunk on random 14-pixel features."""
    param = next(model.parameters())
    images = random_images(1, frames, height, width).to(param.device, param.dtype)
    gen = torch.Generator().manual_seed(0)
    if family in ("vggt", "vggt_omega"):
        return lambda: model(images)[0][-1]
    if family == "da3":
        return lambda: model._get_intermediate_layers_not_chunked(images, n=1)[0][-1][1]
    if family == "mapanything":
        C, h, w = model.dim, height // 14, width // 14
        views = [torch.randn(1, C, h, w, generator=gen).to(param.device, param.dtype) for _ in range(frames)]
        model_input = mapanything.MultiViewTransformerInput(views, [v.mean((2, 3))[..., None] for v in views], views[0].mean((2, 3))[..., None])
        return lambda: model(model_input)[0].features[-1]
    hidden = torch.randn(frames, (height // 14) * (width // 14), model.dec_embed_dim, generator=gen)
    hidden = hidden.to(param.device, param.dtype)
    return lambda: model.decode(hidden, frames, height, width)[0]


def setting_panels(rows: list[dict]):
    """matplotlib (Agg) and a figure of one panel per (family, setting) of ``rows``:
    ``(plt, fig, [(axes, (family, setting)), ...])``; ``None`` without matplotlib (the plot extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    keys = list(dict.fromkeys((r["family"], r["setting"]) for r in rows))
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 4), squeeze=False)
    return plt, fig, list(zip(axes[0], keys))
