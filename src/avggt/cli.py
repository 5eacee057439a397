"""The ``avggt`` command line: ``demo`` (no downloads), ``run`` (a user's model on images or a
video), ``eval`` (metrics on a dataset folder), ``analyze`` (per-layer attention analysis),
``plan`` (cost before a run) and ``view`` (a run's result in the browser).

Every argument and output path is checked before any weights are read; progress goes to
stderr (a bar on a terminal, nothing with ``--quiet``), results to stdout."""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from . import results
from .bench import describe_deviation, format_table
from .config import AVGGTConfig, available_configs, sigma_to_strides
from .adapters.family import Family
from .adapters.registry import DEFAULT_FAMILY, FAMILIES, configs_for, same_group
from .weights import RANDOM
from .viewer import MAX_POINTS as VIEW_MAX_POINTS

FAMILY_NAMES = list(FAMILIES)
# column -> the name a table shows, with its unit or what it is relative to
COLUMN_NAMES = {
    "seconds": "time (s)", "max deviation": "max deviation (relative)", "rot_err": "rot_err (deg)",
    "trans_err": "trans_err (deg)", "ate": "ate (relative to extent)", "depth_rel": "depth error (relative)",
    "points_rel": "point error (relative to scale)", "ATE": "ATE (m)", "RPE_t": "RPE_t (m)", "RPE_r": "RPE_r (deg)",
    "Acc": "Acc (m)", "Comp": "Comp (m)", "Acc_med": "Acc_med (m)", "Comp_med": "Comp_med (m)",
}


def _cell(value: Any) -> str:
    """A number as the README prints it: 4 significant digits, thousands grouped instead of
    an exponent, ``yes`` / ``no`` for booleans."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        text = f"{value:.4g}"
        return f"{value:,.0f}" if "e+" in text else text
    return str(value)


def table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """``rows`` as a Markdown table with unit-bearing column names and README-style numbers."""
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    shown = [{COLUMN_NAMES.get(c, c): _cell(r[c]) if c in r else "" for c in columns} for r in rows]
    return format_table(shown, [COLUMN_NAMES.get(c, c) for c in columns])


class Feedback:
    """Progress on stderr: a tqdm bar when stderr is a terminal, short status lines
    otherwise, nothing with ``--quiet``."""

    def __init__(self, args: argparse.Namespace, total: int, desc: str) -> None:
        from tqdm import tqdm

        self.quiet = args.quiet
        self.started = False
        self.bar = tqdm(total=total, desc=desc, file=sys.stderr, disable=self.quiet or not sys.stderr.isatty(), leave=False)

    def step(self, what: str) -> None:
        """Start the step ``what`` (the bar advances when the next one starts or on ``close``)."""
        if self.bar.disable:
            if not self.quiet:
                print(f"... {what}", file=sys.stderr, flush=True)
        else:
            if self.started:
                self.bar.update()
            self.started = True
            self.bar.set_postfix_str(what)

    def say(self, line: str) -> None:
        """A status line on stderr, above the bar (not into it); none with ``--quiet``."""
        if self.quiet:
            return
        if self.bar.disable:
            print(line, file=sys.stderr, flush=True)
        else:
            self.bar.write(line, file=sys.stderr)

    @contextlib.contextmanager
    def layers(self, model: torch.nn.Module, what: str) -> Iterator[None]:
        """While a forward of ``model`` runs the step ``what``, the bar counts its global layers."""
        from .adapters.registry import detect

        blocks = [] if self.bar.disable else detect(model).global_blocks()
        hooks = [block.register_forward_hook(lambda *_, i=i: self._layer(what, i + 1, len(blocks))) for i, block in enumerate(blocks)]
        try:
            yield
        finally:
            for hook in hooks:
                hook.remove()

    def _layer(self, what: str, done: int, total: int) -> None:
        self.bar.set_postfix_str(f"{what}: global layer {done} of {total}")

    def close(self) -> None:
        if not self.bar.disable and self.started:
            self.bar.update()
        self.bar.close()


def _peak_memory(device: str) -> str:
    if device.startswith("cuda"):
        return f"peak GPU memory {torch.cuda.max_memory_allocated(device) / 1e9:.2f} GB"
    import resource

    return f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB"


def _demo(args: argparse.Namespace) -> int:
    from .demo import COLUMNS, demo_summary, run_demo

    rows = run_demo(frames=args.frames, size=args.size, full=args.full, sigmas=args.sigmas, repeats=args.repeats,
                    progress=None if args.quiet else sys.stderr.isatty())
    width = "1024 wide, 16 heads" if args.full else "256 wide, 4 heads (--full for VGGT's 1024)"
    print(f"\nRandom-weight VGGT aggregator (24 frame + 24 global blocks, {width}), {args.size}x{args.size} images, "
          f"{torch.get_num_threads()} CPU threads; median of {args.repeats} timed rounds, the methods in turns")
    print(table(rows, COLUMNS))
    print(demo_summary(rows))
    return 0


def _check_device(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but CUDA is not available")


def _check_output(flag: str, path: str | Path, folder: bool = False, create: bool = False) -> Path:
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


def _family(args: argparse.Namespace) -> Family:
    fam = FAMILIES[args.model]
    if args.width is None:
        args.width = fam.width
    from .images import check_width

    check_width(args.width, fam.patch)
    return fam


def _check_config(name: str, family_name: str) -> AVGGTConfig:
    """The config ``name`` (file or preset name), refused when it is for another family."""
    config = AVGGTConfig.from_file(name)
    if config.family is not None and not same_group(config.family, family_name):
        fitting = configs_for(family_name, available_configs())
        raise ValueError(f"config {name!r} is for {config.family}, but --model is {family_name}; "
                         f"configs for {family_name}: {', '.join(fitting) or 'its preset (no --config)'}")
    return config


def _check_memory(fam: Family, memory: str) -> None:
    """``memory`` is a mode ``fam`` takes (its memory plan's), found before the model is loaded."""
    if memory not in fam.memory.modes:
        raise ValueError(f"--memory {memory} is not supported for {fam.name}: {fam.memory.why_not}; "
                         f"it takes {', '.join(fam.memory.modes)}")


def _default_memory(fam: Family) -> str:
    """``avggt run``'s memory mode where none is given: ``heads`` where the family takes it."""
    return "heads" if "heads" in fam.memory.modes else "all"


def _check_stream(args: argparse.Namespace, fam: Family) -> None:
    if fam.stream_step is None:
        streaming = [f.name for f in FAMILIES.values() if f.stream_step is not None]
        raise ValueError(f"--stream runs a causal model a frame at a time ({', '.join(streaming)}); "
                         f"--model {fam.name} sees every frame at once: leave --stream out")
    for flag in ("compare", "colmap"):
        if getattr(args, flag):
            raise ValueError(f"--{flag} is not implemented with --stream; run without --stream for it")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ValueError("--stream runs in one process: a causal model's frames follow each other; run it without torchrun")


def _check_t_early(t_early: int | None) -> None:
    if t_early is not None and t_early < 0:
        raise ValueError(f"--t-early must be a non-negative integer (the number of global layers converted); got {t_early}")


def _check_distinct(outputs: dict[str, Path]) -> None:
    """No two outputs write one file (``--out same.npz --ply same.npz`` would leave neither readable)."""
    seen: dict[Path, str] = {}
    for flag, path in outputs.items():
        where = path.resolve()
        if where in seen:
            raise ValueError(f"--{seen[where]} and --{flag} both write {path}; give each output its own file")
        seen[where] = flag


def _check_sampling(args: argparse.Namespace) -> None:
    from .images import sample_frames

    try:
        sample_frames(1, args.every, args.max_frames)
    except ValueError:
        raise ValueError(f"--every and --max-frames must be positive integers; got {args.every}, {args.max_frames}") from None


def _load_model(args: argparse.Namespace, fam: Family, feedback: Feedback) -> tuple[torch.nn.Module, str, float]:
    from .weights import build_model

    feedback.step(f"loading {fam.name} weights ({args.weights})")
    start = time.perf_counter()
    model, what = build_model(fam.name, args.weights, args.model_class)
    model = model.to(args.device)
    return model, what, time.perf_counter() - start


def _eval(args: argparse.Namespace) -> int:
    """Scenes, configs, output paths, the model class and weights are all checked before the model is built."""
    from .bench import write_rows
    from .datasets import load_scenes
    from .eval import compare, evaluate
    from .images import load_images

    _check_device(args.device)
    fam = _family(args)
    out = _check_output("--out", args.out, create=True)  # OUT.csv, OUT.md, OUT.json; their folder is made
    configs = args.configs or [fam.name]  # by name, as the table labels them
    checked = [_check_config(config, fam.name) for config in configs]
    if args.t_early is not None:
        configs = [config.replace(t_early=args.t_early) for config in checked]
    scenes = load_scenes(args.dataset, args.format, stride=args.stride, max_frames=args.max_frames)
    feedback = Feedback(args, 1 + len(scenes), "avggt eval")
    model, what, load_seconds = _load_model(args, fam, feedback)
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
    written.append(out.with_suffix(".json"))
    written[-1].write_text(json.dumps(rows, indent=2))
    print("wrote " + ", ".join(map(str, written)))
    print(f"model: {what}; load {load_seconds:.1f} s, evaluation {time.perf_counter() - start:.1f} s, {_peak_memory(args.device)}")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from . import analysis
    from .images import load_inputs

    _check_device(args.device)
    fam = _family(args)
    _check_sampling(args)
    out = Path(args.out)
    out = _check_output("--out", out if out.suffix else out.with_suffix(".json"))
    if args.plots:
        _check_output("--plots", args.plots, folder=True)
    sweeps = [analysis.parse_sweep(spec) for spec in args.sweep]
    if args.rotation and not fam.image_tensor:
        tensor_families = ", ".join(f.name for f in FAMILIES.values() if f.image_tensor)
        raise ValueError(f"--rotation rotates an image tensor, and {fam.name} takes a list of views; run it on {tensor_families}")
    images, names, available = load_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    images = images.to(args.device)
    if len(names) < available:
        print(f"using {len(names)} of {available} images (--max-frames {args.max_frames}, --every {args.every}): "
              "attention statistics of a few frames", file=sys.stderr)
    feedback = Feedback(args, 2 + bool(args.rotation) + len(sweeps), "avggt analyze")
    model, what, load_seconds = _load_model(args, fam, feedback)

    patches = len(names) * (images.shape[-2] // fam.patch) * (images.shape[-1] // fam.patch)
    feedback.step("per-layer attention statistics")
    (inputs,) = fam.inputs(images)  # the family's own input convention (DA3 normalised, MapAnything's views)
    stats = analysis.capture(model, inputs, args.layers, args.topk, full=bool(args.plots) and patches <= analysis.MAX_FULL_TOKENS)
    plan = analysis.suggest_schedule(stats)
    fields = ["layer", "peak", "entropy", "self_share", "same_position_share", "same_row_share", "other_share", "distinct_keys"]
    summary = [{f: getattr(s, f) for f in fields} for s in stats]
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
    out.write_text(json.dumps(report, indent=2, default=str))
    print(f"wrote {out}; load {load_seconds:.1f} s, {_peak_memory(args.device)}")
    return 0


def _frame_parallel(args: argparse.Namespace) -> bool:
    """Under torchrun (``WORLD_SIZE`` > 1): join its process group (NCCL on CUDA, gloo on CPU)
    with a timeout, so that a process that fails cannot leave the others waiting forever, and
    give each process its own GPU."""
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


def _check_run(args: argparse.Namespace) -> tuple[Family, AVGGTConfig | None, dict[str, Path]]:
    """Every argument and output path of ``avggt run``, before anything is read."""
    _check_device(args.device)
    fam = _family(args)
    if args.sigma is not None:
        try:
            sigma_to_strides(args.sigma)
        except ValueError:
            raise ValueError(f"--sigma must be a positive integer (1, 2, 4, 6, 9 as in the paper); got {args.sigma}") from None
    config = _check_config(args.config, fam.name) if args.config else None
    _check_memory(fam, args.memory or (config.memory if config is not None else _default_memory(fam)))
    if args.stream:
        _check_stream(args, fam)
    _check_t_early(args.t_early)
    _check_sampling(args)
    out = Path(args.out)
    outputs = {"out": _check_output("--out", out if out.suffix == ".npz" else out.with_name(out.name + ".npz"))}
    for flag in ("ply", "preview"):
        if getattr(args, flag):
            outputs[flag] = _check_output(f"--{flag}", getattr(args, flag))
    if args.colmap:
        from .colmap import require_pycolmap

        require_pycolmap()
        outputs["colmap"] = _check_output("--colmap", args.colmap, folder=True)
    _check_distinct(outputs)
    if args.preview:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ImportError("--preview needs matplotlib: pip install 'avggt[plot]'") from None
    return fam, config, outputs


def _run(args: argparse.Namespace) -> int:
    """Every check that can fail (arguments, output paths, images, weights) runs before the model is built."""
    checked = _check_run(args)
    parallel = _frame_parallel(args)
    try:
        return _run_model(args, parallel, *checked)
    finally:
        if parallel:
            import torch.distributed as dist

            dist.destroy_process_group()


def _write_outputs(arrays: dict[str, np.ndarray], outputs: dict[str, Path], names: list[str]) -> list[str]:
    """Write every output that can be written; return a line for each that could not."""
    def ply() -> str:
        from .results import write_ply

        keep = results.confident(arrays)
        write_ply(outputs["ply"], arrays["points"][keep], results.colors(arrays)[keep])
        return f"wrote {outputs['ply']} ({results.kept_points(arrays, keep)})"

    def colmap() -> str:
        from .colmap import write_colmap

        counts = write_colmap(arrays, outputs["colmap"], image_names=names)
        return (f"wrote a COLMAP model to {outputs['colmap']}: sparse/0 ({counts['cameras']} cameras, {counts['points']:,} points) "
                "and images/ (the images as the model saw them)")

    def preview() -> str:
        from .preview import save_preview

        return f"wrote {save_preview(arrays, outputs['preview'])}"

    writers: dict[str, Callable[[], str]] = {"ply": ply, "colmap": colmap, "preview": preview}
    failures = []
    for name, write in writers.items():
        if name in outputs:
            try:
                print(write())
            except Exception as err:  # noqa: BLE001 - one output failing must not cancel the others
                failures.append(f"--{name} {outputs[name]} was not written: {err}")
    return failures


def _settings(model: torch.nn.Module) -> str:
    from .patch import patch_config

    cfg = patch_config(model)
    strides = "x".join(map(str, cfg.strides))
    return (f"{cfg.family}, sigma {cfg.sigma} (strides {strides}), t_early {cfg.t_early}, t_end {cfg.t_end}, "
            f"first frame kept whole: {'yes' if cfg.keep_first_frame else 'no'}, backend {cfg.backend}, "
            f"memory {cfg.memory}")


def _run_settings(args: argparse.Namespace, model: torch.nn.Module) -> dict[str, Any]:
    """What a result was made with, stored in its npz (``settings``, JSON)."""
    from .patch import patch_config

    given = {k: getattr(args, k) for k in ("model", "weights", "model_class", "images", "every", "max_frames", "width", "dtype", "device")}
    return {**given, "avggt": patch_config(model).to_dict()}


def _run_model(args: argparse.Namespace, parallel: bool, fam: Family, config: AVGGTConfig | None,
               outputs: dict[str, Path]) -> int:
    from .inference import predict
    from .images import load_inputs
    from .results import to_numpy
    from .patch import patch_model

    if args.stream:
        return _stream_model(args, fam, config, outputs)
    lead = not parallel or torch.distributed.get_rank() == 0
    images, names, available = load_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    if "colmap" in outputs and len(set(names)) != len(names):
        raise ValueError("--colmap names images by file name, and some of these images share one")
    feedback = Feedback(args if lead else argparse.Namespace(quiet=True), 3 + bool(args.compare), "avggt run")
    if lead:
        processes = f", frames split over {torch.distributed.get_world_size()} processes" if parallel else ""
        chosen = f" ({len(names)} of {available})" if len(names) < available else ""
        feedback.say(f"{len(names)} frame{'s' if len(names) != 1 else ''}{chosen} -> {images.shape[-1]}x{images.shape[-2]} pixels{processes}")
    model, what, load_seconds = _load_model(args, fam, feedback)
    reference = None  # predict moves the images to the device (in the chunked modes a chunk of frames at a time)
    if args.compare:
        feedback.step("the original model")
        start = time.perf_counter()
        with feedback.layers(model, "the original model"):
            reference = predict(model, fam.name, images, args.dtype, parallel)
        ref_seconds = time.perf_counter() - start
    patch_model(model, sigma=args.sigma, t_early=args.t_early, config=config,
                memory=args.memory or (None if config is not None else _default_memory(fam)))
    feedback.step("the AVGGT model")
    start = time.perf_counter()
    with feedback.layers(model, "the AVGGT model"):
        result = predict(model, fam.name, images, args.dtype, parallel)
    seconds = time.perf_counter() - start
    if not lead:
        feedback.close()
        return 0

    feedback.step("writing outputs")
    arrays = to_numpy(result)
    arrays["images"] = images.float().cpu().numpy()
    arrays["names"] = np.array(names)  # the input files, or a video's frames as <video>_<index>.png
    arrays["settings"] = np.array(json.dumps(_run_settings(args, model)))
    np.savez_compressed(outputs["out"], **arrays)
    print(f"wrote {outputs['out']} ({', '.join(sorted(arrays))})")
    failures = _write_outputs(arrays, outputs, names)
    feedback.close()
    if reference is not None:
        rows = [{"output": k, "max deviation": describe_deviation(result[k], reference[k])} for k in sorted(result)]
        print(table(rows))
        print(f"original {ref_seconds:.2f} s, AVGGT {seconds:.2f} s, speedup {ref_seconds / seconds:.2f}x")
    print(f"model: {what}")
    print(f"AVGGT: {_settings(model)}")
    print(f"load {load_seconds:.1f} s, AVGGT forward {seconds:.2f} s, {_peak_memory(args.device)}")
    for line in failures:
        print(f"avggt run: {line}", file=sys.stderr)
    return 1 if failures else 0


def _stream_model(args: argparse.Namespace, fam: Family, config: AVGGTConfig | None, outputs: dict[str, Path]) -> int:
    """``avggt run --stream``: the frames decoded, run and moved to host memory one at a time,
    a status line a frame (frames/s, the cache's size), then the outputs ``run`` writes."""
    from .images import iter_inputs
    from .results import to_numpy
    from .streaming import stream

    frames = iter_inputs(args.images, args.width, fam.patch, args.every, args.max_frames)
    first = next(frames)  # a missing or unreadable input fails here, before the model loads
    feedback = Feedback(args, 3, "avggt run --stream")
    model, what, load_seconds = _load_model(args, fam, feedback)
    session = stream(model, args.sigma, config=config, t_early=args.t_early, dtype=args.dtype,
                     memory=args.memory or (None if config is not None else _default_memory(fam)))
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
    feedback.step("writing outputs")
    arrays = to_numpy({k: torch.stack([s[k] for s in steps]) for k in steps[0]})
    arrays["images"] = torch.stack(images).float().numpy()
    arrays["names"] = np.array(names)
    arrays["settings"] = np.array(json.dumps({**_run_settings(args, model), "stream": True}))
    np.savez_compressed(outputs["out"], **arrays)
    print(f"wrote {outputs['out']} ({', '.join(sorted(arrays))})")
    failures = _write_outputs(arrays, outputs, names)
    feedback.close()
    print(f"model: {what}")
    print(f"AVGGT: {_settings(model)}, a frame a step")
    print(f"load {load_seconds:.1f} s, {len(steps)} frames in {seconds:.2f} s ({len(steps) / seconds:.2f} frames/s), "
          f"cache {session.cache_bytes() / 1e6:.1f} MB ({session.cache_bytes() / len(steps) / 1e6:.2f} MB a frame), "
          f"{_peak_memory(args.device)}")
    for line in failures:
        print(f"avggt run: {line}", file=sys.stderr)
    return 1 if failures else 0


PLAN_QUIET_S = 2.0  # avggt plan shows progress lines once it has run this long


def _plan(args: argparse.Namespace) -> int:
    from .bench import write_rows
    from .planning import plan

    if args.out:
        _check_output("--out", args.out, create=True)
    if FAMILIES[args.model].stream_step is not None:
        return _plan_stream(args)
    memory = args.memory or "heads"
    _check_memory(FAMILIES[args.model], memory)
    _check_t_early(args.t_early)
    started = time.perf_counter()

    def progress(line: str) -> None:  # a line a traced forward on stderr, once the plan has taken a while
        elapsed = time.perf_counter() - started
        if elapsed > PLAN_QUIET_S and not args.quiet:
            print(f"avggt plan: {line} ({elapsed:.0f} s so far)", file=sys.stderr, flush=True)

    patch = FAMILIES[args.model].patch
    args.size = args.size or f"{518 // patch * patch}x{392 // patch * patch}"
    rows = plan(args.model, args.frames, args.size, args.sigmas, args.dtype, args.gpu, args.tflops, args.mem_gb, args.efficiency,
                memory=memory, t_early=args.t_early, progress=progress)
    first = rows[0]
    exact = "exact" if first["exact"] else "lossy"
    print(f"{args.model} at {args.size}, {args.dtype} (weights fp32, autocast), memory mode {memory} ({exact}), "
          f"{first['gpu']}; model: {first['source']}")
    print("TFLOPs as torch's FlopCounterMode counts them; TMACs: multiply-adds (fvcore-style, what papers quote), half of it")
    print(table(rows, ["setting", "frames", "TFLOPs", "TMACs", "FLOP speedup", "memory GB", "seconds", "fits"]))
    largest = {r["setting"]: r["max frames"] for r in rows}
    print(table([{"setting": k, "largest frame count that fits": v} for k, v in largest.items()]))
    if args.out:
        print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0


def _plan_stream(args: argparse.Namespace) -> int:
    """``avggt plan`` of a causal model: the cache a frame adds, and the frames a 24 and an 80 GB
    card (and ``--mem-gb``) hold, upstream's stream against AVGGT's at each of ``--sigmas``
    (``--frames``, ``--tflops`` and ``--efficiency``, of a whole-sequence plan, do not apply)."""
    from .bench import write_rows
    from .planning.stream import CARDS_GB, plan_stream

    memory = args.memory or _default_memory(FAMILIES[args.model])
    _check_memory(FAMILIES[args.model], memory)
    cards = tuple(sorted({*CARDS_GB, *([args.mem_gb] if args.mem_gb else [])}))
    size = args.size or "518x392"
    feedback = Feedback(args, 1, "avggt plan")
    feedback.step(f"stepping {args.model} on fake tensors: upstream's stream and {len(args.sigmas)} sigmas")
    _check_t_early(args.t_early)
    rows, what = plan_stream(args.model, args.sigmas, size, args.dtype, cards, memory, args.t_early)
    feedback.close()
    print(f"{args.model} streaming at {size}, {args.dtype} (weights fp32, autocast), a frame a step, each step's "
          f"outputs moved to host memory; upstream: the unpatched model, AVGGT: memory mode {memory}; model: {what}")
    print(table(rows))
    if args.out:
        print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0


def _view(args: argparse.Namespace) -> int:
    from .results import load_result
    from .viewer import serve

    if args.result is None:
        result, what = _random_result(args)
        print(f"showing the result of {what} on random images", file=sys.stderr)
    else:
        result = load_result(args.result)
    server = serve(result, host=args.host, port=args.port, max_points=args.max_points)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return 0


def _random_result(args: argparse.Namespace) -> tuple[dict[str, np.ndarray], str]:
    """``avggt view --weights random``: a run of the random-weight model on random images."""
    from .inference import predict
    from .results import to_numpy
    from .weights import build_model
    from .testing import random_images

    fam = FAMILIES[args.model]
    model, what = build_model(fam.name, RANDOM)
    images = random_images(1, 4, 6 * fam.patch, 8 * fam.patch)[0]
    arrays = to_numpy(predict(model, fam.name, images))
    arrays["images"] = images.numpy()
    return arrays, what


EXAMPLES = {
    "demo": "avggt demo\n  avggt demo --frames 8 32 --sigmas 4 9",
    "run": ("avggt run --model vggt --weights facebook/VGGT-1B --images photos/ --preview preview.png --compare\n"
            "  avggt run --model pi3 --weights random --images clip.mp4 --every 10 --max-frames 30\n"
            "  avggt run --model da3 --weights model.safetensors --images photos/*.jpg --ply points.ply"),
    "eval": "avggt eval --dataset 7scenes/chess --format 7scenes --model vggt --weights facebook/VGGT-1B --configs vggt_sigma4 --stride 3",
    "analyze": "avggt analyze --model vggt --weights random --images photos/ --rotation --sweep t_early=0..12",
    "plan": "avggt plan --model vggt --frames 300 800 2000 --sigmas 2 4 9 --gpu h100",
    "view": "avggt view result.npz\n  avggt view --weights random --model vggt",
}


def _sub(sub: Any, name: str, help: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help, description=help, epilog=f"example:\n  {EXAMPLES[name]}",
                          formatter_class=Formatter)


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


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="avggt", description="AVGGT: faster VGGT, pi3, VGGT-Omega, Depth Anything 3 and "
                                  "MapAnything inference, patched in place.", formatter_class=Formatter,
                                  epilog="example:\n  avggt demo\n  avggt run --model vggt --weights random --images photos/\n"
                                  "  avggt COMMAND --help")
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from .demo import FRAMES, REPEATS, SIGMAS

    demo = _sub(sub, "demo", "original vs AVGGT(4/9) on a random-weight VGGT aggregator (no downloads; about a minute on 2 CPU cores)")
    demo.add_argument("--frames", type=int, nargs="+", default=list(FRAMES), help="frame counts")
    demo.add_argument("--size", type=int, default=196, help="square image side in pixels, a multiple of 14")
    demo.add_argument("--sigmas", type=int, nargs="+", default=list(SIGMAS), help="AVGGT sigmas to compare")
    demo.add_argument("--full", action="store_true", help="VGGT's real width: 1024 channels, 16 heads")
    demo.add_argument("--repeats", type=int, default=REPEATS, help="timed rounds, the methods in turns, after the FLOP-counting one")
    _quiet(demo)
    demo.set_defaults(func=_demo)

    run = _sub(sub, "run", "run a model patched with AVGGT on images or a video; write its outputs")
    _model_arguments(run)
    _input_arguments(run, "a folder of images, image files, a glob pattern or one video (.mp4, .mov, ...)")
    run.add_argument("--sigma", type=int, default=None, help="AVGGT sigma (None: the config's or the family preset's, 4)")
    run.add_argument("--config", default=None, help=f"config file or name ({', '.join(available_configs())})")
    run.add_argument("--out", default="result.npz", help="output .npz")
    run.add_argument("--ply", default=None, help="also write a coloured point cloud (.ply) here")
    run.add_argument("--compare", action="store_true", help="also run the unpatched model; print agreement and speedup")
    _memory(run, "a --config's own, else heads")
    _t_early(run)
    run.add_argument("--timeout", type=float, default=600.0, help="under torchrun: seconds a process waits for the others before failing")
    run.add_argument("--colmap", default=None, metavar="OUT_DIR",
                     help="also write a COLMAP model: OUT_DIR/sparse/0 and OUT_DIR/images (needs avggt[colmap])")
    run.add_argument("--preview", default=None, metavar="PNG", help="also draw the points and camera path (needs avggt[plot])")
    run.add_argument("--stream", action="store_true",
                     help="a causal model a frame at a time with AVGGT's small cache; frames decoded one by one")
    run.set_defaults(func=_run)

    ev = _sub(sub, "eval", "paper-style metrics of the original model and AVGGT configs on a dataset folder")
    ev.add_argument("--dataset", required=True, help="the dataset folder (one scene / sequence, or a 7-Scenes scene)")
    ev.add_argument("--format", required=True, choices=["7scenes", "tum", "colmap", "images"],
                    help="'images' has no ground truth: agreement with the unpatched model only")
    ev.add_argument("--configs", nargs="+", default=None, help="config names or files to compare with the original (None: the family preset)")
    ev.add_argument("--stride", type=int, default=1, help="take every stride-th frame (the paper: 3)")
    ev.add_argument("--max-frames", type=int, default=None, help="at most this many frames per scene")
    ev.add_argument("--repeats", type=int, default=1, help="timed runs per setting after the FLOP-counting one")
    ev.add_argument("--out", default="eval", help="writes OUT.csv, OUT.md and OUT.json")
    ev.add_argument("--point-stride", type=int, default=4, help="point metrics on every N-th pixel of each axis")
    ev.add_argument("--icp", type=float, default=None, metavar="DISTANCE",
                    help="refine the point-map alignment by ICP with this pairing distance (pi3: 0.1 m)")
    _t_early(ev)
    _model_arguments(ev)
    ev.set_defaults(func=_eval)

    from .planning import EFFICIENCY, GPUS

    pl = _sub(sub, "plan", "FLOPs, peak memory, time and the largest frame count that fits, before a run (no weights, no GPU)")
    pl.add_argument("--model", default=DEFAULT_FAMILY, choices=FAMILY_NAMES, help="model family")
    pl.add_argument("--frames", type=int, nargs="+", default=[300, 800, 2000], help="frame counts")
    pl.add_argument("--size", default=None,
                    help="image WIDTHxHEIGHT, multiples of the patch size (default: 518x392; VGGT-Omega, 16-pixel patches: 512x384)")
    pl.add_argument("--sigmas", type=int, nargs="+", default=[2, 4, 9], help="AVGGT sigmas to plan beside the original")
    pl.add_argument("--dtype", default="bf16", choices=["bf16", "fp16", "fp32"], help="autocast dtype")
    pl.add_argument("--gpu", default="h100", choices=sorted(GPUS), help="the card; --tflops / --mem-gb override it")
    pl.add_argument("--tflops", type=float, default=None, help="the card's dense peak TFLOPs in --dtype")
    pl.add_argument("--mem-gb", type=float, default=None, help="the card's memory in GB")
    pl.add_argument("--efficiency", type=float, default=EFFICIENCY, help="share of the peak a forward reaches")
    pl.add_argument("--out", default=None, help="also write OUT.csv and OUT.md")
    _memory(pl, "heads")
    _t_early(pl)
    _quiet(pl)
    pl.set_defaults(func=_plan)

    an = _sub(sub, "analyze", "per-layer attention statistics, rotation test, suggested t_early, ablation sweeps")
    _input_arguments(an, "a folder of images, image files, a glob pattern or one video (a few frames)", max_frames=4)
    an.add_argument("--layers", type=int, nargs="+", default=None, help="global layers to analyse (None: all)")
    an.add_argument("--topk", type=int, default=50, help="keys per query kept for the statistics")
    an.add_argument("--rotation", action="store_true", help="also run the 180-degree rotation test")
    an.add_argument("--sweep", action="append", default=[], help="e.g. t_early=0..12 or sigma=1,2,4,6,9 (repeatable)")
    an.add_argument("--plots", default=None, help="write PNG plots into this folder (needs matplotlib)")
    an.add_argument("--out", default="analysis.json", help="the report (.json is added to a name without extension)")
    _model_arguments(an)
    an.set_defaults(func=_analyze)

    view = _sub(sub, "view", "an interactive web viewer of a 'run' result (needs avggt[view])")
    view.add_argument("result", nargs="?", default=None, help="the .npz that 'avggt run' wrote (or --weights random)")
    view.add_argument("--weights", choices=[RANDOM], default=None, help="show a random-weight model's result on random images instead")
    view.add_argument("--model", default=DEFAULT_FAMILY, choices=FAMILY_NAMES, help="with --weights random: the family")
    view.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1: this machine only)")
    view.add_argument("--port", type=int, default=8080, help="port")
    view.add_argument("--max-points", type=int, default=VIEW_MAX_POINTS, help="draw at most this many points")
    view.set_defaults(func=_view)
    return top


def _memory(p: argparse.ArgumentParser, default: str) -> None:
    from .modes import MEMORY_MODES, MODE_SUMMARIES

    modes = "\n".join(f"  {k}: {MODE_SUMMARIES[k]} ({'exact' if exact else 'lossy'})" for k, exact in MEMORY_MODES.items())
    p.add_argument("--memory", default=None, choices=list(MEMORY_MODES), help=f"memory mode (default: {default}):\n{modes}")


def _t_early(p: argparse.ArgumentParser) -> None:
    p.add_argument("--t-early", type=int, default=None,
                   help="global layers converted to frame attention, the first ones (None: the config's or the family preset's)")


def _quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _input_arguments(p: argparse.ArgumentParser, what: str, max_frames: int | None = None) -> None:
    p.add_argument("--images", required=True, nargs="+", help=what)
    p.add_argument("--every", type=int, default=1, help="take every N-th frame or image")
    p.add_argument("--max-frames", type=int, default=max_frames, help="use at most this many frames or images")


def _model_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=FAMILY_NAMES, help="model family")
    p.add_argument("--weights", required=True,
                   help="a local .safetensors / .pt file, a Hugging Face id (owner/repo or owner/repo/file), or 'random' "
                        "(the upstream class with random weights where installed, else avggt's small stand-in)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    p.add_argument("--dtype", default="bf16" if torch.cuda.is_available() else "fp32", choices=["fp32", "bf16", "fp16"],
                   help="autocast dtype")
    p.add_argument("--width", type=int, default=None,
                   help="image width after resizing, a multiple of the patch size (None: 518; VGGT-Omega 512)")
    p.add_argument("--model-class", default=None, help="use this class instead of upstream's, as 'package.module:Class'")
    _quiet(p)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    os.environ.setdefault("DA3_LOG_LEVEL", "WARN")  # Depth Anything 3 logs every forward's reference view to stdout
    if args.command == "view" and (args.result is None) == (args.weights is None):
        print("avggt view: give a result .npz or --weights random (one of them)", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except (OSError, ValueError, ImportError) as err:
        print(f"avggt {args.command}: {err}", file=sys.stderr)
        return 2
