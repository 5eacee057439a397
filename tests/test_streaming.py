"""Causal AVGGT on StreamVGGT (DESIGN.md section 8): the kernel against a dense oracle of
the causal rule, the whole-sequence and one-frame-a-call paths of the patched stand-in
against the oracle and each other (float64), the cache's bytes, and every refusal."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import avggt
from avggt.causal import LayerCache, cache_bytes
from avggt.kernels import causal_subsampled_attention
from avggt.kernels.terms import GROWTH
from avggt.selection import Layout, select_tokens
from avggt.testing import build, make_sensitive, random_images
from avggt.testing.streamvggt import block_causal_mask
from oracle import dense_causal_sga, kept_mask_loop, reference_model, rel, schedule

SIGMAS = {4: (2, 2), 9: (3, 3), (3, 2): (3, 2), 1: (1, 1)}


def _frame_by_frame(q, k, v, layout, strides, whole, **options):
    """The kernel run a frame at a time, the key set carried over, as the patched layers run it."""
    P = layout.tokens_per_frame
    past, outs = None, []
    for f in range(layout.frames):
        sel = select_tokens(dataclasses.replace(layout, frames=1, frame_offset=f), strides, whole)
        rows = slice(f * P, (f + 1) * P)
        out, past = causal_subsampled_attention(q[:, :, rows], k[:, :, rows], v[:, :, rows], sel.kept, sel.dropped, past, **options)
        outs.append(out)
    return torch.cat(outs, dim=2), past


@pytest.mark.parametrize("sigma", [4, 9, (3, 2)])
@pytest.mark.parametrize("grid", [(5, 7), (4, 4)])
@pytest.mark.parametrize("whole", [(0,), ()])
@pytest.mark.parametrize("terms", [dict(), dict(diagonal=False), dict(mean=False), dict(mean_weight="count")])
@pytest.mark.parametrize("backend", ["reference", "sdpa"])
def test_causal_kernel_equals_the_dense_causal_rule(sigma, grid, whole, terms, backend):
    torch.manual_seed(0)
    layout = Layout(batch=2, frames=4, grid=grid, specials=3)
    T = layout.num_tokens
    q, k, v = (torch.randn(2, 2, T, 8, dtype=torch.float64) for _ in range(3))
    strides = SIGMAS[sigma]
    got, past = _frame_by_frame(q, k, v, layout, strides, whole, backend=backend, **terms)
    keep = kept_mask_loop(4, grid, 3, strides, whole)
    want = dense_causal_sga(q, k, v, keep, layout.tokens_per_frame, diagonal=terms.get("diagonal", True),
                            mean=terms.get("mean", True), count=terms.get("mean_weight") == "count")
    assert rel(got, want) < 1e-12
    assert past.keys.shape[2] == int(keep.sum()) and past.num_dropped == int((~keep).sum())
    # each term, got wrong, moves the result far past the tolerance
    for wrong in (dict(diagonal=not terms.get("diagonal", True)), dict(mean=not terms.get("mean", True))):
        other = {**terms, **wrong}
        moved, _ = _frame_by_frame(q, k, v, layout, strides, whole, backend=backend, **other)
        assert rel(moved, want) > 1e-4


def test_a_frame_sees_no_later_frame():
    torch.manual_seed(1)
    layout = Layout(batch=1, frames=3, grid=(4, 6), specials=2)
    q, k, v = (torch.randn(1, 2, layout.num_tokens, 8, dtype=torch.float64) for _ in range(3))
    before, _ = _frame_by_frame(q, k, v, layout, (2, 2), (0,))
    P = layout.tokens_per_frame
    k2, v2 = k.clone(), v.clone()
    k2[:, :, 2 * P:] += 5
    v2[:, :, 2 * P:] -= 5
    after, _ = _frame_by_frame(q, k2, v2, layout, (2, 2), (0,))
    assert torch.equal(after[:, :, : 2 * P], before[:, :, : 2 * P])
    assert rel(after[:, :, 2 * P:], before[:, :, 2 * P:]) > 1e-2


def _model(name="streamvggt", **kwargs):
    torch.manual_seed(0)
    return make_sensitive(build(name, **kwargs)).double()


def _views(images):
    return [{"img": images[:, s]} for s in range(images.shape[1])]


def _stream(agg, images):
    """The aggregator's outputs a frame a call with its cache, stacked along frames."""
    past = [None] * len(agg.global_blocks)
    outs = []
    for t in range(images.shape[1]):
        tokens, _, past = agg(images[:, t : t + 1], past_key_values=past, use_cache=True, past_frame_idx=t)
        outs.append(torch.stack(tokens))
    return torch.cat(outs, dim=2), past


SETTINGS = [
    dict(sigma=4),
    dict(sigma=9),
    dict(sigma=(3, 2)),
    dict(sigma=4, diagonal=False),
    dict(sigma=4, mean=False),
    dict(sigma=4, mean_weight="count"),
    dict(sigma=4, keep_first_frame=False),
    dict(sigma=4, t_early=2, t_end=20),
    dict(sigma=4, backend="reference"),
]


@pytest.mark.parametrize("settings", SETTINGS)
@pytest.mark.parametrize("batch", [1, 2])
def test_both_paths_compute_the_causal_rule(settings, batch):
    """Float64: the whole sequence against the dense oracle of section 8 (through hooks on the
    unpatched model), and a frame a call against the whole sequence, on a 2 x 3 grid not
    divisible by every stride."""
    agg = _model("streamvggt_aggregator")
    frames, grid = 4, (2, 3)
    images = random_images(batch, frames, 28, 42, dtype=torch.float64)
    cfg = {**dict(t_early=9, keep_first_frame=True), **settings}
    avggt.patch_model(agg, **cfg)
    resolved = avggt.patch_config(agg)
    with torch.no_grad():
        whole = torch.stack(agg(images)[0])
        streamed, past = _stream(agg, images)
        avggt.unpatch_model(agg)
        keep = kept_mask_loop(frames, grid, 5, resolved.strides, (0,) if resolved.keep_first_frame else ())
        modes = schedule(24, resolved.t_early, resolved.t_end)
        with reference_model(agg, modes, frames, grid, 5, keep, diagonal=resolved.diagonal, mean=resolved.mean,
                             count=resolved.mean_weight == "count", causal=True):
            want = torch.stack(agg(images)[0])
    assert rel(whole, want) < 1e-10
    assert rel(streamed, whole) < 1e-10
    # the oracle's causal mean is not the offline one: the check could fail
    with torch.no_grad(), reference_model(agg, modes, frames, grid, 5, keep, causal=False):
        offline = torch.stack(agg(images)[0])
    assert rel(offline, want) > 1e-4
    assert all(isinstance(e, LayerCache) and e.frames == frames for e in past)


@pytest.mark.parametrize("path", ["whole", "stream"])
def test_sigma_one_without_conversion_is_upstream_exactly(path):
    model = _model()
    images = random_images(1, 3, 28, 42, dtype=torch.float64)
    run = (lambda: model(_views(images)).ress) if path == "whole" else (lambda: model.inference(_views(images)).ress)
    with torch.no_grad():
        want = run()
        avggt.patch_model(model, sigma=1, t_early=0)
        got = run()
    for a, b in zip(got, want):
        for name in b:
            assert torch.equal(a[name], b[name]), name


def test_the_model_streams_as_it_runs_whole():
    """``StreamVGGT.inference`` (upstream's loop, unchanged) against ``forward(views)``, patched:
    the depth and point maps agree; the camera pose differs as upstream's own does (its
    camera head appends a frame's token to its cache at each of its refinement iterations)."""
    model = _model()
    images = random_images(1, 5, 28, 42, dtype=torch.float64)
    with torch.no_grad():
        upstream_gap = [rel(a["camera_pose"], b["camera_pose"]) for a, b in zip(model.inference(_views(images)).ress, model(_views(images)).ress)]
        avggt.patch_model(model, sigma=4)
        whole, streamed = model(_views(images)).ress, model.inference(_views(images)).ress
    for a, b in zip(streamed, whole):
        for name in ("depth", "depth_conf", "pts3d_in_other_view", "conf"):
            assert rel(a[name], b[name]) < 1e-10, name
    assert rel(streamed[0]["camera_pose"], whole[0]["camera_pose"]) > 1e-6 and upstream_gap[0] > 1e-6


def used_bytes(cache):
    """Bytes of the kept keys and sums a cache's entries read (their views), without the spare capacity."""
    tensors = {id(t): t for entry in cache for t in entry.tensors()}  # a layer's zero sums are one tensor
    return sum(t.numel() * t.element_size() for t in tensors.values())


def _required_bytes(agg, cfg, layout, element):
    """What section 8 says frame ``t`` of ``layout`` must leave: for each subsampled layer the
    kept keys and values of the frame (``2 x kept x C`` values)."""
    C = agg.camera_token.shape[-1]
    sel = select_tokens(layout, cfg.strides, (0,) if cfg.keep_first_frame else ())
    converted = [g for g in range(24) if g < cfg.t_early or (cfg.t_end is not None and g > cfg.t_end)]
    return (24 - len(converted)) * 2 * sel.kept.numel() * C * element


@pytest.mark.parametrize("sigma", [4, 9])
def test_the_cache_holds_what_a_frame_must_leave(sigma):
    agg = _model("streamvggt_aggregator")
    images = random_images(1, 8, 56, 84, dtype=torch.float64)
    avggt.patch_model(agg, sigma=sigma)
    cfg = avggt.patch_config(agg)
    sizes = []
    past = [None] * 24
    with torch.no_grad():
        for t in range(8):
            _, _, past = agg(images[:, t : t + 1], past_key_values=past, use_cache=True, past_frame_idx=t)
            sizes.append(used_bytes(past))
            assert sizes[-1] <= cache_bytes(past) <= GROWTH * sizes[-1] + 24 * 2 * 32 * 8  # held: the storage, grown by GROWTH (rounded up a token)
    later = Layout(batch=1, frames=1, grid=(4, 6), specials=5, frame_offset=1)
    per_frame = (sizes[-1] - sizes[1]) / 6
    required = _required_bytes(agg, cfg, later, 8)
    assert required <= per_frame <= 1.15 * required
    assert all(e.nbytes() == 0 for g, e in enumerate(past) if g < cfg.t_early)
    # all of it: frame 0 (kept whole), the later frames, and a constant per subsampled layer (the dropped sums, 2 x C values)
    first = _required_bytes(agg, cfg, dataclasses.replace(later, frame_offset=0), 8)
    assert sizes[-1] == first + 7 * required + (24 - cfg.t_early) * 2 * 32 * 8
    # upstream's cache, for scale: every token of every layer
    with torch.no_grad():
        avggt.unpatch_model(agg)
        _, upstream = _stream(agg, images)
    assert cache_bytes(upstream) == 8 * 24 * 2 * (5 + 4 * 6) * 32 * 8 > 4 * 8 * per_frame


def _stream_setup():
    agg = _model("streamvggt_aggregator")
    images = random_images(1, 4, 28, 42, dtype=torch.float64)
    avggt.patch_model(agg, sigma=4)
    past = [None] * 24
    with torch.no_grad():
        for t in range(2):
            _, _, past = agg(images[:, t : t + 1], past_key_values=past, use_cache=True, past_frame_idx=t)
    return agg, images, past


def test_a_frame_of_another_size_mid_stream_is_refused_and_the_stream_goes_on():
    agg, images, past = _stream_setup()
    kept = list(past)
    other = random_images(1, 1, 42, 42, dtype=torch.float64)
    with torch.no_grad(), pytest.raises(ValueError, match="every frame of a stream must have one size"):
        agg(other, past_key_values=past, use_cache=True, past_frame_idx=2)
    assert all(a is b for a, b in zip(past, kept))  # refused before any layer ran
    with torch.no_grad():
        tokens, _, past = agg(images[:, 2:3], past_key_values=past, use_cache=True, past_frame_idx=2)
    assert past[0].frames == 3


def test_a_cache_of_another_setting_or_model_is_refused():
    agg, images, past = _stream_setup()
    avggt.patch_model(agg, sigma=9)
    with torch.no_grad(), pytest.raises(ValueError, match=r"another setting \(sigma=4 there, 9 here\)"):
        agg(images[:, 2:3], past_key_values=past, use_cache=True)
    other = _model("streamvggt_aggregator")
    avggt.patch_model(other, sigma=4)
    avggt.patch_model(agg, sigma=4)
    with torch.no_grad(), pytest.raises(ValueError, match="made by another model"):
        other(images[:, 2:3], past_key_values=past, use_cache=True)


def test_upstreams_own_cache_is_refused():
    agg = _model("streamvggt_aggregator")
    images = random_images(1, 2, 28, 42, dtype=torch.float64)
    with torch.no_grad():
        _, _, past = agg(images[:, :1], past_key_values=[None] * 24, use_cache=True)
    avggt.patch_model(agg, sigma=4)
    with torch.no_grad(), pytest.raises(ValueError, match=r"past_key_values\[0\] is upstream's own \(k, v\) cache"):
        agg(images[:, 1:2], past_key_values=past, use_cache=True)
    with torch.no_grad(), pytest.raises(ValueError, match="one entry a global layer"):
        agg(images[:, 1:2], past_key_values=[None] * 3, use_cache=True)
    with torch.no_grad(), pytest.raises(ValueError, match="one frame a call"):
        agg(images, past_key_values=[None] * 24, use_cache=True)


@pytest.mark.parametrize("mask", ["zeros", "shifted", "bool", "none"])
def test_a_mask_that_is_not_upstreams_block_causal_one_is_refused(mask):
    agg = _model("streamvggt_aggregator")
    avggt.patch_model(agg, sigma=4, t_early=1)
    images = random_images(1, 3, 28, 42, dtype=torch.float64)
    P = 5 + 6
    masks = {
        "zeros": torch.zeros(3 * P, 3 * P, dtype=torch.float64),
        "shifted": block_causal_mask(3, P + 1, torch.float64, "cpu")[: 3 * P, : 3 * P],
        "bool": block_causal_mask(3, P, torch.float64, "cpu") == 0,
        "none": None,
    }
    calls = []

    def swap_mask(module, args, kwargs):
        calls.append(module)
        return args, {**kwargs, "attn_mask": masks[mask]}

    for block in agg.global_blocks[:2]:  # a converted block, then a subsampled one
        block.register_forward_pre_hook(swap_mask, with_kwargs=True)
    with torch.no_grad(), pytest.raises(ValueError, match="attn_mask|no attn_mask") as err:
        agg(images)
    assert "global layer 0" in str(err.value)
    agg.global_blocks[0]._forward_pre_hooks.clear()
    with torch.no_grad(), pytest.raises(ValueError, match="attn_mask|no attn_mask") as err:
        agg(images)
    assert "global layer 1" in str(err.value)


@pytest.mark.parametrize("setting, match", [
    (dict(early="mean"), "early='mean'"),
    (dict(memory="chunked"), "memory='chunked' is not supported"),
    (dict(selection="norm_high"), "chooses the kept keys from the tokens of every frame at once"),
    (dict(aa_block_size=2), "aa_block_size=2"),
])
def test_what_has_no_causal_meaning_is_refused_at_patch_time(setting, match):
    built = {k: setting.pop(k) for k in ("aa_block_size",) if k in setting}
    model = _model(**built)
    with pytest.raises((ValueError, TypeError), match=match):
        avggt.patch_model(model, sigma=4, **setting)
    assert not avggt.is_patched(model)


def test_stream_is_recognised_and_vggt_is_not_mistaken_for_it():
    from avggt.adapters.registry import detect

    assert detect(_model()).family_of() == "streamvggt"
    assert detect(_model("streamvggt_aggregator")).family_of() == "streamvggt"
    assert detect(build("vggt")).family_of() == "vggt"


def test_unpatching_restores_upstream_and_keeps_the_weights():
    model = _model()
    images = random_images(1, 3, 28, 42, dtype=torch.float64)
    params = {n: p for n, p in model.named_parameters()}
    with torch.no_grad():
        want = model.inference(_views(images)).ress
        avggt.patch_model(model, sigma=9)
        assert set(model.state_dict()) == set(params) and all(p is params[n] for n, p in model.named_parameters())
        avggt.unpatch_model(model)
        got = model.inference(_views(images)).ress
    assert all(torch.equal(a[n], b[n]) for a, b in zip(got, want) for n in b)


def test_a_session_steps_as_upstreams_loop_and_survives_a_bad_frame():
    model = _model()
    images = random_images(1, 4, 28, 42, dtype=torch.float64)
    avggt.patch_model(model, sigma=9)
    with torch.no_grad():
        want = model.inference(_views(images)).ress
    session = avggt.stream(model)  # already patched: used as it is
    assert avggt.patch_config(model).sigma == 9
    sizes = []
    for t in range(4):
        if t == 2:
            with pytest.raises(ValueError, match="must have one size"):
                session.step(random_images(1, 1, 42, 42, dtype=torch.float64)[0, 0])
            assert session.frames == 2
        out = session.step(images[0, t])
        sizes.append(session.cache_bytes())
        assert torch.equal(out["depth"], want[t]["depth"][0, ..., 0].float())
        assert torch.equal(out["points"], want[t]["pts3d_in_other_view"][0].float())
        assert out["extrinsic"].shape == (3, 4) and out["intrinsic"].shape == (3, 3)
    assert sizes == sorted(sizes) and session.trunk_cache_bytes() < sizes[-1]
    session.reset()
    assert session.frames == 0 and session.cache_bytes() == 0
    assert torch.equal(session.step(images[0, 0])["depth"], want[0]["depth"][0, ..., 0].float())


def test_every_causal_family_names_the_caches_its_stream_starts_from():
    """The empty caches are the family's fact (avggt.stream and the stream planner both start
    from them): a family with a stream step names them, one without names none."""
    for fam in avggt.adapters.FAMILIES.values():
        assert (fam.stream_step is None) == (fam.stream_caches is None), fam.name


def test_stream_takes_only_a_whole_causal_model():
    with pytest.raises(ValueError, match="sees every frame at once"):
        avggt.stream(build("vggt"), sigma=4)
    with pytest.raises(ValueError, match="its aggregator and heads"):
        avggt.stream(_model("streamvggt_aggregator"), sigma=4)
    with pytest.raises(ValueError, match="dtype must be one of"):
        avggt.stream(_model(), sigma=4, dtype="fp64")


def test_frames_are_read_one_at_a_time(tmp_path, monkeypatch):
    from test_io import write_video

    import avggt.images as images_module

    video = write_video(tmp_path / "clip.mp4", frames=5)
    converted = []
    real = images_module.images_to_tensor
    monkeypatch.setattr(images_module, "images_to_tensor", lambda opened, *a, **k: converted.append(len(opened)) or real(opened, *a, **k))
    frames = images_module.iter_inputs(video, width=70, patch=14)
    seen = []
    for image, name in frames:
        seen.append(name)
        assert converted == [1] * len(seen)  # decoded and resized as asked for, not ahead
    assert seen == [f"clip_{i:06d}.png" for i in range(5)] and image.shape == (3, 42, 70)


@pytest.mark.slow
def test_python_dash_m_run_streams_a_video(tmp_path):
    """As a person runs it: a video and a checkpoint written here, ``python -m avggt run --stream``
    on them, then the same run whole: the same depth and points, the frames in order, a status
    line a frame."""
    import subprocess
    import sys

    import numpy as np
    from safetensors.torch import save_file
    from test_io import write_video

    video = write_video(tmp_path / "clip.mp4", frames=6)
    torch.manual_seed(0)
    save_file(make_sensitive(build("streamvggt")).state_dict(), str(tmp_path / "w.safetensors"))
    common = [sys.executable, "-m", "avggt", "run", "--model", "streamvggt", "--weights", str(tmp_path / "w.safetensors"),
              "--model-class", "avggt.testing.streamvggt:StreamVGGT", "--images", str(video), "--width", "70", "--sigma", "4"]
    done = subprocess.run([*common, "--stream", "--out", str(tmp_path / "s.npz")], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("frame ")]
    assert len(lines) == 6 and lines[-1].startswith("frame 6 (clip_000005.png): ") and "frames/s, cache" in lines[-1]
    assert "a frame a step" in done.stdout and "MB a frame" in done.stdout
    whole = subprocess.run([*common, "--out", str(tmp_path / "w.npz"), "--quiet"], capture_output=True, text=True, cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    streamed, at_once = np.load(tmp_path / "s.npz"), np.load(tmp_path / "w.npz")
    assert list(streamed["names"]) == [f"clip_{i:06d}.png" for i in range(6)]
    np.testing.assert_allclose(streamed["images"].mean(axis=(1, 2, 3)) * 255, [0, 30, 60, 90, 120, 150], atol=6)
    for name in ("depth", "points", "conf", "depth_conf"):
        np.testing.assert_allclose(streamed[name], at_once[name], rtol=1e-4, atol=1e-5)
    assert '"stream": true' in str(streamed["settings"])


def test_run_stream_refuses_what_it_cannot_do(tmp_path, capsys):
    from avggt.cli import main

    for flags, match in [(["--model", "vggt"], "--model vggt sees every frame at once"),
                         (["--model", "streamvggt", "--compare"], "--compare is not implemented with --stream"),
                         (["--model", "streamvggt", "--memory", "chunked"], "--memory chunked is not supported for streamvggt")]:
        assert main(["run", "--stream", "--weights", "random", "--images", str(tmp_path / "none"), *flags]) != 0
        assert match in capsys.readouterr().err


def test_run_stream_of_an_input_without_frames_says_so(tmp_path, capsys, monkeypatch):
    """An empty video: a clear message, no StopIteration traceback, before the model loads."""
    import avggt.images as images_module
    from avggt.cli import main

    monkeypatch.setattr(images_module, "iter_inputs", lambda *a, **k: iter(()))
    clip = tmp_path / "empty.mp4"
    assert main(["run", "--stream", "--model", "streamvggt", "--weights", "random", "--images", str(clip)]) != 0
    err = capsys.readouterr().err
    assert f"--images {clip}: no frames to stream" in err and "Traceback" not in err


def test_a_planned_stream_holds_what_a_real_one_does():
    """The planner's fake steps of a small stand-in against real CPU steps: the same cache bytes a frame."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from avggt.planning import build_fake
    from avggt.planning.stream import stream_cost

    fake = FakeTensorMode(allow_non_fake_inputs=True)
    for sigma in (None, 9):
        planned = build_fake(lambda: build("streamvggt"), fake)
        real = build("streamvggt")
        if sigma is not None:
            avggt.patch_model(planned, sigma=sigma)
            avggt.patch_model(real, sigma=sigma)
        cost = stream_cost(planned, fake, 84, 56, dtype="fp32", device="cpu")
        session_sizes = []
        trunk, camera = [None] * 24, [None] * 1
        from avggt.adapters.registry import family

        with torch.no_grad():
            for t in range(4):
                _, trunk, camera = family("streamvggt").stream_step(real, random_images(1, 1, 56, 84, seed=t), trunk, camera)
                session_sizes.append(cache_bytes(trunk, used=True))  # what the frames left, as the plan counts it
        assert cost.trunk_per_frame == (session_sizes[-1] - session_sizes[1]) / 2 > 0
        P, kept = 5 + 4 * 6, 5 + 2 * 2
        layers = 24 if sigma is None else 24 - 9
        frame = layers * 2 * (P if sigma is None else kept) * 32 * 4
        assert cost.trunk_per_frame == frame
        assert cost.peak_per_frame > 0 and cost.frames_that_fit(24) > cost.frames_that_fit(12) > 0


@pytest.mark.slow
def test_the_planned_stream_at_518x392_fits_ten_times_the_frames():
    """At the released size in bf16: upstream's 102 MB a frame and AVGGT(9)'s 8.3 MB (DESIGN.md
    section 8's arithmetic), and at least 10x the frames on a 24 GB card."""
    from avggt.planning.stream import plan_stream

    rows, _ = plan_stream("streamvggt", sigmas=(9,), size="518x392", dtype="bf16", memories_gb=(24.0,))
    upstream, avggt9 = rows
    assert upstream["trunk cache MB/frame"] == pytest.approx(24 * 2 * 1041 * 1024 * 2 / 1e6)
    assert avggt9["trunk cache MB/frame"] == pytest.approx(15 * 2 * (5 + 13 * 10) * 1024 * 2 / 1e6)
    assert avggt9["frames on 24 GB"] >= 10 * upstream["frames on 24 GB"] > 0


@pytest.mark.slow
def test_streaming_benchmark(tmp_path):
    import csv
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "streaming.py"), "--frames", "6", "--at", "2", "6", "--window", "1",
                           "--size", "28", "--out", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(open(tmp_path / "streaming.csv")))
    assert [r["frame"] for r in rows] == ["1", "2", "3", "4", "5", "6"]
    upstream, patched = [float(r["upstream cache MB"]) for r in rows], [float(r["AVGGT cache MB"]) for r in rows]
    assert upstream == sorted(upstream) and patched[-1] < upstream[-1]
    assert "step time at frame 6 over frame 2" in done.stdout and (tmp_path / "streaming.png").stat().st_size > 1000


def test_the_random_rule_streams_as_it_runs_whole():
    """``selection="random"`` draws each frame's kept patches by its index in the stream, so
    both paths keep the same ones; and they are not the grid's."""
    agg = _model("streamvggt_aggregator")
    images = random_images(1, 4, 56, 84, dtype=torch.float64)
    with torch.no_grad():
        avggt.patch_model(agg, config=avggt.AVGGTConfig(sigma=4, selection="random", selection_seed=3))
        whole, (streamed, _) = torch.stack(agg(images)[0]), _stream(agg, images)
        avggt.patch_model(agg, sigma=4)
        grid = torch.stack(agg(images)[0])
    assert rel(streamed, whole) < 1e-10 and rel(grid, whole) > 1e-6


def test_frame_parallel_is_refused_by_name(tmp_path):
    torch.distributed.init_process_group("gloo", init_method=f"file://{tmp_path}/init", rank=0, world_size=1)
    try:
        with pytest.raises(ValueError, match="streamvggt models cannot run frame-parallel: its global layers are causal"):
            avggt.distributed.run(_model("streamvggt_aggregator"), random_images(1, 2, 28, 42, dtype=torch.float64))
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.parametrize("path", ["whole", "stream"])
def test_heads_keeps_only_what_the_heads_read_and_changes_nothing_else(path):
    model = _model()
    images = random_images(1, 3, 28, 42, dtype=torch.float64)
    run = (lambda: model(_views(images)).ress) if path == "whole" else (lambda: model.inference(_views(images)).ress)
    kept = []
    model.depth_head.register_forward_pre_hook(lambda m, args, kwargs: kept.append([i for i, t in enumerate(args[0]) if t is not None]),
                                               with_kwargs=True)
    with torch.no_grad():
        avggt.patch_model(model, sigma=4)
        want = run()
        avggt.patch_model(model, sigma=4, memory="heads")
        got = run()
    assert kept[0] == list(range(24)) and kept[-1] == [4, 11, 17, 23]
    assert all(torch.equal(a[n], b[n]) for a, b in zip(got, want) for n in b)


def test_a_step_in_another_dtype_or_without_use_cache_is_refused_before_any_layer():
    agg, images, past = _stream_setup()
    kept = list(past)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16), pytest.raises(ValueError, match="holds torch.float64 keys"):
        agg(images[:, 2:3], past_key_values=past, use_cache=True)
    with torch.no_grad(), pytest.raises(ValueError, match="without use_cache=True"):
        agg(images[:, 2:3], past_key_values=past)
    with torch.no_grad(), pytest.raises(ValueError, match="must be a list"):
        agg(images[:, 2:3], past_key_values=tuple(past), use_cache=True)
    assert all(a is b for a, b in zip(past, kept))
    with torch.no_grad():
        _, _, past = agg(images[:, 2:3], past_key_values=past, use_cache=True)
    assert past[0].frames == 3


def test_a_session_step_holds_the_cache_once_and_copies_linear_bytes():
    """A step appends each layer's kept keys in place beyond the old length (capacity grown by
    GROWTH), so the session's entries and the new ones share storage, and the bytes copied
    over S frames (the prefix at each growth) stay a few times the final cache, not S/2 times."""
    model = _model()
    session = avggt.stream(model, sigma=9)
    frames = random_images(1, 40, 28, 42, dtype=torch.float64)
    copied, storages = 0, None
    for t in range(40):
        before = [(e.key_set.keys.untyped_storage().data_ptr(), e.key_set.keys.numel() * 8) for e in session._trunk
                  if isinstance(e, LayerCache) and e.key_set is not None]
        session.step(frames[0, t])
        now = [e.key_set.keys.untyped_storage().data_ptr() for e in session._trunk if e.key_set is not None]
        copied += sum(size for (ptr, size), new in zip(before, now) if ptr != new)
        storages = sum(ptr == new for (ptr, _), new in zip(before, now)) if before else storages
    final = sum(e.key_set.keys.numel() * 8 for e in session._trunk if e.key_set is not None)
    assert len(now) == 15 and storages == 15  # the last step wrote in place: nothing held twice
    assert copied <= final / (GROWTH - 1) + final


def _image_folder(tmp_path, count, size=(42, 70)):
    """``count`` (at most 100) random images of ``size`` (height, width) named ``00.png``,
    ``01.png``, ... (their order as names and as inputs) in a folder under ``tmp_path``:
    ``run --stream``'s input."""
    import numpy as np
    from PIL import Image

    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(count):
        Image.fromarray((rng.random((*size, 3)) * 255).astype("uint8")).save(folder / f"{i:02d}.png")
    return folder


def test_run_stream_writes_each_frame_to_its_store_and_keeps_them_on_ctrl_c(tmp_path, capsys, monkeypatch):
    """``run --stream`` writes each frame to its frame store as it comes (``--store``) and the npz
    from the store; a Ctrl-C at the third frame exits 130 with the first two frames in the
    store, readable as ``avggt view`` reads it, the earlier npz left as it was; a folder that
    is not a frame store is refused, untouched."""
    import numpy as np

    from avggt.cli import main
    from avggt.framestore import load_result
    from avggt.streaming import StreamSession

    common = ["run", "--stream", "--model", "streamvggt", "--weights", "random", "--images", str(_image_folder(tmp_path, 4)),
              "--width", "70", "--quiet", "--out", str(tmp_path / "r.npz")]
    assert main([*common, "--store", str(tmp_path / "r.zarr")]) == 0
    store, npz = load_result(tmp_path / "r.zarr"), np.load(tmp_path / "r.npz")
    assert len(store) == 4 and store.names == [f"{i:02d}.png" for i in range(4)] == list(npz["names"])
    for key in ("depth", "points", "conf", "extrinsic", "images"):
        np.testing.assert_array_equal(store[key], npz[key])
    before = (tmp_path / "r.npz").read_bytes()

    real, steps = StreamSession.step, []

    def step(self, image):
        if len(steps) == 2:
            raise KeyboardInterrupt
        steps.append(image)
        return real(self, image)

    monkeypatch.setattr(StreamSession, "step", step)
    capsys.readouterr()
    assert main([*common, "--store", str(tmp_path / "stopped.zarr")]) == 130
    assert f"interrupted: the 2 frames streamed so far are in {tmp_path / 'stopped.zarr'}" in capsys.readouterr().err
    kept = load_result(tmp_path / "stopped.zarr")
    assert len(kept) == 2 and kept.names == ["00.png", "01.png"]
    np.testing.assert_array_equal(kept["depth"], npz["depth"][:2])  # --weights random is seeded: the same model
    assert (tmp_path / "r.npz").read_bytes() == before
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "mine.txt").write_text("keep")
    assert main([*common, "--store", str(plain)]) != 0
    assert "is not a frame store" in capsys.readouterr().err and (plain / "mine.txt").read_text() == "keep"


@pytest.mark.slow
def test_python_dash_m_run_stream_killed_with_sigkill_leaves_its_frames(tmp_path):
    """``python -m avggt run --stream`` on 30 images, killed with SIGKILL when the status line of
    frame 10 arrives: the store holds every frame whose line was printed (each line follows its
    frame's commit; at most ``flush_every``, 1, fewer), named as the inputs in order, each array
    bit for bit a clean run's (``--weights random`` is seeded), and ``avggt view STORE --glb``
    writes the scene from it. A store that counted a frame before its chunks were on disk, or
    lost the names, or a line printed before the commit, fails here."""
    import signal
    import subprocess
    import sys

    import numpy as np

    from avggt.framestore import load_result

    folder = _image_folder(tmp_path, 30, size=(28, 42))
    common = [sys.executable, "-m", "avggt", "run", "--model", "streamvggt", "--weights", "random", "--stream", "--images", str(folder),
              "--model-class", "avggt.testing.streamvggt:StreamVGGT", "--width", "42", "--sigma", "4"]  # upstream's installed or not
    child = subprocess.Popen([*common, "--out", str(tmp_path / "killed.npz")], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                             text=True, cwd=tmp_path)
    printed = []
    for line in child.stderr:
        if line.startswith("frame "):
            printed.append(line.split(" (")[0])
            if len(printed) == 10:
                child.send_signal(signal.SIGKILL)
                break
    child.wait()
    printed += [line.split(" (")[0] for line in child.stderr.read().splitlines() if line.startswith("frame ")]
    child.stderr.close()
    assert child.returncode == -signal.SIGKILL and printed == [f"frame {i}" for i in range(1, len(printed) + 1)]
    assert not (tmp_path / "killed.npz").exists()
    clean = subprocess.run([*common, "--quiet", "--max-frames", str(len(printed) + 2), "--out", str(tmp_path / "clean.npz")],
                           capture_output=True, text=True, cwd=tmp_path)  # a causal stream's first frames do not wait on the rest
    assert clean.returncode == 0, clean.stderr
    kept, whole = load_result(tmp_path / "killed.zarr"), np.load(tmp_path / "clean.npz")
    assert len(printed) - 1 <= len(kept) <= len(printed) + 1 < 30 and len(whole["names"]) == len(printed) + 2
    assert kept.names == [f"{i:02d}.png" for i in range(len(kept))] == list(whole["names"][: len(kept)])
    for key in ("depth", "depth_conf", "points", "conf", "extrinsic", "intrinsic", "camera_to_world", "images"):
        assert kept[key].dtype == whole[key].dtype and np.array_equal(kept[key], whole[key][: len(kept)]), key
    view = subprocess.run([sys.executable, "-m", "avggt", "view", str(tmp_path / "killed.zarr"), "--glb", str(tmp_path / "x.glb")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert view.returncode == 0, view.stderr
    assert f"{len(kept)} camera frusta" in view.stdout and (tmp_path / "x.glb").stat().st_size > 1000
