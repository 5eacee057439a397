"""The arguments every command shares and their checks: the options (each default said here
once), the help formatter, and the checks that refuse a bad argument or output path before any
weights are read."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import torch

from ..adapters.family import Family
from ..adapters.registry import FAMILIES, configs_for, same_group
from ..config import AVGGTConfig, available_configs

FAMILY_NAMES = list(FAMILIES)
DEFAULT_MEMORY = "heads"  # the memory mode where neither --memory nor a --config says one (in families that take it)
FALLBACK_MEMORY = "all"  # ... and in the families that do not
DEFAULT_SEED = 0  # --seed: random weights (and any random choice) the same in every run
DEFAULT_DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
DEFAULT_DTYPE = "bf16" if torch.cuda.is_available() else "fp32"


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown after each help text (not for required flags, switches and unset
    options, where "default: None" would say nothing); the epilog's examples kept as written,
    and a help text's own line breaks kept (one line a memory mode)."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        split = super()._split_lines  # not in the comprehension: it has no zero-argument super()
        return [line for part in text.splitlines() for line in split(part, width)]

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.required or action.default in (None, False) or isinstance(action.default, list) and not action.default:
            return action.help or ""
        return super()._get_help_string(action)


def add_command(sub: Any, name: str, help: str, example: str) -> argparse.ArgumentParser:
    """The subcommand ``name``: its help, and ``example`` (lines of command lines) as its epilog."""
    return sub.add_parser(name, help=help, description=help, epilog=f"example:\n  {example}", formatter_class=Formatter)


def memory_option(p: argparse.ArgumentParser, default: str) -> None:
    from ..modes import MEMORY_MODES, MODE_SUMMARIES

    modes = "\n".join(f"  {k}: {MODE_SUMMARIES[k]} ({'exact' if exact else 'lossy'})" for k, exact in MEMORY_MODES.items())
    p.add_argument("--memory", default=None, choices=list(MEMORY_MODES), help=f"memory mode (default: {default}):\n{modes}")


def t_early_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--t-early", type=int, default=None,
                   help="global layers converted to frame attention, the first ones (None: the config's or the family preset's)")


def quiet_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def seed_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help="seed of torch's generator before the model is built: --weights random gives the same model every run")


def serve_options(p: argparse.ArgumentParser, what: str = "") -> None:
    """``--host`` and ``--port`` of a served viewer."""
    p.add_argument("--host", default="127.0.0.1", help=f"{what}address to bind (127.0.0.1: this machine only; 0.0.0.0: the network)")
    p.add_argument("--port", type=int, default=8080, help=f"{what}port")


def input_options(p: argparse.ArgumentParser, what: str, max_frames: int | None = None) -> None:
    p.add_argument("--images", required=True, nargs="+", help=what)
    p.add_argument("--every", type=int, default=1, help="take every N-th frame or image")
    p.add_argument("--max-frames", type=int, default=max_frames, help="use at most this many frames or images")


def model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=FAMILY_NAMES, help="model family")
    p.add_argument("--weights", required=True,
                   help="a local .safetensors / .pt file, a Hugging Face id (owner/repo or owner/repo/file), or 'random' "
                        "(the upstream class with random weights where installed, else avggt's small stand-in)")
    p.add_argument("--device", default=DEFAULT_DEVICE, help="torch device")
    p.add_argument("--dtype", default=DEFAULT_DTYPE, choices=["fp32", "bf16", "fp16"], help="autocast dtype")
    p.add_argument("--width", type=int, default=None,
                   help="image width after resizing, a multiple of the patch size (None: 518; VGGT-Omega 512)")
    p.add_argument("--model-class", default=None, help="use this class instead of upstream's, as 'package.module:Class'")
    seed_option(p)
    quiet_option(p)


def check_device(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but CUDA is not available")


def check_output(flag: str, path: str | Path, folder: bool = False, create: bool = False) -> Path:
    """``path`` can be written: its parent folder exists (or, with ``create``, will be made
    inside a writable one) and is writable, and a file output is not a folder."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    while create and not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise FileNotFoundError(f"{flag} {path}: the folder {parent} does not exist (create it first)")
    if not os.access(parent, os.W_OK):
        raise PermissionError(f"{flag} {path}: the folder {parent} is not writable")
    if not folder and path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; give a file name")
    if folder and path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file; give a folder")
    return path


def check_distinct(outputs: dict[str, Path]) -> None:
    """No two outputs write one file (``--out same.npz --ply same.npz`` would leave neither readable)."""
    seen: dict[Path, str] = {}
    for flag, path in outputs.items():
        where = path.resolve()
        if where in seen:
            raise ValueError(f"--{seen[where]} and --{flag} both write {path}; give each output its own file")
        seen[where] = flag


def family_of(args: argparse.Namespace) -> Family:
    """``--model``'s family, ``args.width`` set to its default width where none was given and checked."""
    from ..images import check_width

    fam = FAMILIES[args.model]
    if args.width is None:
        args.width = fam.width
    check_width(args.width, fam.patch)
    return fam


def check_config(name: str, family_name: str) -> AVGGTConfig:
    """The config ``name`` (file or preset name), refused when it is for another family."""
    config = AVGGTConfig.from_file(name)
    if config.family is not None and not same_group(config.family, family_name):
        fitting = configs_for(family_name, available_configs())
        raise ValueError(f"config {name!r} is for {config.family}, but --model is {family_name}; "
                         f"configs for {family_name}: {', '.join(fitting) or 'its preset (no --config)'}")
    return config


def default_memory(fam: Family) -> str:
    """The memory mode where none is given: :data:`DEFAULT_MEMORY` where the family takes it."""
    return DEFAULT_MEMORY if DEFAULT_MEMORY in fam.memory.modes else FALLBACK_MEMORY


def memory_mode(args: argparse.Namespace, fam: Family, config: AVGGTConfig | None = None) -> str:
    """The memory mode a command runs: ``--memory``, else the ``--config``'s own, else the default;
    refused (with the modes ``fam`` takes) before the model is loaded."""
    memory = args.memory or (config.memory if config is not None else default_memory(fam))
    if memory not in fam.memory.modes:
        raise ValueError(f"--memory {memory} is not supported for {fam.name}: {fam.memory.why_not}; "
                         f"it takes {', '.join(fam.memory.modes)}")
    return memory


def check_t_early(t_early: int | None, fam: Family) -> None:
    """``--t-early`` is a layer count a model of ``fam`` can have converted (its largest
    released model's global layers: :attr:`Family.global_layers`), said before any model is built."""
    if t_early is None:
        return
    if t_early < 0:
        raise ValueError(f"--t-early must be a non-negative integer (the number of global layers converted); got {t_early}")
    if t_early > fam.global_layers:
        raise ValueError(f"--t-early {t_early} is more than {fam.name} has global layers (at most {fam.global_layers}): "
                         f"give 0..{fam.global_layers}")


def check_sampling(args: argparse.Namespace) -> None:
    from ..images import sample_frames

    try:
        sample_frames(1, args.every, args.max_frames)
    except ValueError:
        raise ValueError(f"--every and --max-frames must be positive integers; got {args.every}, {args.max_frames}") from None
