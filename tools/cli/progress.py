"""Rich progress bars for the library's ``progress(name, k, n)`` callbacks, and wide tables (the CLI owns
the terminal)."""
from __future__ import annotations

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
    """Adapter from progress(name, k, n) callbacks to one rich bar per stage."""

    def __init__(self, bar: Progress) -> None:
        self.bar = bar
        self.tasks: dict[str, TaskID] = {}

    def __call__(self, name: str, k: int, n: int) -> None:
        if name not in self.tasks:
            self.tasks[name] = self.bar.add_task(name, total=n)
        self.bar.update(self.tasks[name], completed=k, total=n)
