"""A user-given navigation table for PhysicalAI-AV clips (``data.nav_table``): clip id and time ->
navigation text, the instructions the dataset itself does not carry.

The layout follows NVIDIA's navigation annotations (alpamayo-recipes ``data/pai_nav.py``, read from a
JSON list such as alpamayo1.5's ``notebooks/nav_demo_samples.json``): one record per instruction
with ``clip_id`` (the dataset's clip UUID, or this project's id of the clip), ``nav_text`` and the
time in µs on the clip's own timeline, as ``t0_relative`` (NVIDIA's name: what its loader takes as
``t0_us``) or ``t0_us``. A ``.json`` list of such records, a ``.csv`` or a ``.parquet`` table with
those columns are read; other keys (NVIDIA's ``t0``, ``cot``, ``nav_maneuver``) are ignored.

An instruction belongs to the clip's pose nearest its time, within half a pose step; poses without
one have no navigation (no route span), as NVIDIA trains only the annotated times.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

TIME_COLUMNS = ("t0_relative", "t0_us")


def read_nav_table(path: str | Path) -> dict[str, dict[int, str]]:
    """clip id -> {time µs: text}; a missing file, an unknown suffix or a missing column is refused
    naming the file and what was expected."""
    path = Path(path)
    where = f"data.nav_table={str(path)!r}"
    if not path.is_file():
        raise FileNotFoundError(f"{where}: no such file (a .json, .csv or .parquet navigation table)")
    suffix = path.suffix.lower()
    if suffix == ".json":
        records = json.loads(path.read_text())
        if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
            raise ValueError(f"{where}: expected a JSON list of records (NVIDIA's navigation annotations)")
        table = pd.DataFrame.from_records(records)
    elif suffix == ".csv":
        table = pd.read_csv(path, dtype={"clip_id": str, "nav_text": str})
    elif suffix == ".parquet":
        table = pd.read_parquet(path)
    else:
        raise ValueError(f"{where}: expected a .json, .csv or .parquet file, got {suffix or 'no suffix'}")
    time = next((c for c in TIME_COLUMNS if c in table.columns), None)
    missing = [c for c in ("clip_id", "nav_text") if c not in table.columns]
    missing += [] if time else ["t0_relative"]
    if missing:
        raise ValueError(
            f"{where}: no column {', '.join(missing)}; expected clip_id, nav_text and the time in µs as "
            f"t0_relative or t0_us (columns: {', '.join(map(str, table.columns))})"
        )
    out: dict[str, dict[int, str]] = {}
    for clip_id, t, text in zip(table["clip_id"], table[time], table["nav_text"], strict=True):
        if pd.isna(text):
            continue
        out.setdefault(str(clip_id), {})[int(t)] = str(text)
    return out


def nav_on_poses(entries: dict[int, str], pose_timestamps: np.ndarray, step_us: int) -> dict[int, str]:
    """The table's instructions of one clip on its poses: each on the nearest pose within half a step."""
    poses = np.asarray(pose_timestamps, np.int64)
    out: dict[int, str] = {}
    for t, text in sorted(entries.items()):
        if len(poses):
            nearest = int(poses[np.argmin(np.abs(poses - t))])
            if abs(nearest - t) * 2 <= step_us:
                out[nearest] = text
    return out
