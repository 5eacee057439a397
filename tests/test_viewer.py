"""``avggt view`` as a person uses it: the server started from the command line on a stand-in
run's result, the page opened in headless Chromium, and the screenshot checked for the points.

Needs Debian's ``chromium`` (``.ci/run`` installs it). All traffic stays on 127.0.0.1."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from PIL import Image

from avggt.cli import main

RED = (220, 30, 30)  # every input pixel: the points are drawn in this colour


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(url, path, profile):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.fail("headless Chromium is needed: apt-get install chromium (.ci/run installs it)")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
             "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",  # nothing but loopback
             "--window-size=1000,700", "--virtual-time-budget=10000", f"--screenshot={path}"]
    done = subprocess.run([chromium, *flags, url], capture_output=True, text=True, timeout=120)
    assert path.exists(), done.stderr[-2000:]
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


@pytest.fixture()
def result(tmp_path):
    from test_cli import vggt_with_field_of_view

    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        Image.new("RGB", (98, 70), RED).save(folder / f"{i}.png")
    weights = vggt_with_field_of_view(tmp_path / "vggt.safetensors", 1.0)
    out = tmp_path / "result.npz"
    assert main(["run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", str(weights),
                 "--images", str(folder), "--width", "98", "--out", str(out)]) == 0
    return out


def test_view_serves_the_points_to_a_browser(result, tmp_path):
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "avggt", "view", str(result), "--port", str(port)],
                              stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=dict(os.environ))
    try:
        said = ""
        deadline = time.monotonic() + 60
        while "avggt view:" not in said and time.monotonic() < deadline and server.poll() is None:
            said = server.stderr.readline()
        assert f"http://127.0.0.1:{port} (bound to 127.0.0.1: this machine only" in said, said
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            assert page.status == 200
        pixels = screenshot(f"http://127.0.0.1:{port}/", tmp_path / "view.png", tmp_path / "profile")
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
    red = (np.abs(pixels - np.array(RED)) < 40).all(-1)
    # The page alone (panel, axes) has no such red; the stand-in's 3 x 70 x 98 points cover a good share of the canvas.
    assert red.sum() > 5000, f"only {red.sum()} point-coloured pixels in {tmp_path / 'view.png'}"


def test_view_refuses_what_it_cannot_show(tmp_path, capsys):
    assert main(["view", str(tmp_path / "nothing.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    np.savez(tmp_path / "partial.npz", points=np.zeros((1, 2, 2, 3)), conf=np.ones((1, 2, 2)))
    assert main(["view", str(tmp_path / "partial.npz")]) == 2
    assert "lacks images, extrinsic, camera_to_world" in capsys.readouterr().err
