"""Terminal output of the CLI: rich progress bars and messages on stderr."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True, highlight=False)


PLAIN_INTERVAL_S = 10.0
"""When the output is not a terminal (a log file, a batch job), a progress line at most this often."""


class RichProgress:
    """A progress bar per task, with elapsed time and an estimate of the time left; plain lines
    (start, every :data:`PLAIN_INTERVAL_S` seconds, end) when stderr is not a terminal, where a bar's
    redraws would garble the log."""

    @contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        if not console.is_terminal:
            with self._plain(description, total) as advance:
                yield advance
            return
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"))
        with Progress(*columns, console=console, transient=False) as bar:
            task_id = bar.add_task(description, total=total, status="")

            def advance(amount=1, status=None):
                if status is None:
                    bar.advance(task_id, amount)
                else:
                    bar.update(task_id, advance=amount, status=status)

            yield advance

    @staticmethod
    @contextmanager
    def _plain(description: str, total: float | None) -> Iterator[Callable[[float], None]]:
        import time

        start = last = time.monotonic()
        done = [0.0]
        status_text = [""]

        def line(final: bool = False) -> None:
            elapsed = time.monotonic() - start
            count = f"{done[0]:g}/{total:g}" if total else f"{done[0]:g}"
            tail = f" {status_text[0]}" if status_text[0] else ""
            console.print(f"{description}: {count}, {elapsed:.1f} s{' (done)' if final else ''}{tail}",
                          markup=False, soft_wrap=True)

        def advance(amount=1, status=None):
            nonlocal last
            done[0] += amount
            if status is not None:
                status_text[0] = status
            if time.monotonic() - last >= PLAIN_INTERVAL_S:
                last = time.monotonic()
                line()

        console.print(f"{description}: started" + (f" ({total:g} steps)" if total else ""), markup=False,
                      soft_wrap=True)
        yield advance
        line(final=True)

    def note(self, message: str) -> None:
        console.print(message)
