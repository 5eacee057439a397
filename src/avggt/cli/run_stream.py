"""``avggt run --stream``: a causal model a frame at a time, each frame decoded, run and
written to a frame store on disk (:class:`avggt.framestore.FrameStore`) in turn, a status line
a frame (frames/s, the cache's size), then the outputs ``run`` writes, read from the store. A
stream stopped midway (Ctrl-C, an error, a killed process) leaves its frames so far in the store."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path


from ..adapters.family import Family
from ..adapters.registry import FAMILIES
from ..config import AVGGTConfig
from .arguments import check_output
from .formatting import peak_memory
from .loading import load_model
from .outputs import exit_code, run_settings, settings_line, write_all
from .parallel import world_size
from .progress import Feedback


STREAM_MODES = sorted({mode for f in FAMILIES.values() for mode in f.stream_modes})


def check_store(path: str | Path) -> Path:
    """``--store``: a new folder, or an earlier frame store (replaced), never anything else;
    zarr installed."""
    from ..framestore import is_store, require_zarr

    require_zarr()
    path = check_output("--store", path, folder=True)
    if path.exists() and not is_store(path):
        raise ValueError(f"--store {path} exists and is not a frame store; give a new folder")
    return path


def check(args: argparse.Namespace, fam: Family) -> None:
    """``--stream`` is for a causal family, without the flags it does not implement, in one process."""
    if fam.stream_step is None:
        streaming = [f.name for f in FAMILIES.values() if f.stream_step is not None]
        raise ValueError(f"--stream runs a causal model a frame at a time ({', '.join(streaming)}); "
                         f"--model {fam.name} sees every frame at once: leave --stream out")
    if args.stream_mode is not None and args.stream_mode not in fam.stream_modes:
        accepted = f"one of {', '.join(fam.stream_modes)}" if fam.stream_modes else "none: leave --stream-mode out"
        raise ValueError(f"--stream-mode {args.stream_mode}: a {fam.name} stream takes {accepted}")
    for flag in ("compare", "colmap"):
        if getattr(args, flag):
            raise ValueError(f"--{flag} is not implemented with --stream; run without --stream for it")
    if world_size() > 1:
        raise ValueError("--stream runs in one process: a causal model's frames follow each other; run it without torchrun")


def command(args: argparse.Namespace, fam: Family, config: AVGGTConfig | None, memory: str, outputs: dict[str, Path]) -> int:
    from ..framestore import FrameStore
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
    session = stream(model, args.sigma, config=config, t_early=args.t_early, dtype=args.dtype, memory=memory,
                     mode=args.stream_mode)
    feedback.step("streaming the frames")
    store = FrameStore.create(outputs["store"], settings=json.dumps(run_settings(args, model)), overwrite=True)
    start = time.perf_counter()
    try:
        with store:
            for image, name in itertools.chain([first], frames):
                store.append({**to_numpy(session.step(image)), "images": image.float().cpu().numpy()}, name)
                rate = len(store) / (time.perf_counter() - start)  # committed at each append (flush_every 1)
                feedback.say(f"frame {len(store)} ({name}): {rate:.2f} frames/s, cache {session.cache_bytes() / 1e6:.1f} MB")
    except KeyboardInterrupt:
        feedback.close()
        print(f"avggt run: interrupted: the {len(store)} frames streamed so far are in {outputs['store']} "
              f"(avggt view {outputs['store']}); nothing else was written", file=sys.stderr)
        return 130
    seconds = time.perf_counter() - start
    count = len(store)
    print(f"wrote {outputs['store']} ({count} frames, a frame at a time)")
    failures = write_all(args, model, FrameStore.open(outputs["store"]), outputs, store.names, feedback)
    print(f"model: {what}")
    print(f"AVGGT: {settings_line(model)}, a frame a step")
    print(f"load {load_seconds:.1f} s, {count} frames in {seconds:.2f} s ({count / seconds:.2f} frames/s), "
          f"cache {session.cache_bytes() / 1e6:.1f} MB ({session.cache_bytes() / count / 1e6:.2f} MB a frame), "
          f"{peak_memory(args.device)}")
    return exit_code(failures)
