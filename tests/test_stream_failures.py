"""A stream step is all or nothing (issue 40): a step that fails anywhere (inside a trunk
layer, in the camera head, in a dense head) leaves the session as before it, so a retry of
the frame, or the next frame, gives bit for bit (float64) what a clean run gives."""

from __future__ import annotations

import contextlib

import pytest
import torch

import avggt
from avggt.causal import LayerCache
from avggt.testing import build, make_sensitive, random_images

FRAMES, FAIL_AT = 5, 2


class Injected(RuntimeError):
    pass


@contextlib.contextmanager
def failing(module: torch.nn.Module, on_call: int = 1):
    """``module`` raises :class:`Injected` after its ``on_call``-th forward of the step (once)."""
    calls = []

    def hook(mod, args, out):
        calls.append(1)
        if len(calls) == on_call:
            raise Injected(f"injected failure in {type(mod).__name__}")

    handle = module.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


def _places(model):
    """Where a step can fail: inside a subsampled and the last trunk layer, in the camera
    head's trunk on its second refinement iteration, in the depth head, in the point head."""
    blocks = model.aggregator.global_blocks
    return {"trunk layer": (blocks[12].attn, 1), "last trunk layer": (blocks[-1], 1),
            "camera head": (model.camera_head.trunk[0], 2), "depth head": (model.depth_head, 1),
            "point head": (model.point_head, 1)}


def _model(name):
    torch.manual_seed(0)
    model = make_sensitive(build(name)).double()
    avggt.patch_model(model, sigma=4)
    return model


def _tensors(cache):
    """Every tensor a session's caches hold, in order (a LayerCache's kept keys and sums)."""
    if isinstance(cache, LayerCache):
        return cache.tensors()
    if isinstance(cache, torch.Tensor):
        return [cache]
    if isinstance(cache, (list, tuple)):
        return [t for part in cache for t in _tensors(part)]
    return []


def _snapshot(session):
    """The frame count and every cache tensor's values and shape (what the next step reads;
    the spare capacity behind the kept keys is not compared: a failed step may have grown it)."""
    return session.frames, [t.clone() for t in _tensors([session._trunk, session._camera])]


def _same(a, b):
    return a[0] == b[0] and len(a[1]) == len(b[1]) and all(x.shape == y.shape and torch.equal(x, y) for x, y in zip(a[1], b[1]))


CASES = [("streamvggt", None), ("stream3r", "causal"), ("stream3r", "window")]


@pytest.mark.parametrize("name, mode", CASES)
@pytest.mark.parametrize("place", list(_places(build("streamvggt"))))
@pytest.mark.parametrize("then", ["retry", "next frame"])
def test_a_failed_step_leaves_the_session_as_before_it(name, mode, place, then):
    model = _model(name)
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)[0]
    frames = list(range(FRAMES)) if then == "retry" else [t for t in range(FRAMES) if t != FAIL_AT]
    clean = avggt.stream(model, mode=mode)
    want = [clean.step(images[t]) for t in frames]
    session = avggt.stream(model, mode=mode)
    got = []
    for t in range(FRAMES):
        if t == FAIL_AT:
            before = _snapshot(session)
            module, on_call = _places(model)[place]
            with failing(module, on_call), pytest.raises(Injected):
                session.step(images[t])
            assert _same(_snapshot(session), before)  # both caches and the frame count, bit for bit
            if then == "next frame":
                continue
        got.append(session.step(images[t]))
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert all(torch.equal(a[k], b[k]) for k in b)
    assert _same(_snapshot(session), _snapshot(clean))


def test_an_interrupt_mid_step_also_leaves_the_session_as_before_it():
    """Ctrl-C (KeyboardInterrupt, not an Exception) inside a trunk layer: the same."""
    model = _model("streamvggt")
    images = random_images(1, 3, 28, 42, dtype=torch.float64)[0]
    session = avggt.stream(model)
    session.step(images[0])
    before = _snapshot(session)

    def interrupt(mod, args, out):
        raise KeyboardInterrupt

    handle = model.aggregator.global_blocks[12].register_forward_hook(interrupt)
    with pytest.raises(KeyboardInterrupt):
        session.step(images[1])
    handle.remove()
    assert _same(_snapshot(session), before)
