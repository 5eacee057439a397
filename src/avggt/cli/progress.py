"""Progress on stderr, shared by every command: a tqdm bar on a terminal wide enough to hold
one (during a forward it counts the model's global layers), plain status lines otherwise,
nothing with ``--quiet``."""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator, TextIO

import torch

MIN_BAR_COLUMNS = 20  # narrower (a terminal of 0 columns draws no bar at all): plain lines instead


def bar_fits(stream: TextIO) -> bool:
    """Whether ``stream`` is a terminal a bar can be drawn on: one at least
    :data:`MIN_BAR_COLUMNS` wide (one that cannot say its width gets tqdm's default)."""
    if not getattr(stream, "isatty", lambda: False)():
        return False
    try:
        columns = os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return True
    return columns >= MIN_BAR_COLUMNS


class Feedback:
    """A command's progress: ``step`` starts each of ``total`` steps, ``say`` prints a status
    line (above the bar, not into it), ``layers`` counts a forward's global layers on the bar."""

    def __init__(self, quiet: bool, total: int, desc: str, stream: TextIO | None = None) -> None:
        from tqdm import tqdm

        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.started = False
        self.bar = tqdm(total=total, desc=desc, file=self.stream, disable=quiet or not bar_fits(self.stream), leave=False)

    def step(self, what: str) -> None:
        """Start the step ``what`` (the bar advances when the next one starts or on ``close``)."""
        if self.bar.disable:
            if not self.quiet:
                print(f"... {what}", file=self.stream, flush=True)
        else:
            if self.started:
                self.bar.update()
            self.started = True
            self.bar.set_postfix_str(what)

    def say(self, line: str) -> None:
        """A status line, above the bar (not into it); none with ``--quiet``."""
        if not self.quiet:
            self.warn(line)

    def warn(self, line: str) -> None:
        """A line that must be seen: as :meth:`say` writes it, and with ``--quiet`` too."""
        if self.bar.disable:
            print(line, file=self.stream, flush=True)
        else:
            self.bar.write(line, file=self.stream)

    @contextlib.contextmanager
    def layers(self, model: torch.nn.Module, what: str) -> Iterator[None]:
        """While a forward of ``model`` runs the step ``what``, the bar counts its global layers."""
        from ..adapters.registry import detect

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
