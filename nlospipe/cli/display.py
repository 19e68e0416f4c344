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
                   TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"))
        with Progress(*columns, console=console, transient=False) as bar:
            task_id = bar.add_task(description, total=total, status="")

            def advance(amount=1, status=None):
                if status is None:
                    bar.advance(task_id, amount)
                else:
                    bar.update(task_id, advance=amount, status=status)

            yield advance

    def note(self, message: str) -> None:
        console.print(message)
