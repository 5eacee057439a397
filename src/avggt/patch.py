"""``patch_model`` / ``unpatch_model``: AVGGT in place, by swapping module classes.

As in tomesd, each touched module gets a generated subclass of its own class (remembering
the parent), so parameters, buffers and ``state_dict`` keys never change and unpatching
restores the original classes exactly. Three kinds of module are swapped:

- the *entry* module (VGGT's aggregator, pi3's top module), whose trunk-running method
  records the call's token layout in thread-local state (:mod:`avggt.context`), so
  concurrent calls of one model on different shapes (threads) never share layout state,
  and ``torch.compile`` traces it;
- global blocks with ``g < t_early`` or ``g > t_end`` (G2F): run per frame (or, with
  ``early="mean"``, their attention swapped for G2M's single mean key);
- the attention of every other global block (SGA): the same q/k/v and projection, with the
  softmax of :func:`avggt.kernels.subsampled_attention`.

Every patched forward takes exactly the arguments its family's adapter lists and refuses
any other (a mask, a bias, a cache) by name, since it would otherwise ignore it. What
the swapped layers compute is in :mod:`avggt.layers`; the family facts in :mod:`avggt.adapters`.
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from pathlib import Path
from typing import Iterator

from torch import nn

from .adapters.registry import detect, family, get_preset, memory_plan, resolve_config
from .config import AVGGTConfig, Sigma
from .memory.fallback import effective_memory
from .modes import CHUNKED_MODES, check_memory
from .patch_state import INDEX_ATTR, NAME_ATTR, STATE_ATTR, PatchState, entry_mixin, state_of

_CLASSES: dict[tuple[type, type], type] = {}
_ENTRY_MIXINS: dict[str, type] = {}


def _swap(module: nn.Module, mixin: type, state: PatchState, index: int | None = None, name: str = "") -> None:
    parent = type(module)
    key = (parent, mixin)
    if key not in _CLASSES:
        # the name says what the swap made of the module: AVGGT<mixin>_<upstream class>
        _CLASSES[key] = type(f"AVGGT{mixin.__name__.lstrip('_')}_{parent.__name__}", (mixin, parent), {"_avggt_parent": parent})
    state.swapped.append((module, parent))
    module.__class__ = _CLASSES[key]
    setattr(module, STATE_ATTR, state)
    if index is not None:
        setattr(module, INDEX_ATTR, index)
        setattr(module, NAME_ATTR, name)


def _base_config(config: AVGGTConfig | str | Path | None, family: str) -> AVGGTConfig:
    if config is None:
        return get_preset(family)
    if isinstance(config, AVGGTConfig):
        return config
    if isinstance(config, (str, Path)):
        return AVGGTConfig.from_file(config)
    raise TypeError(f"config must be an AVGGTConfig, a config file path or a name in configs/; got {type(config).__name__}")


def patch_model(
    model: nn.Module,
    sigma: Sigma | None = None,
    *,
    config: AVGGTConfig | str | Path | None = None,
    t_early: int | None = None,
    t_end: int | None = None,
    keep_first_frame: bool | None = None,
    diagonal: bool | None = None,
    mean: bool | None = None,
    mean_weight: str | None = None,
    backend: str | None = None,
    selection: str | None = None,
    early: str | None = None,
    memory: str | None = None,
    chunk_tokens: int | None = None,
    chunk_frames: int | None = None,
    keep_intermediates: str | None = None,
) -> nn.Module:
    """Make ``model`` (VGGT or its Aggregator, VGGT-Omega, Pi3, Pi3X, Depth Anything 3,
    MapAnything: :data:`avggt.adapters.FAMILIES`) an AVGGT model in place and return it.

    Settings come from ``config`` (an :class:`AVGGTConfig`, a JSON path or a name in
    ``configs/``; by default the family's preset), then from the keywords that are not
    ``None``. ``memory`` picks a memory mode of :data:`avggt.modes.MEMORY_MODES` ("all",
    "heads", "chunked", "offload", "bf16"); ``sigma=1, t_early=0`` with a memory mode runs
    the original maths with its savings. ``keep_intermediates`` is the older name of
    ``memory`` ("all" / "heads"). A model patched before is unpatched first, so its family
    and plan are read from its own classes; bad settings raise and leave the earlier patch.
    """
    if keep_intermediates is not None:
        if memory is not None and memory != keep_intermediates:
            raise ValueError(f"keep_intermediates is the older name of memory; got both ({keep_intermediates!r}, {memory!r})")
        if keep_intermediates not in ("all", "heads"):
            raise ValueError(f"keep_intermediates must be one of 'all', 'heads' (or pass memory=); got {keep_intermediates!r}")
        memory = keep_intermediates
    if not isinstance(model, nn.Module):
        detect(model)  # the TypeError that names what is accepted
    before, target = patch_config(model), patched_model(model)
    unpatch_model(model)  # before anything is looked at: an earlier patch's swapped classes would mislead detection and plans
    try:
        adapter = detect(model)
        fam = family(adapter.family_of())
        blocks = adapter.global_blocks()
        overrides = dict(
            sigma=sigma, t_early=t_early, t_end=t_end, keep_first_frame=keep_first_frame, diagonal=diagonal,
            mean=mean, mean_weight=mean_weight, backend=backend, selection=selection, early=early,
            memory=memory, chunk_tokens=chunk_tokens, chunk_frames=chunk_frames,
        )
        cfg = _base_config(config, fam.name).replace(**{k: v for k, v in overrides.items() if v is not None})
        cfg = resolve_config(cfg, fam.name, len(blocks))
        plan = memory_plan(adapter)
        memory_swaps = plan.swaps(cfg.memory)
        if (reason := adapter.patched_layers.refusal(cfg)) is not None:
            raise ValueError(f"avggt cannot patch {type(model).__name__} ({fam.name}) with this setting: {reason}")
    except Exception:
        if before is not None:  # refused: the earlier patch stays as it was
            patch_model(target, config=before)
        raise

    names = {id(m): name for name, m in model.named_modules()}
    state = PatchState(cfg, adapter, plan)
    for module, mixin in memory_swaps:  # first, so the AVGGT layers wrap the chunked blocks
        _swap(module, mixin, state)
    entry = adapter.entry()
    method = adapter.entry_method
    _swap(entry, _ENTRY_MIXINS.setdefault(method, entry_mixin(method)), state)
    layers = adapter.patched_layers
    for g, block in enumerate(blocks):
        converted = g < cfg.t_early or (cfg.t_end is not None and g > cfg.t_end)
        if converted and cfg.early == "mean":
            _swap(block.attn, layers.mean, state, g, names[id(block.attn)])
        elif converted:
            _swap(block, layers.frame, state, g, names[id(block)])
        else:
            _swap(block.attn, layers.subsampled, state, g, names[id(block.attn)])
    for module, mixin in adapter.extra_swaps(cfg):
        _swap(module, mixin, state)
    return model


def unpatch_model(model: nn.Module) -> nn.Module:
    """Undo :func:`patch_model` on ``model`` (a no-op if it is not patched) and return it."""
    states = {id(s): s for m in model.modules() if (s := state_of(m)) is not None}
    for state in states.values():
        for module, parent in reversed(state.swapped):
            module.__class__ = parent
            for attr in (STATE_ATTR, INDEX_ATTR, NAME_ATTR):
                module.__dict__.pop(attr, None)
    return model


def is_patched(model: nn.Module) -> bool:
    """Whether ``model`` or any of its submodules carries an avggt patch."""
    return any(state_of(m) is not None for m in model.modules())


def patched_model(model: nn.Module) -> nn.Module | None:
    """The module ``patch_model`` was given for the patch on ``model`` (``model`` itself, or
    a part of it such as VGGT's aggregator); ``None`` if it is not patched."""
    for m in model.modules():
        if (state := state_of(m)) is not None:
            return state.adapter.model
    return None


def patched_adapter(model: nn.Module):
    """The family adapter of the patch on ``model`` (:mod:`avggt.adapters`), or ``None`` if it is not patched."""
    for m in model.modules():
        if (state := state_of(m)) is not None:
            return state.adapter
    return None


def patch_config(model: nn.Module) -> AVGGTConfig | None:
    """The resolved config of the patch on ``model``, or ``None`` if it is not patched."""
    for m in model.modules():
        if (state := state_of(m)) is not None:
            return state.config
    return None


def takes_host_images(model: nn.Module) -> bool:
    """Whether ``model``, as patched, reads its input images a chunk of frames at a time and
    moves each chunk to its device itself, so that a caller may leave them in host memory:
    in the chunked modes (as :func:`avggt.memory.fallback.effective_memory` runs them now),
    where the family's memory plan reads them so and the patch covers the whole model."""
    state = next((s for m in model.modules() if (s := state_of(m)) is not None), None)
    if state is None or state.adapter.model is not model:
        return False
    memory = effective_memory(model, state.config.memory)
    return memory in CHUNKED_MODES and state.plan.frames_from_host(memory)


_MODE_LOCKS: "weakref.WeakKeyDictionary[nn.Module, threading.RLock]" = weakref.WeakKeyDictionary()
_LOCKS_LOCK = threading.Lock()


def patch_lock(model: nn.Module) -> threading.RLock:
    """The lock of ``model``'s patch for callers that patch it for one call and back
    (:func:`memory_mode`, :func:`avggt.distributed.run`): one such call at a time."""
    with _LOCKS_LOCK:
        return _MODE_LOCKS.setdefault(model, threading.RLock())


@contextlib.contextmanager
def memory_mode(model: nn.Module, memory: str) -> Iterator[nn.Module]:
    """Run ``model`` under ``memory`` for the duration of the block, then put back how it was
    patched (or unpatched): an unpatched model runs its original maths (``sigma=1,
    t_early=0``), a patched one keeps its settings. A model already in ``memory`` is left
    as it is. Otherwise the model is patched anew and back after: a mode is the set of
    classes swapped into the model, so a compiled graph of it is not reused, and one model
    runs one such block at a time (a lock per model makes a second thread wait)."""
    check_memory(memory)
    before = patch_config(model)
    if before is not None and before.memory == memory:
        yield model
        return
    with patch_lock(model):
        target = patched_model(model) or model
        before = patch_config(model)
        settings = dict(config=before) if before is not None else dict(sigma=1, t_early=0)
        patch_model(target, memory=memory, **settings)
        try:
            yield model
        finally:
            unpatch_model(target)
            if before is not None:
                patch_model(target, config=before)
