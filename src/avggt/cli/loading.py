"""The model a command runs, built after every check: seeded, on its device, timed."""

from __future__ import annotations

import argparse
import time

import torch

from ..adapters.family import Family
from .progress import Feedback


def load_model(args: argparse.Namespace, fam: Family, feedback: Feedback) -> tuple[torch.nn.Module, str, float]:
    """``--weights`` of ``fam`` built (``--model-class`` where given) on ``--device``, torch's
    generator seeded with ``--seed`` first so that random weights are the same every run; the
    model, what it is in words, and the seconds it took."""
    from ..weights import RANDOM, build_model, random_stand_in_reason

    if args.weights == RANDOM and (why := random_stand_in_reason(fam.name, getattr(args, "model_class", None))):
        feedback.say(f"--weights random builds avggt's small stand-in: {why}")  # said up front, not only in the summary
    feedback.step(f"loading {fam.name} weights ({args.weights})")
    start = time.perf_counter()
    torch.manual_seed(args.seed)
    model, what = build_model(fam.name, args.weights, args.model_class)
    model = model.to(args.device)
    return model, what, time.perf_counter() - start
