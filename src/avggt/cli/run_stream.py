"""``avggt run --stream``: a causal model a frame at a time, each frame decoded, run and
written to a frame store on disk (:class:`avggt.framestore.FrameStore`) in turn, a status line
a frame (frames/s, the cache's size), then the outputs ``run`` writes, read from the store. A
stream stopped midway (Ctrl-C, an error, a killed process) leaves its frames so far in the store;
a frame that cannot be used stops it there or is skipped (``--bad-frames``); ``--view`` shows the
scene growing in a browser (:class:`avggt.viewer.LiveScene`)."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import torch

from ..adapters.family import Family
from ..adapters.registry import FAMILIES
from ..config import AVGGTConfig
from .arguments import check_output
from .formatting import peak_memory
from .loading import load_model
from .outputs import exit_code, run_settings, settings_line, write_all
from .parallel import world_size
from .progress import Feedback

if TYPE_CHECKING:
    from ..streaming import StreamSession
    from ..viewer import LiveScene


STREAM_MODES = sorted({mode for f in FAMILIES.values() for mode in f.stream_modes})
BAD_FRAMES = ("stop", "skip")  # --bad-frames: what a frame that cannot be used midway does to the stream
STREAM_FLAGS = {"store": "--store", "stream_mode": "--stream-mode", "bad_frames": "--bad-frames", "view": "--view"}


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
    if args.compare:
        raise ValueError("--compare is not implemented with --stream; run without --stream for it")
    if world_size() > 1:
        raise ValueError("--stream runs in one process: a causal model's frames follow each other; run it without torchrun")
    if args.view:
        from ..viewer import require_viser

        require_viser()


def refuse_stream_flags(args: argparse.Namespace) -> None:
    """The flags only a stream takes, refused by name without ``--stream``."""
    for key, flag in STREAM_FLAGS.items():
        if getattr(args, key) not in (None, False):
            shown = flag if getattr(args, key) is True else f"{flag} {getattr(args, key)}"
            after = " (avggt view OUT serves a finished run's result)" if key == "view" else ""
            raise ValueError(f"{shown} is for a stream: add --stream, or leave {flag} out{after}")


def command(args: argparse.Namespace, fam: Family, config: AVGGTConfig | None, memory: str, outputs: dict[str, Path]) -> int:
    from ..images import BadFrame, iter_inputs
    from ..streaming import stream

    feedback = Feedback(args.quiet, 3, "avggt run --stream")
    skipped: list[str] = []

    def skip(name: str, why: str) -> None:
        skipped.append(name)
        feedback.warn(f"avggt run: warning: skipped frame {name}: {why}")

    frames = iter_inputs(args.images, args.width, fam.patch, args.every, args.max_frames,
                         skip if args.bad_frames == "skip" else None)
    try:
        first = next(frames, None)  # a missing or unreadable input fails here, before the model loads
    except BadFrame as err:
        raise ValueError(f"{err}; nothing was streamed ({SKIP_HINT})") from None
    if first is None:
        given = " ".join(map(str, args.images))
        why = f"all {len(skipped)} frames were skipped" if skipped else "an empty video, or --every / --max-frames leave none"
        raise ValueError(f"--images {given}: no frames to stream ({why}); give a video or images with at least one frame")
    model, what, load_seconds = load_model(args, fam, feedback)
    session = stream(model, args.sigma, config=config, t_early=args.t_early, dtype=args.dtype, memory=memory,
                     mode=args.stream_mode)
    live = None
    if args.view:
        from ..viewer import LiveScene

        live = LiveScene(args.host, args.port)
    try:
        return _stream(args, model, what, load_seconds, session, itertools.chain([first], frames), outputs, feedback,
                       skipped, live)
    finally:
        if live is not None:
            live.stop()


SKIP_HINT = "--bad-frames skip streams past such frames"


def _stream(args: argparse.Namespace, model: torch.nn.Module, what: str, load_seconds: float, session: StreamSession,
            frames: Iterator[tuple[torch.Tensor, str]], outputs: dict[str, Path], feedback: Feedback, skipped: list[str],
            live: LiveScene | None) -> int:
    """Each frame stepped, written to the store (and shown live); then the outputs, read from the store."""
    from ..framestore import FrameStore
    from ..images import BadFrame
    from ..results import to_numpy

    feedback.step("streaming the frames")
    store = FrameStore.create(outputs["store"], settings=json.dumps(run_settings(args, model)), overwrite=True)

    def kept() -> str:
        return f"the {len(store)} frames streamed so far are in {outputs['store']} (avggt view {outputs['store']})"

    start = time.perf_counter()
    stopped = None
    try:
        with store:
            for image, name in frames:
                frame = {**to_numpy(session.step(image)), "images": image.float().cpu().numpy()}
                store.append(frame, name)
                if live is not None:
                    live.add_frame(frame, name)
                rate = len(store) / (time.perf_counter() - start)  # committed at each append (flush_every 1)
                feedback.say(f"frame {len(store)} ({name}): {rate:.2f} frames/s, cache {session.cache_bytes() / 1e6:.1f} MB")
    except BadFrame as err:
        stopped = err
    except KeyboardInterrupt:
        feedback.close()
        print(f"avggt run: interrupted: {kept()}; nothing else was written", file=sys.stderr)
        return 130
    except Exception:
        feedback.close()
        print(f"avggt run: {kept()}; the stream stopped at the error below", file=sys.stderr)
        raise
    seconds = time.perf_counter() - start
    count = len(store)
    passed = f"; {len(skipped)} skipped: {', '.join(skipped[:5])}{', ...' if len(skipped) > 5 else ''}" if skipped else ""
    print(f"wrote {outputs['store']} ({count} frames, a frame at a time{passed})")
    failures = write_all(args, model, FrameStore.open(outputs["store"]), outputs, store.names, feedback)
    if stopped is not None:
        failures.append(f"the stream stopped at {stopped}: the outputs hold the {count} frames before it ({SKIP_HINT})")
    print(f"model: {what}")
    print(f"AVGGT: {settings_line(model)}, a frame a step")
    print(f"load {load_seconds:.1f} s, {count} frames in {seconds:.2f} s ({count / seconds:.2f} frames/s), "
          f"cache {session.cache_bytes() / 1e6:.1f} MB ({session.cache_bytes() / count / 1e6:.2f} MB a frame), "
          f"{peak_memory(args.device)}")
    code = exit_code(failures)
    if live is not None:
        from ..viewer import until_ctrl_c

        print(f"avggt run: the viewer shows the {count} frames until Ctrl-C", file=sys.stderr, flush=True)
        until_ctrl_c()
    return code
