"""torch.compile: one graph and no breaks where the unpatched model has none, compiled
equals eager, one compilation per shape, per-call layouts across threads."""

import pytest
import torch
from torch._dynamo.testing import CompileCounter

import avggt
from avggt.testing import build, make_sensitive, random_images
from oracle import assert_same_in_two_threads

SIZE = (70, 98)
SMALL = {"vggt": dict(depth=3), "pi3": dict(dec_depth=6), "pi3x": dict(dec_depth=6)}  # fast to trace
VARIANTS = [
    dict(), dict(keep_intermediates="heads"), dict(early="mean"), dict(backend="reference"),
    dict(selection="random"), dict(selection="norm_high"), dict(selection="norm_low"),
    dict(selection="cell_mean"), dict(sigma=1, t_early=0), dict(t_end=1, mean_weight="count"),
]
# The kernels' options are the same code for every family: VGGT compiles each, the others a
# variant of each path through their patched layers (layout, data-dependent selection, no-op).
FAMILY_VARIANTS = {"vggt": VARIANTS, "pi3": VARIANTS[:1] + [dict(early="mean", selection="norm_high"), dict(sigma=1, t_early=0)]}
FAMILY_VARIANTS["pi3x"] = FAMILY_VARIANTS["pi3"]


def small(family, seed=0, depth="small"):
    """A sensitive stand-in of ``family``: shallow, or at the released depth (``depth="full"``)."""
    torch.manual_seed(seed)
    name = "vggt_aggregator" if family == "vggt" else family
    return make_sensitive(build(name, **(SMALL[family] if depth == "small" else {}))).requires_grad_(False)


def trunk(out):
    """Every tensor of a model's output, flattened into one (None entries left out)."""
    if isinstance(out, dict):
        out = list(out.values())
    if isinstance(out, (list, tuple)):
        return torch.cat([trunk(o) for o in out if o is not None and not isinstance(o, int)])
    return out.reshape(-1)


def explain(model, inputs):
    torch._dynamo.reset()
    with torch.no_grad():
        return torch._dynamo.explain(model)(inputs)


def graphs_and_breaks(model, inputs):
    explained = explain(model, inputs)
    return explained.graph_count, explained.graph_break_count


def rope_breaks(explained) -> int:
    """Graph breaks at the stand-in RoPE's ``int(positions.max())``, as upstream's RoPE has."""
    return sum(b.user_stack[-1].name == "forward" and "int(positions.max())" in (b.user_stack[-1].line or "")
               for b in explained.break_reasons)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x"])
def test_patched_model_compiles_to_one_graph_where_the_original_breaks_at_rope(family):
    """The stand-ins' RoPE sizes its table with ``int(positions.max())`` as upstream's does,
    so the unpatched model breaks there; inside a patched forward the table is sized from
    the call's layout, so every variant is one graph."""
    model = small(family)
    images = random_images(1, 3, *SIZE)
    original = explain(model, images)
    assert original.graph_break_count > 0 and 0 < rope_breaks(original) == len(original.break_reasons)
    for variant in FAMILY_VARIANTS[family]:
        avggt.patch_model(model, **{"t_early": 1, **variant})
        assert graphs_and_breaks(model, images) == (1, 0), variant


@pytest.mark.slow
@pytest.mark.parametrize("memory", ["chunked", "bf16"])
def test_chunked_memory_modes_compile_to_one_graph_with_keys_streamed(memory):
    """The chunked modes read nothing from the device either: a VGGT aggregator with q / k / v
    in token chunks and its keys as a stream (sigma 9 over 6 frames) is one graph, and the
    compiled trunk equals eager."""
    model = small("vggt")
    avggt.patch_model(model, sigma=9, t_early=1, memory=memory, chunk_tokens=80, chunk_frames=2)
    images = random_images(1, 6, *SIZE)
    assert graphs_and_breaks(model, images) == (1, 0)
    torch._dynamo.reset()
    compiled = torch.compile(model, backend="eager", fullgraph=True, dynamic=False)
    with torch.no_grad():
        torch.testing.assert_close(trunk(compiled(images)), trunk(model(images)), rtol=0, atol=0)


@pytest.mark.slow
def test_patched_pi3_breaks_no_more_than_the_original_in_its_head_decoders():
    """pi3's point / confidence / camera decoders call the same RoPE outside ``decode``, where
    it runs as upstream's: there the patched model breaks as often as the original, not more."""
    torch.manual_seed(0)
    model = build("pi3", dec_depth=6, head_depth=2).requires_grad_(False)
    images = random_images(1, 3, *SIZE)
    original = explain(model, images)
    avggt.patch_model(model, t_early=1)
    patched = explain(model, images)
    assert 0 < rope_breaks(patched) <= rope_breaks(original)
    assert patched.graph_break_count <= original.graph_break_count


@pytest.mark.slow
@pytest.mark.parametrize("family", ["vggt_omega", "da3", "mapanything"])
def test_the_newer_families_compile_to_one_graph(family):
    from test_families import make, scene

    model = make(family)
    inputs, _ = scene(family)
    if family == "da3":  # DA3's DINOv2 has VGGT's RoPE, with its int(positions.max())
        assert rope_breaks(explain(model, inputs)) > 0
    variants = [dict(), dict(early="mean", selection="norm_high"), dict(sigma=1, t_early=0, backend="reference")]
    for variant in variants[:2] if family == "vggt_omega" else variants:  # its deep stand-in traces slowly
        avggt.patch_model(model, **variant)
        assert graphs_and_breaks(model, inputs) == (1, 0), variant


def full_depth(family):
    """A patched stand-in at the released model's depth, and one call's inputs."""
    from test_families import make, scene

    if family in ("vggt", "pi3", "pi3x"):
        model, inputs = small(family, depth="full"), random_images(1, 3, *SIZE)
    elif family == "da3":  # DA3-Large: 24 blocks, global from block 8 on
        model, inputs = make_sensitive(build("da3", depth=24, alt_start=8)).requires_grad_(False), scene(family)[0]
    else:  # VGGT-Omega and MapAnything's stand-ins are at their released depths
        model, inputs = make(family), scene(family)[0]
    return avggt.patch_model(model), inputs


def compile_twice(model, inputs, recompile_limit):
    """Two calls of ``model`` compiled with ``recompile_limit`` (raising when hit): their
    outputs, and the frames compiled after each."""
    counter = CompileCounter()
    torch._dynamo.reset()
    outputs, frames = [], []
    with torch.no_grad(), torch._dynamo.config.patch(recompile_limit=recompile_limit, fail_on_recompile_limit_hit=True):
        compiled = torch.compile(model, backend=counter, dynamic=False)
        for _ in range(2):
            outputs.append(trunk(compiled(inputs)))
            frames.append(counter.frame_count)
    return outputs, frames


@pytest.mark.slow
@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_layers_share_their_compiled_frames_where_upstreams_rope_still_breaks(family, monkeypatch):
    """With a RoPE avggt cannot size (the swap turned off), upstream's break splits every
    layer into frames of its own; those frames must not guard on the layer (its name for
    error messages, say), or the 24 / 18 global layers recompile them past the limit."""
    monkeypatch.setattr("avggt.adapters.parts.rope.rope_swaps", lambda *args: [])
    model, inputs = full_depth(family)
    outputs, frames = compile_twice(model, inputs, recompile_limit=8)
    assert frames[1] == frames[0] > 1  # the breaks are there, and a second call compiles nothing
    want = trunk(model(inputs))
    for got in outputs:
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x", "vggt_omega", "da3", "mapanything"])
def test_full_depth_compiles_once_and_a_second_call_compiles_nothing(family):
    """Every global layer shares one compiled forward: with a recompile limit of 1 (raising
    when hit), a per-layer guard (a layer's name in an error message, say) fails here."""
    model, inputs = full_depth(family)
    outputs, frames = compile_twice(model, inputs, recompile_limit=1)
    assert frames == [1, 1]
    want = trunk(model(inputs))
    for got in outputs:
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.slow
def test_the_full_vggt_with_heads_compiles_to_one_graph():
    torch.manual_seed(0)
    model = avggt.patch_model(build("vggt").requires_grad_(False), keep_intermediates="heads")
    assert graphs_and_breaks(model, random_images(1, 2, *SIZE)) == (1, 0)


@pytest.mark.parametrize("family,variant", [("vggt", dict(keep_intermediates="heads", mean_weight="count")),
                                            ("pi3", dict(selection="norm_high"))])
@pytest.mark.slow
def test_inductor_compiled_equals_eager(family, variant):
    model = avggt.patch_model(small(family), t_early=1, **variant)
    images = random_images(1, 3, *SIZE)
    torch._dynamo.reset()
    compiled = torch.compile(model, fullgraph=True, dynamic=False)
    with torch.no_grad():
        got, want = trunk(compiled(images)), trunk(model(images))
    assert ((got - want).norm() / want.norm()).item() < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("dynamic", [False, None])
def test_one_compilation_per_shape(dynamic):
    """A repeated shape reuses the graph; a new frame count or image size compiles once
    (dynamic=None specialises too: the layout is a constant of the graph)."""
    model = avggt.patch_model(small("vggt"), t_early=1, keep_intermediates="heads")
    torch._dynamo.reset()
    counter = CompileCounter()
    compiled = torch.compile(model, backend=counter, fullgraph=True, dynamic=dynamic)
    shapes = [(3, SIZE), (3, SIZE), (4, SIZE), (4, SIZE), (2, (56, 84)), (3, SIZE), (2, (56, 84))]
    frames = []
    with torch.no_grad():
        for S, size in shapes:
            images = random_images(1, S, *size, seed=S)
            torch.testing.assert_close(trunk(compiled(images)), trunk(model(images)), atol=1e-6, rtol=1e-6)
            frames.append(counter.frame_count)
    assert frames == [1, 1, 2, 2, 3, 3, 3]


@pytest.mark.slow
def test_two_threads_with_different_shapes_compiled():
    model = avggt.patch_model(small("pi3"), t_early=1, mean_weight="count")
    inputs = [random_images(1, 3, *SIZE, seed=1), random_images(2, 2, 56, 84, seed=2)]
    with torch.no_grad():
        want = [trunk(model(x)) for x in inputs]
    torch._dynamo.reset()
    compiled = torch.compile(model, backend="eager", fullgraph=True, dynamic=False)
    assert_same_in_two_threads(lambda x: trunk(compiled(x)), inputs, want)
