"""Bad inputs named, and named early: a ckpt_path that is missing, damaged or another job's; a base
with a tensor of the wrong dtype, a NaN/inf weight, another model's config.json, a shard outside its
folder; prepared folders that are damaged, the user's or read-only; prepare's workers on a signal."""

from __future__ import annotations

import errno
import importlib
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import time

import lightning as L
import numpy as np
import pytest
import torch
from helpers.jobs import compose_job
from helpers.release import write_release
from safetensors.torch import load_file, save_file

import flashdrive_train.data.prepare as prep
import flashdrive_train.data.prepare_workers as prepare_workers
from flashdrive_train.ckpt_check import CheckpointJobError, check_checkpoint_file
from flashdrive_train.data.clip import Clip, ClipError
from flashdrive_train.data.prepare import prepare, prepare_configured
from flashdrive_train.data.windows import WindowSpec
from flashdrive_train.files import CorruptFileError
from flashdrive_train.jobs.training import RecordJob, build_trainer
from flashdrive_train.model import Base, load_vla
from flashdrive_train.model.config import ConfigFieldError
from flashdrive_train.model.config_limits import ConfigRangeError, check_memory_plan
from flashdrive_train.model.loading import CheckpointMismatchError
from flashdrive_train.model.presets import load_preset

CFG = load_preset("tiny")
SHARD = "model-00002-of-00003.safetensors"
INDEX = "model.safetensors.index.json"


def at(path) -> str:
    return re.escape(str(path))


# ------------------------------------------------------------------ ckpt_path, before any work


@pytest.fixture
def reached(monkeypatch):
    """Make each job's data prepare and base build fail loudly: a check that comes after them fails."""

    def boom(*a, **k):
        raise AssertionError("the job prepared data or built a base before refusing its input")

    for job in ("sft", "streaming_ft", "drafter"):
        module = importlib.import_module(f"flashdrive_train.jobs.{job}")
        for name in ("ensure_prepared", "resolve_base"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, boom)


@pytest.mark.parametrize("job", ["sft", "streaming_ft", "drafter"])
def test_a_missing_ckpt_path_is_refused_before_prepare_or_a_base_build(tmp_path, reached, job):
    """contract: `<job> ckpt_path=<missing file>` fails at start naming the file and what it should be,
    before data is prepared or the cached base is built."""
    missing = tmp_path / "nope.ckpt"
    cfg = compose_job(job, tmp_path, f"ckpt_path={missing}")
    run = importlib.import_module(f"flashdrive_train.jobs.{job}").run
    with pytest.raises(
        FileNotFoundError, match=rf"ckpt_path={at(missing)}: no such file; expected a Lightning"
    ):
        run(cfg)


def test_every_missing_input_folder_is_named_at_once(tmp_path, reached):
    """contract: missing base, backbone and data.root are all named in one error at start."""
    cfg = compose_job(
        "streaming_ft",
        tmp_path,
        f"base={tmp_path / 'b'}",
        f"backbone={tmp_path / 'bb'}",
    )
    run = importlib.import_module("flashdrive_train.jobs.streaming_ft").run
    with pytest.raises(FileNotFoundError, match="cannot start") as err:
        run(cfg)
    assert f"base={tmp_path / 'b'}: no such folder" in str(err.value)
    assert f"backbone={tmp_path / 'bb'}: no such folder" in str(err.value)


def _ckpt(path, **entries):
    """A checkpoint as Lightning writes one (a torch zip archive), with a 1 MB tensor."""
    state = {"state_dict": {"model.vlm.w": torch.ones(256, 1024)}, "global_step": 3, "loops": {}}
    torch.save({**state, **entries}, path)
    return path


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda p: p.write_bytes(b""), "empty \\(0 bytes\\)"),
        (
            lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
            "not a whole checkpoint archive",
        ),
        (lambda p: p.write_bytes(p.read_bytes()[:-30]), "not a whole checkpoint archive"),
        (lambda p: p.write_bytes(b"\x00garbage" * 1000), "not a whole checkpoint archive"),
        (lambda p: torch.save({"weights": torch.ones(2)}, p), "not a Lightning training state"),
    ],
    ids=["empty", "half", "tail-cut", "garbage", "not-lightning"],
)
def test_a_damaged_checkpoint_is_named_with_what_was_expected(tmp_path, damage, message):
    """contract: an empty, truncated, garbage or non-Lightning .ckpt fails naming the file, its size
    and what it should be (not torch's EOFError or unnamed PytorchStreamReader error)."""
    path = _ckpt(tmp_path / "step0000003.ckpt")
    check_checkpoint_file(path)
    damage(path)
    with pytest.raises(CorruptFileError, match=rf"{at(path)}: .*{message}") as err:
        check_checkpoint_file(path)
    assert "expected a Lightning checkpoint" in str(err.value)


def test_a_folder_as_ckpt_path_names_the_checkpoints_in_it(tmp_path):
    _ckpt(tmp_path / "last.ckpt")
    with pytest.raises(IsADirectoryError, match=rf"ckpt_path={at(tmp_path)} is a folder.*last\.ckpt"):
        check_checkpoint_file(tmp_path)


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_a_checkpoint_of_another_job_is_refused_naming_both(tmp_path):
    """contract: every training checkpoint names its job; resuming it in another job fails naming the
    checkpoint, its job and the job resuming (not Lightning's "different number of parameter groups")."""
    trainer = L.Trainer(
        max_steps=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[RecordJob("sft")],
        default_root_dir=tmp_path,
    )
    trainer.fit(_Tiny(), torch.utils.data.DataLoader(torch.ones(2, 2), batch_size=1))
    path = tmp_path / "sft.ckpt"
    trainer.save_checkpoint(path)
    assert check_checkpoint_file(path, job="sft")["global_step"] == 1
    jobs = [c.job for c in build_trainer(compose_job("sft", tmp_path)).callbacks if isinstance(c, RecordJob)]
    assert jobs == ["sft"]  # every job's trainer records it
    want = rf"ckpt_path={at(path)} is a sft checkpoint \(step 1\); this is streaming_ft"
    with pytest.raises(CheckpointJobError, match=want):
        check_checkpoint_file(path, job="streaming_ft")


@pytest.mark.parametrize(
    ("entries", "job"),
    [
        ({"frozen_parts": {"saved": ["expert"]}}, "streaming_ft"),
        ({"drafter_config": {}}, "drafter"),
        ({}, "sft"),
    ],
)
def test_a_checkpoint_without_a_job_record_is_known_by_its_entries(tmp_path, entries, job):
    """contract: checkpoints written before they named their job are known by what they hold."""
    path = _ckpt(tmp_path / "old.ckpt", **entries)
    other = "sft" if job != "sft" else "drafter"
    with pytest.raises(CheckpointJobError, match=f"is a {job} checkpoint"):
        check_checkpoint_file(path, job=other)


# ------------------------------------------------------------------ a base's tensors and config


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("release"), "alpamayo_r1", num_shards=3)


@pytest.fixture
def copy(release, tmp_path):
    return shutil.copytree(release.checkpoint, tmp_path / release.checkpoint.name)


def _edit_shard(folder, edit) -> str:
    """Apply ``edit`` to the first floating tensor of the second shard; returns its name."""
    tensors = load_file(str(folder / SHARD))
    name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)
    tensors[name] = edit(tensors[name])
    save_file(tensors, str(folder / SHARD), metadata={"format": "pt"})
    return name


def test_a_base_tensor_stored_as_an_integer_is_named_from_the_header(release, copy):
    """contract: a base tensor stored as int64 fails before any weight is read, naming the tensor,
    its shard and the dtype expected (not torch's "Only Tensors of floating point" nor a false claim
    that shapes differ)."""
    name = _edit_shard(copy, lambda t: t.to(torch.int64))
    want = (
        rf"{at(copy)}: 1 tensors of the wrong kind .* {re.escape(name)} in {SHARD}: stored as I64, expected"
    )
    with pytest.raises(CheckpointMismatchError, match=want):
        Base.resolve(copy, backbone=release.backbone).check()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_nan_or_inf_base_weight_is_refused_at_load(release, copy, bad):
    """contract: a base weight holding NaN or inf is refused when it is read, naming the tensor and its
    shard (not a NaN loss at step 0 that names nothing)."""

    def poison(t):
        t = t.clone()
        t.view(-1)[3] = bad
        return t

    name = _edit_shard(copy, poison)
    want = rf"{at(copy)}: 1 tensors hold NaN or inf, e.g. {re.escape(name)} \(in {SHARD}\)"
    with pytest.raises(CheckpointMismatchError, match=want):
        load_vla(copy, backbone=release.backbone)


def test_another_models_config_as_base_is_named(release, tmp_path, copy):
    """contract: a plain Qwen3 config.json as base= fails naming config.json and model_type (not
    `vlm_name_or_path=None ... huggingface-cli download None`); an Alpamayo config naming no backbone
    fails naming vlm_name_or_path."""
    qwen = tmp_path / "qwen3"
    qwen.mkdir()
    (qwen / "config.json").write_text(
        json.dumps({"model_type": "qwen3", "architectures": ["Qwen3ForCausalLM"], "hidden_size": 64})
    )
    want = rf"{at(qwen / 'config.json')}: model_type='qwen3' is not an Alpamayo checkpoint's config"
    with pytest.raises(ConfigFieldError, match=want) as err:
        Base.resolve(qwen).check()
    assert "architectures=['Qwen3ForCausalLM']" in str(err.value) and "huggingface-cli" not in str(err.value)
    d = json.loads((copy / "config.json").read_text())
    del d["vlm_name_or_path"]
    (copy / "config.json").write_text(json.dumps(d))
    with pytest.raises(
        ConfigFieldError, match=rf"{at(copy / 'config.json')}: vlm_name_or_path=None and no vlm"
    ):
        Base.resolve(copy).check()


def test_an_index_naming_a_shard_outside_its_folder_is_refused(release, copy):
    """contract: a safetensors index naming ../outside.safetensors is refused naming index and shard,
    and nothing outside the folder is read."""
    shutil.copy(copy / SHARD, copy.parent / "outside.safetensors")
    index = json.loads((copy / INDEX).read_text())
    index["weight_map"] = {
        k: "../outside.safetensors" if v == SHARD else v for k, v in index["weight_map"].items()
    }
    (copy / INDEX).write_text(json.dumps(index))
    want = rf"{at(copy / INDEX)} names shards outside its folder \('\.\./outside\.safetensors'\)"
    with pytest.raises(CorruptFileError, match=want):
        Base.resolve(copy, backbone=release.backbone).check()


def test_an_architecture_field_out_of_any_sane_range_is_named_before_a_module_is_built(release, tmp_path):
    """contract: a backbone config.json claiming more text layers than 8x any preset's fails naming the
    file, the key and the range, before anything is built (100,000 layers used to run for minutes to
    8 GB; 300 here keeps this test fast even without the check, which then fails on the shapes)."""
    backbone = shutil.copytree(release.backbone, tmp_path / "backbone")
    d = json.loads((backbone / "config.json").read_text())
    d["text_config"]["num_hidden_layers"] = 300
    (backbone / "config.json").write_text(json.dumps(d))
    want = rf"{at(backbone / 'config.json')}: text_config: num_hidden_layers=300 outside any sane range"
    with pytest.raises(ConfigRangeError, match=want + r" .*num_hidden_layers <= 288"):
        Base.resolve(release.checkpoint, backbone=backbone).check()


def test_a_model_far_larger_than_the_machine_is_refused_before_allocation():
    """contract: a model whose bf16 parameters exceed 4x the machine's RAM and GPU memory is refused
    naming its size fields; the presets that fit pass."""
    real = load_preset("alpamayo_r1")  # ~10.9B parameters: ~20 GiB in bf16
    with pytest.raises(
        ConfigRangeError, match=r"x: the model would hold about 20 GiB .*num_hidden_layers=36"
    ):
        check_memory_plan(real, "x", available=2**30)
    check_memory_plan(real, "x", available=8 * 2**30)
    check_memory_plan(CFG, "x")


# ------------------------------------------------------------------ prepared folders


class _Clips:
    """Two smooth clips, one window long each (cheap to prepare)."""

    def __init__(self, delay: float = 0.0):
        self.n, self.delay = WindowSpec.from_config(CFG.window).min_poses, delay

    def clip_ids(self):
        return ["clip-a", "clip-b"]

    def load(self, clip_id):
        time.sleep(self.delay)
        ts = np.arange(self.n, dtype=np.int64) * 100_000
        frames = {c: np.full((self.n, 32, 32, 3), 7, np.uint8) for c in CFG.window.cameras}
        xyz = np.stack([np.arange(self.n, dtype=np.float64), np.zeros(self.n), np.zeros(self.n)], 1)
        quat = np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1))
        return Clip(clip_id, frames, {c: ts for c in frames}, ts, xyz, quat, {})

    def describe(self):
        return {"source": "test-clips"}


@pytest.fixture
def configured(tmp_path, monkeypatch):
    """``prepare_configured`` over ``_Clips``: (prepare into the cache, prepare into a user's folder)."""
    monkeypatch.setattr(prep, "make_source", lambda *a, **k: _Clips())

    def run(prepared_dir=None):
        data = {"prepared_root": str(tmp_path / "cache"), "prepared_dir": prepared_dir}
        return prepare_configured(data, CFG, progress=False)

    return run


@pytest.mark.parametrize("record", ["settings.json", "summary.json"])
def test_a_damaged_record_in_the_cache_is_rebuilt(configured, record):
    """contract: a truncated settings.json or summary.json in the project's cache is rebuilt (logged)
    by the next job, which then reads it (not a bare JSONDecodeError on every rerun)."""
    out, first = configured()
    (out / record).write_text((out / record).read_text()[:20])
    again, summary = configured()
    assert again == out and summary.fingerprint == first.fingerprint
    json.loads((out / record).read_text())  # whole again
    assert configured()[1].reused_parts == 0  # read as complete, nothing rebuilt a second time


@pytest.mark.parametrize("record", ["settings.json", "summary.json"])
def test_a_damaged_record_in_a_users_folder_is_named_with_the_command_that_clears_it(
    configured, tmp_path, record
):
    """contract: in a data.prepared_dir the user gave, a truncated record is named with its file and the
    one command that clears the folder; prepare deletes nothing there."""
    out = tmp_path / "mine"
    configured(str(out))
    (out / record).write_text('{"fingerprint": ')
    with pytest.raises(CorruptFileError, match=rf"{at(out / record)}: not valid JSON") as err:
        configured(str(out))
    assert f"`rm -r {out}`" in str(err.value)
    assert (out / record).read_text() == '{"fingerprint": '


def test_a_folder_of_the_users_files_is_refused_as_prepared_dir(tmp_path, reached):
    """contract: data.prepared_dir=<a non-empty folder prepare never wrote> is refused naming the folder
    and what is in it, at the job's start and by prepare itself; its files stay untouched."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("x")
    want = rf"data.prepared_dir={at(mine)}: holds thesis.tex and no settings.json, so it is not a prepared"
    with pytest.raises(FileExistsError, match=want):
        prepare(_Clips(), mine, CFG, progress=False)
    cfg = compose_job("streaming_ft", tmp_path, f"data.prepared_dir={mine}")
    with pytest.raises(FileExistsError, match=want):
        importlib.import_module("flashdrive_train.jobs.streaming_ft").run(cfg)
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]


def test_a_complete_read_only_cache_is_read_without_the_write_lock(configured, monkeypatch):
    """contract: a complete prepared folder is read without taking its write lock, so a read-only
    shared cache works; only a build takes the lock. (Tests run as root, whom chmod does not stop: the
    read-only filesystem is simulated by a lock that fails with EROFS, as open() does there.)"""
    out, first = configured()

    def read_only(folder):
        raise OSError(errno.EROFS, "Read-only file system", str(folder / ".prepare.lock"))

    monkeypatch.setattr(prep, "write_lock", read_only)
    assert configured()[1].fingerprint == first.fingerprint
    (out / "summary.json").unlink()  # incomplete: a build needs the lock
    with pytest.raises(OSError, match="Read-only file system"):
        configured()


# ------------------------------------------------------------------ prepare's workers on a signal


class _Slow(_Clips):
    def load(self, clip_id):
        time.sleep(1.0)
        raise ClipError(clip_id, ClipError.TOO_SHORT, "slow")


def test_a_worker_exits_quietly_on_sigint_and_a_closed_pipe(tmp_path):
    """contract: a prepare worker ignores SIGINT (the parent, which gets it too, stops the workers) and
    ends quietly when the parent's end of its pipe is gone (no KeyboardInterrupt or BrokenPipeError
    traceback from each worker)."""
    ctx = mp.get_context("fork")
    mine, theirs = ctx.Pipe()
    spec = WindowSpec.from_config(CFG.window)

    def worker():
        mine.close()  # as a forkserver's child, it holds only its own end
        prepare_workers._worker(theirs, _Slow(), CFG.window.cameras, (32, 32), spec)

    proc = ctx.Process(target=worker)
    proc.start()
    theirs.close()
    mine.send("clip-a")
    time.sleep(0.3)  # loading: inside the source's sleep
    os.kill(proc.pid, signal.SIGINT)
    mine.close()  # the parent is gone: the worker's reply finds no reader
    proc.join(20)
    if proc.exitcode is None:
        proc.kill()
    assert proc.exitcode == 0, f"the worker ended with exit code {proc.exitcode}"
