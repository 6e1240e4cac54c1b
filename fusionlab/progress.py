"""Progress reporting for long work (simulation, training, compare).

Library functions take an optional ``progress`` callback ``progress(done, total, what)``; they
never print. The CLI passes one that drives a ``rich`` progress bar (:func:`progress_bar`).

``what`` is text. Where a step knows more than its words, it passes an :class:`Activity`: a
``str`` (so every callback that reads text reads it unchanged) with structured fields beside
it, such as the step's own estimate of its time left, which a display uses instead of parsing
the text.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["ProgressFn", "Activity", "ProgressBar", "progress_bar", "noop_progress"]

#: ``progress(done, total, what)``: ``done`` of ``total`` steps finished, ``what`` is happening.
ProgressFn = Callable[[int, int, str], None]


class Activity(str):
    """What is happening (the text), with structured fields beside it.

    ``left_s`` is the step's own estimate of the seconds it has left (a training epoch knows
    it better than the rate of finished steps, which stalls while one long step runs); None
    where it has none. An Activity survives pickling (the harness's worker queue) with its
    fields; formatting it into other text keeps only the text.
    """

    left_s: float | None

    def __new__(cls, text: str, *, left_s: float | None = None) -> Activity:
        self = super().__new__(cls, text)
        self.left_s = None if left_s is None else float(left_s)
        return self


def _left_s(what: str) -> float | None:
    return what.left_s if isinstance(what, Activity) else None


def noop_progress(done: int, total: int, what: str) -> None:
    """The default: report nothing."""


#: Seconds between two plain progress lines when stderr is not a terminal.
PLAIN_INTERVAL_S = 10.0


class ProgressBar:
    """What :func:`progress_bar` yields: a :data:`ProgressFn`, and :meth:`print` for a line of
    log above the bar (a training epoch's losses) that the bar does not overwrite."""

    def __init__(self, update: ProgressFn, print_line: Callable[[str], Any]) -> None:
        self._update = update
        self._print = print_line

    def __call__(self, done: int, total: int, what: str) -> None:
        self._update(done, total, what)

    def print(self, line: str) -> None:
        self._print(line)


def _ignore_line(line: str) -> None:
    """Where a disabled bar's log lines go."""


@contextmanager
def progress_bar(title: str, *, disable: bool = False) -> Iterator[ProgressBar]:
    """A rich progress bar on stderr, yielded as a :class:`ProgressBar` (a :data:`ProgressFn`).

    When stderr is not a terminal (a log file, CI) a bar cannot redraw, so the progress is
    printed as plain lines instead: ``title: done/total what (elapsed, ~left)``, at most one
    every :data:`PLAIN_INTERVAL_S` seconds, plus the last one; the time left is the step's own
    (:attr:`Activity.left_s`) when it carries one, which the text then already says. Lines
    given to :meth:`ProgressBar.print` are printed as they come. Disabled, it shows nothing.
    """
    if disable:
        yield ProgressBar(noop_progress, _ignore_line)
        return
    import sys

    if not sys.stderr.isatty():
        with _plain_lines(title) as bar:
            yield bar
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=False) as rich_bar:
        task = rich_bar.add_task(title, total=None)

        def update(done: int, total: int, what: str) -> None:
            rich_bar.update(task, completed=done, total=total, description=f"{title}: {what}")

        yield ProgressBar(update, rich_bar.console.print)


@contextmanager
def _plain_lines(title: str) -> Iterator[ProgressBar]:
    import sys
    import time

    t0 = time.monotonic()
    last = {"t": -PLAIN_INTERVAL_S, "line": ""}

    def line(done: int, total: int, what: str) -> str:
        elapsed = time.monotonic() - t0
        left = ""
        # a step that carries its own estimate says it in its text: no second one from the rate
        if total and 0 < done < total and _left_s(what) is None:
            left = f", ~{elapsed * (total - done) / done:.0f} s left"
        count = f"{done}/{total} " if total else ""
        return f"{title}: {count}{what} ({elapsed:.0f} s{left})"

    def update(done: int, total: int, what: str) -> None:
        now = time.monotonic() - t0
        last["line"] = line(done, total, what)
        if now - last["t"] >= PLAIN_INTERVAL_S:
            last["t"] = now
            print(last["line"], file=sys.stderr, flush=True)
            last["line"] = ""

    def print_line(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    yield ProgressBar(update, print_line)
    if last["line"]:
        print(last["line"], file=sys.stderr, flush=True)
