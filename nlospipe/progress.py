"""Progress reporting that stages can use without knowing about the terminal.

A stage calls ``with progress.task("rendering", total=N) as advance: ... advance(k)``;
``advance(k, status="...")`` also shows a short status text (e.g. residuals).
:class:`QuietProgress` discards everything; the CLI passes a rich progress bar
(:class:`nlospipe.cli.display.RichProgress`).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator


class QuietProgress:
    """Progress sink that reports nothing."""

    @contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        yield lambda amount=1, status=None: None

    def note(self, message: str) -> None:
        """A one-line remark (e.g. an estimate) shown to the user."""


QUIET = QuietProgress()
