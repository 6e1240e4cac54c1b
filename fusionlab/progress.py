"""Progress reporting for long work (simulation, training, compare).

Library functions take an optional ``progress`` callback ``progress(done, total, what)``; they
never print. The CLI passes one that drives a ``rich`` progress bar.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["ProgressFn", "progress_bar", "noop_progress"]

#: ``progress(done, total, what)``: ``done`` of ``total`` steps finished, ``what`` is happening.
ProgressFn = Callable[[int, int, str], None]


def noop_progress(done: int, total: int, what: str) -> None:
    """The default: report nothing."""


#: Seconds between two plain progress lines when stderr is not a terminal.
PLAIN_INTERVAL_S = 10.0


@contextmanager
def progress_bar(title: str, *, disable: bool = False) -> Iterator[ProgressFn]:
    """A rich progress bar on stderr, yielded as a :data:`ProgressFn`.

    When stderr is not a terminal (a log file, CI) a bar cannot redraw, so the progress is
    printed as plain lines instead: ``title: done/total what (elapsed, ~left)``, at most one
    every :data:`PLAIN_INTERVAL_S` seconds, plus the last one.
    """
    if disable:
        yield noop_progress
        return
    import sys

    if not sys.stderr.isatty():
        with _plain_lines(title) as update:
            yield update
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
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(title, total=None)

        def update(done: int, total: int, what: str) -> None:
            bar.update(task, completed=done, total=total, description=f"{title}: {what}")

        yield update


@contextmanager
def _plain_lines(title: str) -> Iterator[ProgressFn]:
    import sys
    import time

    t0 = time.monotonic()
    last = {"t": -PLAIN_INTERVAL_S, "line": ""}

    def line(done: int, total: int, what: str) -> str:
        elapsed = time.monotonic() - t0
        left = ""
        # a step that carries its own estimate (a training epoch) knows better than the rate
        # of finished steps, which stalls while one long step runs
        if total and 0 < done < total and "left" not in what:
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

    yield update
    if last["line"]:
        print(last["line"], file=sys.stderr, flush=True)
