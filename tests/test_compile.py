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


def small(family, seed=0):
    torch.manual_seed(seed)
    name = "vggt_aggregator" if family == "vggt" else family
    return make_sensitive(build(name, **SMALL[family])).requires_grad_(False)


def trunk(out):
    """Every tensor of a model's output, flattened into one (None entries left out)."""
    if isinstance(out, dict):
        out = list(out.values())
    if isinstance(out, (list, tuple)):
        return torch.cat([trunk(o) for o in out if o is not None and not isinstance(o, int)])
    return out.reshape(-1)


def graphs_and_breaks(model, images):
    torch._dynamo.reset()
    with torch.no_grad():
        explained = torch._dynamo.explain(model)(images)
    return explained.graph_count, explained.graph_break_count


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x"])
def test_patched_model_compiles_to_as_few_graphs_as_the_original(family):
    model = small(family)
    images = random_images(1, 3, *SIZE)
    original = graphs_and_breaks(model, images)
    assert original == (1, 0)
    for variant in VARIANTS:
        avggt.patch_model(model, **{"t_early": 1, **variant})
        assert graphs_and_breaks(model, images) == original, variant


@pytest.mark.parametrize("family", ["vggt_omega", "da3", "mapanything"])
def test_the_newer_families_compile_to_one_graph(family):
    from test_families import make, scene

    model = make(family)
    inputs, _ = scene(family)
    assert graphs_and_breaks(model, inputs) == (1, 0)
    for variant in (dict(), dict(early="mean", selection="norm_high"), dict(sigma=1, t_early=0, backend="reference")):
        avggt.patch_model(model, **variant)
        assert graphs_and_breaks(model, inputs) == (1, 0), variant


def test_the_full_vggt_with_heads_compiles_to_one_graph():
    torch.manual_seed(0)
    model = avggt.patch_model(build("vggt").requires_grad_(False), keep_intermediates="heads")
    assert graphs_and_breaks(model, random_images(1, 2, *SIZE)) == (1, 0)


@pytest.mark.parametrize("family,variant", [("vggt", dict(keep_intermediates="heads", mean_weight="count")),
                                            ("pi3", dict(selection="norm_high"))])
def test_inductor_compiled_equals_eager(family, variant):
    model = avggt.patch_model(small(family), t_early=1, **variant)
    images = random_images(1, 3, *SIZE)
    torch._dynamo.reset()
    compiled = torch.compile(model, fullgraph=True, dynamic=False)
    with torch.no_grad():
        got, want = trunk(compiled(images)), trunk(model(images))
    assert ((got - want).norm() / want.norm()).item() < 1e-5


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


def test_two_threads_with_different_shapes_compiled():
    model = avggt.patch_model(small("pi3"), t_early=1, mean_weight="count")
    inputs = [random_images(1, 3, *SIZE, seed=1), random_images(2, 2, 56, 84, seed=2)]
    with torch.no_grad():
        want = [trunk(model(x)) for x in inputs]
    torch._dynamo.reset()
    compiled = torch.compile(model, backend="eager", fullgraph=True, dynamic=False)
    assert_same_in_two_threads(lambda x: trunk(compiled(x)), inputs, want)
