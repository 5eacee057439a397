"""The ``avggt`` parser, one subcommand a module, and ``main``: a refused argument or input
ends the command with its message and exit status 2."""

from __future__ import annotations

import argparse
import os
import sys

from . import analyze, demo, eval, plan, run, view
from .arguments import Formatter

COMMANDS = (demo, run, eval, plan, analyze, view)  # in the order --help lists them


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="avggt", description="AVGGT: faster VGGT, StreamVGGT, pi3, VGGT-Omega, Depth Anything 3 "
                                  "and MapAnything inference, patched in place.", formatter_class=Formatter,
                                  epilog="example:\n  avggt demo\n  avggt run --model vggt --weights random --images photos/\n"
                                  "  avggt COMMAND --help")
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_to(sub)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    os.environ.setdefault("DA3_LOG_LEVEL", "WARN")  # Depth Anything 3 logs every forward's reference view to stdout
    try:
        return args.func(args)
    except (OSError, ValueError, ImportError) as err:
        print(f"avggt {args.command}: {err}", file=sys.stderr)
        return 2
