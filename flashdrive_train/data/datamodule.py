"""Lightning DataModule over a prepared dataset: rollouts for training, fixed windows for evaluation."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
from torch.utils.data import DataLoader, Dataset

from ..model.config import VLAConfig
from .evalset import HELD_OUT, describe
from .prepare import PreparedClips, load_prepared
from .samplers import RolloutBatchSampler, RolloutSample, eval_windows, held_out_split
from .windows import Window, WindowSpec, cut_window, valid_t0_indices


class RolloutDataset(Dataset):
    """Map-style over RolloutSample keys: a sample is its L consecutive windows."""

    def __init__(self, clips: PreparedClips, spec: WindowSpec):
        self.clips, self.spec = clips, spec

    def __getitem__(self, sample: RolloutSample) -> list[Window]:
        row = self.clips.row(sample.clip_index)
        return [cut_window(row, i0, self.spec) for i0 in sample.i0s]

    def window(self, clip_index: int, i0: int) -> Window:
        return cut_window(self.clips.row(clip_index), i0, self.spec)


class RecordingBatchSampler:
    """Passes a batch sampler through, appending every batch's (clip, start, L) keys to a JSON-lines
    file: what a rank actually trained on (``data.record_samples``; checks sharding across ranks)."""

    def __init__(self, inner, path: Path):
        self.inner, self.path = inner, path
        path.parent.mkdir(parents=True, exist_ok=True)

    def __iter__(self):
        for batch in self.inner:
            with self.path.open("a") as f:
                f.write(json.dumps([[int(s.clip_index), int(s.start_i0), int(s.L)] for s in batch]) + "\n")
            yield batch

    def __len__(self) -> int:
        return len(self.inner)

    def __getattr__(self, name: str):  # state_dict, load_state_dict, set_epoch, ...
        return getattr(self.inner, name)


class ResumableLoader(DataLoader):
    """A DataLoader Lightning can checkpoint mid-epoch: it records how many batches were consumed
    and, on restore, its batch sampler skips them (exact resume with ``ckpt_path=...``)."""

    def __iter__(self):
        sampler = self.batch_sampler
        # [epoch, its batches consumed], counted from where a loaded position resumes it; a new
        # iteration starts its own count (the sampler's counter runs ahead with workers)
        self._position = [sampler.epoch, sampler.resume_skip]
        for batch in super().__iter__():
            self._position[1] += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        sampler, position = self.batch_sampler, getattr(self, "_position", None)
        if position is None or position[0] != sampler.epoch:  # this epoch not started: where it will
            return {"epoch": sampler.epoch, "batches_yielded": sampler.resume_skip}
        return {"epoch": position[0], "batches_yielded": position[1]}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.batch_sampler.load_state_dict(state)


class DrivingDataModule(L.LightningDataModule):
    """Rollouts of a prepared dataset for training; fixed held-out windows for evaluation."""

    def __init__(
        self,
        prepared_dir: str | Path,
        model_cfg: VLAConfig,
        collate: Callable[[list[list[Window]]], Any],
        *,
        batch_size: int,
        l_range: tuple[int, int] = (1, 1),
        per_clip_cap: int | None = None,
        val_fraction: float = 0.1,
        seed: int = 0,
        num_workers: int = 0,
        record_samples: str | Path | None = None,
    ):
        super().__init__()
        self.record_samples = Path(record_samples) if record_samples else None
        self.prepared_dir, self.model_cfg, self.collate = Path(prepared_dir), model_cfg, collate
        self.batch_size, self.l_range, self.per_clip_cap = batch_size, tuple(l_range), per_clip_cap
        self.val_fraction, self.seed, self.num_workers = val_fraction, seed, num_workers
        self.spec = WindowSpec.from_config(model_cfg.window)
        self.dataset: RolloutDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        ds, self.summary = load_prepared(self.prepared_dir, cameras=self.model_cfg.window.cameras)
        clips = PreparedClips(ds, self.summary)  # checks the content against summary.json
        self.dataset = RolloutDataset(clips, self.spec)
        self.train_idx, self.val_idx = held_out_split(clips.clip_ids, self.val_fraction, self.seed)

    def train_dataloader(self) -> DataLoader:
        trainer = self.trainer
        sampler = RolloutBatchSampler(
            self.dataset.clips.num_poses,
            self.spec,
            self.batch_size,
            l_range=self.l_range,
            per_clip_cap=self.per_clip_cap,
            seed=self.seed,
            rank=trainer.global_rank if trainer else 0,
            world_size=trainer.world_size if trainer else 1,
            clip_indices=self.train_idx,
        )
        if trainer is not None:
            sampler.set_epoch(trainer.current_epoch)
        if self.record_samples is not None:
            sampler = RecordingBatchSampler(
                sampler, self.record_samples / f"rank{trainer.global_rank if trainer else 0}.jsonl"
            )
        return ResumableLoader(
            self.dataset, batch_sampler=sampler, collate_fn=self.collate, num_workers=self.num_workers
        )

    def held_out(self) -> EvalClips:
        """The held-out split as an evaluation set (``eval_data=held_out``)."""
        self.setup()
        what = describe({"source": HELD_OUT}, len(self.val_idx), len(self.dataset.clips))
        return EvalClips(self.dataset, self.val_idx, what, self.prepared_dir, self.summary.get("fingerprint"))

    def eval_windows(self, max_windows_per_clip: int, stride: int = 5) -> list[Window]:
        return self.held_out().windows(max_windows_per_clip, stride)

    def eval_rollouts(self, max_windows_per_clip: int, steps: int, stride: int = 5) -> list[list[Window]]:
        return self.held_out().rollouts(max_windows_per_clip, steps, stride)

    def held_out_clips(self, steps: int, max_clips: int | None = None) -> list[list[Window]]:
        return self.held_out().clips(steps, max_clips)


class EvalClips:
    """The clips a held-out report scores (``clip_indices`` of ``dataset``), cut as the jobs need
    them: per-clip windows (sft, velocity), rollouts ending at them (drafter) and runs of consecutive
    windows from each clip's start (streaming_ft, eval, closed_loop). ``label`` names the set in
    reports (``data.evalset.describe``)."""

    def __init__(
        self,
        dataset: RolloutDataset,
        clip_indices: Sequence[int],
        label: str,
        where: Path,
        fingerprint: str | None = None,
    ):
        self.dataset, self.clip_indices, self.label, self.where = dataset, list(clip_indices), label, where
        self.fingerprint = fingerprint  # of the prepared folder the clips come from

    def info(self) -> dict[str, Any]:
        """What a result records of the set: its name, clip count, folder and data fingerprint."""
        return {
            "label": self.label,
            "clips": len(self),
            "prepared_dir": str(self.where),
            "fingerprint": self.fingerprint,
        }

    def __len__(self) -> int:
        return len(self.clip_indices)

    @property
    def clip_ids(self) -> list[str]:
        ids = self.dataset.clips.clip_ids
        return [ids[c] for c in self.clip_indices]

    def windows(self, max_windows_per_clip: int, stride: int = 5) -> list[Window]:
        """Up to ``max_windows_per_clip`` windows per clip, ``stride`` t0s apart (``eval_windows``)."""
        return [r[-1] for r in self.rollouts(max_windows_per_clip, 1, stride)]

    def rollouts(self, max_windows_per_clip: int, steps: int, stride: int = 5) -> list[list[Window]]:
        """Per evaluation window, the ``steps`` consecutive windows ending at it (the earlier ones are
        streamed first). The windows are picked as ``windows`` picks them among the t0s with
        ``steps - 1`` valid t0s before them; ``steps=1`` gives ``windows``' windows."""
        if steps < 1:
            raise ValueError(f"eval rollouts: steps must be >= 1, got {steps}")
        keys = eval_windows(
            self.dataset.clips.num_poses,
            self.dataset.spec,
            stride=stride,
            max_per_clip=max_windows_per_clip,
            clip_indices=self.clip_indices,
            history=steps - 1,
        )
        return [[self.dataset.window(c, i) for i in range(i0 - steps + 1, i0 + 1)] for c, i0 in keys]

    def clips(self, steps: int, max_clips: int | None = None) -> list[list[Window]]:
        """Per clip (the first ``max_clips``; None: all), ``steps`` consecutive windows from its first
        valid t0 (what streaming evaluations run through, one clip at a time)."""
        out = []
        for c in self.clip_indices[:max_clips]:
            valid = valid_t0_indices(self.dataset.clips.num_poses[c], self.dataset.spec)
            if len(valid) >= steps:
                out.append([self.dataset.window(c, i0) for i0 in valid[:steps]])
        if not out:
            raise ValueError(
                f"eval: no clip of the {self.label} ({self.where}) holds steps={steps} consecutive windows"
            )
        return out
