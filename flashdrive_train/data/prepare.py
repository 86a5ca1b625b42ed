"""Prepare: clips from a source -> a Hugging Face dataset with one row per kept clip.

Frames are resampled onto the clip's 10 Hz pose grid, resized to the model's resolution once, and
stored once per clip as lossless PNGs (the authors' per-window pickles repeat every frame in up to
four windows). Work is saved in parts, each written to a temporary folder and renamed, so a failed
or killed prepare keeps every finished part and a re-run resumes from there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from ..files import CorruptFileError, atomic_write_text, read_json_object
from ..model.config import VLAConfig
from ..model.image_processing import resized_size
from ..progress import counting
from .clip import ClipError, ClipSource
from .png_check import damaged_frames
from .prepare_workers import load_rows
from .prepared_folder import SETTINGS, SUMMARY, check_folder, read_record, remove_ours, write_lock
from .sources import make_source
from .windows import WindowSpec

# bump when the row layout or what a folder records changes: invalidates every prepared fingerprint
# (2: settings.json, the window spec in every fingerprint, a content checksum in summary.json; 3: frames
# resized through the processor's uint8 path, model.image_processing.resize_frames; 4: a nav_text column)
FORMAT_VERSION = 4


if TYPE_CHECKING:
    import datasets


def features(num_cameras: int) -> datasets.Features:
    import datasets  # imported where used: the engine's imports need none of it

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
            # the navigation instruction per pose (null where it has none); null for a clip without any
            "nav_text": datasets.Sequence(datasets.Value("string")),
        }
    )


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@dataclass
class PrepareSummary:
    fingerprint: str
    kept: int
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_clips: dict[str, str] = field(default_factory=dict)
    bytes_on_disk: int = 0
    seconds: float = 0.0
    reused_parts: int = 0
    config_fingerprint: str = ""  # of the settings that shaped the data (settings.json)
    content_checksum: str = ""  # of the clips' poses, timestamps, cameras and CoC texts, checked on load

    def to_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


@dataclass(frozen=True)
class PrepareSettings:
    """Everything that shapes a prepared folder: the source (its own settings and the clip ids), the
    cameras and image size frames are stored at, and the window shape (which clips are too short;
    which frames the synthetic world renders). ``fingerprint`` names the folder and is checked on reuse."""

    source: dict[str, Any]
    clip_ids: tuple[str, ...]
    cameras: tuple[str, ...]
    size: tuple[int, int]
    window: dict[str, int]

    @classmethod
    def of(cls, source: ClipSource, model_cfg: VLAConfig) -> PrepareSettings:
        win = model_cfg.window
        size = resized_size(win.image_height, win.image_width, model_cfg.image, model_cfg.vlm.vision)
        spec = WindowSpec.from_config(win)
        return cls(
            source.describe(),
            tuple(source.clip_ids()),
            tuple(win.cameras),
            tuple(size),
            dataclasses.asdict(spec),
        )

    @property
    def spec(self) -> WindowSpec:
        return WindowSpec(**self.window)

    def to_dict(self) -> dict[str, Any]:
        """What settings.json records: the clip ids by count and hash (the real dataset has 300k)."""
        ids = {"count": len(self.clip_ids), "sha256": _hash(list(self.clip_ids))}
        return {
            "format": FORMAT_VERSION,
            "source": self.source,
            "clip_ids": ids,
            "cameras": list(self.cameras),
            "size": list(self.size),
            "window": self.window,
        }

    @property
    def fingerprint(self) -> str:
        return _hash(self.to_dict())

    def default_dir(self, root: str | Path) -> Path:
        """``root/<source>-<fingerprint>``: jobs and ``prepare`` with the same settings meet here."""
        return Path(root) / f"{self.source.get('source', 'clips')}-{self.fingerprint}"


def _atomic_save(ds: datasets.Dataset | None, dest: Path, extra: dict[str, Any]) -> None:
    """Save (a part with no kept clip saves only its manifest) to a temporary folder, then rename."""
    tmp = dest.with_name(f".tmp-{dest.name}")
    remove_ours(tmp)
    if ds is not None:
        ds.save_to_disk(str(tmp))
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "flashdrive_part.json").write_text(json.dumps(extra, indent=2))
    remove_ours(dest)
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
    settings: PrepareSettings | None = None,
    cache: bool = False,
) -> PrepareSummary:
    """Prepare every clip of ``source`` into ``out_dir/dataset``; reuse what an identical run left.

    ``out_dir`` must be new, empty or a folder prepare wrote for the same settings (its
    settings.json): anything else is refused before a file is written, and nothing prepare did not
    write is ever deleted (``prepared_folder``). ``settings``: ``PrepareSettings.of(source, model_cfg)``
    when the caller has it. ``cache``: ``out`` is the project's cache folder for these settings, so a
    damaged record in it is rebuilt rather than named for the user to clear.
    """
    out = Path(out_dir)
    settings = settings or PrepareSettings.of(source, model_cfg)
    config_fp = settings.fingerprint
    check_folder(out, config_fp, cache=cache)  # before anything is written
    done = _complete(out, config_fp, cache=cache, locked=False)
    if done is not None:  # read without the write lock: a complete read-only cache is usable
        return done
    out.mkdir(parents=True, exist_ok=True)
    with write_lock(out):
        check_folder(out, config_fp, cache=cache, locked=True)  # what the prepare we waited for left
        settings_path = out / SETTINGS
        if not settings_path.is_file():  # new, or a damaged one of the cache deleted
            # whole or absent: another job checks it without the lock (a complete read-only cache)
            record = {**settings.to_dict(), "fingerprint": config_fp}
            atomic_write_text(settings_path, json.dumps(record, indent=2))
        done = _complete(out, config_fp, cache=cache, locked=True)
        if done is not None:
            return done
        return _prepare_locked(source, out, settings, part_size, strict, progress, num_workers)


def _complete(out: Path, config_fp: str, *, cache: bool, locked: bool) -> PrepareSummary | None:
    """The summary of a finished prepare of these settings in ``out``, else None (a damaged record in
    the cache counts as unfinished: ``read_record``)."""
    final, summary_path = out / "dataset", out / SUMMARY
    if not final.is_dir():
        return None
    recorded = read_record(out / SETTINGS, "prepare's settings record", out, cache=cache, locked=locked)
    if recorded is None or recorded.get("fingerprint") != config_fp:
        return None
    prev = read_record(summary_path, "prepare's summary", out, cache=cache, locked=locked)
    if prev is None or prev.get("config_fingerprint") != config_fp:
        return None
    meta = read_record(final / "flashdrive_part.json", "prepare's manifest", out, cache=cache, locked=locked)
    if meta is None or meta.get("fingerprint") != prev.get("fingerprint"):
        return None
    try:
        return PrepareSummary(**prev)
    except TypeError as err:
        raise CorruptFileError(f"{summary_path}: {err}; expected prepare's summary") from None


def prepare_configured(
    data_cfg: Mapping[str, Any], model_cfg: VLAConfig, *, progress: bool = True
) -> tuple[Path, PrepareSummary]:
    """``cfg.data`` prepared for ``model_cfg``: what the ``prepare`` job and every training job run,
    so that ``prepare`` and then a job with the same settings prepare once. The folder is
    ``data.prepared_dir`` when set, else ``data.prepared_root/<source>-<fingerprint>``. Bad input
    (no ``data.root``, a dataset without the model's cameras, an unknown clip id, a folder holding
    other files) fails here, before anything is written."""
    spec = WindowSpec.from_config(model_cfg.window)
    source = make_source(data_cfg, model_cfg.window.cameras, spec)
    settings = PrepareSettings.of(source, model_cfg)
    cache = not data_cfg.get("prepared_dir")
    if not cache:
        out = Path(data_cfg["prepared_dir"])
    elif data_cfg.get("prepared_root"):
        out = settings.default_dir(data_cfg["prepared_root"])
    else:
        raise ValueError(
            "data.prepared_dir and data.prepared_root are both unset: set one (conf/data/*.yaml sets "
            "prepared_root: ${paths.cache_dir}/prepared)"
        )
    summary = prepare(
        source,
        out,
        model_cfg,
        part_size=data_cfg.get("part_size", 16),
        strict=data_cfg.get("strict", False),
        progress=progress,
        num_workers=data_cfg.get("prepare_workers", 0),
        settings=settings,
        cache=cache,
    )
    return out, summary


def _dataset_fingerprint(final: Path) -> str | None:
    meta = final / "flashdrive_part.json"
    return read_json_object(meta, "prepare's manifest").get("fingerprint") if meta.is_file() else None


def _prepare_locked(source, out, settings, part_size, strict, progress, num_workers) -> PrepareSummary:
    import datasets  # imported where used: the engine's imports need none of it

    final = out / "dataset"
    summary_path = out / "summary.json"
    config_fp = settings.fingerprint

    datasets.disable_progress_bars()  # ours is the one bar over clips
    t_start = time.perf_counter()
    parts_dir = out / "parts"
    written = _write_parts(source, out, settings, part_size, strict, progress, num_workers)
    part_paths, skipped, reused = written

    parts = [p for p in part_paths if json.loads((p / "flashdrive_part.json").read_text())["kept"]]
    if not parts:
        raise _none_kept(settings, skipped)
    merged = datasets.concatenate_datasets([datasets.load_from_disk(str(p)) for p in parts])
    kept_ids = list(merged["clip_id"])
    fingerprint = _hash({"config": config_fp, "kept": kept_ids})
    checksum = content_checksum(_read_meta(merged))
    _atomic_save(merged, final, {"fingerprint": fingerprint})
    del merged  # its arrow files are the parts', removed next
    for p in part_paths:  # everything now lives in the final dataset
        remove_ours(p)
    if not any(parts_dir.iterdir()):
        parts_dir.rmdir()
    summary = PrepareSummary(
        fingerprint=fingerprint,
        kept=len(kept_ids),
        skipped=dict(Counter(skipped.values())),
        skipped_clips=skipped,
        bytes_on_disk=_dir_bytes(final),
        seconds=time.perf_counter() - t_start,
        reused_parts=reused,
        config_fingerprint=config_fp,
        content_checksum=checksum,
    )
    tmp = summary_path.with_name(".tmp-summary.json")
    tmp.write_text(json.dumps(summary.to_dict(), indent=2))
    tmp.rename(summary_path)
    return summary


def _write_parts(
    source, out: Path, settings, part_size: int, strict: bool, progress: bool, num_workers: int
) -> tuple[list[Path], dict[str, str], int]:
    """Every part of ``part_size`` clips under ``out/parts``, each reused when its manifest matches:
    (the parts' folders, clip id -> why it was skipped, how many parts were reused)."""
    import datasets  # imported where used: the engine's imports need none of it

    ids, cameras, size, spec, config_fp = (
        list(settings.clip_ids),
        settings.cameras,
        settings.size,
        settings.spec,
        settings.fingerprint,
    )
    parts_dir = out / "parts"
    parts_dir.mkdir(parents=True, exist_ok=True)
    skipped: dict[str, str] = {}
    part_paths, reused = [], 0
    chunks = [ids[i : i + part_size] for i in range(0, len(ids), part_size)]
    with counting("prepare clips", len(ids), unit="clips", enabled=progress) as advance:
        for p, chunk in enumerate(chunks):
            dest = parts_dir / f"part-{p:05d}"
            meta_path = dest / "flashdrive_part.json"
            part_fp = _hash({"config": config_fp, "part": p, "ids": chunk})
            meta = read_record(meta_path, "prepare's part manifest", out, cache=True, locked=True)
            if meta is not None and meta.get("fingerprint") == part_fp:  # a damaged one is redone
                skipped.update(meta["skipped"])
                part_paths.append(dest)
                reused += 1
                advance(len(chunk))
                continue
            rows, part_skipped = [], {}
            for clip_id, result in load_rows(source, chunk, cameras, size, spec, num_workers):
                if isinstance(result, ClipError):
                    if strict:
                        raise ClipError(
                            result.clip_id, result.reason, f"{result.detail} (data.strict=true)"
                        ) from result
                    part_skipped[clip_id] = result.reason
                    _report_skip(result, progress)
                else:
                    rows.append(result)
                advance(1)
            ds = datasets.Dataset.from_list(rows, features=features(len(cameras))) if rows else None
            _atomic_save(ds, dest, {"fingerprint": part_fp, "skipped": part_skipped, "kept": len(rows)})
            skipped.update(part_skipped)
            part_paths.append(dest)
    return part_paths, skipped, reused


def _none_kept(settings, skipped: dict[str, str]) -> ValueError:
    """Prepare kept no clip: the reasons counted, and for too-short clips what a window needs."""
    ids, spec = list(settings.clip_ids), settings.spec
    counts = dict(Counter(skipped.values()))
    hint = (
        f"; a window of model.window (num_frames={spec.num_frames}, "
        f"num_history_steps={spec.num_history_steps}, "
        f"num_future_steps={spec.num_future_steps}) needs {spec.min_poses} poses "
        f"({spec.min_poses * spec.step_us / 1e6:.1f} s) per clip"
        if ClipError.TOO_SHORT in counts
        else ""
    )
    return ValueError(f"prepare kept no clip of {len(ids)} from {settings.source}; skipped: {counts}{hint}")


def _report_skip(err: ClipError, progress: bool) -> None:
    if progress:
        from rich.console import Console

        Console(stderr=True).print(f"[yellow]skipped[/yellow] {err}", highlight=False)


def load_prepared(
    path: str | Path, cameras: Iterable[str] | None = None, config_fingerprint: str | None = None
) -> tuple[datasets.Dataset, dict[str, Any]]:
    """Open ``path/dataset`` with its summary. Checks that the dataset is the one the summary records
    (and, given ``config_fingerprint``, prepared for those settings) and has the cameras a model needs;
    ``PreparedClips(ds, summary)`` then checks the content against the summary's checksum."""
    path = Path(path)
    final = path / "dataset"
    summary_path = path / "summary.json"
    if not final.is_dir() or not summary_path.is_file():
        raise FileNotFoundError(
            f"no prepared dataset at {path} (expected {final} and summary.json); run prepare"
        )
    summary = read_json_object(summary_path, f"prepare's summary; delete {path} and prepare again")
    if config_fingerprint is not None and summary.get("config_fingerprint") != config_fingerprint:
        raise ValueError(
            f"{summary_path}: config_fingerprint {summary.get('config_fingerprint')} is not the one "
            f"of these settings ({config_fingerprint}); prepare them into their own folder"
        )
    recorded = _dataset_fingerprint(final)
    if recorded != summary.get("fingerprint"):
        raise ValueError(
            f"{final / 'flashdrive_part.json'}: fingerprint {recorded} is not the "
            f"{summary.get('fingerprint')} "
            f"of {summary_path}: the dataset was replaced or damaged; delete {path} and prepare again"
        )
    ds = load_validated(
        final,
        f"{_arrow_files_of(final)}: the prepared dataset",
        f"expected the Arrow files prepare wrote. Delete {path} and prepare again",
    )
    if cameras is not None and len(ds):
        have = list(ds[0]["cameras"])
        if have != list(cameras):
            raise ValueError(
                f"prepared dataset {final} has cameras {have}; the model expects {list(cameras)}"
            )
    return ds, summary


def load_validated(folder: Path, what: str, remedy: str) -> datasets.Dataset:
    """``datasets.load_from_disk(folder)`` with its Arrow buffers validated (offsets and lengths in
    bounds, strings UTF-8; ~1 ms for 192 clips), so damaged buffers fail here as a ``CorruptFileError``
    ("<what> does not load (...); <remedy>") instead of crashing the process when a row is read."""
    import datasets  # imported where used: the engine's imports need none of it

    try:
        ds = datasets.load_from_disk(str(folder))
        ds.data.table.validate(full=True)
    except Exception as err:
        raise CorruptFileError(f"{what} does not load ({type(err).__name__}: {err}); {remedy}") from err
    return ds


def _arrow_files_of(final: Path) -> str:
    """The dataset's Arrow file(s), for messages: the file when there is one."""
    files = sorted(final.glob("data-*.arrow"))
    return str(files[0]) if len(files) == 1 else f"{final} ({len(files)} Arrow files)"


class ClipFrames:
    """A clip's stored PNGs, decoded only for the steps sliced: ``frames[a:b]`` -> [b-a, n_cam, H, W, 3].

    ``cameras``, ``folder`` (the dataset's) and ``redo`` (what to do) only word the error of a frame that
    does not decode."""

    def __init__(
        self,
        pngs: Sequence[Any],
        num_cameras: int,
        clip_id: str = "",
        cameras: Sequence[str] = (),
        folder: str = "",
        redo: str = "prepare again",
    ):
        self.pngs, self.n_cam, self.clip_id = pngs, num_cameras, clip_id
        self.cameras, self.folder, self.redo = tuple(cameras), folder, redo

    def __len__(self) -> int:
        return len(self.pngs) // self.n_cam

    def __getitem__(self, index: slice) -> np.ndarray:
        steps = range(len(self))[index]
        return np.stack(
            [np.stack([self._decode(i * self.n_cam + c) for c in range(self.n_cam)]) for i in steps]
        )

    def _decode(self, k: int) -> np.ndarray:
        item = self.pngs[k]
        try:
            return decode_png(item["bytes"] if isinstance(item, dict) else item)
        except Exception as err:  # PIL's errors name no clip
            raise CorruptFileError(
                f"prepared clip {self.clip_id}: frame {k // self.n_cam} of camera {k % self.n_cam} does not "
                f"decode ({self._camera_name(k % self.n_cam)}{type(err).__name__}: {err}); "
                f"the prepared dataset {self.folder or '(in memory)'} is damaged: {self.redo}"
            ) from err

    def _camera_name(self, c: int) -> str:
        return f"{self.cameras[c]}; " if c < len(self.cameras) else ""


_META = ("clip_id", "cameras", "pose_timestamps", "xyz", "quat", "coc", "nav_text", "frame_timestamps")


def _read_meta(ds: datasets.Dataset) -> list[dict[str, Any]]:
    return [
        {
            "clip_id": r["clip_id"],
            "cameras": list(r["cameras"]),
            "pose_timestamps": np.asarray(r["pose_timestamps"], np.int64),
            "frame_timestamps": np.asarray(r["frame_timestamps"], np.int64),
            "xyz": np.asarray(r["xyz"], np.float64),
            "quat": np.asarray(r["quat"], np.float64),
            "coc": list(r["coc"]),
            "nav_text": None if r["nav_text"] is None else list(r["nav_text"]),
        }
        for r in ds.select_columns(list(_META))
    ]


def content_checksum(rows: Sequence[Mapping[str, Any]]) -> str:
    """sha256 of every clip's id, cameras, timestamps, poses, CoC and navigation texts. Not the frames:
    each PNG carries its own CRCs, which ``PreparedClips`` checks (``png_check``) without hashing."""
    h = hashlib.sha256()
    for r in rows:
        nav = r.get("nav_text")
        nav = None if nav is None else list(nav)
        h.update(json.dumps([r["clip_id"], list(r["cameras"]), list(r["coc"]), nav]).encode())
        for key in ("pose_timestamps", "frame_timestamps", "xyz", "quat"):
            a = np.ascontiguousarray(r[key])
            h.update(f"{key}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()[:16]


class PreparedClips:
    """Random access to prepared clips for samplers and DataModules; never mutates the dataset.

    Poses, timestamps and CoC texts of every clip are read once (they are small) and, given the
    folder's ``summary``, checked against its content checksum, and every stored frame against its PNG
    CRCs; frames stay in the Arrow table and are decoded per window.
    """

    def __init__(self, ds: datasets.Dataset, summary: Mapping[str, Any] | None = None):
        self.ds, self.folder = ds, _where(ds)
        # what to do about damage: prepare writes <prepared folder>/dataset
        self.redo = (
            f"delete {Path(self.folder).parent} and prepare again" if ds.cache_files else "prepare again"
        )
        try:
            self._rows = _read_meta(ds)
        except Exception as err:  # Arrow data that validated but does not read back as rows
            raise CorruptFileError(
                f"prepared dataset {self.folder}: its rows do not read ({type(err).__name__}: {err}); "
                f"{self.redo}"
            ) from err
        if summary is not None:
            want, got = summary.get("content_checksum"), content_checksum(self._rows)
            if want != got:
                raise CorruptFileError(
                    f"prepared dataset {self.folder}: content checksum {got} is not the {want} its "
                    "summary.json recorded (poses, timestamps or CoC texts changed since prepare); "
                    f"{self.redo}"
                )
            self._check_frames()
        self._frames = ds.select_columns(["frames"])

    def _check_frames(self) -> None:
        """Every stored frame's PNG chunk CRCs (``png_check``), so a damaged frame stops the job before
        training instead of in the evaluation after it (~0.5 s for the default 192 clips)."""
        bad = []
        for r, k, what in damaged_frames(self.ds):
            clip, cams = self._rows[r]["clip_id"], self._rows[r]["cameras"]
            bad.append(f"clip {clip} frame {k // len(cams)} of camera {cams[k % len(cams)]}: {what}")
        if bad:
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            raise CorruptFileError(
                f"prepared dataset {self.folder}: {len(bad)} stored frame(s) damaged "
                f"({'; '.join(bad[:5])}{more}); expected the PNGs prepare wrote: {self.redo}"
            )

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
        r["frames"] = ClipFrames(
            self._frames[i]["frames"], len(r["cameras"]), r["clip_id"], r["cameras"], self.folder, self.redo
        )
        return r


def _where(ds: datasets.Dataset) -> str:
    files = [f.get("filename", "") for f in ds.cache_files]
    return str(Path(files[0]).parent) if files and files[0] else "(in memory)"
