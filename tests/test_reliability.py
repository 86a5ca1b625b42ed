"""Faults: a non-finite loss, a SIGTERM, an untrusted checkpoint. Each leaves something a run can
continue from and never a broken export."""

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from helpers.jobs import compose_drafter, compose_ft

from flashdrive_train.jobs import streaming_ft
from flashdrive_train.jobs.callbacks import NonFiniteLossError
from flashdrive_train.jobs.rundir import RunDirError
from flashdrive_train.model import load_vla
from flashdrive_train.model.vla import AlpamayoVLA


def test_non_finite_loss_stops_before_the_weights_and_keeps_the_export(ft_setup, monkeypatch):
    tmp, _, base = ft_setup
    out = tmp / "nan"
    first = streaming_ft.run(
        compose_ft(tmp, f"base={base}", "trainer.max_steps=1", f"paths.output_dir={out}")
    )
    shown = (out / "export").resolve()

    calls = []
    real = AlpamayoVLA.flow_matching_loss

    def poisoned(self, *a, **k):
        calls.append(1)
        loss = real(self, *a, **k)
        return loss * float("nan") if len(calls) == 3 else loss

    monkeypatch.setattr(AlpamayoVLA, "flow_matching_loss", poisoned)
    failed = tmp / "nan_failed"  # its own run dir: a finished run's is refused (jobs.rundir)
    with pytest.raises(NonFiniteLossError, match=r"loss is nan at step 2.*last-good\.ckpt"):
        streaming_ft.run(compose_ft(tmp, f"base={base}", "trainer.max_steps=6", f"paths.output_dir={failed}"))
    ckpt = torch.load(failed / "checkpoints" / "last-good.ckpt", map_location="cpu", weights_only=True)
    # the NaN at step 2 condemns the weights it came from: the last good state is the one after step 1
    # (tests/test_faults_recovery.py)
    assert ckpt["global_step"] == 1 and ckpt["last_good"] == {
        "step": 1,
        "failed_at_step": 2,
        "reason": "training loss is nan at step 2; stopped before its update",
    }
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
    assert not (failed / "export").exists()  # the failed run wrote no export
    assert (out / "export").resolve() == shown
    load_vla(base, overlay=out / "export")
    assert json.loads((out / "export" / "metadata.json").read_text())["step"] == first["step"]


def test_sigterm_saves_a_checkpoint_and_exits_cleanly(ft_setup):
    tmp, _, base = ft_setup
    out = tmp / "term"
    args = [
        f"base={base}",
        f"paths.root_dir={tmp}",
        f"paths.cache_dir={tmp}/cache",
        f"hydra.run.dir={out}",
        "logger=none",
        "data.num_clips=3",
        "eval_data.num_clips=2",
        "data.world.duration_s=10",
        "data.batch_size=2",
        "streaming_ft.rollout=[3,4]",
        "streaming_ft.decode.max_new_tokens=4",
        "trainer.max_steps=500",
        "callbacks.checkpoint.every_n_train_steps=2",
    ]
    child = subprocess.Popen(
        [sys.executable, "-m", "flashdrive_train", "streaming_ft", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    started = out / "checkpoints" / "step0000002.ckpt"
    for _ in range(1800):
        if started.exists() or child.poll() is not None:
            break
        time.sleep(0.1)
    assert started.exists(), child.communicate()[0][-3000:]
    child.send_signal(signal.SIGTERM)
    log = child.communicate(timeout=300)[0]
    assert child.returncode == 128 + signal.SIGTERM, log[-3000:]  # preempted: not a success
    assert "stopped by SIGTERM at step" in log and "to continue, rerun" in log
    ckpt = torch.load(out / "checkpoints" / "sigterm.ckpt", map_location="cpu", weights_only=True)
    assert 2 <= ckpt["global_step"] < 500
    assert not (out / "export").exists()  # stopped early: no export of a half-trained expert
    resumed = streaming_ft.run(
        compose_ft(
            tmp,
            f"base={base}",
            f"trainer.max_steps={ckpt['global_step'] + 1}",
            f"paths.output_dir={tmp}/resumed",
            f"ckpt_path={out}/checkpoints/sigterm.ckpt",
        )
    )
    assert resumed["step"] == ckpt["global_step"] + 1


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_untrusted_checkpoint_is_never_unpickled(ft_setup):
    tmp, _, base = ft_setup
    marker = tmp / "pwned"
    evil = tmp / "evil.ckpt"
    torch.save(
        {"state_dict": {}, "payload": _Exploit(marker)}, evil
    )  # a whole archive: its unpickler refuses
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        streaming_ft.run(
            compose_ft(
                tmp,
                f"base={base}",
                "trainer.max_steps=1",
                f"paths.output_dir={tmp}/evil",
                f"ckpt_path={evil}",
            )
        )
    assert not marker.exists()


def test_streaming_ft_resumes_exactly(ft_setup):
    """Stop at step 2, resume to 4: the same exported expert, bit for bit, as one run of 4 steps (the
    data position and the per-step RNG come back with the checkpoint)."""
    tmp, _, base = ft_setup
    straight = compose_ft(tmp, f"base={base}", "trainer.max_steps=4", f"paths.output_dir={tmp}/straight")
    streaming_ft.run(straight)
    resumed = compose_ft(
        tmp,
        f"base={base}",
        "trainer.max_steps=4",
        f"paths.output_dir={tmp}/resumed4",
        f"ckpt_path={tmp}/straight/checkpoints/step0000002.ckpt",
    )
    assert streaming_ft.run(resumed)["step"] == 4
    from flashdrive_train.model.loading import read_safetensors_dir

    a, b = (
        read_safetensors_dir(tmp / "straight" / "export"),
        read_safetensors_dir(tmp / "resumed4" / "export"),
    )
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_drafter_resumes_exactly(ft_setup):
    from flashdrive_train.jobs import drafter

    tmp, _, base = ft_setup
    drafter.run(compose_drafter(tmp, base, "d_straight"))
    drafter.run(
        compose_drafter(tmp, base, "d_resumed", f"ckpt_path={tmp}/d_straight/checkpoints/step0000002.ckpt")
    )
    a = torch.load(tmp / "d_straight" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)[
        "state_dict"
    ]
    b = torch.load(tmp / "d_resumed" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)[
        "state_dict"
    ]
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_drafter_resume_with_another_block_size_is_refused(ft_setup):
    from flashdrive_train.jobs import drafter

    tmp, _, base = ft_setup
    drafter.run(compose_drafter(tmp, base, "d_b4", "trainer.max_steps=2"))
    resume = compose_drafter(tmp, base, "d_b8", "block=8", f"ckpt_path={tmp}/d_b4/checkpoints/last.ckpt")
    with pytest.raises(RunDirError, match=r"settings differ .*: block: 4 -> 8"):  # its run's config.yaml
        drafter.run(resume)
    moved = tmp / "d_b4_last.ckpt"  # away from its run: the checkpoint's own record refuses it
    shutil.copy(tmp / "d_b4" / "checkpoints" / "last.ckpt", moved)
    resume = compose_drafter(tmp, base, "d_b8_moved", "block=8", f"ckpt_path={moved}")
    with pytest.raises(ValueError, match=r"block_size=4, but this run has block=8; resume with block=4"):
        drafter.run(resume)


def test_every_rank_stops_when_one_rank_s_loss_or_weights_go_non_finite(tmp_path):
    """contract: the non-finite check is decided over all ranks (a rank that stopped alone would leave
    the others waiting at the next collective); here this rank is finite and another is not."""
    from types import SimpleNamespace

    from flashdrive_train.jobs.callbacks import NonFiniteLossError, StopOnNonFiniteLoss

    asked = []

    def any_rank(decision, all=True):
        asked.append((decision, all))
        return True  # another rank's is non-finite

    trainer = SimpleNamespace(
        strategy=SimpleNamespace(reduce_boolean_decision=any_rank), world_size=2, global_step=3
    )
    stop = StopOnNonFiniteLoss(str(tmp_path), keep_last_good=False)
    with pytest.raises(NonFiniteLossError, match="a rank's training loss is non-finite .*1.0.* at step 3"):
        stop.on_before_backward(trainer, None, torch.tensor(1.0))
    module = torch.nn.Linear(2, 2)
    with pytest.raises(NonFiniteLossError, match="trained weights are non-finite"):
        stop.on_train_batch_end(trainer, module)
    assert asked == [(False, False), (False, False)]  # this rank's own verdict, "any" over ranks
