"""patch_model on the stand-in VGGT, pi3 and Pi3X models against model-level references."""

import pytest
import torch

import avggt
import avggt.patch_state
from avggt import BackendUnavailable
from avggt.testing import build, make_sensitive, random_images
from oracle import assert_same_in_two_threads, kept_mask_loop, reference_model, rel, schedule, trunk_outputs

# The paper's settings (from the issue), written here rather than read from avggt.
PAPER = {"vggt": dict(t_early=9, keep_first_frame=True), "pi3": dict(t_early=10, keep_first_frame=False)}
PAPER["pi3x"] = PAPER["pi3"]
NUM_GLOBAL = {"vggt": 24, "pi3": 18, "pi3x": 18}
SIZE = (70, 98)  # a 5 x 7 patch grid: non-square, odd in both directions
FP32_TOL = 1e-5  # fused float32 vs float64 reference on the trunk tokens (measured ~5e-7)


def make(family, seed=0):
    torch.manual_seed(seed)
    return make_sensitive(build(family)).requires_grad_(False)


def expected(model, family, images, **kwargs):
    """Trunk and head outputs of the hand-computed AVGGT model for ``kwargs``."""
    B, S, _, H, W = images.shape
    grid = (H // 14, W // 14)
    settings = {**PAPER[family], "sigma": 4, "t_end": None, "diagonal": True, "mean": True, "mean_weight": "single"}
    settings.update(kwargs)
    strides = avggt.sigma_to_strides(settings["sigma"])
    keep = kept_mask_loop(S, grid, 5, strides, (0,) if settings["keep_first_frame"] else ())
    modes = schedule(NUM_GLOBAL[family], settings["t_early"], settings["t_end"])
    with reference_model(
        model, modes, S, grid, 5, keep,
        diagonal=settings["diagonal"], mean=settings["mean"], count=settings["mean_weight"] == "count",
    ):
        return trunk_outputs(model, images)


CASES = [
    ("vggt", {}),
    ("vggt", dict(sigma=(3, 2), keep_first_frame=False, mean_weight="count", t_end=19)),
    ("vggt", dict(sigma=6, diagonal=False, t_early=3)),
    ("pi3", {}),
    ("pi3", dict(sigma=9, mean=False, keep_first_frame=True, t_early=2)),
    ("pi3x", dict(mean_weight="count", t_end=15)),
]


@pytest.mark.parametrize("family,kwargs", CASES)
def test_patched_model_matches_model_level_reference(family, kwargs):
    model = make(family).double()
    images = random_images(1, 3, *SIZE, dtype=torch.float64)
    want_trunk, want_heads = expected(model, family, images, **kwargs)

    avggt.patch_model(model, backend="reference", **kwargs)
    trunk, heads = trunk_outputs(model, images)
    assert rel(trunk, want_trunk) < 1e-10 and rel(heads, want_heads) < 1e-10

    avggt.patch_model(model.float(), backend="sdpa", **kwargs)
    trunk, heads = trunk_outputs(model, images.float())
    assert rel(trunk, want_trunk) < FP32_TOL and rel(heads, want_heads) < FP32_TOL


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_tolerance_catches_every_term(family):
    """Each term, got wrong, moves the trunk tokens far beyond FP32_TOL."""
    model = make(family).double()
    images = random_images(1, 3, *SIZE, dtype=torch.float64)
    want, _ = expected(model, family, images, mean_weight="count")
    flips = [dict(diagonal=False), dict(mean=False), dict(mean_weight="single"),
             dict(keep_first_frame=not PAPER[family]["keep_first_frame"]), dict(sigma=(2, 1))]
    for flip in flips:
        avggt.patch_model(model, backend="sdpa", **{"mean_weight": "count", **flip})
        assert rel(trunk_outputs(model, images)[0], want) > 10 * FP32_TOL, flip


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x"])
def test_sigma1_without_g2f_is_the_original_model(family):
    model = make(family)
    images = random_images(2, 3, *SIZE)
    original = trunk_outputs(model, images)
    avggt.patch_model(model, sigma=1, t_early=0)
    patched = trunk_outputs(model, images)
    for a, b in zip(patched, original):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("family,t_early,t_end", [("vggt", 5, None), ("vggt", 0, 20), ("pi3", 7, 16)])
def test_g2f_alone_is_frame_attention_by_hand(family, t_early, t_end):
    model = make(family).double()
    images = random_images(1, 3, *SIZE, dtype=torch.float64)
    B, S, _, H, W = images.shape
    modes = schedule(NUM_GLOBAL[family], t_early, t_end, sga=False)
    with reference_model(model, modes, S, (H // 14, W // 14), 5):
        want = trunk_outputs(model, images)
    avggt.patch_model(model, sigma=1, t_early=t_early, t_end=t_end)
    for a, b in zip(trunk_outputs(model, images), want):
        assert rel(a, b) < 1e-12


def per_scene_trunk(model, images):
    """Trunk tokens with the scene as the leading axis: VGGT's aggregator list, pi3's last block."""
    if hasattr(model, "decoder"):
        captured = []
        handle = model.decoder[-1].register_forward_hook(lambda m, a, o: captured.append(o))
        try:
            model(images)
        finally:
            handle.remove()
        return captured[0].reshape(images.shape[0], -1)
    return torch.stack(model.aggregator(images)[0], dim=1).reshape(images.shape[0], -1)


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_scenes_in_a_batch_never_interact(family):
    """With count weighting (the mean column weighs enough to show) and the first frame whole."""
    model = make(family)
    images = torch.cat([random_images(1, 3, *SIZE, seed=1), random_images(1, 3, *SIZE, seed=2)])
    avggt.patch_model(model, mean_weight="count", keep_first_frame=True)
    together = per_scene_trunk(model, images)
    for i in range(2):
        alone = per_scene_trunk(model, images[i : i + 1])[0]
        assert rel(together[i], alone) < FP32_TOL
    assert rel(together[0], together[1]) > 1e-2


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x"])
def test_unpatch_restores_exactly_and_weights_never_change(family):
    model = make(family)
    images = random_images(1, 3, *SIZE)
    keys = list(model.state_dict())
    params = dict(model.named_parameters())
    classes = {name: type(m) for name, m in model.named_modules()}
    original = trunk_outputs(model, images)

    avggt.patch_model(model, sigma=9)
    assert avggt.is_patched(model)
    assert list(model.state_dict()) == keys
    assert all(p is params[n] for n, p in model.named_parameters())
    assert rel(trunk_outputs(model, images)[0], original[0]) > 1e-3

    avggt.unpatch_model(model)
    assert not avggt.is_patched(model)
    assert list(model.state_dict()) == keys
    assert all(p is params[n] for n, p in model.named_parameters())
    assert {name: type(m) for name, m in model.named_modules()} == classes
    assert not any(k.startswith("_avggt") for m in model.modules() for k in vars(m))
    for a, b in zip(trunk_outputs(model, images), original):
        assert torch.equal(a, b)


def test_second_patch_replaces_the_first():
    model = make("vggt")
    images = random_images(1, 3, *SIZE)
    fresh = make("vggt")
    avggt.patch_model(fresh, sigma=2, mean_weight="count")
    want = trunk_outputs(fresh, images)
    avggt.patch_model(model, sigma=9, t_early=0)
    avggt.patch_model(model, sigma=2, mean_weight="count")
    assert avggt.patch_config(model).strides == (1, 2)
    block = model.aggregator.global_blocks[12]
    assert sum(c.__name__.startswith("AVGGT") for c in type(block.attn).__mro__) == 1
    for a, b in zip(trunk_outputs(model, images), want):
        assert torch.equal(a, b)
    avggt.unpatch_model(model)
    assert type(block.attn).__name__ == "Attention" and type(model.aggregator).__name__ == "Aggregator"


def test_bad_settings_leave_the_previous_patch_in_place():
    model = make("vggt")
    avggt.patch_model(model, sigma=2)
    with pytest.raises(ValueError, match="sigma"):
        avggt.patch_model(model, sigma=0)
    assert avggt.patch_config(model).sigma == 2


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_image_size_frame_count_and_batch_can_change_between_calls(family):
    model = make(family).double()
    avggt.patch_model(model, backend="sdpa", mean_weight="count")
    for batch, frames, size in [(1, 3, SIZE), (2, 5, (56, 56)), (1, 1, (42, 84)), (1, 2, SIZE)]:
        images = random_images(batch, frames, *size, seed=frames, dtype=torch.float64)
        avggt.unpatch_model(model)
        want, _ = expected(model, family, images, mean_weight="count")
        avggt.patch_model(model, backend="sdpa", mean_weight="count")
        assert rel(trunk_outputs(model, images)[0], want) < 1e-10


def test_dtype_and_device_moves_after_patching():
    model = make("vggt")
    images = random_images(1, 3, *SIZE)
    avggt.patch_model(model)
    want = trunk_outputs(model, images)[0]
    model.double().to("cpu").eval()
    assert rel(trunk_outputs(model, images.double())[0], want) < FP32_TOL
    model.half()
    assert rel(trunk_outputs(model, images.half())[0], want) < 2e-2


def test_bf16_autocast_stays_close_to_fp32():
    """bf16 autocast (as VGGT's scripts run it) moves the tokens by ~5e-3 relative."""
    model = make("vggt")
    images = random_images(1, 3, *SIZE)
    avggt.patch_model(model)
    want = trunk_outputs(model, images)[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = trunk_outputs(model, images)[0]
    assert 0 < rel(got, want) < 2e-2


def test_two_threads_with_different_shapes():
    model = make("vggt")
    avggt.patch_model(model, mean_weight="count")
    inputs = [random_images(1, 3, *SIZE, seed=1), random_images(2, 2, 56, 84, seed=2)]
    run = lambda x: torch.cat([t.reshape(-1) for t in model.aggregator(x)[0]])  # noqa: E731 - no hooks: they are shared
    want = [run(x) for x in inputs]
    assert_same_in_two_threads(run, inputs, want)


def test_selection_is_built_once_per_forward(monkeypatch):
    import avggt.patch

    calls = []
    real = avggt.patch_state.select_tokens
    monkeypatch.setattr(avggt.patch_state, "select_tokens", lambda *a: calls.append(a) or real(*a))
    model = make("vggt")
    avggt.patch_model(model, t_early=2)
    model(random_images(1, 3, *SIZE))
    assert len(calls) == 1


# ---- errors -------------------------------------------------------------------------------


def test_unsupported_model_is_named():
    with pytest.raises(TypeError, match="must be a VGGT \\(or its Aggregator\\), StreamVGGT, STream3R, VGGT-Omega, Pi3, Pi3X, Depth Anything 3, MapAnything or "
                       "WorldMirror model; got Linear"):
        avggt.patch_model(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="must be a torch.nn.Module"):
        avggt.patch_model("vggt")


@pytest.mark.parametrize("family,kwargs,message", [
    ("vggt", dict(t_early=25), r"t_early must be in 0..24 \(the model has 24 global layers\)"),
    ("pi3", dict(t_early=19), r"t_early must be in 0..18"),
    ("vggt", dict(t_end=24), r"t_end must be in 0..23 or None"),
    ("vggt", dict(sigma=(2, 0)), "sigma must be a positive int"),
    ("vggt", dict(backend="xformers"), "backend must be one of 'auto', 'reference', 'sdpa', 'flash_attn'"),
    ("vggt", dict(mean_weight="sum"), "mean_weight must be one of 'single', 'count'"),
    ("pi3", dict(config="vggt_sigma4"), "config is for family 'vggt' but the model is 'pi3'"),
    ("vggt", dict(config=4), "config must be an AVGGTConfig"),
])
def test_bad_settings_are_named(family, kwargs, message):
    model = make(family)
    with pytest.raises((ValueError, TypeError), match=message):
        avggt.patch_model(model, **kwargs)
    assert not avggt.is_patched(model)


def test_image_size_not_a_multiple_of_the_patch():
    model = avggt.patch_model(make("vggt"))
    with pytest.raises(ValueError, match="image size 71x98 is not a multiple of the patch size 14"):
        model(random_images(1, 2, 71, 98))


def test_token_count_not_matching_the_layout():
    model = avggt.patch_model(make("vggt"), t_early=0)
    model.aggregator.global_blocks[3].register_forward_pre_hook(lambda m, args: (args[0][:, :-1],))
    with pytest.raises(ValueError, match=r"global layer 3 \(aggregator.global_blocks.3.attn\) received tokens of shape \(1, 119, 32\).*= 120 tokens per scene, so it expects \[1, 120, C\]"):
        model(random_images(1, 3, *SIZE))


def test_layer_called_outside_the_model_forward():
    model = avggt.patch_model(make("pi3"))
    block = model.decoder[1]
    with pytest.raises(RuntimeError, match=r"global layer 0 \(decoder.1\) was called outside a forward"):
        block(torch.zeros(1, 10, 32), xpos=torch.zeros(1, 10, 2, dtype=torch.long))


def test_backend_unavailable_for_the_tensors():
    model = avggt.patch_model(make("vggt"), backend="flash_attn")
    with pytest.raises(BackendUnavailable, match="backend 'flash_attn' cannot run on cpu torch.float32"):
        model(random_images(1, 2, *SIZE))


def test_config_objects_files_and_names(tmp_path):
    images = random_images(1, 3, *SIZE)
    by_name = trunk_outputs(avggt.patch_model(make("vggt"), config="vggt_sigma2_minus"), images)[0]
    path = tmp_path / "mine.json"
    path.write_text('{"sigma": 2, "t_end": 19}')
    by_path = trunk_outputs(avggt.patch_model(make("vggt"), config=path), images)[0]
    by_object = trunk_outputs(avggt.patch_model(make("vggt"), config=avggt.AVGGTConfig(sigma=2, t_end=19)), images)[0]
    by_keywords = trunk_outputs(avggt.patch_model(make("vggt"), sigma=2, t_end=19), images)[0]
    assert torch.equal(by_name, by_path) and torch.equal(by_name, by_object) and torch.equal(by_name, by_keywords)
    overridden = avggt.patch_model(make("vggt"), config="vggt_sigma2_minus", sigma=9)
    assert avggt.patch_config(overridden).sigma == 9 and avggt.patch_config(overridden).t_end == 19


@pytest.mark.parametrize("family", ["pi3", "vggt"])
def test_the_converted_layers_are_the_first_global_ones_in_depth_order(family):
    """Read off the model as it runs (not the adapter's list): each attention's input layout.
    Unpatched, pi3's odd decoder blocks (VGGT's global blocks) attend over the whole scene
    and the others per frame; with ``t_early=4`` exactly the first four of those attend per
    frame, the rest still over the whole scene."""
    model, images = make(family), random_images(1, 3, *SIZE)
    blocks = list(model.decoder) if family == "pi3" else [*model.aggregator.frame_blocks, *model.aggregator.global_blocks]
    seen = {}
    for i, block in enumerate(blocks):
        block.attn.register_forward_hook(lambda m, args, out, i=i: seen.__setitem__(i, args[0].shape[0]))

    def scene_wide():
        seen.clear()
        with torch.no_grad():
            model(images)
        return [i for i in range(len(blocks)) if seen[i] == 1]  # batch 1: one row attends over all frames

    unpatched = scene_wide()
    globals_in_order = list(range(1, len(blocks), 2)) if family == "pi3" else list(range(24, 48))
    assert unpatched == globals_in_order
    avggt.patch_model(model, t_early=4)
    assert scene_wide() == globals_in_order[4:]


def test_g2m_early_layers_give_every_token_the_mean_value():
    model = make("vggt").double()
    images = random_images(1, 3, *SIZE, dtype=torch.float64)
    modes = ["mean"] * 4 + ["global"] * 20
    with reference_model(model, modes, 3, (5, 7), 5):
        want = trunk_outputs(model, images)[0]
    avggt.patch_model(model, sigma=1, t_early=4, early="mean")
    assert rel(trunk_outputs(model, images)[0], want) < 1e-12


@pytest.mark.parametrize("selection", ["random", "norm_high", "norm_low", "cell_mean"])
def test_other_selections_run_in_the_model_and_change_the_result(selection):
    model = make("pi3")
    images = random_images(2, 3, *SIZE)
    avggt.patch_model(model)
    grid = trunk_outputs(model, images)[0]
    avggt.patch_model(model, selection=selection)
    other = trunk_outputs(model, images)[0]
    assert torch.isfinite(other).all() and rel(other, grid) > 1e-4


def test_one_model_runs_one_memory_mode_call_at_a_time():
    """``predict(memory=...)`` patches the model for its call: a second thread asking another
    mode of the same model mid-call waits for it (here: for the one second the first call
    waits inside its trunk) instead of re-patching the layers under it."""
    import threading

    from avggt.inference import predict

    torch.manual_seed(0)
    model = make_sensitive(build("vggt")).requires_grad_(False)
    images = random_images(1, 3, 42, 70)[0]
    want = {m: predict(model, "vggt", images, memory=m) for m in ("chunked", "heads")}
    first, got, errors = threading.get_ident(), {}, []
    other_done = threading.Event()

    def other():
        try:
            got["heads"] = predict(model, "vggt", images, memory="heads")
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)
        other_done.set()

    def mid_call(module, args):
        if threading.get_ident() == first and "thread" not in got:
            got["thread"] = threading.Thread(target=other)
            got["thread"].start()
            other_done.wait(timeout=1.0)

    hook = model.aggregator.frame_blocks[5].register_forward_pre_hook(mid_call)
    try:
        got["chunked"] = predict(model, "vggt", images, memory="chunked")
        got["thread"].join(timeout=60)
    finally:
        hook.remove()
    assert not errors, errors
    for mode in want:
        for key, value in want[mode].items():
            assert torch.equal(got[mode][key], value), (mode, key)
    assert not avggt.is_patched(model)


@pytest.mark.parametrize("family,where", [("vggt", "aggregator"), ("pi3", None), ("da3", "backbone")])
def test_a_rope_position_past_the_table_is_a_clear_error_before_the_lookup(family, where):
    """A patched RoPE sizes its table from the call's layout; a position past it (here the
    model's positions doubled, as a model whose position grid is not its patch grid gives)
    was an IndexError on CPU and a CUDA device-side assert (which poisons the CUDA
    context). Now it is a ValueError naming the patch grid and the table's rows, raised
    before any RoPE table is read (no attention with RoPE has returned)."""
    model = make(family)
    owner = model if where is None else next(m for m in model.modules() if getattr(m, "position_getter", None) is not None)
    getter = owner.position_getter
    owner.position_getter = lambda *args: getter(*args) * 2
    avggt.patch_model(model, sigma=4, t_early=1)
    returned = []
    for m in model.modules():
        if hasattr(m, "qkv") and getattr(m, "rope", None) is not None:
            m.register_forward_hook(lambda *_: returned.append(True))
    images = random_images(1, 2, 28, 42)  # a 2 x 3 patch grid: a table of 4 rows
    with torch.no_grad(), pytest.raises(ValueError, match=r"grid of 2 x 3 patches .* table to 4 rows"):
        model(images, **({"ref_view_strategy": "first"} if family == "da3" else {}))
    assert not returned
