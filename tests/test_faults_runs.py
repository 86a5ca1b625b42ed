"""Run folders and what a job leaves in them: paths of any characters in every override, a folder of
another run never written into, preemption anywhere (the nested base build included) continued by
the rerun, files that appear whole or not at all, damaged checkpoints named, and resumes refused when
the run-defining settings differ. The unit tests drive the toy Lightning job of ``test_cluster``; the
end-to-end ones (slow) run the CLI."""

import errno
import glob
import logging
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers.toy_fit import SignalAt, toy_job
from omegaconf import OmegaConf

from flashdrive_train.ckpt_check import check_whole, resumable
from flashdrive_train.files import CorruptFileError, atomic_write_text
from flashdrive_train.jobs import base, checkpoint_io, rundir

ODD = "cache ü, (x) 'q' \"d\" b\\"  # non-ASCII letters, space, comma, parentheses, quotes, backslash


# ---------------------------------------------------------------------------------------------
# paths of any characters


def test_the_nested_base_build_takes_a_cache_path_of_any_characters(tmp_path, monkeypatch):
    """contract: the nested base build composes its job under a cache folder whose path holds
    non-ASCII letters, spaces, commas, parentheses, quotes and a backslash, and builds it there
    (main: LexerNoViableAltException on the unquoted override)."""
    cache = tmp_path / ODD
    built = []
    monkeypatch.setattr(base, "build_once", lambda folder, build, who, what: built.append(folder) or folder)
    monkeypatch.setenv("FLASHDRIVE_CACHE", str(cache))  # as conf/paths/default.yaml reads it
    cfg = OmegaConf.create({"job": "streaming_ft", "paths": {"cache_dir": "${oc.env:FLASHDRIVE_CACHE}"}})
    base._cached_build(cfg, "sft", "tiny_base", ["debug=fdr"])
    assert built[0].parent == cache and built[0].name.startswith("tiny_base-")


def test_override_values_read_back_exactly():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for value in (ODD, "/a/${x}/b", "/plain/path_1.2", "a=b,c", "x\\'y", "end\\\\", "[1,2]"):
        parsed = parser.parse_override(rundir.override("k", value)).value()
        assert OmegaConf.create({"v": parsed}).v == value, value


# ---------------------------------------------------------------------------------------------
# a run dir is one run's


def test_a_finished_run_dir_is_refused_naming_what_is_there(tmp_path):
    """contract: a job started in a folder holding a finished run refuses before writing anything,
    naming the folder and its contents; the run's files are untouched."""
    out = tmp_path / "run"
    toy_job(out, 3)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(
        rundir.RunDirError, match=r"run holds config\.yaml, result\.json, checkpoints/.*finished toy"
    ):
        toy_job(out, 3)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_another_jobs_run_dir_is_refused(tmp_path):
    """contract: a folder holding an unfinished run of another job is refused, naming that job."""
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "config.yaml").write_text("job: sft\n")
    torch.save({"global_step": 1}, out / "checkpoints" / "last.ckpt")
    cfg = OmegaConf.create({"job": "streaming_ft", "paths": {"output_dir": str(out)}, "ckpt_path": None})
    with pytest.raises(rundir.RunDirError, match=r"a run of sft, not of streaming_ft"):
        rundir.claim_run_dir(cfg)


def test_resuming_another_checkpoint_into_an_unfinished_run_is_refused(tmp_path):
    """contract: ckpt_path from elsewhere into a folder holding this job's unfinished run would
    overwrite that run's checkpoints: refused; the folder's own checkpoint is accepted."""
    out = tmp_path / "run"
    with pytest.raises(rundir.Preempted):
        toy_job(out, 5, SignalAt(2, signal.SIGTERM))
    other = tmp_path / "other.ckpt"
    torch.save({"global_step": 1}, other)
    cfg = OmegaConf.merge(OmegaConf.load(out / "config.yaml"), {"ckpt_path": str(other)})  # the same run
    with pytest.raises(
        rundir.RunDirError, match=r"unfinished toy run, and ckpt_path=.*other\.ckpt is not one"
    ):
        rundir.claim_run_dir(cfg)
    own = OmegaConf.merge(cfg, {"ckpt_path": str(out / "checkpoints" / "sigterm.ckpt")})
    assert rundir.claim_run_dir(own) == out / "checkpoints" / "sigterm.ckpt"


# ---------------------------------------------------------------------------------------------
# whole or not at all


def test_a_full_disk_mid_checkpoint_names_the_file_and_keeps_the_last_whole_one(tmp_path, monkeypatch):
    """contract: ENOSPC halfway through a checkpoint write is an error naming the file; the file of
    that name written before stays whole, no partial file is left, and a resume finds it."""
    path = tmp_path / "checkpoints" / "last.ckpt"
    io = checkpoint_io.AtomicCheckpointIO()
    io.save_checkpoint({"global_step": 2, "w": torch.arange(1000.0)}, path)
    real_save = torch.save

    def full_disk(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        f.truncate(f.tell() // 2)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(
        OSError, match=r"last\.ckpt: could not be written: No space left.*disk is full.*unchanged"
    ):
        io.save_checkpoint({"global_step": 4, "w": torch.zeros(1000)}, path)
    monkeypatch.setattr(torch, "save", real_save)
    assert os.listdir(path.parent) == ["last.ckpt"]  # main: an 8.5 of 12.7 MB file under its name
    assert torch.load(path, weights_only=True)["global_step"] == 2
    assert resumable(path.parent) == [path]


def test_checkpoints_never_go_through_the_system_temp_folder(tmp_path, monkeypatch):
    """contract: a checkpoint is written beside its final name, so an unusable (full, missing) temp
    folder does not stop checkpointing (Lightning's TorchCheckpointIO stages it there)."""
    import tempfile

    from lightning.pytorch.plugins.io import TorchCheckpointIO

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "no such tmp"))
    with pytest.raises(FileNotFoundError, match="no such tmp"):  # main: what the jobs used
        TorchCheckpointIO().save_checkpoint({"step": 1}, tmp_path / "lightning.ckpt")
    checkpoint_io.AtomicCheckpointIO().save_checkpoint({"step": 1}, tmp_path / "ours.ckpt")
    assert torch.load(tmp_path / "ours.ckpt", weights_only=True) == {"step": 1}


def test_the_jobs_trainer_writes_checkpoints_atomically(tmp_path):
    """contract: every job's Trainer (training.build_trainer) saves through AtomicCheckpointIO."""
    from helpers.jobs import compose_job

    from flashdrive_train.jobs.training import build_trainer

    trainer = build_trainer(compose_job("sft", tmp_path, "logger=none"))
    assert isinstance(trainer.strategy.checkpoint_io, checkpoint_io.AtomicCheckpointIO)


def test_atomic_write_text_leaves_the_old_file_on_failure(tmp_path, monkeypatch):
    """contract: config.yaml / result.json writes go through a same-folder temporary file: a failed
    write leaves the previous content and no temporary file."""
    path = atomic_write_text(tmp_path / "result.json", '{"step": 1}')
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space")))
    with pytest.raises(OSError, match=r"result\.json: could not be written"):
        atomic_write_text(path, '{"step": 2}')
    assert path.read_text() == '{"step": 1}' and os.listdir(tmp_path) == ["result.json"]


def test_a_damaged_checkpoint_is_refused_naming_it_and_the_newest_whole_one(tmp_path, caplog):
    """contract: resuming from a truncated or empty .ckpt names the file and what is wrong, and offers
    the newest whole checkpoint beside it; the automatic resume skips it."""
    ckpts = tmp_path / "run" / "checkpoints"
    toy_job(tmp_path / "run", 4)  # last.ckpt and trained.ckpt, whole
    good = ckpts / "trained.ckpt"
    damaged = ckpts / "step0000009.ckpt"
    damaged.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(
        CorruptFileError, match=r"step0000009\.ckpt: .*not a whole checkpoint archive.*newest whole"
    ):
        check_whole(damaged)
    (ckpts / "empty.ckpt").write_bytes(b"")
    with pytest.raises(CorruptFileError, match=r"empty\.ckpt: empty \(0 bytes\)"):
        check_whole(ckpts / "empty.ckpt")
    assert damaged not in resumable(ckpts) and good in resumable(ckpts)
    (tmp_path / "run" / "result.json").unlink()  # as if cut short after training: it resumes
    cfg = OmegaConf.load(tmp_path / "run" / "config.yaml")
    with caplog.at_level(logging.WARNING, logger="flashdrive_train"):
        assert rundir.claim_run_dir(cfg) == good  # the newest whole one, the damaged newer ones skipped
    assert f"skipping {damaged}: " in caplog.text and "not a whole checkpoint archive" in caplog.text


# ---------------------------------------------------------------------------------------------
# an exact resume means the same settings


def test_a_resume_with_other_run_settings_is_refused_naming_each(tmp_path):
    """contract: restarting a run with another batch size, data or world size is refused, naming each
    setting with both values, before training; resume_allow_changes lets a named change through."""
    out = tmp_path / "run"
    with pytest.raises(rundir.Preempted):
        toy_job(out, 5, SignalAt(2, signal.SIGTERM))
    other = {"data": {"batch_size": 4, "num_clips": 9}, "trainer": {"devices": 2}}
    with pytest.raises(rundir.RunDirError) as refused:
        toy_job(out, 5, settings=other)
    message = str(refused.value)
    for named in ("data.batch_size: 2 -> 4", "data.num_clips: None -> 9", "trainer.devices: 1 -> 2"):
        assert named in message
    assert "resume_allow_changes=[data.batch_size,data.num_clips,trainer.devices]" in message
    # a learning rate or max_steps may change; a listed change passes
    allowed = {**other, "trainer": {"devices": 1}, "resume_allow_changes": ["data"]}
    _, result, _ = toy_job(out, 5, settings=allowed)
    assert result["step"] == 5


def test_a_checkpoint_from_another_run_dir_is_checked_against_its_runs_settings(tmp_path):
    """contract: ckpt_path=<another run's checkpoint> is checked against that run's config.yaml."""
    with pytest.raises(rundir.Preempted):
        toy_job(tmp_path / "a", 5, SignalAt(2, signal.SIGTERM))
    ckpt = str(tmp_path / "a" / "checkpoints" / "sigterm.ckpt")
    changes = {"paths": {"output_dir": str(tmp_path / "b")}, "ckpt_path": ckpt, "seed": 1}
    cfg = OmegaConf.merge(OmegaConf.load(tmp_path / "a" / "config.yaml"), changes)
    with pytest.raises(rundir.RunDirError, match=r"seed: 0 -> 1"):
        rundir.claim_run_dir(cfg)


# ---------------------------------------------------------------------------------------------
# end to end (slow): the CLI preempted while it builds the tiny base, under an odd cache path


def _wait_for(pattern: str, child: subprocess.Popen, timeout: float = 300) -> None:
    end = time.time() + timeout
    while not glob.glob(pattern) and child.poll() is None and time.time() < end:
        time.sleep(0.05)


@pytest.mark.slow
def test_preempted_during_the_nested_base_build_the_rerun_continues_that_build(tmp_path):
    """contract: SIGTERM while streaming_ft builds its tiny base (under a cache path of odd characters)
    ends the job 143 with one line naming the rerun; that command continues the base build from its
    own checkpoint in the same cache folder (same tag) and finishes the job; a later job of another
    kind pointed at that run dir is refused and changes nothing there."""
    cache = tmp_path / ODD
    out = tmp_path / "ft"
    env = {**os.environ, "FLASHDRIVE_CACHE": str(cache), "OMP_NUM_THREADS": "1"}
    inner = '["debug=fdr","trainer.fast_dev_run=false","trainer.max_steps=10","data.prepare_workers=0",'
    inner += '"callbacks.checkpoint.every_n_train_steps=2"]'
    args = [
        "streaming_ft",
        "debug=fdr",
        "logger=none",
        f"base_sft_overrides={inner}",
        "data.prepare_workers=0",
    ]
    args.append(f"hydra.run.dir={out}")
    child = subprocess.Popen(
        [sys.executable, "-m", "flashdrive_train", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    _wait_for(glob.escape(str(cache)) + "/tiny_base-*/checkpoints/step*.ckpt", child)
    child.send_signal(signal.SIGTERM)
    log = child.communicate(timeout=300)[0]
    assert child.returncode == 143, log[-3000:]  # main: 0, and no result
    (line,) = [x for x in log.splitlines() if "to continue, rerun" in x]
    assert "stopped by SIGTERM while building the tiny_base" in line and "sigterm.ckpt" in line
    (build,) = glob.glob(glob.escape(str(cache)) + "/tiny_base-*")
    stopped_at = torch.load(Path(build) / "checkpoints" / "sigterm.ckpt", weights_only=True)["global_step"]
    assert 0 < stopped_at < 10

    words = shlex.split(line.split("to continue, rerun ", 1)[1])
    assert words[:3] == ["python", "-m", "flashdrive_train"]
    rerun = subprocess.run([sys.executable, *words[1:]], capture_output=True, text=True, env=env, timeout=600)
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    assert f"resuming from {build}/checkpoints/sigterm.ckpt" in rerun.stdout + rerun.stderr
    assert glob.glob(glob.escape(str(cache)) + "/tiny_base-*") == [build]  # the same tag
    assert OmegaConf.load(Path(build) / "result.json").step == 10
    assert (out / "result.json").is_file()

    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    other = subprocess.run(
        [sys.executable, "-m", "flashdrive_train", "sft", "debug=fdr", "logger=none", f"hydra.run.dir={out}"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert other.returncode == 1 and f"{out} holds config.yaml, result.json" in other.stderr
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before  # .hydra/ included


def test_a_checkpoint_moved_from_its_run_still_refuses_other_settings(tmp_path):
    """contract: checkpoints carry their run-defining settings and world size, so a resume from one
    away from its run dir (no config.yaml beside it) is refused too, naming each difference."""
    import lightning as L
    from helpers.toy_fit import Toy, loader

    from flashdrive_train.jobs.callbacks import SameRunSettings

    def fit(settings, ckpt=None):
        cfg = OmegaConf.create({"data": {"batch_size": 2}, "model": {"layers": 1}, "seed": 0, **settings})
        trainer = L.Trainer(
            max_steps=3,
            callbacks=[SameRunSettings(cfg)],
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            accelerator="cpu",
        )
        trainer.fit(Toy(), loader(), ckpt_path=ckpt, weights_only=True)
        return trainer

    fit({}).save_checkpoint(tmp_path / "moved.ckpt")
    with pytest.raises(rundir.RunDirError, match=r"moved\.ckpt: not an exact resume: .*seed: 0 -> 3"):
        fit({"seed": 3}, tmp_path / "moved.ckpt")
    fit({"seed": 3, "resume_allow_changes": ["seed"]}, tmp_path / "moved.ckpt")


def _unfinished(out: Path, *ckpts: str):
    cfg = OmegaConf.create({"job": "toy", "paths": {"output_dir": str(out)}, "ckpt_path": None, "seed": 0})
    (out / "checkpoints").mkdir(parents=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    for name in ckpts:
        torch.save({"global_step": 2}, out / "checkpoints" / name)
        time.sleep(0.01)  # distinct modification times: the newest is the last named
    return cfg


def test_a_run_stopped_by_a_non_finite_loss_is_not_resumed_blindly(tmp_path):
    """contract: a restart in a run dir whose newest checkpoint is last-good.ckpt (the run stopped on a
    NaN/inf loss) is refused, naming it: resuming its periodic checkpoint would blow up again; the
    deliberate ckpt_path=<last-good.ckpt> is accepted."""
    out = tmp_path / "run"
    cfg = _unfinished(out, "step0000002.ckpt", "last-good.ckpt")
    with pytest.raises(
        rundir.RunDirError, match=r"stopped on a non-finite loss; .*ckpt_path=.*last-good\.ckpt"
    ):
        rundir.claim_run_dir(cfg)
    deliberate = OmegaConf.merge(cfg, {"ckpt_path": str(out / "checkpoints" / "last-good.ckpt")})
    assert rundir.claim_run_dir(deliberate) == out / "checkpoints" / "last-good.ckpt"


def test_a_restart_keeps_the_earlier_starts_csv_metrics(tmp_path):
    """contract: resuming in the same run dir keeps the metrics the earlier start logged (Lightning's
    CSV logger deletes csv/metrics.csv when it starts) as csv/metrics.<n>.csv; the probe Hydra runs
    first moves nothing."""
    out = tmp_path / "run"
    cfg = _unfinished(out, "last.ckpt")
    (out / "csv").mkdir()
    (out / "csv" / "metrics.csv").write_text("step,loss\n0,1.0\n")
    assert rundir.claim_run_dir(cfg.copy(), probe=True) == out / "checkpoints" / "last.ckpt"
    assert (out / "csv" / "metrics.csv").is_file()
    assert rundir.claim_run_dir(cfg) == out / "checkpoints" / "last.ckpt"
    assert cfg.ckpt_path == str(out / "checkpoints" / "last.ckpt")
    assert (out / "csv" / "metrics.1.csv").read_text() == "step,loss\n0,1.0\n"
    assert not (out / "csv" / "metrics.csv").exists()


def test_report_files_are_whole_or_not_at_all(tmp_path, monkeypatch):
    """contract: the report's markdown, CSV tables, PNGs and the config tree go through the same
    same-folder write as checkpoints: on a full disk the file of that name keeps its old content and no
    partial or temporary file is left."""
    from flashdrive_train.jobs.logs import write_table_csv
    from flashdrive_train.report import Table, save_figure, subplots, write_markdown

    table = Table("t", ["a", "b"])
    table.add_row("1", "2")
    fig, _ = subplots()
    writers = {
        "report.md": lambda p: write_markdown(p, "# new"),
        "table.csv": lambda p: write_table_csv(table, p),
        "plot.png": lambda p: save_figure(fig, p),
    }
    for name in writers:
        (tmp_path / name).write_text("old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    for name, write in writers.items():
        with pytest.raises(OSError, match=rf"{name}: could not be written"):
            write(tmp_path / name)
        assert (tmp_path / name).read_text() == "old", name
    assert sorted(os.listdir(tmp_path)) == sorted(writers)


def test_callbacks_and_loggers_take_a_path_holding_an_interpolation_sign(tmp_path):
    """contract: a run dir holding ``${`` reaches the checkpoint callbacks and the logger as written
    (Hydra's instantiate resolved their entries twice and read it as an interpolation)."""
    from helpers.jobs import compose_job

    from flashdrive_train.jobs.callbacks import PeriodicCheckpoint
    from flashdrive_train.jobs.training import build_trainer

    odd = tmp_path / "run ${x} ü"
    cfg = compose_job("sft", tmp_path, "logger=csv", rundir.override("paths.output_dir", odd))
    trainer = build_trainer(cfg)
    (periodic,) = [c for c in trainer.callbacks if isinstance(c, PeriodicCheckpoint)]
    assert str(periodic.dirpath) == f"{odd}/checkpoints"
    assert trainer.logger.save_dir == str(odd)
