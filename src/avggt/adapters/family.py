"""What the rest of avggt knows about a model family, in one record a family, kept in the
family's own folder and listed by :mod:`avggt.adapters.registry`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import nn


@dataclass(frozen=True)
class Upstream:
    """Where a family's upstream class lives, how to install it, and its hub checkpoint."""

    module: str
    cls: str
    install: str
    hub_id: str = ""


def construct_default(cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    """An upstream class built with its defaults."""
    return cls()


@dataclass(frozen=True)
class Family:
    """One model family: its adapter (how it is recognised and patched) and memory plan,
    its upstream class, the state-dict keys that identify its checkpoints, its input and
    output conventions, its patch size and default width, and its stand-in in
    :mod:`avggt.testing` (built at the released model's size for the planner).

    ``group``: families whose configs fit each other's models (pi3 and Pi3X); the preset is
    the config file named after the family. ``inputs(images [S, 3, H, W] in [0, 1])`` is the
    forward's positional arguments for one scene; ``outputs(raw, H, W)`` puts one scene's
    outputs in avggt's names (:func:`avggt.inference.standardize`). ``construct(cls, state)``
    builds the upstream class (for a checkpoint ``state``, or random weights with ``None``).
    ``random_stand_in``: why ``--weights random`` builds the stand-in even where upstream is
    installed; ``from_folder``: a hub id or folder is loaded with ``from_pretrained``;
    ``image_tensor``: the forward takes one image tensor (not a list of views);
    ``stream_step(model, images [B, 1, 3, H, W], trunk_cache, camera_cache) -> (predictions,
    trunk_cache, camera_cache)``: one frame of a causal family's stream (:func:`avggt.stream`),
    from the empty caches ``stream_caches(model) -> (trunk_cache, camera_cache)`` (the layout
    upstream starts a stream with);
    ``stream_modes``: the modes its stream runs in, passed to ``stream_step`` as ``mode``
    (the first by default; none: it takes no mode), each with the most earlier frames its
    cache keeps (``None``: every one), which the stream planner steps past;
    ``frame_chunk``: the most frames a part of upstream's forward runs at once where it runs
    them a chunk at a time (VGGT's DPT heads: 8; 0: no part does), so that the planner
    traces frame counts of whole chunks (:func:`avggt.planning.fit.sample_counts`);
    ``global_layers``: the most global layers a released model of the family has, so that a
    ``t_early`` no model of it can take is refused before one is built."""

    name: str
    adapter: type
    memory: type
    upstream: Upstream
    key_marks: tuple[str, ...]  # a checkpoint is this family's if it has keys starting with each
    inputs: Callable[[torch.Tensor], tuple[Any, ...]]
    outputs: Callable[[Any, int, int], dict[str, torch.Tensor]]
    stand_in: str
    stand_in_sizes: dict[str, Any] = field(default_factory=dict)
    stand_in_parts: str = ""
    patch: int = 14
    width: int = 518
    group: str = ""
    construct: Callable[[type[nn.Module], dict[str, torch.Tensor] | None], nn.Module] = construct_default
    random_stand_in: str = ""
    from_folder: bool = False
    image_tensor: bool = True
    stream_step: Callable[..., tuple[Any, list, list]] | None = None
    stream_modes: dict[str, int | None] = field(default_factory=dict)
    stream_caches: Callable[[nn.Module], tuple[list, list]] | None = None
    frame_chunk: int = 0
    global_layers: int = 0

    @property
    def config_group(self) -> str:
        return self.group or self.name

    def is_upstream(self, cls: type) -> bool:
        """Whether ``cls`` is this family's upstream class (not a stand-in or a user's own)."""
        module = self.upstream.module
        return cls.__name__ == self.upstream.cls and (cls.__module__ == module or cls.__module__.startswith(module + "."))
