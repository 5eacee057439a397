"""Pieces the benchmark scripts share: stand-in trunks at a chosen size and named methods."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable

import torch

import avggt
from avggt.testing import Aggregator, Pi3, random_images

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


def build_trunk(family: str, width: int, heads: int, dtype: torch.dtype = torch.float32, device: str = "cpu") -> torch.nn.Module:
    """A random-weight VGGT aggregator (24 + 24 blocks) or pi3 (36 decoder blocks) of ``width``."""
    torch.manual_seed(0)
    model = Aggregator(embed_dim=width, num_heads=heads) if family == "vggt" else Pi3(embed_dim=width, num_heads=heads)
    return model.eval().requires_grad_(False).to(device=device, dtype=dtype)


def trunk_call(model: torch.nn.Module, family: str, frames: int, height: int, width: int) -> Callable[[], torch.Tensor]:
    """A call that runs only the trunk: VGGT's aggregator on images, pi3's ``decode`` on random encoder tokens."""
    param = next(model.parameters())
    if family == "vggt":
        images = random_images(1, frames, height, width).to(param.device, param.dtype)
        return lambda: model(images)[0][-1]
    gen = torch.Generator().manual_seed(0)
    hidden = torch.randn(frames, (height // 14) * (width // 14), model.dec_embed_dim, generator=gen)
    hidden = hidden.to(param.device, param.dtype)
    return lambda: model.decode(hidden, frames, height, width)[0]
