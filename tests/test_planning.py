"""Planning a run: a forward on fake tensors counts the FLOPs of a real one, the tracked peak
memory of every memory mode predicts a real CPU forward's, a GPU target is traced under CUDA
autocast's dtype rules, a model whose ``__init__`` reads a tensor is still built without
allocating it, and avggt.plan / 'avggt plan' put them together with clear errors for bad
arguments."""

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from torch._subclasses.fake_tensor import DataDependentOutputException, FakeTensor, FakeTensorMode
from torch.utils._python_dispatch import TorchDispatchMode

import avggt
from avggt.bench import PeakMemory, count_flops
from avggt.cli import main
from avggt.inference import model_inputs
from avggt.config import AVGGTConfig
from avggt.planning import CudaAutocast, PhasePeaks, PositionBound, build_fake, forward_cost, frames_that_fit, plan, planned_model
from avggt.planning.fit import PeakLines, exact_polynomial, sample_counts
from avggt.planning.plan import _largest_fitting
from avggt.testing import build, random_images

SIZE = (70, 98)

PLANNED = [None, dict(mean_weight="count", backend="sdpa"), dict(sigma=9, backend="reference", t_end=15),
           dict(selection="cell_mean", memory="heads", early="mean"), dict(sigma=4, memory="chunked", chunk_tokens=64)]
SMALL = dict(embed_dim=32, num_heads=2)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["vggt", "pi3", "pi3x", "vggt_omega", "da3", "mapanything", "worldmirror"])
def test_fake_forward_counts_the_flops_of_a_real_run(family):
    images = random_images(1, 3, 64 if family == "vggt_omega" else 70, 96 if family == "vggt_omega" else 98)
    torch.manual_seed(0)
    model = build(family).requires_grad_(False)
    fake = FakeTensorMode()
    faked = build_fake(lambda: build(family), fake)
    for settings in PLANNED:  # unpatched first; each patch then replaces the one before
        if settings is not None:
            try:
                avggt.patch_model(model, **settings)
            except ValueError:  # a memory mode the family does not have: refused by name elsewhere
                continue
            avggt.patch_model(faked, **settings)
        with torch.no_grad():
            real, _ = count_flops(lambda: model(*model_inputs(family, images[0])))
        planned, _ = forward_cost(faked, fake, images.shape[1], images.shape[-1], images.shape[-2])
        assert planned == real, settings
        assert all(isinstance(p, FakeTensor) for p in faked.parameters())


def test_a_model_whose_init_reads_a_tensor_is_built_without_allocating_it():
    """The VGGT stand-in's ``__init__`` calls ``.item()`` as DINOv2's does (upstream VGGT and
    pi3): FakeTensorMode alone refuses it; build_fake builds it, every weight fake."""
    with pytest.raises(DataDependentOutputException), FakeTensorMode():
        build("vggt", **SMALL)
    fake = FakeTensorMode()
    built = {}

    def make():
        model = build("vggt", drop_path_rate=0.2, **SMALL)
        built.update({name: p.device.type for name, p in model.named_parameters() if p.numel() > 4096})
        return model

    model = build_fake(make, fake)
    assert built and set(built.values()) == {"meta"}  # no weight was allocated while building
    assert model.aggregator.drop_path_rates[-1] == pytest.approx(0.2)
    tensors = [*model.parameters(), *model.buffers()]
    assert tensors and all(isinstance(t, FakeTensor) for t in tensors)
    flops, peak = forward_cost(model, fake, 2, 98, 70)
    assert flops > 0 and peak > 0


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


def test_phase_peaks_keep_each_stretch_of_a_modules_own_code():
    """A module's own code before its first child and after each child returns are separate
    stretches (``segments``); ``phases`` holds each module's largest."""

    class Two(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.scale, self.join = torch.nn.Linear(256, 256, bias=False), torch.nn.Identity()

        def forward(self, x):
            y = x * 2  # 1 KiB
            y = self.scale(y)  # 1 KiB more, in the child's own stretch
            return self.join(torch.cat([y, y]))  # 2 KiB more, after "scale" returned

    model, x = Two().requires_grad_(False), torch.zeros(1, 256)
    with PhasePeaks(model) as meter:
        model(x)
    assert meter.segments == {("", ""): 1024, ("scale", ""): 2048, ("", "scale"): 3072}  # the first y freed by then
    assert meter.phases == {"": 3072, "scale": 2048}


def test_lines_of_each_stretch_of_code_see_a_later_stretch_overtake_an_earlier_one():
    """pi3's first SGA layer in the chunked modes, in small: one module whose own code first
    holds a large fixed transient beside one whole-sequence tensor, then (after a child
    returns) several whole-sequence tensors. At 16 and 24 frames the first stretch holds the
    peak, at 300 the second: a line of the module's peak misses it, the stretches' lines
    (PhasePeaks' segments) do not."""

    class Crossing(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.mid = torch.nn.Identity()

        def forward(self, x):  # x: [S, 64] float32, 256 bytes a frame
            transient = torch.empty(16384)  # 64 KiB, whatever the frame count
            a = x * 2
            del transient
            a = self.mid(a)
            b, c = x * 3, x * 4
            return a + b + c  # 5 x 256 bytes a frame alive at once

    model, found = Crossing(), {}
    for S in (16, 24, 300):
        x = torch.zeros(S, 64)
        with PhasePeaks(model) as meter:
            model(x)
        found[S] = meter
    assert found[300].peak == 5 * 256 * 300
    for parts, right in ((lambda m: m.phases, False), (lambda m: m.segments, True)):
        lines = PeakLines.through(16, parts(found[16]), 24, parts(found[24]))
        assert (lines.peak(300) == found[300].peak) is right, lines.peak(300)


class _Escapes(TorchDispatchMode):
    """Counts ops dispatched while CPU autocast reads enabled: ops CudaAutocast did not see."""

    def __init__(self):
        super().__init__()
        self.escaped = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if torch.is_autocast_enabled("cpu"):
            self.escaped.append(str(func))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_cuda_target_is_traced_under_cuda_autocast_rules(family):
    """CUDA autocast (torch.amp's op lists): linear layers and attention in bf16, layer norm
    in float32 (so q/k-norm outputs are float32), the residual stream float32; VGGT's heads
    run with autocast off upstream, so in float32. CPU autocast keeps q/k norm in bf16."""
    fake = FakeTensorMode()
    model = build_fake(lambda: build(family), fake)
    block = model.aggregator.global_blocks[3] if family == "vggt" else model.decoder[3]
    watched = {"qkv": block.attn.qkv, "q_norm": block.attn.q_norm, "mlp": block.mlp, "block": block}
    if family == "vggt":
        watched["head"] = model.depth_head.projects[0]
    seen = {}

    def record(name):
        def hook(module, args, out):
            seen.setdefault(name, out.dtype)
        return hook

    for name, module in watched.items():
        module.register_forward_hook(record(name))
    rules = {"cuda": CudaAutocast(torch.bfloat16), "cpu": torch.autocast("cpu", dtype=torch.bfloat16)}
    found = {}
    for device, rule in rules.items():
        seen.clear()
        with fake, torch.no_grad(), PositionBound(98), _Escapes() as escapes, rule:
            model(torch.empty(1, 3, 3, *SIZE))
        found[device] = dict(seen)
        assert device == "cpu" or escapes.escaped == []
    bf16, fp32 = torch.bfloat16, torch.float32
    assert found["cuda"] == {"qkv": bf16, "q_norm": fp32, "mlp": bf16, "block": fp32, **({"head": fp32} if family == "vggt" else {})}
    assert found["cpu"]["q_norm"] == bf16
    assert not torch.is_autocast_enabled("cpu") and not torch.is_autocast_enabled("cuda")  # restored


def test_the_planned_dtypes_move_the_peak_by_the_bytes_of_the_float32_qk_norms():
    """One global layer of VGGT at its width: CUDA rules keep the q and k norm outputs in
    float32, CPU rules in bf16: the peak of the attention differs by 2 (q, k) x T x C x 2
    bytes, computed here from the shapes."""
    fake = FakeTensorMode()
    C, T = 256, 4 * 1041
    with fake:
        block = avggt.testing.vggt.Block(C, 4)
        block.requires_grad_(False)
        x, pos = torch.empty(1, T, C), torch.zeros(1, T, 2, dtype=torch.long)
    peaks = {}
    for device, rule in {"cuda": CudaAutocast(torch.bfloat16), "cpu": torch.autocast("cpu", dtype=torch.bfloat16)}.items():
        with fake, torch.no_grad(), PositionBound(64), rule, PeakMemory() as memory:
            block.attn(block.norm1(x), pos=pos)
        peaks[device] = memory.peak
    assert peaks["cuda"] - peaks["cpu"] == pytest.approx(2 * T * C * 2, rel=0.05)


MEASURE = textwrap.dedent("""
    import json, sys, torch, avggt
    from avggt.bench import peak_rss_bytes
    from avggt.testing import build
    family, frames, sigma, memory, side = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
    model = build(family, embed_dim=128, num_heads=4, **({"head_depth": 1} if family == "pi3" else {})).requires_grad_(False)
    avggt.patch_model(model, **(dict(sigma=sigma) if sigma else dict(sigma=1, t_early=0)), memory=memory)
    with torch.no_grad():
        model(torch.rand(1, frames, 3, side, side))  # warm-up at the measured size: kernels, allocator pools, MKL's buffers
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")  # the peak RSS back to the RSS now
        before = peak_rss_bytes()
        out = model(torch.rand(1, frames, 3, side, side))
        after = peak_rss_bytes()
    print(json.dumps(after - before))
""")
MODES = [("vggt", 0, "all"), ("vggt", 4, "heads"), ("vggt", 4, "chunked"), ("vggt", 0, "offload"), ("vggt", 4, "bf16"),
         ("pi3", 4, "heads"), ("pi3", 0, "chunked"), ("pi3", 4, "bf16"), ("vggt_omega", 4, "chunked"), ("da3", 0, "chunked")]
SIDE = {"vggt_omega": 160}  # a multiple of its patch, 16; 168 for the others (patch 14)


@pytest.mark.slow
@pytest.mark.parametrize("family,sigma,memory", MODES)
def test_planned_memory_of_each_mode_predicts_a_real_cpu_forward(family, sigma, memory):
    """Measured: the growth of the peak RSS of a fresh process during one forward, input
    images included (after a warm-up forward, so weights and libraries are counted before),
    with glibc's mmap threshold fixed at 64 KiB so that freed blocks go back to the system
    and the RSS follows the memory in use, every allocated block filled at once
    (``MALLOC_PERTURB_``): a CUDA allocator holds a whole block whether or not it is
    written, and outputs preallocated whole and filled a chunk at a time are otherwise
    only partly resident at the peak. The warm-up runs at the measured size and the peak is
    then reset to the RSS (``/proc/self/clear_refs``), so what stays from it is not
    counted: on an AVX-512 machine MKL keeps a packing buffer of about half a matrix
    product's output for each shape it has seen (measured: 4.6 MB beside a 9.8 MB product;
    with a two-frame warm-up VGGT read 15% over its plan), which no GPU run holds."""
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_PERTURB_": "1"}
    side = SIDE.get(family, 168)
    done = subprocess.run([sys.executable, "-c", MEASURE, family, "32", str(sigma), memory, str(side)],
                          capture_output=True, text=True, timeout=300, check=True, env=env)
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    fake = FakeTensorMode()
    model = build_fake(lambda: build(family, embed_dim=128, num_heads=4, **({"head_depth": 1} if family == "pi3" else {})), fake)
    avggt.patch_model(model, **(dict(sigma=sigma) if sigma else dict(sigma=1, t_early=0)), memory=memory)
    _, predicted = forward_cost(model, fake, 32, side, side, device="cpu")
    assert measured > 50e6
    assert abs(predicted - measured) / measured < 0.10, (predicted, measured)


def _slope(model, fake, memory, frames=(4, 8), sigma=None):
    avggt.patch_model(model, **(dict(sigma=1, t_early=0) if sigma is None else dict(sigma=sigma)), memory=memory)
    a, b = (forward_cost(model, fake, S, 98, 70, "bf16")[1] for S in frames)
    return (b - a) / (frames[1] - frames[0])


@pytest.mark.slow
def test_keeping_every_trunk_output_costs_the_bytes_of_the_unread_layers():
    """VGGT's heads read 4 of its 24 aggregator outputs (4, 11, 17, 23), each ``[S, P, 2C]``
    in float32 under CUDA autocast: "all" holds 20 more a frame than "heads" at the heads,
    for the original and for AVGGT alike (its attention changes the held bytes by nothing)."""
    fake = FakeTensorMode()
    model = build_fake(lambda: build("vggt", embed_dim=64, num_heads=2), fake)
    P, C = 5 + (70 // 14) * (98 // 14), 64
    unread = 20 * P * 2 * C * 4
    for sigma in (None, 4):
        assert _slope(model, fake, "all", sigma=sigma) - _slope(model, fake, "heads", sigma=sigma) == pytest.approx(unread, rel=0.02)


@pytest.mark.slow
def test_storing_modes_take_what_the_heads_read_off_the_device_or_halve_it():
    """On the CUDA target "offload" keeps VGGT's 4 head-read outputs (``[S, P, 2C]``, float32)
    in host memory and "bf16" stores them in 2 bytes: a frame holds 4 x P x 2C x 4, resp.
    x 2, bytes less than under "chunked", which computes in the same pieces."""
    fake = FakeTensorMode()
    model = build_fake(lambda: build("vggt", embed_dim=64, num_heads=2), fake)
    P, C = 5 + (70 // 14) * (98 // 14), 64
    chunked = _slope(model, fake, "chunked", frames=(16, 48))
    assert chunked - _slope(model, fake, "offload", frames=(16, 48)) == pytest.approx(4 * P * 2 * C * 4, rel=0.03)
    assert chunked - _slope(model, fake, "bf16", frames=(16, 48)) == pytest.approx(4 * P * 2 * C * 2, rel=0.03)


@pytest.mark.slow
def test_plan_rows_share_the_memory_mode_and_the_original_row_is_the_original_model():
    rows = plan("pi3", frames=[2, 6], sigmas=[4], mem_gb=8.0, gpu="a100", memory="heads")
    assert [(r["setting"], r["frames"], r["memory"]) for r in rows] == [
        ("original", 2, "heads"), ("original", 6, "heads"), ("AVGGT(4)", 2, "heads"), ("AVGGT(4)", 6, "heads")]
    assert rows[0]["source"].startswith("avggt's stand-in pi3 at the released model's size")
    # the original row's FLOPs and peak are those of the unpatched model (same maths, same memory)
    fake = FakeTensorMode()
    model, _ = planned_model("pi3", fake)
    weights = sum(p.numel() * p.element_size() for p in (*model.parameters(), *model.buffers())) / 1e9
    flops, peak = forward_cost(model, fake, 6, 518, 392, "bf16")
    assert rows[1]["TFLOPs"] * 1e12 == pytest.approx(flops, rel=1e-12)
    assert rows[1]["seconds"] == pytest.approx(flops / (312e12 * avggt.planning.EFFICIENCY), rel=1e-9)  # the A100's bf16 peak
    assert rows[1]["memory GB"] == pytest.approx(weights + avggt.planning.CUDA_OVERHEAD_GB + peak / 1e9, rel=1e-3)
    # the largest count that fits, checked against the planned memory of 3% more frames
    largest = rows[0]["max frames"]
    assert largest >= 6
    need = lambda S: weights + avggt.planning.CUDA_OVERHEAD_GB + forward_cost(model, fake, S, 518, 392, "bf16")[1] / 1e9  # noqa: E731
    assert need(largest) <= 8.0 < need(int(largest * 1.03) + 1)


FAST_VS_FULL = [  # family, memory mode, frame counts, whether the largest count that fits is searched by tracing too
    ("vggt", "heads", [36, 300], True), ("vggt", "all", [36], False), ("vggt", "chunked", [36], True),
    ("vggt", "offload", [36], False), ("vggt", "bf16", [36], False), ("pi3", "heads", [36, 300], True), ("pi3", "chunked", [36], True),
]


@pytest.mark.slow
@pytest.mark.parametrize("family,memory,frames,search", FAST_VS_FULL)
def test_a_plan_read_off_small_traces_equals_tracing_every_count(family, memory, frames, search):
    """``plan`` traces 9, 16 and 24 frames a setting (518 x 392) and reads larger counts off
    the FLOP polynomial and the peak lines of each stretch of code. 36 frames are no whole
    number of 8-frame chunks nor of 8192-token ones; 300 are hundreds of them. Against a
    trace of every count (today's planner): the FLOPs are equal, the activation memory within
    1% and, on a card 5% larger than 36 frames of AVGGT(4) need, the largest count that fits
    (today found by tracing each count its search tries) within the search's own step (1%,
    at least a frame)."""
    fake = FakeTensorMode()
    model, _ = planned_model(family, fake)
    fixed = sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers())) / 1e9 + avggt.planning.CUDA_OVERHEAD_GB
    full = {}
    for setting, patch in (("original", dict(sigma=1, t_early=0)), ("AVGGT(4)", dict(sigma=4))):
        avggt.patch_model(model, **patch, memory=memory)
        full[setting] = {S: forward_cost(model, fake, S, 518, 392, "bf16") for S in frames}
    card = 1.05 * (fixed + full["AVGGT(4)"][36][1] / 1e9)
    rows = plan(family, frames=frames, sigmas=[4], memory=memory, mem_gb=card)
    for row in rows:
        flops, peak = full[row["setting"]][row["frames"]]
        assert row["FLOPs"] == flops, row
        assert row["memory GB"] - fixed == pytest.approx(peak / 1e9, rel=0.01), row  # the activations' alone
    if search:  # the model is still patched with AVGGT(4)
        traced = lambda S: fixed + forward_cost(model, fake, S, 518, 392, "bf16", flops=False)[1] / 1e9  # noqa: E731
        largest = _largest_fitting(traced, {36: fixed + full["AVGGT(4)"][36][1] / 1e9}, card)
        step = max(1, largest // 100)
        assert rows[-1]["setting"] == "AVGGT(4)" and abs(rows[-1]["max frames"] - largest) <= step, (rows[-1], largest)


@pytest.mark.slow
def test_frames_that_fit_agree_with_the_plan_and_avggt_holds_less_a_frame_offloaded():
    """``frames_that_fit`` (the docs' tables: lines through 32 and 96 frames) and ``plan``
    (three small traces, then its search) find the same largest count for pi3 ``"offload"``
    on 80 GB, within the search's 1% step. AVGGT(4) plans under 0.95 of the original's MB a
    frame there: a subsampled layer holds its kept keys and values once (a quarter of the
    tokens) where a dense one holds all of them; a second copy of the kept set (the mean key
    joined to it) put it 1.4% above the original's."""
    rows = plan("pi3", frames=[300], sigmas=[4], memory="offload", mem_gb=80)
    slopes = {}
    for row, sigma in zip(rows, (None, 4)):
        fits, slopes[sigma], _ = frames_that_fit("pi3", (80.0,), sigma, "offload")
        assert abs(fits[80.0] - row["max frames"]) <= max(1, row["max frames"] // 100), (row, fits)
    assert slopes[4] < 0.95 * slopes[None], slopes


@pytest.mark.slow
def test_planned_flops_of_global_attention_are_the_cost_models():
    """DESIGN section 4, counted by hand: a dense global layer's attention costs ``4 T^2 C``
    FLOPs (``T = S * P`` tokens), the same layer as frame attention ``4 S P^2 C``; so the
    original VGGT-1B (24 global layers) at 100 frames of 518 x 392 plans exactly
    ``24 * 4 C (T^2 - S P^2)`` more than with every global layer converted."""
    fake = FakeTensorMode()
    model, _ = planned_model("vggt", fake)
    S, P, C = 100, 5 + 37 * 28, 1024
    found = {}
    for name, settings in (("original", dict(sigma=1, t_early=0)), ("converted", dict(sigma=1, t_early=24))):
        avggt.patch_model(model, memory="heads", **settings)
        found[name], _ = forward_cost(model, fake, S, 518, 392, "bf16")
    assert found["original"] - found["converted"] == 24 * 4 * C * ((S * P) ** 2 - S * P**2)


def test_planned_time_of_avggt9_at_800_frames_is_the_papers_measurement():
    """The paper measured the original VGGT at 800 frames of 518 x 392 in 397 s on an A100
    (bf16), from which :data:`avggt.planning.EFFICIENCY` is derived, and AVGGT(9) in 50 s:
    the plan's time for AVGGT(9) (its FLOPs at that efficiency, as ``plan``'s "seconds"
    column) is within 25% of it. The fake forward alone: ``plan`` would also search the
    largest count that fits. "chunked" in one chunk of every token and frame runs the DPT
    heads on all frames at once, where "heads" runs upstream's 8 at a time: 100 chunks to trace."""
    fake = FakeTensorMode()
    model, _ = planned_model("vggt", fake)
    per_second = avggt.planning.GPUS["a100"].tflops["bf16"] * 1e12 * avggt.planning.EFFICIENCY
    avggt.patch_model(model, memory="chunked", chunk_frames=800, chunk_tokens=10**9, sigma=9)
    flops, _ = forward_cost(model, fake, 800, 518, 392, "bf16")
    assert flops / per_second == pytest.approx(50, rel=0.25)


def test_the_flop_polynomial_is_exact_and_the_peak_is_the_largest_line():
    flops = lambda S: 4 * 1024 * (1041 * S) ** 2 + 24 * 1041 * S * 1024**2 + 7  # noqa: E731  integers past 2**53
    polynomial = exact_polynomial({S: flops(S) for S in (9, 16, 24)})
    assert all(polynomial(S) == flops(S) for S in (1, 300, 2000, 10**6))
    lines = PeakLines.through(16, {"trunk": 100, "heads": 500, "once": 7}, 24, {"trunk": 260, "heads": 580})
    assert set(lines.start) == {"trunk", "heads"}  # a part seen at one count only has no line
    assert lines.peak(16) == 500 and lines.peak(56) == 900 and lines.peak(100) == 100 + 20 * 84  # the heads', then the trunk's
    assert lines.reach(900) == 56 and lines.reach(899) == 55 and lines.reach(10) == 0 and lines.bytes_per_frame == 20


def test_plans_trace_counts_past_every_chunk_and_whole_chunks_for_the_peak_lines():
    """The FLOPs' third count runs more than one chunk of each part that chunks frames
    (upstream's frame chunk, avggt's ``chunk_frames``) or tokens (``chunk_tokens``); the peak
    lines' two counts run at least two whole chunks of each (the frame chunks' least common
    multiple), the second one chunk more."""
    config = AVGGTConfig()
    assert sample_counts("vggt", config, 518, 392) == (9, 16, 24)  # 8-frame DPT chunks; 8192 tokens of 37 x 28 patches
    assert sample_counts("pi3", config, 518, 392) == (9, 16, 24)  # upstream runs every frame at once, avggt 8 at a time
    assert sample_counts("pi3x", config, 518, 392) == (65, 128, 192)  # its conv heads: 64 frames at a time
    assert sample_counts("vggt", config.replace(chunk_frames=6), 518, 392) == (9, 48, 72)
    assert sample_counts("vggt", config, 98, 70) == (235, 472, 480)  # 35 patches a frame: over 8192 tokens from 235 frames
    assert sample_counts("pi3", config.replace(chunk_frames=1, chunk_tokens=512), 518, 392) == (2, 3, 4)  # all distinct


@pytest.mark.parametrize("kwargs,message", [
    (dict(model="dust3r"), "model must be one of vggt, pi3, pi3x, vggt_omega, da3, mapanything"),
    (dict(size="518x390"), "size must be WIDTHxHEIGHT with both sides positive multiples of 14"),
    (dict(model="vggt_omega", size="518x392"), "multiples of 16 .* such as 512x384"),
    (dict(size="big"), "size must be WIDTHxHEIGHT such as 518x392"),
    (dict(frames=[0, 10]), "frames must be positive integers"),
    (dict(sigmas=[0]), "sigma must be a positive int"),
    (dict(gpu="tpu"), "gpu must be one of h100, h200, a100"),
    (dict(tflops=-1.0), "tflops must be a positive number"),
    (dict(dtype="int8"), "dtype must be one of"),
    (dict(memory="tiny"), "memory must be one of 'all' .exact., 'heads'"),
])
def test_bad_plan_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        plan(**kwargs)


@pytest.mark.slow
def test_plan_command_prints_the_tables(capsys):
    assert main(["plan", "--model", "vggt", "--frames", "2", "--sigmas", "9", "--mem-gb", "6.5"]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]  # which mode it planned, and the memory it planned for
    assert "memory mode heads (exact)" in first and "with 6.5 GB and 989 TFLOPs in bf16 (given)" in first
    assert "avggt's stand-in vggt at the released model's size" in out and "TMACs" in out
    assert "AVGGT(9)" in out and "largest frame count that fits" in out
    assert main(["plan", "--size", "500x392"]) == 2
    assert "size must be WIDTHxHEIGHT" in capsys.readouterr().err


def test_the_pi3_stand_ins_heads_run_in_upstreams_dtypes_under_cuda_autocast():
    """What pi3's ``"heads"`` plan holds is set by its heads' dtypes, so the stand-in keeps
    upstream's: its head decoders have no layer scale (a float32 gain would turn their
    residual stream float32 under bf16 autocast) and no q / k norms; every decoder runs before
    any head, and the heads run with CUDA autocast off (float32)."""
    model = build("pi3", embed_dim=64, num_heads=4, dec_depth=4, head_depth=2).requires_grad_(False)
    seen, order = {}, []

    def record(name: str):
        def hook(module, args, out) -> None:
            seen[name] = out.dtype
            order.append(name)
        return hook

    for name in ("point_decoder.blocks.1", "camera_decoder.blocks.1", "point_decoder", "camera_decoder", "point_head.proj",
                 "conf_head.proj", "camera_head.fc"):
        model.get_submodule(name).register_forward_hook(record(name))
    with torch.no_grad(), CudaAutocast(torch.bfloat16):
        model(random_images(1, 2, 28, 42))
    assert not any(isinstance(m, avggt.testing.layers.LayerScale) for m in model.point_decoder.modules())
    assert seen["point_decoder.blocks.1"] == seen["camera_decoder.blocks.1"] == seen["point_decoder"] == torch.bfloat16, seen
    assert seen["point_head.proj"] == seen["conf_head.proj"] == seen["camera_head.fc"] == torch.float32, seen
    assert order.index("camera_decoder") < order.index("point_head.proj"), order


@pytest.mark.slow
def test_the_stand_in_pi3_plans_upstreams_memory_a_frame_in_heads():
    """docs/memory.md's table, planned on upstream's class (yyfz/Pi3 on PYTHONPATH): pi3
    ``"heads"``, original, 43.3 MB a frame and 1,737 frames on 80 GB. The stand-in at the
    released size plans the same, within 0.5%."""
    fits, per_frame, source = frames_that_fit("pi3", (80.0,), None, "heads")
    assert per_frame == pytest.approx(43.3, rel=0.005) and fits[80.0] == pytest.approx(1737, rel=0.005), (fits, per_frame, source)


def test_pi3s_chunked_modes_hold_the_residual_stream_once_and_its_heads_a_chunk_at_a_time():
    """What pi3 holds a frame while each part runs (bf16 under CUDA rules, fake tensors at
    the released width): a middle global block the residual stream (written over, not
    copied, and the encoder output freed once the trunk has read it), q and v, and the kept
    keys / values (the keys of every token are never held: a stream); the last block the
    two kept halves instead of the stream ("offload": the stream, the halves on the host);
    outside the blocks either the encoder output and the tokens upstream's decode builds
    from it, or after the trunk the head input and the outputs, the decoders and heads
    running a frame at a time. The images stay on the host, each chunk moved to the device
    as the encoder reads it. Each term is a fifth or more of its total, so one term too
    many (the images on the device, say) fails; 3% covers the positions and the fixed chunks."""
    fake = FakeTensorMode()
    C, H, W = 1024, 392, 518
    model = build_fake(lambda: build("pi3", embed_dim=C, num_heads=16, dec_depth=6, head_depth=1), fake)
    P = 5 + (H // 14) * (W // 14)
    kept = 5 + -(-(H // 14) // 2) * -(-(W // 14) // 2)  # a frame after the first, sigma 4: strides 2 x 2
    stream, outputs = P * C * 4, H * W * (3 + 3 + 1) * 4
    qkv = 2 * P * C * 2 + 2 * kept * C * 2  # q, v, kept k / v in bf16
    bounds = {
        "chunked": {"decoder.3": stream + qkv, "decoder.5": 2 * stream + qkv, "": 2 * stream + outputs},
        "offload": {"decoder.3": stream + qkv, "decoder.5": stream + qkv, "": max(2 * stream, outputs)},
    }
    for memory, bound in bounds.items():
        avggt.patch_model(model, sigma=4, t_early=1, memory=memory, chunk_frames=1, chunk_tokens=2048)
        found = [{}, {}]
        for S, phases in zip((4, 8), found):
            forward_cost(model, fake, S, W, H, "bf16", flops=False, phases=phases)
        for phase, most in bound.items():
            slope = (found[1][phase] - found[0][phase]) / 4
            assert slope <= most * 1.03 and (phase == "" or slope > most * 0.97), (memory, phase, slope / 1e6, most / 1e6)
