"""Stand-ins for what only a CUDA machine has, so that the CPU tests can see what CUDA or
NCCL would refuse or reorder:

- :class:`HostMemory`: a CPU tensor marked as host memory while the model computes "on
  the device" (CPU here), so that host and device differ though both are CPU;
- :class:`FakeStreams`: CUDA's streams and events as :class:`avggt.memory.storage.HostStore`
  uses them, whose side-stream copies really are deferred: a copy issued on the side
  stream runs only when someone waits for it, reading its source then."""

from __future__ import annotations

import contextlib

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

# Operations that may take a tensor in host memory and one on the device together, as on CUDA
_CROSS_DEVICE = {torch.Tensor.copy_, torch.Tensor.__setitem__}


class HostMemory(torch.Tensor):
    """A CPU tensor standing for one in host memory beside a device the model computes on.

    What derives from it stays in host memory (views, ``cat``, ``contiguous``, ``new_empty``,
    ``empty_like``); ``.to(device=...)`` (``.to(model_device)``, as the code moves a tensor
    to the device) or an explicit ``device=`` gives an ordinary tensor: on the device. As
    on CUDA, an operation that mixes it with a device tensor (other than a copy between
    them, or a 0-dim scalar) raises. Use :func:`host` to make one."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        with torch._C.DisableTorchFunctionSubclass():
            moves = _to_device(func, args, kwargs)
            tensors = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor) and t.ndim > 0]
        if moves:
            with torch._C.DisableTorchFunctionSubclass():
                out = func(*args, **kwargs)
                out = out.clone() if any(out is a for a in args) else out  # a move makes a new tensor
                return out.as_subclass(torch.Tensor)
        if func in _CROSS_DEVICE:
            with torch._C.DisableTorchFunctionSubclass():
                func(*args, **kwargs)
            return args[0] if func is torch.Tensor.copy_ else None
        if any(isinstance(t, HostMemory) for t in tensors) and not all(isinstance(t, HostMemory) for t in tensors):
            raise RuntimeError(f"Expected all tensors to be on the same device: {getattr(func, '__name__', func)} "
                               "mixes a tensor in host memory with one on the device (as CUDA would refuse)")
        return super().__torch_function__(func, types, args, kwargs)


def _to_device(func, args, kwargs) -> bool:
    if kwargs.get("device") is not None:
        return True
    if func is torch.Tensor.to:
        device = torch._C._nn._parse_to(*args[1:], **kwargs)[0]
        return device is not None
    return func is torch.Tensor.cuda


def host(t: torch.Tensor) -> HostMemory:
    """``t`` marked as host memory."""
    return t.as_subclass(HostMemory)


def in_host_memory(t: torch.Tensor) -> bool:
    return isinstance(t, HostMemory)


class _Deferring(TorchDispatchMode):
    """Inside a fake side stream: each ``copy_`` is queued on it, not run."""

    def __init__(self, streams: FakeStreams) -> None:
        super().__init__()
        self.streams = streams

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.copy_.default:
            self.streams.issue(args[0], args[1])
            return args[0]
        return func(*args, **(kwargs or {}))


class FakeStreams:
    """What a :class:`HostStore` asks of CUDA's streams, recorded in order (``log``), with
    the side stream's copies deferred: each ``copy_`` made on the side stream is queued
    (its target recorded in ``targets``) and runs, reading its source as it is then, only
    when the current stream waits for the side stream or the host synchronizes an event
    recorded after it. The current stream runs at once (the host is its order), so the
    waits that matter are the ones that keep later work from overwriting a copy's source
    or reading its target too early: a missing one gives a wrong result."""

    def __init__(self) -> None:
        self.log: list[str] = []
        self.events: list[FakeEvent] = []
        self.targets: list[torch.Tensor] = []
        self.queue: list[tuple[int, torch.Tensor, torch.Tensor]] = []  # (issue number, target, source), not yet run
        self.issued = 0

    def new(self, device):
        return FakeStream(self, "side")

    def current(self, device):
        return FakeStream(self, "current")

    @contextlib.contextmanager
    def on(self, stream):
        self.log.append(f"on {stream.name}")
        with _Deferring(self) if stream.name == "side" else contextlib.nullcontext():
            yield
        self.log.append("off")

    def event(self):
        self.events.append(FakeEvent(self))
        return self.events[-1]

    def keep_alive(self, t, stream):
        self.log.append("keep alive")

    def issue(self, target: torch.Tensor, source: torch.Tensor) -> None:
        self.targets.append(target)
        self.queue.append((self.issued, target, source))
        self.issued += 1

    def run_until(self, issued: int) -> None:
        """Run the queued copies issued before number ``issued``."""
        while self.queue and self.queue[0][0] < issued:
            _, target, source = self.queue.pop(0)
            target.copy_(source)


class FakeStream:
    def __init__(self, streams: FakeStreams, name: str) -> None:
        self.streams, self.name = streams, name

    def wait_stream(self, other: FakeStream) -> None:
        self.streams.log.append(f"{self.name} waits for {other.name}")
        if other.name == "side":
            self.streams.run_until(self.streams.issued)


class FakeEvent:
    def __init__(self, streams: FakeStreams) -> None:
        self.streams, self.recorded, self.synced, self.mark = streams, False, False, 0

    def record(self, stream: FakeStream) -> None:
        self.recorded, self.mark = True, self.streams.issued
        self.streams.log.append(f"record on {stream.name}")

    def synchronize(self) -> None:
        self.synced = True
        self.streams.log.append("host waits")
        self.streams.run_until(self.mark)
