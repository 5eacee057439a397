"""Where the memory modes keep what the heads read: the offload store's side-stream copies and
the waits of their readers, run on CPU with fake CUDA streams whose copies are deferred
until waited for (CI has no GPU; :mod:`fake_cuda`)."""

from __future__ import annotations

import pytest
import torch

import avggt
from avggt.memory.storage import HostStore, default_store, using_store
from avggt.testing import build, make_sensitive, random_images
from avggt.trunk import TrunkRun
from fake_cuda import FakeStreams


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


def offload_run(model, streams, *images):
    """``model``'s trunk outputs on each of ``images`` under "offload" over ``streams``, and
    under "all"; the first call's outputs cloned right after it (the second may reuse memory)."""
    avggt.patch_model(model, sigma=4, t_early=1, memory="all")
    with torch.no_grad():
        want = [trunk_outputs(model(x)) for x in images]
    avggt.patch_model(model, sigma=4, t_early=1, memory="offload", chunk_tokens=80, chunk_frames=2)
    got, held = [], []
    with torch.no_grad(), offloading(model, streams):
        for x in images:
            got.append(trunk_outputs(model(x)))
            held.append({k: v.clone() for k, v in got[-1].items()})
    return want, got, held


def close(out, ref):
    """Whether ``out`` (a bare aggregator keeps only what the heads read) equals ``ref`` there, float64."""
    return bool(out) and all(torch.allclose(out[k], ref[k], rtol=0, atol=1e-12 * ref[k].abs().max().item()) for k in out)


def test_offload_copies_into_contiguous_buffers_it_reuses_across_calls():
    """Every device-to-host copy on the side stream targets a contiguous buffer (a strided
    target, such as one half of a kept output's channels, cannot be copied asynchronously:
    CUDA stages it through a pageable temporary and blocks the host), and the second call
    copies into the first call's buffers, a pool of at most two, not into new ones; the
    first call's outputs, still held by the caller, are unchanged by the second call, and
    both calls equal "all"'s (float64)."""
    model, streams = model_of("vggt_aggregator"), FakeStreams()
    first, second = (random_images(1, 3, 42, 70, seed=s, dtype=torch.float64) for s in (1, 2))
    want, got, held = offload_run(model, streams, first, second)
    targets = streams.targets
    copies = len(targets) // 2
    assert copies > 2 and len(targets) == 2 * copies
    strided = [(tuple(t.shape), t.stride()) for t in targets if not t.is_contiguous()]
    assert not strided, f"side-stream copies into strided targets: {strided[:2]}"
    buffers = lambda ts: {t.untyped_storage().data_ptr() for t in ts}  # noqa: E731
    assert buffers(targets[copies:]) <= buffers(targets[:copies]), "the second call copied into new buffers"
    assert len(buffers(targets)) <= 2, f"{len(buffers(targets))} buffers for {copies} copies a call"
    assert close(got[0], want[0]) and close(got[1], want[1])
    assert all(torch.equal(got[0][k], held[0][k]) for k in held[0]), "the second call overwrote the first call's outputs"


def test_the_fake_streams_catch_a_missing_wait(monkeypatch):
    """The fake streams defer their copies, so the waits are tested: without the wait of a
    trunk block for the host copy of its input (in ``TrunkRun._own_input``) the block
    writes over that input before the deferred copy has read it, and the kept outputs
    come out wrong."""
    monkeypatch.setattr(TrunkRun, "_own_input", lambda self, tokens: None if self.grad or not self.own else tokens)
    want, got, _ = offload_run(model_of("vggt_aggregator"), FakeStreams(), random_images(1, 3, 42, 70, seed=1, dtype=torch.float64))
    assert not close(got[0], want[0])
