"""The ``avggt`` command line: ``demo`` (no downloads), ``run`` (a user's model on images),
``eval`` (metrics on a dataset folder), ``analyze`` (per-layer attention analysis) and
``view`` (a run's result in the browser)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import results
from .bench import describe_deviation, format_table
from .config import AVGGTConfig, available_configs
from .viewer import MAX_POINTS as VIEW_MAX_POINTS


def _demo(args: argparse.Namespace) -> int:
    from .demo import demo_table, run_demo

    rows = run_demo(frames=args.frames, size=args.size, full=args.full, sigmas=args.sigmas, repeats=args.repeats)
    width = "1024 wide, 16 heads" if args.full else "256 wide, 4 heads (--full for VGGT's 1024)"
    print(f"\nRandom-weight VGGT aggregator (24 frame + 24 global blocks, {width}), {args.size}x{args.size} images, "
          f"{torch.get_num_threads()} CPU threads")
    print(demo_table(rows))
    return 0


def _instantiate(cls, state, args: argparse.Namespace):
    from .io import load_weights

    model = cls()
    load_weights(model, state, args.weights)
    return model.to(args.device).eval().requires_grad_(False)


def _check_device(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but CUDA is not available")


def _eval(args: argparse.Namespace) -> int:
    """Scenes, configs, the model class and weights are all checked before the model is built."""
    from .bench import write_rows
    from .datasets import load_scenes
    from .eval import compare, evaluate, report
    from .io import load_images, load_state_dict, model_class

    _check_device(args.device)
    cls = model_class(args.model, args.model_class)
    scenes = load_scenes(args.dataset, args.format, stride=args.stride, max_frames=args.max_frames)
    configs = args.configs
    for config in configs:
        AVGGTConfig.from_file(config)
    state = load_state_dict(args.weights)
    model = _instantiate(cls, state, args)
    if args.format == "images":
        rows = []
        for scene in scenes:
            images = load_images(scene.images, width=args.width).to(args.device)
            rows += [{"scene": scene.name, **r} for r in compare(model, images, configs, dtype=args.dtype, repeats=args.repeats)]
    else:
        rows = evaluate(model, scenes, configs, width=args.width, dtype=args.dtype, device=args.device, repeats=args.repeats,
                        point_stride=args.point_stride, icp_threshold=args.icp)
    print(report(rows))
    written = write_rows(rows, args.out)
    written.append(Path(args.out).with_suffix(".json"))
    written[-1].write_text(json.dumps(rows, indent=2))
    print("wrote " + ", ".join(map(str, written)))
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from . import analysis
    from .io import find_images, load_images, load_state_dict, model_class

    _check_device(args.device)
    cls = model_class(args.model, args.model_class)
    files = find_images(args.images)[: args.max_frames]
    images = load_images(files, width=args.width).to(args.device)
    sweeps = [analysis.parse_sweep(spec) for spec in args.sweep]
    state = load_state_dict(args.weights)
    model = _instantiate(cls, state, args)

    patches = len(files) * (images.shape[-2] // 14) * (images.shape[-1] // 14)
    stats = analysis.capture(model, images, args.layers, args.topk, full=bool(args.plots) and patches <= analysis.MAX_FULL_TOKENS)
    plan = analysis.suggest_schedule(stats)
    fields = ["layer", "peak", "entropy", "self_share", "same_position_share", "same_row_share", "other_share", "distinct_keys"]
    summary = [{f: getattr(s, f) for f in fields} for s in stats]
    print(format_table(summary))
    print("\n".join(plan["reasons"]))
    report = {"layers": summary, "suggestion": plan}
    if args.rotation:
        rotation = [vars(r) for r in analysis.rotation_test(model, images, args.layers, args.topk)]
        print(format_table(rotation))
        report["rotation"] = rotation
    for name, values in sweeps:
        rows = analysis.sweep(model, images, name, values)
        print(format_table(rows))
        report[f"sweep_{name}"] = rows
    if args.plots:
        folder = Path(args.plots)
        folder.mkdir(parents=True, exist_ok=True)
        written = [analysis.plot_layer_curves(stats, folder / "layers.png", plan["t_early"], plan["t_end"])]
        for s in stats:
            written.append(analysis.plot_layer_attention(s, images.cpu(), folder / f"layer_{s.layer:02d}.png"))
        for name, _ in sweeps:
            written.append(analysis.plot_sweep(report[f"sweep_{name}"], name, folder / f"sweep_{name}.png"))
        print("wrote " + ", ".join(map(str, written)))
    Path(args.out).write_text(json.dumps(report, indent=2, default=str))
    print(f"wrote {args.out}")
    return 0


def _frame_parallel(args: argparse.Namespace) -> bool:
    """Under torchrun (``WORLD_SIZE`` > 1): join its process group (NCCL on CUDA, gloo on CPU)
    with a timeout, so that a process that fails cannot leave the others waiting forever, and
    give each process its own GPU."""
    import os

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    import datetime

    import torch.distributed as dist

    cuda = args.device.startswith("cuda")
    if cuda:
        args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(args.device)
    dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=args.timeout))
    return True


def _run(args: argparse.Namespace) -> int:
    """Every check that can fail (device, model class, images, config, weights) runs before the model is built."""
    _check_device(args.device)
    parallel = _frame_parallel(args)
    try:
        return _run_model(args, parallel)
    finally:
        if parallel:
            import torch.distributed as dist

            dist.destroy_process_group()


def _run_model(args: argparse.Namespace, parallel: bool) -> int:
    from .inference import predict
    from .io import find_images, load_images, load_state_dict, model_class, to_numpy, write_ply
    from .patch import patch_model

    lead = not parallel or torch.distributed.get_rank() == 0
    cls = model_class(args.model, args.model_class)
    files = find_images(args.images)
    images = load_images(files, width=args.width)
    config = AVGGTConfig.from_file(args.config) if args.config else None
    _check_outputs(args, files)
    state = load_state_dict(args.weights)
    if lead:
        processes = f", frames split over {torch.distributed.get_world_size()} processes" if parallel else ""
        print(f"{len(files)} images -> {tuple(images.shape[-2:])} pixels{processes}", file=sys.stderr)

    model = _instantiate(cls, state, args)
    images = images.to(args.device)
    reference = None
    if args.compare:
        start = time.perf_counter()
        reference = predict(model, args.model, images, args.dtype, parallel)
        ref_seconds = time.perf_counter() - start
    patch_model(model, sigma=args.sigma, config=config, keep_intermediates="all" if args.keep_all else "heads")
    start = time.perf_counter()
    result = predict(model, args.model, images, args.dtype, parallel)
    seconds = time.perf_counter() - start
    if not lead:
        return 0

    arrays = to_numpy(result)
    arrays["images"] = images.float().cpu().numpy()
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({', '.join(sorted(arrays))}); AVGGT forward {seconds:.2f} s")
    if args.ply:
        keep = results.confident(arrays)
        write_ply(args.ply, arrays["points"][keep], results.colors(arrays)[keep])
        print(f"wrote {args.ply} ({int(keep.sum())} points, confidence above its median)")
    if args.colmap:
        from .colmap import write_colmap

        counts = write_colmap(arrays, args.colmap, image_names=[f.name for f in files])
        print(f"wrote a COLMAP model to {args.colmap}: sparse/0 ({counts['cameras']} cameras, {counts['points']} points) "
              f"and images/ (the images as the model saw them)")
    if args.preview:
        from .preview import save_preview

        print(f"wrote {save_preview(arrays, args.preview)}")
    if reference is not None:
        rows = [{"output": k, "max deviation": describe_deviation(result[k], reference[k])} for k in sorted(result)]
        print(format_table(rows))
        print(f"original {ref_seconds:.2f} s, AVGGT {seconds:.2f} s, speedup {ref_seconds / seconds:.2f}x")
    return 0


def _plan(args: argparse.Namespace) -> int:
    from .bench import write_rows
    from .planning import plan

    rows = plan(args.model, args.frames, args.size, args.sigmas, args.dtype, args.gpu, args.tflops, args.mem_gb, args.efficiency)
    first = rows[0]
    print(f"{args.model} at {args.size}, {args.dtype} (weights fp32, autocast), {first['gpu']}; model: {first['source']}")
    print("TFLOPs as torch's FlopCounterMode counts them; TMACs: multiply-adds (fvcore-style, what papers quote), half of it")
    print(format_table(rows, ["setting", "frames", "TFLOPs", "TMACs", "FLOP speedup", "memory GB", "seconds", "fits"]))
    largest = {r["setting"]: r["max frames"] for r in rows}
    print(format_table([{"setting": k, "largest frame count that fits": v} for k, v in largest.items()]))
    if args.out:
        print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0


def _check_outputs(args: argparse.Namespace, files: list[Path]) -> None:
    """What ``--colmap`` and ``--preview`` need, checked before the model runs."""
    if args.colmap:
        from .colmap import require_pycolmap

        require_pycolmap()
        names = [f.name for f in files]
        if len(set(names)) != len(names):
            raise ValueError("--colmap names images by file name, and some of these images share one")
    if args.preview:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ImportError("--preview needs matplotlib: pip install 'avggt[plot]'") from None


def _view(args: argparse.Namespace) -> int:
    from .results import load_result
    from .viewer import serve

    server = serve(load_result(args.result), host=args.host, port=args.port, max_points=args.max_points)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return 0


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="avggt", description="AVGGT: faster VGGT / pi3 inference, patched in place.")
    sub = top.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="original vs AVGGT(2/4/9) on a random-weight VGGT aggregator (no downloads)")
    demo.add_argument("--frames", type=int, nargs="+", default=[4, 8, 16, 32], help="frame counts (default: 4 8 16 32)")
    demo.add_argument("--size", type=int, default=196, help="square image side in pixels, a multiple of 14 (default 196)")
    demo.add_argument("--sigmas", type=int, nargs="+", default=[2, 4, 9], help="AVGGT sigmas to compare (default 2 4 9)")
    demo.add_argument("--full", action="store_true", help="VGGT's real width: 1024 channels, 16 heads")
    demo.add_argument("--repeats", type=int, default=1, help="timed rounds after the FLOP-counting one (default 1)")
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="run a VGGT / pi3 / Pi3X model patched with AVGGT on a folder of images")
    _model_arguments(run)
    run.add_argument("--images", required=True, help="a folder of images or a glob pattern")
    run.add_argument("--sigma", type=int, default=None, help="AVGGT sigma (default: the preset's, 4)")
    run.add_argument("--config", default=None, help=f"config file or name ({', '.join(available_configs())})")
    run.add_argument("--out", default="result.npz", help="output .npz (default result.npz)")
    run.add_argument("--ply", default=None, help="also write a coloured point cloud here")
    run.add_argument("--compare", action="store_true", help="also run the unpatched model; print agreement and speedup")
    run.add_argument("--keep-all", action="store_true", help="keep all 24 VGGT aggregator outputs (more memory)")
    run.add_argument("--timeout", type=float, default=600.0,
                     help="under torchrun: seconds a process waits for the others before failing (default 600)")
    run.add_argument("--colmap", default=None, metavar="OUT_DIR",
                     help="also write a COLMAP model: OUT_DIR/sparse/0 and OUT_DIR/images (needs avggt[colmap])")
    run.add_argument("--preview", default=None, metavar="PNG", help="also draw the points and camera path (needs avggt[plot])")
    run.set_defaults(func=_run)

    ev = sub.add_parser("eval", help="paper-style metrics of the original model and AVGGT configs on a dataset folder")
    ev.add_argument("--dataset", required=True, help="the dataset folder (one scene / sequence, or a 7-Scenes scene)")
    ev.add_argument("--format", required=True, choices=["7scenes", "tum", "colmap", "images"],
                    help="'images' has no ground truth: agreement with the unpatched model only")
    ev.add_argument("--configs", nargs="+", default=["vggt_sigma4"], help="config names or files to compare with the original")
    ev.add_argument("--stride", type=int, default=1, help="take every stride-th frame (the paper: 3)")
    ev.add_argument("--max-frames", type=int, default=None, help="at most this many frames per scene")
    ev.add_argument("--repeats", type=int, default=1, help="timed runs per setting after the FLOP-counting one")
    ev.add_argument("--out", default="eval", help="writes OUT.csv, OUT.md and OUT.json (default eval)")
    ev.add_argument("--point-stride", type=int, default=4, help="point metrics on every N-th pixel of each axis (default 4)")
    ev.add_argument("--icp", type=float, default=None, metavar="DISTANCE",
                    help="refine the point-map alignment by ICP with this pairing distance (pi3: 0.1 m)")
    _model_arguments(ev)
    ev.set_defaults(func=_eval)

    from .planning import EFFICIENCY, GPUS

    pl = sub.add_parser("plan", help="FLOPs, peak memory, time and the largest frame count that fits, before a run (no weights, no GPU)")
    pl.add_argument("--model", default="vggt", choices=["vggt", "pi3", "pi3x"])
    pl.add_argument("--frames", type=int, nargs="+", default=[300, 800, 2000], help="frame counts (default 300 800 2000)")
    pl.add_argument("--size", default="518x392", help="image WIDTHxHEIGHT, multiples of 14 (default 518x392)")
    pl.add_argument("--sigmas", type=int, nargs="+", default=[2, 4, 9], help="AVGGT sigmas to plan beside the original (default 2 4 9)")
    pl.add_argument("--dtype", default="bf16", choices=["bf16", "fp16", "fp32"])
    pl.add_argument("--gpu", default="h100", choices=sorted(GPUS), help="the card (default h100); --tflops / --mem-gb override it")
    pl.add_argument("--tflops", type=float, default=None, help="the card's dense peak TFLOPs in --dtype")
    pl.add_argument("--mem-gb", type=float, default=None, help="the card's memory in GB")
    pl.add_argument("--efficiency", type=float, default=EFFICIENCY, help=f"share of the peak a forward reaches (default {EFFICIENCY})")
    pl.add_argument("--out", default=None, help="also write OUT.csv and OUT.md")
    pl.set_defaults(func=_plan)

    an = sub.add_parser("analyze", help="per-layer attention statistics, rotation test, suggested t_early, ablation sweeps")
    an.add_argument("--images", required=True, help="a folder of images or a glob pattern (a few frames)")
    an.add_argument("--max-frames", type=int, default=4, help="use at most this many images (default 4)")
    an.add_argument("--layers", type=int, nargs="+", default=None, help="global layers to analyse (default all)")
    an.add_argument("--topk", type=int, default=50)
    an.add_argument("--rotation", action="store_true", help="also run the 180-degree rotation test")
    an.add_argument("--sweep", action="append", default=[], help="e.g. t_early=0..12 or sigma=1,2,4,6,9 (repeatable)")
    an.add_argument("--plots", default=None, help="write PNG plots into this folder (needs matplotlib)")
    an.add_argument("--out", default="analysis.json")
    _model_arguments(an)
    an.set_defaults(func=_analyze)

    view = sub.add_parser("view", help="an interactive web viewer of a 'run' result (needs avggt[view])")
    view.add_argument("result", help="the .npz that 'avggt run' wrote")
    view.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    view.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    view.add_argument("--max-points", type=int, default=VIEW_MAX_POINTS, help=f"draw at most this many points (default {VIEW_MAX_POINTS})")
    view.set_defaults(func=_view)
    return top


def _model_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=["vggt", "pi3", "pi3x"])
    p.add_argument("--weights", required=True, help="Hugging Face repo id, or a local .safetensors / .pt file")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="bf16" if torch.cuda.is_available() else "fp32", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--width", type=int, default=518, help="image width after resizing, a multiple of 14 (default 518)")
    p.add_argument("--model-class", default=None, help="use this class instead of upstream's, as 'package.module:Class'")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"avggt {args.command}: {err}", file=sys.stderr)
        return 2
