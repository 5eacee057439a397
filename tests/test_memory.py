"""Memory modes: every mode equals the plain path (the exact ones to float rounding, bf16 to
its stated bound), bad values are refused by name, the chunked modes measurably hold less,
and in them the images stay in host memory, moved to the device a chunk of frames at a time."""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import avggt
from avggt.bench import PeakMemory
from avggt.inference import predict
from avggt.adapters.registry import detect, memory_plan
from avggt.modes import MEMORY_MODES
from avggt.patch import takes_host_images
from avggt.planning import PositionBound
from avggt.testing import build, make_sensitive, random_images

# On CPU "offload" keeps what the heads read in the one memory; its own code (side-stream
# copies, the waits) is tested with fake streams in test_storage.py, exactness included.
EXACT = [m for m, exact in MEMORY_MODES.items() if exact and m != "offload"]
# float64: rounding (1e-16) amplified through the sensitive stand-ins' blocks, by up to 2e5 in one
# VGGT-Omega block (measured); five orders below the smallest effect of a term gone wrong (1e-4)
TOL = {torch.float64: 1e-9, torch.float32: 2e-6}
SETTINGS = {"dense": dict(sigma=1, t_early=0), "avggt": dict(sigma=(1, 2), t_early=3)}
CHUNKS = dict(chunk_tokens=80, chunk_frames=2)  # 4 frames or 40 tokens a row, 2 frames a head call: none divides the shapes below


FAMILIES = ["vggt", "pi3", "vggt_omega", "da3", "mapanything"]  # every family: each has the chunked modes


def patch_of(family: str) -> int:
    return 16 if family == "vggt_omega" else 14


def exact_modes(model) -> list[str]:
    """The exact modes ``model``'s family takes beyond "all"."""
    return [m for m in EXACT[1:] if m in memory_plan(detect(model)).modes]


def model_of(family: str, dtype=torch.float64):
    torch.manual_seed(0)
    kwargs = dict(head_depth=2, dec_depth=8) if family in ("pi3", "pi3x") else dict(enable_alignment=True) if family == "vggt_omega" else {}
    return make_sensitive(build(family, **kwargs)).requires_grad_(False).to(dtype)


@torch.no_grad()
def outputs(model, images) -> dict[str, torch.Tensor]:
    if detect(model).family_of() == "mapanything":  # a list of views in, a dict a view out
        out = model([{"img": images[:, s], "data_norm_type": ["dinov2"]} for s in range(images.shape[1])])
        return {f"{k}{v}": t for v, view in enumerate(out) for k, t in view.items() if isinstance(t, torch.Tensor)}
    out = model(images)
    if isinstance(out, tuple):  # a bare aggregator: its kept outputs
        return {f"layer{i}": t for i, t in enumerate(out[0]) if t is not None}
    return {k: v for k, v in out.items() if isinstance(v, torch.Tensor) and k != "images"}


def deviation(out: dict, ref: dict) -> float:
    assert set(out) <= set(ref) and out
    return max(((out[k] - ref[k]).abs().max() / ref[k].abs().max()).item() for k in out)


def plain(model, images, settings):
    avggt.patch_model(model, memory="all", **settings)
    ref = outputs(model, images)
    avggt.unpatch_model(model)
    return ref


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("setting", sorted(SETTINGS))
@pytest.mark.parametrize("shape", [(2, 3, 3, 5), (1, 1, 5, 3)])  # batch, frames, grid rows, grid columns
def test_exact_modes_equal_the_plain_path_in_float64(family, setting, shape):
    B, S, h, w = shape
    model = model_of(family)
    images = random_images(B, S, patch_of(family) * h, patch_of(family) * w, seed=1, dtype=torch.float64)
    ref = plain(model, images, SETTINGS[setting])
    chunks = CHUNKS if S > 1 else dict(chunk_tokens=7)  # one frame: the global layout, 7 tokens at a time
    assert "chunked" in exact_modes(model)
    for memory in exact_modes(model):
        avggt.patch_model(model, memory=memory, **SETTINGS[setting], **chunks)
        assert deviation(outputs(model, images), ref) <= TOL[torch.float64], memory
        avggt.unpatch_model(model)


@pytest.mark.parametrize("out_layers", [(4, 5, 8, 11), (2, 3, 6, 7)])
def test_da3_keeping_per_frame_layers_equals_the_plain_path_in_float64(out_layers):
    """DA3's kept outputs are ``[last per-frame output | this layer's]``: a per-frame layer
    kept gives its own tokens twice, and a kept global layer right after a kept per-frame
    one starts from that layer's tokens; before (2, 3) and after ``alt_start`` (4, 8), the
    reference view moved (4 frames)."""
    torch.manual_seed(0)
    model = make_sensitive(build("da3", out_layers=out_layers)).requires_grad_(False).to(torch.float64)
    images = random_images(2, 4, 42, 70, seed=1, dtype=torch.float64)
    ref = plain(model, images, SETTINGS["avggt"])
    avggt.patch_model(model, memory="chunked", **SETTINGS["avggt"], **CHUNKS)
    assert deviation(outputs(model, images), ref) <= TOL[torch.float64]


@pytest.mark.parametrize("family", FAMILIES)
def test_keys_streamed_a_chunk_at_a_time_equal_the_plain_path_in_float64(family, monkeypatch):
    """With sigma 9 over 6 frames of 5 x 7 patches most keys are dropped (95 of 240 kept), so the chunked modes never hold the
    keys of every token (:class:`avggt.kernels.KeyStream`): the outputs still equal "all",
    and every patched global layer of the trunk took its keys as a stream."""
    from avggt.kernels import KeyStream

    added = []
    add = KeyStream.add
    monkeypatch.setattr(KeyStream, "add", lambda self, rows, *a: (added.append(rows), add(self, rows, *a))[1])
    model = model_of(family)
    images = random_images(2, 6, patch_of(family) * 5, patch_of(family) * 7, seed=2, dtype=torch.float64)
    settings = dict(sigma=9, t_early=2)
    ref = plain(model, images, settings)
    assert not added
    for memory in exact_modes(model)[1:]:
        avggt.patch_model(model, memory=memory, **settings, **CHUNKS)
        assert deviation(outputs(model, images), ref) <= TOL[torch.float64], memory
        avggt.unpatch_model(model)
        assert len(added) > 0, memory
        added.clear()


def test_dense_chunked_equals_the_unpatched_model():
    for family in ("vggt", "pi3"):
        model = model_of(family, torch.float32)
        images = random_images(2, 3, 42, 70, seed=2)
        ref = outputs(model, images)
        keys = set(model.state_dict())
        avggt.patch_model(model, sigma=1, t_early=0, memory="chunked", **CHUNKS)
        assert set(model.state_dict()) == keys
        assert deviation(outputs(model, images), ref) <= TOL[torch.float32]
        avggt.unpatch_model(model)
        assert all(not type(m).__name__.startswith("AVGGT") for m in model.modules())


@pytest.mark.parametrize("family,memory", [("pi3x", "chunked"), ("vggt_aggregator", "chunked"), ("vggt_aggregator", "bf16")])
def test_pi3x_and_a_bare_aggregator_equal_plain(family, memory):
    model = model_of(family)
    images = random_images(2, 3, 42, 70, seed=3, dtype=torch.float64)
    ref = plain(model, images, SETTINGS["avggt"])
    avggt.patch_model(model, memory=memory, **SETTINGS["avggt"], **CHUNKS)
    moved = deviation(outputs(model, images), ref)
    assert moved <= TOL[torch.float64] if MEMORY_MODES[memory] else 1e-5 < moved < 2e-2


def test_a_vggt_whose_stages_start_with_the_global_block_equals_plain():
    """``aa_order=["global", "frame"]``: the first block takes the global layout
    ``[B, S*P, C]``, from which the trimmed trunk reads the tokens a frame."""
    torch.manual_seed(0)
    model = make_sensitive(build("vggt", aa_order=("global", "frame"))).requires_grad_(False).to(torch.float64)
    images = random_images(2, 3, 42, 70, seed=4, dtype=torch.float64)
    ref = plain(model, images, SETTINGS["avggt"])
    for memory in ("heads", "chunked"):
        avggt.patch_model(model, memory=memory, **SETTINGS["avggt"], **CHUNKS)
        assert deviation(outputs(model, images), ref) <= TOL[torch.float64], memory


@pytest.mark.parametrize("family", ["vggt", "pi3", "vggt_omega"])
def test_bf16_intermediates_move_outputs_by_a_bounded_measured_amount(family):
    model = model_of(family)
    images = random_images(2, 3, 3 * patch_of(family), 5 * patch_of(family), seed=4, dtype=torch.float64)
    ref = plain(model, images, SETTINGS["avggt"])
    avggt.patch_model(model, memory="bf16", **SETTINGS["avggt"], **CHUNKS)
    out = outputs(model, images)
    assert {k: v.dtype for k, v in out.items()} == {k: v.dtype for k, v in ref.items()}
    moved = deviation(out, ref)
    # bf16 keeps 8 mantissa bits (relative rounding 2**-9 = 2e-3): really rounded, and not more than a few roundings
    assert 1e-5 < moved < 2e-2


@torch.no_grad()
def peak(call) -> int:
    with PeakMemory() as meter:
        call()
    return meter.peak


def test_chunked_modes_hold_less_than_the_plain_path():
    """VGGT, VGGT-Omega and DA3 whole; pi3's trunk (``decode``), since at stand-in widths its
    per-pixel outputs outweigh everything the trunk holds."""
    torch.manual_seed(0)
    vggt = build("vggt", embed_dim=64, num_heads=2).requires_grad_(False)
    omega = build("vggt_omega", embed_dim=64, num_heads=2).requires_grad_(False)
    pi3 = build("pi3", embed_dim=96, num_heads=2, dec_depth=8, head_depth=1).requires_grad_(False)
    da3 = build("da3", embed_dim=64, num_heads=2).requires_grad_(False)
    images, hidden = random_images(1, 6, 56, 84), torch.randn(6, 24, 96)
    calls = {
        "vggt": (vggt, lambda: vggt(images)),
        "vggt_omega": (omega, lambda: omega(random_images(1, 6, 64, 96))),
        "pi3": (pi3, lambda: pi3.decode(hidden, 6, 56, 84)),
        "da3": (da3, lambda: da3(images)),
    }
    for family, (model, call) in calls.items():
        peaks = {}
        for memory in ("all", "heads", "chunked", "bf16"):
            if memory in memory_plan(detect(model)).modes:
                avggt.patch_model(model, sigma=1, t_early=0, memory=memory, chunk_tokens=64, chunk_frames=2)
                peaks[memory] = peak(call)
                avggt.unpatch_model(model)
        assert peaks["chunked"] < peaks["heads"] <= peaks["all"], (family, peaks)
        if family == "vggt":
            assert peaks["bf16"] < peaks["chunked"], peaks


def test_bad_values_are_refused_by_name():
    model = build("vggt")
    with pytest.raises(ValueError, match=r"memory must be one of 'all' \(exact\), 'heads' \(exact\), 'chunked'.*got 'some'"):
        avggt.patch_model(model, memory="some")
    for name in ("chunk_tokens", "chunk_frames"):
        with pytest.raises(ValueError, match=f"{name} must be a positive int; got 0"):
            avggt.patch_model(model, memory="chunked", **{name: 0})
    with pytest.raises(ValueError, match="keep_intermediates is the older name of memory"):
        avggt.patch_model(model, memory="chunked", keep_intermediates="heads")
    assert not avggt.is_patched(model)
    for family in ("da3", "mapanything"):
        with pytest.raises(ValueError, match=f"memory='offload' is not supported for family '{family}'.*supported: 'all', 'heads', 'chunked'$"):
            avggt.patch_model(build(family), memory="offload")
    with pytest.raises(ValueError, match="memory='bf16' is not supported for family 'pi3x'.*metric decoder"):
        avggt.patch_model(build("pi3x", head_depth=1), memory="bf16")
    with pytest.raises(ValueError, match="memory='offload' needs pi3's point / confidence / camera decoders"):
        avggt.patch_model(build("pi3"), memory="offload")


def test_chunked_blocks_fall_back_to_the_plain_forward_with_gradients():
    model = model_of("vggt", torch.float32)
    images = random_images(1, 2, 28, 42)
    avggt.patch_model(model, memory="all", **SETTINGS["avggt"])
    ref = model(images)["depth"]
    avggt.patch_model(model, memory="chunked", **SETTINGS["avggt"], **CHUNKS)
    model.requires_grad_(True)
    out = model(images)["depth"]
    out.sum().backward()
    assert torch.allclose(out, ref, rtol=0, atol=1e-5 * ref.abs().max().item())


def test_predict_runs_one_call_in_a_memory_mode_and_puts_the_model_back():
    model = model_of("vggt", torch.float32)
    images = random_images(1, 3, 42, 70, seed=5)[0]
    ref = predict(model, "vggt", images)
    out = predict(model, "vggt", images, memory="chunked")
    assert not avggt.is_patched(model) and deviation(out, ref) <= TOL[torch.float32]
    avggt.patch_model(model, sigma=2, t_early=3)
    patched = predict(model, "vggt", images)
    assert deviation(predict(model, "vggt", images, memory="bf16"), patched) < 2e-2
    assert avggt.patch_config(model).memory == "all" and avggt.patch_config(model).sigma == 2
    with pytest.raises(ValueError, match="memory must be one of"):
        predict(model, "vggt", images, memory="heads-only")


@pytest.mark.slow  # about 30 s: fake tensors dispatch slowly
@pytest.mark.parametrize("memory", ["bf16"])
def test_chunked_modes_trace_on_fake_tensors(memory):
    """The planner traces the modes under FakeTensorMode: no data-dependent branch, no pinning."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    model = avggt.patch_model(build("vggt").requires_grad_(False), memory=memory, **CHUNKS)
    with FakeTensorMode(allow_non_fake_inputs=True), torch.no_grad():
        out = model(torch.rand(2, 3, 3, 42, 70))
    assert out["depth"].shape == (2, 3, 42, 70, 1) and out["world_points"].shape == (2, 3, 42, 70, 3)


def test_pi3s_trunk_frees_only_the_encoder_output_its_own_forward_handed_over(monkeypatch):
    """The chunked trunk empties the encoder output pi3's forward made (its memory is then
    free while the trunk runs), never a tensor a caller passes to ``decode`` itself, and
    writes over no caller's tensor."""
    import avggt.adapters.pi3.adapter as pi3_adapter

    model = model_of("pi3", torch.float32)
    avggt.patch_model(model, sigma=4, t_early=1, memory="chunked", **CHUNKS)
    left = []

    def recording(owner, t, kept):
        dispose(owner, t, kept)
        left.append(t.numel())

    dispose = pi3_adapter.dispose
    monkeypatch.setattr(pi3_adapter, "dispose", recording)
    images = random_images(1, 3, 42, 70)  # 3 frames, 2 a chunk: the encoder's output is the forward's own
    with torch.no_grad():
        out = model(images)
    assert left == [0] and torch.isfinite(out["points"]).all()
    hidden = torch.randn(3, 15, model.dec_embed_dim)
    before = hidden.clone()
    with torch.no_grad():
        model.decode(hidden, 3, 42, 70)
    assert left[1] == hidden.numel() and torch.equal(hidden, before)


class _ImageCopies(TorchDispatchMode):
    """The frame counts of the copies of ``[..., 3, H, W]`` images from the CPU to another device."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        self.shape, self.frames = (3, height, width), []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func is torch.ops.aten._to_copy.default and args[0].device.type == "cpu" != out.device.type and args[0].shape[-3:] == self.shape:
            self.frames.append(args[0].numel() // args[0].shape[-3:].numel())
        return out


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x", "vggt_omega", "da3"])
def test_images_in_host_memory_reach_the_device_a_chunk_of_frames_at_a_time(family):
    """A model on another device ("meta", which refuses CPU operands as CUDA does), the images
    in host memory: in the chunked modes of VGGT, pi3 and VGGT-Omega predict leaves them
    there and the model moves each chunk of frames as it reads it, so they are never whole
    on the device; "heads", Pi3X (whose forward, upstream's, normalises all frames at once)
    and DA3 (whose backbone embeds all frames at once) get them moved whole first. Any
    operation mixing the two devices would raise."""
    torch.manual_seed(0)
    model = build(family, **(dict(head_depth=1) if family in ("pi3", "pi3x") else {})).requires_grad_(False).to("meta")
    H, W = 3 * patch_of(family), 5 * patch_of(family)
    images = random_images(1, 5, H, W)[0]
    in_chunks = family in ("vggt", "pi3", "vggt_omega")
    for memory, chunked in (("chunked", in_chunks), ("offload", in_chunks), ("heads", False)):
        if memory not in memory_plan(detect(model)).modes:
            continue
        avggt.patch_model(model, sigma=4, memory=memory, chunk_frames=2)
        with torch.no_grad():  # as predict asks: with gradients the chunked modes run as "heads"
            assert takes_host_images(model) == chunked, memory
        with PositionBound(W), _ImageCopies(H, W) as copies:
            out = predict(model, family, images)
        assert copies.frames == ([2, 2, 1] if chunked else [5]), memory
        assert out["points"].shape == (5, H, W, 3) and out["points"].device.type == "meta"


def test_vggt_dense_heads_take_chunk_frames_frames_at_a_time():
    """``chunk_frames`` sets the DPT heads' chunk (passed on as ``frames_chunk_size``), so
    upstream's default of 8 does not split a larger chunk, and a caller's size is honoured."""
    model = build("vggt", embed_dim=32, num_heads=2).requires_grad_(False)
    rows = []
    model.depth_head.projects[0].register_forward_pre_hook(lambda m, args: rows.append(args[0].shape[0]))
    images = random_images(1, 10, 28, 42)
    for chunk, want in ((10, [10]), (4, [4, 4, 2])):
        rows.clear()
        avggt.patch_model(model, memory="chunked", chunk_frames=chunk)
        with torch.no_grad():
            model(images)
        assert rows == want, chunk
    rows.clear()
    with torch.no_grad():
        tokens, start = model.aggregator(images)
        model.depth_head(tokens, images=images, patch_start_idx=start, frames_chunk_size=3)
    assert rows == [3, 3, 3, 1]


@pytest.mark.parametrize("memory", ["heads", "chunked"])
def test_hooks_fire_once_a_layer_on_the_whole_layer_as_upstreams_do(memory):
    """A forward hook on a patched attention (subsampled, or converted to frame attention)
    fires once a forward with the layer's whole input, as under "all"; the first block's
    pre-hook fires once, though the trunk's inputs are taken from it first."""
    model = model_of("vggt", torch.float32)
    images = random_images(1, 5, 42, 70, seed=2)
    blocks = detect(model).global_blocks()

    def run(memory):
        avggt.patch_model(model, sigma=4, t_early=2, memory=memory, **CHUNKS)
        seen: dict[str, list] = {}
        hooks = [blocks[g].attn.register_forward_hook(lambda m, a, o, g=g: seen.setdefault(f"attn{g}", []).append(a[0].shape))
                 for g in (0, 1, 2, 3, 23)]
        first = model.aggregator.frame_blocks[0]
        hooks.append(first.register_forward_pre_hook(lambda m, a: seen.setdefault("first", []).append(a[0].shape)))
        with torch.no_grad():
            model(images)
        for h in hooks:
            h.remove()
        return seen

    want, got = run("all"), run(memory)
    assert got == want and all(len(shapes) == 1 for shapes in got.values()), got


def test_a_mode_that_falls_back_says_so_once_and_takes_no_host_images():
    """In training mode (or with gradients) the chunked modes run upstream's forward: predict
    then moves the images to the device itself, and a warning says why."""
    model = model_of("vggt", torch.float32)
    avggt.patch_model(model, sigma=4, memory="chunked", **CHUNKS)
    model.train()
    with torch.no_grad():
        assert not takes_host_images(model)
        with pytest.warns(UserWarning, match="memory='chunked' runs as 'all' because the model is in training mode"):
            predict(model, "vggt", random_images(1, 3, 42, 70)[0])
    model.eval()
    with torch.no_grad():
        assert takes_host_images(model)
    assert not takes_host_images(model)  # with gradients: as "heads"


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x", "vggt_omega", "da3", "mapanything", "vggt_aggregator", "vggt_omega_aggregator"])
@pytest.mark.parametrize("amp", [False, True])
def test_exact_modes_return_the_dtypes_all_returns(family, amp):
    """Every output of an exact mode has the dtype (and device) "all" gives it, in float32
    and under bf16 autocast: no mode casts what it kept to the reading module's dtype."""
    torch.manual_seed(0)
    model = build(family).requires_grad_(False)
    base = family.split("_aggregator")[0]
    images = random_images(1, 3, 48, 80)[0] if base == "vggt_omega" else random_images(1, 3, 42, 70)[0]
    (args,) = [avggt.inference.model_inputs(base, images)]

    def dtypes(memory):
        avggt.patch_model(model, sigma=4, memory=memory, **CHUNKS)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            out = model(*args)
        leaves = torch.utils._pytree.tree_flatten_with_path(out)[0]
        return {torch.utils._pytree.keystr(k): (v.dtype, v.device) for k, v in leaves if torch.is_tensor(v)}

    want = dtypes("all")
    for memory in [m for m, exact in MEMORY_MODES.items() if exact][1:]:
        try:
            memory_plan(detect(model)).check(memory)
        except ValueError:  # a mode this model does not take (pi3 without its head decoders: "offload")
            continue
        got = dtypes(memory)
        assert {k: v for k, v in got.items() if k in want} == {k: want[k] for k in got if k in want}, memory
