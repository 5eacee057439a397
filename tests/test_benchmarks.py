"""The benchmark scripts run end to end at tiny sizes, so they cannot rot unnoticed."""

import csv
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(script, *args):
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *map(str, args)], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.slow
def test_kernel_benchmark(tmp_path):
    out = run("kernel.py", "--frames", 2, "--grid", 4, 5, "--heads", 2, "--head-dim", 16, "--repeats", 1, "--out", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "kernel.csv")))
    assert [r["frames"] for r in rows] == ["2"] and float(rows[0]["key ratio"]) > 1
    assert "sga-reference speedup" in rows[0] and (tmp_path / "kernel.md").exists() and "wrote" in out


@pytest.mark.slow
def test_speed_benchmark(tmp_path):
    run("speed.py", "--families", "vggt", "--frames", 2, "--size", 28, "--width", 32, "--heads", 2, "--repeats", 1,
        "--methods", "original", "sigma4", "sigma4-heads", "--out", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "speed.csv")))
    assert [r["method"] for r in rows] == ["original", "sigma4", "sigma4-heads"]
    assert all(float(r["peak MB"]) > 0 for r in rows) and (tmp_path / "speed.png").stat().st_size > 1000


@pytest.mark.slow
def test_speed_benchmark_compiled_beside_eager(tmp_path):
    run("speed.py", "--families", "pi3", "--frames", 2, "--size", 28, "--width", 32, "--heads", 2, "--repeats", 1,
        "--methods", "original", "sigma4", "--compile", "--compile-backend", "eager", "--no-memory", "--out", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "speed.csv")))
    assert [r["method"] for r in rows] == ["original", "sigma4", "original+compile", "sigma4+compile"]
    assert rows[2]["GFLOPs"] == rows[0]["GFLOPs"] and float(rows[2]["speedup"]) == 1 and float(rows[3]["vs eager original"]) > 0


@pytest.mark.slow
def test_where_time_goes_profiles_both_methods():
    # Every row of both tables (about 35 modules here): at this width the modules' times are too
    # close to say which few come first.
    out = run("where_time_goes.py", "--families", "vggt", "--frames", 2, "--size", 28, "--width", 32, "--heads", 2, "--top", 100)
    assert "| op | original | sigma4 | sigma4 - original |" in out and "| aten::" in out
    assert "| module | original | sigma4 | sigma4 - original |" in out
    modules = {line.split(" | ")[0][2:]: line.split(" | ")[1:3] for line in out.splitlines() if line.startswith("| ")}
    assert {"(whole)", "global_blocks.*.attn", "frame_blocks.*.attn"} <= modules.keys()
    assert all(float(s) > 0 for s in modules["global_blocks.*.attn"])


@pytest.mark.slow
def test_scaling_benchmark(tmp_path):
    run("scaling.py", "--families", "pi3", "--frames", 3, "--size", 28, "--width", 32, "--heads", 2, "--repeats", 1,
        "--model-frames", 2, "--gpus", 1, 2, "--out", tmp_path)
    measured = list(csv.DictReader(open(tmp_path / "scaling_measured.csv")))
    assert [(r["ranks"], r["rank"]) for r in measured] == [("1", "0"), ("2", "0"), ("2", "1")]
    assert all(float(r["received / needed"]) == 1 for r in measured[1:])
    modelled = list(csv.DictReader(open(tmp_path / "scaling_model.csv")))
    assert [(r["family"], r["GPUs"]) for r in modelled] == [("vggt", "1"), ("vggt", "2")] * 2 + [("pi3", "1"), ("pi3", "2")] * 2
    assert (tmp_path / "scaling_model.png").stat().st_size > 1000


@pytest.mark.slow
def test_gpu_check_smoke_on_cpu():
    out = run("gpu_check.py", "--smoke")
    assert "kernel check PASS; half precision check PASS; placement check PASS" in out
    assert len(re.findall(r"^placement +\w+ +\d+ collectives  PASS", out, re.M)) == 5  # every memory mode
    assert "skipped past the budget" not in out
    final_tables = out.split("placement check PASS")[1]
    assert final_tables.count("| offload, side stream |") == 1 and final_tables.count("| offload, one stream |") == 1
    assert final_tables.count("| pi3 |") == 6 and final_tables.count("| vggt |") == 6  # 2 frame counts x 3 methods


@pytest.mark.slow
def test_pointcloud_benchmark(tmp_path):
    out = run("pointcloud.py", "--sizes", 300, 600, "--brute-max", 300, "--out", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "pointcloud.csv")))
    assert [r["points a side"] for r in rows] == ["300", "600"]
    assert float(rows[0]["max rel. diff"]) < 1e-9 and float(rows[0]["cdist s"]) > 0
    assert rows[1]["brute s"] == "" and float(rows[1]["kdtree s"]) > 0 and "wrote" in out


@pytest.mark.slow
def test_memory_benchmark_smoke(tmp_path):
    out = run("memory.py", "--smoke", "--out", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "memory.csv")))
    assert [(r["memory"], r["frames"]) for r in rows] == [("all", "2"), ("all", "3"), ("chunked", "2"), ("chunked", "3")]
    assert all(float(r["peak tensors MB"]) > 0 and float(r["time vs all"]) > 0 for r in rows)
    assert (tmp_path / "memory.png").stat().st_size > 1000 and "wrote" in out


@pytest.mark.slow
def test_memory_benchmark_times_all_again_as_a_control():
    out = run("memory.py", "--smoke", "--time-only", "--modes", "chunked")
    rows = [line.split(" | ") for line in out.splitlines()[-3:]]
    assert [r[2] for r in rows] == ["all", "chunked", "all (again)"] and float(rows[0][4].rstrip(" |")) == 1
    assert all(float(r[4].rstrip(" |")) > 0 for r in rows)


@pytest.mark.slow
def test_stream_store_benchmark():
    pytest.importorskip("zarr", minversion="3.1.3", reason="the frame store needs zarr 3.1.3 (the stream extra)")
    out = run("stream_store.py", "--frames", 4, "--size", "28x28", "--at", 1, 4, "--model")
    assert "4 frames of 28x28 (a StreamVGGT stand-in's outputs" in out
    rows = [line.split("|")[1].strip() for line in out.splitlines() if line.startswith("| ") and "RSS" not in line]
    assert rows == ["1", "4", "npz assembled"], out


@pytest.mark.slow
def test_stream_cli_benchmark():
    pytest.importorskip("zarr", minversion="3.1.3", reason="the frame store needs zarr 3.1.3 (the stream extra)")
    out = run("stream_cli.py", "--frames", 6, "--size", "42x28", "--at", 1, 6, "--kill-at", 3)
    rows = [line.split("|")[1].strip() for line in out.splitlines() if line.startswith("| ") and "RSS" not in line]
    assert rows == ["1", "6"], out
    assert "store complete: 6 frames (00000.png .. 00005.png" in out
    assert re.search(r"killed with SIGKILL at the line of frame 3 .*: the store holds [34] frames \(00000.png", out), out
    assert re.search(r"--glb: exit 0: wrote .*killed.glb", out), out
