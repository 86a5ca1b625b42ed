"""An optional offline cache of captured drafter training blocks, for repeated runs on the same target.

Rows are per rollout sample (clip, first and last t0): the anchors, their tapped-hidden-state contexts
and labels, in a Hugging Face ``datasets`` dataset under ``root/<fingerprint>/shard-*``. The
fingerprint covers everything the features depend on (target checkpoint, taps, context mode, decoding
settings, block and context sizes), so a changed setting starts a new folder instead of reusing stale
features. New rows are written as one shard when ``flush`` is called (temporary folder, then rename:
a killed run leaves no half shard). With an 8-token context a row is small: a 24-token CoC at 5 taps
of 4096 in fp16 is ~8 MB, against hundreds of MB for full-sequence features.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .prepare import load_validated

Key = tuple[str, int, int]


if TYPE_CHECKING:
    import datasets


def fingerprint(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _load_shard(shard: Path) -> datasets.Dataset:
    """One shard, its Arrow buffers validated (a garbage offset would crash the reader on a row)."""
    return load_validated(
        shard,
        f"{shard}: a hidden-state cache shard that",
        "expected the Arrow files the drafter job wrote. It is a cache: delete the shard and its "
        "blocks are captured again",
    )


class HiddenStateCache:
    def __init__(self, root: str | Path, settings: dict[str, Any]):
        self.dir = Path(root) / fingerprint(settings)
        self.rows: dict[Key, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self.new: dict[Key, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        for shard in sorted(self.dir.glob("shard-*")):
            for r in _load_shard(shard).with_format("torch"):
                self.rows[(r["clip_id"], int(r["t_first"]), int(r["t_last"]))] = (
                    r["anchor"],
                    r["context"],
                    r["labels"],
                )
        if not self.dir.is_dir():
            self.dir.mkdir(parents=True)
            (self.dir / "settings.json").write_text(
                json.dumps(settings, indent=2, sort_keys=True, default=str)
            )

    def __len__(self) -> int:
        return len(self.rows) + len(self.new)

    def get(self, key: Key):
        return self.rows.get(key) or self.new.get(key)

    def put(self, key: Key, anchor: torch.Tensor, context: torch.Tensor, labels: torch.Tensor) -> None:
        self.new[key] = (anchor.cpu(), context.cpu(), labels.cpu())

    def flush(self) -> Path | None:
        """Write the rows added since the last flush as a new shard."""
        import datasets  # imported where used: the engine's imports need none of it

        if not self.new:
            return None
        keys = list(self.new)
        ds = datasets.Dataset.from_dict(
            {
                "clip_id": [k[0] for k in keys],
                "t_first": [k[1] for k in keys],
                "t_last": [k[2] for k in keys],
                "anchor": [self.new[k][0].tolist() for k in keys],
                "context": [self.new[k][1].numpy() for k in keys],
                "labels": [self.new[k][2].tolist() for k in keys],
            }
        )
        tmp = self.dir / f".tmp-{uuid.uuid4().hex[:8]}"
        try:
            ds.save_to_disk(str(tmp))
            final = self.dir / f"shard-{len(list(self.dir.glob('shard-*'))):05d}"
            tmp.rename(final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.rows.update(self.new)
        self.new = {}
        return final
