"""Memory modes: where a forward keeps what it holds, and in what pieces it computes it.

One name per mode, the same in :func:`avggt.patch_model` (``memory=``), the config files,
:func:`avggt.inference.predict` and the planner (:data:`MEMORY_MODES`, re-exported as
``avggt.planning.MEMORY_MODES``, maps each name to whether its outputs are exact):

- ``"all"``: upstream's forward, every trunk output kept (exact);
- ``"heads"``: only the trunk outputs the heads read are kept (VGGT; the other families
  keep only those anyway) (exact);
- ``"chunked"``: ``"heads"``, plus the per-token work of every trunk block (frame layout:
  the whole block a chunk of frames at a time; global layout: the MLP half a chunk of
  tokens at a time, added in place, and a patched attention's q / k / v, of k only what
  the kernel reads where any key is dropped: :func:`attention_qkv`), each block
  writing over its input where the trunk's loop runs here (:mod:`avggt.trunk`: VGGT, pi3,
  VGGT-Omega), and the per-frame modules (VGGT's and VGGT-Omega's aggregator entry and DPT
  heads, pi3's encoder, and pi3's forward after the trunk: its point / confidence / camera
  decoders and heads; DA3's normalisation of its kept outputs, in place) a chunk of frames
  at a time; where a model reads its images so (:func:`takes_host_images`),
  :func:`avggt.inference.predict` leaves them in host memory and each chunk is moved to
  the device as it is read. Exact: the same operations on the same rows; matrix products
  over fewer rows may sum in another order, so outputs agree to float rounding (measured:
  0 on the float64 stand-ins; 9.5e-7 / 3.0e-7 of the output scale on upstream VGGT / pi3
  in float32, and 8.3e-7 for both with 6 frames, where a global layer takes its keys as a
  stream; 6.6e-7 / 8.7e-7 on upstream VGGT-Omega / DA3 with 5 frames);
- ``"offload"``: ``"chunked"``, with what the heads read moved to (pinned) host memory as it
  is produced, on a side stream on CUDA, and streamed back a chunk of frames at a time
  (exact: copies only; on a CPU model the copies stay in the one memory);
- ``"bf16"``: ``"chunked"``, with what the heads read stored in bfloat16 and widened back a
  chunk at a time. Lossy: the heads' outputs move by about 2e-3 of their scale (relative
  max; stand-ins with raised layer scales, float64; upstream VGGT 1.9e-3, pi3 2.3e-3 and
  VGGT-Omega 3.2e-3 with random weights, float32: README, "Memory: how many frames fit").

The storing modes need a family whose heads read the kept outputs a chunk at a time
(VGGT, pi3, VGGT-Omega); DA3 and MapAnything take ``"all"`` / ``"heads"`` / ``"chunked"``.

The chunked modes are pieces swapped into the model by class (as the AVGGT layers are), so
parameters and ``state_dict`` keys never change and unpatching restores the model. What a
family's heads read and which modules run per frame is the family's :class:`MemoryPlan`.
Everything here runs on meta and fake tensors (no data-dependent branch, no pinning then),
so the planner can trace it.
"""

from __future__ import annotations

import contextlib
import inspect
from typing import TYPE_CHECKING, Any, Iterator

import torch
from torch import nn
from torch._subclasses.fake_tensor import is_fake
from torch.utils._pytree import tree_flatten, tree_unflatten

from .context import STATE

if TYPE_CHECKING:
    from .kernels import KeyStream
    from .selection import Selection

MEMORY_MODES: dict[str, bool] = {"all": True, "heads": True, "chunked": True, "offload": True, "bf16": False}
CHUNKED_MODES = ("chunked", "offload", "bf16")
STORING_MODES = ("offload", "bf16")  # what the heads read is kept elsewhere or narrower


def check_memory(value: Any) -> None:
    """Raise a clear error unless ``value`` is one of :data:`MEMORY_MODES`."""
    if value not in MEMORY_MODES:
        accepted = ", ".join(f"{k!r} ({'exact' if v else 'lossy'})" for k, v in MEMORY_MODES.items())
        raise ValueError(f"memory must be one of {accepted}; got {value!r}")


# --- where what the heads read is kept ------------------------------------------------------

_SIDE_STREAMS: dict[torch.device, Any] = {}


def _side_stream(device: torch.device) -> Any:
    if device not in _SIDE_STREAMS:
        _SIDE_STREAMS[device] = torch.cuda.Stream(device)
    return _SIDE_STREAMS[device]


def _is_real_accelerator(t: torch.Tensor) -> bool:
    return t.device.type == "cuda" and not is_fake(t)


def stored_like(t: torch.Tensor, shape: tuple[int, ...], memory: str) -> torch.Tensor:
    """An empty tensor of ``shape`` where ``memory`` keeps head inputs made like ``t``:
    bfloat16 for ``"bf16"``, pinned host memory for ``"offload"`` (host memory unpinned for
    fake tensors; the device itself on meta, where nothing can move), else like ``t``."""
    if memory == "bf16" and t.is_floating_point():
        return t.new_empty(shape, dtype=torch.bfloat16)
    if memory == "offload" and t.device.type not in ("cpu", "meta"):
        return torch.empty(shape, dtype=t.dtype, device="cpu", pin_memory=_is_real_accelerator(t))
    return t.new_empty(shape)


def store_into(target: torch.Tensor, source: torch.Tensor) -> None:
    """``target.copy_(source)``; a device-to-host copy runs on a side stream, so the next
    layers compute while it moves (``source`` is kept alive for that stream)."""
    if target.device.type == "cpu" and _is_real_accelerator(source):
        stream = _side_stream(source.device)
        stream.wait_stream(torch.cuda.current_stream(source.device))
        with torch.cuda.stream(stream):
            target.copy_(source, non_blocking=True)
        source.record_stream(stream)
    else:
        target.copy_(source)


def stored_done(device: torch.device) -> None:
    """Make the current CUDA stream wait for the host copies made on ``device``'s side stream."""
    if device.type == "cuda" and device in _SIDE_STREAMS:
        torch.cuda.current_stream(device).wait_stream(_SIDE_STREAMS[device])


def restore(t: torch.Tensor | None, like: nn.Module) -> torch.Tensor | None:
    """A stored piece back on the device and in the dtype of the module ``like`` that reads it."""
    if t is None:
        return None
    param = next(like.parameters(), None)
    if param is None:
        return t
    dtype = param.dtype if t.is_floating_point() else t.dtype
    return t.to(device=param.device, dtype=dtype, non_blocking=True)


def model_device(model: nn.Module, default: torch.device | None = None) -> torch.device | None:
    """The device of ``model``'s first parameter (or buffer); ``default`` without either."""
    t = next(model.parameters(), None)
    if t is None:
        t = next(model.buffers(), None)
    return default if t is None else t.device


def frames_to_device(frames: torch.Tensor, like: nn.Module) -> torch.Tensor:
    """A chunk of input frames on the device of the module ``like`` that reads them: a copy
    where they are in host memory (asynchronous where that memory is pinned)."""
    device = model_device(like, frames.device)
    return frames.to(device, non_blocking=True)


def takes_host_images(model: nn.Module) -> bool:
    """Whether ``model``, as patched, reads its input images a chunk of frames at a time and
    moves each chunk to its device itself, so that a caller may leave them in host memory:
    in the chunked modes, where the family's :class:`MemoryPlan` reads them so and the patch
    covers the whole model (its heads, too, are given the images)."""
    state = next((s for m in model.modules() if (s := getattr(m, "_avggt_state", None)) is not None), None)
    if state is None or state.adapter.model is not model:
        return False
    return memory_plan(state.adapter).frames_from_host(state.config.memory)


# --- chunked pieces (class-swapped in, like the AVGGT layers) -------------------------------


def _config(module: nn.Module):
    return module._avggt_state.config


def _runs_plain(module: nn.Module) -> bool:
    return module.training or torch.is_grad_enabled()


def row_chunks(rows: int, size: int) -> Iterator[slice]:
    """Consecutive slices of at most ``size`` (at least 1) of ``range(rows)``."""
    for start in range(0, rows, max(1, size)):
        yield slice(start, min(start + size, rows))


class Pieces:
    """The outputs of a module run on pieces of its rows along ``dim``, written into one
    preallocated result as they come (tensor leaves with as many rows as the piece), so
    the pieces and the whole are never alive together; other leaves come from the first.
    ``into``, where given, is the result when the output is one tensor of its shape and dtype."""

    def __init__(self, rows: int, dim: int, into: torch.Tensor | None = None) -> None:
        self.rows, self.dim, self.into = rows, dim, into
        self.leaves: list[Any] | None = None

    def _spans(self, leaf: Any, size: int) -> bool:
        return isinstance(leaf, torch.Tensor) and leaf.ndim > self.dim and leaf.shape[self.dim] == size

    def _whole(self, leaf: torch.Tensor) -> tuple[int, ...]:
        return (*leaf.shape[: self.dim], self.rows, *leaf.shape[self.dim + 1 :])

    def _allocate(self, leaves: list[Any], size: int) -> list[Any]:
        into = self.into
        if into is not None and len(leaves) == 1 and self._spans(leaves[0], size):
            if leaves[0].dtype == into.dtype and self._whole(leaves[0]) == tuple(into.shape):
                return [into]
        if size == self.rows:
            return leaves
        return [leaf.new_empty(self._whole(leaf)) if self._spans(leaf, size) else leaf for leaf in leaves]

    def add(self, rows: slice, piece: Any) -> None:
        leaves, self.spec = tree_flatten(piece)
        size = rows.stop - rows.start
        if self.leaves is None:
            self.leaves = self._allocate(leaves, size)
        for target, leaf in zip(self.leaves, leaves):
            if target is not leaf and self._spans(target, self.rows):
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


@contextlib.contextmanager
def output_into(block: nn.Module, into: torch.Tensor | None) -> Iterator[None]:
    """While the block runs, offer it ``into`` for its output (a :class:`ChunkedBlock`
    writes there when the shape and dtype match, and returns ``into`` itself; any other
    block ignores it). ``None`` offers nothing."""
    if into is None:
        yield
        return
    previous, STATE.block_output = STATE.block_output, (block, into)
    try:
        yield
    finally:
        STATE.block_output = previous


@contextlib.contextmanager
def disposable(owner: nn.Module, t: torch.Tensor) -> Iterator[None]:
    """While the block runs, ``t``, which ``owner``'s own forward made as its trunk's input
    and holds nowhere else, may be freed by the trunk once it has read it (:func:`dispose`):
    the arguments of the calls in between would otherwise keep it alive to the end."""
    previous, STATE.disposable = STATE.disposable, (owner, t)
    try:
        yield
    finally:
        STATE.disposable = previous


def dispose(owner: nn.Module, t: Any, kept: torch.Tensor) -> None:
    """Free ``t``'s memory if ``owner`` made it :func:`disposable` and ``kept``, which the
    trunk goes on with, is not a view of it (the tensor becomes empty)."""
    offer = STATE.disposable
    if offer is None or offer[0] is not owner or offer[1] is not t or torch.is_grad_enabled():
        return
    if t.untyped_storage() is not kept.untyped_storage():
        t.set_()


def offered(block: Any, like: torch.Tensor) -> torch.Tensor | None:
    """The tensor :func:`output_into` offers ``block`` for an output shaped like ``like``; ``None`` if none."""
    offer = STATE.block_output
    if offer is None or offer[0] is not block or offer[1].shape != like.shape:
        return None
    return offer[1]


class ChunkedBlock:
    """A trunk block computed in pieces, exactly. On the frame layout (``[B*S, P, C]``) the
    block's own forward runs on a chunk of frames at a time; on the global layout
    (``[B, S*P, C]``) the attention half, ``x + ls1(attn(norm1(x)))``, mixes tokens: a
    patched attention computes it with its q / k / v a chunk of tokens at a time and its
    output path a chunk of queries at a time (any other attention runs whole); then the MLP
    half, ``x + ls2(mlp(norm2(x)))``, a chunk of tokens at a time, added in place."""

    _avggt_per_frame = False  # a block of the trunk's per-frame layers: its positions pass to its own forward as they are

    def forward(self, x, *args, **kwargs):
        call = STATE.call
        if _runs_plain(self) or call is None or call.state is not self._avggt_state:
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


def _chunking(state) -> bool:
    """Whether a patched attention of the patch ``state`` computes in pieces: in the chunked
    modes, without gradients."""
    return state.config.memory in CHUNKED_MODES and not torch.is_grad_enabled()


def attention_qkv(
    state,
    attn: nn.Module,
    x: torch.Tensor,
    pos: torch.Tensor | None,
    norm: nn.Module | None = None,
    dtype: torch.dtype | None = None,
    selection: Selection | None = None,
) -> tuple[torch.Tensor | KeyStream, ...]:
    """``state.adapter.attention_qkv`` of a patched attention on ``norm(x)`` (``x`` when
    ``norm`` is ``None``); in the chunked modes computed a chunk of ``chunk_tokens`` tokens
    at a time into the full ``q, k, v``, stored in ``dtype`` (the dtype the attention casts
    them to; their own by default). The norm, the projection, q/k norms and RoPE act on each
    token alone, so this is exact, and it leaves out their full-sequence transients (the
    norm's output, the ``3C``-wide projection, the q/k norms' and RoPE's outputs).

    Given the subsampled attention's ``selection`` (kept indices, dropped mask), ``k`` comes
    back as a :class:`~avggt.kernels.KeyStream` instead, so the keys of every token are
    never held: each chunk's keys give up their kept rows, the dropped sums and the own-key
    dots, then go (k whole would hold those kept rows twice: the kernel gathers them). With
    nothing dropped k comes back as a tensor: the kept keys are all of it."""
    cfg = state.config
    B, N = x.shape[:2]
    if not _chunking(state) or B * N <= cfg.chunk_tokens:
        parts = state.adapter.attention_qkv(attn, x if norm is None else norm(x), pos)
        return parts if dtype is None else tuple(t.to(dtype) for t in parts)

    from .kernels import KeyStream  # avggt.kernels imports avggt.config, which imports this module

    step = max(1, cfg.chunk_tokens // B)
    stream = None
    if selection is not None and selection.num_dropped > 0:
        stream = KeyStream(selection.kept.numel(), selection.dropped, sums=cfg.mean, own=cfg.diagonal)
        kept_in_chunks = selection.kept_in_chunks(step)
    out = None
    for i, rows in enumerate(row_chunks(N, step)):
        part_x = x[:, rows] if norm is None else norm(x[:, rows])
        parts = state.adapter.attention_qkv(attn, part_x, None if pos is None else pos[:, rows])
        q, k, v = (t if dtype is None else t.to(dtype) for t in parts)
        if stream is not None:
            stream.add(rows, kept_in_chunks[i], q, k, v)
        held = [q, k, v] if stream is None else [q, v]
        if out is None:
            out = [t.new_empty((*t.shape[:2], N, *t.shape[3:])) for t in held]
        for target, part in zip(out, held):
            target[:, :, rows].copy_(part)
    return tuple(out) if stream is None else (out[0], stream, out[1])


def query_rows(state, tokens: int, batch: int) -> int:
    """How many queries a patched attention's output path (softmax, projection, residual
    add) handles at once: all of them outside the chunked modes, else ``chunk_tokens``."""
    return max(1, state.config.chunk_tokens // batch) if _chunking(state) else tokens


class FrameChunked:
    """A per-frame module (an image encoder, a per-frame head decoder) run on a chunk of
    ``chunk_frames`` frames (rows of its first argument) at a time."""

    _avggt_reads_stored = False

    def forward(self, x, *args, **kwargs):
        if _runs_plain(self):
            return super().forward(x, *args, **kwargs)
        cfg = _config(self)
        run = super().forward
        if self._avggt_reads_stored and cfg.memory in STORING_MODES:
            plain = run
            run = lambda t, *a, **k: plain(restore(t, self), *a, **k)  # noqa: E731
        return run_in_row_chunks(run, x, cfg.chunk_frames, args, kwargs)


class FrameChunkedReader(FrameChunked):
    """:class:`FrameChunked` for a module that reads a stored trunk output (pi3's head
    decoders): in the storing modes each chunk is brought back to the device and widened to
    the module's dtype first."""

    _avggt_reads_stored = True


class FrameChunkedDenseHead:
    """A dense (DPT) head ``forward(tokens_list, images, ..., frames_chunk_size=...)`` (VGGT's,
    VGGT-Omega's) run on a chunk of frames at a time, each reading only its frames of the
    stored trunk outputs (brought back to the device, in the head's dtype, in the storing
    modes). A caller's ``frames_chunk_size`` is honoured; ``chunk_frames`` otherwise, passed
    on as it, so that upstream's default of 8 does not split a chunk further."""

    def forward(self, tokens_list, *args, **kwargs):
        if _runs_plain(self):
            return super().forward(tokens_list, *args, **kwargs)
        images = args[0] if args else kwargs.pop("images")
        size = kwargs.pop("frames_chunk_size", None) or _config(self).chunk_frames
        frames = images.shape[1]
        out = Pieces(frames, 1)
        for rows in row_chunks(frames, size):
            part = [None if t is None else restore(t[:, rows], self) for t in tokens_list]
            out.add(rows, super().forward(part, images[:, rows], *args[1:], frames_chunk_size=size, **kwargs))
        return out.result()


class StoredSpecialsHead:
    """A head that reads only the special tokens of the last trunk output (VGGT's camera
    head; VGGT-Omega's camera and text-alignment heads) in the storing modes: those tokens
    brought back to the device and widened to its dtype."""

    def forward(self, tokens_list, *args, **kwargs):
        if _runs_plain(self) or tokens_list[-1] is None:
            return super().forward(tokens_list, *args, **kwargs)
        specials = self._avggt_state.adapter.specials()
        last = restore(tokens_list[-1][:, :, :specials], self)
        return super().forward([None] * (len(tokens_list) - 1) + [last], *args, **kwargs)


OMEGA_SPECIALS = "camera_and_register_tokens"


class StoredSpecialsOutput:
    """VGGT-Omega's forward in the storing modes: it returns the camera and register tokens
    of the last trunk output (``camera_and_register_tokens``), read where the mode keeps
    that output; they come back on the device, in the aggregator's dtype."""

    def forward(self, *args, **kwargs):
        out = super().forward(*args, **kwargs)
        if not _runs_plain(self) and isinstance(out.get(OMEGA_SPECIALS), torch.Tensor):
            out[OMEGA_SPECIALS] = restore(out[OMEGA_SPECIALS], self.aggregator)
        return out


# --- what each family holds where ---------------------------------------------------------


def heads_outside(model: nn.Module, trunk: nn.Module, has) -> list[nn.Module]:
    """The modules of ``model`` outside ``trunk`` for which ``has(module)`` holds (its heads of a kind)."""
    inside = {id(m) for m in trunk.modules()}
    return [m for m in model.modules() if id(m) not in inside and has(m)]


def reads_layers(module: nn.Module) -> bool:
    """A dense (DPT) head: it names the trunk layers it reads (``intermediate_layer_idx``)."""
    return hasattr(module, "intermediate_layer_idx")


def block_swaps(adapter, blocks) -> list[tuple[nn.Module, type]]:
    """Each of the trunk's ``blocks`` swapped for pieces: :class:`ChunkedBlock` where the
    family's adapter names it a global block, :class:`ChunkedFrameBlock` otherwise."""
    global_blocks = {id(b) for b in adapter.global_blocks()}
    return [(b, ChunkedBlock if id(b) in global_blocks else ChunkedFrameBlock) for b in blocks]


class MemoryPlan:
    """A family's facts for the memory modes: its trunk blocks, the modules that run per
    frame, and the heads that read stored trunk outputs. ``swaps`` lists the class swaps a
    mode needs (empty for ``"all"`` / ``"heads"``, which the family's adapter runs)."""

    modes: tuple[str, ...] = ("all", "heads")
    why_not: str = "its trunk blocks and heads are not mapped for chunking yet"

    def __init__(self, adapter) -> None:
        self.adapter = adapter

    def check(self, memory: str) -> None:
        check_memory(memory)
        if memory not in self.modes:
            raise ValueError(
                f"memory={memory!r} is not supported for family {self.adapter.family_of()!r} "
                f"({type(self.adapter.model).__name__}): {self.why_not}; supported: {', '.join(map(repr, self.modes))}"
            )

    def swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        self.check(memory)
        if memory not in CHUNKED_MODES:
            return []
        return self.chunked_swaps(memory)

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        raise NotImplementedError

    def frames_from_host(self, memory: str) -> bool:
        """Whether under ``memory`` the model reads its input images a chunk of frames at a
        time, each moved to the device as it is read (:func:`frames_to_device`)."""
        return False


class VGGTMemory(MemoryPlan):
    """VGGT: frame and global blocks, upstream's aggregator entry (normalisation, patch
    embedding, special tokens) per chunk of frames, each moved to the device as it is read
    (:meth:`avggt.adapters.vggt.VGGTAdapter.run_entry`), the DPT heads
    (``intermediate_layer_idx``) per chunk of frames, the camera head on the specials of
    the last output."""

    modes = tuple(MEMORY_MODES)

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        agg = self.adapter.entry()
        swaps = block_swaps(self.adapter, [*agg.frame_blocks, *agg.global_blocks])
        swaps += [(h, FrameChunkedDenseHead) for h in heads_outside(self.adapter.model, agg, reads_layers)]
        camera = getattr(self.adapter.model, "camera_head", None)
        if memory in STORING_MODES and isinstance(camera, nn.Module):
            swaps.append((camera, StoredSpecialsHead))
        return swaps


class VGGTOmegaMemory(MemoryPlan):
    """VGGT-Omega: frame blocks and global inter-frame blocks ("register" ones run on a few
    special tokens a frame), upstream's aggregator entry (normalisation, its DINOv3 patch
    embedding, special tokens) per chunk of frames, each moved to the device as it is read,
    and its block loop run by avggt
    (:meth:`avggt.adapters.vggt_omega.VGGTOmegaAdapter.run_entry`); the dense heads per
    chunk of frames; the camera and text-alignment heads, and the forward's own output of
    them, on the specials of the last output."""

    modes = tuple(MEMORY_MODES)

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        model, agg = self.adapter.model, self.adapter.entry()
        swaps = block_swaps(self.adapter, [*agg.frame_blocks, *self.adapter.global_blocks()])  # "register" layers stay
        swaps += [(h, FrameChunkedDenseHead) for h in heads_outside(model, agg, reads_layers)]
        if memory in STORING_MODES:
            readers = [getattr(model, name, None) for name in ("camera_head", "text_alignment_head")]
            swaps += [(h, StoredSpecialsHead) for h in readers if isinstance(h, nn.Module)]
            if model is not agg:
                swaps.append((model, StoredSpecialsOutput))
        return swaps


class DA3Features:
    """Depth Anything 3's backbone ``get_intermediate_layers`` in the chunked modes. Upstream's
    normalises each kept trunk output into a new tensor while the camera tokens it returns,
    views of the outputs before the norm, keep those alive: every kept output twice, through
    the heads. Here the camera tokens are copied out (one token a frame) and each output is
    normalised where it lies (its global half, where it holds both), a chunk of frames at a
    time: the same operations on the same rows."""

    def get_intermediate_layers(self, x, n=1, export_feat_layers=(), **kwargs):
        if _runs_plain(self):
            return super().get_intermediate_layers(x, n, export_feat_layers=export_feat_layers, **kwargs)
        outputs, extra = self._get_intermediate_layers_not_chunked(x, n, export_feat_layers=export_feat_layers, **kwargs)
        C, start = self.embed_dim, 1 + self.num_register_tokens
        feats = []
        for camera, out in outputs:
            if out.shape[-1] not in (C, 2 * C):
                raise ValueError(f"avggt: a kept backbone output is {out.shape[-1]} wide; expected {C} or {2 * C}")
            camera, normed = camera.clone(), out[..., -C:]
            for rows in row_chunks(out.shape[1], _config(self).chunk_frames):
                normed[:, rows] = self.norm(normed[:, rows])
            feats.append((out[:, :, start:], camera))
        return tuple(feats), [self.norm(t)[:, :, start:] for t in extra]


class ChunkSizedHead:
    """A per-frame head that takes its frame chunk as ``chunk_size`` (DA3's DualDPT, 8 by
    default): in the chunked modes ``chunk_frames``, unless the caller gives one."""

    def forward(self, *args, **kwargs):
        if not _runs_plain(self) and "chunk_size" not in inspect.signature(super().forward).bind_partial(*args, **kwargs).arguments:
            kwargs["chunk_size"] = _config(self).chunk_frames
        return super().forward(*args, **kwargs)


class DA3Memory(MemoryPlan):
    """Depth Anything 3: every backbone block (per frame, or global from ``alt_start`` on, odd
    ones) in pieces, its block loop run by avggt
    (:meth:`avggt.adapters.da3.DA3Adapter.run_entry`), the kept outputs normalised in place
    (:class:`DA3Features`); its DPT heads ``chunk_frames`` frames at a time (:class:`ChunkSizedHead`)."""

    modes = ("all", "heads", "chunked")
    why_not = ("DA3's DPT head and camera decoder read the kept backbone outputs of every frame as upstream's "
               "forward hands them over (not built: heads that read them back a chunk at a time)")

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        vit = self.adapter.entry()
        heads = heads_outside(self.adapter.model, vit, lambda m: "chunk_size" in inspect.signature(type(m).forward).parameters)
        return block_swaps(self.adapter, vit.blocks) + [(vit, DA3Features)] + [(h, ChunkSizedHead) for h in heads]


class MapAnythingMemory(MemoryPlan):
    """MapAnything: its trunk's blocks (even ones global, odd ones per view) in pieces;
    upstream's loop runs them and makes the outputs its heads read."""

    modes = ("all", "heads", "chunked")
    why_not = ("MapAnything's trunk loop (UniCeption's) normalises the outputs its heads read into per-view "
               "tensors as it makes them, on the device in its dtype (not built: a loop run by avggt)")

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        return block_swaps(self.adapter, self.adapter.entry().self_attention_blocks)


PI3_DECODERS = ("point_decoder", "conf_decoder", "camera_decoder")
PI3_HEADS = ("point_head", "conf_head", "camera_head")


def _widened(t: torch.Tensor) -> torch.Tensor:
    """A half-precision head input in float32, as pi3's forward widens them (``.float()``)."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


class Pi3FramesForward:
    """pi3's forward in the chunked modes. Upstream's runs each of its point / confidence /
    camera decoders on every frame before any head and holds all three outputs, widened to
    float32, at once: about twice the trunk output again. Here the encoder runs a chunk of
    ``chunk_frames`` frames at a time (each chunk of images moved to the device and
    normalised as it is read, so the images may stay in host memory), then the
    trunk, then, a chunk of frames at a time, the three decoders, the heads (with CUDA
    autocast off, in float32, as upstream's) and the world points, written into the
    outputs as they come: the same operations on the same rows."""

    def _avggt_encoded(self, frames: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """The encoder's patch tokens, and whether they are this forward's own buffer (in
        pieces) rather than the encoder's output itself (one piece), which a hook may hold."""
        encoded = Pieces(frames.shape[0], 0)
        for rows in row_chunks(frames.shape[0], _config(self).chunk_frames):
            out = self.encoder((frames_to_device(frames[rows], self) - self.image_mean) / self.image_std, is_training=True)
            piece = out["x_norm_patchtokens"] if isinstance(out, dict) else out
            encoded.add(rows, piece)
        result = encoded.result()
        return result, result is not piece

    def _avggt_heads(self, hidden: torch.Tensor, pos: torch.Tensor, H: int, W: int) -> dict[str, torch.Tensor]:
        start, p = self.patch_start_idx, self.patch_size
        out = Pieces(hidden.shape[0], 0)
        for rows in row_chunks(hidden.shape[0], _config(self).chunk_frames):
            point, conf, camera = (d(hidden[rows], xpos=pos[rows])[:, start:] for d in (self.point_decoder, self.conf_decoder, self.camera_decoder))
            with torch.amp.autocast("cuda", enabled=False):
                xy, z = self.point_head([_widened(point)], (H, W)).split([2, 1], dim=-1)
                z = torch.exp(z)
                local_points = torch.cat([xy * z, z], dim=-1)
                conf = self.conf_head([_widened(conf)], (H, W))
                poses = self.camera_head(_widened(camera), H // p, W // p).reshape(-1, 4, 4)
                points = torch.einsum("nij,nhwj->nhwi", poses, torch.cat([local_points, torch.ones_like(z)], dim=-1))[..., :3]
            out.add(rows, dict(points=points, local_points=local_points, conf=conf, camera_poses=poses))
        return out.result()

    def forward(self, imgs):
        if _runs_plain(self):
            return super().forward(imgs)
        B, N, _, H, W = imgs.shape
        encoded, own = self._avggt_encoded(imgs.reshape(B * N, *imgs.shape[2:]))
        with disposable(self, encoded) if own else contextlib.nullcontext():  # the trunk frees its own buffer once read
            hidden, pos = self.decode(encoded, N, H, W)
        return {k: v.reshape(B, N, *v.shape[1:]) for k, v in self._avggt_heads(hidden, pos, H, W).items()}


class Pi3Memory(MemoryPlan):
    """pi3 / Pi3X: the decoder blocks, the encoder per chunk of frames, the point /
    confidence / camera decoders, which read the trunk output, per chunk of frames, and the
    camera head (per-token residual MLPs on every frame's tokens, then a pose a frame) per
    chunk of frames."""

    modes = tuple(MEMORY_MODES)

    def decoders(self) -> list[nn.Module]:
        return [d for name in PI3_DECODERS if isinstance(d := getattr(self.adapter.model, name, None), nn.Module)]

    def check(self, memory: str) -> None:
        super().check(memory)
        if memory in STORING_MODES and not self.decoders():
            raise ValueError(
                f"memory={memory!r} needs pi3's point / confidence / camera decoders to read the stored trunk "
                f"output a chunk at a time, and this {type(self.adapter.model).__name__} has none; use 'chunked'"
            )

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        model = self.adapter.model
        swaps = block_swaps(self.adapter, model.decoder)
        swaps.append((model.encoder, FrameChunked))
        swaps += [(d, FrameChunkedReader) for d in self.decoders()]
        if isinstance(camera := getattr(model, "camera_head", None), nn.Module):
            swaps.append((camera, FrameChunked))
        return swaps + self.forward_swaps()

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES and bool(self.forward_swaps())

    def forward_swaps(self) -> list[tuple[nn.Module, type]]:
        """pi3's forward a chunk of frames at a time after the trunk (:class:`Pi3FramesForward`),
        where the model has all three decoders and heads (else upstream's forward runs)."""
        model = self.adapter.model
        parts = [getattr(model, name, None) for name in (*PI3_DECODERS, *PI3_HEADS)]
        return [(model, Pi3FramesForward)] if all(isinstance(m, nn.Module) for m in parts) else []


class Pi3XMemory(Pi3Memory):
    """Pi3X: as pi3, but its metric decoder reads the trunk output of every frame at once,
    so that output stays on the device in its own dtype (no ``"offload"`` / ``"bf16"``)."""

    modes = ("all", "heads", "chunked")
    why_not = "Pi3X's metric decoder reads the trunk output of all frames at once, so it cannot be stored elsewhere and streamed back per chunk"

    def forward_swaps(self) -> list[tuple[nn.Module, type]]:
        """None: Pi3X's forward (its conditions and metric decoder) runs as upstream's."""
        return []


PLANS: dict[str, type[MemoryPlan]] = {
    "vggt": VGGTMemory, "pi3": Pi3Memory, "pi3x": Pi3XMemory, "vggt_omega": VGGTOmegaMemory, "da3": DA3Memory,
    "mapanything": MapAnythingMemory,
}


def memory_plan(adapter) -> MemoryPlan:
    """The memory plan of ``adapter``'s family (only ``"all"`` / ``"heads"`` for a family without one)."""
    return PLANS.get(adapter.family_of(), MemoryPlan)(adapter)


@contextlib.contextmanager
def memory_mode(model: nn.Module, memory: str) -> Iterator[nn.Module]:
    """Run ``model`` under ``memory`` for the duration of the block, then put back how it was
    patched (or unpatched): an unpatched model runs its original maths (``sigma=1,
    t_early=0``), a patched one keeps its settings."""
    from .patch import patch_config, patch_model, patched_model, unpatch_model

    check_memory(memory)
    target = patched_model(model) or model
    before = patch_config(model)
    if before is not None and before.memory == memory:
        yield model
        return
    settings = dict(config=before) if before is not None else dict(sigma=1, t_early=0)
    patch_model(target, memory=memory, **settings)
    try:
        yield model
    finally:
        unpatch_model(target)
        if before is not None:
            patch_model(target, config=before)
