"""``avggt run``: a user's model patched with AVGGT on images or a video; its outputs written
(``--stream``: :mod:`.run_stream`)."""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import torch

from ..adapters.family import Family
from ..bench import Measurement, describe_deviation, measure_in_turns, round_speedups
from ..config import AVGGTConfig, available_configs, sigma_to_strides
from ..weights import RANDOM
from . import run_stream
from .arguments import (DEFAULT_MEMORY, add_command, check_config, check_device, check_distinct, check_output, check_sampling,
                        check_t_early, family_of, input_options, memory_mode, memory_option, model_options, serve_options,
                        t_early_option)
from .formatting import peak_memory, table
from .run_stream import BAD_FRAMES, STREAM_MODES
from .loading import load_model
from .outputs import exit_code, settings_line, write_all
from .parallel import frame_parallel, is_lead
from .progress import Feedback

EXAMPLE = ("avggt run --model vggt --weights facebook/VGGT-1B --images photos/ --preview preview.png --compare\n"
           "  avggt run --model pi3 --weights random --images clip.mp4 --every 10 --max-frames 30\n"
           "  avggt run --model da3 --weights model.safetensors --images photos/*.jpg --ply points.ply --glb scene.glb")
FILE_OUTPUTS = ("ply", "preview", "glb")  # outputs of one file each beside --out (--colmap writes a folder)
SPREAD_CAVEAT = 1.25  # --compare: rounds whose speedups differ by more than this factor get a caveat
SHORT_FORWARD_S = 0.5  # --compare: a forward shorter than this is timed with a caveat (overheads dominate it)


def add_to(sub: Any) -> None:
    p = add_command(sub, "run", "run a model patched with AVGGT on images or a video; write its outputs", EXAMPLE)
    model_options(p)
    input_options(p, "a folder of images, image files, a glob pattern or one video (.mp4, .mov, ...)")
    p.add_argument("--sigma", type=int, default=None, help="AVGGT sigma (None: the config's or the family preset's, 4)")
    p.add_argument("--config", default=None, help=f"config file or name ({', '.join(available_configs())})")
    p.add_argument("--out", default="result.npz", help="output .npz")
    p.add_argument("--ply", default=None, help="also write a coloured point cloud (.ply) here")
    p.add_argument("--glb", default=None, metavar="GLB",
                   help="also write the scene as a glTF binary: confident points and camera frusta (needs avggt[glb])")
    p.add_argument("--compare", action="store_true", help="also run the unpatched model; print agreement and speedup")
    p.add_argument("--repeats", type=int, default=3, help="with --compare: timed rounds, the original and AVGGT in turns")
    memory_option(p, f"a --config's own, else {DEFAULT_MEMORY}")
    t_early_option(p)
    p.add_argument("--timeout", type=float, default=600.0, help="under torchrun: seconds a process waits for the others before failing")
    p.add_argument("--colmap", default=None, metavar="OUT_DIR",
                   help="also write a COLMAP model: OUT_DIR/sparse/0 and OUT_DIR/images (needs avggt[colmap])")
    p.add_argument("--preview", default=None, metavar="PNG", help="also draw the points and camera path (needs avggt[plot])")
    p.add_argument("--stream", action="store_true",
                   help="a causal model a frame at a time with AVGGT's small cache; frames decoded one by one")
    p.add_argument("--store", default=None, metavar="DIR",
                   help="with --stream: the frame store each frame is written to as it comes (Zarr; default: --out's path "
                        "with .zarr); what a stream stopped midway keeps")
    p.add_argument("--stream-mode", default=None, choices=STREAM_MODES,
                   help="with --stream: the family's stream mode (STream3R: causal, the default, or window)")
    p.add_argument("--bad-frames", default=None, choices=BAD_FRAMES,
                   help="with --stream: a frame that cannot be read or is of another size midway: stop there (the frames "
                        "before it kept, the outputs written from them, exit 1) or skip it with a warning naming it "
                        "(default: stop)")
    p.add_argument("--view", action="store_true",
                   help="with --stream: serve the scene growing a frame at a time to a browser while the stream runs, "
                        "and after it until Ctrl-C (needs avggt[view])")
    serve_options(p, "with --view: ")
    p.set_defaults(func=command)


def check(args: argparse.Namespace) -> tuple[Family, AVGGTConfig | None, str, dict[str, Path]]:
    """Every argument and output path of ``avggt run``, before anything is read: the family,
    the config, the memory mode and the outputs."""
    check_device(args.device)
    fam = family_of(args)
    if args.sigma is not None:
        try:
            sigma_to_strides(args.sigma)
        except ValueError:
            raise ValueError(f"--sigma must be a positive integer (1, 2, 4, 6, 9 as in the paper); got {args.sigma}") from None
    config = check_config(args.config, fam.name) if args.config else None
    memory = memory_mode(args, fam, config)
    if args.stream:
        run_stream.check(args, fam)
    else:
        run_stream.refuse_stream_flags(args)
    check_t_early(args.t_early, fam)
    check_sampling(args)
    if args.compare and args.repeats < 1:
        raise ValueError(f"--repeats must be a positive integer (timed rounds of --compare); got {args.repeats}")
    out = Path(args.out)
    outputs = {"out": check_output("--out", out if out.suffix == ".npz" else out.with_name(out.name + ".npz"))}
    for flag in FILE_OUTPUTS:
        if getattr(args, flag):
            outputs[flag] = check_output(f"--{flag}", getattr(args, flag))
    if args.colmap:
        from ..colmap import require_pycolmap

        require_pycolmap()
        outputs["colmap"] = check_output("--colmap", args.colmap, folder=True)
    if args.stream:
        outputs["store"] = run_stream.check_store(args.store or outputs["out"].with_suffix(".zarr"))
    check_distinct(outputs)
    if args.preview:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ImportError("--preview needs matplotlib: pip install 'avggt[plot]'") from None
    if args.glb:
        from ..glb import require_trimesh

        require_trimesh()
    return fam, config, memory, outputs


def command(args: argparse.Namespace) -> int:
    """Every check that can fail (arguments, output paths, images, weights) runs before the model is built."""
    fam, config, memory, outputs = check(args)
    if args.stream:
        return run_stream.command(args, fam, config, memory, outputs)
    with frame_parallel(args) as parallel:
        return _run(args, parallel, fam, config, memory, outputs)


def _run(args: argparse.Namespace, parallel: bool, fam: Family, config: AVGGTConfig | None, memory: str,
         outputs: dict[str, Path]) -> int:
    from ..images import load_inputs
    from ..inference import predict
    from ..patch import patch_model, unpatch_model
    from ..results import to_numpy

    lead = is_lead(parallel)
    images, names, available = load_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    if "colmap" in outputs and len(set(names)) != len(names):
        raise ValueError("--colmap names images by file name, and some of these images share one")
    feedback = Feedback(args.quiet or not lead, 3 + (2 * args.repeats - 1 if args.compare else 0), "avggt run")
    processes = f", frames split over {torch.distributed.get_world_size()} processes" if parallel else ""
    chosen = f" ({len(names)} of {available})" if len(names) < available else ""
    feedback.say(f"{len(names)} frame{'s' if len(names) != 1 else ''}{chosen} -> {images.shape[-1]}x{images.shape[-2]} pixels{processes}")
    model, what, load_seconds = load_model(args, fam, feedback)

    rounds = args.repeats if args.compare else 1
    labels = {"original": "the original model", "AVGGT": "the AVGGT model"}
    done = dict.fromkeys(labels, 0)

    def forward(name: str) -> dict[str, torch.Tensor]:  # predict moves the images to the device (chunked modes: a chunk at a time)
        done[name] += 1
        label = labels[name] + (f", round {done[name]} of {rounds}" if rounds > 1 else "")
        feedback.step(label)
        with feedback.layers(model, label):
            return predict(model, fam.name, images, args.dtype, parallel)

    setups = {"original": lambda: unpatch_model(model)} if args.compare else {}
    setups["AVGGT"] = lambda: patch_model(model, sigma=args.sigma, t_early=args.t_early, config=config, memory=memory)
    timed = measure_in_turns(setups, lambda: None, rounds, args.device, calls={n: partial(forward, n) for n in setups}, count=False)
    if not lead:
        feedback.close()
        return 0
    result = timed["AVGGT"].output
    arrays = to_numpy(result)
    arrays["images"] = images.float().cpu().numpy()
    failures = write_all(args, model, arrays, outputs, names, feedback)
    if args.compare:
        rows = [{"output": k, "max deviation": describe_deviation(result[k], timed["original"].output[k])} for k in sorted(result)]
        print(table(rows))
        print(comparison(timed["original"], timed["AVGGT"], random_weights=args.weights == RANDOM))
    print(f"model: {what}")
    print(f"AVGGT: {settings_line(model)}")
    print(f"load {load_seconds:.1f} s, AVGGT forward {timed['AVGGT'].seconds:.2f} s, {peak_memory(args.device)}")
    return exit_code(failures)


def comparison(original: Measurement, patched: Measurement, random_weights: bool) -> str:
    """The timing of ``--compare`` in words: the medians, the speedup and its rounds' spread,
    with a caveat where the figure means little (rounds that disagree, forwards too short to
    time, random weights' deviations)."""
    speedups = round_speedups(original, patched)
    rounds = len(speedups)
    speedup = f"speedup {original.seconds / patched.seconds:.2f}x"
    text = f"original {original.seconds:.2f} s, AVGGT {patched.seconds:.2f} s"
    if rounds > 1:
        text += f" (medians of {rounds} rounds in turns), {speedup} (its rounds: {min(speedups):.2f}x to {max(speedups):.2f}x)"
    else:
        text += f", {speedup} (one round: no spread to judge it by; --repeats 3 gives one)"
    if rounds > 1 and max(speedups) > SPREAD_CAVEAT * min(speedups):
        text += (f"\ncaveat: the rounds' speedups differ by more than {SPREAD_CAVEAT:g}x: the machine's load changed while they "
                 "ran, so the figure says little of AVGGT; time it on an idle machine or with more --repeats")
    if min(original.seconds, patched.seconds) < SHORT_FORWARD_S:
        text += (f"\ncaveat: a forward under {SHORT_FORWARD_S:g} s is mostly fixed costs (the heads, the copies), which AVGGT "
                 "does not shorten; a larger run shows its speedup")
    if random_weights:
        text += ("\nnote: with random weights the deviations show the patched maths ran, not how far a trained model's "
                 "outputs move (a checkpoint shows that)")
    return text
