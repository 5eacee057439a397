"""The ``avggt`` command line: ``demo`` (no downloads) and ``run`` (a user's model and images)."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from .bench import format_table, max_deviation
from .config import AVGGTConfig, available_configs

PLY_CONF_QUANTILE = 0.5


def _demo(args: argparse.Namespace) -> int:
    from .demo import demo_table, run_demo

    rows = run_demo(frames=args.frames, size=args.size, full=args.full, sigmas=args.sigmas, repeats=args.repeats)
    width = "1024 wide, 16 heads" if args.full else "256 wide, 4 heads (--full for VGGT's 1024)"
    print(f"\nRandom-weight VGGT aggregator (24 frame + 24 global blocks, {width}), {args.size}x{args.size} images, "
          f"{torch.get_num_threads()} CPU threads")
    print(demo_table(rows))
    return 0


def _run(args: argparse.Namespace) -> int:
    """Every check that can fail (device, model class, images, config, weights) runs before the model is built."""
    from .inference import predict
    from .io import find_images, load_images, load_state_dict, load_weights, model_class, to_numpy, write_ply
    from .patch import patch_model

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but CUDA is not available")
    cls = model_class(args.model, args.model_class)
    files = find_images(args.images)
    images = load_images(files, width=args.width)
    config = AVGGTConfig.from_file(args.config) if args.config else None
    state = load_state_dict(args.weights)
    print(f"{len(files)} images -> {tuple(images.shape[-2:])} pixels", file=sys.stderr)

    model = cls()
    load_weights(model, state, args.weights)
    model = model.to(args.device).eval().requires_grad_(False)
    images = images.to(args.device)
    reference = None
    if args.compare:
        start = time.perf_counter()
        reference = predict(model, args.model, images, args.dtype)
        ref_seconds = time.perf_counter() - start
    patch_model(model, sigma=args.sigma, config=config, keep_intermediates="all" if args.keep_all else "heads")
    start = time.perf_counter()
    result = predict(model, args.model, images, args.dtype)
    seconds = time.perf_counter() - start

    arrays = to_numpy(result)
    arrays["images"] = images.float().cpu().numpy()
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({', '.join(sorted(arrays))}); AVGGT forward {seconds:.2f} s")
    if args.ply:
        conf = arrays["conf"].reshape(-1)
        keep = conf >= np.quantile(conf, PLY_CONF_QUANTILE)
        colors = arrays["images"].transpose(0, 2, 3, 1).reshape(-1, 3)
        write_ply(args.ply, arrays["points"].reshape(-1, 3)[keep], colors[keep])
        print(f"wrote {args.ply} ({int(keep.sum())} points, confidence above its median)")
    if reference is not None:
        rows = [{"output": k, "max deviation": max_deviation(result[k], reference[k])} for k in sorted(result)]
        print(format_table(rows))
        print(f"original {ref_seconds:.2f} s, AVGGT {seconds:.2f} s, speedup {ref_seconds / seconds:.2f}x")
    return 0


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="avggt", description="AVGGT: faster VGGT / pi3 inference, patched in place.")
    sub = top.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="original vs AVGGT(2/4/9) on a random-weight VGGT aggregator (no downloads)")
    demo.add_argument("--frames", type=int, nargs="+", default=[4, 8, 16, 32], help="frame counts (default: 4 8 16 32)")
    demo.add_argument("--size", type=int, default=224, help="square image side in pixels, a multiple of 14 (default 224)")
    demo.add_argument("--sigmas", type=int, nargs="+", default=[2, 4, 9], help="AVGGT sigmas to compare (default 2 4 9)")
    demo.add_argument("--full", action="store_true", help="VGGT's real width: 1024 channels, 16 heads")
    demo.add_argument("--repeats", type=int, default=1, help="timed runs per setting after the FLOP-counting one")
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="run a VGGT / pi3 / Pi3X model patched with AVGGT on a folder of images")
    run.add_argument("--model", required=True, choices=["vggt", "pi3", "pi3x"])
    run.add_argument("--weights", required=True, help="Hugging Face repo id, or a local .safetensors / .pt file")
    run.add_argument("--images", required=True, help="a folder of images or a glob pattern")
    run.add_argument("--sigma", type=int, default=None, help="AVGGT sigma (default: the preset's, 4)")
    run.add_argument("--config", default=None, help=f"config file or name ({', '.join(available_configs())})")
    run.add_argument("--out", default="result.npz", help="output .npz (default result.npz)")
    run.add_argument("--ply", default=None, help="also write a coloured point cloud here")
    run.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    run.add_argument("--dtype", default="bf16" if torch.cuda.is_available() else "fp32", choices=["fp32", "bf16", "fp16"])
    run.add_argument("--width", type=int, default=518, help="image width after resizing, a multiple of 14 (default 518)")
    run.add_argument("--compare", action="store_true", help="also run the unpatched model; print agreement and speedup")
    run.add_argument("--keep-all", action="store_true", help="keep all 24 VGGT aggregator outputs (more memory)")
    run.add_argument("--model-class", default=None, help="use this class instead of upstream's, as 'package.module:Class'")
    run.set_defaults(func=_run)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"avggt {args.command}: {err}", file=sys.stderr)
        return 2
