"""The registry of model families: every family's record (:class:`~.family.Family`, in its
folder), found by name, by a model's structure, or by a checkpoint's keys; and each
family's preset. The configuration, loading, inference, planning and the command line read
their family facts here."""

from __future__ import annotations

import math

from torch import nn

from ..config import AVGGTConfig
from .base import FamilyAdapter
from .da3 import FAMILY as DA3
from .family import Family
from .mapanything import FAMILY as MAPANYTHING
from .pi3 import PI3, PI3X
from .stream3r import FAMILY as STREAM3R
from .streamvggt import FAMILY as STREAMVGGT
from .vggt import FAMILY as VGGT
from .vggt_omega import FAMILY as VGGT_OMEGA
from .worldmirror import FAMILY as WORLDMIRROR

FAMILIES: dict[str, Family] = {f.name: f for f in (VGGT, PI3, PI3X, VGGT_OMEGA, DA3, MAPANYTHING, STREAMVGGT, STREAM3R, WORLDMIRROR)}
# A causal family's aggregator is VGGT's with causal layers: the causal ones are asked first, so VGGT's adapter sees only the rest
ADAPTERS: tuple[type[FamilyAdapter], ...] = tuple(f.adapter for f in sorted(FAMILIES.values(), key=lambda f: f.stream_step is None))
DEFAULT_FAMILY = VGGT.name  # what the command line and the planner run when no family is named
SUPPORTED = ("a VGGT (or its Aggregator), StreamVGGT, STream3R, VGGT-Omega, Pi3, Pi3X, Depth Anything 3, MapAnything or "
             "WorldMirror model")
# Families without a calibrated t_early convert VGGT's share of its global layers (9 of 24),
# rounded half up: a starting point; `avggt analyze` calibrates it on real weights.
T_EARLY_SHARE = 9 / 24


def family(name: str) -> Family:
    """The family called ``name``, or a clear error listing the accepted names."""
    if name not in FAMILIES:
        raise ValueError(f"model must be one of {', '.join(FAMILIES)}; got {name!r}")
    return FAMILIES[name]


def detect(model: nn.Module) -> FamilyAdapter:
    """The adapter for ``model``, found by structure (duck typing), so no upstream package is imported."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, {SUPPORTED}; got {type(model).__name__}")
    for adapter in ADAPTERS:
        if adapter.matches(model):
            found = adapter(model)
            reason = found.refusal()
            if reason is not None:
                raise TypeError(f"{type(model).__name__} looks like a {found.family_of()} model but avggt refuses it: {reason}")
            return found
    raise TypeError(
        f"model must be {SUPPORTED}; got {type(model).__name__}, which has none of their structures "
        "('aggregator.global_blocks', 'aggregator.inter_frame_blocks', a 'decoder' with 'decode', a DINOv2 "
        "backbone with 'alt_start', 'self_attention_blocks')"
    )


def same_group(a: str, b: str) -> bool:
    """Whether a config of family ``a`` fits a model of family ``b`` (pi3's fit Pi3X's)."""
    return family(a).config_group == family(b).config_group


def configs_for(name: str, available: list[str]) -> list[str]:
    """The config names among ``available`` whose family's configs fit ``name``'s models (by
    the family named first in the file name, the longest that fits)."""
    names = sorted(FAMILIES, key=len, reverse=True)
    owner = lambda config: next((f for f in names if config == f or config.startswith(f + "_")), None)  # noqa: E731
    return [c for c in available if (o := owner(c)) is not None and same_group(o, name)]


def get_preset(name: str) -> AVGGTConfig:
    """The paper's default setting for the family ``name`` (its config file, ``configs/NAME.json``)."""
    if name not in FAMILIES:
        raise ValueError(f"family must be one of {', '.join(map(repr, FAMILIES))}; got {name!r}")
    return AVGGTConfig.from_file(name)


def resolve_config(config: AVGGTConfig, name: str, num_global: int) -> AVGGTConfig:
    """``config`` for a model of family ``name`` with ``num_global`` global layers: unset
    fields filled from the family's preset (a preset without ``t_early`` takes
    :data:`T_EARLY_SHARE` of the global layers), layer indices checked against the model."""
    if config.family is not None:
        if config.family not in FAMILIES:
            raise ValueError(f"config family must be one of {', '.join(map(repr, FAMILIES))}; got {config.family!r}")
        if not same_group(config.family, name):
            raise ValueError(f"config is for family {config.family!r} but the model is {name!r}")
    preset = get_preset(name)
    t_early = preset.t_early if preset.t_early is not None else math.floor(T_EARLY_SHARE * num_global + 0.5)
    return config.resolve(name, num_global, preset.replace(t_early=t_early))


def checkpoint_family(keys: list[str]) -> str | None:
    """The family whose key marks ``keys`` carry (the most specific one), or ``None``."""
    prefix = checkpoint_prefix(keys)
    keys = [k[len(prefix):] for k in keys]
    found = [f for f in FAMILIES.values() if all(any(k.startswith(m) for k in keys) for m in f.key_marks)]
    return max(found, key=lambda f: len(f.key_marks)).name if found else None


def checkpoint_prefix(keys: list[str]) -> str:
    """``"model."`` when every key carries it (Depth Anything 3's hub checkpoints wrap the net)."""
    return "model." if keys and all(k.startswith("model.") for k in keys) else ""


def check_checkpoint_family(keys: list[str], name: str, source: str) -> None:
    """Refuse a checkpoint whose keys identify another family, naming it (pi3 and pi3x count as
    one; keys that carry ``name``'s marks too, as StreamVGGT's carry VGGT's, are ``name``'s)."""
    found = checkpoint_family(keys)
    prefix = checkpoint_prefix(keys)
    if all(any(k[len(prefix):].startswith(m) for k in keys) for m in family(name).key_marks):
        return
    if found is not None and not same_group(found, name):
        mark = FAMILIES[found].key_marks[0]
        raise ValueError(f"weights {source!r} are a {found} checkpoint (keys such as '{mark}*'), not {name}: "
                         f"run with --model {found}")


def memory_plan(adapter: FamilyAdapter):
    """The memory plan of ``adapter``'s family (:attr:`~.family.Family.memory`), for its model."""
    return family(adapter.family_of()).memory(adapter)
