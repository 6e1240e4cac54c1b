"""Progress where no bar can redraw (a log file, CI): plain lines, throttled, the last one kept."""

from __future__ import annotations

import io
import sys

import pytest

import fusionlab.progress as progress


def test_plain_lines_when_stderr_is_not_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(progress, "PLAIN_INTERVAL_S", 0.0)
    with progress.progress_bar("compare") as bar:
        bar(0, 4, "starting")
        bar(2, 4, "ekf on s1-cam1")
    lines = err.getvalue().splitlines()
    assert lines[0].startswith("compare: 0/4 starting (")
    assert lines[1].startswith("compare: 2/4 ekf on s1-cam1 (") and "left)" in lines[1]


def test_plain_lines_are_throttled_but_the_last_is_printed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(progress, "PLAIN_INTERVAL_S", 3600.0)
    with progress.progress_bar("train") as bar:
        for i in range(50):
            bar(i, 50, f"epoch {i}")
    lines = err.getvalue().splitlines()
    assert len(lines) == 2 and "epoch 0" in lines[0] and "epoch 49" in lines[1]


def test_disabled_prints_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress.progress_bar("x", disable=True) as bar:
        bar(1, 2, "y")
    assert err.getvalue() == ""
