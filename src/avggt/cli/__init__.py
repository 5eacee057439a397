"""The ``avggt`` command line: ``demo`` (no downloads), ``run`` (a user's model on images or a
video), ``eval`` (metrics on a dataset folder), ``analyze`` (per-layer attention analysis),
``plan`` (cost before a run) and ``view`` (a run's result in the browser, or as a .glb).

One module a command (each parses its arguments, calls the library and reports), over shared
modules: :mod:`.arguments` (options, defaults and their checks), :mod:`.progress` (the bar),
:mod:`.outputs` (what ``run`` writes), :mod:`.formatting` (numbers and tables),
:mod:`.loading` (the model) and :mod:`.parallel` (torchrun). Every argument and output path is
checked before any weights are read; progress goes to stderr, results to stdout."""

from .app import main, parser

__all__ = ["main", "parser"]
