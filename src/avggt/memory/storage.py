"""Where a memory mode keeps what the heads read, as one small interface with one
implementation per place (in the manner of ``torch.autograd.graph.save_on_cpu``):

- :class:`DeviceStore` (``"all"``, ``"heads"``, ``"chunked"``): on the device, as made;
- :class:`HostStore` (``"offload"``): in host memory, copied there on a side stream on
  CUDA through a pool of contiguous pinned buffers, with an event that readers wait on;
- :class:`Bf16Store` (``"bf16"``): on the device in bfloat16, widened back when read.

Every piece that keeps, reads or moves such a tensor asks :func:`store_for` for the store
of its model and mode; the planner puts a counting store in its place for one model's
traced forward (:func:`using_store`), so nothing is rebound process-wide. A store also
brings input frames held in host memory to the device (:meth:`Store.to_device`).
Everything here runs on meta and fake tensors (no pinning then), so the planner can trace it.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

import torch
from torch import nn
from torch._subclasses.fake_tensor import is_fake

from ..context import STATE
from .devices import model_device


def is_real_accelerator(t: torch.Tensor) -> bool:
    """A tensor in CUDA memory (not a fake one of the planner's)."""
    return t.device.type == "cuda" and not is_fake(t)


class Store:
    """Where one memory mode keeps a kept head input: :meth:`empty` allocates it like a
    tensor ``t`` the trunk makes, :meth:`put` copies a piece in, :meth:`restore` brings a
    piece back for the module that reads it; :meth:`device_ready` makes device readers wait
    for copies still in flight, :meth:`host_ready` makes the host wait for them."""

    def empty(self, t: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        return t.new_empty(shape)

    def put(self, target: torch.Tensor, source: torch.Tensor) -> None:
        target.copy_(source)

    def restore(self, t: torch.Tensor | None, like: nn.Module) -> torch.Tensor | None:
        """``t`` where ``like`` reads it: unchanged here (it never left the device)."""
        return t

    def device_ready(self, device: torch.device) -> None:
        """Make the device's current stream wait for this store's copies."""

    def host_ready(self) -> None:
        """Make the host wait for this store's copies (before host code reads them)."""

    def to_device(self, frames: torch.Tensor, like: nn.Module) -> torch.Tensor:
        """A chunk of input frames on the device of the module ``like`` that reads them: a
        copy where they are in host memory (asynchronous where that memory is pinned)."""
        return frames.to(model_device(like, frames.device), non_blocking=True)


class DeviceStore(Store):
    """``"all"`` / ``"heads"`` / ``"chunked"``: kept on the device, as made."""


class Bf16Store(Store):
    """``"bf16"``: floating-point head inputs kept in bfloat16, widened back to the dtype of
    the module that reads them, a chunk at a time (lossy)."""

    def empty(self, t: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        return t.new_empty(shape, dtype=torch.bfloat16) if t.is_floating_point() else t.new_empty(shape)

    def restore(self, t: torch.Tensor | None, like: nn.Module) -> torch.Tensor | None:
        param = None if t is None else next(like.parameters(), None)
        if param is None or not t.is_floating_point():
            return t
        return t.to(dtype=param.dtype)


class CudaStreams:
    """The CUDA stream operations a :class:`HostStore` makes (a test passes a fake with the
    same methods, so the waits can be checked without a GPU)."""

    def new(self, device: torch.device) -> Any:
        return torch.cuda.Stream(device)

    def current(self, device: torch.device) -> Any:
        return torch.cuda.current_stream(device)

    def on(self, stream: Any) -> contextlib.AbstractContextManager:
        return torch.cuda.stream(stream)

    def event(self) -> Any:
        return torch.cuda.Event()

    def keep_alive(self, t: torch.Tensor, stream: Any) -> None:
        """Keep ``t``'s memory from reuse until ``stream`` has read it."""
        t.record_stream(stream)


class HostStore(Store):
    """``"offload"``: kept in host memory where the trunk runs on CUDA (the device itself on
    CPU and meta, where nothing moves). A device-to-host copy runs on a side stream, so the
    next layers compute while it moves, and records an event: device readers make their
    stream wait for the side stream, host readers wait on the events (:meth:`host_ready`).

    A kept output is one tensor with both halves of its channels side by side, so each
    half is a strided part of it, and CUDA copies into a strided host target through a
    pageable temporary, blocking the host. So each copy lands first in a contiguous pinned
    buffer, then, once its event has passed, on the host into its place (:meth:`_land`).
    The pinned buffers are a pool of at most ``depth`` of the shape in use, kept across
    calls (the copy of a kept output waits for the oldest of them once all are in flight);
    the kept outputs themselves are ordinary host memory, freed with the call's outputs."""

    def __init__(self, streams: Any = None, accelerated: Callable[[torch.Tensor], bool] = is_real_accelerator, depth: int = 2) -> None:
        self.streams = CudaStreams() if streams is None else streams
        self.accelerated = accelerated
        self.depth = depth
        self.side: dict[torch.device, Any] = {}
        self.pending: list[tuple[Any, torch.Tensor, torch.Tensor]] = []  # (event, pinned buffer, its place), not landed
        self.free: dict[tuple[tuple[int, ...], torch.dtype], list[torch.Tensor]] = {}  # pinned buffers not in use

    def empty(self, t: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        if t.device.type in ("cpu", "meta"):
            return t.new_empty(shape)
        return torch.empty(shape, dtype=t.dtype, device="cpu")

    def put(self, target: torch.Tensor, source: torch.Tensor) -> None:
        if target.device.type != "cpu" or not self.accelerated(source):
            target.copy_(source)
            return
        if source.device not in self.side:
            self.side[source.device] = self.streams.new(source.device)
        stream = self.side[source.device]
        staging = self._buffer(source)
        stream.wait_stream(self.streams.current(source.device))
        with self.streams.on(stream):
            staging.copy_(source, non_blocking=True)
            event = self.streams.event()
            event.record(stream)
        self.streams.keep_alive(source, stream)
        self.pending.append((event, staging, target))

    def _buffer(self, source: torch.Tensor) -> torch.Tensor:
        """A contiguous pinned buffer of ``source``'s shape and dtype: a free one of the pool,
        a new one while fewer than ``depth`` are in flight, else the oldest once landed."""
        key = (tuple(source.shape), source.dtype)
        if key not in self.free:
            self.free = {key: []}  # a new shape: the pool's buffers of the last one go
        if not self.free[key]:
            in_flight = [p for p in self.pending if (tuple(p[1].shape), p[1].dtype) == key]
            if len(in_flight) < self.depth:
                return torch.empty(source.shape, dtype=source.dtype, device="cpu", pin_memory=is_real_accelerator(source))
            self._land(in_flight[0])
        return self.free[key].pop()

    def _land(self, pending: tuple[Any, torch.Tensor, torch.Tensor]) -> None:
        """Wait for one copy, put its pinned buffer's contents in place and free the buffer."""
        event, staging, target = pending
        event.synchronize()
        target.copy_(staging)
        self.pending.remove(pending)
        self.free.setdefault((tuple(staging.shape), staging.dtype), []).append(staging)

    def restore(self, t: torch.Tensor | None, like: nn.Module) -> torch.Tensor | None:
        param = None if t is None else next(like.parameters(), None)
        return t if param is None else t.to(device=param.device, non_blocking=True)

    def device_ready(self, device: torch.device) -> None:
        if device in self.side:
            self.streams.current(device).wait_stream(self.side[device])

    def host_ready(self) -> None:
        while self.pending:
            self._land(self.pending[0])


_DEFAULTS: dict[str, Callable[[], Store]] = {"offload": HostStore, "bf16": Bf16Store}
_SHARED: dict[str, Store] = {}  # one store a mode: a HostStore keeps its side streams across calls


def default_store(memory: str) -> Store:
    """The store ``memory`` keeps its head inputs in when nothing overrides it."""
    if memory not in _SHARED:
        _SHARED[memory] = _DEFAULTS.get(memory, DeviceStore)()
    return _SHARED[memory]


def store_for(model: nn.Module, memory: str) -> Store:
    """The store of ``model`` (the module ``patch_model`` was given) under ``memory``: the one
    :func:`using_store` installed for it on this thread, else the mode's own."""
    override = STATE.store
    if override is not None and override[0] is model:
        return override[1](memory)
    return default_store(memory)


@contextlib.contextmanager
def using_store(model: nn.Module, make: Callable[[str], Store]) -> Iterator[None]:
    """While active, ``model``'s pieces on this thread keep, read and move tensors through
    ``make(memory)`` (the planner's counting store); any other model keeps its own."""
    previous, STATE.store = STATE.store, (model, make)
    try:
        yield
    finally:
        STATE.store = previous
