"""Frame-parallel inference: one scene split across the processes of a ``torch.distributed``
group (NCCL on CUDA, gloo on CPU), giving the outputs of one process.

Each process runs its contiguous shard of the frames. Frame attention, G2F layers, MLPs
and per-frame heads need nothing from the others. A subsampled (SGA) layer needs only the
kept keys / values of the other shards and the sums and counts of their dropped ones: each
process gathers those, joins them into one :class:`~avggt.kernels.KeySet` and runs the
ordinary kernel on its own queries. A dense global layer (``sigma=1``, which is how an
unpatched model runs here) gathers all keys and values, so even the original model runs
exactly. Every process makes the same collectives in the same order, each on tensors on
the process's device (NCCL takes no others): what is in host memory (the offload store's
kept outputs, the images the chunked modes leave there) goes to the device first, an
output a chunk of frames at a time.

    torch.distributed.init_process_group()            # torchrun's environment
    avggt.patch_model(model, sigma=4)
    out = avggt.distributed.run(model, images)         # the whole sequence on every process
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist

from .adapters.registry import detect
from .context import STATE
from .kernels import KeySet, join_key_sets
from .kernels.terms import accumulation_dtype
from .memory.devices import model_device
from .patch import is_patched, patch_config, patch_lock, patch_model, patched_model, takes_host_images, unpatch_model
from .selection import Layout

GATHER = ("rank0", "all", "none")


def shard_sizes(frames: int, world: int) -> list[int]:
    """Contiguous shard sizes of ``frames`` over ``world`` processes, the remainder to the lowest ranks."""
    return [frames // world + (r < frames % world) for r in range(world)]


@dataclass
class CommStats:
    """What one process received, counted at each collective: ``(what, bytes)`` in order."""

    received: list[tuple[str, int]] = field(default_factory=list)

    def total(self, what: str | None = None) -> int:
        return sum(n for w, n in self.received if what is None or w == what)


class Shard:
    """This process's contiguous frames of a sequence split over ``group``, for the model
    whose entry module is ``entry`` (no other patched model on the thread runs sharded)."""

    def __init__(self, group: Any, sizes: list[int], device: torch.device, stats: CommStats | None = None,
                 entry: torch.nn.Module | None = None, piece_frames: int | None = None) -> None:
        self.group = group
        self.entry = entry
        self.device = device
        self.sizes = sizes
        self.piece_frames = max(sizes) if piece_frames is None else piece_frames  # frames of an output a collective carries
        self.rank = dist.get_rank(group)
        self.world = len(sizes)
        self.offset = sum(sizes[: self.rank])
        self.frames = sizes[self.rank]
        self.stats = stats if stats is not None else CommStats()

    def begin(self, layout: Layout) -> ShardCall:
        """The shard's part of one call of a patched model's entry method."""
        if layout.extra:
            raise ValueError("avggt.distributed: scene tokens outside the frames (Layout.extra) cannot be split over shards")
        if layout.frames != self.frames:
            raise ValueError(
                f"avggt.distributed: rank {self.rank} runs {self.frames} frames of the sequence but the model "
                f"was called on {layout.frames}; call the model through avggt.distributed.run"
            )
        return ShardCall(self, dataclasses.replace(layout, frame_offset=self.offset))

    def all_gather(self, t: torch.Tensor, lengths: list[int], dim: int, what: str) -> list[torch.Tensor]:
        """Every process's ``t``, whose size along ``dim`` is ``lengths[rank]``: one
        ``all_gather`` where the sizes agree, else one ``broadcast`` from each process (gloo
        and NCCL gather only equal sizes, and padding to the longest would send more at
        every SGA layer). ``t`` goes to this process's device first: NCCL takes no tensor in
        host memory (the offload store's kept outputs are there)."""
        t = t.to(self.device).contiguous()
        if len(set(lengths)) == 1:
            out = [torch.empty_like(t) for _ in range(self.world)]
            dist.all_gather(out, t, group=self.group)
        else:
            out = []
            for r, n in enumerate(lengths):
                shape = list(t.shape)
                shape[dim] = n
                buf = t if r == self.rank else t.new_empty(shape)
                dist.broadcast(buf, src=self._global(r), group=self.group)
                out.append(buf)
        self.stats.received.append((what, sum(o.numel() for r, o in enumerate(out) if r != self.rank) * t.element_size()))
        return out

    def _global(self, rank: int) -> int:
        return rank if self.group is None else dist.get_global_rank(self.group, rank)

    def gather_frames(self, t: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """``t`` of every shard, joined along the frame axis ``dim``, on every process."""
        return torch.cat(self.all_gather(t, self.sizes, dim, "frames"), dim=dim)

    def local_frames(self, outputs: Any, dim: int = 1) -> Any:
        """This shard's frames of ``outputs`` (tensors of the whole sequence, in any nesting)."""
        return _map_frames(outputs, sum(self.sizes), dim, lambda t: t.narrow(dim, self.offset, self.frames))

    def gather_outputs(self, outputs: Any, to: str = "rank0", dim: int = 1) -> Any:
        """Every tensor of ``outputs`` (dicts, lists, tuples of per-shard tensors whose axis
        ``dim`` holds this shard's frames) joined over all shards: on rank 0 only (``None``
        elsewhere), with ``to="all"`` on every process, with ``to="none"`` not at all (each
        process keeps its own frames). Every process first learns whether all outputs can be
        joined, so none waits in a collective another left."""
        if to not in GATHER:
            raise ValueError(f"gather must be one of {', '.join(map(repr, GATHER))}; got {to!r}")
        if to == "none":
            return outputs
        problem = _frame_axis_problem(outputs, self.frames, dim)
        failed = torch.tensor([problem is not None], dtype=torch.int64, device=self.device)
        dist.all_reduce(failed, op=dist.ReduceOp.MAX, group=self.group)
        if failed.item():
            raise ValueError(f"avggt.distributed: cannot join the outputs over the shards: {problem or 'another rank has an output without a frame axis'}")
        joined = _map_frames(outputs, self.frames, dim, self._gather_to(to, dim))
        return joined if to == "all" or self.rank == 0 else None

    def _gather_to(self, to: str, dim: int):
        """Gather one output of this shard: ``piece_frames`` frames of it at a time, each piece
        on this process's device for the collective (NCCL takes no tensor in host memory;
        the chunked modes leave the images there, and VGGT returns them) and padded to equal
        sizes (``gather`` and ``all_gather`` take no others; the outputs travel once a run).
        The result is where the output was, so an output in host memory never takes device
        memory whole."""
        offsets = [sum(self.sizes[:r]) for r in range(self.world)]

        def gather(t: torch.Tensor) -> torch.Tensor | None:
            receives = to == "all" or self.rank == 0
            whole = list(t.shape)
            whole[dim] = sum(self.sizes)
            out = t.new_empty(whole) if receives else None
            step = self.piece_frames
            for start in range(0, max(self.sizes), step):
                counts = [min(step, max(0, n - start)) for n in self.sizes]
                mine = t.narrow(dim, min(start, self.frames), counts[self.rank]).to(self.device)
                pad = list(mine.shape)
                pad[dim] = step - counts[self.rank]
                piece = torch.cat([mine, mine.new_zeros(pad)], dim=dim) if pad[dim] else mine.contiguous()
                parts = [torch.empty_like(piece) for _ in range(self.world)] if receives else None
                if to == "all":
                    dist.all_gather(parts, piece, group=self.group)
                else:
                    dist.gather(piece, parts, dst=self._global(0), group=self.group)
                if receives:
                    self.stats.received.append(("outputs", piece.numel() * piece.element_size() * (self.world - 1)))
                    for part, n, offset in zip(parts, counts, offsets):
                        out.narrow(dim, offset + start, n).copy_(part.narrow(dim, 0, n))
            return out

        return gather


@dataclass
class ShardCall:
    """One call of a patched model's entry method on a shard: its layout (numbered in the
    whole sequence, ``frame_offset``) and the collectives its global layers make."""

    shard: Shard
    layout: Layout

    def combine_keys(self, keys: KeySet) -> KeySet:
        """The key set of the whole sequence, from this shard's: every shard's kept keys and
        values (after q/k norm and RoPE) and its dropped count and sums (without the mean
        column, none: every shard has the same settings), gathered."""
        shard = self.shard
        B, H, K, D = keys.keys.shape
        with_sums = keys.k_sum is not None
        meta = torch.tensor([K, keys.num_dropped], dtype=torch.float64, device=keys.keys.device)
        if with_sums:
            meta = torch.cat([meta, keys.k_sum.double().reshape(-1), keys.v_sum.double().reshape(-1)])
        metas = shard.all_gather(meta, [meta.numel()] * shard.world, 0, "dropped sums and counts")
        lengths = [int(m[0]) for m in metas]
        kv = shard.all_gather(torch.stack([keys.keys, keys.values]), lengths, 3, "kept keys and values")
        acc = accumulation_dtype(keys.keys.dtype)
        parts = []
        for m, pair in zip(metas, kv):
            sums = (s.reshape(B, H, D).to(acc) for s in m[2:].split(B * H * D)) if with_sums else ()
            parts.append(KeySet(pair[0], pair[1], int(m[1]), *sums))
        return join_key_sets(parts)

    def sequence_mean(self, v: torch.Tensor) -> torch.Tensor:
        """The mean of ``v [B, H, N, D]`` over the tokens of the whole sequence (G2M)."""
        total = v.sum(dim=2, keepdim=True, dtype=torch.float64)
        dist.all_reduce(total, group=self.shard.group)
        self.shard.stats.received.append(("sequence sums", total.numel() * total.element_size()))
        return (total / (sum(self.shard.sizes) * self.layout.tokens_per_frame)).to(v.dtype)


def _map_frames(outputs: Any, frames: int, dim: int, fn) -> Any:
    """``fn`` applied to every tensor of ``outputs`` (dicts, lists, tuples; other leaves kept)."""
    if isinstance(outputs, dict):
        return type(outputs)((k, _map_frames(v, frames, dim, fn)) for k, v in outputs.items())
    if isinstance(outputs, (list, tuple)):
        return type(outputs)(_map_frames(v, frames, dim, fn) for v in outputs)
    if torch.is_tensor(outputs):
        problem = _frame_axis_problem(outputs, frames, dim)
        if problem is not None:
            raise ValueError(f"avggt.distributed: {problem}")
        return fn(outputs)
    return outputs


def _frame_axis_problem(outputs: Any, frames: int, dim: int) -> str | None:
    """Why a tensor of ``outputs`` has no axis ``dim`` of ``frames`` frames; ``None`` if all have one."""
    if isinstance(outputs, dict):
        outputs = list(outputs.values())
    if isinstance(outputs, (list, tuple)):
        return next((p for p in (_frame_axis_problem(o, frames, dim) for o in outputs) if p is not None), None)
    if torch.is_tensor(outputs) and (outputs.ndim <= dim or outputs.shape[dim] != frames):
        return f"an output of shape {tuple(outputs.shape)} has no axis {dim} of {frames} frames"
    return None


def run(
    model: torch.nn.Module,
    images: torch.Tensor,
    *,
    group: Any = None,
    sharded: bool = False,
    gather: str = "rank0",
    stats: CommStats | None = None,
    **model_kwargs: Any,
) -> Any:
    """``model(images)`` with the frames split over the processes of ``group`` (the default
    group if ``None``); the outputs of one process, joined along the frame axis, on rank 0
    (``None`` on the others), on every process with ``gather="all"``, or with
    ``gather="none"`` each process's outputs for its own frames.

    ``images``: ``[S, 3, H, W]`` or ``[B, S, 3, H, W]``, the whole sequence on every process
    (each runs its contiguous shard, the remainder of ``S / world`` to the lowest ranks), or
    with ``sharded=True`` this process's own shard (any sizes, in rank order). An unpatched
    model runs as the original (every global layer dense): it is patched with ``sigma=1,
    t_early=0`` for the call and unpatched after (the patched layers are what gathers keys
    over the shards; one call of a model at a time), so patch it once yourself to keep
    compiled graphs across calls; a patched one runs as patched. With one process this is
    ``model(images)``. An error keeps its type (a refusal is the ``ValueError`` /
    ``TypeError`` it is), with a note naming the rank. ``stats`` receives the bytes of each collective;
    other keywords go to the model.
    """
    if not (dist.is_available() and dist.is_initialized()):
        raise RuntimeError("avggt.distributed.run needs torch.distributed.init_process_group() first (torchrun sets its environment)")
    if gather not in GATHER:
        raise ValueError(f"gather must be one of {', '.join(map(repr, GATHER))}; got {gather!r}")
    adapter = detect(model)
    reason = adapter.frame_parallel_refusal()
    if reason is not None:
        raise ValueError(f"avggt.distributed: {adapter.family_of()} models cannot run frame-parallel: {reason}")
    for name in adapter.frame_parallel_unsupported:
        value = model_kwargs.get(name)
        if value is not None and value is not False:
            raise ValueError(f"avggt.distributed: {adapter.family_of()} models cannot run frame-parallel with {name} "
                             f"(given {type(value).__name__}); run without it, or in one process")
    root = patched_model(model)
    if root is not None and root is not model:
        raise ValueError(
            "avggt.distributed.run: the model was patched through one of its parts (patch_model(model.aggregator), say); "
            "patch the model given here, so that its cross-frame heads gather over the shards too"
        )
    if not torch.is_tensor(images):
        raise ValueError(f"images must be a tensor [S, 3, H, W] or [B, S, 3, H, W]; got {type(images).__name__}")
    if images.ndim == 4:
        images = images.unsqueeze(0)
    if images.ndim != 5:
        raise ValueError(f"images must be [S, 3, H, W] or [B, S, 3, H, W]; got shape {tuple(images.shape)}")
    world, rank = dist.get_world_size(group), dist.get_rank(group)
    if world == 1:
        return model(images, **model_kwargs)
    device = model_device(model, images.device)  # the images may be in host memory (avggt.patch.takes_host_images)
    sizes = _agree_on_sizes(images, group, world, rank, sharded, device)
    local = images if sharded else images[:, sum(sizes[:rank]) : sum(sizes[: rank + 1])]
    config = patch_config(model)
    pieces = config.chunk_frames if config is not None and takes_host_images(model) else None  # outputs may be in host memory
    shard = Shard(group, sizes, device, stats, entry=adapter.entry(), piece_frames=pieces)
    with patch_lock(model):
        patched = is_patched(model)
        if not patched:  # the patched layers are what gathers over the shards: the original maths, patched for this call
            patch_model(model, sigma=1, t_early=0)
        previous, STATE.shard = STATE.shard, shard
        try:
            outputs = model(local, **model_kwargs)
            return shard.gather_outputs(outputs, gather)
        except Exception as err:
            err.add_note(f"avggt.distributed: on rank {rank} of {world}")
            raise
        finally:
            STATE.shard = previous
            if not patched:
                unpatch_model(model)


def _agree_on_sizes(images: torch.Tensor, group: Any, world: int, rank: int, sharded: bool, device: torch.device) -> list[int]:
    """Every process's shard size, after checking, on every process alike (so all raise the
    same error before any work), that the scenes agree and no shard is empty."""
    B, S, C, H, W = images.shape
    mine = torch.tensor([B, S, C, H, W], dtype=torch.int64, device=device)
    shapes = [torch.empty_like(mine) for _ in range(world)]
    dist.all_gather(shapes, mine, group=group)
    shapes = [tuple(s.tolist()) for s in shapes]
    others = {(b, c, h, w) for b, _, c, h, w in shapes}
    if len(others) > 1 or (not sharded and len({s[1] for s in shapes}) > 1):
        listing = ", ".join(f"rank {r}: {list(s)}" for r, s in enumerate(shapes))
        raise ValueError(f"avggt.distributed: the processes were given different scenes ({listing}); "
                         "give every process the same images, or with sharded=True its own frames of one scene")
    sizes = [s[1] for s in shapes] if sharded else shard_sizes(S, world)
    if min(sizes) < 1:
        total = sum(sizes)
        raise ValueError(f"avggt.distributed: {world} processes but {total} frames: every process needs at least one "
                         f"frame (shards {sizes}); run with at most {total} processes")
    return sizes
