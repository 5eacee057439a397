"""``avggt view`` as a person uses it: the server started from the command line on a stand-in
run's result, the page opened in headless Chromium, and its screenshots polled until the points show
(or a deadline passes).

Needs Debian's ``chromium`` (``.ci/run`` installs it). All traffic stays on 127.0.0.1."""

import base64
import contextlib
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


class Page:
    """A page open in headless Chromium, driven over the DevTools protocol."""

    def __init__(self, call, path, end):
        self.call, self.path, self.end = call, path, end

    def screenshot(self):
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        self.path.write_bytes(png)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)

    def text(self):
        return self.call("Runtime.evaluate", expression="document.body.innerText")["result"].get("value", "")

    def until(self, drawn):
        """Screenshots every half second until ``drawn(pixels, text)`` holds or the deadline
        passes: what the server sends comes over a websocket, sooner or later on a loaded
        machine. Saves and returns the last screenshot and the page's text."""
        while True:
            pixels, text = self.screenshot(), self.text()
            if drawn(pixels, text) or time.monotonic() > self.end:
                return pixels, text
            time.sleep(0.5)


@contextlib.contextmanager
def browser_page(url, path, profile, deadline=120.0):
    """``url`` open in headless Chromium (nothing but loopback reachable) as a :class:`Page`
    whose calls must all be done within ``deadline`` seconds."""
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

            yield Page(call, path, end)
    finally:
        browser.kill()
        browser.wait()
        log.close()


def wait_for_drawing(url, path, profile, drawn, deadline=120.0):
    """Open ``url`` and screenshot it until ``drawn(pixels)`` holds or ``deadline`` seconds pass."""
    with browser_page(url, path, profile, deadline) as page:
        return page.until(lambda pixels, _: drawn(pixels))[0]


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


def band(i, rows=20, cols=60):
    """Frame ``i`` of a live scene: red points on a horizontal band 3 m in front of the camera
    at the origin, each frame's band beside the one before (0 in the middle, then above, below)."""
    top = (-0.05, 0.15, -0.25)[i]
    y, x = np.meshgrid(top + np.linspace(0, 0.1, rows), np.linspace(-0.5, 0.5, cols), indexing="ij")
    points = np.stack([x, y, np.full_like(x, 3.0)], -1).astype(np.float32)
    return {"points": points, "conf": np.ones((rows, cols), np.float32),
            "images": np.broadcast_to(np.array(RED, np.float32)[:, None, None] / 255, (3, rows, cols)).copy(),
            "camera_to_world": np.eye(4, dtype=np.float32),
            "intrinsic": np.array([[60, 0, cols / 2], [0, 60, rows / 2], [0, 0, 1]], np.float32)}


@pytest.mark.slow
def test_a_live_scene_grows_in_an_open_page(tmp_path):
    """A stream's viewer: the page, open since the first frame, shows the later frames' points
    as they are added (more red on screen, and the panel's count)."""
    from avggt.viewer import LiveScene

    port = free_port()
    said = io.StringIO()
    live = LiveScene(port=port, log=said)
    try:
        assert f"http://127.0.0.1:{port} (bound to 127.0.0.1: this machine only" in said.getvalue()
        live.add_frame(band(0), "0.png")
        url = f"http://127.0.0.1:{port}/"
        with browser_page(url, tmp_path / "live.png", tmp_path / "profile", deadline=150) as page:
            pixels, text = page.until(lambda shot, text: "1 frame, 1,200 points" in text and point_pixels(shot) > ENOUGH)
            first = point_pixels(pixels)
            assert "1 frame, 1,200 points (the last: 0.png)" in text and first > ENOUGH, (first, text)
            live.add_frame(band(1), "1.png")
            live.add_frame(band(2), "2.png")
            pixels, text = page.until(lambda shot, text: "3 frames" in text and point_pixels(shot) > 2.2 * first)
            assert "3 frames, 3,600 points (the last: 2.png)" in text, text
            assert point_pixels(pixels) > 2.2 * first, f"{point_pixels(pixels)} point pixels after 3 frames, {first} after 1"
    finally:
        live.stop()
    assert live.frames == 3 and live.points == 3 * 1200


@pytest.mark.slow
def test_run_stream_view_shows_the_stream_in_a_browser(tmp_path):
    """``avggt run --stream --view`` as a person runs it: the server announced before the first
    frame, every frame's points in the page with the panel's count, the viewer kept after the
    stream until Ctrl-C, which ends the command cleanly with the store complete."""
    from avggt.framestore import load_result

    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(4):
        Image.new("RGB", (98, 70), RED).save(folder / f"{i}.png")
    port = free_port()
    command = [sys.executable, "-m", "avggt", "run", "--stream", "--view", "--port", str(port), "--model", "streamvggt",
               "--weights", "random", "--images", str(folder), "--width", "98", "--out", str(tmp_path / "r.npz")]
    run = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=dict(os.environ))
    try:
        said = []
        deadline = time.monotonic() + 120
        while not any("the viewer shows the 4 frames until Ctrl-C" in line for line in said):
            assert time.monotonic() < deadline and run.poll() is None, "".join(said)
            said.append(run.stderr.readline())
        announced = next(i for i, line in enumerate(said) if f"http://127.0.0.1:{port} (bound to 127.0.0.1" in line)
        assert announced < next(i for i, line in enumerate(said) if line.startswith("frame 1 (0.png)")), said
        with browser_page(f"http://127.0.0.1:{port}/", tmp_path / "stream.png", tmp_path / "profile", deadline=150) as page:
            pixels, text = page.until(lambda shot, text: "4 frames" in text and point_pixels(shot) > ENOUGH)
        assert "4 frames" in text and "(the last: 3.png)" in text, text
        assert point_pixels(pixels) > ENOUGH, f"only {point_pixels(pixels)} point-coloured pixels in {tmp_path / 'stream.png'}"
    finally:
        run.send_signal(signal.SIGINT)
        try:
            code = run.wait(timeout=30)
        except subprocess.TimeoutExpired:
            run.kill()
            raise
    assert code == 0
    assert load_result(tmp_path / "r.zarr").names == [f"{i}.png" for i in range(4)] and (tmp_path / "r.npz").exists()
