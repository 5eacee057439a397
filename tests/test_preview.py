"""The preview PNG shows the confident points in their colours and the camera path."""

import numpy as np
from PIL import Image

from avggt.preview import CAMERA_COLOR, save_preview
from test_colmap import consistent_result


def count(pixels, rgb, tolerance=40):
    return int((np.abs(pixels - np.array(rgb)) < tolerance).all(-1).sum())


def test_preview_draws_points_and_cameras(tmp_path):
    result, _ = consistent_result(seed=4)
    result["images"][:] = np.array([0.9, 0.1, 0.1])[None, :, None, None]  # every point red
    path = save_preview(result, tmp_path / "p.png")
    pixels = np.asarray(Image.open(path).convert("RGB")).astype(int)
    green = tuple(int(CAMERA_COLOR[i : i + 2], 16) for i in (1, 3, 5))
    assert pixels.shape == (600, 1200, 3)
    assert count(pixels, (230, 26, 26)) > 300 and count(pixels, green) > 300

    result["points"][:] = np.nan  # nothing to draw but the cameras: still a picture, no red
    empty = np.asarray(Image.open(save_preview(result, tmp_path / "q.png")).convert("RGB")).astype(int)
    assert count(empty, (230, 26, 26)) == 0 and count(empty, green) > 300


def test_an_interrupted_preview_leaves_the_earlier_picture(tmp_path, monkeypatch):
    import matplotlib.figure
    import pytest

    result, _ = consistent_result(seed=5)
    path = save_preview(result, tmp_path / "p.png")
    before = path.read_bytes()

    def savefig(self, target, *args, **kwargs):
        with open(target, "wb") as fh:
            fh.write(b"\x89PNG half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    with pytest.raises(OSError, match=f"could not write {path}: \\[Errno 28\\] No space left on device"):
        save_preview(result, path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["p.png"]
