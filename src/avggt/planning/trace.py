"""One traced forward: its FLOPs and peak bytes (per module, too), host memory left out where
a CUDA run keeps tensors there."""

from __future__ import annotations

import contextlib
import warnings
from typing import Any

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils.flop_counter import flop_registry

from ..adapters import registry
from ..bench import PeakMemory
from ..memory.storage import Store, default_store, using_store
from ..patch import patch_config, patched_model, takes_host_images
from .autocast import autocast_rules
from .fake import PositionBound


class CountingStore(Store):
    """A CUDA run keeps some tensors in host memory and brings them to the device a chunk at
    a time: the input images where the model moves them itself (``images_on_host``:
    :func:`avggt.patch.takes_host_images`), and with ``memory="offload"`` what the heads
    read. A trace on CPU tensors cannot tell host from device, so this store, in the place
    of the mode's own (:func:`avggt.memory.storage.using_store`), makes the host copies
    outside the count (the images are made so by :func:`forward_cost`) and each chunk
    brought to the device a new, counted copy, as it is on the device."""

    def __init__(self, memory: str, meter: PeakMemory, images_on_host: bool) -> None:
        self.base, self.meter, self.images_on_host = default_store(memory), meter, images_on_host
        self.on_host = memory == "offload"

    def empty(self, t: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        if not self.on_host:
            return self.base.empty(t, shape)
        with self.meter.excluding():
            return self.base.empty(t, shape)

    def put(self, target: torch.Tensor, source: torch.Tensor) -> None:
        self.base.put(target, source)

    def restore(self, t: torch.Tensor | None, like: nn.Module) -> torch.Tensor | None:
        out = self.base.restore(t, like)
        return out.clone() if self.on_host and out is not None else out

    def to_device(self, frames: torch.Tensor, like: nn.Module) -> torch.Tensor:
        out = self.base.to_device(frames, like)
        return out.clone() if self.images_on_host else out


def _host_memory(model: nn.Module, meter: PeakMemory, images_on_host: bool) -> contextlib.AbstractContextManager:
    """The planner's :class:`CountingStore` for ``model``'s traced forward."""
    config = patch_config(model)
    if config is None:
        return contextlib.nullcontext()
    return using_store(patched_model(model), lambda memory: CountingStore(memory, meter, images_on_host))


class PhasePeaks(PeakMemory):
    """:class:`PeakMemory`, and the most bytes alive while each module of ``model`` (by name;
    "" outside them) is the innermost one running: in ``segments`` for each stretch of its own
    code, keyed ``(module, the child module that returned last in it)`` ("" before the first),
    and in ``phases`` for the whole module; none without a model. A stretch's peak is linear
    in the frame count (whole-sequence tensors plus a fixed chunk's transients), but which
    one holds the overall peak can change with it (VGGT's heads at 100 frames, its last trunk
    layer at 1,000), even within one module (pi3's first SGA layer: computing its keys a chunk
    at a time up to about 150 frames, its output a chunk at a time after, with one more
    whole-sequence tensor), so a larger count's peak is the largest of the stretches' lines.
    With ``flops`` it also sums, in the same pass, ``FlopCounterMode``'s formulas (matrix
    products, convolutions, attention) over the ops (``flops``): its count without its
    module tracker, and one dispatch mode fewer (each costs every op a call)."""

    def __init__(self, model: nn.Module | None = None, flops: bool = False) -> None:
        super().__init__()
        self._names = None if model is None else {id(m): name for name, m in model.named_modules()}
        self._formulas = flop_registry if flops else {}
        self._running: list[tuple[str, str]] = []  # (module, its child that returned last), innermost last
        self.segments: dict[tuple[str, str], int] = {}
        self.flops = 0

    @property
    def phases(self) -> dict[str, int]:
        """The most bytes alive while each module is the innermost one running."""
        found: dict[str, int] = {}
        for (module, _), peak in self.segments.items():
            found[module] = max(found.get(module, 0), peak)
        return found

    def __enter__(self):
        from torch.nn.modules.module import register_module_forward_hook, register_module_forward_pre_hook

        def enter(module: nn.Module, args: tuple) -> None:
            self._running.append((self._names.get(id(module), type(module).__name__), ""))

        def leave(module: nn.Module, args: tuple, out: Any) -> None:
            name, _ = self._running.pop()
            if self._running:
                self._running[-1] = (self._running[-1][0], name)

        self._hooks = [] if self._names is None else [register_module_forward_pre_hook(enter), register_module_forward_hook(leave, always_call=True)]
        return super().__enter__()

    def __exit__(self, *exc):
        for hook in self._hooks:
            hook.remove()
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = self._formulas.get(func._overloadpacket)
        if formula is not None:
            self.flops += formula(*args, **kwargs, out_val=out)
        self._record(args, kwargs, out)
        if self._names is not None:
            segment = self._running[-1] if self._running else ("", "")
            self.segments[segment] = max(self.segments.get(segment, 0), self.current)
        return out


def forward_cost(model: nn.Module, fake: FakeTensorMode, frames: int, width: int, height: int, dtype: str = "fp32",
                 device: str = "cuda", flops: bool = True, phases: dict[str, int] | None = None, peak: bool = True,
                 segments: dict[tuple[str, str], int] | None = None) -> tuple[int, int]:
    """FLOPs and peak bytes of one forward of ``model`` (built under ``fake``) on one scene of
    ``frames`` fake ``width x height`` images, under the autocast rules of ``device`` for
    bf16 / fp16. The peak counts what is alive at once from the input images on: images
    (on a CUDA target not where the model moves them to the device a chunk of frames at a
    time, :func:`avggt.patch.takes_host_images`: then each chunk), activations, what the
    heads read and the outputs (weights are not counted here).
    ``flops=False`` counts no FLOPs (0) and ``peak=False`` no bytes (0), each a little faster.
    A ``phases`` dict is filled with :class:`PhasePeaks`' peak of each module, a ``segments``
    dict with its peak of each stretch of a module's own code."""
    fam = registry.family(registry.detect(model).family_of())
    with fake, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
        warnings.filterwarnings("ignore", message=".*torch.cuda.amp.autocast.*deprecated.*", category=FutureWarning)
        memory = PhasePeaks(None if phases is None and segments is None else model, flops=flops)
        with torch.no_grad(), PositionBound(max(width, height)), memory, contextlib.nullcontext() if peak else memory.excluding():
            on_host = device == "cuda" and takes_host_images(model)
            with memory.excluding() if on_host else contextlib.nullcontext():
                args = fam.inputs(torch.empty(frames, 3, height, width))
            with autocast_rules(device, dtype), _host_memory(model, memory, on_host) if device == "cuda" else contextlib.nullcontext():
                out = model(*args)
            del out, args
    if phases is not None:
        phases.update(memory.phases)
    if segments is not None:
        segments.update(memory.segments)
    return memory.flops, memory.peak
