"""Terminal output of the CLI: rich progress bars and messages on stderr."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True, highlight=False)


class RichProgress:
    """A progress bar per task, with elapsed time and an estimate of the time left."""

    @contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
        with Progress(*columns, console=console, transient=False) as bar:
            task_id = bar.add_task(description, total=total)
            yield lambda amount=1: bar.advance(task_id, amount)

    def note(self, message: str) -> None:
        console.print(message)
