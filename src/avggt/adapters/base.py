"""What avggt needs to know about a model family, in one object per family."""

from __future__ import annotations

import inspect
import operator
from typing import Any, Callable

import torch
from torch import nn

from ..config import AVGGTConfig
from ..layers import OFFLINE_LAYERS, GlobalLayers
from ..memory.devices import model_device
from ..selection import Layout


class FamilyAdapter:
    """Where a family's global blocks are, which arguments its layers take, how its
    attention builds ``q, k, v``, and how a call's token layout follows from the entry
    method's inputs.

    Subclasses set ``family`` (default preset name), ``entry_method`` (the method of the
    entry module that runs the trunk), ``pos_name`` (the keyword that carries positions),
    ``block_params`` / ``attention_params`` (the parameters after ``x`` of the global blocks'
    and their attentions' forward, in order: the only ones a patched layer accepts),
    ``none_params`` (accepted only as ``None``), ``lookalikes`` (module-path fragments of
    models built the same way that the patch must refuse, with the reason) and ``layout``
    (which layers of the family's trunk are global, as refusals name what is supported).
    """

    family: str
    entry_method: str
    pos_name: str
    block_params: tuple[str, ...]
    attention_params: tuple[str, ...]
    none_params: tuple[str, ...] = ()
    attention_pos_name: str | None = None  # the keyword that carries positions to an attention, where not ``pos_name``
    lookalikes: dict[str, str] = {}
    layout: str
    frame_parallel_unsupported: tuple[str, ...] = ()  # model keywords the frame-parallel mode refuses

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        raise NotImplementedError

    def __init__(self, model: nn.Module) -> None:
        self.model = model

    def family_of(self) -> str:
        return self.family

    def entry(self) -> nn.Module:
        """The module whose ``entry_method`` runs the whole trunk."""
        raise NotImplementedError

    def global_blocks(self) -> list[nn.Module]:
        """The global-attention blocks in depth order (global index ``g``)."""
        raise NotImplementedError

    def refusal(self) -> str | None:
        """Why this model, which looks like the family, must not be patched; ``None`` if it may.

        A lookalike's module path, or a global block or attention whose forward takes a
        parameter the patched layers do not implement (a mask, a cache), is refused here,
        before anything is patched, instead of being ignored at run time; so is a trunk
        without global layers, where a patch would silently change nothing."""
        if not self.global_blocks():
            return f"its trunk has no global attention layers, so avggt has nothing to change; it supports {self.layout}"
        for module in (self.model, self.entry()):
            path = type(module).__module__.lower()
            for fragment, reason in self.lookalikes.items():
                if fragment in path:
                    return f"{type(module).__name__} comes from {type(module).__module__}: {reason}"
        for g, block in enumerate(self.global_blocks()):
            for kind, module, params in (("block", block, self.block_params), ("attention", block.attn, self.attention_params)):
                extra = [p for p in _named_parameters(type(module).forward) if p not in params]
                if extra:
                    return (
                        f"the forward of its global {kind} {g} ({type(module).__name__}) takes {', '.join(extra)}, "
                        f"which avggt's patched layers do not implement (they take x and {', '.join(params)}); "
                        "a causal or streaming variant (such as StreamVGGT) needs its own adapter"
                    )
        return None

    def attention_pos(self) -> str:
        """The keyword that carries positions to the family's attention."""
        return self.attention_pos_name or self.pos_name

    def bind(self, where: Callable[[], str], kind: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        """The positions among the arguments a patched ``kind`` received after ``x``: "block"
        (a global block), "attention" (its attention) or "frame block" (a per-frame trunk
        block run in pieces, which hands its positions, whatever they are, to its own
        forward); any argument it does not implement is refused by name.

        ``where`` names the layer for those messages; it is called only on an error, so a
        compiled forward never builds (nor guards on) a per-layer name."""
        pos_name = self.attention_pos() if kind == "attention" else self.pos_name
        return self.bound(where, kind, args, kwargs).get(pos_name)

    def bound(self, where: Callable[[], str], kind: str, args: tuple, kwargs: dict[str, Any]) -> dict[str, Any]:
        """Every argument a patched ``kind`` received after ``x``, by name (as :meth:`bind`
        checks them); a causal family's layers read its mask and cache here."""
        params = self.attention_params if kind == "attention" else self.block_params
        pos_name = self.attention_pos() if kind == "attention" else self.pos_name
        none_params = [n for n in self.none_params if not (kind == "frame block" and n == pos_name)]
        if len(args) > len(params):
            raise TypeError(f"avggt: {where()} received {len(args)} positional arguments after x; it takes (x, {', '.join(params)})")
        bound = dict(zip(params, args))
        for name, value in kwargs.items():
            if name in bound:
                raise TypeError(f"avggt: {where()} received {name!r} both by position and by keyword")
            if name not in params:
                raise ValueError(
                    f"avggt: {where()} received the argument {name!r}, which it does not implement "
                    f"(it takes x and {', '.join(params)}); refusing rather than ignoring it. "
                    f"Run the unpatched model (avggt.unpatch_model) for calls that need {name!r}"
                )
            bound[name] = value
        for name in none_params:
            if bound.get(name) is not None:
                raise ValueError(
                    f"avggt: {where()} received {name}={type(bound[name]).__name__}, which it does not implement "
                    f"(only {name}=None); refusing rather than ignoring it"
                )
        return bound

    images_name = "images"  # the entry method's first parameter, when it takes images

    def call_layout(self, args: tuple, kwargs: dict[str, Any]) -> tuple[Layout, torch.device]:
        """The layout and device of one call of the entry method; by default one on images
        ``[B, S, 3, H, W]``, its first argument, on the entry's device (the images may be in
        host memory: :func:`avggt.patch.takes_host_images`)."""
        images = args[0] if args else kwargs[self.images_name]
        if images.ndim != 5:
            raise ValueError(f"images must be [B, S, 3, H, W] at the {type(self.entry()).__name__}; got shape {tuple(images.shape)}")
        return self.image_layout(images), model_device(self.entry(), images.device)

    parts: tuple[Any, ...] = ()  # capabilities composed in (:mod:`avggt.adapters.parts`): each names its own swaps

    def extra_swaps(self, config: AVGGTConfig) -> list[tuple[nn.Module, type]]:
        """Further modules to class-swap (with these mixins) for ``config``, beyond the global
        layers: those of the family's :attr:`parts`."""
        return [swap for part in self.parts for swap in part.swaps(self, config)]

    patched_layers: GlobalLayers = OFFLINE_LAYERS  # what its global layers become once patched

    def runs_entry(self, args: tuple, kwargs: dict[str, Any]) -> bool:
        """Whether this call runs through :meth:`run_entry` even under ``"all"`` (StreamVGGT's
        calls with a cache); otherwise ``"all"`` runs upstream's method itself."""
        return False

    def run_entry(self, method: Callable[..., Any], args: tuple, kwargs: dict[str, Any], config: AVGGTConfig, memory: str) -> Any:
        """Run the entry method under the memory mode ``memory`` (``"all"`` only where
        :meth:`runs_entry` says so); a family may run a leaner equivalent."""
        return method(*args, **kwargs)

    def attention_qkv(self, attn: nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        """``q, k, v`` as ``[B, heads, N, head_dim]``, exactly as the family's attention feeds its softmax."""
        raise NotImplementedError

    def frame_parallel_refusal(self) -> str | None:
        """Why the family cannot run in the frame-parallel mode at all; ``None`` if it can."""
        return None

    def check_frame_parallel(self, args: tuple, kwargs: dict[str, Any], frames: int) -> None:
        """Raise if this call of the entry method cannot run split over shards of ``frames``."""

    def specials(self) -> int:
        """Special tokens in front of each frame's patches."""
        return self.entry().patch_start_idx

    def image_layout(self, images: torch.Tensor) -> Layout:
        """The layout of a call on ``images [B, S, 3, H, W]`` (or ``[S, 3, H, W]``)."""
        if images.ndim == 4:
            images = images.unsqueeze(0)
        B, S, _, H, W = images.shape
        return self.grid_layout(B, S, H, W, self.specials(), self.entry().patch_size)

    def grid_layout(self, batch: int, frames: int, height: int, width: int, specials: int, patch: int) -> Layout:
        if height % patch or width % patch:
            raise ValueError(
                f"image size {height}x{width} is not a multiple of the patch size {patch}; "
                f"resize the images so both sides are multiples of {patch} (for example 518x392)"
            )
        # operator.index specialises torch.compile's symbolic sizes: the layout is a constant
        # of the graph, so with dynamic shapes too a new shape compiles once, without a break.
        batch, frames, height, width = map(operator.index, (batch, frames, height, width))
        return Layout(batch=batch, frames=frames, grid=(height // patch, width // patch), specials=specials)


def first_module_with(model: nn.Module, attributes: tuple[str, ...], where: Callable[[nn.Module], bool] = lambda m: True) -> nn.Module | None:
    """The first module of ``model`` (itself included) that has every one of ``attributes`` and satisfies ``where``."""
    for module in model.modules():
        if all(hasattr(module, name) for name in attributes) and where(module):
            return module
    return None


class SearchedEntryAdapter(FamilyAdapter):
    """A family whose entry module may sit anywhere in the model (DA3's backbone,
    MapAnything's trunk): the first module with every one of ``entry_attributes`` that
    :meth:`accepts`, found once (``entry()`` is asked on every forward)."""

    entry_attributes: tuple[str, ...]

    @classmethod
    def accepts(cls, module: nn.Module) -> bool:
        return True

    @classmethod
    def find_entry(cls, model: nn.Module) -> nn.Module | None:
        return first_module_with(model, cls.entry_attributes, cls.accepts)

    @classmethod
    def matches(cls, model: nn.Module) -> bool:
        return cls.find_entry(model) is not None

    def __init__(self, model: nn.Module) -> None:
        super().__init__(model)
        self._entry = self.find_entry(model)

    def entry(self) -> nn.Module:
        return self._entry


def _named_parameters(function: Callable[..., Any]) -> list[str]:
    """Names of ``function``'s parameters after ``self`` and the tokens, ``*args`` / ``**kwargs`` left out."""
    params = list(inspect.signature(function).parameters.values())[2:]
    return [p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
