"""Running a module on pieces of its rows and writing the pieces into one result."""

from __future__ import annotations

from typing import Any, Callable, Iterator

import torch
from torch.utils._pytree import keystr, tree_flatten_with_path, tree_unflatten


def row_chunks(rows: int, size: int) -> Iterator[slice]:
    """Consecutive slices of at most ``size`` (at least 1) of ``range(rows)``."""
    for start in range(0, rows, max(1, size)):
        yield slice(start, min(start + size, rows))


class Pieces:
    """The outputs of a module run on pieces of its rows along ``dim``, written into one
    preallocated result as they come, so the pieces and the whole are never alive together.

    Every tensor leaf is per row (it has the piece's rows along ``dim``) unless ``shared``
    names its path (``torch.utils._pytree.keystr``, such as ``"['pos']"``): those, and the
    leaves that are no tensors, come from the first piece. A per-row leaf of another size
    is an error naming it, not a guess. ``into``, where given, is the result when the output
    is one tensor of its shape and dtype."""

    def __init__(self, rows: int, dim: int, into: torch.Tensor | None = None, shared: Callable[[str], bool] = lambda path: False) -> None:
        self.rows, self.dim, self.into, self.shared = rows, dim, into, shared
        self.leaves: list[Any] | None = None
        self.per_row: list[bool] = []

    def _whole(self, leaf: torch.Tensor) -> tuple[int, ...]:
        return (*leaf.shape[: self.dim], self.rows, *leaf.shape[self.dim + 1 :])

    def _declare(self, paths: list[tuple[str, Any]], size: int) -> list[bool]:
        per_row = []
        for path, leaf in paths:
            rowed = isinstance(leaf, torch.Tensor) and not self.shared(path)
            if rowed and (leaf.ndim <= self.dim or leaf.shape[self.dim] != size):
                raise ValueError(
                    f"avggt: output {path or 'of'} a module run {size} rows at a time has shape {tuple(leaf.shape)}, "
                    f"not {size} rows along dim {self.dim}; it is not per row, and computing it in pieces would "
                    "keep only the first piece's"
                )
            per_row.append(rowed)
        return per_row

    def _allocate(self, leaves: list[Any], size: int) -> list[Any]:
        into = self.into
        if into is not None and len(leaves) == 1 and self.per_row[0]:
            if leaves[0].dtype == into.dtype and self._whole(leaves[0]) == tuple(into.shape):
                return [into]
        if size == self.rows:
            return leaves
        return [leaf.new_empty(self._whole(leaf)) if rowed else leaf for leaf, rowed in zip(leaves, self.per_row)]

    def add(self, rows: slice, piece: Any) -> None:
        flat, self.spec = tree_flatten_with_path(piece)
        paths = [(keystr(path), leaf) for path, leaf in flat]
        leaves = [leaf for _, leaf in paths]
        size = rows.stop - rows.start
        if self.leaves is None:
            self.per_row = self._declare(paths, size)
            self.leaves = self._allocate(leaves, size)
        else:
            self._declare(paths, size)
        for target, leaf, rowed in zip(self.leaves, leaves, self.per_row):
            if rowed and target is not leaf:
                target.narrow(self.dim, rows.start, size).copy_(leaf)

    def result(self) -> Any:
        return tree_unflatten(self.leaves, self.spec)


def run_in_row_chunks(fn, x: torch.Tensor, size: int, args: tuple = (), kwargs: dict | None = None, into: torch.Tensor | None = None) -> Any:
    """``fn(x, *args, **kwargs)`` a chunk of ``size`` rows (dim 0) at a time, every tensor
    argument with as many rows sliced alike; outputs written into one preallocated result
    (so only one chunk's transients are alive at once): ``into`` where given and a single
    output tensor of its shape and dtype comes back."""
    kwargs = kwargs or {}
    rows = x.shape[0]
    if rows <= size and into is None:
        return fn(x, *args, **kwargs)

    def part(value: Any, rows_: slice) -> Any:
        return value[rows_] if isinstance(value, torch.Tensor) and value.ndim and value.shape[0] == rows else value

    out = Pieces(rows, 0, into)
    for rows_ in row_chunks(rows, size):
        out.add(rows_, fn(x[rows_], *(part(a, rows_) for a in args), **{k: part(v, rows_) for k, v in kwargs.items()}))
    return out.result()
