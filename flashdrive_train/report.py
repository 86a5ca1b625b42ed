"""What a run leaves beside its export, written one way by every job: tables (printed to the console
and as markdown), JSON (``result.json`` and the jobs' own tables), and matplotlib figures as PNG; and
how a result is read back by a dotted path (sweep summaries, Optuna-style ``optimized_metric``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESULT = "result.json"  # every job's result, in its run dir: what a sweep summary collects
DPI = 120


@dataclass
class Table:
    """A titled table of already formatted cells. The first ``left`` columns are labels (aligned
    left), the rest are figures (aligned right) on the console and in markdown alike."""

    title: str
    columns: Sequence[str]
    rows: list[Sequence[str]] = field(default_factory=list)
    left: int = 1

    def add_row(self, *cells: str) -> None:
        if len(cells) != len(self.columns):
            raise ValueError(f"table {self.title!r}: {len(cells)} cells for {len(self.columns)} columns")
        self.rows.append(cells)

    def rich(self):
        from rich.table import Table as RichTable

        table = RichTable(title=self.title)
        for i, c in enumerate(self.columns):
            table.add_column(c, justify="left" if i < self.left else "right")
        for row in self.rows:
            table.add_row(*row)
        return table

    def markdown(self) -> str:
        """The table in GitHub markdown, without its title (a document places that itself)."""
        align = "".join("---|" if i < self.left else "---:|" for i in range(len(self.columns)))
        lines = ["| " + " | ".join(self.columns) + " |", "|" + align]
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        return "\n".join(lines)


def show(*items: Table | str, min_width: int | None = None) -> None:
    """Print tables and notes to the console; ``min_width`` keeps wide tables from being truncated in a
    narrow terminal."""
    from rich.console import Console

    console = Console(width=max(Console().width, min_width)) if min_width else Console()
    for item in items:
        console.print(item.rich() if isinstance(item, Table) else item)


def write_markdown(path: Path, *blocks: str) -> Path:
    """A markdown document of ``blocks`` (titles, tables, notes) separated by blank lines."""
    path.write_text("\n\n".join(blocks) + "\n")
    return path


def write_json(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data, indent=2, default=str))
    return path


def subplots(*args: Any, **kwargs: Any):
    """``plt.subplots`` on the non-interactive backend: jobs run headless."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def save_figure(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def value_at(result: Any, path: str) -> Any:
    """``result[a][b]…`` for the dotted path ``a.b…``; None where a part is missing."""
    for part in path.split("."):
        if not isinstance(result, dict) or part not in result:
            return None
        result = result[part]
    return result
