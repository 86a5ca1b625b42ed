"""Runs on a cluster: SLURM's warning signal (SIGUSR1) checkpoints the step and requeues the job, whose
next start in the same run dir resumes at the same step and data position; Ctrl-C stops the same way;
the launchers give every rank and every requeue one run dir. SLURM is faked: its environment
variables, and an ``scontrol`` on PATH that records what it was asked."""

import logging
import os
import shlex
import signal
import subprocess
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from helpers.toy_fit import SignalAt, toy_job
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from lightning.fabric.plugins.environments import SLURMEnvironment
from omegaconf import OmegaConf

from flashdrive_train.jobs import rundir
from flashdrive_train.paths import CONF_DIR, RECIPES_DIR

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def slurm(tmp_path, monkeypatch):
    """A fake SLURM allocation of one task; returns the file ``scontrol`` appends its arguments to."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "scontrol_calls"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> "{calls}"\n')
    (bin_dir / "scontrol").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    for key, value in {
        "SLURM_JOB_ID": "4242",
        "SLURM_JOB_NAME": "streaming_ft",
        "SLURM_NTASKS": "1",
        "SLURM_NTASKS_PER_NODE": "1",
        "SLURM_NNODES": "1",
        "SLURM_NODEID": "0",
        "SLURM_PROCID": "0",
        "SLURM_LOCALID": "0",
        "SLURM_NODELIST": "node001",
    }.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("SLURM_ARRAY_JOB_ID", raising=False)
    return calls


def test_sigusr1_checkpoints_requeues_and_the_requeued_start_resumes_exactly(tmp_path, slurm, caplog):
    """contract: under SLURM, SIGUSR1 (sbatch --signal=SIGUSR1@90) mid-run finishes the step, saves
    checkpoints/sigterm.ckpt, requeues the job (scontrol requeue <job id>) and exits 138 with the
    line to rerun; the requeued start in the same run dir resumes from that checkpoint with no
    ckpt_path given, at the same step and data position: the batches and weights of the two starts
    equal one uninterrupted run's."""
    straight, _, _ = toy_job(tmp_path / "straight", 5)
    out = tmp_path / "slurm" / "4242"
    with pytest.raises(rundir.Preempted) as stopped:
        toy_job(out, 5, SignalAt(2, signal.SIGUSR1))
    assert stopped.value.code == 128 + signal.SIGUSR1
    assert "stopped by SIGUSR1 at step 2, saved as" in stopped.value.line
    assert f"paths.output_dir={out}" in stopped.value.line  # the rerun: the same run dir
    assert slurm.read_text().split() == ["requeue", "4242"]
    saved = torch.load(out / "checkpoints" / "sigterm.ckpt", weights_only=True)
    assert saved["global_step"] == 2
    assert not (out / "export").exists() and not (out / "result.json").exists()

    caplog.set_level(logging.INFO)
    resumed, result, trainer = toy_job(out, 5)  # the requeued job: same command, same run dir
    assert isinstance(trainer._accelerator_connector.cluster_environment, SLURMEnvironment)
    assert "resuming from" in caplog.text and "sigterm.ckpt" in caplog.text
    assert result["step"] == 5
    assert len(resumed.seen) == 3  # steps 3..5 only
    assert torch.equal(resumed.layer.weight, straight.layer.weight)
    assert torch.equal(torch.load(out / "export" / "toy.pt")["weight"], straight.layer.weight)


def test_the_resumed_start_sees_the_batches_the_stopped_one_did_not(tmp_path, slurm):
    """contract: the data position survives the requeue: the stopped start's batches followed by the
    resumed start's are the uninterrupted run's, in order."""
    straight, _, _ = toy_job(tmp_path / "straight", 5)
    out = tmp_path / "run"
    seen: list = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            seen.append(batch.tolist())

    with pytest.raises(rundir.Preempted):
        toy_job(out, 5, Record(), SignalAt(2, signal.SIGUSR1))
    resumed, _, _ = toy_job(out, 5)
    assert seen + resumed.seen == straight.seen


def test_ctrl_c_mid_training_checkpoints_and_exits_130(tmp_path, caplog):
    """contract: Ctrl-C (SIGINT) mid-training behaves like SIGTERM: the step finishes, sigterm.ckpt
    holds it, the job exits 130 with the line to rerun, and the progress line says where it stopped,
    not "(done)"; the rerun in the same run dir continues to the end."""
    caplog.set_level(logging.INFO, logger="flashdrive_train")
    out = tmp_path / "run"
    with pytest.raises(rundir.Preempted) as stopped:
        toy_job(out, 5, SignalAt(2, signal.SIGINT))
    assert stopped.value.code == 130 and "stopped by SIGINT at step 2" in stopped.value.line
    assert torch.load(out / "checkpoints" / "sigterm.ckpt", weights_only=True)["global_step"] == 2
    assert "(done)" not in caplog.text and "train: stopped at step 2 of 5 (preempted)" in caplog.text
    _, result, _ = toy_job(out, 5)
    assert result["step"] == 5


def test_sigterm_outside_training_names_the_rerun(tmp_path):
    """contract: a preemption signal before or after training (a prepare, a base build, the
    evaluation) ends the job at once with 128 + signal and the line to rerun, which resumes from
    the run's newest checkpoint."""
    out = tmp_path / "run"
    _, result, _ = toy_job(out, 3)
    (out / "result.json").unlink()  # as if the evaluation had been cut short
    cfg = OmegaConf.create({"job": "toy", "paths": {"output_dir": str(out)}})
    rundir.handle_preemption(cfg)
    with pytest.raises(rundir.Preempted) as stopped:
        os.kill(os.getpid(), signal.SIGTERM)
    assert stopped.value.code == 143
    assert "trained.ckpt" in stopped.value.line and "it resumes from" in stopped.value.line


# ---------------------------------------------------------------------------------------------
# the launchers


def _dry_run(*args: str, env: dict[str, str]) -> list[str]:
    done = subprocess.run(
        ["bash", str(ROOT / "scripts" / "launch.sh"), *args],
        capture_output=True,
        text=True,
        env={**os.environ, "DRY_RUN": "1", "PYTHON": "python", **env},
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    return shlex.split(done.stdout)


def _run_dir(words: list[str], monkeypatch, root: Path) -> str:
    """The run dir Hydra composes from a launcher command's ``hydra.run.dir`` override."""
    monkeypatch.setenv("FLASHDRIVE_ROOT", str(root))
    (given,) = [w for w in words if w.startswith("hydra.run.dir=")]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("sft", overrides=[given], return_hydra_config=True)
        return cfg.hydra.run.dir


def test_slurm_mode_keeps_one_run_dir_under_flashdrive_root_across_requeues(tmp_path, monkeypatch):
    """contract: launch.sh's slurm mode derives the run dir from the job id (the same on every node
    and after every requeue) under FLASHDRIVE_ROOT, and starts one task per GPU with srun."""
    root = tmp_path / "my root, (shared)"
    env = {"SLURM_JOB_ID": "4242", "SLURM_NNODES": "2", "FLASHDRIVE_ROOT": str(root)}
    words = _dry_run("slurm", "8", "sft", "data.root=/d", env=env)
    assert words[:2] == ["srun", "--ntasks-per-node=8"]
    assert "trainer.devices=8" in words and "trainer.num_nodes=2" in words
    assert _run_dir(words, monkeypatch, root) == f"{root}/logs/sft/slurm/4242"  # main: ignores the root
    assert words == _dry_run("slurm", "8", "sft", "data.root=/d", env=env)  # the requeued job's
    array = _dry_run("slurm", "8", "sft", env={**env, "SLURM_ARRAY_JOB_ID": "9", "SLURM_ARRAY_TASK_ID": "3"})
    assert _run_dir(array, monkeypatch, root) == f"{root}/logs/sft/slurm/9_3"


def test_torchrun_mode_spans_nodes_with_a_c10d_rendezvous(tmp_path, monkeypatch):
    """contract: launch.sh's torchrun mode with NNODES > 1 uses a c10d rendezvous at RDZV_ENDPOINT and
    a run dir every node agrees on (from RUN_ID, not the clock); one node stays --standalone."""
    env = {"NNODES": "2", "RDZV_ENDPOINT": "node001:29500", "RUN_ID": "exp7"}
    words = _dry_run("torchrun", "8", "sft", env=env)
    for part in ("--nnodes=2", "--rdzv-backend=c10d", "--rdzv-endpoint=node001:29500", "--rdzv-id=exp7"):
        assert part in words
    assert "--standalone" not in words and "trainer.num_nodes=2" in words
    assert _run_dir(words, monkeypatch, tmp_path) == f"{tmp_path}/logs/sft/torchrun/exp7"
    assert "--standalone" in _dry_run("torchrun", "2", "sft", env={})
    missing = subprocess.run(
        ["bash", str(ROOT / "scripts" / "launch.sh"), "torchrun", "8", "sft"],
        capture_output=True,
        text=True,
        env={**os.environ, "DRY_RUN": "1", "NNODES": "2"},
    )
    assert missing.returncode != 0 and "RDZV_ENDPOINT" in missing.stderr


def test_a_run_dir_given_to_the_launcher_reads_back_exactly(tmp_path):
    """contract: RUN_DIR holding spaces, commas, parentheses, quotes, backslashes, non-ASCII letters
    and ``${`` reaches Hydra as exactly that path."""
    odd = str(tmp_path / "runs ü, (a) 'q' \"d\" ${x} back\\slash\\")
    (given,) = [
        w for w in _dry_run("torchrun", "1", "sft", env={"RUN_DIR": odd}) if w.startswith("hydra.run")
    ]
    parsed = OverridesParser.create().parse_override(given).value()
    assert OmegaConf.create({"v": parsed}).v == odd


def test_the_sbatch_template_asks_for_the_warning_signal_and_a_requeue():
    """contract: scripts/slurm/train.sbatch requeues (--requeue), warns 90 s before the limit with
    SIGUSR1 (which the job turns into a checkpoint and a requeue), runs 8 tasks per node, one per GPU,
    and goes through launch.sh's slurm mode."""
    text = (ROOT / "scripts" / "slurm" / "train.sbatch").read_text()
    for line in ("#SBATCH --requeue", "#SBATCH --signal=SIGUSR1@90", "#SBATCH --ntasks-per-node=8"):
        assert line in text
    assert "scripts/launch.sh slurm" in text


@pytest.mark.slow
def test_a_requeued_cli_run_resumes_and_exports_what_an_uninterrupted_run_does(tmp_path):
    """contract: `sft` under (faked) SLURM gets SIGUSR1 mid-training: it exits 138 having checkpointed
    the step and called `scontrol requeue <job id>`; the same command started again (the requeued
    job) resumes in the same run dir from that checkpoint and exports the same weights, bit for bit,
    as an uninterrupted run."""
    import sys

    from helpers.toy_fit import same_export

    bin_dir, calls = tmp_path / "bin", tmp_path / "scontrol_calls"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> "{calls}"\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = {**os.environ, "FLASHDRIVE_ROOT": str(tmp_path), "FLASHDRIVE_CACHE": str(tmp_path / "cache")}
    env["OMP_NUM_THREADS"] = "1"
    slurm = {
        **env,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        "SLURM_JOB_ID": "77",
        "SLURM_JOB_NAME": "sft",
        "SLURM_NTASKS": "1",
        **{k: "0" for k in ("SLURM_PROCID", "SLURM_LOCALID", "SLURM_NODEID")},
        "SLURM_NNODES": "1",
        "SLURM_NODELIST": "node001",
    }
    run = ["debug=fdr", "trainer.fast_dev_run=false", "trainer.max_steps=12", "logger=none"]
    run += ["callbacks.checkpoint.every_n_train_steps=2", "data.prepare_workers=0"]
    straight = tmp_path / "straight"
    done = subprocess.run(
        [sys.executable, "-m", "flashdrive_train", "sft", *run, f"hydra.run.dir={straight}"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]

    out = tmp_path / "logs" / "sft" / "slurm" / "77"  # what launch.sh's slurm mode gives
    cmd = [
        sys.executable,
        "-m",
        "flashdrive_train",
        "sft",
        *run,
        "hydra.run.dir=${paths.log_dir}/sft/slurm/77",
    ]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=slurm)
    end = time.time() + 300
    while not list((out / "checkpoints").glob("step*.ckpt")) and child.poll() is None and time.time() < end:
        time.sleep(0.05)
    child.send_signal(signal.SIGUSR1)
    log = child.communicate(timeout=300)[0]
    assert child.returncode == 128 + signal.SIGUSR1, log[-3000:]
    assert calls.read_text().split() == ["requeue", "77"]
    (line,) = [x for x in log.splitlines() if "to continue, rerun" in x]
    assert "(the job is requeued: it resumes by itself)" in line
    assert f"rerun RUN_DIR={out} sbatch scripts/slurm/train.sbatch sft debug=fdr" in line
    stopped = torch.load(out / "checkpoints" / "sigterm.ckpt", weights_only=True)["global_step"]
    assert 2 <= stopped < 12 and not (out / "export").exists()

    requeued = subprocess.run(cmd, capture_output=True, text=True, env=slurm, timeout=600)
    assert requeued.returncode == 0, requeued.stderr[-3000:]
    assert f"resuming from {out}/checkpoints/sigterm.ckpt" in requeued.stdout + requeued.stderr
    assert json_step(out) == 12
    same_export(straight, out)


def json_step(run_dir: Path) -> int:
    return OmegaConf.load(run_dir / "result.json").step


def test_a_forked_child_takes_the_signal_as_usual(tmp_path):
    """contract: the preemption handler is the job's, not its forked children's (DataLoader workers):
    a child that gets SIGTERM dies of it, printing no rerun line of its own."""
    rundir.handle_preemption(OmegaConf.create({"job": "toy", "paths": {"output_dir": str(tmp_path)}}))
    ready_r, ready_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: say it runs (a signal before that is dropped by the fork), then wait
        os.write(ready_w, b"1")
        time.sleep(30)
        os._exit(0)
    os.read(ready_r, 1)
    os.kill(pid, signal.SIGTERM)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM


@pytest.mark.slow
def test_two_ranks_under_slurm_stop_together_requeue_once_and_resume_exactly(ft_setup, tmp_path):
    """contract: SLURM signals every task: two DDP ranks (srun-style, one process per rank) given
    SIGUSR1 mid-run both finish the step and exit 138; rank 0 alone requeues and prints the rerun
    line; the requeued ranks resume from the one sigterm.ckpt in slurm/<job id>, see the samples the
    uninterrupted two-rank run saw, and export the same expert bit for bit."""
    import sys

    from helpers.toy_fit import same_export

    tmp, _, base = ft_setup
    bin_dir, calls = tmp_path / "bin", tmp_path / "scontrol_calls"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> "{calls}"\n')
    (bin_dir / "scontrol").chmod(0o755)
    run = [f"base={base}", f"paths.cache_dir={tmp}/cache", "logger=none", "data.num_clips=3"]
    run += ["eval_data.num_clips=2", "data.world.duration_s=10", "data.batch_size=2", "trainer.max_steps=8"]
    run += [
        "streaming_ft.rollout=[3,4]",
        "streaming_ft.decode.max_new_tokens=4",
        "eval.steps=5",
        "eval.warmup=2",
    ]
    run += ["eval.num_samples=2", "eval.max_new_tokens=4", "eval.max_clips=1", "trainer.accelerator=cpu"]
    run += ["trainer.devices=2", "trainer.strategy=ddp", "callbacks.checkpoint.every_n_train_steps=2"]

    def ranks(job_id: str, port: int, stop: bool = False) -> list:
        env = {**os.environ, "FLASHDRIVE_ROOT": str(tmp_path), "OMP_NUM_THREADS": "1"}
        env.update(
            PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
        )
        env.update(SLURM_JOB_ID=job_id, SLURM_JOB_NAME="ft", SLURM_NTASKS="2", SLURM_NTASKS_PER_NODE="2")
        env.update(SLURM_NNODES="1", SLURM_NODEID="0", SLURM_NODELIST="node001")
        out = tmp_path / "logs" / "streaming_ft" / "slurm" / job_id
        words = [*run, f"data.record_samples={out}/seen", f"hydra.run.dir={out}"]
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "flashdrive_train", "streaming_ft", *words],
                env={**env, "SLURM_PROCID": str(r), "SLURM_LOCALID": str(r)},
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            for r in (0, 1)
        ]
        if stop:
            end = time.time() + 300
            while not list((out / "checkpoints").glob("step*.ckpt")) and time.time() < end:
                if any(p.poll() is not None for p in procs):
                    break
                time.sleep(0.05)
            for p in procs:
                p.send_signal(signal.SIGUSR1)
        return [(p.communicate(timeout=600)[0], p.returncode) for p in procs]

    def seen(job_id: str) -> list:
        folder = tmp_path / "logs" / "streaming_ft" / "slurm" / job_id / "seen"
        return [(folder / f"rank{r}.jsonl").read_text().splitlines() for r in (0, 1)]

    straight = ranks("1", 29631)
    assert [rc for _, rc in straight] == [0, 0], straight[0][0][-3000:]
    stopped = ranks("2", 29632, stop=True)
    assert [rc for _, rc in stopped] == [138, 138], stopped[0][0][-3000:]
    assert calls.read_text().split() == ["requeue", "2"]  # rank 0 alone
    assert ["to continue, rerun" in log for log, _ in stopped] == [True, False]
    out = tmp_path / "logs" / "streaming_ft" / "slurm" / "2"
    assert 2 <= torch.load(out / "checkpoints" / "sigterm.ckpt", weights_only=True)["global_step"] < 8
    requeued = ranks("2", 29633)
    assert [rc for _, rc in requeued] == [0, 0], requeued[0][0][-3000:]
    assert f"resuming from {out}/checkpoints/sigterm.ckpt" in requeued[0][0]  # rank 0 says it
    assert seen("2") == seen("1")  # the same samples on each rank, in order
    same_export(tmp_path / "logs" / "streaming_ft" / "slurm" / "1", out)


@pytest.mark.parametrize("mode", ["torchrun", "slurm"])
def test_the_launcher_keeps_the_recipe_s_strategy(mode, monkeypatch, tmp_path):
    """contract: launch.sh sets the ranks (devices, nodes) and the run dir, never the strategy, so a
    recipe that shards (streaming_ft's trainer=fsdp) still shards when launched on 8 GPUs."""
    env = {"SLURM_JOB_ID": "7", "SLURM_NNODES": "1"} if mode == "slurm" else {}
    words = _dry_run(mode, "8", "streaming_ft", "experiment=streaming_ft/alpamayo1_5", env=env)
    overrides = words[words.index("streaming_ft") + 1 :]
    assert not any(w.startswith("trainer.strategy=") for w in overrides)
    monkeypatch.setenv("FLASHDRIVE_ROOT", str(tmp_path))
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        searchpath = f"hydra.searchpath=[file://{RECIPES_DIR}]"
        cfg = compose("streaming_ft", overrides=[searchpath, *overrides])
    assert cfg.trainer.strategy == "fsdp_shard_grad_op" and cfg.trainer.devices == 8
