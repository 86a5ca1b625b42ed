"""File errors: every corrupt input is an error naming the file (and the key, clip or
tensor) and what was expected, raised before any work that needs it (weights, training) starts."""

import json
import multiprocessing as mp
import re
import shutil

import datasets
import numpy as np
import pyarrow as pa
import pytest
import torch
from helpers.pai import smooth_clip, video_archive
from helpers.release import write_release

from flashdrive_train.data import physical_ai_av_writer as writer
from flashdrive_train.data.clip import Clip, ClipError
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.data.hidden_cache import HiddenStateCache
from flashdrive_train.data.physical_ai_av import read_clip
from flashdrive_train.data.prepare import PreparedClips, load_prepared, prepare
from flashdrive_train.data.sources import PhysicalAIAVSource
from flashdrive_train.data.windows import WindowSpec
from flashdrive_train.files import CorruptFileError
from flashdrive_train.model import Base, load_vla, save_vla
from flashdrive_train.model.config import ConfigFieldError
from flashdrive_train.model.loading import CheckpointMismatchError
from flashdrive_train.model.presets import load_preset

SHARD = "model-00002-of-00003.safetensors"
INDEX = "model.safetensors.index.json"
ARROW = "data-00000-of-00001.arrow"
CFG = load_preset("tiny")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """A release-shaped checkpoint (3 bf16 shards + index, no vlm_config) and its backbone folder."""
    return write_release(tmp_path_factory.mktemp("release"), "alpamayo_r1", num_shards=3)


@pytest.fixture
def copy(release, tmp_path):
    """A fresh copy of the release checkpoint to damage."""
    return shutil.copytree(release.checkpoint, tmp_path / release.checkpoint.name)


def at(path) -> str:
    """A path as a regex matching itself."""
    return re.escape(str(path))


def _truncate(path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _edit_json(path, edit) -> None:
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


@pytest.mark.parametrize(
    "damage",
    [
        lambda p: _truncate(p, 0.5),  # the data cut short: the header promises more than is there
        lambda p: _truncate(p, 0.0001),  # cut inside the header's length
        lambda p: p.write_bytes(b""),
        lambda p: p.write_bytes(b"\x00garbage" * 100),
        lambda p: p.write_bytes(p.read_bytes()[:20] + b"\xff" * 8 + p.read_bytes()[28:]),  # header bytes
    ],
    ids=["truncated", "truncated-header", "empty", "garbage", "flipped-header-bytes"],
)
def test_a_damaged_shard_is_named_before_any_weight_is_read(release, copy, damage):
    """contract: a truncated or garbage safetensors shard of a sharded release checkpoint fails before
    any weight loads, with a CorruptFileError naming the shard and the safetensors layout expected."""
    damage(copy / SHARD)
    want = rf"{at(copy / SHARD)}: not a readable safetensors file"
    with pytest.raises(CorruptFileError, match=want) as err:
        Base.resolve(copy, backbone=release.backbone).check()
    assert "expected an 8-byte header length, a JSON header and the tensor data" in str(err.value)


def test_a_truncated_single_file_checkpoint_is_named(release, tmp_path):
    """contract: a truncated model.safetensors (one-file checkpoint, as exports write) fails naming it."""
    path = save_vla(release.model, tmp_path / "ckpt")
    _truncate(path / "model.safetensors", 0.9)
    want = rf"{at(path / 'model.safetensors')}: not a readable safetensors"
    with pytest.raises(CorruptFileError, match=want):
        load_vla(path)


@pytest.mark.parametrize(
    ("damage", "error", "message"),
    [
        (lambda d: (d / INDEX).write_text('{"weight_map": {'), CorruptFileError, "not valid JSON"),
        (lambda d: (d / INDEX).write_text("[]"), CorruptFileError, "holds a JSON list; expected a"),
        (lambda d: (d / INDEX).write_text('{"metadata": {}}'), CorruptFileError, "weight_map is None"),
        (lambda d: (d / SHARD).unlink(), FileNotFoundError, "names shards that do not exist"),
    ],
    ids=["broken-json", "not-an-object", "no-weight-map", "missing-shard"],
)
def test_a_bad_index_is_named(release, copy, damage, error, message):
    """contract: a shard index that is not JSON, has no weight_map or names a missing shard fails
    naming the index and what it should hold."""
    damage(copy)
    with pytest.raises(error, match=rf"{at(copy / INDEX)}.*{message}"):
        Base.resolve(copy, backbone=release.backbone).check()


def test_a_tensor_the_index_names_but_its_shard_lacks_is_named(release, copy):
    """contract: a tensor the index assigns to a shard that lacks it is named with the shard."""
    first = next(iter(json.loads((copy / INDEX).read_text())["weight_map"]))
    _edit_json(copy / INDEX, lambda d: d["weight_map"].update({first: "model-00003-of-00003.safetensors"}))
    with pytest.raises(CheckpointMismatchError, match=rf"model-00003-of-00003.safetensors: .*lacks: {first}"):
        Base.resolve(copy, backbone=release.backbone).check()


@pytest.mark.parametrize(
    ("text", "message"),
    [("{oops", r"not valid JSON \(Expecting property name"), ("[1, 2]", "holds a JSON list")],
)
def test_a_config_json_that_is_not_a_json_object_is_named(release, copy, text, message):
    """contract: a config.json that is not a JSON object fails naming the file, where parsing stopped
    and what it should be."""
    (copy / "config.json").write_text(text)
    with pytest.raises(CorruptFileError, match=rf"{at(copy / 'config.json')}: {message}"):
        Base.resolve(copy, backbone=release.backbone).check()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda d: d["expert_cfg"].update(hidden_size="abc"),
            "expert_cfg.hidden_size='abc' is a str; expected int",
        ),
        (lambda d: d.update(traj_vocab_size="abc"), "traj_vocab_size='abc' is a str; expected int"),
        (lambda d: d.update(expert_cfg=[1]), "expert_cfg=\\[1\\] is a list; expected an object"),
        (
            lambda d: d["action_space_cfg"].update(accel_bounds=[1]),
            r"action_space_cfg.accel_bounds=\[1\] is a list; expected a list of 2 \(float, float\)",
        ),
        (
            lambda d: d["hist_traj_tokenizer_cfg"].update(num_bins=None),
            "hist_traj_tokenizer_cfg.num_bins=None is a NoneType; expected int",
        ),
        (
            lambda d: d["diffusion_cfg"].update(num_inference_steps=2.5),
            "diffusion_cfg.num_inference_steps=2.5 is a float",
        ),
    ],
    ids=["expert-hidden", "top-level", "section-not-object", "tuple-length", "null", "float-for-int"],
)
def test_a_config_json_field_of_the_wrong_type_is_named(release, copy, edit, message):
    """contract: a config.json field of the wrong type fails before the model is built, naming the file,
    the key, the value and the type expected (not a TypeError from deep in the build)."""
    _edit_json(copy / "config.json", edit)
    with pytest.raises(ConfigFieldError, match=rf"{at(copy / 'config.json')}: {message}"):
        Base.resolve(copy, backbone=release.backbone).check()


def test_the_backbone_config_and_an_inlined_vlm_config_are_checked_too(release, tmp_path):
    """contract: the backbone folder's config.json, preprocessor config and tokenizer.json, and the
    vlm_config this project's checkpoints inline, fail naming the file and the key (a wrong type or a
    missing key) or what the file should be."""
    backbone = shutil.copytree(release.backbone, tmp_path / "backbone")
    cfg = backbone / "config.json"
    _edit_json(cfg, lambda d: d["text_config"].update(hidden_size="abc"))
    want = rf"{at(cfg)}: text_config.hidden_size='abc' is a str; expected int"
    with pytest.raises(ConfigFieldError, match=want):
        Base.resolve(release.checkpoint, backbone=backbone)
    shutil.copy(release.backbone / "config.json", cfg)
    (backbone / "preprocessor_config.json").write_text("{")
    want = rf"{at(backbone / 'preprocessor_config.json')}: not valid JSON"
    with pytest.raises(CorruptFileError, match=want):
        Base.resolve(release.checkpoint, backbone=backbone)
    shutil.copy(release.backbone / "preprocessor_config.json", backbone / "preprocessor_config.json")
    (backbone / "tokenizer.json").write_bytes(b"\x00garbage")
    want = rf"{at(backbone / 'tokenizer.json')}: not a Hugging Face tokenizer file"
    with pytest.raises(CorruptFileError, match=want):
        Base.resolve(release.checkpoint, backbone=backbone).check()
    ours = save_vla(release.model, tmp_path / "ours")
    _edit_json(ours / "config.json", lambda d: d["vlm_config"]["vision_config"].pop("depth"))
    want = rf"{at(ours / 'config.json')}: vlm_config: vision_config has no depth"
    with pytest.raises(ConfigFieldError, match=want):
        Base.resolve(ours)


# ------------------------------------------------------------------ prepared datasets: arrow and frames


class _Clips:
    """Two smooth synthetic clips (a source as prepare reads one), one window long each."""

    def __init__(self, n: int):
        self.n = n

    def clip_ids(self):
        return ["clip-a", "clip-b"]

    def load(self, clip_id):
        ts = np.arange(self.n, dtype=np.int64) * 100_000
        frames = {}
        for k, cam in enumerate(CFG.window.cameras):
            frames[cam] = np.broadcast_to(
                np.arange(64, dtype=np.uint8)[None, :, None], (self.n, 64, 64, 3)
            ).copy()
            frames[cam][:, 0, 0] = [[self.clip_ids().index(clip_id), k, i] for i in range(self.n)]  # unique
        xyz = np.stack([np.arange(self.n, dtype=np.float64), np.zeros(self.n), np.zeros(self.n)], 1)
        quat = np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1))
        return Clip(clip_id, frames, {c: ts for c in frames}, ts, xyz, quat, {0: f"{clip_id} drives"})

    def describe(self):
        return {"source": "test-clips", "n": self.n}


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared") / "p"
    prepare(_Clips(WindowSpec.from_config(CFG.window).min_poses), out, CFG, progress=False)
    return out


@pytest.fixture
def damaged(prepared, tmp_path):
    """A copy of the prepared folder and its Arrow file's bytes, to damage and write back."""
    folder = shutil.copytree(prepared, tmp_path / "p")
    return folder, folder / "dataset" / ARROW


def _setup(folder):
    DrivingDataModule(folder, CFG, None, batch_size=1).setup()  # what every job runs before training


def _in_child(fn, *args) -> tuple[int | None, str]:
    """Run ``fn`` in a forked child: (its exit code, the error it raised or "ok"), so a crash of the
    Arrow reader (a segfault) fails the test instead of the test process."""
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()

    def run():
        try:
            fn(*args)
            child.send("ok")
        except Exception as err:
            child.send(f"{type(err).__name__}: {err}")

    proc = ctx.Process(target=run)
    proc.start()
    proc.join(60)
    return proc.exitcode, parent.recv() if parent.poll() else ""


def test_a_garbage_offset_in_the_arrow_file_is_named_not_a_crash(damaged):
    """contract: a prepared dataset whose Arrow file holds garbage (here: a frame offset) fails on
    load with a CorruptFileError naming the Arrow file and saying to delete the folder and prepare
    again; the reader never crashes the process."""
    folder, arrow = damaged
    with pa.memory_map(str(arrow)) as mapped:
        table = pa.ipc.open_stream(mapped).read_all()
        blobs = table.column("frames").chunks[0].values.field("bytes")
        mapped.seek(0)
        at_offsets = blobs.buffers()[1].address - mapped.read_buffer(1).address  # in the file
    data = bytearray(arrow.read_bytes())
    data[at_offsets + 40 : at_offsets + 44] = (2**31 - 7).to_bytes(4, "little")
    arrow.write_bytes(bytes(data))
    code, said = _in_child(_setup, folder)
    assert code == 0, f"the load crashed the process (exit code {code})"
    assert said.startswith(f"CorruptFileError: {arrow}: the prepared dataset does not load"), said
    assert f"Delete {folder} and prepare again" in said


def test_a_truncated_arrow_file_or_broken_summary_is_named(prepared, damaged):
    """contract: a truncated Arrow file or a summary.json that is not JSON fails on load naming it."""
    folder, arrow = damaged
    (folder / "summary.json").write_text('{"kept": ')
    with pytest.raises(CorruptFileError, match=rf"{at(folder / 'summary.json')}: not valid JSON"):
        _setup(folder)
    shutil.copy(prepared / "summary.json", folder / "summary.json")
    data = arrow.read_bytes()
    arrow.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError, match=rf"{at(arrow)}: the prepared dataset does not load"):
        _setup(folder)


def test_garbage_inside_a_stored_frame_stops_the_job_before_training(damaged):
    """contract: garbage inside a stored frame is found when a job sets up its data, before training:
    a CorruptFileError naming the dataset folder, the clip, the frame and the camera (never a PIL
    error in the evaluation after training, nor a silently wrong image)."""
    folder, arrow = damaged
    ds = datasets.load_from_disk(str(folder / "dataset"))
    n_cam = len(CFG.window.cameras)
    png = ds[1]["frames"][2 * n_cam + 1]["bytes"]  # clip-b, frame 2 of the second camera
    data = bytearray(arrow.read_bytes())
    at_frame = data.find(png)
    assert at_frame > 0 and data.find(png, at_frame + 1) < 0
    data[at_frame + 45] ^= 0x5A  # inside the IDAT data
    arrow.write_bytes(bytes(data))
    del ds
    camera = CFG.window.cameras[1]
    want = rf"prepared dataset {at(folder / 'dataset')}: 1 stored frame\(s\) damaged \(clip clip-b frame 2 "
    with pytest.raises(
        CorruptFileError, match=want + rf"of camera {camera}: the b'IDAT' chunk .* fails its CRC"
    ):
        _setup(folder)


def test_a_frame_that_does_not_decode_names_clip_camera_and_folder(prepared):
    """contract: a stored frame that does not decode when first touched is named by clip, frame,
    camera and dataset folder."""
    ds, summary = load_prepared(prepared)
    row = PreparedClips(ds, summary).row(0)
    row["frames"].pngs = list(row["frames"].pngs)
    row["frames"].pngs[1 * len(CFG.window.cameras) + 2] = {"bytes": b"garbage", "path": None}
    camera = CFG.window.cameras[2]
    want = rf"prepared clip clip-a: frame 1 of camera 2 does not decode \({camera}; "
    want += rf".*the prepared dataset {at(prepared / 'dataset')} is damaged"
    with pytest.raises(CorruptFileError, match=want):
        row["frames"][1:2]


# ------------------------------------------------------------------ a PhysicalAI-AV copy's files


@pytest.fixture(scope="module")
def pav(tmp_path_factory):
    """A one-clip PhysicalAI-AV copy with the model's cameras (the writer's layout, as NVIDIA's)."""
    root = tmp_path_factory.mktemp("pav") / "pav"
    writer.write_dataset([smooth_clip("c0", 1.0, cameras=CFG.window.cameras)], root, clips_per_chunk=1)
    return root


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("clip_index.parquet", "not a readable Parquet file"),
        ("metadata/feature_presence.parquet", "not a readable Parquet file"),
        ("features.csv", r"no column\(s\) \['feature', 'directory'"),
    ],
)
def test_a_damaged_index_file_of_a_physical_ai_av_copy_is_named(pav, tmp_path, name, message):
    """contract: a PhysicalAI-AV copy whose index files (features.csv, clip_index.parquet,
    feature_presence.parquet) are garbage fails before prepare, naming the file in the copy (not
    the devkit's stand-in path) and what it should be."""
    copy = shutil.copytree(pav, tmp_path / "pav")
    (copy / name).write_bytes(b"garbage," * 40)
    with pytest.raises(CorruptFileError, match=rf"{at(copy / name)}: {message}.*expected PhysicalAI-AV's"):
        PhysicalAIAVSource(copy, CFG.window.cameras)


def test_a_damaged_clip_archive_is_named_in_the_clip_error(pav, tmp_path):
    """contract: a clip whose camera archive or egomotion archive is garbage is a ClipError (counted
    skip, or an error with data.strict) naming the clip, the camera and the archive file."""
    copy = shutil.copytree(pav, tmp_path / "pav")
    cam = CFG.window.cameras[1]
    video_archive(copy, cam, 0).write_bytes(b"garbage")
    with pytest.raises(
        ClipError, match=rf"clip c0: corrupt_video: {cam} \({at(video_archive(copy, cam, 0))}: "
    ):
        read_clip(copy, "c0", CFG.window.cameras)
    shutil.copy(video_archive(pav, cam, 0), video_archive(copy, cam, 0))
    ego = copy / "labels/egomotion/egomotion.chunk_0000.zip"
    ego.write_bytes(b"garbage")
    with pytest.raises(ClipError, match=rf"clip c0: bad_egomotion: {at(ego)}: .*BadZipFile"):
        read_clip(copy, "c0", CFG.window.cameras)


def test_a_damaged_hidden_state_cache_shard_is_named(tmp_path):
    """contract: a truncated shard of the drafter's hidden-state cache fails naming the shard and
    saying it may be deleted (its blocks are captured again)."""
    settings = {"target": "t", "block": 4}
    cache = HiddenStateCache(tmp_path, settings)
    cache.put(("c0", 0, 1), torch.zeros(2), torch.zeros(3, 2), torch.zeros(2, dtype=torch.long))
    shard = cache.flush()
    arrow = next(shard.glob("data-*.arrow"))
    arrow.write_bytes(arrow.read_bytes()[:-64])
    want = rf"{at(shard)}: a hidden-state cache shard that does not load"
    with pytest.raises(CorruptFileError, match=want):
        HiddenStateCache(tmp_path, settings)


@pytest.mark.slow
def test_a_job_on_a_dataset_with_a_damaged_frame_stops_before_its_first_step(tmp_path):
    """contract: a training job over a prepared dataset with garbage inside one stored frame stops
    before its first training step (no checkpoint written), naming the clip, the frame, the camera
    and the folder; it never trains and then dies in the evaluation."""
    from helpers.jobs import compose_job

    from flashdrive_train.jobs import sft
    from flashdrive_train.jobs.common import vla_config
    from flashdrive_train.jobs.training import ensure_prepared

    cfg = compose_job("sft", tmp_path, "trainer.max_steps=2", "eval.max_windows=2")
    path, _ = ensure_prepared(cfg, vla_config(cfg))
    ds = datasets.load_from_disk(str(path / "dataset"))
    held_out = ds[len(ds) - 1]  # any clip: the check covers training and held-out clips alike
    arrow = next((path / "dataset").glob("data-*.arrow"))
    data = bytearray(arrow.read_bytes())
    k = next(k for k, f in enumerate(held_out["frames"]) if data.count(f["bytes"]) == 1)  # its own bytes
    data[data.find(held_out["frames"][k]["bytes"]) + 60] ^= 0xA5
    arrow.write_bytes(bytes(data))
    del ds
    cams = held_out["cameras"]
    want = rf"clip {held_out['clip_id']} frame {k // len(cams)} of camera {cams[k % len(cams)]}"
    with pytest.raises(CorruptFileError, match=want):
        sft.run(cfg)
    assert not list((tmp_path / "run").rglob("*.ckpt"))
