"""Running a (patched) model of any family on images and putting its outputs in one convention."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import nn

from .adapters import registry
from .memory.devices import model_device
from .modes import check_memory
from .patch import memory_mode, takes_host_images

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


@torch.no_grad()
def predict(
    model: nn.Module, family: str, images: torch.Tensor, dtype: str = "fp32", frame_parallel: bool = False,
    memory: str | None = None,
) -> dict[str, torch.Tensor] | None:
    """Run ``model`` on ``images [S, 3, H, W]`` (one scene) under autocast for bf16 / fp16 and
    return one scene's outputs: ``extrinsic [S,3,4]`` (world-to-camera), ``camera_to_world
    [S,4,4]``, ``points [S,H,W,3]`` (world), ``conf [S,H,W]``, and where the family has
    them ``intrinsic [S,3,3]``, ``depth [S,H,W]``, ``depth_conf`` (VGGT, VGGT-Omega, DA3)
    and ``local_points`` (pi3, Pi3X, MapAnything). With
    ``frame_parallel`` the frames are split over the ``torch.distributed`` processes
    (:func:`avggt.distributed.run`) and the outputs come back on rank 0, ``None`` elsewhere.
    ``memory`` runs this call in that memory mode (:data:`avggt.modes.MEMORY_MODES`; an
    unpatched model with its original maths), the model's own patch put back after it.

    ``images`` may be in host memory while the model is on a GPU: they are moved to the
    model's device, or, where the model reads them a chunk of frames at a time and moves
    each chunk itself (:func:`avggt.patch.takes_host_images`: VGGT, VGGT-Omega and pi3 in
    the chunked modes), left where they are, so they never take device memory whole. Autocast runs
    for the model's device."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}; got {dtype!r}")
    if memory is not None:
        check_memory(memory)
    device = model_device(model, images.device)
    amp = torch.autocast(device.type, dtype=DTYPES[dtype]) if dtype != "fp32" else contextlib.nullcontext()
    mode = contextlib.nullcontext() if memory is None else memory_mode(model, memory)
    with amp, mode:
        if not takes_host_images(model):
            images = images.to(device)
        if frame_parallel:
            from .distributed import run

            raw = run(model, *model_inputs(family, images))
        else:
            raw = model(*model_inputs(family, images))
    return None if raw is None else standardize(family, raw, images.shape[-2], images.shape[-1])


def model_inputs(family: str, images: torch.Tensor) -> tuple[Any, ...]:
    """The positional arguments of ``family``'s forward for one scene ``images [S, 3, H, W]``
    in [0, 1] (each family's convention: :attr:`avggt.adapters.Family.inputs`)."""
    return registry.family(family).inputs(images)


def standardize(family: str, raw: Any, height: int, width: int) -> dict[str, torch.Tensor]:
    """Upstream outputs (batch of one) -> the common names of :func:`predict`, in float32
    (each family's conversion: :attr:`avggt.adapters.Family.outputs`)."""
    return registry.family(family).outputs(raw, height, width)
