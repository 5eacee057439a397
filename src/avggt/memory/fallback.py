"""The one rule for when a memory mode runs a model as upstream's instead: a patched
forward, its chunked pieces, the trunk loops and the host-images check all ask here."""

from __future__ import annotations

import warnings

import torch
from torch import nn

from ..modes import CHUNKED_MODES


def effective_memory(module: nn.Module, memory: str) -> str:
    """The mode ``module`` runs under when ``memory`` was asked for: the chunked modes write
    tensors in place and compute in pieces, so they run as ``"heads"`` with gradients enabled
    (in-place writes would break the graph); in training mode every mode runs upstream's
    forward (``"all"``), as a training step expects."""
    if module.training:
        return "all"
    if memory in CHUNKED_MODES and torch.is_grad_enabled():
        return "heads"
    return memory


def warn_fallback(module: nn.Module, memory: str) -> None:
    """Warn (once for each reason, Python's default filter) that ``memory`` falls back for
    this call of ``module``."""
    used = effective_memory(module, memory)
    if used == memory:
        return
    why = "the model is in training mode (model.train())" if module.training else "gradients are enabled"
    fix = "call model.eval()" if module.training else "run it under torch.no_grad() or torch.inference_mode()"
    warnings.warn(f"avggt: memory={memory!r} runs as {used!r} because {why}; {fix} for its savings", stacklevel=3)
