"""The chunked pieces a memory mode swaps into a model by class (as the AVGGT layers are),
so parameters and ``state_dict`` keys never change and unpatching restores the model.

Each piece is a mixin over an upstream module class, reading the patch's settings from the
``_avggt_state`` the patch gives it. Under gradients or in training mode each runs its
upstream forward (:func:`avggt.memory.fallback.effective_memory`). A family's memory plan
says which of its modules get which piece.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from ..context import STATE
from ..modes import CHUNKED_MODES
from .chunks import Pieces, row_chunks, run_in_row_chunks
from .fallback import effective_memory
from .offers import offered
from .storage import Store, store_for


def chunking(module: nn.Module) -> str | None:
    """The chunked mode ``module``'s patch runs it in now; ``None`` when it runs as upstream's."""
    memory = effective_memory(module, module._avggt_state.config.memory)
    return memory if memory in CHUNKED_MODES else None


def module_store(module: nn.Module, memory: str) -> Store:
    """Where the heads' inputs of ``module``'s patched model are kept under ``memory``."""
    return store_for(module._avggt_state.adapter.model, memory)


def hooked(module: nn.Module) -> bool:
    """Whether ``module`` has forward hooks of its own, which expect to see it called once,
    on the whole layer's tensors."""
    return bool(module._forward_hooks or module._forward_pre_hooks)


class ChunkedBlock:
    """A trunk block computed in pieces, exactly. On the frame layout (``[B*S, P, C]``) the
    block's own forward runs on a chunk of frames at a time; on the global layout
    (``[B, S*P, C]``) the attention half, ``x + ls1(attn(norm1(x)))``, mixes tokens: a
    patched attention computes it with its q / k / v a chunk of tokens at a time and its
    output path a chunk of queries at a time (any other attention runs whole); then the MLP
    half, ``x + ls2(mlp(norm2(x)))``, a chunk of tokens at a time, added in place. A block
    whose attention has forward hooks runs whole, so they fire as upstream's do."""

    _avggt_per_frame = False  # a block of the trunk's per-frame layers: its positions pass to its own forward as they are

    def forward(self, x, *args, **kwargs):
        call = STATE.call
        if chunking(self) is None or call is None or call.state is not self._avggt_state or hooked(self.attn):
            return super().forward(x, *args, **kwargs)
        adapter = call.state.adapter
        cfg = call.state.config
        layout = call.layout
        per_frame = x.shape[0] == layout.batch * layout.frames and x.shape[0] > layout.batch
        where = lambda: f"trunk block ({type(self).__name__}), chunked for memory,"  # noqa: E731
        pos = adapter.bind(where, "frame block" if self._avggt_per_frame else "block", args, kwargs)
        into = offered(self, x)
        if per_frame:
            frames = max(1, cfg.chunk_tokens // x.shape[1])
            run = lambda t, p: super(ChunkedBlock, self).forward(t, **{adapter.pos_name: p})  # noqa: E731
            return run_in_row_chunks(run, x, frames, (pos,), into=into)
        residual = getattr(self.attn, "_avggt_residual", None)  # a patched attention computes it in pieces
        attention_pos = {adapter.attention_pos(): pos}
        if residual is not None:
            h = residual(x, self.norm1, self.ls1, out=into, **attention_pos)
        else:
            h = x + self.ls1(self.attn(self.norm1(x), **attention_pos))
        step = max(1, cfg.chunk_tokens // h.shape[0])
        for start in range(0, h.shape[1], step):
            part = h[:, start : start + step]
            part += self.ls2(self.mlp(self.norm2(part)))
        return h


class ChunkedFrameBlock(ChunkedBlock):
    """:class:`ChunkedBlock` for a block of the trunk's per-frame layers (with one frame its
    layout is the global one): whatever positions it takes go to its own forward."""

    _avggt_per_frame = True


class FrameChunked:
    """A per-frame module (an image encoder, a per-frame head decoder) run on a chunk of
    ``chunk_frames`` frames (rows of its first argument) at a time."""

    _avggt_reads_stored = False

    def forward(self, x, *args, **kwargs):
        memory = chunking(self)
        if memory is None:
            return super().forward(x, *args, **kwargs)
        run = super().forward
        if self._avggt_reads_stored:
            plain, store = run, module_store(self, memory)
            run = lambda t, *a, **k: plain(store.restore(t, self), *a, **k)  # noqa: E731
        return run_in_row_chunks(run, x, self._avggt_state.config.chunk_frames, args, kwargs)


class FrameChunkedReader(FrameChunked):
    """:class:`FrameChunked` for a module that reads a stored trunk output (pi3's head
    decoders): each chunk is read back from where the mode keeps it first."""

    _avggt_reads_stored = True


class FrameChunkedDenseHead:
    """A dense (DPT) head ``forward(tokens_list, images, ..., frames_chunk_size=...)`` (VGGT's,
    VGGT-Omega's) run on a chunk of frames at a time, each reading only its frames of the
    stored trunk outputs (read back from where the mode keeps them). A caller's
    ``frames_chunk_size`` is honoured; ``chunk_frames`` otherwise, passed on as it, so that
    upstream's default of 8 does not split a chunk further."""

    def forward(self, tokens_list, *args, **kwargs):
        memory = chunking(self)
        if memory is None:
            return super().forward(tokens_list, *args, **kwargs)
        store = module_store(self, memory)
        images = args[0] if args else kwargs.pop("images")
        size = kwargs.pop("frames_chunk_size", None) or self._avggt_state.config.chunk_frames
        frames = images.shape[1]
        out = Pieces(frames, 1)
        for rows in row_chunks(frames, size):
            part = [None if t is None else store.restore(t[:, rows], self) for t in tokens_list]
            out.add(rows, super().forward(part, images[:, rows], *args[1:], frames_chunk_size=size, **kwargs))
        return out.result()


class StoredSpecialsHead:
    """A head that reads only the special tokens of the last trunk output (VGGT's camera
    head; VGGT-Omega's camera and text-alignment heads) in the storing modes: those tokens
    read back from where the mode keeps them."""

    def forward(self, tokens_list, *args, **kwargs):
        memory = chunking(self)
        if memory is None or tokens_list[-1] is None:
            return super().forward(tokens_list, *args, **kwargs)
        specials = self._avggt_state.adapter.specials()
        last = module_store(self, memory).restore(tokens_list[-1][:, :, :specials], self)
        return super().forward([None] * (len(tokens_list) - 1) + [last], *args, **kwargs)


def heads_outside(model: nn.Module, trunk: nn.Module, has) -> list[nn.Module]:
    """The modules of ``model`` outside ``trunk`` for which ``has(module)`` holds (its heads of a kind)."""
    inside = {id(m) for m in trunk.modules()}
    return [m for m in model.modules() if id(m) not in inside and has(m)]


def reads_layers(module: nn.Module) -> bool:
    """A dense (DPT) head: it names the trunk layers it reads (``intermediate_layer_idx``)."""
    return hasattr(module, "intermediate_layer_idx")


def block_swaps(adapter: Any, blocks) -> list[tuple[nn.Module, type]]:
    """Each of the trunk's ``blocks`` swapped for pieces: :class:`ChunkedBlock` where the
    family's adapter names it a global block, :class:`ChunkedFrameBlock` otherwise."""
    global_blocks = {id(b) for b in adapter.global_blocks()}
    return [(b, ChunkedBlock if id(b) in global_blocks else ChunkedFrameBlock) for b in blocks]
