"""The progress display on a real pseudo-terminal: the bar counts a forward's global layers,
status lines go above it, and a terminal too narrow for a bar (0 columns) gets plain lines."""

import fcntl
import os
import pty
import re
import struct
import sys
import termios

import numpy as np
import pytest
import torch
from PIL import Image

from avggt.cli import main
from avggt.cli.progress import Feedback
from avggt.testing import build, random_images


@pytest.fixture()
def terminal():
    """``open(columns)``: the writing end of a pseudo-terminal that many columns wide, and
    ``read()``: everything written to it so far, its carriage returns kept."""
    opened = []

    def open_(columns):
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
        opened.append((master, os.fdopen(slave, "w")))
        return opened[-1][1]

    def read():
        master, stream = opened[-1]
        stream.flush()
        os.set_blocking(master, False)
        chunks = []
        while True:
            try:
                chunks.append(os.read(master, 1 << 16))
            except BlockingIOError:
                return b"".join(chunks).decode()

    open_.read = read
    yield open_
    for master, stream in opened:
        stream.close()
        os.close(master)


def test_the_bar_counts_the_global_layers_of_a_forward(terminal):
    stream = terminal(100)
    feedback = Feedback(False, 2, "test", stream=stream)
    model = build("vggt")
    feedback.step("loading")
    feedback.step("the model")
    with feedback.layers(model, "the model"), torch.no_grad():
        model(random_images(1, 2, 28, 42)[0])
    feedback.close()
    drawn = terminal.read()
    counted = [int(n) for n in re.findall(r"the model: global layer (\d+) of 24", drawn)]
    assert list(dict.fromkeys(counted)) == list(range(1, 25))  # each layer, in order, as the forward ran them
    assert "|" in drawn and "test:" in drawn  # a bar, not plain lines
    with feedback.layers(model, "after"), torch.no_grad():  # the hooks are gone: nothing more is drawn
        model(random_images(1, 2, 28, 42)[0])
    assert "after" not in terminal.read()


def two_steps(stream, quiet=False):
    """A command's progress in small: a step, a status line, a second step, the end."""
    feedback = Feedback(quiet, 2, "test", stream=stream)
    feedback.step("loading")
    feedback.say("3 frames -> 70x42 pixels")
    feedback.step("the model")
    feedback.close()


def test_a_status_line_is_printed_above_the_bar(terminal):
    two_steps(terminal(100))
    lines = terminal.read().replace("\r\n", "\n").split("\n")
    status = next(line for line in lines if "3 frames" in line)
    assert status.split("\r")[-1] == "3 frames -> 70x42 pixels"  # its own line, the bar cleared before it


@pytest.mark.parametrize("columns", [0, 5])
def test_a_terminal_too_narrow_for_a_bar_gets_plain_lines(terminal, columns):
    two_steps(terminal(columns))
    assert terminal.read() == "... loading\r\n3 frames -> 70x42 pixels\r\n... the model\r\n"


def test_quiet_prints_nothing_even_on_a_terminal(terminal):
    two_steps(terminal(100), quiet=True)
    assert terminal.read() == ""


def test_run_on_a_terminal_of_zero_columns_prints_plain_progress(terminal, tmp_path, monkeypatch, capsys):
    """``avggt run`` end to end with stderr a terminal of 0 columns (issue 39, item 9: before,
    the bar drew nothing and the status line went into it)."""
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray((rng.random((42, 70, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    monkeypatch.setattr(sys, "stderr", terminal(0))
    assert main(["run", "--model", "vggt", "--weights", "random", "--images", str(folder), "--width", "70",
                 "--out", str(tmp_path / "r.npz")]) == 0
    lines = terminal.read().split("\r\n")
    assert lines[:4] == ["2 frames -> 70x42 pixels", "... loading vggt weights (random)", "... the AVGGT model", "... writing outputs"]
    assert "\r" not in "".join(lines) and "|" not in "".join(lines)
