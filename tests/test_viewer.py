"""``avggt view`` as a person uses it: the server started from the command line on a stand-in
run's result, the page opened in headless Chromium, and its screenshots polled until the points show
(or a deadline passes).

Needs Debian's ``chromium`` (``.ci/run`` installs it). All traffic stays on 127.0.0.1."""

import base64
import io
import json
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


def chromium_binary():
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.fail("headless Chromium is needed: apt-get install chromium (.ci/run installs it)")
    return chromium


def wait_for_drawing(url, path, profile, drawn, deadline=120.0):
    """Open ``url`` in headless Chromium and screenshot the page (DevTools protocol) every
    half second until ``drawn(pixels)`` holds or ``deadline`` seconds pass: the points come
    over a websocket after the page loads, sooner or later on a loaded machine. Saves and
    returns the last screenshot."""
    from websockets.sync.client import connect

    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
             "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",  # nothing but loopback
             "--window-size=1000,700", "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0"]
    log = open(path.with_suffix(".log"), "w")
    browser = subprocess.Popen([chromium_binary(), *flags, url], stdout=log, stderr=log)
    end = time.monotonic() + deadline
    try:
        port_file = profile / "DevToolsActivePort"
        while not (port_file.exists() and port_file.read_text().strip()):
            assert browser.poll() is None and time.monotonic() < end, f"Chromium did not start: {path.with_suffix('.log').read_text()[-2000:]}"
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        page = None
        while page is None:  # the page's target, once it shows our address
            assert time.monotonic() < end, "Chromium never opened the page"
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as listing:
                page = next((t for t in json.load(listing) if t["type"] == "page" and t["url"].startswith(url)), None)
            time.sleep(0.1)
        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            calls = iter(range(1, 10**9))

            def call(method, **params):
                sent = next(calls)
                ws.send(json.dumps({"id": sent, "method": method, "params": params}))
                while True:  # events come in between; the answer carries our id
                    message = json.loads(ws.recv(timeout=max(end - time.monotonic(), 1)))
                    if message.get("id") == sent:
                        assert "error" not in message, message
                        return message["result"]

            while True:
                png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                path.write_bytes(png)
                pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
                if drawn(pixels) or time.monotonic() > end:
                    return pixels
                time.sleep(0.5)
    finally:
        browser.kill()
        browser.wait()
        log.close()


def point_pixels(pixels):
    return int((np.abs(pixels - np.array(RED)) < 40).all(-1).sum())


ENOUGH = 5000  # the page alone (panel, axes) has no such red; the stand-in's 3 x 70 x 98 points cover a good share of the canvas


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


@pytest.mark.slow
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
        pixels = wait_for_drawing(f"http://127.0.0.1:{port}/", tmp_path / "view.png", tmp_path / "profile",
                                  lambda shot: point_pixels(shot) > ENOUGH)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
    assert point_pixels(pixels) > ENOUGH, f"only {point_pixels(pixels)} point-coloured pixels in {tmp_path / 'view.png'}"


def test_view_refuses_what_it_cannot_show(tmp_path, capsys):
    assert main(["view", str(tmp_path / "nothing.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    np.savez(tmp_path / "partial.npz", points=np.zeros((1, 2, 2, 3)), conf=np.ones((1, 2, 2)))
    assert main(["view", str(tmp_path / "partial.npz")]) == 2
    assert "lacks images, extrinsic, camera_to_world" in capsys.readouterr().err
