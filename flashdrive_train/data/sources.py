"""Clip sources for prepare: the synthetic world and a local PhysicalAI-AV copy, picked by ``data.source``."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .clip import Clip, ClipSource
from .windows import WindowSpec


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


class SyntheticSource:
    """``spec``: the window shape the clips are prepared for; only frames such windows read are rendered."""

    def __init__(
        self,
        num_clips: int,
        seed: int,
        world: Mapping[str, Any] | None = None,
        spec: WindowSpec | None = None,
    ):
        from .world import SyntheticWorldConfig

        self.world = SyntheticWorldConfig(**dict(world or {}))
        self.seeds = {f"synth-{seed + i:06d}": seed + i for i in range(num_clips)}
        self.spec = spec

    def clip_ids(self) -> list[str]:
        return list(self.seeds)

    def load(self, clip_id: str) -> Clip:
        from .world import generate_clip

        return generate_clip(self.seeds[clip_id], self.world, self.spec)

    def describe(self) -> dict[str, Any]:
        from .world import WORLD_VERSION

        return {
            "source": "synthetic",
            "version": WORLD_VERSION,
            "world": dataclasses.asdict(self.world),  # every data.world setting, defaults included
            "seeds": list(self.seeds.values()),
            "rendered_for": self.spec and dataclasses.asdict(self.spec),
        }


class PhysicalAIAVSource:
    """Clips of a local PhysicalAI-AV copy; refuses, on construction, a copy without ``cameras`` or
    an id in ``clip_ids`` that its clip_index does not hold."""

    def __init__(
        self,
        root: str | Path,
        cameras: Sequence[str],
        clip_ids: Sequence[str] | None = None,
        max_clips: int | None = None,
        nav_table: str | Path | None = None,
    ):
        """``nav_table``: a navigation table (``nav_table.read_nav_table``) whose instructions the clips
        carry; None: the clips have no navigation."""
        from . import physical_ai_av as pai
        from .nav_table import read_nav_table

        self.root = pai.resolve_root(root)
        self.cameras = list(cameras)
        listed = pai.list_clips(self.root, valid_only=False)
        if clip_ids:
            unknown = sorted(set(clip_ids) - set(listed) - set(pai.list_clip_uuids(self.root)))
            if unknown:
                raise ValueError(
                    f"data.clip_ids: {unknown[:5]}{' …' if len(unknown) > 5 else ''} not in "
                    f"{self.root / 'clip_index.parquet'}"
                )
            ids = list(clip_ids)
        else:
            ids = pai.list_clips(self.root)
        self.ids = ids[:max_clips] if max_clips else ids
        pai.check_cameras(self.root, self.cameras, self.ids)
        self.nav_table = None if nav_table is None else Path(nav_table)
        self.nav = read_nav_table(self.nav_table) if self.nav_table is not None else {}

    def clip_ids(self) -> list[str]:
        return self.ids

    def load(self, clip_id: str) -> Clip:
        from .nav_table import nav_on_poses
        from .physical_ai_av import GRID_US, read_clip

        clip = read_clip(self.root, clip_id, self.cameras)
        entries = self.nav.get(clip_id) or self.nav.get(clip.clip_id)  # the UUID or the project's id
        if entries:
            clip.nav = nav_on_poses(entries, clip.pose_timestamps, GRID_US)
        return clip

    def describe(self) -> dict[str, Any]:
        from .physical_ai_av import GRID_US

        # the clip ids (data.clip_ids / max_clips) are fingerprinted beside this, by PrepareSettings
        return {
            "source": "physical_ai_av",
            "root": str(self.root.resolve()),
            "cameras": self.cameras,
            "grid_us": GRID_US,
            # the table by content: an edited table is other data
            "nav_table": self.nav_table and {"path": str(self.nav_table.resolve()), "sha256": _sha(self.nav)},
        }


def make_source(
    data_cfg: Mapping[str, Any], cameras: Sequence[str], spec: WindowSpec | None = None
) -> ClipSource:
    """``spec``: the windows the clips are prepared for (the synthetic world renders only their frames)."""
    kind = data_cfg.get("source")
    if kind == "synthetic":
        return SyntheticSource(data_cfg["num_clips"], data_cfg["seed"], data_cfg.get("world"), spec)
    if kind == "physical_ai_av":
        root = data_cfg.get("root")
        if not root or not Path(root).exists():
            raise FileNotFoundError(
                f"data.root={root!r}: point it at a local PhysicalAI-AV copy, "
                "e.g. data.root=/datasets/PhysicalAI-AV"
            )
        return PhysicalAIAVSource(
            root, cameras, data_cfg.get("clip_ids"), data_cfg.get("max_clips"), data_cfg.get("nav_table")
        )
    raise ValueError(f"data.source={kind!r}; expected 'synthetic' or 'physical_ai_av'")
