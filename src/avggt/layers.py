"""The patched layers: what a global block or its attention computes once patched.

- :class:`FrameBlock` (G2F): a global block run on the per-frame layout;
- :class:`SubsampledAttention` (SGA): the attention's own q / k / v and projection around
  the softmax of :func:`avggt.kernels.subsampled_attention`;
- :class:`MeanAttention` (G2M): every query attends to the sequence's mean key.

Each reads its call's layout and selection, which the patched entry recorded
(:mod:`avggt.patch_state`). Every patched forward takes exactly the arguments its family's
adapter lists and refuses any other (a mask, a bias, a cache) by name, since it would
otherwise ignore it. In the chunked memory modes q / k / v are computed a chunk of tokens
at a time and the output path a chunk of queries at a time (:mod:`avggt.qkv`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from .kernels import attention_dtype, subsampled_attention, subsampled_attention_chunks
from .memory.chunks import row_chunks
from .patch_state import Call, current_call, layer_name
from .qkv import attention_qkv, query_rows
from .selection import Layout, Selection, is_data_rule, prepare_tokens


def _check_tokens(module: nn.Module, x: Any, layout: Layout) -> None:
    if x.ndim != 3 or x.shape[0] != layout.batch or x.shape[1] != layout.num_tokens:
        raise ValueError(
            f"avggt: {layer_name(module)} received tokens of shape {tuple(x.shape)}, but this "
            f"call's layout is {layout.describe()}, so it expects [{layout.batch}, {layout.num_tokens}, C]"
        )


class FrameBlock:
    """G2F: the block's own forward, run on the per-frame layout ``(B*S, P, C)``; a scene's
    extra tokens pass by, as they pass by the family's own per-frame layers."""

    def forward(self, x, *args, **kwargs):
        call = current_call(self)
        adapter = call.state.adapter
        pos = adapter.bind(lambda: f"{layer_name(self)}, patched as frame attention (G2F),", "block", args, kwargs)
        layout = call.layout
        _check_tokens(self, x, layout)
        frames, per_frame = layout.batch * layout.frames, layout.tokens_per_frame
        in_frames = layout.frames * per_frame
        frame_pos = None if pos is None else pos[:, :in_frames].reshape(frames, per_frame, pos.shape[-1])
        out = super().forward(x[:, :in_frames].reshape(frames, per_frame, x.shape[-1]), **{adapter.pos_name: frame_pos})
        out = out.reshape(layout.batch, in_frames, x.shape[-1])
        return torch.cat([out, x[:, in_frames:]], dim=1) if layout.extra else out


class PatchedAttention:
    """The attention's own q/k/v and output projection around a replaced softmax."""

    _avggt_label = ""

    def _avggt_begin(self, x, args: tuple, kwargs: dict) -> tuple[Call, Any]:
        call = current_call(self)
        where = lambda: f"{layer_name(self)}, patched as {self._avggt_label},"  # noqa: E731
        pos = call.state.adapter.bind(where, "attention", args, kwargs)
        if self.training and getattr(getattr(self, "attn_drop", None), "p", 0.0) > 0:
            raise ValueError(f"avggt: {where()} runs in training mode with attention dropout, which it does not implement; call model.eval()")
        _check_tokens(self, x, call.layout)
        return call, pos

    def _avggt_streamed_split(self, call: Call) -> Selection | None:
        """The split by which q / k / v computed in pieces hand k over as a stream; none: k whole."""
        return None

    def _avggt_project(self, out: torch.Tensor) -> torch.Tensor:
        B, H, rows, D = out.shape
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, rows, H * D)))

    def forward(self, x, *args, **kwargs):
        call, pos = self._avggt_begin(x, args, kwargs)
        q, k, v = attention_qkv(call.state, self, x, pos, dtype=self._avggt_dtype(x))  # in token chunks in the chunked memory modes
        ((_, out),) = self._avggt_pieces(call, q, k, v, x.shape[1])
        return self._avggt_project(out)

    def _avggt_residual(self, x, norm: nn.Module, layer_scale: nn.Module, *args, out: torch.Tensor | None = None, **kwargs):
        """``x + layer_scale(self(norm(x)))``, a block's attention half, in pieces (the chunked
        memory modes): the norm and q / k / v a chunk of tokens at a time, the softmax,
        projection and residual add a chunk of queries at a time, written into ``out``
        where it is given and of the result's dtype (and returned)."""
        call, pos = self._avggt_begin(x, args, kwargs)
        q, k, v = attention_qkv(call.state, self, x, pos, norm=norm, dtype=self._avggt_dtype(x), selection=self._avggt_streamed_split(call))
        h = None
        for rows, piece in self._avggt_pieces(call, q, k, v, query_rows(call.state, x.shape[1], x.shape[0])):
            update = layer_scale(self._avggt_project(piece))
            if h is None:
                dtype, shape = torch.promote_types(x.dtype, update.dtype), (*x.shape[:2], *update.shape[2:])
                if out is not None and out.dtype == dtype and out.shape == shape:
                    h = out
                elif rows.stop is None or rows.stop - rows.start == x.shape[1]:
                    return x + update
                else:
                    h = update.new_empty(shape, dtype=dtype)
            if torch.compiler.is_compiling():  # Dynamo takes no out= into a view; Inductor fuses the add and the copy
                h[:, rows] = x[:, rows] + update
            else:  # the residual add written in place, not a piece copied in
                torch.add(x[:, rows], update, out=h[:, rows])
        return h


class SubsampledAttention(PatchedAttention):
    """SGA: the subsampled softmax of :func:`avggt.kernels.subsampled_attention`."""

    _avggt_label = "subsampled global attention (SGA)"

    def _avggt_dtype(self, x: torch.Tensor) -> torch.dtype | None:
        return attention_dtype(x.device)  # the kernel casts to it: storing q / k / v in it saves the copies

    def _avggt_streamed_split(self, call: Call) -> Selection | None:
        """The kept / dropped split by which q / k / v computed in pieces hand k over as a
        stream (the keys of every token never held); none for a data-dependent rule, which
        rearranges the tokens first."""
        return None if is_data_rule(call.state.config.selection) else call.selection

    def _avggt_pieces(self, call: Call, q, k, v, chunk: int):
        cfg = call.state.config
        options = dict(
            diagonal=cfg.diagonal, mean=cfg.mean, mean_weight=cfg.mean_weight, scale=self.scale, backend=cfg.backend,
            combine=None if call.shard is None else call.shard.combine_keys,
        )
        if is_data_rule(cfg.selection):  # tokens rearranged: the output is put back in order whole
            q, k, v, restore = prepare_tokens(cfg.selection, q, k, v, call.layout, cfg.strides, call.state.whole_frames)
            yield slice(None), restore(subsampled_attention(q, k, v, call.selection.kept, call.selection.dropped, **options))
            return
        yield from subsampled_attention_chunks(q, k, v, call.selection.kept, call.selection.dropped, chunk=chunk, **options)


class MeanAttention(PatchedAttention):
    """G2M: every query attends to one key, the sequence's mean, so it receives the mean value."""

    _avggt_label = "mean attention (G2M)"

    def _avggt_dtype(self, x: torch.Tensor) -> None:
        return None

    def _avggt_pieces(self, call: Call, q, k, v, chunk: int):
        mean = v.mean(dim=2, keepdim=True) if call.shard is None else call.shard.sequence_mean(v)
        for rows in row_chunks(v.shape[2], chunk):
            yield rows, mean.expand(-1, -1, rows.stop - rows.start, -1)


@dataclass(frozen=True)
class GlobalLayers:
    """What a family's global layers become once patched: the converted block (G2F), the
    subsampled attention (SGA) and the mean attention (G2M); ``refusal(config)`` says why a
    setting cannot run on them (``None`` if it can), before anything is patched."""

    frame: type
    subsampled: type
    mean: type
    refusal: Any = lambda config: None


OFFLINE_LAYERS = GlobalLayers(FrameBlock, SubsampledAttention, MeanAttention)
