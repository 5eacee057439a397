"""Plan a run before it starts: FLOPs, peak memory and time for any frame count and sigma.

The model runs one forward per setting on fake tensors (``FakeTensorMode``): every shape,
FLOP and allocation is that of a real run, but no weight or activation is allocated, so
VGGT-1B at 5,000 frames is planned in seconds on a laptop. FLOPs come from
``FlopCounterMode``; memory from :class:`avggt.bench.PeakMemory` (the weights, plus the
most bytes alive at once during the forward, input images and outputs included, plus a
fixed allowance for the CUDA context); time from the FLOPs at a fraction of the card's
peak throughput. Every row, the original model's included, is planned with the same
memory mode (the original as ``patch_model(sigma=1, t_early=0)``, the same maths), and a
GPU target is traced under CUDA autocast's dtype rules (:class:`CudaAutocast`), which this
CPU-only build of torch can only emulate.
"""

from __future__ import annotations

import contextlib
import warnings
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors
from torch.utils._pytree import tree_leaves, tree_map
from torch.utils.flop_counter import FlopCounterMode

from . import testing
from .adapters import registry
from .bench import PeakMemory
from .config import sigma_to_strides
from .inference import DTYPES
from .memory.storage import Store, default_store, using_store
from .modes import MEMORY_MODES, check_memory
from .patch import patch_config, patch_model, patched_model, takes_host_images, unpatch_model
from .weights import construct, model_class


@dataclass(frozen=True)
class GPU:
    name: str
    tflops: dict[str, float]  # dense peak per dtype: bf16 / fp16 on tensor cores, fp32 without TF32
    memory_gb: float


GPUS = {
    "h100": GPU("NVIDIA H100 SXM 80 GB", {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0}, 80.0),
    "h200": GPU("NVIDIA H200 141 GB", {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0}, 141.0),
    "a100": GPU("NVIDIA A100 80 GB", {"bf16": 312.0, "fp16": 312.0, "fp32": 19.5}, 80.0),
    "a100-40gb": GPU("NVIDIA A100 40 GB", {"bf16": 312.0, "fp16": 312.0, "fp32": 19.5}, 40.0),
    "l40s": GPU("NVIDIA L40S 48 GB", {"bf16": 362.0, "fp16": 362.0, "fp32": 91.6}, 48.0),
    "rtx4090": GPU("NVIDIA GeForce RTX 4090 24 GB", {"bf16": 165.2, "fp16": 165.2, "fp32": 82.6}, 24.0),
}
# Share of the peak a forward reaches: the paper's original VGGT at 800 frames of 518 x 392
# (397 s on an A100 in bf16) against the 69.9 PFLOP planned here for the stand-in at
# VGGT-1B's size: 69.9e15 / (312e12 * 397) = 0.56.
EFFICIENCY = 0.56
CUDA_OVERHEAD_GB = 1.0  # CUDA context, cuBLAS / cuDNN workspaces and allocator slack

def parse_size(size: str | tuple[int, int], patch: int = 14) -> tuple[int, int]:
    """``"518x392"`` (width x height) or ``(width, height)`` -> ``(width, height)``, both multiples of ``patch``."""
    try:
        width, height = (int(v) for v in (size.lower().split("x") if isinstance(size, str) else size))
    except (ValueError, TypeError):
        raise ValueError(f"size must be WIDTHxHEIGHT such as 518x392; got {size!r}") from None
    if width <= 0 or height <= 0 or width % patch or height % patch:
        raise ValueError(f"size must be WIDTHxHEIGHT with both sides positive multiples of {patch} (the patch size), "
                         f"such as {518 // patch * patch}x{392 // patch * patch}; got {size!r}")
    return width, height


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
    the released model's size (:attr:`avggt.adapters.Family.stand_in_sizes`); and a sentence saying which."""
    fam = registry.family(family)
    why = fam.random_stand_in
    if not why:
        try:
            cls = model_class(family)
        except ImportError as err:
            why = str(err).split(";")[0]
        else:
            return build_fake(lambda: construct(family, cls, None), fake), f"upstream {cls.__module__}.{cls.__name__}, built on fake tensors"
    model = build_fake(lambda: testing.build(fam.stand_in, **fam.stand_in_sizes), fake)
    return model, (f"avggt's stand-in {family} at the released model's size ({why}): the trunk as upstream's, "
                   f"{fam.stand_in_parts}")


def _target(gpu: str | None, tflops: float | None, mem_gb: float | None, dtype: str) -> tuple[str, float, float]:
    if gpu is not None and gpu not in GPUS:
        raise ValueError(f"gpu must be one of {', '.join(GPUS)} (or give tflops and mem_gb); got {gpu!r}")
    card = GPUS[gpu or "h100"]
    for name, value in (("tflops", tflops), ("mem_gb", mem_gb)):
        if value is not None and not value > 0:
            raise ValueError(f"{name} must be a positive number; got {value!r}")
    label = card.name if tflops is None and mem_gb is None else f"{card.name}, overridden"
    return label, card.tflops[dtype] if tflops is None else tflops, card.memory_gb if mem_gb is None else mem_gb


# CUDA autocast's op lists (torch.amp's "CUDA Ops that can autocast to float16 / float32",
# and the ops that promote to the widest input type), by function name.
_CUDA_LOWER = frozenset(
    "conv1d conv2d conv3d conv_transpose1d conv_transpose2d conv_transpose3d convolution _convolution conv_tbc prelu "
    "addmm addmv addr matmul __matmul__ __rmatmul__ einsum mm mv linear addbmm baddbmm bmm chain_matmul multi_dot "
    "linalg_multi_dot linalg_vecdot scaled_dot_product_attention".split())
_CUDA_FP32 = frozenset(
    "acos asin cosh erfinv exp expm1 log log10 log1p log2 reciprocal rsqrt sinh tan pow __pow__ __rpow__ __rdiv__ "
    "__rtruediv__ softplus layer_norm group_norm rms_norm norm normalize frobenius_norm nuclear_norm cosine_similarity "
    "poisson_nll_loss cosine_embedding_loss nll_loss hinge_embedding_loss kl_div l1_loss smooth_l1_loss huber_loss "
    "mse_loss margin_ranking_loss multilabel_margin_loss soft_margin_loss triplet_margin_loss multi_margin_loss "
    "binary_cross_entropy_with_logits cross_entropy dist pdist cdist renorm logsumexp softmax log_softmax softmin "
    "cumprod cumsum prod sum".split())
_CUDA_PROMOTE = frozenset("addcdiv addcmul atan2 bilinear cross dot vdot grid_sample tensordot index_put scatter_add cat stack index_copy".split())


class CudaAutocast(TorchFunctionMode):
    """``torch.autocast("cuda", dtype)``'s dtype rules on CPU tensors (fake ones included),
    for a build of torch without CUDA, where ``torch.autocast("cuda")`` switches itself off:
    matrix products, convolutions and attention in ``dtype``; layer / group norms, softmax,
    sums, exp / log and the losses in float32; the residual stream stays what the model
    makes it (float32 when a ``dtype`` branch is added to it). Each torch call is cast here
    and then run with CPU autocast off (CPU autocast has other lists: it keeps layer_norm
    and softmax in ``dtype``). Both devices' autocast flags read "enabled" between calls,
    so code that checks them (avggt's kernels cast q/k/v) sees what it would see on CUDA,
    and a region that disables either (upstream heads run in ``autocast("cuda",
    enabled=False)``) turns the rules off, as on CUDA. Ops called with ``dtype=`` and
    float64 tensors are left alone, as CUDA autocast leaves them."""

    _DEVICES = ("cuda", "cpu")

    def __init__(self, dtype: torch.dtype = torch.bfloat16) -> None:
        super().__init__()
        self.dtype = dtype

    def __enter__(self):
        self._saved = [(d, torch.is_autocast_enabled(d), torch.get_autocast_dtype(d)) for d in self._DEVICES]
        for d in self._DEVICES:
            torch.set_autocast_enabled(d, True)
            torch.set_autocast_dtype(d, self.dtype)
        return super().__enter__()

    def __exit__(self, *exc):
        super().__exit__(*exc)
        for d, enabled, dtype in self._saved:
            torch.set_autocast_enabled(d, enabled)
            torch.set_autocast_dtype(d, dtype)

    def _cast(self, name: str, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        leaves = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor) and t.is_floating_point() and t.dtype != torch.float64]
        if name in _CUDA_LOWER:
            target = self.dtype
        elif name in _CUDA_FP32:
            target = torch.float32
        else:
            if not leaves:
                return args, kwargs
            target = leaves[0].dtype
            for t in leaves[1:]:
                target = torch.promote_types(target, t.dtype)

        def cast(x: Any) -> Any:
            if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype not in (torch.float64, target):
                return x.to(target)
            return x

        return tree_map(cast, args), tree_map(cast, kwargs)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        active = torch.is_autocast_enabled("cuda") and torch.is_autocast_enabled("cpu")
        if active and kwargs.get("dtype") is None and name in _CUDA_LOWER | _CUDA_FP32 | _CUDA_PROMOTE:
            args, kwargs = self._cast(name, args, kwargs)
        cpu = torch.is_autocast_enabled("cpu")
        torch.set_autocast_enabled("cpu", False)
        try:
            return func(*args, **kwargs)
        finally:
            torch.set_autocast_enabled("cpu", cpu)


def autocast_rules(device: str, dtype: str) -> contextlib.AbstractContextManager:
    """The autocast a run on ``device`` ("cuda" or "cpu") in ``dtype`` traces under."""
    if dtype == "fp32":
        return contextlib.nullcontext()
    if device == "cuda":
        return CudaAutocast(DTYPES[dtype])
    if device == "cpu":
        return torch.autocast("cpu", dtype=DTYPES[dtype])
    raise ValueError(f"device must be 'cuda' or 'cpu'; got {device!r}")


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
    """:class:`PeakMemory`, and in ``phases`` the most bytes alive while each module of
    ``model`` (by name; "" outside them) is the innermost one running. A phase's peak is
    linear in the frame count (whole-sequence tensors plus a fixed chunk's transients), but
    which phase holds the overall peak can change with it (VGGT's heads at 100 frames, its
    last trunk layer at 1,000), so a larger count's peak is the largest of the phases' lines."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self._names = {id(m): name for name, m in model.named_modules()}
        self._running: list[str] = []
        self.phases: dict[str, int] = {}

    def __enter__(self):
        from torch.nn.modules.module import register_module_forward_hook, register_module_forward_pre_hook

        def enter(module: nn.Module, args: tuple) -> None:
            self._running.append(self._names.get(id(module), type(module).__name__))

        def leave(module: nn.Module, args: tuple, out: Any) -> None:
            self._running.pop()

        self._hooks = [register_module_forward_pre_hook(enter), register_module_forward_hook(leave, always_call=True)]
        return super().__enter__()

    def __exit__(self, *exc):
        for hook in self._hooks:
            hook.remove()
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = super().__torch_dispatch__(func, types, args, kwargs)
        phase = self._running[-1] if self._running else ""
        self.phases[phase] = max(self.phases.get(phase, 0), self.current)
        return out


def forward_cost(model: nn.Module, fake: FakeTensorMode, frames: int, width: int, height: int, dtype: str = "fp32",
                 device: str = "cuda", flops: bool = True, phases: dict[str, int] | None = None) -> tuple[int, int]:
    """FLOPs and peak bytes of one forward of ``model`` (built under ``fake``) on one scene of
    ``frames`` fake ``width x height`` images, under the autocast rules of ``device`` for
    bf16 / fp16. The peak counts what is alive at once from the input images on: images
    (on a CUDA target not where the model moves them to the device a chunk of frames at a
    time, :func:`avggt.patch.takes_host_images`: then each chunk), activations, what the
    heads read and the outputs (weights are not counted here).
    ``flops=False`` skips the FLOP counter (0 FLOPs; about a third faster). A ``phases``
    dict is filled with :class:`PhasePeaks`' peak of each module."""
    fam = registry.family(registry.detect(model).family_of())
    with fake, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
        warnings.filterwarnings("ignore", message=".*torch.cuda.amp.autocast.*deprecated.*", category=FutureWarning)
        counter = FlopCounterMode(display=False) if flops else contextlib.nullcontext()
        meter = PeakMemory() if phases is None else PhasePeaks(model)
        with torch.no_grad(), PositionBound(max(width, height)), counter, meter as memory:
            on_host = device == "cuda" and takes_host_images(model)
            with memory.excluding() if on_host else contextlib.nullcontext():
                args = fam.inputs(torch.empty(frames, 3, height, width))
            with autocast_rules(device, dtype), _host_memory(model, memory, on_host) if device == "cuda" else contextlib.nullcontext():
                out = model(*args)
            del out, args
    if phases is not None:
        phases.update(memory.phases)
    return counter.get_total_flops() if flops else 0, memory.peak


def plan(
    model: str = registry.DEFAULT_FAMILY,
    frames: Iterable[int] = (300, 800, 2000),
    size: str | tuple[int, int] = "518x392",
    sigmas: Iterable[Any] = (2, 4, 9),
    dtype: str = "bf16",
    gpu: str | None = "h100",
    tflops: float | None = None,
    mem_gb: float | None = None,
    efficiency: float = EFFICIENCY,
    memory: str = "heads",
) -> list[dict[str, Any]]:
    """One row per setting (the original model, then AVGGT(sigma) with the family's preset),
    all with the memory mode ``memory`` (a name of :data:`MEMORY_MODES`), and frame count:
    FLOPs (``FlopCounterMode``'s count, and fvcore-style multiply-adds, half of it),
    predicted peak memory, predicted time, whether it fits the card, and the largest frame
    count that fits, to within 1% (a linear fit of the peak memory between two planned frame
    counts, checked by planning around it). ``gpu`` names a card of :data:`GPUS`; ``tflops``
    / ``mem_gb`` override its throughput and memory. Weights stay in float32 and ``dtype``
    runs under CUDA autocast's rules, as the upstream demos and ``avggt run`` run."""
    registry.family(model)
    frames = sorted(set(frames))
    if not frames or any(not isinstance(f, int) or f < 1 for f in frames):
        raise ValueError(f"frames must be positive integers; got {frames!r}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}; got {dtype!r}")
    if not 0 < efficiency <= 1:
        raise ValueError(f"efficiency must be in (0, 1]; got {efficiency!r}")
    check_memory(memory)
    sigmas = list(sigmas)
    for sigma in sigmas:
        sigma_to_strides(sigma)
    width, height = parse_size(size, registry.family(model).patch)
    card, peak_tflops, memory_gb = _target(gpu, tflops, mem_gb, dtype)

    fake = FakeTensorMode()
    net, source = planned_model(model, fake)
    weight_bytes = sum(t.numel() * t.element_size() for t in (*net.parameters(), *net.buffers()))
    fixed_gb = weight_bytes / 1e9 + CUDA_OVERHEAD_GB

    settings = [("original", dict(sigma=1, t_early=0))] + [(f"AVGGT({s})", dict(sigma=s)) for s in sigmas]
    rows = []
    for label, patch in settings:
        patch_model(net, **patch, memory=memory)
        found = {S: forward_cost(net, fake, S, width, height, dtype) for S in frames}
        planned = {S: fixed_gb + peak / 1e9 for S, (_, peak) in found.items()}
        largest = _largest_fitting(lambda S: fixed_gb + forward_cost(net, fake, S, width, height, dtype, flops=False)[1] / 1e9,
                                   planned, memory_gb)
        for S, (flops, _) in found.items():
            rows.append({
                "model": model, "setting": label, "memory": memory, "exact": MEMORY_MODES[memory], "frames": S,
                "TFLOPs": flops / 1e12, "TMACs": flops / 2e12, "memory GB": planned[S],
                "seconds": flops / (peak_tflops * 1e12 * efficiency), "fits": planned[S] <= memory_gb,
                "max frames": largest, "gpu": card, "source": source,
            })
    unpatch_model(net)
    originals = {r["frames"]: r["TFLOPs"] for r in rows if r["setting"] == "original"}
    for r in rows:
        r["FLOP speedup"] = originals[r["frames"]] / r["TFLOPs"]
    return rows


def frames_that_fit(
    model: str, budgets_gb: Iterable[float], sigma: Any = None, memory: str = "heads", size: str | tuple[int, int] = "518x392",
    dtype: str = "bf16", probe: tuple[int, int] = (32, 96),
) -> tuple[dict[float, int], float, str]:
    """For a table of many cards: the frame count of ``model`` (the original with
    ``sigma=None``, else AVGGT(sigma)) under ``memory`` whose planned memory reaches each of
    ``budgets_gb``; the planned MB a frame at large counts; the model's source sentence.
    Each phase's peak (:class:`PhasePeaks`) is a straight line through the two ``probe``
    counts, and the memory at a count the largest of them (:func:`plan` checks its largest
    count by planning it)."""
    check_memory(memory)
    width, height = parse_size(size, registry.family(model).patch)
    fake = FakeTensorMode()
    net, source = planned_model(model, fake)
    fixed = sum(t.numel() * t.element_size() for t in (*net.parameters(), *net.buffers())) + CUDA_OVERHEAD_GB * 1e9
    patch_model(net, **(dict(sigma=1, t_early=0) if sigma is None else dict(sigma=sigma)), memory=memory)
    found: list[dict[str, int]] = [{}, {}]
    for S, phases in zip(probe, found):
        forward_cost(net, fake, S, width, height, dtype, flops=False, phases=phases)
    span = probe[1] - probe[0]
    lines = [(fixed + found[0][p], (found[1][p] - found[0][p]) / span) for p in found[0].keys() & found[1].keys()]

    def fits(budget: float) -> int:
        reach = [probe[0] + (budget - start) / slope if slope > 0 else (float("inf") if start <= budget else 0) for start, slope in lines]
        return max(0, int(min(reach)))

    return {g: fits(g * 1e9) for g in budgets_gb}, max(slope for _, slope in lines) / 1e6, source


def _largest_fitting(memory_at: Callable[[int], float], planned: dict[int, float], budget_gb: float) -> int:
    """The largest frame count whose planned memory fits ``budget_gb`` (0 if none), to within
    1%: a linear fit through the two largest planned counts, then walked down until it fits
    and up while a step of 1% more still fits, planning each count it tries."""
    at = dict(planned)

    def memory(S: int) -> float:  # each count planned once
        if S not in at:
            at[S] = memory_at(S)
        return at[S]

    counts = sorted(planned)
    b = counts[-1]
    a = counts[-2] if len(counts) > 1 else (2 * b if b == 1 else b // 2)
    slope = (memory(b) - memory(a)) / (b - a)
    guess = max(1, int(b + (budget_gb - at[b]) / slope)) if slope > 0 else b
    while memory(guess) > budget_gb:
        if guess == 1:
            return 0
        guess = max(1, int(guess * 0.98))
    while memory(guess + max(1, guess // 100)) <= budget_gb:
        guess += max(1, guess // 100)
    return guess
