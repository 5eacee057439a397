"""What ``avggt run`` writes, offline and streaming alike: the npz (with the input names and
the settings it was made with), then each output asked for (PLY, COLMAP, preview, glb), each
written beside its target and renamed over it (:func:`avggt.results.atomic_output`), so a
crash never leaves half a file; one output failing does not cancel the others, and the
failures are reported at the end."""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .. import results
from ..framestore import FrameStore
from .progress import Feedback


def settings_line(model: torch.nn.Module) -> str:
    """The patched model's AVGGT settings in one line."""
    from ..patch import patch_config

    cfg = patch_config(model)
    strides = "x".join(map(str, cfg.strides))
    return (f"{cfg.family}, sigma {cfg.sigma} (strides {strides}), t_early {cfg.t_early}, t_end {cfg.t_end}, "
            f"first frame kept whole: {'yes' if cfg.keep_first_frame else 'no'}, backend {cfg.backend}, "
            f"memory {cfg.memory}")


def run_settings(args: argparse.Namespace, model: torch.nn.Module) -> dict[str, Any]:
    """What a result was made with, stored in its npz (``settings``, JSON)."""
    from ..patch import patch_config

    given = {k: getattr(args, k) for k in ("model", "weights", "model_class", "images", "every", "max_frames", "width", "dtype",
                                            "device", "seed", "stream", "stream_mode")}
    return {**given, "avggt": patch_config(model).to_dict()}


def write_all(args: argparse.Namespace, model: torch.nn.Module, arrays: dict[str, np.ndarray] | FrameStore,
              outputs: dict[str, Path], names: list[str], feedback: Feedback) -> list[str]:
    """The npz of ``arrays`` (plus ``names`` and ``settings``; a stream's :class:`FrameStore`
    holds its own), then every other output that can be written; the feedback closed.
    Returns a line for each output that could not be."""
    feedback.step("writing outputs")
    if isinstance(arrays, FrameStore):  # a stream's: it holds the names and settings, and makes the npz a frame at a time
        arrays.write_npz(outputs["out"])
    else:
        arrays["names"] = np.array(names)  # the input files, or a video's frames as <video>_<index>.png
        arrays["settings"] = np.array(json.dumps(run_settings(args, model)))
        results.write_npz(outputs["out"], arrays)
    print(f"wrote {outputs['out']} ({', '.join(sorted(arrays))})")
    failures = []
    for name, write in _writers(arrays, outputs, names).items():
        if name in outputs:
            try:
                print(write())
            except Exception as err:  # noqa: BLE001 - one output failing must not cancel the others
                failures.append(f"--{name} {outputs[name]} was not written: {err}")
    feedback.close()
    return failures


def exit_code(failures: list[str]) -> int:
    """Report ``failures`` on stderr, last; 1 where there are any."""
    for line in failures:
        print(f"avggt run: {line}", file=sys.stderr)
    return 1 if failures else 0


def _writers(arrays: dict[str, np.ndarray], outputs: dict[str, Path], names: list[str]) -> dict[str, Callable[[], str]]:
    """Each output but the npz: a function that writes it and says what it wrote. The
    confidence rule they share is found once, by the first that needs it (three passes over a
    stream's store, not three an output)."""
    cut = functools.cache(lambda: results.confidence_cut(arrays))

    def ply() -> str:
        return f"wrote {outputs['ply']} ({results.write_confident_ply(outputs['ply'], arrays, cut())})"

    def colmap() -> str:
        from ..colmap import write_colmap

        counts = write_colmap(arrays, outputs["colmap"], image_names=names, conf_quantile=cut())
        return (f"wrote a COLMAP model to {outputs['colmap']}: sparse/0 ({counts['cameras']} cameras, {counts['points']:,} points) "
                "and images/ (the images as the model saw them)")

    def preview() -> str:
        from ..preview import save_preview

        save_preview(arrays, outputs["preview"], conf_quantile=cut())
        return f"wrote {outputs['preview']}"

    return {"ply": ply, "colmap": colmap, "preview": preview, "glb": lambda: write_glb_file(arrays, outputs["glb"], cut())}


def write_glb_file(arrays: results.Result, path: Path, quantile: float | results.Cut = results.CONF_QUANTILE) -> str:
    """``arrays``' scene written to the glTF binary ``path`` (:func:`avggt.glb.write_glb`); what was written, in words."""
    from ..glb import NOMINAL_FOV, write_glb

    counts = write_glb(path, arrays, quantile)
    cameras = f"{counts['cameras']} camera frusta" if counts["cameras"] else "no camera frusta: the outputs hold no cameras"
    if counts["nominal"]:
        cameras += f", {counts['nominal']} at a nominal {math.degrees(NOMINAL_FOV):.0f}-degree field of view (unusable focal lengths)"
    return f"wrote {path} ({counts['kept']}; {cameras})"
