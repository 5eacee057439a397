"""Frame-parallel inference: the decomposition of one SGA layer into shards (in one
process), real gloo process groups of 2 and 3 on the stand-ins, the CLI under torchrun,
and a failing rank."""

import datetime
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

import avggt
from avggt import select_tokens, sigma_to_strides, subsampled_attention
from avggt.distributed import shard_sizes
from avggt.kernels import join_key_sets
from avggt.kernels.terms import local_keys
from avggt.selection import Layout
from avggt.memory.storage import HostStore, default_store, using_store
from avggt.modes import MEMORY_MODES
from avggt.patch import takes_host_images
from avggt.testing import build, make_sensitive, random_images
from avggt.testing.collectives import MirrorWorld
from fake_cuda import FakeStreams, host, in_host_memory

ROOT = Path(__file__).resolve().parents[1]
DEADLINE = 240  # seconds for one multi-process test, start-up included
TOL = 1e-5  # float32 against one process: the terms it must not lose move the tokens by >= 1e-3


def test_shard_sizes_give_the_remainder_to_the_lowest_ranks():
    assert shard_sizes(5, 2) == [3, 2] and shard_sizes(7, 3) == [3, 2, 2] and shard_sizes(2, 3) == [1, 1, 0]


@pytest.mark.parametrize("backend", ["reference", "sdpa"])
@pytest.mark.parametrize("sigma", [2, 4, 9])
@pytest.mark.parametrize("sizes,whole", [([3, 2], (0,)), ([1, 1, 3], (0,)), ([2, 1, 2], ()), ([1, 4], ())])
def test_one_layer_decomposes_into_shards(backend, sigma, sizes, whole):
    """Each shard's queries against the joined key set of all shards (kept keys side by
    side, dropped sums and counts added: what the collectives do) give the unsharded layer."""
    grid, specials, frames = (5, 7), 5, sum(sizes)
    strides = sigma_to_strides(sigma)
    full = Layout(batch=2, frames=frames, grid=grid, specials=specials)
    gen = torch.Generator().manual_seed(sigma)
    q, k, v = (torch.randn(2, 2, full.num_tokens, 8, generator=gen, dtype=torch.float64) for _ in range(3))
    P = full.tokens_per_frame
    for flags in (dict(mean_weight="count"), dict(mean_weight="single"), dict(diagonal=False), dict(mean=False)):
        whole_sel = select_tokens(full, strides, whole)
        want = subsampled_attention(q, k, v, whole_sel.kept, whole_sel.dropped, backend=backend, **flags)
        shards, offset = [], 0
        for n in sizes:
            layout = Layout(batch=2, frames=n, grid=grid, specials=specials, frame_offset=offset)
            rows = slice(offset * P, (offset + n) * P)
            shards.append((select_tokens(layout, strides, whole), q[:, :, rows], k[:, :, rows], v[:, :, rows]))
            offset += n
        joined = join_key_sets([local_keys(k_, v_, s.kept, s.dropped, sums=flags.get("mean", True)) for s, _, k_, v_ in shards])
        got = torch.cat([
            subsampled_attention(q_, k_, v_, s.kept, s.dropped, backend=backend, combine=lambda _: joined, **flags)
            for s, q_, k_, v_ in shards
        ], dim=2)
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)


# ---- refusals, in a group of one process (they come before any work, on every process alike) ----

@pytest.fixture()
def group_of_one(tmp_path):
    torch.distributed.init_process_group("gloo", init_method=f"file://{tmp_path}/init", rank=0, world_size=1)
    yield
    torch.distributed.destroy_process_group()


def nested_da3():
    from avggt.testing.da3 import NestedDepthAnything3Net

    torch.manual_seed(0)
    return NestedDepthAnything3Net().eval()


def pi3x_with_metric_decoder():
    model = build("pi3x")
    model.metric_decoder = torch.nn.Linear(2, 2)  # upstream Pi3X's one metric token attending to every view's tokens
    return model


# (model, call keywords, what the message says)
CROSS_VIEW = {
    "da3 nested": (nested_da3, dict(ref_view_strategy="first"),
                   "da3 models cannot run frame-parallel: NestedDepthAnything3Net (the nested any-view + metric model) fits one metric scale"),
    "da3 sky": (lambda: build("da3", use_sky_head=True), dict(ref_view_strategy="first"),
                "its head predicts sky, and upstream's _process_mono_sky_estimation sets sky depth to the 0.99 quantile"),
    "da3 gaussians": (lambda: build("da3"), dict(ref_view_strategy="first", infer_gs=True),
                      "da3 models cannot run frame-parallel with infer_gs (given bool); run without it, or in one process"),
    "vggt_omega alignment": (lambda: build("vggt_omega", enable_alignment=True), {},
                             "vggt_omega models cannot run frame-parallel: its text-alignment head (enable_alignment=True) attends across"),
    "pi3x metric": (pi3x_with_metric_decoder, {}, "pi3x models cannot run frame-parallel: Pi3X's metric decoder reads the tokens of every view"),
}


@pytest.mark.parametrize("case", CROSS_VIEW)
def test_cross_view_steps_outside_the_trunk_are_refused_by_name_before_any_work(group_of_one, case):
    make, kwargs, message = CROSS_VIEW[case]
    model = make()
    called = []
    model.register_forward_pre_hook(lambda m, args: called.append(True))
    images = images_for(case.split()[0], 4)
    with pytest.raises(ValueError, match=re.escape(message)):
        avggt.distributed.run(model, images, **kwargs)
    assert not called and not avggt.is_patched(model)


def test_the_refused_steps_differ_between_shards_and_one_process():
    """Why they are refused: on frames [0, 1] and [2, 3] apart, the sky depth and the nested
    model's metric scale differ from those of the 4 frames together."""
    images = images_for("da3", 4)
    with torch.no_grad():
        for model in (nested_da3(), make_sensitive(build("da3", use_sky_head=True))):
            whole = model(images, ref_view_strategy="first")["depth"]
            apart = torch.cat([model(images[:, s], ref_view_strategy="first")["depth"] for s in (slice(0, 2), slice(2, 4))], 1)
            assert ((apart - whole).norm() / whole.norm()).item() > 100 * TOL


# ---- real process groups ------------------------------------------------------------------

FAMILIES = ["vggt", "pi3", "pi3x", "vggt_omega", "da3"]
SETTINGS = [None, dict(sigma=4, mean_weight="count", selection="random"),
            dict(sigma=9, flip_first=True, early="mean", t_early=3, selection="cell_mean")]
NORM = dict(sigma=9, selection="norm_high")  # chosen by key norms: run in float64, where no near-tie can flip
FRAMES = 5
SIZES = {"vggt_omega": (64, 96)}  # VGGT-Omega's patches are 16 pixels; the others' 14
CALL = {"da3": dict(ref_view_strategy="first")}  # DA3's reference view must be the first one across shards
# The families whose refused steps (CROSS_VIEW) are left out: what the frame-parallel mode still runs
KEPT = {"da3": dict(ref_view_strategy="first", infer_gs=False), "vggt_omega": {}}


def images_for(family, frames=FRAMES):
    return random_images(1, frames, *SIZES.get(family, (70, 98)))


def model_for(family, settings):
    torch.manual_seed(0)
    model = make_sensitive(build(family)).requires_grad_(False)
    if settings is not None:
        settings = dict(settings)
        if settings.pop("flip_first", False):
            settings["keep_first_frame"] = family in ("pi3", "pi3x")
        avggt.patch_model(model, keep_intermediates="heads" if family == "vggt" else "all", **settings)
    return model


def chunked_model(family, memory):
    """A stand-in (pi3 with its head decoders, so its chunked forward runs) with settings 1 in ``memory``."""
    torch.manual_seed(0)
    model = make_sensitive(build(family, **({"head_depth": 1} if family == "pi3" else {}))).requires_grad_(False)
    return avggt.patch_model(model, memory=memory, chunk_tokens=64, chunk_frames=2, **SETTINGS[1])


def flat(outputs):
    """The output tensors of a model, by name (VGGT's pose_enc_list flattened)."""
    found = {}
    for key, value in outputs.items():
        for i, t in enumerate(value if isinstance(value, list) else [value]):
            found[f"{key}.{i}"] = t.detach().double()
    return found


def worker(rank, world, init, out_dir, shard_plan):
    """One process: every family and setting on the same 5 frames; rank 0 saves what it got."""
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=world,
                                         timeout=datetime.timedelta(seconds=60))
    try:
        results = {}
        for family in FAMILIES:
            for i, settings in enumerate(SETTINGS):
                model = model_for(family, settings)
                stats = avggt.distributed.CommStats()
                with torch.no_grad():
                    out = avggt.distributed.run(model, images_for(family), stats=stats, **CALL.get(family, {}))
                if rank == 0:
                    results[family, i] = (flat(out), stats.total("kept keys and values"))
                else:
                    assert out is None
                assert avggt.is_patched(model) == (settings is not None)
        for family in ("vggt", "pi3"):  # a shard's trunk and heads in pieces
            with torch.no_grad():
                out = avggt.distributed.run(chunked_model(family, "chunked"), images_for(family))
            if rank == 0:
                results["chunked", family] = flat(out)
        with torch.no_grad():
            out = avggt.distributed.run(model_for("pi3", NORM).double(), images_for("pi3").double())
        if rank == 0:
            results["norm_high"] = flat(out)
        if shard_plan is not None:  # each rank passes only its own frames, in rank order
            start = sum(shard_plan[:rank])
            with torch.no_grad():
                out = avggt.distributed.run(model_for("vggt", SETTINGS[1]), images_for("vggt")[:, start:start + shard_plan[rank]],
                                            sharded=True, gather="all")
            results["sharded", rank] = flat(out)
        for family, kwargs in KEPT.items():
            with torch.no_grad():
                out = avggt.distributed.run(model_for(family, SETTINGS[1]), images_for(family, 4), **kwargs)
            if rank == 0:
                results["kept", family] = flat(out)
        results["nested"] = nested_call(lambda model, images: avggt.distributed.run(model, images))
        aggregator_only = model_for("vggt", None)
        avggt.patch_model(aggregator_only.aggregator)
        for name, call in [("too few frames", lambda: avggt.distributed.run(model_for("pi3", SETTINGS[1]), images_for("pi3", world - 1))),
                           ("aggregator only", lambda: avggt.distributed.run(aggregator_only, images_for("vggt"))),
                           ("da3 reference", lambda: avggt.distributed.run(model_for("da3", SETTINGS[1]), images_for("da3"))),
                           ("mapanything", lambda: avggt.distributed.run(model_for("mapanything", SETTINGS[1]), images_for("da3")))]:
            try:
                call()
            except Exception as err:  # noqa: BLE001 - its type is what is checked
                results[name] = (type(err).__name__, "\n".join([str(err), *getattr(err, "__notes__", [])]))
        if rank == 0 or shard_plan is not None:
            torch.save(results, Path(out_dir) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def nested_call(run):
    """A patched VGGT run (by ``run``) while a hook on its patch_embed calls another patched
    VGGT on a frame of its own: the outer model's outputs and the inner one's, or the error."""
    outer, inner = model_for("vggt", SETTINGS[1]), model_for("vggt", SETTINGS[2])
    inner_images = images_for("vggt", 1)
    seen = []
    outer.aggregator.patch_embed.register_forward_pre_hook(lambda m, args: seen.append(flat(inner(inner_images))))
    try:
        with torch.no_grad():
            out = run(outer, images_for("vggt"))
    except (ValueError, RuntimeError) as err:
        return str(err)
    return None if out is None else flat(out), seen[0]


def spawn(world, tmp_path, shard_plan=None):
    context = mp.start_processes(worker, args=(world, f"file://{tmp_path}/init", str(tmp_path), shard_plan),
                                 nprocs=world, join=False, start_method="spawn")
    deadline = time.monotonic() + DEADLINE
    while not context.join(timeout=5):  # raises with the child's traceback if one fails
        if time.monotonic() > deadline:
            for p in context.processes:
                p.kill()
            pytest.fail(f"{world} processes did not finish within {DEADLINE} s")
    return {p.stem: torch.load(p, weights_only=False) for p in tmp_path.glob("rank*.pt")}


def one_process():
    with torch.no_grad():
        return {(f, i): flat(model_for(f, s)(images_for(f), **CALL.get(f, {}))) for f in FAMILIES for i, s in enumerate(SETTINGS)}


def assert_same(got, want, what):
    assert got.keys() == want.keys(), what
    for name in want:
        err = ((got[name] - want[name]).norm() / want[name].norm()).item()
        assert err < TOL, (what, name, err)


@pytest.fixture(scope="module")
def single():
    return one_process()


def test_the_tolerance_catches_a_shard_that_forgets_a_term(single):
    """Settings 1 without the mean column, or with the first-frame rule flipped, move some
    output by far more than TOL: a shard that lost either could not pass the tests below."""
    for family in FAMILIES:
        for change in (dict(mean=False), dict(keep_first_frame=family in ("pi3", "pi3x"))):
            with torch.no_grad():
                wrong = flat(model_for(family, {**SETTINGS[1], **change})(images_for(family), **CALL.get(family, {})))
            worst = max(((wrong[n] - w).norm() / w.norm()).item() for n, w in single[family, 1].items())
            assert worst > 100 * TOL, (family, change, worst)


def kept_bytes(layers, frames, tokens_per_frame, heads=2, head_dim=16, dtype_bytes=4):
    """Bytes of the keys and values of ``frames`` frames received at ``layers`` layers by the
    VGGT stand-in (width 32, 2 heads) in float32, counted from the model's shapes."""
    return layers * 2 * heads * frames * tokens_per_frame * head_dim * dtype_bytes


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path, single):
    saved = spawn(2, tmp_path)["rank0"]
    for key, want in single.items():
        assert_same(saved[key][0], want, (key, "2 ranks, shards [3, 2]"))
    # rank 0 receives rank 1's kept keys and values (frames 3 and 4) at every layer that gathers them
    assert saved["vggt", 0][1] == kept_bytes(layers=24, frames=2, tokens_per_frame=5 + 5 * 7)  # dense: every token
    assert saved["vggt", 1][1] == kept_bytes(layers=24 - 9, frames=2, tokens_per_frame=5 + 3 * 4)  # SGA after t_early 9
    for family in ("vggt", "pi3"):
        with torch.no_grad():
            whole = flat(chunked_model(family, "all")(images_for(family)))
        assert_same(saved["chunked", family], whole, (family, "memory='chunked', 2 ranks"))
    with torch.no_grad():
        norm = flat(model_for("pi3", NORM).double()(images_for("pi3").double()))
    assert max(((saved["norm_high"][n] - w).norm() / w.norm()).item() for n, w in norm.items()) < 1e-12
    # refusals reach the caller as the errors they are, with the rank in a note
    assert saved["too few frames"][0] == "ValueError" and "2 processes but 1 frames" in saved["too few frames"][1]
    kind, message = saved["da3 reference"]
    assert kind == "ValueError" and "ref_view_strategy='saddle_balanced'" in message and "on rank 0 of 2" in message
    assert saved["mapanything"][0] == "ValueError" and "mapanything models cannot run frame-parallel" in saved["mapanything"][1]
    assert saved["aggregator only"][0] == "ValueError" and "patched through one of its parts" in saved["aggregator only"][1]
    # the families without their refused steps run frame-parallel as in one process
    for family, kwargs in KEPT.items():
        with torch.no_grad():
            whole = flat(model_for(family, SETTINGS[1])(images_for(family, 4), **kwargs))
        assert_same(saved["kept", family], whole, (family, kwargs, "2 ranks"))
    # a patched model run inside the frame-parallel one's forward runs as alone, not as a shard
    assert not isinstance(saved["nested"], str), saved["nested"]
    want_outer, want_inner = nested_call(lambda model, images: model(images))
    assert_same(saved["nested"][0], want_outer, "outer model, 2 ranks")
    assert_same(saved["nested"][1], want_inner, "inner model, 2 ranks")


@pytest.mark.slow
def test_three_processes_and_uneven_own_shards_equal_one(tmp_path, single):
    saved = spawn(3, tmp_path, shard_plan=[1, 1, 3])
    for key, want in single.items():
        assert_same(saved["rank0"][key][0], want, (key, "3 ranks, shards [2, 2, 1]"))
    for rank in range(3):
        assert_same(saved[f"rank{rank}"]["sharded", rank], single["vggt", 1], ("own shards [1, 1, 3]", rank))
    assert "3 processes but 2 frames" in saved["rank0"]["too few frames"][1]


FAILING = textwrap.dedent("""
    import datetime, sys, torch, avggt
    from avggt.testing import build, random_images
    rank, init = int(sys.argv[1]), sys.argv[2]
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=2,
                                         timeout=datetime.timedelta(seconds=20))
    model = avggt.patch_model(build("pi3"))
    if rank == 1:
        def fail(module, args):
            raise FloatingPointError("a broken layer on this process")
        model.decoder[7].register_forward_pre_hook(fail)
    avggt.distributed.run(model, random_images(1, 4, 70, 98))
""")


@pytest.mark.slow
def test_a_failing_rank_makes_every_process_fail_in_time(tmp_path):
    init = f"file://{tmp_path}/init"
    start = time.monotonic()
    procs = [subprocess.Popen([sys.executable, "-c", FAILING, str(r), init], stderr=subprocess.PIPE, text=True) for r in range(2)]
    errors = []
    for p in procs:
        try:
            errors.append(p.communicate(timeout=DEADLINE)[1])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("a process still waited for a failed one after the deadline")
    assert all(p.returncode != 0 for p in procs)
    assert "FloatingPointError: a broken layer on this process" in errors[1] and "avggt.distributed: on rank 1 of 2" in errors[1]
    assert "avggt.distributed: on rank 0 of 2" in errors[0]
    assert time.monotonic() - start < DEADLINE


@pytest.mark.slow
def test_cli_under_torchrun_writes_what_one_process_writes(tmp_path):
    from PIL import Image
    from safetensors.torch import save_file

    rng = np.random.default_rng(0)
    (tmp_path / "images").mkdir()
    for i in range(5):
        Image.fromarray((rng.random((100, 150, 3)) * 255).astype("uint8")).save(tmp_path / "images" / f"f{i}.png")
    torch.manual_seed(0)
    save_file(make_sensitive(build("vggt")).state_dict(), tmp_path / "vggt.safetensors")
    common = ["-m", "avggt", "run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights",
              str(tmp_path / "vggt.safetensors"), "--images", str(tmp_path / "images"), "--width", "70",
              "--device", "cpu", "--dtype", "fp32", "--compare", "--timeout", "60"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.run([sys.executable, *common, "--out", str(tmp_path / "one.npz")],
                         capture_output=True, text=True, timeout=DEADLINE, env=env)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          *common, "--out", str(tmp_path / "two.npz")], capture_output=True, text=True, timeout=DEADLINE, env=env)
    assert two.returncode == 0, two.stderr
    assert "frames split over 2 processes" in two.stderr and two.stdout.count("wrote") == 1
    a, b = np.load(tmp_path / "one.npz"), np.load(tmp_path / "two.npz")
    assert sorted(a) == sorted(b)
    for name in a:
        if a[name].dtype.kind == "U":  # the input names and the settings: the same words
            assert np.array_equal(b[name], a[name]), name
        else:
            np.testing.assert_allclose(b[name], a[name], rtol=1e-4, atol=1e-5, err_msg=name)


# ---- what NCCL would refuse, in one process --------------------------------------------

class HostMemoryStore(HostStore):
    """The offload store as on CUDA: what it keeps is in host memory, its copies go through
    (fake) side streams."""

    def __init__(self) -> None:
        super().__init__(FakeStreams(), accelerated=lambda t: True)

    def empty(self, t, shape):
        return host(super().empty(t, shape))


UNSTORED = {"pi3x", "da3"}  # their heads read the kept outputs of every frame at once: no "offload", no "bf16"
DEVICE_CASES = [(f, m) for f in FAMILIES for m in MEMORY_MODES if not (f in UNSTORED and m in ("offload", "bf16"))]
SMALL = {"vggt_omega": (32, 48)}  # two by three patches


@pytest.mark.parametrize("family,memory", DEVICE_CASES)
def test_every_tensor_handed_to_a_collective_is_on_the_compute_device(family, memory):
    """Under every memory mode, each tensor a frame-parallel run hands to a collective is on
    the model's device, as NCCL requires: none of the images left in host memory (the
    chunked modes read them a chunk at a time, and VGGT returns them), none of the offload
    store's host-resident outputs (VGGT's camera head gathers special tokens of the last
    trunk output). The collectives are :class:`avggt.testing.collectives.MirrorWorld`'s (two
    ranks with the same frames, each collective checking its tensors first); host memory
    is a CPU tensor marked so (:class:`fake_cuda.HostMemory`), the offload store's included,
    the images given as :func:`avggt.inference.predict` gives them (left in host memory
    where the model moves them itself); outputs gathered to rank 0 and to every rank have
    both ranks' frames, and an output in host memory comes back there, equal to the
    frames given."""
    model = chunked_model(family, memory)
    device = next(model.parameters()).device
    images = host(random_images(1, 3, *SMALL.get(family, (28, 42))))
    store = HostMemoryStore()
    with torch.no_grad(), MirrorWorld(device, in_host_memory=in_host_memory).installed(), using_store(model, lambda m: store if m == "offload" else default_store(m)):
        given = images if takes_host_images(model) else images.to(device)
        for gather in ("rank0", "all") if family == "vggt" else ("rank0",):
            out = avggt.distributed.run(model, given, sharded=True, gather=gather, **KEPT.get(family, CALL.get(family, {})))
            for name, t in flat_tensors(out).items():
                assert t.shape[1] == 2 * given.shape[1], (name, tuple(t.shape))
                if in_host_memory(t):
                    assert name == "images" and torch.equal(t, torch.cat([given, given], 1)), name


def flat_tensors(outputs, prefix=""):
    """The tensors of ``outputs`` (dicts, lists) by dotted name, as they are."""
    if isinstance(outputs, dict):
        return {n: t for k, v in outputs.items() for n, t in flat_tensors(v, f"{prefix}{k}.").items()}
    if isinstance(outputs, (list, tuple)):
        return {n: t for i, v in enumerate(outputs) for n, t in flat_tensors(v, f"{prefix}{i}.").items()}
    return {prefix.rstrip("."): outputs} if torch.is_tensor(outputs) else {}
