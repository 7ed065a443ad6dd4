"""Rich progress bars for the library's ``progress(name, k, n)`` callbacks, and wide tables (the CLI owns
the terminal)."""
from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table


def print_wide(table: Table, min_width: int = 120) -> None:
    """Print ``table`` on stdout at least ``min_width`` wide: a table wider than a narrow terminal (or a pipe)
    beats folded numbers and cut names."""
    Console(width=max(Console().width, min_width)).print(table)


def progress_bar(console: Console, transient: bool = False) -> Progress:
    """A bar per stage: name, bar, count, elapsed time."""
    return Progress(TextColumn("{task.description:<22}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=console, transient=transient)


class StageProgress:
    """Adapter from progress(name, k, n) callbacks to one rich bar per stage. Where the console is not a
    terminal (a log file, a pipe), where a bar shows nothing until it ends, a line per stage instead, at
    most every ``LINE_EVERY_S`` seconds, and at its end."""

    LINE_EVERY_S = 10.0

    def __init__(self, bar: Progress) -> None:
        self.bar = bar
        self.tasks: dict[str, TaskID] = {}
        self.lines = not bar.console.is_terminal
        self.started = time.monotonic()
        self.last_line: dict[str, float] = {}

    def __call__(self, name: str, k: int, n: int) -> None:
        if name not in self.tasks:
            self.tasks[name] = self.bar.add_task(name, total=n)
        self.bar.update(self.tasks[name], completed=k, total=n)
        if self.lines:
            now = time.monotonic()
            if k >= n or now - self.last_line.get(name, -1e9) >= self.LINE_EVERY_S:
                self.last_line[name] = now
                self.bar.console.print(f"{name}: {k}/{n} ({now - self.started:.0f} s)", highlight=False)
