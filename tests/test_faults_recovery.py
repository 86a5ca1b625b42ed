"""Faults and resumes: what a non-finite loss leaves, what a resume continues, what a cut-short
evaluation loses. Each test reproduces its fault first. The unit tests drive real Lightning fits of a
toy model over the project's own loader and callbacks; the end-to-end ones (slow) run the jobs."""

import json

import lightning as L
import pytest
import torch
from helpers.toy_fit import Toy, loader, same_export
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import OmegaConf

from flashdrive_train.jobs import runner
from flashdrive_train.jobs.callbacks import (
    LAST_GOOD,
    NonFiniteLossError,
    OptimizerSettingsFromConfig,
    ResumeMidEpoch,
    StopOnNonFiniteLoss,
)


def fit(tmp_path, max_steps: int, module: Toy, ckpt=None, callbacks=()) -> L.Trainer:
    trainer = L.Trainer(
        max_steps=max_steps,
        max_epochs=-1,
        callbacks=[*callbacks, ResumeMidEpoch(), OptimizerSettingsFromConfig()],  # as build_trainer
        logger=False,
        enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in callbacks),
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        accelerator="cpu",
    )
    trainer.fit(module, train_dataloaders=loader(), ckpt_path=ckpt, weights_only=True)
    return trainer


def test_loader_position_is_counted_per_epoch():
    """contract: a checkpoint in a later epoch records that epoch's batches consumed, so a resume
    continues at the next batch of that epoch."""
    dl = loader()
    list(dl)  # epoch 0 in full
    dl.batch_sampler.set_epoch(1)
    it = iter(dl)
    first = [next(it), next(it)]
    assert dl.state_dict() == {"epoch": 1, "batches_yielded": 2}  # main: 5 (epoch 0's 3 counted too)
    rest = list(it)
    resumed = loader()
    resumed.load_state_dict({"epoch": 1, "batches_yielded": 2})
    resumed.batch_sampler.set_epoch(1)  # Lightning sets the epoch again at the restart
    assert resumed.state_dict() == {"epoch": 1, "batches_yielded": 2}  # before any batch, too
    assert [b.tolist() for b in resumed] == [b.tolist() for b in rest]
    assert len(first) + len(rest) == len(dl)


def test_resume_after_a_max_steps_stop_mid_epoch_continues_that_epoch(tmp_path):
    """contract: a run stopped at max_steps mid-epoch and resumed from its final checkpoint to a later
    max_steps trains on the same batches, to the same weights and epoch, as one uninterrupted run."""
    straight = Toy()
    t = fit(tmp_path / "a", 7, straight)
    first = Toy()
    stopped = fit(tmp_path / "b", 4, first)  # epoch 1, one batch in
    stopped.save_checkpoint(tmp_path / "b" / "end.ckpt")  # what last.ckpt / trained.ckpt hold
    resumed = Toy()
    r = fit(tmp_path / "c", 7, resumed, ckpt=tmp_path / "b" / "end.ckpt")
    assert first.seen + resumed.seen == straight.seen  # main: the resume started epoch 2's batches
    assert torch.equal(straight.layer.weight, resumed.layer.weight)
    assert r.current_epoch == t.current_epoch


class Validated(Toy):
    def __init__(self):
        super().__init__()
        self.validated = []

    def validation_step(self, batch, batch_idx):
        self.validated.append((self.global_step, batch_idx))


def test_resume_from_a_checkpoint_at_a_validation_step_runs_that_validation(tmp_path):
    """contract: a resume from a periodic checkpoint taken at a validation step runs that validation
    (in full) before training on, as the uninterrupted run did after taking it."""

    def run(out, ckpt=None):
        module = Validated()
        trainer = L.Trainer(
            max_steps=6,
            max_epochs=-1,
            val_check_interval=2,
            check_val_every_n_epoch=None,
            num_sanity_val_steps=0,
            callbacks=[
                ModelCheckpoint(dirpath=out, filename="{step}", every_n_train_steps=2, save_top_k=-1),
                ResumeMidEpoch(),
            ],
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            accelerator="cpu",
        )
        val = torch.utils.data.DataLoader([torch.zeros(2)] * 2, batch_size=1)
        trainer.fit(module, loader(), val, ckpt_path=ckpt, weights_only=True)
        return module

    straight = run(tmp_path / "a")
    resumed = run(tmp_path / "b", tmp_path / "a" / "step=4.ckpt")
    assert straight.validated == [(s, b) for s in (2, 4, 6) for b in (0, 1)]
    assert resumed.validated == straight.validated[2:]  # main: step 4's validation skipped
    assert torch.equal(straight.layer.weight, resumed.layer.weight)


def test_last_good_is_the_state_before_the_update_that_ruined_the_weights(tmp_path):
    """contract: after a non-finite loss, last-good.ckpt holds the latest weights whose own loss was
    finite (here the initial ones: lr 1e30 makes the first update finite but 1e30-sized, its loss
    inf) and names that step; resuming from it at a sane lr trains as a fresh run does."""
    out = tmp_path / "ckpt"
    initial = Toy(lr=1e30).layer.weight.detach().clone()
    with pytest.raises(NonFiniteLossError, match=r"loss is inf at step 1;.*after step 0.*last-good\.ckpt"):
        fit(tmp_path, 5, Toy(lr=1e30), callbacks=[StopOnNonFiniteLoss(str(out))])
    ckpt = torch.load(out / LAST_GOOD, map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 0 and ckpt["last_good"]["step"] == 0  # main: step 1, weights 1e30
    assert ckpt["last_good"]["failed_at_step"] == 1
    assert torch.equal(ckpt["state_dict"]["layer.weight"], initial)
    sane = Toy(lr=1e-2)
    fit(tmp_path / "resumed", 4, sane, ckpt=out / LAST_GOOD)
    fresh = Toy(lr=1e-2)
    fit(tmp_path / "fresh", 4, fresh)
    assert torch.equal(sane.layer.weight, fresh.layer.weight)


def test_last_good_holds_that_steps_optimizer_state(tmp_path):
    """contract: last-good.ckpt holds the weights, optimizer state and data position of the last good
    step, equal to a checkpoint taken at that step."""
    ref = fit(tmp_path / "ref", 2, Toy())
    ref.save_checkpoint(tmp_path / "ref.ckpt")
    want = torch.load(tmp_path / "ref.ckpt", map_location="cpu", weights_only=True)
    out = tmp_path / "ckpt"
    with pytest.raises(NonFiniteLossError, match=r"loss is nan at step 3;.*after step 2"):
        fit(tmp_path, 6, Toy(poison=(3,)), callbacks=[StopOnNonFiniteLoss(str(out))])
    got = torch.load(out / LAST_GOOD, map_location="cpu", weights_only=True)
    assert got["global_step"] == 2
    assert all(torch.equal(got["state_dict"][k], v) for k, v in want["state_dict"].items())
    state = lambda c: c["optimizer_states"][0]["state"]  # noqa: E731
    assert set(state(got)) == set(state(want))
    assert all(torch.equal(state(got)[p][k], v) for p in state(want) for k, v in state(want)[p].items())
    loader_state = lambda c: c["loops"]["fit_loop"]["state_dict"]["combined_loader"]  # noqa: E731
    assert loader_state(got) == [{"epoch": 0, "batches_yielded": 2}]


def test_weights_made_non_finite_by_an_update_stop_the_run(tmp_path):
    """contract: an update that makes a trained weight non-finite (its loss was finite) stops the run
    at once; last-good.ckpt holds the weights before that update."""
    out = tmp_path / "ckpt"
    initial = Toy().layer.weight.detach().clone()
    with pytest.raises(NonFiniteLossError, match=r"weights are non-finite after step 0's update"):
        fit(tmp_path, 5, Toy(lr=1e38, sgd=True), callbacks=[StopOnNonFiniteLoss(str(out))])
    ckpt = torch.load(out / LAST_GOOD, map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 0 and torch.equal(ckpt["state_dict"]["layer.weight"], initial)


def test_without_the_copy_the_run_still_stops_and_says_there_is_no_last_good(tmp_path):
    """contract: with callbacks.finite_loss.keep_last_good=false a non-finite loss still stops the run,
    writes no last-good.ckpt and says to resume from a periodic checkpoint."""
    out = tmp_path / "ckpt"
    with pytest.raises(NonFiniteLossError, match=r"at step 2;.*keep_last_good=false.*periodic checkpoint"):
        fit(tmp_path, 6, Toy(poison=(2,)), callbacks=[StopOnNonFiniteLoss(str(out), keep_last_good=False)])
    assert not (out / LAST_GOOD).exists()


def _end(tmp_path, module, ckpt, evaluate):
    cfg = OmegaConf.create({"paths": {"output_dir": str(tmp_path)}, "ckpt_path": ckpt})
    trainer = L.Trainer(
        max_steps=3,
        max_epochs=-1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        accelerator="cpu",
        callbacks=[ResumeMidEpoch()],
    )
    return runner.fit_evaluate_export(
        cfg,
        trainer,
        module,
        {"train_dataloaders": loader()},
        job="toy",
        evaluate=evaluate,
        report=lambda metrics, out: None,
        write_model=lambda d: torch.save(module.layer.state_dict(), d / "toy.pt"),
        parent=None,
        data_fingerprint="fp",
    )


def test_a_cut_short_evaluation_loses_no_training(tmp_path):
    """contract: the finished training is checkpointed (checkpoints/trained.ckpt) before evaluation
    starts; a rerun with ckpt_path=<it> trains nothing and evaluates and exports."""

    def killed():
        raise KeyboardInterrupt  # stands for the SIGTERM that ends the process during evaluation

    trained = Toy()
    with pytest.raises(KeyboardInterrupt):
        _end(tmp_path / "run", trained, None, killed)
    ckpt = tmp_path / "run" / "checkpoints" / runner.TRAINED_CKPT
    assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == 3  # main: absent
    assert not (tmp_path / "run" / "export").exists()
    rerun = Toy()
    result = _end(tmp_path / "rerun", rerun, str(ckpt), lambda: {"score": 1.0})
    assert rerun.seen == [] and result["step"] == 3  # no training step ran
    assert not (tmp_path / "rerun" / "checkpoints").exists()  # nor a second copy of the checkpoint
    assert torch.equal(torch.load(tmp_path / "rerun" / "export" / "toy.pt")["weight"], trained.layer.weight)
    assert json.loads((tmp_path / "rerun" / "result.json").read_text())["score"] == 1.0


# ---------------------------------------------------------------------------------------------
# end to end: the jobs themselves (slow). Epochs are kept to 2 batches (2 training clips, 2 samples
# each, batch 2), so step 3 lies in the middle of the second epoch.

SMALL_EPOCHS = ["data.per_clip_cap=2", "data.prepare_workers=0"]


@pytest.mark.slow
def test_sft_blow_up_leaves_a_last_good_that_resumes_at_a_sane_lr(tmp_path):
    """contract: after a loss blow-up (`sft debug=fdr trainer.fast_dev_run=3 sft.stage1.lr=1e30`)
    last-good.ckpt holds finite weights a run at a sane learning rate resumes from and finishes."""
    from hydra import compose, initialize_config_dir

    from flashdrive_train.jobs import sft
    from flashdrive_train.paths import CONF_DIR

    def fdr(*overrides):
        dirs = [f"paths.root_dir={tmp_path}", f"paths.cache_dir={tmp_path}/cache", "logger=none"]
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            return compose("sft", overrides=[*dirs, "debug=fdr", "trainer.fast_dev_run=3", *overrides])

    with pytest.raises(NonFiniteLossError, match=r"at step 1;.*after step 0.*last-good\.ckpt"):
        sft.run(fdr(f"paths.output_dir={tmp_path}/run", "sft.stage1.lr=1e30", "sft.stage1.warmup=1"))
    ckpt = tmp_path / "run" / "checkpoints" / LAST_GOOD
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert state["last_good"]["step"] == 0
    assert all(v.abs().max() < 1e3 for v in state["state_dict"].values() if v.is_floating_point())
    out = tmp_path / "resumed"
    result = sft.run(fdr(f"ckpt_path={ckpt}", f"paths.output_dir={out}"))
    assert result["step"] == 3  # main: NaN at step 1 again (1e30 weights, and the 1e30 lr restored)


@pytest.mark.slow
def test_sft_resumes_exactly_mid_epoch(tmp_path):
    """contract: a job stopped at any step (here mid-epoch, in the second epoch) and resumed from its
    checkpoint exports the same weights, bit for bit, as the uninterrupted run (sft: both stages)."""
    from helpers.jobs import compose_job

    from flashdrive_train.jobs import sft

    run = ["trainer.max_steps=5", "callbacks.checkpoint.every_n_train_steps=3", *SMALL_EPOCHS]
    a, b = tmp_path / "straight", tmp_path / "resumed"
    sft.run(compose_job("sft", tmp_path, *run, f"paths.output_dir={a}"))
    ckpt = f"ckpt_path={a}/checkpoints/step0000003.ckpt"
    assert sft.run(compose_job("sft", tmp_path, *run, ckpt, f"paths.output_dir={b}"))["step"] == 5
    same_export(a, b)


@pytest.mark.slow
def test_streaming_ft_resumes_exactly_mid_epoch(ft_setup):
    """contract: streaming_ft stopped mid-epoch (second epoch) and resumed exports the same expert,
    bit for bit, as the uninterrupted run (data position and the per-step rollout draws restored)."""
    from helpers.jobs import compose_ft

    from flashdrive_train.jobs import streaming_ft

    tmp, _, base = ft_setup
    run = [f"base={base}", "trainer.max_steps=5", "callbacks.checkpoint.every_n_train_steps=3"]
    a, b = tmp / "ft_straight", tmp / "ft_resumed"
    streaming_ft.run(compose_ft(tmp, *run, *SMALL_EPOCHS, f"paths.output_dir={a}"))
    ckpt = f"ckpt_path={a}/checkpoints/step0000003.ckpt"
    streaming_ft.run(compose_ft(tmp, *run, *SMALL_EPOCHS, ckpt, f"paths.output_dir={b}"))
    same_export(a, b)


@pytest.mark.slow
def test_drafter_resumes_exactly_from_a_max_steps_stop(ft_setup):
    """contract: a drafter run stopped by max_steps mid-epoch and resumed from its last.ckpt to a
    larger max_steps exports the same drafter, bit for bit, at the same epoch, as one uninterrupted
    run (the LR is in warm-up, which a larger max_steps leaves unchanged), and so
    does one resumed from a periodic checkpoint mid-epoch."""
    from helpers.jobs import compose_drafter

    from flashdrive_train.jobs import drafter

    tmp, _, base = ft_setup
    run = ["trainer.val_check_interval=5", "callbacks.checkpoint.every_n_train_steps=3", *SMALL_EPOCHS]
    drafter.run(compose_drafter(tmp, base, "d5", "trainer.max_steps=5", *run))
    once = "callbacks.checkpoint.every_n_train_steps=100"  # last.ckpt only at the max_steps stop
    drafter.run(compose_drafter(tmp, base, "d3", "trainer.max_steps=3", *run, once))
    resumed = [f"ckpt_path={tmp}/d3/checkpoints/last.ckpt", "trainer.max_steps=5", *run]
    drafter.run(compose_drafter(tmp, base, "d3to5", *resumed))
    periodic = [f"ckpt_path={tmp}/d5/checkpoints/step0000003.ckpt", "trainer.max_steps=5", *run]
    drafter.run(compose_drafter(tmp, base, "d5from3", *periodic))
    for other in ("d3to5", "d5from3"):
        same_export(tmp / "d5", tmp / other)
    epoch = lambda r: torch.load(tmp / r / "checkpoints" / runner.TRAINED_CKPT, weights_only=True)["epoch"]  # noqa: E731
    assert epoch("d3to5") == epoch("d5")  # main: one epoch further


@pytest.mark.slow
def test_drafter_resumed_in_another_run_dir_keeps_the_best_tau_of_before(ft_setup):
    """contract: a drafter resumed (into a new run dir, as every rerun is) exports the best-τ drafter
    over all validations, those before the resume included, as the uninterrupted run does."""
    from helpers.jobs import compose_drafter

    from flashdrive_train.jobs import drafter

    tmp, _, base = ft_setup
    run = ["trainer.max_steps=6", "trainer.val_check_interval=2", *SMALL_EPOCHS]
    drafter.run(compose_drafter(tmp, base, "v6", *run, "callbacks.checkpoint.every_n_train_steps=3"))
    resumed = [f"ckpt_path={tmp}/v6/checkpoints/step0000003.ckpt", *run]
    drafter.run(compose_drafter(tmp, base, "v6from3", *resumed))
    same_export(tmp / "v6", tmp / "v6from3")  # main: the best of steps 4 and 6 only


@pytest.mark.slow
def test_sigterm_during_the_evaluation_leaves_the_trained_checkpoint(ft_setup):
    """contract: a SIGTERM during the post-training evaluation ends the job (exit 143, the line to
    rerun) with the finished training in checkpoints/trained.ckpt and no export; a rerun with
    ckpt_path=<it> trains nothing and evaluates and exports."""
    import signal
    import subprocess
    import sys
    import time

    from helpers.jobs import compose_ft

    from flashdrive_train.jobs import streaming_ft

    tmp, _, base = ft_setup
    out = tmp / "term_eval"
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
        "data.prepare_workers=0",
        "streaming_ft.rollout=[3,4]",
        "streaming_ft.decode.max_new_tokens=4",
        "trainer.max_steps=2",
        "eval.steps=16",  # as long an evaluation as the 10 s clips allow, to be cut short
        "eval.warmup=2",
    ]
    child = subprocess.Popen(
        [sys.executable, "-m", "flashdrive_train", "streaming_ft", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    trained = out / "checkpoints" / runner.TRAINED_CKPT
    for _ in range(1800):
        if trained.exists() or child.poll() is not None:
            break
        time.sleep(0.1)
    assert trained.exists(), child.communicate()[0][-3000:]  # main: never written
    time.sleep(0.2)  # into the evaluation
    child.send_signal(signal.SIGTERM)
    log = child.communicate(timeout=300)[0]
    assert child.returncode == 128 + signal.SIGTERM, log[-3000:]
    assert "to continue, rerun" in log and "it resumes from" in log and runner.TRAINED_CKPT in log
    assert not (out / "export").exists()
    assert torch.load(trained, map_location="cpu", weights_only=True)["global_step"] == 2
    rerun = compose_ft(tmp, f"base={base}", "trainer.max_steps=2", f"paths.output_dir={tmp}/rerun_eval")
    rerun.ckpt_path = str(trained)
    result = streaming_ft.run(rerun)
    assert result["step"] == 2 and (tmp / "rerun_eval" / "export" / "model.safetensors").exists()
