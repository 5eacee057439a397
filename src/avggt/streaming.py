"""``avggt.stream``: a causal model (StreamVGGT, STream3R) run one frame a step with AVGGT's
small cache, its heads run on each frame as it comes, so memory stays the cache and one frame.

>>> session = avggt.stream(model, sigma=9)             # doctest: +SKIP
>>> for image in frames:                                # [3, H, W] in [0, 1]
...     out = session.step(image)                       # pose, depth, points of this frame
>>> session.cache_bytes(), session.frames               # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .adapters import registry
from .causal import cache_bytes
from .config import AVGGTConfig, Sigma
from .inference import DTYPES
from .memory.devices import model_device
from .patch import is_patched, patch_model, patched_adapter


class StreamSession:
    """One stream of frames through a patched causal model: its trunk's cache (one entry a
    global layer) and its camera head's. A step is all or nothing: it writes its entries into
    copies of the caches' lists, taken over only once the whole step (trunk, camera head,
    dense heads) has run, so a step that fails anywhere (a frame of another size, out of
    memory, Ctrl-C) leaves the session as before it, and a retry or the next frame goes on as
    if it never ran. Undoing costs nothing: a new entry is a new object, and the kept keys it
    appends are written beyond the old entry's length into shared storage
    (:func:`avggt.kernels.append_frame_keys`), so old and new are held once."""

    def __init__(self, model: nn.Module, family: str, dtype: str = "fp32", mode: str | None = None) -> None:
        self.model, self.family, self.dtype = model, registry.family(family), dtype
        self.options = {} if mode is None else {"mode": mode}  # a family with stream modes (STream3R's "causal", "window")
        self.reset()

    def reset(self) -> None:
        """Forget every frame: the next step is frame 0 of a new stream."""
        self._trunk, self._camera = self.family.stream_caches(self.model)
        self.frames = 0

    def step(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """This frame's predictions (``image [3, H, W]`` or ``[1, 3, H, W]`` in [0, 1]): as
        :func:`avggt.inference.predict` names them, for one frame (``extrinsic [3, 4]``,
        ``camera_to_world``, ``intrinsic``, ``depth [H, W]``, ``depth_conf``, ``points [H, W,
        3]``, ``conf``), in float32 on the model's device."""
        if image.ndim == 3:
            image = image[None]
        if image.ndim != 4 or image.shape[:2] != (1, 3) or not image.is_floating_point():
            raise ValueError(f"image must be one RGB frame [3, H, W] (or [1, 3, H, W]) of floats in [0, 1]; "
                             f"got {tuple(image.shape)}, {image.dtype}")
        device = model_device(self.model, image.device)
        amp = torch.autocast(device.type, dtype=DTYPES[self.dtype]) if self.dtype != "fp32" else contextlib.nullcontext()
        images = image.to(device)[:, None]  # [B=1, S=1, 3, H, W]
        with torch.no_grad(), amp:
            raw, trunk, camera = self.family.stream_step(self.model, images, _lists(self._trunk), _lists(self._camera), **self.options)
        out = {name: value[0] for name, value in self.family.outputs(raw, *image.shape[-2:]).items()}
        self._trunk, self._camera, self.frames = trunk, camera, self.frames + 1  # the step has run whole: taken over
        return out

    def cache_bytes(self) -> int:
        """Bytes the stream's caches hold now (the trunk's and the camera head's), measured from their tensors."""
        return cache_bytes(self._trunk) + cache_bytes(self._camera)

    def trunk_cache_bytes(self) -> int:
        """Bytes of the trunk's cache alone (what AVGGT shrinks)."""
        return cache_bytes(self._trunk)


def _lists(cache: list) -> list:
    """A copy of a cache's nested lists, their entries (tensors, :class:`LayerCache`) shared:
    what a family's step writes its new entries into, the session's own left as they were."""
    return [_lists(part) if isinstance(part, list) else part for part in cache]


def stream(
    model: nn.Module, sigma: Sigma | None = None, *, config: AVGGTConfig | str | Path | None = None, dtype: str = "fp32",
    mode: str | None = None, **settings: Any,
) -> StreamSession:
    """A :class:`StreamSession` of ``model`` (a causal model with heads: StreamVGGT, STream3R),
    patched with ``sigma``, ``config`` and the other :func:`avggt.patch_model` keywords; a
    model already patched is used as it is when none is given (``sigma=1, t_early=0`` streams
    upstream's own numbers). ``dtype``: ``"fp32"``, or ``"bf16"`` / ``"fp16"`` autocast.
    ``mode``: one of the family's stream modes (STream3R: ``"causal"``, the default, or
    ``"window"``); a family without them takes none."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}; got {dtype!r}")
    adapter = patched_adapter(model) or registry.detect(model)  # refused before anything is patched
    fam = registry.family(adapter.family_of())
    if fam.stream_step is None:
        raise ValueError(f"avggt.stream runs a causal model one frame a step (StreamVGGT); {type(model).__name__} is a "
                         f"{fam.name} model, which sees every frame at once: run it with avggt.inference.predict")
    if adapter.model is not model or not hasattr(model, "camera_head"):
        raise ValueError(f"avggt.stream needs the whole {fam.upstream.cls} (its aggregator and heads), patched as a "
                         f"whole; got {getattr(type(model), '_avggt_parent', type(model)).__name__}")
    if mode is not None and mode not in fam.stream_modes:
        raise ValueError(f"mode must be one of {list(fam.stream_modes)} for a {fam.name} stream; got {mode!r}"
                         if fam.stream_modes else f"a {fam.name} stream takes no mode; got mode={mode!r}")
    if sigma is not None or config is not None or settings or not is_patched(model):
        patch_model(model, sigma, config=config, **settings)
    return StreamSession(model, fam.name, dtype, mode if mode is not None else next(iter(fam.stream_modes), None))
