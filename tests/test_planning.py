"""Planning a run: a forward on the meta device or on fake tensors counts the FLOPs of a
real one, the tracked peak memory predicts a real CPU forward's, and avggt.plan / 'avggt
plan' put them together with clear errors for bad arguments."""

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

import avggt
from avggt.bench import PeakMemory, count_flops
from avggt.cli import main
from avggt.planning import GPUS, forward_cost, plan
from avggt.testing import build, random_images

SIZE = (70, 98)

PLANNED = [None, dict(mean_weight="count", backend="sdpa"), dict(sigma=9, backend="reference", t_end=15),
           dict(selection="cell_mean", keep_intermediates="heads", early="mean")]


@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x"])
def test_meta_and_fake_forward_count_the_flops_of_a_real_run(family):
    images = random_images(1, 3, *SIZE)
    for settings in PLANNED:
        torch.manual_seed(0)
        model = build(family).requires_grad_(False)
        with torch.device("meta"):
            on_meta = build(family).requires_grad_(False)
        mode = FakeTensorMode()
        with mode:
            fake = build(family).requires_grad_(False)
            fake_images = torch.empty(images.shape)
        if settings is not None:
            for m in (model, on_meta, fake):
                avggt.patch_model(m, **settings)
        with torch.no_grad():
            real, want = count_flops(lambda: model(images))
            meta, out_meta = count_flops(lambda: on_meta(images.to("meta")))
            with mode:
                faked, out_fake = count_flops(lambda: fake(fake_images))
        assert meta == real and faked == real, settings
        assert all(a.shape == b.shape and a.device.type == "meta" for a, b in zip(_tensors(out_meta), _tensors(want)))
        assert [a.shape for a in _tensors(out_fake)] == [b.shape for b in _tensors(want)]


def _tensors(out):
    values = out.values() if isinstance(out, dict) else out[0] if isinstance(out, tuple) else out
    return [v for v in values if torch.is_tensor(v)]


def test_peak_memory_counts_new_storages_while_they_live():
    x = torch.randn(256, 256)  # made before: not counted
    with PeakMemory() as memory:
        a = x * 2  # 256 KiB
        view = a.reshape(-1)[:10].unsqueeze(0)  # views of a: nothing new
        a.add_(1)  # in place: nothing new
        b = torch.cat([a, a])  # 512 KiB, 768 KiB alive
        del a, view
        c = b.sum(0)  # 1 KiB
        assert memory.current == 512 * 1024 + 1024
        del b
        w = torch.nn.functional.scaled_dot_product_attention(x[None, None], x[None, None], x[None, None])
    assert memory.peak == 768 * 1024
    assert memory.current == 1024 + w.numel() * 4  # the attention output; its log-sum-exp freed again
    del c, w


MEASURE = textwrap.dedent("""
    import json, sys, torch, avggt
    from avggt.bench import peak_rss_bytes
    from avggt.testing import build
    family, frames, sigma = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    model = build(family, embed_dim=128, num_heads=4).requires_grad_(False)
    if sigma:
        avggt.patch_model(model, sigma=sigma, keep_intermediates="heads")
    with torch.no_grad():
        model(torch.rand(1, 2, 3, 224, 224))  # warm-up: kernels and allocator pools
        images = torch.rand(1, frames, 3, 224, 224)
        before = peak_rss_bytes()
        model(images)
        after = peak_rss_bytes()
    print(json.dumps(after - before))
""")


@pytest.mark.parametrize("family,frames,sigma", [("vggt", 32, 0), ("vggt", 32, 4), ("pi3", 32, 4)])
def test_planned_memory_predicts_a_real_cpu_forward(family, frames, sigma):
    """Measured: the growth of the peak RSS of a fresh process during one forward (after a
    warm-up forward, so weights, inputs and libraries are counted before), with glibc's
    mmap threshold fixed at 64 KiB so that freed blocks go back to the system and the RSS
    follows the memory in use (its default adapts and keeps freed blocks in the heap)."""
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
    done = subprocess.run([sys.executable, "-c", MEASURE, family, str(frames), str(sigma)],
                          capture_output=True, text=True, timeout=300, check=True, env=env)
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    fake = FakeTensorMode()
    with fake:
        model = build(family, embed_dim=128, num_heads=4)
    if sigma:
        avggt.patch_model(model, sigma=sigma, keep_intermediates="heads")
    _, predicted = forward_cost(model, fake, frames, 224, 224)
    assert measured > 100e6
    assert abs(predicted - measured) / measured < 0.25, (predicted, measured)


def test_plan_rows_at_the_released_size():
    rows = plan("pi3", frames=[2, 6], sigmas=[4], mem_gb=8.0, gpu="a100")
    assert [(r["setting"], r["frames"]) for r in rows] == [("original", 2), ("original", 6), ("AVGGT(4)", 2), ("AVGGT(4)", 6)]
    assert rows[0]["source"].startswith("avggt's stand-in pi3 at the released model's size")
    for r in rows:
        assert r["TMACs"] == pytest.approx(r["TFLOPs"] / 2)
        assert r["seconds"] == pytest.approx(r["TFLOPs"] / (GPUS["a100"].tflops["bf16"] * avggt.planning.EFFICIENCY))
        assert r["fits"] == (r["memory GB"] <= 8.0)
    original, patched = rows[1], rows[3]
    assert patched["FLOP speedup"] > 1 and original["FLOP speedup"] == 1
    assert rows[1]["memory GB"] > rows[0]["memory GB"]
    # the largest count that fits, checked against the planned memory of one frame more (+3%)
    fake = FakeTensorMode()
    model, _ = avggt.planning.planned_model("pi3", fake)
    weights = sum(p.numel() * p.element_size() for p in (*model.parameters(), *model.buffers())) / 1e9
    largest = original["max frames"]
    assert largest >= 6
    need = lambda S: weights + avggt.planning.CUDA_OVERHEAD_GB + forward_cost(model, fake, S, 518, 392, "bf16")[1] / 1e9  # noqa: E731
    assert need(largest) <= 8.0 < need(int(largest * 1.03) + 1)


@pytest.mark.parametrize("kwargs,message", [
    (dict(model="dust3r"), "model must be one of 'vggt', 'pi3', 'pi3x'|model must be one of vggt, pi3, pi3x"),
    (dict(size="518x390"), "size must be WIDTHxHEIGHT with both sides positive multiples of 14"),
    (dict(size="big"), "size must be WIDTHxHEIGHT such as 518x392"),
    (dict(frames=[0, 10]), "frames must be positive integers"),
    (dict(sigmas=[0]), "sigma must be a positive int"),
    (dict(gpu="tpu"), "gpu must be one of h100, h200, a100"),
    (dict(tflops=-1.0), "tflops must be a positive number"),
    (dict(dtype="int8"), "dtype must be one of"),
])
def test_bad_plan_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        plan(**kwargs)


def test_plan_command_prints_the_tables(capsys):
    assert main(["plan", "--model", "vggt", "--frames", "2", "--sigmas", "9", "--mem-gb", "8"]) == 0
    out = capsys.readouterr().out
    assert "avggt's stand-in vggt at the released model's size" in out and "TMACs" in out
    assert "| AVGGT(9) | 2 |" in out and "largest frame count that fits" in out
    assert main(["plan", "--size", "500x392"]) == 2
    assert "size must be WIDTHxHEIGHT" in capsys.readouterr().err
