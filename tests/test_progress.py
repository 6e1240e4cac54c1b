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


def test_a_step_with_its_own_time_left_gets_no_second_estimate(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The field decides, not the words: an Activity with ``left_s`` gets no rate estimate,
    plain text gets one even when it says 'left'."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(progress, "PLAIN_INTERVAL_S", 0.0)
    with progress.progress_bar("compare") as bar:
        bar(1, 4, progress.Activity("net: training epoch 3/9 (2 min to go)", left_s=120.0))
        bar(2, 4, "ekf: 1 left to estimate")
        bar.print("epoch   3* train loss 0.1")
    lines = err.getvalue().splitlines()
    assert lines[0].startswith("compare: 1/4 net: training epoch 3/9 (2 min to go) (")
    assert "s left)" not in lines[0]
    assert lines[1].startswith("compare: 2/4 ekf: 1 left to estimate (") and "s left)" in lines[1]
    assert lines[2] == "epoch   3* train loss 0.1"


def test_an_activity_is_text_with_fields_that_survive_pickling() -> None:
    import pickle

    a = progress.Activity("training epoch 1/2", left_s=3)
    assert a == "training epoch 1/2" and "epoch 1/2" in a and a.left_s == 3.0
    b = pickle.loads(pickle.dumps(a))
    assert isinstance(b, progress.Activity) and b == a and b.left_s == 3.0
    assert progress.Activity("x").left_s is None
    assert type(f"net: {a}") is str  # formatted into other text, only the text remains
