"""``avggt eval``: paper-style metrics of the original model and AVGGT configs on a dataset folder."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from .. import results
from .arguments import (add_command, check_config, check_device, check_output, check_t_early, family_of, model_options,
                        t_early_option)
from .formatting import peak_memory, table
from .loading import load_model
from .progress import Feedback

EXAMPLE = "avggt eval --dataset 7scenes/chess --format 7scenes --model vggt --weights facebook/VGGT-1B --configs vggt_sigma4 --stride 3"


def add_to(sub: Any) -> None:
    p = add_command(sub, "eval", "paper-style metrics of the original model and AVGGT configs on a dataset folder", EXAMPLE)
    p.add_argument("--dataset", required=True, help="the dataset folder (one scene / sequence, or a 7-Scenes scene)")
    p.add_argument("--format", required=True, choices=["7scenes", "tum", "colmap", "images"],
                   help="'images' has no ground truth: agreement with the unpatched model only")
    p.add_argument("--configs", nargs="+", default=None,
                   help="config names or files to compare with the original (None: the family preset)")
    p.add_argument("--stride", type=int, default=1, help="take every stride-th frame (the paper: 3)")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames per scene")
    p.add_argument("--repeats", type=int, default=1, help="timed runs per setting after the FLOP-counting one")
    p.add_argument("--out", default="eval", help="writes OUT.csv, OUT.md and OUT.json")
    p.add_argument("--point-stride", type=int, default=4, help="point metrics on every N-th pixel of each axis")
    p.add_argument("--icp", type=float, default=None, metavar="DISTANCE",
                   help="refine the point-map alignment by ICP with this pairing distance (pi3: 0.1 m)")
    t_early_option(p)
    model_options(p)
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """Scenes, configs, output paths, the model class and weights are all checked before the model is built."""
    from ..bench import write_rows
    from ..datasets import load_scenes
    from ..eval import compare, evaluate
    from ..images import load_images

    check_device(args.device)
    fam = family_of(args)
    out = check_output("--out", args.out, create=True)  # OUT.csv, OUT.md, OUT.json; their folder is made
    check_t_early(args.t_early, fam)
    configs = args.configs or [fam.name]  # by name, as the table labels them
    checked = [check_config(config, fam.name) for config in configs]
    if args.t_early is not None:
        configs = [config.replace(t_early=args.t_early) for config in checked]
    scenes = load_scenes(args.dataset, args.format, stride=args.stride, max_frames=args.max_frames)
    feedback = Feedback(args.quiet, 1 + len(scenes), "avggt eval")
    model, what, load_seconds = load_model(args, fam, feedback)
    rows = []
    start = time.perf_counter()
    for scene in scenes:
        feedback.step(f"{scene.name}: {len(scene)} frames, the original and {len(configs)} configs")
        if args.format == "images":
            images = load_images(scene.images, width=args.width, patch=fam.patch).to(args.device)
            rows += [{"scene": scene.name, **r} for r in compare(model, images, configs, dtype=args.dtype, repeats=args.repeats)]
        else:
            rows += evaluate(model, [scene], configs, width=args.width, dtype=args.dtype, device=args.device,
                             repeats=args.repeats, point_stride=args.point_stride, icp_threshold=args.icp, patch=fam.patch)
    feedback.close()
    print(table(rows))
    written = write_rows(rows, out)
    written.append(results.write_text(out.with_suffix(".json"), json.dumps(rows, indent=2)))
    print("wrote " + ", ".join(map(str, written)))
    print(f"model: {what}; load {load_seconds:.1f} s, evaluation {time.perf_counter() - start:.1f} s, {peak_memory(args.device)}")
    return 0
