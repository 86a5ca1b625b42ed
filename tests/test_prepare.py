"""prepare: clips -> one dataset row per kept clip; bad clips counted by reason; resumable parts."""

import dataclasses
import json
import multiprocessing as mp
import os
import pickle
import signal
import traceback

import datasets
import numpy as np
import pytest
from helpers.pai import smooth_clip, truncate_video

from flashdrive_train.data import physical_ai_av_writer as writer
from flashdrive_train.data.clip import Clip, ClipError
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.data.prepare import (
    PreparedClips,
    PrepareSettings,
    load_prepared,
    prepare,
    prepare_configured,
)
from flashdrive_train.data.sources import PhysicalAIAVSource, SyntheticSource, make_source
from flashdrive_train.data.windows import WindowSpec, cut_window
from flashdrive_train.model.cameras import CAMERAS
from flashdrive_train.model.presets import load_preset

CFG = load_preset("tiny")
CAMS = list(CFG.window.cameras)


def fake_clip(clip_id: str, n: int = 90, size: int = 64, seed: int = 0) -> Clip:
    rng = np.random.default_rng(seed)
    ts = np.arange(n, dtype=np.int64) * 100_000
    yaw = np.linspace(0, 0.3, n)
    xyz = np.stack([np.cumsum(np.cos(yaw)), np.cumsum(np.sin(yaw)), np.zeros(n)], 1)
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    frames = {c: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for c in CAMS}
    coc = {int(t): f"step {i}" for i, t in enumerate(ts)}
    return Clip(clip_id, frames, {c: ts.copy() for c in CAMS}, ts, xyz, quat, coc)


class FakeSource:
    def __init__(self, clips: dict, fail_at: str | None = None):
        self.clips, self.fail_at, self.loads = clips, fail_at, []

    def clip_ids(self):
        return list(self.clips)

    def load(self, clip_id):
        self.loads.append(clip_id)
        if clip_id == self.fail_at:
            raise RuntimeError("killed")
        clip = self.clips[clip_id]
        if isinstance(clip, Exception):
            raise clip
        return clip

    def describe(self):
        return {"fake": sorted(self.clips)}


def bad_clips():
    short = fake_clip("short", n=40)
    no_cam = fake_clip("no-cam")
    del no_cam.frames[CAMS[2]]
    nan = fake_clip("nan")
    nan.xyz[50, 0] = np.nan
    return {
        "short": short,
        "no-cam": no_cam,
        "nan": nan,
        "corrupt": ClipError("corrupt", ClipError.CORRUPT_VIDEO, "x"),
    }


def test_rows_and_skip_reasons(tmp_path):
    good = {f"c{i}": fake_clip(f"c{i}", seed=i) for i in range(3)}
    src = FakeSource({**good, **bad_clips()})
    s = prepare(src, tmp_path, CFG, part_size=3, progress=False)
    assert s.kept == 3
    assert s.skipped == {"too_short": 1, "missing_camera": 1, "non_finite_poses": 1, "corrupt_video": 1}
    assert s.skipped_clips["no-cam"] == "missing_camera"
    ds, summary = load_prepared(tmp_path, cameras=CAMS)
    assert summary["fingerprint"] == s.fingerprint and len(ds) == 3
    clips = PreparedClips(ds)
    assert clips.clip_ids == ["c0", "c1", "c2"] and clips.num_poses == [90, 90, 90]
    # frames are stored once per clip and come back exactly (PNG is lossless)
    w = cut_window(clips.row(1), 20, WindowSpec.from_config(CFG.window))
    for v, cam in enumerate(CAMS):
        np.testing.assert_array_equal(w.frames[v], good["c1"].frames[cam][17:21])
    assert w.coc == "step 20"


def test_strict_names_the_clip(tmp_path):
    src = FakeSource({"c0": fake_clip("c0"), **bad_clips()})
    with pytest.raises(ClipError, match="clip short: too_short.*data.strict=true"):
        prepare(src, tmp_path, CFG, strict=True, progress=False)


def test_killed_prepare_resumes_and_reuses(tmp_path):
    clips = {f"c{i}": fake_clip(f"c{i}", seed=i) for i in range(5)}
    with pytest.raises(RuntimeError, match="killed"):
        prepare(FakeSource(clips, fail_at="c4"), tmp_path, CFG, part_size=2, progress=False)
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == ["part-00000", "part-00001"]
    assert not (tmp_path / "dataset").exists()
    again = FakeSource(clips)
    s = prepare(again, tmp_path, CFG, part_size=2, progress=False)
    assert again.loads == ["c4"] and s.reused_parts == 2 and s.kept == 5
    fresh = prepare(FakeSource(clips), tmp_path / "fresh", CFG, part_size=2, progress=False)
    assert fresh.fingerprint == s.fingerprint
    # an identical re-run is a cache hit: nothing is loaded
    third = FakeSource(clips)
    assert prepare(third, tmp_path, CFG, part_size=2, progress=False).fingerprint == s.fingerprint
    assert third.loads == []


def test_resizes_to_model_resolution(tmp_path):
    src = FakeSource({"big": fake_clip("big", size=128)})
    prepare(src, tmp_path, CFG, progress=False)
    frame = PreparedClips(load_prepared(tmp_path)[0]).row(0)["frames"][0:1]
    assert frame.shape == (1, 4, 64, 64, 3) and frame.dtype == np.uint8


def test_wrong_cameras_named(tmp_path):
    prepare(FakeSource({"c0": fake_clip("c0")}), tmp_path, CFG, progress=False)
    with pytest.raises(ValueError, match="model expects"):
        load_prepared(tmp_path, cameras=CAMS[::-1])
    with pytest.raises(FileNotFoundError, match="run prepare"):
        load_prepared(tmp_path / "nothing")


def test_physical_ai_av_end_to_end(tmp_path):
    written = [fake_clip(f"pav{i}", seed=i) for i in range(2)]
    for c in written:  # smooth frames, so the codec error stays small
        for cam in CAMS:
            c.frames[cam] = np.broadcast_to(
                np.linspace(0, 255, 64, dtype=np.uint8)[None, None, :, None], (90, 64, 64, 3)
            ).copy()
    writer.write_dataset(written, tmp_path / "pav")
    src = make_source({"source": "physical_ai_av", "root": str(tmp_path / "pav")}, CAMS)
    assert isinstance(src, PhysicalAIAVSource) and src.clip_ids() == ["pav0", "pav1"]
    s = prepare(src, tmp_path / "prep", CFG, progress=False)
    assert s.kept == 2 and s.skipped == {}
    row = PreparedClips(load_prepared(tmp_path / "prep")[0]).row(0)
    np.testing.assert_allclose(row["xyz"], written[0].xyz, atol=1e-9)
    assert np.abs(row["frames"][10:11].astype(int) - written[0].frames[CAMS[0]][10]).mean() < 3
    summary = json.loads((tmp_path / "prep" / "summary.json").read_text())
    assert summary["kept"] == 2


def test_missing_root_is_clear():
    with pytest.raises(FileNotFoundError, match="data.root"):
        make_source({"source": "physical_ai_av", "root": "/nonexistent/pav"}, CAMS)


def test_world_version_is_part_of_the_fingerprint(monkeypatch):
    from flashdrive_train.data import world
    from flashdrive_train.data.sources import SyntheticSource

    before = SyntheticSource(2, 0).describe()
    monkeypatch.setattr(world, "WORLD_VERSION", world.WORLD_VERSION + 1)
    assert SyntheticSource(2, 0).describe() != before


def test_concurrent_prepares_of_one_folder_share_the_work(tmp_path):
    """Two jobs preparing the same folder at once (a sweep, sft + streaming_ft): the second waits for
    the first and reuses its dataset instead of racing on the same parts."""
    import threading

    clips = {f"c{i}": fake_clip(f"c{i}", seed=i) for i in range(4)}
    sources = [FakeSource(clips), FakeSource(clips)]
    results, errors = [None, None], []

    def run(i):
        try:
            results[i] = prepare(sources[i], tmp_path, CFG, part_size=2, progress=False)
        except Exception as err:  # a thread's error would otherwise show only as a None result
            errors.append(err)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors  # the one that waited read a whole settings.json, never a half-written one
    assert results[0].fingerprint == results[1].fingerprint and results[0].kept == 4
    assert sorted(len(s.loads) for s in sources) == [0, 4]  # exactly one of them did the work


# ---------------------------------------------------------------- workers and bad clips


def within(seconds: float, fn, *args):
    """``fn(*args)`` in a forked child (its own process group) that must finish within ``seconds``:
    a hang fails the test and is killed, workers included, instead of hanging the suite."""
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)

    def child():
        os.setpgrp()
        # a forked child inherits the parent's forkserver handle, whose server is not its own child
        # (waitpid fails with ECHILD): forget it so prepare starts a forkserver of this process
        from multiprocessing import forkserver

        server = forkserver._forkserver
        server._forkserver_pid = server._forkserver_address = server._forkserver_alive_fd = None
        try:
            send.send(("ok", fn(*args)))
        except BaseException as err:
            send.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))

    proc = ctx.Process(target=child)
    proc.start()
    send.close()
    ready = recv.poll(seconds)
    if not ready:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.join()
        pytest.fail(f"did not finish within {seconds} s: a hang")
    kind, value = recv.recv()
    proc.join()
    return kind, value


def test_clip_error_pickles_whole():
    err = ClipError("c7", ClipError.CORRUPT_VIDEO, "camera_front_wide_120fov: InvalidDataError")
    back = pickle.loads(pickle.dumps(err))
    fields = lambda e: (e.clip_id, e.reason, e.detail, str(e))  # noqa: E731
    assert fields(back) == fields(err)


class DyingSource(PhysicalAIAVSource):
    """A decoder that crashes: loading ``dies`` kills its process, as a segfault or the OOM killer would."""

    def load(self, clip_id):
        if clip_id == "dies":
            os.kill(os.getpid(), signal.SIGKILL)
        return super().load(clip_id)


@pytest.fixture(scope="module")
def bad_pav(tmp_path_factory):
    """A PhysicalAI-AV copy with all 7 cameras: 2 good clips and one of each bad kind."""
    root = tmp_path_factory.mktemp("bad_pav") / "pav"
    no_tele = [c for c in CAMERAS if c != "camera_front_tele_30fov"]
    clips = [
        smooth_clip("good-0", 9.0, seed=0),
        smooth_clip("short", 5.0, seed=1),  # 50 poses; a window needs 80
        smooth_clip("no-camera", 9.0, cameras=no_tele, seed=2),
        smooth_clip("corrupt", 9.0, seed=3),
        smooth_clip("dies", 9.0, seed=4),
        smooth_clip("good-1", 9.0, seed=5),
    ]
    writer.write_dataset(clips, root, clips_per_chunk=1)
    truncate_video(root, "corrupt", "camera_cross_right_120fov", 3)
    return root


def _prepare_bad(root, out, workers, strict=False):
    src = DyingSource(root, CAMS)
    return prepare(src, out, CFG, part_size=3, progress=False, num_workers=workers, strict=strict).to_dict()


# 3 workers (one idle at the end) is the same protocol as 2: slow
@pytest.mark.parametrize("workers", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_workers_skip_every_bad_clip_kind_and_a_dying_worker(bad_pav, tmp_path, workers):
    kind, s = within(120, _prepare_bad, bad_pav, tmp_path / "prep", workers)
    assert kind == "ok", s
    assert s["kept"] == 2
    assert s["skipped_clips"] == {
        "short": "too_short",
        "no-camera": "missing_camera",
        "corrupt": "corrupt_video",
        "dies": "worker_died",
    }
    clips = PreparedClips(*load_prepared(tmp_path / "prep", cameras=CAMS))
    assert clips.clip_ids == ["good-0", "good-1"]


# slow: a worker pool of its own (~20-30 s); the default suite keeps the bad-clip kinds, a dying worker
# and the CLI's default workers
@pytest.mark.slow
def test_strict_names_the_clip_whose_worker_died(bad_pav, tmp_path):
    src = DyingSource(bad_pav, CAMS, clip_ids=["good-0", "dies"])
    kind, msg = within(
        120, lambda: prepare(src, tmp_path / "p", CFG, strict=True, progress=False, num_workers=2)
    )
    assert kind == "error"
    assert "clip dies: worker_died: the process loading it was killed by signal SIGKILL" in msg


# slow: a worker pool of its own (~20-30 s); the default suite keeps the bad-clip kinds, a dying worker
# and the CLI's default workers
@pytest.mark.slow
def test_an_unexpected_error_in_a_worker_stops_naming_the_clip(tmp_path):
    clips = {f"c{i}": fake_clip(f"c{i}", seed=i) for i in range(3)}
    kind, msg = within(
        60, lambda: prepare(FakeSource(clips, fail_at="c1"), tmp_path, CFG, progress=False, num_workers=2)
    )
    assert kind == "error" and "RuntimeError: killed" in msg and "while loading clip c1" in msg


# ------------------------------------------------------ the folder: keyed, checked, never others' files


def test_prepare_deletes_nothing_it_did_not_write(tmp_path):
    """A user's file in dataset/ (or anywhere in the folder) stops prepare, untouched."""
    for rel in ("dataset/important.txt", "parts/important.txt", "parts/part-00000/mine.bin"):
        out = tmp_path / rel.replace("/", "_")
        (out / rel).parent.mkdir(parents=True)
        (out / rel).write_text("x")
        with pytest.raises(FileExistsError, match=f"did not write.*{rel.rsplit('/', 1)[-1]}"):
            prepare(FakeSource({"c0": fake_clip("c0")}), out, CFG, progress=False)
        assert (out / rel).read_text() == "x"
        assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == [rel]
    # files put beside the ones prepare wrote stay; a rerun leaves only its own besides them
    out = tmp_path / "clean"
    prepare(FakeSource({"c0": fake_clip("c0")}), out, CFG, part_size=1, progress=False)
    (out / "notes.txt").write_text("x")
    (out / "summary.json").unlink()  # the rerun prepares again
    prepare(FakeSource({"c0": fake_clip("c0")}), out, CFG, part_size=1, progress=False)
    assert sorted(p.name for p in out.iterdir()) == [
        ".prepare.lock",
        "dataset",
        "notes.txt",
        "settings.json",
        "summary.json",
    ]
    assert (out / "notes.txt").read_text() == "x"


def test_a_folder_of_other_settings_is_refused_untouched(tmp_path):
    prepare(FakeSource({"c0": fake_clip("c0")}), tmp_path, CFG, progress=False)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    with pytest.raises(FileExistsError, match=r"other settings.*settings\.json"):
        prepare(FakeSource({"c1": fake_clip("c1")}), tmp_path, CFG, progress=False)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


def _world(**kw):
    return SyntheticSource(2, 0, kw, None)


def test_the_folder_key_names_every_setting_that_shapes_the_data(bad_pav):
    """data.world (and every other setting) is in the key; the same settings meet."""
    key = lambda src, cfg=CFG: PrepareSettings.of(src, cfg).default_dir("/c").name  # noqa: E731
    base = key(_world(duration_s=10.0))
    assert base == key(_world(duration_s=10.0)) and base.startswith("synthetic-")
    assert base != key(_world(duration_s=20.0))
    assert base != key(SyntheticSource(3, 0, {"duration_s": 10.0}))
    assert base != key(SyntheticSource(2, 1, {"duration_s": 10.0}))
    for window in ({"image_width": 128}, {"num_frames": 2}, {"cameras": tuple(CAMS[:3])}):
        other = dataclasses.replace(CFG, window=dataclasses.replace(CFG.window, **window))
        assert base != key(_world(duration_s=10.0), other), window
    pav = key(PhysicalAIAVSource(bad_pav, CAMS))
    assert pav.startswith("physical_ai_av-") and pav == key(PhysicalAIAVSource(bad_pav, CAMS))
    assert pav != key(PhysicalAIAVSource(bad_pav, CAMS, max_clips=2))
    assert pav != key(PhysicalAIAVSource(bad_pav, CAMS, clip_ids=["good-1", "good-0"]))
    assert pav != key(PhysicalAIAVSource(bad_pav, CAMS[:3]))


def test_prepare_then_a_job_prepares_once(tmp_path, monkeypatch):
    """The prepare job and every training job call prepare_configured: the second finds the folder."""
    data = {
        "source": "synthetic",
        "num_clips": 2,
        "seed": 0,
        "world": {"duration_s": 10.0},
        "prepared_dir": None,
        "prepared_root": str(tmp_path / "prepared"),
        "prepare_workers": 0,
    }
    path, first = prepare_configured(data, CFG, progress=False)
    assert path.parent == tmp_path / "prepared" and first.kept == 2
    monkeypatch.setattr(SyntheticSource, "load", lambda self, clip_id: pytest.fail("prepared twice"))
    again, second = prepare_configured(data, CFG, progress=False)
    assert again == path and second.fingerprint == first.fingerprint
    json_settings = json.loads((path / "settings.json").read_text())
    assert json_settings["source"]["world"]["duration_s"] == 10.0
    assert json_settings["fingerprint"] in path.name


def test_load_checks_the_recorded_fingerprint_and_content(tmp_path):
    prepare(FakeSource({"c0": fake_clip("c0"), "c1": fake_clip("c1", seed=1)}), tmp_path, CFG, progress=False)
    want = summary_of(tmp_path)["config_fingerprint"]
    ds, summary = load_prepared(tmp_path, cameras=CAMS, config_fingerprint=want)
    PreparedClips(ds, summary)  # intact
    with pytest.raises(ValueError, match="config_fingerprint"):
        load_prepared(tmp_path, config_fingerprint="0" * 16)
    # every pose shifted by +500 m inside the arrow file, its manifest left alone
    final = tmp_path / "dataset"
    shifted = ds.map(lambda r: {"xyz": (np.asarray(r["xyz"]) + 500.0).tolist()}, features=ds.features)
    shifted.save_to_disk(str(tmp_path / "shifted"))
    arrow = "data-00000-of-00001.arrow"
    (final / arrow).write_bytes((tmp_path / "shifted" / arrow).read_bytes())
    ds, summary = load_prepared(tmp_path, cameras=CAMS)
    with pytest.raises(ValueError, match="content checksum"):
        PreparedClips(ds, summary)
    with pytest.raises(ValueError, match="content checksum"):  # what every job's DataModule does
        DrivingDataModule(tmp_path, CFG, None, batch_size=1).setup()
    # a dataset replaced under its summary
    meta = json.loads((final / "flashdrive_part.json").read_text())
    (final / "flashdrive_part.json").write_text(json.dumps({**meta, "fingerprint": "f" * 16}))
    with pytest.raises(ValueError, match="was replaced or damaged"):
        load_prepared(tmp_path)


def summary_of(path):
    return json.loads((path / "summary.json").read_text())


def test_prepared_frames_that_do_not_decode_name_the_clip(tmp_path):
    prepare(FakeSource({"c0": fake_clip("c0")}), tmp_path, CFG, progress=False)
    ds = datasets.load_from_disk(str(tmp_path / "dataset"))
    row = PreparedClips(ds).row(0)
    row["frames"].pngs = [{"bytes": b"garbage", "path": None}] * len(row["frames"].pngs)
    with pytest.raises(ValueError, match="prepared clip c0: frame 3 of camera 0 does not decode"):
        row["frames"][3:4]


def test_cli_prepare_with_default_workers_on_bad_clips(bad_pav, tmp_path):
    """`prepare data=physical_ai_av` with its default prepare_workers: 2 on a copy
    with bad clips finished instead of hanging, keeping the good ones, in the folder jobs look in."""
    from helpers.cli import cli

    r = cli(
        "prepare",
        "data=physical_ai_av",
        f"data.root={bad_pav}",
        f"paths.cache_dir={tmp_path}/cache",
        f"hydra.run.dir={tmp_path}/run",
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (folder,) = (tmp_path / "cache" / "prepared").iterdir()
    assert folder.name.startswith("physical_ai_av-")
    summary = summary_of(folder)
    assert summary["kept"] == 3
    assert summary["skipped"] == {"too_short": 1, "missing_camera": 1, "corrupt_video": 1}
    assert "clip corrupt: corrupt_video" in r.stderr + r.stdout


def test_a_dataset_too_short_for_the_window_fails_naming_the_source_and_the_window(tmp_path):
    root = tmp_path / "short"
    writer.write_dataset([smooth_clip(f"s{i}", 5.0, seed=i) for i in range(2)], root)
    want = rf"kept no clip of 2 from .*{root}.*too_short.*model\.window.*needs 80 poses"
    with pytest.raises(ValueError, match=want):
        prepare(PhysicalAIAVSource(root, CAMS), tmp_path / "prep", CFG, progress=False)


class TwoArgError(Exception):
    """An exception pickle cannot rebuild (ClipError was one): the parent's unpickling fails."""

    def __init__(self, what, why):
        super().__init__(f"{what}: {why}")


class RaisingSource(FakeSource):
    def load(self, clip_id):
        if clip_id == "c1":
            raise TwoArgError(clip_id, "decoder state")
        return super().load(clip_id)


# slow: a worker pool of its own (~20-30 s); the default suite keeps the bad-clip kinds, a dying worker
# and the CLI's default workers
@pytest.mark.slow
def test_a_worker_error_that_does_not_unpickle_stops_naming_the_clip(tmp_path):
    clips = {f"c{i}": fake_clip(f"c{i}", seed=i) for i in range(3)}
    src = RaisingSource(clips)
    kind, msg = within(60, lambda: prepare(src, tmp_path, CFG, progress=False, num_workers=2))
    assert kind == "error" and "clip c1: its loader's result does not unpickle" in msg


class FlakySource(PhysicalAIAVSource):
    """A worker killed once (the OOM killer, say) while loading ``good-1``: the retry keeps it."""

    marker: str = ""

    def load(self, clip_id):
        if clip_id == "good-1" and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)
        return super().load(clip_id)


# slow: a worker pool of its own (~20-30 s); the default suite keeps the bad-clip kinds, a dying worker
# and the CLI's default workers
@pytest.mark.slow
def test_a_clip_whose_worker_died_once_is_retried_and_kept(bad_pav, tmp_path):
    src = FlakySource(bad_pav, CAMS, clip_ids=["good-0", "good-1"])
    src.marker = str(tmp_path / "died-once")
    kind, s = within(120, lambda: prepare(src, tmp_path / "p", CFG, progress=False, num_workers=2).to_dict())
    assert kind == "ok", s
    assert os.path.exists(src.marker) and s["kept"] == 2 and s["skipped"] == {}


def test_prepared_rows_keep_the_navigation_text(tmp_path):
    """A clip's per-pose navigation comes back in its windows (None at a pose without one); a clip of a
    source without navigation gives windows with nav_text None (no route span)."""
    with_nav = fake_clip("nav", seed=1)
    with_nav.nav = {
        int(t): f"Turn left in {90 - i}m" for i, t in enumerate(with_nav.pose_timestamps) if i != 25
    }
    s = prepare(FakeSource({"nav": with_nav, "plain": fake_clip("plain")}), tmp_path, CFG, progress=False)
    assert s.kept == 2
    clips = PreparedClips(load_prepared(tmp_path, cameras=CAMS)[0])
    spec = WindowSpec.from_config(CFG.window)
    row = clips.row(clips.clip_ids.index("nav"))
    assert cut_window(row, 20, spec).nav_text == "Turn left in 70m"
    assert cut_window(row, 25, spec).nav_text is None
    assert cut_window(clips.row(clips.clip_ids.index("plain")), 20, spec).nav_text is None


def test_physical_ai_av_takes_navigation_from_a_user_table(tmp_path):
    """data.nav_table, in NVIDIA's annotation layout (a JSON list of clip_id / t0_relative / nav_text,
    alpamayo-recipes data/pai_nav.py) or as CSV: each instruction on the clip's nearest pose, none
    elsewhere; the table's content is part of the fingerprint; a table without its columns is named."""
    clip = fake_clip("pav0")
    for cam in CAMS:  # smooth frames, so the codec error stays small
        clip.frames[cam] = np.broadcast_to(
            np.linspace(0, 255, 64, dtype=np.uint8)[None, None, :, None], (90, 64, 64, 3)
        ).copy()
    writer.write_dataset([clip], tmp_path / "pav")
    t0 = int(clip.pose_timestamps[20])
    notes = [
        {"clip_id": "pav0", "t0": 99, "t0_relative": t0 + 15_000, "nav_text": "Turn left in 11m", "cot": "x"},
        {"clip_id": "other", "t0_relative": t0, "nav_text": "Turn right in 5m"},
    ]
    (tmp_path / "nav.json").write_text(json.dumps(notes))
    (tmp_path / "nav.csv").write_text(f"clip_id,t0_us,nav_text\npav0,{t0},Continue straight\n")
    spec = WindowSpec.from_config(CFG.window)
    data = {"source": "physical_ai_av", "root": str(tmp_path / "pav")}
    prints = set()
    for table, want in (("nav.json", "Turn left in 11m"), ("nav.csv", "Continue straight")):
        src = make_source({**data, "nav_table": str(tmp_path / table)}, CAMS)
        prints.add(PrepareSettings.of(src, CFG).fingerprint)
        prepare(src, tmp_path / table.replace(".", "_"), CFG, progress=False)
        row = PreparedClips(load_prepared(tmp_path / table.replace(".", "_"))[0]).row(0)
        assert cut_window(row, 20, spec).nav_text == want
        assert cut_window(row, 21, spec).nav_text is None and cut_window(row, 19, spec).nav_text is None
    prints.add(PrepareSettings.of(make_source(data, CAMS), CFG).fingerprint)
    assert len(prints) == 3
    (tmp_path / "bad.csv").write_text("clip_id,time,nav_text\npav0,1,x\n")
    with pytest.raises(ValueError, match=r"bad.csv'.*no column t0_relative; expected clip_id, nav_text"):
        make_source({**data, "nav_table": str(tmp_path / "bad.csv")}, CAMS)
