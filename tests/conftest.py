"""Suite-wide settings: under pytest-xdist each worker computes on one thread, and so do
the processes it starts (benchmarks, the CLI, distributed ranks), so the workers share the
machine's cores instead of oversubscribing them (OpenMP threads that spin on a busy core
slow everything beside them)."""

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"


def pytest_collection_modifyitems(config, items):
    """The slow tests first (in their order), so that the workers end on short tests rather
    than one of them on a long one while the other waits."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
