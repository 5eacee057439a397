"""``avggt demo``'s closing sentences say only what their own table shows: each method's
figure at each frame count, "slower" where it is under 1x, and the speedup growing with the
frame count only where it does (fabricated tables fed to :func:`avggt.demo.demo_summary`)."""

from __future__ import annotations

import pytest

from avggt.demo import demo_summary


def _table(speedups: dict[int, dict[str, float]]) -> list[dict]:
    """Rows as :func:`avggt.demo.run_demo` makes them: ``{frames: {method: speedup}}``, the FLOP
    predictions and deviations set apart from every speedup so that no figure stands for another."""
    rows = []
    for S, methods in speedups.items():
        rows.append({"frames": S, "method": "original", "seconds": 10.0, "GFLOPs": 100.0, "speedup": 1.0,
                     "FLOP-predicted": 1.0, "max deviation": 0.0})
        for i, (method, speedup) in enumerate(methods.items()):
            rows.append({"frames": S, "method": method, "seconds": 10.0 / speedup, "GFLOPs": 50.0, "speedup": speedup,
                         "FLOP-predicted": 3.33 + i, "max deviation": 0.001 * (i + 1) * S})
    return rows


def _figures(text: str) -> dict[tuple[int, str], str]:
    """From the first sentence, each (frame count, method)'s clause, as the reader finds it."""
    first = text.split(". ")[0]
    found = {}
    for segment in first.split("; "):
        words = segment.split()
        frames = int(words[1])
        for clause in segment.split(", "):
            method = next(w for w in clause.split() if w.startswith("AVGGT("))
            found[(frames, method)] = clause
    return found


@pytest.mark.parametrize("speedups", [
    {8: {"AVGGT(4)": 0.41, "AVGGT(9)": 1.27}, 32: {"AVGGT(4)": 1.1, "AVGGT(9)": 1.42}},  # the table
    {8: {"AVGGT(4)": 1.21, "AVGGT(9)": 1.37}, 32: {"AVGGT(4)": 0.87, "AVGGT(9)": 0.64}},  # slower at the most frames
    {4: {"AVGGT(4)": 1.12}, 16: {"AVGGT(4)": 1.56}, 64: {"AVGGT(4)": 2.05}},
])
def test_each_method_gets_its_own_figure_at_each_frame_count(speedups):
    text = demo_summary(_table(speedups))
    figures = _figures(text)
    assert set(figures) == {(S, m) for S, methods in speedups.items() for m in methods}
    for S, methods in speedups.items():
        for method, speedup in methods.items():
            clause = figures[(S, method)]
            assert f"{speedup:.2f}x" in clause, (S, method, clause)
            assert ("slower" in clause) == (speedup < 1), (S, method, clause)


def test_the_best_method_at_the_most_frames_comes_first_with_its_flop_prediction():
    text = demo_summary(_table({8: {"AVGGT(4)": 1.3, "AVGGT(9)": 1.2}, 32: {"AVGGT(4)": 1.5, "AVGGT(9)": 1.9}}))
    assert text.startswith("At 32 frames AVGGT(9) ran 1.90x as fast as the original (its FLOPs predict 4.33x)")


@pytest.mark.parametrize("speedups,says", [
    ({8: {"AVGGT(4)": 0.41, "AVGGT(9)": 1.27}, 32: {"AVGGT(4)": 1.1, "AVGGT(9)": 1.42}}, "grows"),
    ({8: {"AVGGT(4)": 1.5, "AVGGT(9)": 1.6}, 32: {"AVGGT(4)": 1.2, "AVGGT(9)": 1.3}}, "does not grow"),
    ({8: {"AVGGT(4)": 1.2, "AVGGT(9)": 1.6}, 32: {"AVGGT(4)": 1.3, "AVGGT(9)": 1.5}}, "for AVGGT(4), not for AVGGT(9)"),
    ({8: {"AVGGT(4)": 1.2}, 16: {"AVGGT(4)": 1.5}, 32: {"AVGGT(4)": 1.4}}, "does not grow"),  # up, then down
    ({8: {"AVGGT(4)": 1.2}}, None),  # one frame count: nothing to say about a trend
])
def test_the_speedup_grows_with_the_frame_count_only_where_the_table_shows_it(speedups, says):
    text = demo_summary(_table(speedups))
    if says is None:
        assert "frame count" not in text
    elif says == "grows":
        assert "The speedup grows with the frame count." in text
    else:
        assert says in text and "The speedup grows with the frame count." not in text


def test_the_largest_deviation_is_named_with_its_method_and_frame_count():
    text = demo_summary(_table({8: {"AVGGT(4)": 1.2, "AVGGT(9)": 1.3}, 32: {"AVGGT(4)": 1.5, "AVGGT(9)": 1.6}}))
    assert "at most 6.4e-02 of their scale (largest relative deviation, AVGGT(9) at 32 frames)" in text
