"""prepare: clips -> one dataset row per kept clip; bad clips counted by reason; resumable parts."""

import json

import numpy as np
import pytest

from flashdrive_train.data import physical_ai_av as pai
from flashdrive_train.data.clip import Clip, ClipError
from flashdrive_train.data.prepare import PreparedClips, load_prepared, prepare
from flashdrive_train.data.sources import PhysicalAIAVSource, make_source
from flashdrive_train.data.windows import WindowSpec, cut_window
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
    return {"short": short, "no-cam": no_cam, "nan": nan, "corrupt": ClipError("corrupt", ClipError.CORRUPT_VIDEO, "x")}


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
            c.frames[cam] = np.broadcast_to(np.linspace(0, 255, 64, dtype=np.uint8)[None, None, :, None], (90, 64, 64, 3)).copy()
    pai.write_dataset(written, tmp_path / "pav")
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
    results = [None, None]

    def run(i):
        results[i] = prepare(sources[i], tmp_path, CFG, part_size=2, progress=False)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results[0].fingerprint == results[1].fingerprint and results[0].kept == 4
    assert sorted(len(s.loads) for s in sources) == [0, 4]  # exactly one of them did the work
