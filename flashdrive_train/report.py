"""What a run leaves beside its export, written one way by every job: tables (printed to the console
and as markdown), JSON (``result.json`` and the jobs' own tables), and matplotlib figures as PNG; and
how a result is read back by a dotted path (sweep summaries, Optuna-style ``optimized_metric``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Sequence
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
    """A markdown document of ``blocks`` (titles, tables, notes) separated by blank lines, whole or not
    at all (``files.atomic_write_text``)."""
    from .files import atomic_write_text

    return atomic_write_text(path, "\n\n".join(blocks) + "\n")


class NonFiniteMetricError(ValueError):
    """An evaluation gave a NaN/inf metric that is not undefined by design (e.g. it scored nothing)."""


def non_finite(data: Any, prefix: str = "") -> dict[str, float]:
    """Every NaN/inf float in nested dicts and lists, by dotted path (a list item as ``key.i``)."""
    if isinstance(data, dict):
        return {p: x for k, v in data.items() for p, x in non_finite(v, f"{prefix}{k}.").items()}
    if isinstance(data, (list, tuple)):
        return {p: x for i, v in enumerate(data) for p, x in non_finite(v, f"{prefix}{i}.").items()}
    return {prefix[:-1]: data} if isinstance(data, float) and not math.isfinite(data) else {}


def check_finite(metrics: dict[str, Any], what: str, undefined_ok: Collection[str] = ()) -> None:
    """Refuse NaN/inf metrics, naming each, except the dotted paths in ``undefined_ok`` (figures a job
    leaves NaN on purpose, e.g. a standard error over one clip): a mean over nothing is an error."""
    bad = {p: x for p, x in non_finite(metrics).items() if p not in undefined_ok}
    if bad:
        raise NonFiniteMetricError(
            f"{what}: non-finite {', '.join(f'{p}={x}' for p, x in bad.items())}; "
            "nothing exported, no result.json (an evaluation over no held-out data? check data.val_fraction, "
            "data.num_clips and the eval settings)"
        )


def pm(value: float, se: float, sign: str = "") -> str:
    """``value ± se`` to 3 decimals (the error left out where undefined: below 2 clips)."""
    return f"{value:{sign}.3f}" + (f" ± {se:.3f}" if math.isfinite(se) else "")


def write_json(path: Path, data: Any) -> Path:
    """``data`` as JSON in ``path``, whole or not at all (``files.atomic_write_text``)."""
    from .files import atomic_write_text

    return atomic_write_text(path, json.dumps(data, indent=2, default=str))


def subplots(*args: Any, **kwargs: Any):
    """``plt.subplots`` on the non-interactive backend: jobs run headless."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def save_figure(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from .files import atomic_write

    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=DPI, format=Path(path).suffix.lstrip(".") or "png"))
    plt.close(fig)
    return Path(path)


def value_at(result: Any, path: str) -> Any:
    """``result[a][b]…`` for the dotted path ``a.b…``; None where a part is missing."""
    for part in path.split("."):
        if not isinstance(result, dict) or part not in result:
            return None
        result = result[part]
    return result
