"""``avggt run --glb`` and ``avggt view --glb``: the scene as a glTF binary, read back with
trimesh (points, colours, one frustum a camera, in the npz's world frame) and opened in headless
Chromium with three.js's GLTFLoader (the npm package ``three``, which ``.ci/run`` installs into
``$AVGGT_NPM_DIR``, by default ``~/.cache/avggt-npm``)."""

import functools
import http.server
import os
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from avggt import results
from avggt.cli import main
from avggt.glb import FRUSTUM_COLOR, frustum_segments

trimesh = pytest.importorskip("trimesh", reason="the glb extra: pip install 'avggt[glb]'")

RED, BLUE = (220, 30, 30), (30, 60, 220)  # the left and right half of every input image
NPM_DIR = Path(os.environ.get("AVGGT_NPM_DIR", Path.home() / ".cache" / "avggt-npm"))


@pytest.fixture()
def run(tmp_path, capsys):
    """A stand-in VGGT run (usable focal lengths) on 3 images, half red, half blue, with --glb."""
    from test_cli import vggt_with_field_of_view

    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        image = np.zeros((70, 98, 3), np.uint8)
        image[:, :49], image[:, 49:] = RED, BLUE
        Image.fromarray(image).save(folder / f"{i}.png")
    weights = vggt_with_field_of_view(tmp_path / "vggt.safetensors", 1.0)
    out, glb = tmp_path / "result.npz", tmp_path / "scene.glb"
    assert main(["run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", str(weights), "--images", str(folder),
                 "--width", "98", "--out", str(out), "--glb", str(glb), "--quiet"]) == 0
    saved = dict(np.load(out))
    assert f"wrote {glb} ({int(results.confident(saved).sum()):,} of " in capsys.readouterr().out
    return saved, glb


def read_glb(path):
    scene = trimesh.load(path, force="scene")
    points = scene.geometry["points"]
    cameras = {name: geometry for name, geometry in scene.geometry.items() if name.startswith("camera_")}
    return points, cameras


def test_the_glb_holds_the_confident_points_and_a_frustum_a_camera(run):
    saved, glb = run
    points, cameras = read_glb(glb)
    keep = results.confident(saved)
    np.testing.assert_array_equal(points.vertices, saved["points"][keep].astype(np.float32))  # the world frame, no axis flipped
    want = (results.colors(saved)[keep] * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(points.colors[:, :3], want)
    assert {tuple(c) for c in points.colors[:, :3]} <= {RED, BLUE} | {tuple(c) for c in want}  # the pixels' colours
    assert sorted(cameras) == ["camera_0", "camera_1", "camera_2"]
    for i in range(3):
        corners = cameras[f"camera_{i}"].vertices
        centre = saved["camera_to_world"][i, :3, 3]
        assert np.isclose(np.linalg.norm(corners - centre, axis=-1), 0, atol=1e-5).any()  # the apex at the camera centre
        ends = np.unique(corners.round(6), axis=0)
        assert len(ends) == 5  # the apex and the image plane's four corners
        local = (ends - centre) @ saved["camera_to_world"][i, :3, :3]  # in the camera's frame: it looks along +z
        plane = local[local[:, 2] > 1e-6]
        assert len(plane) == 4 and np.allclose(plane[:, 2], plane[0, 2], rtol=1e-4)
        fy = saved["intrinsic"][i, 1, 1]  # the field of view of the model's own focal length
        np.testing.assert_allclose(np.abs(plane[:, :2]) / plane[:, 2:], [[98 / (2 * fy), 70 / (2 * fy)]] * 4, rtol=1e-4)


def test_a_frustum_has_the_cameras_field_of_view():
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    segments = frustum_segments(c2w, np.radians(90), 2.0, depth=1.0)
    assert segments.shape == (8, 2, 3)
    corners = segments[:4, 1] - c2w[:3, 3]
    np.testing.assert_allclose(np.abs(corners), [[2, 1, 1]] * 4)  # tan(45 deg) = 1 a unit of depth, twice as wide
    np.testing.assert_allclose(segments[:4, 0], [c2w[:3, 3]] * 4)


def test_unusable_focals_get_frusta_at_a_nominal_field_of_view(tmp_path, capsys):
    """Negative focals (random weights can give them): still one frustum a camera, and the line says why its shape is nominal."""
    from test_cli import vggt_with_field_of_view

    weights = vggt_with_field_of_view(tmp_path / "vggt.safetensors", -1.0)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(2):
        Image.fromarray((np.random.default_rng(i).random((42, 70, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    glb = tmp_path / "r.glb"
    assert main(["run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", str(weights), "--images", str(folder),
                 "--width", "70", "--out", str(tmp_path / "r.npz"), "--glb", str(glb), "--quiet"]) == 0
    printed = capsys.readouterr().out
    _, cameras = read_glb(glb)
    assert len(cameras) == 2 and "2 camera frusta, 2 at a nominal 60-degree field of view (unusable focal lengths)" in printed


def test_view_writes_the_same_glb_from_the_npz(run, tmp_path, capsys):
    saved, glb = run
    again = tmp_path / "again.glb"
    np.savez(tmp_path / "copy.npz", **saved)
    assert main(["view", str(tmp_path / "copy.npz"), "--glb", str(again)]) == 0
    (a, cams_a), (b, cams_b) = read_glb(glb), read_glb(again)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert sorted(cams_a) == sorted(cams_b) and f"wrote {again}" in capsys.readouterr().out


def test_glb_without_trimesh_is_refused_before_the_model(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "trimesh", None)
    assert main(["run", "--model", "vggt", "--weights", str(tmp_path / "nothing.pt"), "--images", str(tmp_path),
                 "--glb", str(tmp_path / "s.glb")]) == 2
    assert "avggt[glb]" in capsys.readouterr().err


PAGE = """<!doctype html><html><body style="margin:0;background:#fff">
<script type="importmap">{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const renderer = new THREE.WebGLRenderer({antialias: false, preserveDrawingBuffer: true});
renderer.setSize(900, 600);
renderer.outputColorSpace = THREE.LinearSRGBColorSpace;  // the colours as written (the input pixels' values), unconverted
document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xffffff);
new GLTFLoader().load("/scene.glb", (gltf) => {
  scene.add(gltf.scene);
  let points = 0, lines = 0;
  gltf.scene.traverse((o) => {
    if (o.isPoints) { points += o.geometry.attributes.position.count; o.material.size = 6; o.material.sizeAttenuation = false; }
    if (o.isLine) lines += 1;
  });
  const box = new THREE.Box3().setFromObject(gltf.scene), centre = box.getCenter(new THREE.Vector3());
  const radius = box.getSize(new THREE.Vector3()).length() / 2;
  const camera = new THREE.PerspectiveCamera(50, 1.5, radius / 100, radius * 100);
  camera.up.set(0, -1, 0);  // OpenCV's axes: y down, the cameras looking along +z: seen from behind them, the whole box in view
  const back = new THREE.Vector3(0, -0.3, -1).normalize().multiplyScalar(1.1 * radius / Math.sin(Math.PI * 25 / 180));
  camera.position.copy(centre).add(back);
  camera.lookAt(centre);
  renderer.render(scene, camera);
  document.title = `drawn ${points} points ${lines} lines`;
}, undefined, (error) => { document.title = "failed " + error; });
</script></body></html>"""


def serve_page(folder):
    """The page, the glb and three.js served on 127.0.0.1 from background threads; the server."""
    three = NPM_DIR / "node_modules" / "three"
    if not (three / "examples" / "jsm" / "loaders" / "GLTFLoader.js").is_file():
        pytest.fail(f"three.js is needed in {NPM_DIR}: npm install --prefix {NPM_DIR} three (.ci/run installs it)")
    (folder / "index.html").write_text(PAGE)
    (folder / "three").symlink_to(three)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def near(pixels, colour, within=40):
    return int((np.abs(pixels - np.array(colour)) < within).all(-1).sum())


@pytest.mark.slow
def test_the_glb_opens_in_a_browser_with_points_and_frusta(run, tmp_path):
    """three.js's GLTFLoader in headless Chromium draws the points in both input colours and
    the cameras' green frusta on the white page."""
    from test_viewer import wait_for_drawing

    _, glb = run
    site = tmp_path / "site"
    site.mkdir()
    (site / "scene.glb").write_bytes(glb.read_bytes())
    server = serve_page(site)
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/index.html"
        shot = tmp_path / "glb.png"
        pixels = wait_for_drawing(url, shot, tmp_path / "profile",
                                  lambda p: near(p, RED) > 150 and near(p, BLUE) > 150 and near(p, FRUSTUM_COLOR[:3]) > 100)
    finally:
        server.shutdown()
    background = int((pixels > 245).all(-1).sum())
    assert near(pixels, RED) > 150 and near(pixels, BLUE) > 150, f"points not drawn in both colours: see {shot}"
    assert near(pixels, FRUSTUM_COLOR[:3]) > 100, f"no frustum drawn: see {shot}"
    assert background > pixels.shape[0] * pixels.shape[1] // 4  # the page's white around the scene
