"""The README's offline example runs as written (extracted from README.md, so the manual
and the test cannot drift apart)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _block_after(heading: str) -> str:
    text = README.read_text()
    start = text.index(heading)
    return re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)


def test_the_offline_example_runs_without_any_download(capsys):
    code = _block_after("### Without the download")
    assert "from_pretrained" not in code and "hf_hub" not in code
    scope: dict = {}
    exec(compile(code, "README.md (Without the download)", "exec"), scope)
    out, images = scope["out"], scope["images"]
    S, _, H, W = images.shape
    assert out["points"].shape == (S, H, W, 3) and out["extrinsic"].shape == (S, 3, 4)
    assert out["depth"].shape == (S, H, W) and out["intrinsic"].shape == (S, 3, 3)
    assert scope["avggt"].patch_config(scope["model"]).sigma == 4
    assert "'points': (4, 42, 70, 3)" in capsys.readouterr().out
