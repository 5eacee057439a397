"""``avggt view``: an interactive web viewer of a ``run`` result, or the result written as a
glTF binary (``--glb``) for any 3D viewer."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..adapters.registry import DEFAULT_FAMILY
from ..viewer import MAX_POINTS
from ..weights import RANDOM
from .arguments import FAMILY_NAMES, add_command, check_output, seed_option, serve_options
from .outputs import write_glb_file

EXAMPLE = "avggt view result.npz\n  avggt view --weights random --model vggt\n  avggt view result.npz --glb scene.glb"


def add_to(sub: Any) -> None:
    p = add_command(sub, "view", "an interactive web viewer of a 'run' result (needs avggt[view]), or --glb: the result as a .glb",
                    EXAMPLE)
    p.add_argument("result", nargs="?", default=None,
                   help="the .npz that 'avggt run' wrote, or a --stream run's frame store (or --weights random)")
    p.add_argument("--weights", choices=[RANDOM], default=None, help="show a random-weight model's result on random images instead")
    p.add_argument("--model", default=DEFAULT_FAMILY, choices=FAMILY_NAMES, help="with --weights random: the family")
    seed_option(p)
    p.add_argument("--glb", default=None, metavar="GLB",
                   help="write the scene (confident points, camera frusta) to this glTF binary instead of serving it (needs avggt[glb])")
    serve_options(p)
    p.add_argument("--max-points", type=int, default=MAX_POINTS, help="draw at most this many points")
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from ..framestore import load_result  # a result .npz, or a stream's frame store (a folder)
    from ..viewer import random_result, serve, until_ctrl_c

    if (args.result is None) == (args.weights is None):
        raise ValueError("give a result .npz or --weights random (one of them)")
    if args.glb:
        from ..glb import require_trimesh

        check_output("--glb", args.glb)
        require_trimesh()
    if args.result is None:
        result, what = random_result(args.model, args.seed)
        print(f"showing the result of {what} on random images", file=sys.stderr)
    else:
        result = load_result(args.result)
    if args.glb:
        print(write_glb_file(result, Path(args.glb)))
        return 0
    server = serve(result, host=args.host, port=args.port, max_points=args.max_points)
    until_ctrl_c()
    server.stop()
    return 0
