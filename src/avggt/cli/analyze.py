"""``avggt analyze``: per-layer attention statistics, the rotation test, a suggested t_early, ablation sweeps."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .. import results
from ..adapters.registry import FAMILIES
from .arguments import add_command, check_device, check_output, check_sampling, family_of, input_options, model_options
from .formatting import peak_memory, table
from .loading import load_model
from .progress import Feedback

EXAMPLE = "avggt analyze --model vggt --weights random --images photos/ --rotation --sweep t_early=0..12"
FIELDS = ["layer", "peak", "entropy", "self_share", "same_position_share", "same_row_share", "other_share", "distinct_keys"]


def add_to(sub: Any) -> None:
    p = add_command(sub, "analyze", "per-layer attention statistics, rotation test, suggested t_early, ablation sweeps", EXAMPLE)
    input_options(p, "a folder of images, image files, a glob pattern or one video (a few frames)", max_frames=4)
    p.add_argument("--layers", type=int, nargs="+", default=None, help="global layers to analyse (None: all)")
    p.add_argument("--topk", type=int, default=50, help="keys per query kept for the statistics")
    p.add_argument("--rotation", action="store_true", help="also run the 180-degree rotation test")
    p.add_argument("--sweep", action="append", default=[], help="e.g. t_early=0..12 or sigma=1,2,4,6,9 (repeatable)")
    p.add_argument("--plots", default=None, help="write PNG plots into this folder (needs matplotlib)")
    p.add_argument("--out", default="analysis.json", help="the report (.json is added to a name without extension)")
    model_options(p)
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from .. import analysis
    from ..images import load_inputs

    check_device(args.device)
    fam = family_of(args)
    check_sampling(args)
    out = Path(args.out)
    out = check_output("--out", out if out.suffix else out.with_suffix(".json"))
    if args.plots:
        check_output("--plots", args.plots, folder=True)
    sweeps = [analysis.parse_sweep(spec) for spec in args.sweep]
    if args.rotation and not fam.image_tensor:
        tensor_families = ", ".join(f.name for f in FAMILIES.values() if f.image_tensor)
        raise ValueError(f"--rotation rotates an image tensor, and {fam.name} takes a list of views; run it on {tensor_families}")
    images, names, available = load_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    images = images.to(args.device)
    if len(names) < available:
        print(f"using {len(names)} of {available} images (--max-frames {args.max_frames}, --every {args.every}): "
              "attention statistics of a few frames", file=sys.stderr)
    feedback = Feedback(args.quiet, 2 + bool(args.rotation) + len(sweeps), "avggt analyze")
    model, what, load_seconds = load_model(args, fam, feedback)

    patches = len(names) * (images.shape[-2] // fam.patch) * (images.shape[-1] // fam.patch)
    feedback.step("per-layer attention statistics")
    (inputs,) = fam.inputs(images)  # the family's own input convention (DA3 normalised, MapAnything's views)
    stats = analysis.capture(model, inputs, args.layers, args.topk, full=bool(args.plots) and patches <= analysis.MAX_FULL_TOKENS)
    plan = analysis.suggest_schedule(stats)
    summary = [{f: getattr(s, f) for f in FIELDS} for s in stats]
    report: dict[str, Any] = {"images": names, "layers": summary, "suggestion": plan}
    rotation = None
    if args.rotation:
        feedback.step("rotation test")
        rotation = [vars(r) for r in analysis.rotation_test(model, images, args.layers, args.topk)]
        report["rotation"] = rotation
    for name, values in sweeps:
        feedback.step(f"sweep of {name}")
        report[f"sweep_{name}"] = analysis.sweep(model, images, name, values)
    feedback.close()
    print(f"{what}; {len(names)} of {available} images at {images.shape[-1]}x{images.shape[-2]}")
    print(table(summary))
    print("\n".join(plan["reasons"]))
    if rotation is not None:
        print(table(rotation))
    for name, _ in sweeps:
        print(table(report[f"sweep_{name}"]))
    if args.plots:
        folder = Path(args.plots)
        folder.mkdir(exist_ok=True)
        written = [analysis.plot_layer_curves(stats, folder / "layers.png", plan["t_early"], plan["t_end"])]
        for s in stats:
            written.append(analysis.plot_layer_attention(s, images.cpu(), folder / f"layer_{s.layer:02d}.png"))
        for name, _ in sweeps:
            written.append(analysis.plot_sweep(report[f"sweep_{name}"], name, folder / f"sweep_{name}.png"))
        print("wrote " + ", ".join(map(str, written)))
    results.write_text(out, json.dumps(report, indent=2, default=str))
    print(f"wrote {out}; load {load_seconds:.1f} s, {peak_memory(args.device)}")
    return 0
