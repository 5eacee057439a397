"""``avggt run --stream``: a causal model a frame at a time, each frame decoded, run and moved
to host memory in turn, a status line a frame (frames/s, the cache's size), then the outputs
``run`` writes."""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import torch

from ..adapters.family import Family
from ..adapters.registry import FAMILIES
from ..config import AVGGTConfig
from .formatting import peak_memory
from .loading import load_model
from .outputs import exit_code, settings_line, write_all
from .parallel import world_size
from .progress import Feedback


def check(args: argparse.Namespace, fam: Family) -> None:
    """``--stream`` is for a causal family, without the flags it does not implement, in one process."""
    if fam.stream_step is None:
        streaming = [f.name for f in FAMILIES.values() if f.stream_step is not None]
        raise ValueError(f"--stream runs a causal model a frame at a time ({', '.join(streaming)}); "
                         f"--model {fam.name} sees every frame at once: leave --stream out")
    for flag in ("compare", "colmap"):
        if getattr(args, flag):
            raise ValueError(f"--{flag} is not implemented with --stream; run without --stream for it")
    if world_size() > 1:
        raise ValueError("--stream runs in one process: a causal model's frames follow each other; run it without torchrun")


def command(args: argparse.Namespace, fam: Family, config: AVGGTConfig | None, memory: str, outputs: dict[str, Path]) -> int:
    from ..images import iter_inputs
    from ..results import to_numpy
    from ..streaming import stream

    frames = iter_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    first = next(frames, None)  # a missing or unreadable input fails here, before the model loads
    if first is None:
        given = " ".join(map(str, args.images)) if isinstance(args.images, list) else args.images
        raise ValueError(f"--images {given}: no frames to stream (an empty video, or --every / --max-frames "
                         "leave none); give a video or images with at least one frame")
    feedback = Feedback(args.quiet, 3, "avggt run --stream")
    model, what, load_seconds = load_model(args, fam, feedback)
    session = stream(model, args.sigma, config=config, t_early=args.t_early, dtype=args.dtype, memory=memory)
    feedback.step("streaming the frames")
    steps: list[dict[str, torch.Tensor]] = []
    images, names = [], []
    start = time.perf_counter()
    for image, name in itertools.chain([first], frames):
        steps.append({k: v.cpu() for k, v in session.step(image).items()})
        images.append(image)
        names.append(name)
        rate = len(steps) / (time.perf_counter() - start)
        feedback.say(f"frame {len(steps)} ({name}): {rate:.2f} frames/s, cache {session.cache_bytes() / 1e6:.1f} MB")
    seconds = time.perf_counter() - start
    arrays = to_numpy({k: torch.stack([s[k] for s in steps]) for k in steps[0]})
    arrays["images"] = torch.stack(images).float().numpy()
    failures = write_all(args, model, arrays, outputs, names, feedback)
    print(f"model: {what}")
    print(f"AVGGT: {settings_line(model)}, a frame a step")
    print(f"load {load_seconds:.1f} s, {len(steps)} frames in {seconds:.2f} s ({len(steps) / seconds:.2f} frames/s), "
          f"cache {session.cache_bytes() / 1e6:.1f} MB ({session.cache_bytes() / len(steps) / 1e6:.2f} MB a frame), "
          f"{peak_memory(args.device)}")
    return exit_code(failures)
