"""AVGGT settings: the config dataclass, the sigma-to-stride mapping and the config files.

Presets and the paper's ablation rows live as JSON files in ``configs/`` (shipped inside the
wheel as ``avggt/configs``); a family's preset is the file named after it
(:func:`avggt.adapters.registry.get_preset`), so the files are the one source of truth.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

from .kernels import BACKENDS, MEAN_WEIGHTS
from .modes import check_memory
from .selection import selection_rules

EARLY_MODES = ("frame", "mean")

Sigma = Union[int, tuple[int, int]]


def sigma_to_strides(sigma: Sigma) -> tuple[int, int]:
    """Map ``sigma`` to grid strides ``(s_h, s_w)``.

    An int is factorised as squarely as possible with ``s_h <= s_w`` (1 -> (1, 1),
    2 -> (1, 2), 4 -> (2, 2), 6 -> (2, 3), 9 -> (3, 3), as in the paper); a pair is taken as is.
    """
    if isinstance(sigma, (list, tuple)) and len(sigma) == 2 and all(_is_pos_int(s) for s in sigma):
        return int(sigma[0]), int(sigma[1])
    if _is_pos_int(sigma):
        s_h = max(d for d in range(1, math.isqrt(sigma) + 1) if sigma % d == 0)
        return s_h, sigma // s_h
    raise ValueError(
        f"sigma must be a positive int (1, 2, 4, 6, 9 as in the paper, or any other) "
        f"or a pair (s_h, s_w) of positive ints; got {sigma!r}"
    )


def _is_pos_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x > 0


def _check_choice(name: str, value: Any, accepted: tuple) -> None:
    if value not in accepted:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, accepted))}; got {value!r}")


@dataclass(frozen=True)
class AVGGTConfig:
    """Everything that decides what a patched model computes.

    ``t_early`` and ``keep_first_frame`` may stay ``None``: :meth:`resolve` fills them from
    the model family's preset. ``t_end=None`` converts no late layers. ``family`` names the
    family the config is for (checked against the model by the registry).
    ``memory`` is a memory mode of :data:`avggt.modes.MEMORY_MODES` (``"heads"`` keeps only
    the trunk outputs the heads read; ``"chunked"`` and the modes after it also compute in
    pieces of ``chunk_tokens`` tokens and ``chunk_frames`` frames).
    ``early="mean"`` runs the converted layers as G2M (one mean key/value for the whole
    sequence) instead of frame attention; ``selection_seed`` seeds ``selection="random"``.
    """

    sigma: Sigma = 4
    t_early: int | None = None
    t_end: int | None = None
    keep_first_frame: bool | None = None
    diagonal: bool = True
    mean: bool = True
    mean_weight: str = "single"
    backend: str = "auto"
    selection: str = "grid"
    selection_seed: int = 0
    early: str = "frame"
    memory: str = "all"
    chunk_tokens: int = 8192
    chunk_frames: int = 8
    family: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.sigma, list):
            object.__setattr__(self, "sigma", tuple(self.sigma))
        sigma_to_strides(self.sigma)
        for name in ("t_early", "t_end"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"{name} must be a non-negative int or None; got {value!r}")
        for name in ("keep_first_frame", "diagonal", "mean"):
            value = getattr(self, name)
            if not isinstance(value, bool) and not (name == "keep_first_frame" and value is None):
                raise ValueError(f"{name} must be True or False; got {value!r}")
        _check_choice("mean_weight", self.mean_weight, MEAN_WEIGHTS)
        _check_choice("backend", self.backend, BACKENDS)
        _check_choice("selection", self.selection, selection_rules())
        check_memory(self.memory)
        for name in ("chunk_tokens", "chunk_frames"):
            if not _is_pos_int(getattr(self, name)):
                raise ValueError(f"{name} must be a positive int; got {getattr(self, name)!r}")
        _check_choice("early", self.early, EARLY_MODES)
        if not isinstance(self.selection_seed, int) or isinstance(self.selection_seed, bool):
            raise ValueError(f"selection_seed must be an int; got {self.selection_seed!r}")
        if self.family is not None and not (isinstance(self.family, str) and self.family):
            raise ValueError(f"family must be a family name or None; got {self.family!r}")

    @property
    def strides(self) -> tuple[int, int]:
        return sigma_to_strides(self.sigma)

    def replace(self, **changes: Any) -> "AVGGTConfig":
        return dataclasses.replace(self, **changes)

    def resolve(self, family: str, num_global: int, preset: "AVGGTConfig") -> "AVGGTConfig":
        """For a model of ``family`` with ``num_global`` global layers: unset fields filled from
        the family's ``preset`` (its ``t_early`` set), layer indices checked against the model."""
        cfg = self.replace(
            family=family,
            t_early=preset.t_early if self.t_early is None else self.t_early,
            keep_first_frame=preset.keep_first_frame if self.keep_first_frame is None else self.keep_first_frame,
        )
        if cfg.t_early > num_global:
            raise ValueError(f"t_early must be in 0..{num_global} (the model has {num_global} global layers); got {cfg.t_early}")
        if cfg.t_end is not None and cfg.t_end >= num_global:
            raise ValueError(f"t_end must be in 0..{num_global - 1} or None (the model has {num_global} global layers); got {cfg.t_end}")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        if isinstance(out["sigma"], tuple):
            out["sigma"] = list(out["sigma"])
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AVGGTConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in data.items() if k != "description"}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; accepted: {sorted(fields)} (and 'description')")
        return cls(**data)

    @classmethod
    def from_file(cls, path_or_name: str | Path) -> "AVGGTConfig":
        """Read a JSON config: a path, or the name of a file in ``configs/`` (``"vggt_avggt4"``)."""
        path = config_path(path_or_name)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"config file {path} is not valid JSON: {err}") from None
        return cls.from_dict(data)


def configs_dir() -> Path:
    """The folder of shipped config files (inside the wheel, or ``configs/`` of a checkout)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "configs", here.parents[1] / "configs"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("avggt's configs folder is missing from this installation")


def available_configs() -> list[str]:
    return sorted(p.stem for p in configs_dir().glob("*.json"))


def config_path(path_or_name: str | Path) -> Path:
    path = Path(path_or_name)
    if path.is_file():
        return path
    named = configs_dir() / f"{Path(path_or_name).stem}.json"
    if path.suffix in ("", ".json") and path.parent == Path(".") and named.is_file():
        return named
    raise FileNotFoundError(f"config {str(path_or_name)!r} is neither a file nor one of {available_configs()}")
