"""The family guarantees on the real upstream classes where a registry publishes them: Depth
Anything 3 (``depth-anything-3``) and UniCeption's MapAnything trunk (``uniception``),
installed by ``.ci/run`` without their heavy optional dependencies. Each: the patch at sigma
1 without G2F equals the unpatched model, and AVGGT equals the hand-written reference
(:mod:`oracle`) in float64 and, through the fused path, in float32."""

import warnings

import pytest
import torch

import avggt
from avggt.testing import make_sensitive
from oracle import kept_mask_loop, reference_model, rel, schedule, trunk_outputs
from test_families import FP32_TOL

warnings.filterwarnings("ignore", message="register_new_resolver")


def real_da3(seed=0):
    """Depth Anything 3's smallest released architecture (ViT-S backbone, DualDPT head), random weights."""
    pytest.importorskip("depth_anything_3.model.da3")
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    torch.manual_seed(seed)
    return make_sensitive(create_object(load_config(MODEL_REGISTRY["da3-small"]))).eval().requires_grad_(False)


def real_uniception_trunk(seed=0, depth=8):
    """UniCeption's ``MultiViewAlternatingAttentionTransformerIFR`` (MapAnything's trunk), narrow, random weights."""
    module = pytest.importorskip("uniception.models.info_sharing.alternating_attention_transformer")
    torch.manual_seed(seed)
    trunk = module.MultiViewAlternatingAttentionTransformerIFR(
        name="trunk", input_embed_dim=32, dim=32, depth=depth, num_heads=2, indices=[3, 5], init_values=0.5)
    return trunk.eval().requires_grad_(False)


def trunk_inputs(frames=3, grid=(3, 5), dtype=torch.float32, seed=0):
    from uniception.models.info_sharing.base import MultiViewTransformerInput

    gen = torch.Generator().manual_seed(seed)
    features = [torch.randn(1, 32, *grid, generator=gen).to(dtype) for _ in range(frames)]
    per_view = [torch.randn(1, 32, 1, generator=gen).to(dtype) for _ in range(frames)]
    scene = torch.randn(1, 32, 1, generator=gen).to(dtype)
    return MultiViewTransformerInput(features=features, additional_input_tokens_per_view=per_view, additional_input_tokens=scene)


def da3_images(frames=3, dtype=torch.float32):
    return avggt.testing.random_images(1, frames, 42, 70, seed=1, dtype=dtype)


CASES = {
    "da3": dict(make=real_da3, inputs=da3_images, layout=dict(grid=(3, 5), specials=1), t_early=2, num_global=4,
                part=lambda m: m.backbone, trunk=lambda m: m.pretrained),  # its camera decoder runs in float32 only
    "mapanything": dict(make=real_uniception_trunk, inputs=trunk_inputs, t_early=2, num_global=4,
                        layout=dict(grid=(3, 5), specials=1, specials_last=True, extra=1), part=lambda m: m, trunk=lambda m: m),
}


@pytest.mark.parametrize("family", CASES)
def test_sigma1_without_g2f_equals_the_unpatched_real_class(family):
    case = CASES[family]
    model, inputs = case["make"](), case["inputs"]()
    with torch.no_grad():
        want_trunk, want_heads = trunk_outputs(model, inputs)
        avggt.patch_model(model, sigma=1, t_early=0)
        trunk, heads = trunk_outputs(model, inputs)
    assert rel(trunk, want_trunk) < 1e-6 and rel(heads, want_heads) < 1e-6
    avggt.unpatch_model(model)


@pytest.mark.parametrize("family", CASES)
@pytest.mark.parametrize("settings", [dict(sigma=4), dict(sigma=(3, 2), keep_first_frame=False, t_end=2, mean_weight="count")])
def test_sga_on_the_real_class_matches_the_reference(family, settings):
    case = CASES[family]
    layout = case["layout"]
    keep_first = settings.get("keep_first_frame", True)
    model = case["part"](case["make"]()).double()
    inputs = case["inputs"](dtype=torch.float64)
    keep = kept_mask_loop(3, layout["grid"], layout["specials"], avggt.sigma_to_strides(settings["sigma"]),
                          (0,) if keep_first else (), specials_last=layout.get("specials_last", False), extra=layout.get("extra", 0))
    modes = schedule(case["num_global"], case["t_early"], settings.get("t_end"))
    count = settings.get("mean_weight") == "count"
    with torch.no_grad():
        with reference_model(case["trunk"](model), modes, 3, layout["grid"], layout["specials"], keep, count=count):
            want_trunk, want_heads = trunk_outputs(model, inputs)
        avggt.patch_model(model, backend="reference", t_early=case["t_early"], **settings)
        trunk, heads = trunk_outputs(model, inputs)
        assert rel(trunk, want_trunk) < 1e-10 and rel(heads, want_heads) < 1e-10

        model.float()
        avggt.patch_model(model, backend="sdpa", t_early=case["t_early"], **settings)
        trunk, heads = trunk_outputs(model, case["inputs"]())
    assert rel(trunk, want_trunk) < FP32_TOL and rel(heads, want_heads) < FP32_TOL
    avggt.unpatch_model(model)


def test_avggt_run_builds_the_real_da3_from_a_checkpoint(tmp_path):
    """``avggt run --model da3`` with a da3-small checkpoint: the upstream class, the preset found from the width."""
    from PIL import Image
    from safetensors.torch import save_file

    import numpy as np

    from avggt.cli import main
    from avggt.inference import predict

    model = real_da3(seed=3)
    save_file({f"model.{k}": v.clone() for k, v in model.state_dict().items()}, tmp_path / "da3.safetensors")  # as the hub wraps it
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray((rng.random((60, 100, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    assert main(["run", "--model", "da3", "--weights", str(tmp_path / "da3.safetensors"), "--images", str(folder),
                 "--width", "70", "--out", str(tmp_path / "r.npz"), "--quiet"]) == 0
    saved = np.load(tmp_path / "r.npz")
    avggt.patch_model(model)
    want = predict(model, "da3", torch.from_numpy(saved["images"]))
    np.testing.assert_allclose(saved["depth"], want["depth"].numpy(), rtol=1e-4)
    np.testing.assert_allclose(saved["extrinsic"], want["extrinsic"].numpy(), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("family", CASES)
def test_the_chunked_memory_mode_equals_all_on_the_real_class(family):
    """``"chunked"`` (blocks in pieces of 8 tokens / 2 frames, DA3's kept outputs normalised in
    place) against ``"all"``, the same AVGGT setting, in float64, on 4 frames."""
    case = CASES[family]
    model = case["part"](case["make"]()).double()
    inputs = case["inputs"](frames=4, dtype=torch.float64)
    settings = dict(sigma=4, t_early=case["t_early"])
    with torch.no_grad():
        avggt.patch_model(model, memory="all", **settings)
        want_trunk, want_heads = trunk_outputs(model, inputs)
        avggt.patch_model(model, memory="chunked", chunk_tokens=8, chunk_frames=2, **settings)
        trunk, heads = trunk_outputs(model, inputs)
    assert rel(trunk, want_trunk) < 1e-10 and rel(heads, want_heads) < 1e-10
    avggt.unpatch_model(model)


def test_da3s_dpt_head_takes_chunk_frames_frames_at_a_time():
    """In the chunked modes ``chunk_frames`` sets the frames DualDPT runs at once (its own
    ``chunk_size``, 8 by default, otherwise); patched again, the head is found again (by its
    own forward's signature, not the swapped one's)."""
    model = real_da3()
    impl = type(model.head)._forward_impl
    rows = []

    def counted(self, feats, *args, **kwargs):
        rows.append(feats[0].shape[0])
        return impl(self, feats, *args, **kwargs)

    images = da3_images(frames=5)
    with torch.no_grad(), pytest.MonkeyPatch.context() as patch:
        patch.setattr(type(model.head), "_forward_impl", counted)
        for memory, want in (("all", [5]), ("chunked", [2, 2, 1]), ("chunked", [2, 2, 1])):
            rows.clear()
            avggt.patch_model(model, memory=memory, chunk_frames=2)
            model(images)
            assert rows == want, memory


def real_streamvggt_aggregator(seed=0):
    """StreamVGGT's ``Aggregator`` (wzzheng/StreamVGGT has no package on the index: this runs
    where its ``src/`` is on ``PYTHONPATH``), narrow, with a conv patch embedding, random weights."""
    module = pytest.importorskip("streamvggt.models.aggregator", reason="StreamVGGT's src/ is not on PYTHONPATH (no package on the index)")
    torch.manual_seed(seed)
    return make_sensitive(module.Aggregator(embed_dim=64, num_heads=4, patch_embed="conv")).eval().requires_grad_(False).double()


def test_real_streamvggt_computes_the_causal_rule_in_both_paths():
    """On upstream's class, float64: the whole sequence against the dense causal oracle, a frame
    a call (avggt's loop, a batch of two) against the whole sequence, and ``sigma=1, t_early=0``
    equal to upstream in both paths."""
    agg = real_streamvggt_aggregator()
    images = avggt.testing.random_images(2, 4, 28, 42, dtype=torch.float64)

    def stream(batch):
        past, outs = [None] * 24, []
        for t in range(images.shape[1]):
            tokens, _, past = agg(images[batch, t : t + 1], past_key_values=past, use_cache=True, past_frame_idx=t)
            outs.append(torch.stack(tokens))
        return torch.cat(outs, dim=2)

    with torch.no_grad():
        want_whole, want_stream = torch.stack(agg(images)[0]), stream(slice(0, 1))  # upstream's cached path takes one scene
        avggt.patch_model(agg, sigma=1, t_early=0)
        assert torch.equal(torch.stack(agg(images)[0]), want_whole) and torch.equal(stream(slice(0, 1)), want_stream)
        avggt.patch_model(agg, sigma=4, t_early=9)
        whole, streamed = torch.stack(agg(images)[0]), stream(slice(None))
        avggt.patch_model(agg, sigma=4, t_early=9, memory="heads")  # avggt's block loop in both paths, the heads' outputs kept
        kept = [i for i, t in enumerate(agg(images)[0]) if t is not None]
        assert kept == [4, 11, 17, 23] and torch.equal(torch.stack([agg(images)[0][i] for i in kept]), whole[kept])
        past = [None] * 24
        for t in range(images.shape[1]):
            tokens, _, past = agg(images[:, t : t + 1], past_key_values=past, use_cache=True, past_frame_idx=t)
            assert torch.equal(torch.stack([tokens[i] for i in kept]), streamed[kept][:, :, t : t + 1])
        avggt.unpatch_model(agg)
        keep = kept_mask_loop(4, (2, 3), 5, (2, 2), (0,))
        with reference_model(agg, schedule(24, 9), 4, (2, 3), 5, keep, causal=True):
            want = torch.stack(agg(images)[0])
    assert rel(whole, want) < 1e-10 and rel(streamed, whole) < 1e-10 and rel(whole, want_whole) > 1e-4
