"""RoPE without upstream's host sync: a capability for families whose 2D RoPE sizes its
cos/sin table with ``int(positions.max()) + 1`` (:class:`LayoutSizedRope`), or builds one
row per cell of a grid read from ``positions.max()`` (DINOv3's normalised RoPE:
:class:`GridSizedRope`).

That ``int()`` reads a device tensor on the host (a CUDA sync, and a ``torch.compile``
graph break on every call: ``Tensor.item()`` is not traced). Inside a patched model's
forward the call's layout bounds every position: patches sit at their grid index (+1 where
special tokens take position 0), so ``max(n_h, n_w) + 1`` table rows cover them. The
table's rows do not depend on its length (row ``p`` is ``cos/sin(p * inv_freq)`` whatever
the length), so the module's own table, called with that length, gives the same numbers as
its forward; a position past the bound (of either table) is a clear error before the first
lookup (:func:`check_positions`) rather than a wrong rotation or a CUDA device-side assert.
Outside its model's forward the module runs as upstream's.

The rotation is the one these modules apply, each half of a head (rows, then columns) as
``x * cos + rotate_half(x) * sin`` at its 1D position (:func:`rotate_2d`), in five
operations on the tokens (three on half of them) where upstream's halves, negations and
concatenations take eleven.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any, Callable

import torch
from torch._subclasses.fake_tensor import is_fake
import torch.nn.functional as F
from torch import nn

from ...context import STATE


@dataclass(frozen=True)
class RopeTable:
    """The names of a RoPE module's two parts: ``table(dim, length, device, dtype) -> (cos,
    sin)`` and ``rotate(tokens, positions_1d, cos, sin) -> tokens``, upstream's rotate-half
    rotation of each half of a head (rows, then columns), which :func:`rotate_2d` computes:
    a module with both is one of these RoPEs."""

    table: str
    rotate: str
    cache: str  # the attribute of the table's cache

    def lookup(self, rope: nn.Module, dim: int, length: int, device: torch.device, dtype: torch.dtype):
        """``rope``'s table of ``length`` rows. Compiled, the table is built in the graph with
        a fresh cache: a lookup in the module's own would guard on its keys, and the first
        call, which fills it, would make the second compile again."""
        if not torch.compiler.is_compiling():
            return getattr(rope, self.table)(dim, length, device, dtype)
        return getattr(type(rope), self.table)(_FreshCache(rope, self.cache), dim, length, device, dtype)

    def fits(self, rope: object) -> bool:
        return isinstance(rope, nn.Module) and all(callable(getattr(rope, name, None)) for name in (self.table, self.rotate))


VGGT_ROPE = RopeTable("_compute_frequency_components", "_apply_1d_rope", "frequency_cache")  # vggt/layers/rope.py, DA3's DINOv2
PI3_ROPE = RopeTable("get_cos_sin", "apply_rope1d", "cache")  # pi3/models/layers/pos_embed.py (the PyTorch RoPE2D)


@cache
def layout_sized(parts: RopeTable) -> type:
    """The mixin that runs a ``parts``-shaped RoPE with its table sized from the call's layout."""

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        call = STATE.call
        if call is None or call.state is not self._avggt_state:
            return super(mixin, self).forward(tokens, positions)
        length = max(call.layout.grid) + 1
        check_once(call, positions, (length, length), f"table to {length} rows (positions 0 to {length - 1})")
        cos, sin = parts.lookup(self, tokens.size(-1) // 2, length, tokens.device, tokens.dtype)
        return rotate_2d(tokens, positions, cos, sin)

    doc = "RoPE with its cos/sin table sized from the patched call's layout, not from int(positions.max())."
    mixin = type("LayoutSizedRope", (), {"forward": forward, "__doc__": doc})
    return mixin


def check_once(call: Any, positions: torch.Tensor, bounds: tuple[int, int], table: str) -> None:
    """:func:`check_positions` once a call, on its first RoPE: one read of the device, where
    there are values to read (compiled, a read would break the graph; a planner's fake
    tensors and meta tensors have none)."""
    if torch.compiler.is_compiling() or is_fake(positions) or positions.device.type == "meta" or "rope" in call.checked:
        return
    check_positions(positions, bounds, call.layout, table)
    call.checked.add("rope")


def check_positions(positions: torch.Tensor, bounds: tuple[int, int], layout: Any, table: str) -> None:
    """Raise a clear error if a ``(row, column)`` position lies outside the ``bounds`` of a
    RoPE table (described by ``table``), before the lookup reads it: on CUDA an index past an
    embedding table is a device-side assert, which poisons the process's CUDA context; in a
    grid's table a column past the grid reads the next row's cell, a wrong rotation."""
    flat = positions.detach().reshape(-1, positions.shape[-1])
    low, *highs = (int(v) for v in torch.cat([flat.amin().reshape(1), flat.amax(0)]))
    if low < 0 or any(high >= bound for high, bound in zip(highs, bounds)):
        n_h, n_w = layout.grid
        raise ValueError(
            f"avggt: the model's RoPE positions run from {low} to {highs[0]} (rows) and {highs[1]} (columns), but the "
            f"call's images are a grid of {n_h} x {n_w} patches ({layout.describe()}), which sizes the RoPE {table}; "
            "the positions the model built do not match the image size it was called on (its patch size, or a "
            "position offset avggt does not know)"
        )


def rotate_2d(tokens: torch.Tensor, positions: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """2D RoPE of ``tokens [B, heads, N, D]`` at ``positions [B, N, 2]`` (row, column) from a
    table ``cos, sin [length, D / 2]``: each half of a head (rows, then columns) becomes
    ``x * cos + rotate_half(x) * sin`` at its position, ``rotate_half([a, b]) = [-b, a]``.

    Computed as ``tokens * C``, then to each quarter of a head the other quarter of its half
    times ``S``: ``C`` the two halves' cos rows side by side, ``S`` the sin rows with
    rotate_half's minus on each half's first quarter. ``(-b) * s`` and ``b * (-s)`` are the
    same number, so this equals the halves rotated and joined bit for bit."""
    rows, cols = positions[..., 0], positions[..., 1]
    quarter = sin.shape[-1] // 2
    signed = torch.cat([-sin[:, :quarter], sin[:, quarter:]], dim=-1)
    c = torch.cat([F.embedding(rows, cos), F.embedding(cols, cos)], dim=-1).unsqueeze(1)
    s = torch.cat([F.embedding(rows, signed), F.embedding(cols, signed)], dim=-1).unsqueeze(1)
    out = tokens * c
    # [..., half, quarter, D / 4] views: each half's first quarter takes its second's term, and back
    o, t, s = (x.unflatten(-1, (2, 2, quarter)) for x in (out, tokens, s))
    o[..., 0, :].add_(t[..., 1, :] * s[..., 0, :])
    o[..., 1, :].add_(t[..., 0, :] * s[..., 1, :])
    return out


@dataclass(frozen=True)
class GridRopeTable:
    """A RoPE whose table has a row per cell of an ``H x W`` position grid, built by
    ``table(H, W, device, dtype) -> (sin, cos)`` (each ``[H*W, head_dim]``) and read at row
    ``row * W + column``, rotating a whole head as ``x * cos + rotate_half(x) * sin``;
    its forward reads ``H, W`` from ``positions.max()`` per call (a host sync). The grid's
    cell ``(0, 0)``, where special tokens sit, has angles of its own: they are rotated too."""

    table: str

    def fits(self, rope: object) -> bool:
        return isinstance(rope, nn.Module) and callable(getattr(rope, self.table, None))


NORMALIZED_ROPE = GridRopeTable("_get_sincos_for_grid")  # DINOv3-style NormalizedRotaryPositionEmbedding2D (WorldMirror 2.0)


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    """``[a, b] -> [-b, a]`` over the last axis."""
    first, second = x.chunk(2, dim=-1)
    return torch.cat((-second, first), dim=-1)


@cache
def grid_sized(parts: GridRopeTable) -> type:
    """The mixin that runs a ``parts``-shaped RoPE with its grid read from the call's layout:
    the patch grid, one more row and column where special tokens take position ``(0, 0)``
    and the patches sit at their grid index + 1 (the rows and columns ``positions.max()``
    finds). The table is the module's own, so the numbers are its forward's."""

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        call = STATE.call
        if call is None or call.state is not self._avggt_state:
            return super(mixin, self).forward(tokens, positions)
        shift = 1 if call.layout.specials else 0
        rows, cols = (n + shift for n in call.layout.grid)
        check_once(call, positions, (rows, cols), f"grid to {rows} x {cols} cells (rows 0 to {rows - 1}, columns 0 to {cols - 1})")
        sin, cos = getattr(self, parts.table)(rows, cols, tokens.device, tokens.dtype)
        cell = (positions[..., 0] * cols + positions[..., 1]).long()
        return tokens * F.embedding(cell, cos).unsqueeze(1) + rotate_half(tokens) * F.embedding(cell, sin).unsqueeze(1)

    doc = "RoPE with its position grid read from the patched call's layout, not from positions.max()."
    mixin = type("GridSizedRope", (), {"forward": forward, "__doc__": doc})
    return mixin


@dataclass(frozen=True)
class GridSizedRope:
    """The part that makes the RoPE module ``where(adapter)`` names grid-sized, where it has ``parts``."""

    parts: GridRopeTable
    where: Callable[[Any], object]

    def swaps(self, adapter: Any, config: Any) -> list[tuple[nn.Module, type]]:
        rope = self.where(adapter)
        return [(rope, grid_sized(self.parts))] if self.parts.fits(rope) else []


class _FreshCache:
    """A RoPE module seen through an empty cache: every other attribute is the module's."""

    def __init__(self, module: nn.Module, cache: str) -> None:
        self.module = module
        setattr(self, cache, {})

    def __getattr__(self, name: str):
        return getattr(self.module, name)


def rope_swaps(rope: object, parts: RopeTable) -> list[tuple[nn.Module, type]]:
    """The swap that makes ``rope`` layout-sized, if it has ``parts``; none otherwise (a
    compiled CUDA RoPE, say, which has no host sync to remove)."""
    return [(rope, layout_sized(parts))] if parts.fits(rope) else []


@dataclass(frozen=True)
class LayoutSizedRope:
    """The part that makes the RoPE module ``where(adapter)`` names layout-sized, where it has ``parts``."""

    parts: RopeTable
    where: Callable[[Any], object]

    def swaps(self, adapter: Any, config: Any) -> list[tuple[nn.Module, type]]:
        return rope_swaps(self.where(adapter), self.parts)
