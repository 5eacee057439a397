"""Where the memory modes keep what the heads read: the offload store's side-stream copies and
the waits of their readers, run on CPU with fake CUDA streams (CI has no GPU)."""

from __future__ import annotations

import contextlib

import pytest
import torch

import avggt
from avggt.memory.storage import HostStore, default_store, using_store
from avggt.testing import build, make_sensitive, random_images


class FakeStreams:
    """Records what a :class:`HostStore` asks of CUDA's streams, in order."""

    def __init__(self) -> None:
        self.log: list[str] = []
        self.events: list[FakeEvent] = []

    def new(self, device):
        return FakeStream(self, "side")

    def current(self, device):
        return FakeStream(self, "current")

    @contextlib.contextmanager
    def on(self, stream):
        self.log.append(f"on {stream.name}")
        yield
        self.log.append("off")

    def event(self):
        self.events.append(FakeEvent(self))
        return self.events[-1]

    def keep_alive(self, t, stream):
        self.log.append("keep alive")


class FakeStream:
    def __init__(self, streams: FakeStreams, name: str) -> None:
        self.streams, self.name = streams, name

    def wait_stream(self, other: FakeStream) -> None:
        self.streams.log.append(f"{self.name} waits for {other.name}")


class FakeEvent:
    def __init__(self, streams: FakeStreams) -> None:
        self.streams, self.recorded, self.synced = streams, False, False

    def record(self, stream: FakeStream) -> None:
        self.recorded = True
        self.streams.log.append(f"record on {stream.name}")

    def synchronize(self) -> None:
        self.synced = True
        self.streams.log.append("host waits")


def offloading(model, streams: FakeStreams):
    """``model``'s offload store one whose every copy is a device-to-host one (CPU tensors
    taken for CUDA ones), over ``streams``."""
    store = HostStore(streams, accelerated=lambda t: True)
    return using_store(model, lambda memory: store if memory == "offload" else default_store(memory))


def model_of(family: str):
    torch.manual_seed(0)
    kwargs = dict(head_depth=2, dec_depth=8) if family == "pi3" else {}
    return make_sensitive(build(family, **kwargs)).requires_grad_(False).double()


def trunk_outputs(out):
    if isinstance(out, tuple):  # a bare aggregator: its kept outputs
        return {f"layer{i}": t for i, t in enumerate(out[0]) if t is not None}
    return {k: v for k, v in out.items() if isinstance(v, torch.Tensor) and k != "images"}


@pytest.mark.parametrize("family", ["vggt_aggregator", "vggt", "pi3", "vggt_omega"])
def test_offload_copies_on_a_side_stream_and_every_reader_waits_for_them(family):
    """Each kept output goes to host memory on the side stream, after it waited for the
    compute stream, with an event; before the forward returns (a bare aggregator's caller
    reads the host tensors at once) the host has waited on every event, and the device's
    stream on the side stream; the outputs equal "all"'s, float64."""
    model = model_of(family)
    H, W = (48, 80) if family == "vggt_omega" else (42, 70)
    images = random_images(2, 5, H, W, seed=1, dtype=torch.float64)
    avggt.patch_model(model, sigma=4, t_early=1, memory="all")
    with torch.no_grad():
        ref = trunk_outputs(model(images))
    streams = FakeStreams()
    avggt.patch_model(model, sigma=4, t_early=1, memory="offload", chunk_tokens=80, chunk_frames=2)
    with torch.no_grad(), offloading(model, streams):
        out = trunk_outputs(model(images))
    log = streams.log
    copies = log.count("on side")
    assert copies > 0 and copies == len(streams.events) and all(e.recorded for e in streams.events)
    assert log.count("side waits for current") == copies and log.count("keep alive") == copies
    assert all(e.synced for e in streams.events), "the host never waited for a copy it may read"
    last_copy = max(i for i, line in enumerate(log) if line == "on side")
    assert "current waits for side" in log[last_copy:] and "host waits" in log[last_copy:]
    assert out and out.keys() <= ref.keys()  # a bare aggregator keeps only what the heads read
    for key in out:
        assert torch.allclose(out[key], ref[key], rtol=0, atol=1e-12 * ref[key].abs().max().item()), key


def test_a_host_store_keeps_no_copy_waiting_past_the_call():
    """Each call's events are waited on once: the next call starts with none pending."""
    model, streams = model_of("vggt_aggregator"), FakeStreams()
    avggt.patch_model(model, sigma=4, memory="offload", chunk_frames=2)
    images = random_images(1, 3, 42, 70, dtype=torch.float64)
    with torch.no_grad(), offloading(model, streams):
        model(images)
        first = len(streams.events)
        model(images)
    assert len(streams.events) == 2 * first and all(e.synced for e in streams.events)
