"""Prepare: clips from a source -> a Hugging Face dataset with one row per kept clip.

Frames are resampled onto the clip's 10 Hz pose grid, resized to the model's resolution once, and
stored once per clip as lossless PNGs (the authors' per-window pickles repeat every frame in up to
four windows). Work is saved in parts, each written to a temporary folder and renamed, so a failed
or killed prepare keeps every finished part and a re-run resumes from there.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Protocol, Sequence

import datasets
import numpy as np
import torch
from PIL import Image

from ..model.config import VLAConfig
from ..model.image_processing import resized_size, resize_frames
from .clip import Clip, ClipError
from .windows import WindowSpec, valid_t0_indices

FORMAT_VERSION = 1  # bump when the row layout changes: invalidates every prepared fingerprint


def features(num_cameras: int) -> datasets.Features:
    return datasets.Features(
        {
            "clip_id": datasets.Value("string"),
            "cameras": datasets.Sequence(datasets.Value("string")),
            # N * num_cameras PNGs, time-major: frame i of camera c at index i * num_cameras + c
            "frames": datasets.Sequence(datasets.Image(decode=False)),
            "frame_timestamps": datasets.Array2D((None, num_cameras), "int64"),
            "pose_timestamps": datasets.Sequence(datasets.Value("int64")),
            "xyz": datasets.Array2D((None, 3), "float64"),
            "quat": datasets.Array2D((None, 4), "float64"),
            "coc": datasets.Sequence(datasets.Value("string")),
        }
    )


class ClipSource(Protocol):
    """Where clips come from; ``describe`` is what the fingerprint hashes."""

    def clip_ids(self) -> list[str]: ...

    def load(self, clip_id: str) -> Clip: ...

    def describe(self) -> dict[str, Any]: ...


def _png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)  # fast; PNG stays lossless
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _on_grid(frames: np.ndarray, frame_ts: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The latest frame at or before each grid time (the first frame before the video starts), and
    that frame's own timestamp."""
    idx = np.clip(np.searchsorted(frame_ts, grid, side="right") - 1, 0, len(frames) - 1)
    return frames[idx], frame_ts[idx]


def clip_to_row(clip: Clip, cameras: Sequence[str], size: tuple[int, int], spec: WindowSpec) -> dict[str, Any]:
    """Validate a clip and turn it into a dataset row; raises ClipError with a countable reason."""
    missing = [c for c in cameras if c not in clip.frames]
    if missing:
        raise ClipError(clip.clip_id, ClipError.MISSING_CAMERA, f"{missing} not among {list(clip.frames)}")
    if not (np.isfinite(clip.xyz).all() and np.isfinite(clip.quat).all()):
        raise ClipError(clip.clip_id, ClipError.NON_FINITE_POSES, "xyz or quaternion holds NaN/inf")
    grid = np.asarray(clip.pose_timestamps, np.int64)
    if len(valid_t0_indices(len(grid), spec)) == 0:
        raise ClipError(clip.clip_id, ClipError.TOO_SHORT, f"{len(grid)} poses; one window needs {spec.min_poses}")
    h, w = size
    per_cam, per_cam_ts = [], []
    for cam in cameras:
        frames, ts = _on_grid(np.asarray(clip.frames[cam]), np.asarray(clip.frame_timestamps[cam], np.int64), grid)
        if frames.shape[1:3] != (h, w):
            x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
            frames = resize_frames(x, h, w, quantize=True).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        per_cam.append(frames)
        per_cam_ts.append(ts)
    stacked = np.stack(per_cam, axis=1)  # [N, n_cam, H, W, 3]
    return {
        "clip_id": clip.clip_id,
        "cameras": list(cameras),
        "frames": [{"bytes": _png(f), "path": None} for f in stacked.reshape(-1, h, w, 3)],
        "frame_timestamps": np.stack(per_cam_ts, axis=1),
        "pose_timestamps": grid,
        "xyz": np.asarray(clip.xyz, np.float64),
        "quat": np.asarray(clip.quat, np.float64),
        "coc": [clip.coc.get(int(t), "") for t in grid],
    }


@dataclass
class PrepareSummary:
    fingerprint: str
    kept: int
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_clips: dict[str, str] = field(default_factory=dict)
    bytes_on_disk: int = 0
    seconds: float = 0.0
    reused_parts: int = 0

    def to_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _atomic_save(ds: datasets.Dataset | None, dest: Path, extra: dict[str, Any]) -> None:
    """Save (a part with no kept clip saves only its manifest) to a temporary folder, then rename."""
    tmp = dest.with_name(f".tmp-{dest.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    if ds is not None:
        ds.save_to_disk(str(tmp))
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "flashdrive_part.json").write_text(json.dumps(extra, indent=2))
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)


def prepare(
    source: ClipSource,
    out_dir: str | Path,
    model_cfg: VLAConfig,
    *,
    part_size: int = 16,
    strict: bool = False,
    progress: bool = True,
    num_workers: int = 0,
) -> PrepareSummary:
    """Prepare every clip of ``source`` into ``out_dir/dataset``; reuse what an identical run left."""
    out = Path(out_dir)
    cameras = list(model_cfg.window.cameras)
    size = resized_size(model_cfg.window.image_height, model_cfg.window.image_width, model_cfg.image, model_cfg.vlm.vision)
    spec = WindowSpec.from_config(model_cfg.window)
    ids = source.clip_ids()
    config_fp = _hash({"v": FORMAT_VERSION, "source": source.describe(), "cameras": cameras, "size": size, "ids": ids})
    final = out / "dataset"
    summary_path = out / "summary.json"
    out.mkdir(parents=True, exist_ok=True)
    # one prepare per folder at a time: two jobs started together (a sweep, sft + streaming_ft) wait
    # for the first, then reuse its result instead of racing on the same parts
    with open(out / ".prepare.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if final.is_dir() and summary_path.is_file():
            prev = json.loads(summary_path.read_text())
            if prev.get("config_fingerprint") == config_fp:
                return PrepareSummary(**{k: v for k, v in prev.items() if k != "config_fingerprint"})
        return _prepare_locked(source, out, ids, cameras, size, spec, config_fp, part_size, strict, progress, num_workers)


def _prepare_locked(source, out, ids, cameras, size, spec, config_fp, part_size, strict, progress, num_workers):
    final = out / "dataset"
    summary_path = out / "summary.json"

    datasets.disable_progress_bars()  # ours is the one bar over clips
    t_start = time.perf_counter()
    parts_dir = out / "parts"
    parts_dir.mkdir(parents=True, exist_ok=True)
    skipped: dict[str, str] = {}
    part_paths, reused = [], 0
    chunks = [ids[i : i + part_size] for i in range(0, len(ids), part_size)]
    with _progress(progress, len(ids)) as advance:
        for p, chunk in enumerate(chunks):
            dest = parts_dir / f"part-{p:05d}"
            meta_path = dest / "flashdrive_part.json"
            part_fp = _hash({"config": config_fp, "part": p, "ids": chunk})
            if meta_path.is_file() and json.loads(meta_path.read_text()).get("fingerprint") == part_fp:
                meta = json.loads(meta_path.read_text())
                skipped.update(meta["skipped"])
                part_paths.append(dest)
                reused += 1
                advance(len(chunk))
                continue
            rows, part_skipped = [], {}
            for clip_id, result in _rows(source, chunk, cameras, size, spec, num_workers):
                if isinstance(result, ClipError):
                    if strict:
                        raise ClipError(result.clip_id, result.reason, f"{result.detail} (data.strict=true)") from result
                    part_skipped[clip_id] = result.reason
                else:
                    rows.append(result)
                advance(1)
            ds = datasets.Dataset.from_list(rows, features=features(len(cameras))) if rows else None
            _atomic_save(ds, dest, {"fingerprint": part_fp, "skipped": part_skipped, "kept": len(rows)})
            skipped.update(part_skipped)
            part_paths.append(dest)

    parts = [p for p in part_paths if json.loads((p / "flashdrive_part.json").read_text())["kept"]]
    if not parts:
        raise ValueError(f"prepare kept no clip of {len(ids)}; skipped: {dict(Counter(skipped.values()))}")
    merged = datasets.concatenate_datasets([datasets.load_from_disk(str(p)) for p in parts])
    kept_ids = list(merged["clip_id"])
    fingerprint = _hash({"config": config_fp, "kept": kept_ids})
    _atomic_save(merged, final, {"fingerprint": fingerprint})
    shutil.rmtree(parts_dir, ignore_errors=True)  # everything now lives in the final dataset
    summary = PrepareSummary(
        fingerprint=fingerprint,
        kept=len(kept_ids),
        skipped=dict(Counter(skipped.values())),
        skipped_clips=skipped,
        bytes_on_disk=_dir_bytes(final),
        seconds=time.perf_counter() - t_start,
        reused_parts=reused,
    )
    summary_path.write_text(json.dumps({**summary.to_dict(), "config_fingerprint": config_fp}, indent=2))
    return summary


def _load_row(args: tuple) -> Any:
    source, clip_id, cameras, size, spec = args
    try:
        return clip_to_row(source.load(clip_id), cameras, size, spec)
    except ClipError as err:
        return err


def _rows(source: ClipSource, ids: Sequence[str], cameras, size, spec, num_workers: int):
    """(clip_id, row or ClipError) in order; loading and encoding in ``num_workers`` processes."""
    jobs = [(source, clip_id, cameras, size, spec) for clip_id in ids]
    if num_workers <= 1:
        yield from zip(ids, map(_load_row, jobs))
        return
    import multiprocessing as mp

    with mp.get_context("fork").Pool(num_workers) as pool:  # rendering is numpy: fork is safe and cheap
        yield from zip(ids, pool.imap(_load_row, jobs))


class _progress:
    """A rich progress bar over clips (or nothing), yielding an ``advance(n)`` callable."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total

    def __enter__(self):
        if not self.enabled:
            return lambda n: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        self.bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
        self.bar.__enter__()
        task = self.bar.add_task("prepare clips", total=self.total)
        return lambda n: self.bar.advance(task, n)

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False


def load_prepared(path: str | Path, cameras: Iterable[str] | None = None) -> tuple[datasets.Dataset, dict[str, Any]]:
    """Open ``path/dataset`` with its summary; checks the cameras a model needs are there."""
    path = Path(path)
    final = path / "dataset"
    if not final.is_dir() or not (path / "summary.json").is_file():
        raise FileNotFoundError(f"no prepared dataset at {path} (expected {final} and summary.json); run prepare")
    ds = datasets.load_from_disk(str(final))
    summary = json.loads((path / "summary.json").read_text())
    if cameras is not None and len(ds):
        have = list(ds[0]["cameras"])
        if have != list(cameras):
            raise ValueError(f"prepared dataset {final} has cameras {have}; the model expects {list(cameras)}")
    return ds, summary


class ClipFrames:
    """A clip's stored PNGs, decoded only for the time steps sliced: ``frames[a:b]`` -> [b-a, n_cam, H, W, 3]."""

    def __init__(self, pngs: Sequence[Any], num_cameras: int):
        self.pngs, self.n_cam = pngs, num_cameras

    def __len__(self) -> int:
        return len(self.pngs) // self.n_cam

    def __getitem__(self, index: slice) -> np.ndarray:
        steps = range(len(self))[index]
        return np.stack(
            [np.stack([decode_png(self._bytes(i * self.n_cam + c)) for c in range(self.n_cam)]) for i in steps]
        )

    def _bytes(self, k: int) -> bytes:
        item = self.pngs[k]
        return item["bytes"] if isinstance(item, dict) else item


class PreparedClips:
    """Random access to prepared clips for samplers and DataModules; never mutates the dataset.

    Poses, timestamps and CoC texts of every clip are read once (they are small); frames stay in the
    Arrow table and are decoded per window.
    """

    def __init__(self, ds: datasets.Dataset):
        self.ds = ds
        meta = ds.select_columns(["clip_id", "cameras", "pose_timestamps", "xyz", "quat", "coc", "frame_timestamps"])
        self._rows = [
            {
                "clip_id": r["clip_id"],
                "cameras": list(r["cameras"]),
                "pose_timestamps": np.asarray(r["pose_timestamps"], np.int64),
                "frame_timestamps": np.asarray(r["frame_timestamps"], np.int64),
                "xyz": np.asarray(r["xyz"], np.float64),
                "quat": np.asarray(r["quat"], np.float64),
                "coc": list(r["coc"]),
            }
            for r in meta
        ]
        self._frames = ds.select_columns(["frames"])

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def clip_ids(self) -> list[str]:
        return [r["clip_id"] for r in self._rows]

    @property
    def num_poses(self) -> list[int]:
        return [len(r["pose_timestamps"]) for r in self._rows]

    def row(self, i: int) -> dict[str, Any]:
        r = dict(self._rows[i])
        r["frames"] = ClipFrames(self._frames[i]["frames"], len(r["cameras"]))
        return r
