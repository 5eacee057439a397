"""Models built on fake tensors: no weight allocated, every shape real; and the one value a
fake forward must read (RoPE's position bound)."""

from __future__ import annotations

import weakref
from typing import Callable

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

from .. import testing
from ..adapters import registry
from ..weights import construct, model_class, random_stand_in_reason


class _SmallReal(TorchFunctionMode):
    """While a model is built: tensor factories without a device make large tensors on the
    meta device and small ones (at most ``SMALL`` elements) for real on the CPU, so an
    ``__init__`` that reads a number from a tensor (DINOv2's ``torch.linspace(...).item()``,
    which ``FakeTensorMode`` refuses as data-dependent) runs, and no weight is allocated."""

    SMALL = 4096
    _factories = _device_constructors()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in self._factories and kwargs.get("device") is None:
            out = func(*args, **{**kwargs, "device": "meta"})
            return func(*args, **kwargs) if out.numel() <= self.SMALL else out
        return func(*args, **kwargs)


def build_fake(make: Callable[[], nn.Module], fake: FakeTensorMode) -> nn.Module:
    """``make()`` with every parameter, buffer and tensor attribute a fake CPU tensor of
    ``fake`` (built under :class:`_SmallReal`, then converted), in eval mode, no grad."""
    with _SmallReal():
        model = make()

    def convert(t: torch.Tensor) -> torch.Tensor:
        if t.device.type == "meta":
            with fake:
                return torch.empty_strided(t.shape, t.stride(), dtype=t.dtype)
        return fake.from_tensor(t)

    for module in model.modules():
        for name, value in list(vars(module).items()):
            if isinstance(value, torch.Tensor) and not isinstance(value, nn.Parameter):
                setattr(module, name, convert(value))
        for name, param in list(module._parameters.items()):
            if param is not None:
                module._parameters[name] = nn.Parameter(convert(param.detach()), requires_grad=False)
        for name, buf in list(module._buffers.items()):
            if buf is not None:
                module._buffers[name] = convert(buf)
    return model.eval().requires_grad_(False)


def planned_model(family: str, fake: FakeTensorMode) -> tuple[nn.Module, str]:
    """The installed upstream class of ``family`` built on fake tensors, else its stand-in at
    the released model's size (:attr:`avggt.adapters.Family.stand_in_sizes`), by the rule
    random weights follow (:func:`avggt.weights.random_stand_in_reason`: an upstream
    package that is installed but fails to import is an error); and a sentence saying which."""
    fam = registry.family(family)
    why = random_stand_in_reason(family)
    if why is None:
        cls = model_class(family)
        return build_fake(lambda: construct(family, cls, None), fake), f"upstream {cls.__module__}.{cls.__name__}, built on fake tensors"
    model = build_fake(lambda: testing.build(fam.stand_in, **fam.stand_in_sizes), fake)
    return model, (f"avggt's stand-in {family} at the released model's size ({why}): the trunk as upstream's, "
                   f"{fam.stand_in_parts}")


class PositionBound(TorchFunctionMode):
    """Fake tensors hold no values, so ``int(positions.max())`` (how upstream's RoPE, and the
    stand-ins' mirror of it, size their cos / sin table) cannot be read. Here the maximum
    of an integer tensor reads as ``bound`` (the image's larger side in pixels, above any
    patch position): a table at least as long as the real one, a few kilobytes. Any other
    data-dependent read still raises."""

    def __init__(self, bound: int) -> None:
        super().__init__()
        self.bound = bound
        self._maxima: dict[int, weakref.ref] = {}  # by id: a WeakSet would compare tensors by value

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in (torch.Tensor.__int__, torch.Tensor.__index__, torch.Tensor.item):
            seen = self._maxima.get(id(args[0]))
            if seen is not None and seen() is args[0]:
                return self.bound
        out = func(*args, **kwargs)
        if func in (torch.Tensor.max, torch.max) and len(args) == 1 and not kwargs and not args[0].is_floating_point():
            self._maxima[id(out)] = weakref.ref(out)
        return out
