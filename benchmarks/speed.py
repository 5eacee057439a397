"""Speed, FLOPs and peak memory vs frame count for the VGGT and pi3 trunks (random weights).

For each (family, frames) one subprocess counts every method's FLOPs and then times the
methods in turn, ``--repeats`` rounds (medians), so drifts of a shared machine hit them
alike. Peak memory comes from one forward per method in a subprocess of its own (CPU: peak
RSS; CUDA: ``torch.cuda.max_memory_allocated``). Writes speed.csv,
speed.md and (with matplotlib) speed.png: time vs frames, and measured beside
FLOP-predicted speedup vs frames.

    python benchmarks/speed.py                                   # CPU defaults (width 256)
    python benchmarks/speed.py --full --frames 32 --methods original sigma4 sigma4-reference
    python benchmarks/speed.py --compile --methods original sigma4      # eager and torch.compile'd, in turns
    python benchmarks/speed.py --upstream --frames 32 --methods original sigma4 --no-memory   # the upstream classes

"speedup" is over the original run the same way (eager or compiled); "vs eager original"
is over the eager original.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import METHOD_HELP, TRUNKS, Method, build_trunk, trunk_call  # noqa: E402

from avggt.bench import format_table, write_rows  # noqa: E402

COLUMNS = ["family", "frames", "method", "seconds", "GFLOPs", "speedup", "FLOP-predicted", "efficiency", "vs eager original",
           "peak MB", "forward MB"]


def _setup(spec: dict):
    from avggt.inference import DTYPES

    model = build_trunk(spec["family"], spec["width"], spec["heads"], DTYPES[spec["dtype"]], spec["device"], spec["upstream"])
    return model, trunk_call(model, spec["family"], spec["frames"], spec["size"], spec["size"])


def timing_worker(spec: dict) -> dict:
    """Every method's FLOPs and median time, the methods timed in turns over ``repeats``
    rounds (:func:`avggt.bench.measure_in_turns`) so a slow spell hits them alike. With
    ``compile``, each method also runs ``torch.compile``d (``dynamic=False``), compiled once
    before the rounds, as "<method>+compile"."""
    import torch

    from avggt.bench import measure_in_turns

    model, call = _setup(spec)
    setups = {name: (lambda m=Method.parse(name): m.apply(model)) for name in spec["methods"]}
    calls = {}
    if spec.get("compile"):
        compiled = torch.compile(call, backend=spec["compile_backend"], dynamic=False)
        warm: set[str] = set()

        def compiled_setup(name: str) -> None:
            Method.parse(name).apply(model)
            if name not in warm:
                with torch.no_grad():
                    compiled()  # compiles this method's graph outside the timed rounds
                warm.add(name)

        for name in spec["methods"]:
            setups[f"{name}+compile"] = lambda n=name: compiled_setup(n)
            calls[f"{name}+compile"] = compiled
    found = measure_in_turns(setups, call, spec["repeats"], spec["device"], calls=calls)
    return {name: {"seconds": m.seconds, "flops": m.flops} for name, m in found.items()}


def memory_worker(spec: dict) -> dict:
    """Peak memory of one forward of one method in a fresh process: CUDA
    ``max_memory_allocated``, else the process's peak RSS and its growth during the forward."""
    import torch

    from avggt.bench import peak_rss_bytes

    model, call = _setup(spec)
    Method.parse(spec["method"]).apply(model)
    cuda = torch.device(spec["device"]).type == "cuda"
    before = peak_rss_bytes() / 2**20
    with torch.no_grad():
        call()
    if cuda:
        peak = torch.cuda.max_memory_allocated(spec["device"]) / 2**20
        return {"peak MB": peak, "forward MB": peak}
    peak = peak_rss_bytes() / 2**20
    return {"peak MB": peak, "forward MB": peak - before}


WORKERS = {"timing": timing_worker, "memory": memory_worker}


def run_worker(kind: str, spec: dict) -> dict:
    done = subprocess.run([sys.executable, __file__, "--worker", json.dumps({"kind": kind, **spec})], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"benchmark worker failed for {spec}:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def plot(rows: list[dict], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    families = sorted({r["family"] for r in rows})
    fig, axes = plt.subplots(len(families), 2, figsize=(11, 4 * len(families)), squeeze=False)
    for (ax_t, ax_s), family in zip(axes, families):
        for method in dict.fromkeys(r["method"] for r in rows if r["family"] == family):
            sel = [r for r in rows if r["family"] == family and r["method"] == method]
            frames = [r["frames"] for r in sel]
            line = ax_t.plot(frames, [r["seconds"] for r in sel], marker="o", label=method)[0]
            if method != "original":
                ax_s.plot(frames, [r["speedup"] for r in sel], marker="o", color=line.get_color(), label=f"{method} measured")
                ax_s.plot(frames, [r["FLOP-predicted"] for r in sel], ls="--", color=line.get_color(), label=f"{method} FLOP-predicted")
        ax_t.set(title=f"{family}: time per forward", xlabel="frames", ylabel="seconds", xscale="log", yscale="log")
        ax_s.set(title=f"{family}: speedup over original", xlabel="frames", ylabel="x", xscale="log")
        ax_t.legend(fontsize=8)
        ax_s.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=METHOD_HELP)
    p.add_argument("--families", nargs="+", default=["vggt", "pi3"], choices=sorted(TRUNKS))
    p.add_argument("--frames", type=int, nargs="+", default=[4, 8, 16, 32])
    p.add_argument("--methods", nargs="+", default=["original", "g2f", "sigma2", "sigma4", "sigma9"])
    p.add_argument("--size", type=int, default=224, help="square image side (multiple of 14)")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--full", action="store_true", help="the real width: 1024 channels, 16 heads")
    p.add_argument("--upstream", action="store_true",
                   help="the trunks of the families' upstream classes (installed or on PYTHONPATH; vggt, pi3) at their own size")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=3, help="timing rounds (each times every method once)")
    p.add_argument("--no-memory", action="store_true", help="skip the per-method peak-memory runs")
    p.add_argument("--compile", action="store_true", help="also time each method torch.compile'd (dynamic=False), in the same turns")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend for --compile (default inductor)")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        print(json.dumps(WORKERS[spec.pop("kind")](spec)))
        return
    if args.full:
        args.width, args.heads = 1024, 16
    methods = [Method.parse(m).name for m in args.methods]
    if "original" not in methods:
        methods.insert(0, "original")

    rows = []
    for family in args.families:
        usable = [m for m in methods if family == "vggt" or not m.endswith("-heads")]
        for frames in args.frames:
            spec = dict(family=family, frames=frames, size=args.size, width=args.width, heads=args.heads,
                        dtype=args.dtype, device=args.device, upstream=args.upstream)
            timing = run_worker("timing", {**spec, "methods": usable, "repeats": args.repeats, "compile": args.compile,
                                          "compile_backend": args.compile_backend})
            for method in timing:
                base = timing["original+compile" if method.endswith("+compile") else "original"]
                eager = method.removesuffix("+compile")
                memory = {} if args.no_memory or eager != method else run_worker("memory", {**spec, "method": method})
                t = timing[method]
                row = {"family": family, "frames": frames, "method": method, "seconds": t["seconds"],
                       "GFLOPs": t["flops"] / 1e9, "speedup": base["seconds"] / t["seconds"],
                       "FLOP-predicted": base["flops"] / t["flops"], "vs eager original": timing["original"]["seconds"] / t["seconds"],
                       **memory}
                row["efficiency"] = row["speedup"] / row["FLOP-predicted"]
                rows.append(row)
                print(format_table([row], COLUMNS).splitlines()[-1], flush=True)

    out = Path(args.out)
    written = write_rows(rows, out / "speed", COLUMNS)
    if plot(rows, out / "speed.png"):
        written.append(out / "speed.png")
    what = "upstream classes" if args.upstream else f"width {args.width}, {args.heads} heads"
    print(f"\n{what}, {args.size}x{args.size}, {args.dtype} on {args.device}\n{format_table(rows, COLUMNS)}")
    print("wrote " + ", ".join(map(str, written)) + ("" if len(written) == 3 else " (no plot: pip install matplotlib)"))


if __name__ == "__main__":
    main()
