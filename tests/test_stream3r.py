"""STream3R with causal and windowed AVGGT (DESIGN.md sections 8 and 9): both of upstream's
paths of the patched stand-in (the whole sequence under each mode's mask, a frame a call with
the cache) against the dense oracle over the frames each path lets a frame see (float64), the
offline method in mode "full", upstream's own numbers at sigma 1, the window cache letting go
of frames, the stream, the planner, every refusal; and the real class where its source is on
``PYTHONPATH``."""

from __future__ import annotations

import json
import warnings

import pytest
import torch

import avggt
from avggt.adapters import registry
from avggt.causal import FrameKeys, cache_bytes
from test_streaming import used_bytes
from avggt.selection import Layout, select_tokens
from avggt.testing import build, make_sensitive, random_images
from avggt.testing.stream3r import StreamSession, attention_mask
from oracle import kept_mask_loop, reference_model, rel, schedule
from test_streaming import SETTINGS as STREAMVGGT_SETTINGS

FRAMES, GRID = 8, (2, 3)  # 8 frames: both windows leave frames behind; a 2 x 3 grid not divisible by every stride
DEPTH, T_EARLY = 8, 3  # a shallow aggregator for speed: 3 converted layers, 5 subsampled
FAMILY = registry.family("stream3r")


# which frames frame t sees (itself included), written out from upstream's two paths
def causal(t, u):
    return u <= t


def mask_window(t, u):  # the "window" mask: frame 0 and frames max(1, t-4)..t
    return u == 0 or max(1, t - 4) <= u <= t


def cache_window(t, u):  # StreamSession's trimmed cache (frame 0, the last 5 frames) and the frame itself
    return u == 0 or max(1, t - 5) <= u <= t


def sees(rule, frames=FRAMES):
    return torch.tensor([[rule(t, u) for u in range(frames)] for t in range(frames)])


def _model(name="stream3r_aggregator", **kwargs):
    torch.manual_seed(0)
    return make_sensitive(build(name, **({"depth": DEPTH} if name == "stream3r_aggregator" else {}), **kwargs)).double()


def _stream(agg, images, mode):
    """A patched aggregator a frame a call with its cache, as StreamSession calls it (a patched
    cache lets go of what leaves its window itself), outputs stacked along frames."""
    past = [[None, None] for _ in agg.global_blocks]
    outs = []
    for t in range(images.shape[1]):
        tokens, _, past = agg(images[:, t : t + 1], mode=mode, kv_cache_list=past)
        outs.append(torch.stack(tokens))
    return torch.cat(outs, dim=2), past


def _oracle(agg, images, mode, rule, resolved, **changes):
    """The unpatched ``agg`` with every global layer as the schedule says, its subsampled ones
    the dense causal formula over the frames ``rule`` lets a frame see."""
    terms = dict(diagonal=resolved.diagonal, mean=resolved.mean, count=resolved.mean_weight == "count")
    whole = (0,) if changes.pop("keep_first_frame", resolved.keep_first_frame) else ()
    terms.update(changes)
    keep = kept_mask_loop(images.shape[1], GRID, 5, resolved.strides, whole)
    modes = schedule(len(agg.global_blocks), resolved.t_early, resolved.t_end)
    with torch.no_grad(), reference_model(agg, modes, images.shape[1], GRID, 5, keep, causal=True, sees=sees(rule, images.shape[1]), **terms):
        return torch.stack(agg(images, mode=mode)[0])


SETTINGS = [{**s, "t_end": 5} if "t_end" in s else s for s in STREAMVGGT_SETTINGS]  # the causal rule's settings, on 8 layers


@pytest.mark.parametrize("mode", ["causal", "window"])
@pytest.mark.parametrize("settings,batch", [(s, 2) for s in SETTINGS] + [(SETTINGS[0], 1)])
def test_both_paths_compute_the_rule_over_their_own_window(mode, settings, batch):
    """Float64: the whole sequence against the oracle over the mask's frames, a frame a call
    against the oracle over the cache's (frame 0 and 4, or 5, frames before this one)."""
    agg = _model()
    images = random_images(batch, FRAMES, 28, 42, dtype=torch.float64)
    avggt.patch_model(agg, **{"t_early": T_EARLY, **settings})
    resolved = avggt.patch_config(agg)
    with torch.no_grad():
        whole = torch.stack(agg(images, mode=mode)[0])
        streamed, _ = _stream(agg, images, mode)
    avggt.unpatch_model(agg)
    assert rel(whole, _oracle(agg, images, mode, mask_window if mode == "window" else causal, resolved)) < 1e-10
    assert rel(streamed, _oracle(agg, images, mode, cache_window if mode == "window" else causal, resolved)) < 1e-10


def test_every_term_moves_the_result_past_the_tolerance():
    """Each term of the rule, got wrong in the oracle, moves it far from the patched model:
    the diagonal, the mean column, its count weighting, the first-frame rule, and which frames
    each path's window holds (the mask's is not the cache's, nor the causal rule)."""
    agg = _model()
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)
    avggt.patch_model(agg, sigma=4, mean_weight="count", t_early=T_EARLY)
    resolved = avggt.patch_config(agg)
    with torch.no_grad():
        whole = torch.stack(agg(images, mode="window")[0])
        streamed, _ = _stream(agg, images, "window")
    avggt.unpatch_model(agg)
    assert rel(whole, _oracle(agg, images, "window", mask_window, resolved)) < 1e-10
    for wrong in (dict(diagonal=False), dict(mean=False), dict(count=False), dict(keep_first_frame=False)):
        assert rel(whole, _oracle(agg, images, "window", mask_window, resolved, **wrong)) > 1e-6, wrong
    for rule in (causal, cache_window):
        assert rel(whole, _oracle(agg, images, "window", rule, resolved)) > 1e-6, rule.__name__
    for rule in (causal, mask_window):
        assert rel(streamed, _oracle(agg, images, "window", rule, resolved)) > 1e-6, rule.__name__


@pytest.mark.parametrize("memory", ["all", "heads"])
def test_full_is_the_offline_method(memory):
    agg = _model()
    images = random_images(2, 4, 28, 42, dtype=torch.float64)
    avggt.patch_model(agg, sigma=4, mean_weight="count", memory=memory, t_early=T_EARLY)
    with torch.no_grad():
        got = agg(images, mode="full")[0]
    avggt.unpatch_model(agg)
    keep = kept_mask_loop(4, GRID, 5, (2, 2), (0,))
    kept = [i for i, t in enumerate(got) if t is not None]
    with torch.no_grad(), reference_model(agg, schedule(DEPTH, T_EARLY), 4, GRID, 5, keep, count=True):
        want = torch.stack(agg(images, mode="full")[0])[kept]
    assert kept == (list(range(DEPTH)) if memory == "all" else [4, DEPTH - 1])  # what the heads read: DPT's 4 (of 4, 11, 17, 23) and the last
    assert rel(torch.stack([got[i] for i in kept]), want) < 1e-10


def _predictions_equal(got, want):
    for name in ("pose_enc", "world_points", "world_points_conf", "depth", "depth_conf"):
        assert torch.equal(got[name], want[name]), name


@pytest.mark.parametrize("memory", ["all", "heads"])
def test_sigma_one_without_conversion_is_upstream_exactly(memory):
    """Every mode and path: the whole sequence (``model(images, mode)``), upstream's own
    StreamSession ("causal") and avggt's stream (both modes) of the patched model."""
    model = _model("stream3r")
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)
    with torch.no_grad():
        want = {mode: model(images, mode=mode) for mode in ("causal", "window", "full")}
        sessions = {mode: StreamSession(model, mode) for mode in ("causal", "window")}
        for t in range(FRAMES):
            streamed = {mode: s.forward_stream(images[:, t : t + 1]) for mode, s in sessions.items()}
        avggt.patch_model(model, sigma=1, t_early=0, memory=memory)
        for mode in want:
            _predictions_equal(model(images, mode=mode), want[mode])
        again = StreamSession(model, "causal")
        for t in range(FRAMES):
            got = again.forward_stream(images[:, t : t + 1])
        _predictions_equal(got, streamed["causal"])
    for mode in ("causal", "window"):
        session = avggt.stream(model, mode=mode)  # already patched: used as it is
        for t in range(FRAMES):
            out = session.step(images[0, t])
            frame = {name: value[:, t : t + 1] for name, value in streamed[mode].items()}
            want_out = FAMILY.outputs(frame, 28, 42)
            assert all(torch.equal(out[name], want_out[name][0]) for name in want_out)


def _kept_bytes(layout, frames, C=32, element=8):
    """What the kept keys and values of ``frames`` (section 2's kept set, frame 0 whole) hold in one layer."""
    return sum(2 * select_tokens(Layout(1, 1, layout.grid, 5, frame_offset=f), (2, 2), (0,)).kept.numel() * C * element for f in frames)


def test_the_window_cache_lets_go_of_the_frames_that_leave_it():
    """After frame ``t`` a subsampled layer's cache holds frame 0 and frames ``t-4..t`` (what
    frame ``t+1`` sees), each its kept keys and its own dropped sums; its size stops growing
    once the window is full; the causal mode's grows a frame at a time."""
    agg = _model()
    images = random_images(1, 10, 56, 84, dtype=torch.float64)
    avggt.patch_model(agg, sigma=4, t_early=T_EARLY)
    sizes = {"window": [], "causal": []}
    layout, sga = Layout(1, 1, (4, 6), 5), DEPTH - T_EARLY
    with torch.no_grad():
        for mode in sizes:
            past = [[None, None] for _ in range(DEPTH)]
            for t in range(10):
                _, _, past = agg(images[:, t : t + 1], mode=mode, kv_cache_list=past)
                sizes[mode].append(cache_bytes(past) if mode == "window" else used_bytes(past))  # causal: used, not the spare capacity
                held = [0, *range(max(1, t - 4), t + 1)] if t else [0]
                if mode == "window":
                    assert all(list(past[g].key_set) == held and isinstance(past[g].key_set, FrameKeys) for g in range(T_EARLY, DEPTH))
                    assert sizes[mode][-1] == sga * (_kept_bytes(layout, held) + (2 * len(held) - 1) * 32 * 8)  # frame 0's zero sums: one tensor
            assert all(past[g].key_set is None and past[g].frames == 10 for g in range(T_EARLY))
    window, grows = sizes["window"], sizes["causal"]
    assert window[5] == window[9] > window[4] and grows[9] - grows[8] == grows[6] - grows[5] == sga * _kept_bytes(layout, [1])


def test_a_session_keeps_both_caches_bounded_in_window_mode():
    """``avggt.stream(model, mode="window")``: the trunk's cache and the camera head's (trimmed as
    upstream's StreamSession trims it) stop growing once the window is full."""
    model = _model("stream3r")
    images = random_images(1, 9, 28, 42, dtype=torch.float64)
    session = avggt.stream(model, sigma=4, mode="window")
    sizes = []
    for t in range(9):
        session.step(images[0, t])
        sizes.append((session.trunk_cache_bytes(), session.cache_bytes()))
    assert sizes[5] == sizes[8] and sizes[4][0] < sizes[5][0] and sizes[8][1] > sizes[8][0]
    assert len(session._camera) == 4 and session._camera[0][0][0].shape[2] == 6  # 4 iterations; frame 0 and the last 5


def _swap_mask(agg, mask):
    def swap(module, args, kwargs):
        return (*args[:2], mask, *args[3:]), kwargs

    return [b.register_forward_pre_hook(swap, with_kwargs=True) for b in agg.global_blocks]


@pytest.mark.parametrize("which", ["cache window", "zeros", "finite"])
def test_a_mask_of_no_mode_of_upstreams_is_refused(which):
    agg = _model()
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)
    N = FRAMES * (5 + 6)
    window = attention_mask(FRAMES, 5 + 6, "window", torch.float64, "cpu")
    blocks = sees(cache_window).repeat_interleave(5 + 6, 0).repeat_interleave(5 + 6, 1)
    masks = {"cache window": torch.zeros(N, N, dtype=torch.float64).masked_fill(~blocks, float("-inf")),
             "zeros": torch.zeros(N, N, dtype=torch.float64), "finite": window.clamp(min=-1e3)}
    avggt.patch_model(agg, sigma=4, t_early=T_EARLY)
    handles = _swap_mask(agg, masks[which])
    with torch.no_grad(), pytest.raises(ValueError, match="attn_mask"):
        agg(images, mode="window")
    for h in handles:
        h.remove()
    with torch.no_grad():  # upstream's own masks pass, and -inf is read as the lowest value
        agg(images, mode="window"), agg(images, mode="causal")


def test_what_a_cached_step_cannot_do_is_refused_before_any_layer():
    agg = _model()
    images = random_images(1, 3, 28, 42, dtype=torch.float64)
    avggt.patch_model(agg, sigma=4, t_early=T_EARLY)
    with torch.no_grad():
        _, _, past = agg(images[:, :1], mode="causal", kv_cache_list=[[None, None] for _ in range(DEPTH)])
        kept = list(past)
        for kwargs, match in [(dict(mode="window"), "another mode"), (dict(mode="full"), "mode='full'"),
                              (dict(mode="sideways"), "mode must be one of")]:
            with pytest.raises(ValueError, match=match):
                agg(images[:, 1:2], kv_cache_list=past, **kwargs)
            assert past == kept
        with pytest.raises(ValueError, match="one frame a call"):
            agg(images[:, 1:], mode="causal", kv_cache_list=past)
        with pytest.raises(ValueError, match="not a cache of this patched model"):
            agg(images[:, 1:2], mode="causal", kv_cache_list=[[torch.zeros(1), torch.zeros(1)]] * DEPTH)
        agg(images[:, 1:2], mode="causal", kv_cache_list=past)  # the stream goes on


def test_upstreams_session_cannot_trim_a_patched_cache_and_says_why():
    model = _model("stream3r")
    avggt.patch_model(model, sigma=4)
    session = StreamSession(model, "window")
    with torch.no_grad(), pytest.raises(TypeError, match="cannot be sliced.*avggt.stream"):
        session.forward_stream(random_images(1, 1, 28, 42, dtype=torch.float64)[:, :1])


def test_stream3r_is_recognised_and_no_other_family_is_taken_for_it():
    assert registry.detect(build("stream3r")).family_of() == "stream3r"
    assert registry.detect(build("streamvggt")).family_of() == "streamvggt"
    assert registry.detect(build("vggt")).family_of() == "vggt"
    with pytest.raises(ValueError, match=r"mode must be one of \['causal', 'window'\]"):
        avggt.stream(_model("stream3r"), sigma=4, mode="full")
    with pytest.raises(ValueError, match="takes no mode"):
        avggt.stream(_model("streamvggt"), sigma=4, mode="window")


@pytest.mark.slow
def test_a_planned_stream_holds_what_a_real_one_does_in_each_mode():
    """The planner's fake steps of a small stand-in: the bytes a frame adds are those real steps
    add (causal), none past the window (window), so any number of frames fits."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from avggt.planning import build_fake
    from avggt.planning.stream import stream_cost

    fake = FakeTensorMode(allow_non_fake_inputs=True)
    planned = build_fake(lambda: build("stream3r"), fake)
    avggt.patch_model(planned, sigma=9)
    causal_cost = stream_cost(planned, fake, 84, 56, dtype="fp32", device="cpu", mode="causal")
    window_cost = stream_cost(planned, fake, 84, 56, dtype="fp32", device="cpu", mode="window")
    assert causal_cost.trunk_per_frame == 15 * 2 * (5 + 2 * 2) * 32 * 4
    assert causal_cost.frames_that_fit(24) > causal_cost.frames_that_fit(12) > 0
    assert window_cost.trunk_per_frame == window_cost.camera_per_frame == 0 and window_cost.frames_that_fit(24) == float("inf")
    frames = 15 * (2 * (5 + 24) * 32 * 4 + 5 * 2 * (5 + 2 * 2) * 32 * 4 + 11 * 32 * 4)  # frame 0 whole, 5 more, the sums (frame 0's zeros once)
    camera = 4 * 1 * 2 * 6 * 64 * 4  # 4 iterations, 1 block, k and v of 6 frames, 64 wide
    assert window_cost.held == frames + camera


@pytest.mark.slow
def test_plan_on_the_command_line_has_a_row_a_mode_and_sigma(capsys, monkeypatch):
    import avggt.planning.stream as planner
    from avggt.cli import main
    from avggt.planning import build_fake

    monkeypatch.setattr(planner, "planned_model", lambda family, fake: (build_fake(lambda: build("stream3r"), fake), "the small stand-in"))
    assert main(["plan", "--model", "stream3r", "--sigmas", "9", "--size", "84x56"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.lstrip("| ").startswith(("causal", "window"))]
    assert len(rows) == 4 and sum("any" in r for r in rows) == 2, out


def real_stream3r_aggregator(seed=0, depth=DEPTH):
    """STream3R's ``STreamAggregator`` (NIRVANALAN/STream3R has no package on the index: this runs
    where the repository is on ``PYTHONPATH``), narrow, with a conv patch embedding, random weights."""
    module = pytest.importorskip("stream3r.models.components.aggregator.streamaggregator",
                                 reason="STream3R's repository is not on PYTHONPATH (no package on the index)")
    torch.manual_seed(seed)
    return make_sensitive(module.STreamAggregator(embed_dim=64, num_heads=4, patch_embed="conv", depth=depth)).eval().requires_grad_(False).double()


def _upstream_stream(agg, images, mode):
    """Upstream's aggregator a frame a call, its cache trimmed in "window" mode as its StreamSession trims it."""
    P = 5 + (images.shape[-2] // 14) * (images.shape[-1] // 14)
    past, outs = [[None, None] for _ in agg.global_blocks], []
    for t in range(images.shape[1]):
        tokens, _, past = agg(images[:, t : t + 1], mode=mode, kv_cache_list=past)
        outs.append(torch.stack(tokens))
        if mode == "window":
            past = [[torch.cat([x[:, :, :P], x[:, :, max(P, x.shape[2] - 5 * P):]], dim=2) for x in entry] for entry in past]
    return torch.cat(outs, dim=2)


def test_real_stream3r_computes_each_modes_rule_in_both_paths():
    """On upstream's class, float64: ``sigma=1, t_early=0`` equal to upstream in every mode and
    path; AVGGT(4) against the oracle over each path's window, and "full" against the offline one."""
    agg = real_stream3r_aggregator()
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)
    with torch.no_grad():
        want = {mode: torch.stack(agg(images, mode=mode)[0]) for mode in ("causal", "window", "full")}
        want_stream = {mode: _upstream_stream(agg, images, mode) for mode in ("causal", "window")}
        avggt.patch_model(agg, sigma=1, t_early=0)
        for mode in want:
            assert torch.equal(torch.stack(agg(images, mode=mode)[0]), want[mode]), mode
        for mode in want_stream:
            assert torch.equal(_stream(agg, images, mode)[0], want_stream[mode]), mode
        avggt.patch_model(agg, sigma=4, t_early=T_EARLY)
        resolved = avggt.patch_config(agg)
        got = {mode: torch.stack(agg(images, mode=mode)[0]) for mode in ("causal", "window", "full")}
        streamed = {mode: _stream(agg, images, mode)[0] for mode in ("causal", "window")}
        avggt.unpatch_model(agg)
        with reference_model(agg, schedule(DEPTH, T_EARLY), FRAMES, GRID, 5, kept_mask_loop(FRAMES, GRID, 5, (2, 2), (0,))):
            offline = torch.stack(agg(images, mode="full")[0])
    assert rel(got["full"], offline) < 1e-10
    for mode, rule, stream_rule in (("causal", causal, causal), ("window", mask_window, cache_window)):
        assert rel(got[mode], _oracle(agg, images, mode, rule, resolved)) < 1e-10
        assert rel(streamed[mode], _oracle(agg, images, mode, stream_rule, resolved)) < 1e-10
    assert rel(got["window"], want["window"]) > 1e-4


def _cli_run(tmp_path, frames: int, size: tuple[int, int]) -> list[str]:
    """``avggt run``'s arguments for a sensitive STream3R stand-in's checkpoint on ``frames``
    random images of ``size`` (height, width), written under ``tmp_path``."""
    import numpy as np
    from PIL import Image
    from safetensors.torch import save_file

    torch.manual_seed(0)
    save_file(make_sensitive(build("stream3r")).state_dict(), str(tmp_path / "w.safetensors"))
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(frames):
        Image.fromarray((rng.random((*size, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    return ["run", "--model", "stream3r", "--weights", str(tmp_path / "w.safetensors"), "--model-class",
            "avggt.testing.stream3r:STream3R", "--images", str(folder), "--width", "70", "--quiet"]


def test_run_on_the_command_line_streams_as_it_runs_whole(tmp_path):
    """``avggt run --model stream3r`` (the registry's record, no code of its own in the command
    line): the whole sequence in upstream's default "causal" mode, and ``--stream`` a frame a
    step, give the same depth and points."""
    import numpy as np

    from avggt.cli import main

    common = _cli_run(tmp_path, 3, (60, 100))
    assert main([*common, "--out", str(tmp_path / "w.npz")]) == 0
    assert main([*common, "--stream", "--out", str(tmp_path / "s.npz")]) == 0
    whole, streamed = np.load(tmp_path / "w.npz"), np.load(tmp_path / "s.npz")
    for name in ("depth", "points"):
        np.testing.assert_allclose(streamed[name], whole[name], rtol=1e-4, atol=1e-5)


def test_avggt_stream_equals_upstreams_session_on_the_real_class():
    """Upstream's ``STream3R`` (narrow, its parts built here: the released class builds only at
    1024 wide) run by its own ``StreamSession`` in each stream mode, against ``avggt.stream`` of
    the model patched with ``sigma=1, t_early=0``: every frame's outputs equal, bit for bit
    (the camera head's cache trimmed as upstream's session trims it)."""
    real_stream3r_aggregator()  # skips without the source
    from torch import nn

    from stream3r.models.components.heads.camera_head import CameraHead
    from stream3r.models.components.heads.dpt_head import DPTHead
    from stream3r.models.stream3r import STream3R
    from stream3r.stream_session import StreamSession as UpstreamSession

    model = STream3R.__new__(STream3R)
    nn.Module.__init__(model)
    model.aggregator = real_stream3r_aggregator(depth=24).float()  # its DPT heads read layers 4, 11, 17, 23
    model.camera_head = CameraHead(dim_in=128, num_heads=4)
    dense = dict(features=16, out_channels=[8, 16, 16, 16])
    model.point_head = DPTHead(dim_in=128, output_dim=4, activation="inv_log", conf_activation="expp1", **dense)
    model.depth_head = DPTHead(dim_in=128, output_dim=2, activation="exp", conf_activation="expp1", **dense)
    model = make_sensitive(model).eval().requires_grad_(False).double()
    images = random_images(1, FRAMES, 28, 42, dtype=torch.float64)
    want = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*autocast", category=UserWarning)  # its heads ask CPU autocast for float32
        for mode in ("causal", "window"):
            session = UpstreamSession(model, mode)
            for t in range(FRAMES):
                want[mode] = session.forward_stream(images[:, t : t + 1])
    avggt.patch_model(model, sigma=1, t_early=0)
    for mode in want:
        session = avggt.stream(model, mode=mode)
        for t in range(FRAMES):
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*autocast", category=UserWarning)
                out = session.step(images[0, t])
            ref = FAMILY.outputs({name: value[:, t : t + 1] for name, value in want[mode].items()}, 28, 42)
            assert all(torch.equal(out[name], ref[name][0]) for name in ref), (mode, t)


def test_run_streams_the_window_mode_it_is_given(tmp_path):
    """``avggt run --stream --stream-mode window``: a frame sees frame 0 and the last five, so
    frames 0..6 equal the causal stream's (they see every earlier frame either way) and frame 7,
    which no longer sees frame 1, does not; a mode the family lacks, or one without --stream,
    is refused before any model is built."""
    import numpy as np

    from avggt.cli import main

    common = [*_cli_run(tmp_path, 8, (42, 70)), "--stream"]
    folder = tmp_path / "images"
    assert main([*common, "--stream-mode", "window", "--out", str(tmp_path / "window.npz")]) == 0
    assert main([*common, "--out", str(tmp_path / "causal.npz")]) == 0
    window, causal = np.load(tmp_path / "window.npz"), np.load(tmp_path / "causal.npz")
    np.testing.assert_array_equal(window["depth"][:7], causal["depth"][:7])
    assert np.abs(window["depth"][7] - causal["depth"][7]).max() > 1e-6
    assert json.loads(str(window["settings"]))["stream_mode"] == "window"
    assert main(["run", "--model", "streamvggt", "--weights", "nowhere.safetensors", "--images", str(folder), "--stream",
                 "--stream-mode", "window"]) != 0
    assert main(["run", "--model", "stream3r", "--weights", "nowhere.safetensors", "--images", str(folder),
                 "--stream-mode", "window"]) != 0
