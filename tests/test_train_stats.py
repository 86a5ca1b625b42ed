"""Training runs say how they are going: gradient norm, learning rate and throughput in the logger and
in the plain log line; fast_dev_run says that it records nothing; Trainer keywords take plain
overrides."""

import csv
import logging

import lightning as L
import pytest
import torch
from helpers.cli import cli
from lightning.pytorch.loggers import CSVLogger

from flashdrive_train.jobs.callbacks import PlainTrainingProgress
from flashdrive_train.jobs.train_stats import StepCounts, TrainingStats, grad_norm

SAMPLES, TOKENS = 4, 36  # what each step of _Counted says it consumed


class _Counted(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor([3.0, -4.0]))
        self.grads: list[torch.Tensor] = []

    def training_step(self, batch, batch_idx):
        self.step_counts = StepCounts(SAMPLES, TOKENS)
        loss = (self.w * batch).sum() ** 2
        self.log("train/loss", loss, prog_bar=True)
        return loss

    def on_before_optimizer_step(self, optimizer):
        self.grads.append(self.w.grad.detach().clone())

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.ones(64, 2), batch_size=1)


def test_grad_norm_is_the_global_l2_norm_clipping_sees():
    params = [
        torch.nn.Parameter(torch.randn(5, 3)),
        torch.nn.Parameter(torch.randn(7)),
        torch.nn.Parameter(torch.randn(2)),
    ]
    for p in params[:2]:
        p.grad = torch.randn_like(p)
    expected = torch.nn.utils.clip_grad_norm_(params, max_norm=float("inf"))
    assert torch.allclose(grad_norm(params), expected, rtol=1e-6)
    assert grad_norm([torch.nn.Parameter(torch.ones(2))]) == 0


def test_a_run_logs_grad_norm_and_throughput_and_the_plain_line_shows_them(caplog, tmp_path):
    module = _Counted()
    with caplog.at_level(logging.INFO, "flashdrive_train.progress"):
        L.Trainer(
            max_steps=6,
            log_every_n_steps=2,
            callbacks=[TrainingStats(), PlainTrainingProgress()],
            enable_progress_bar=False,
            logger=CSVLogger(tmp_path, name="csv", version=0),
            enable_checkpointing=False,
            enable_model_summary=False,
            default_root_dir=tmp_path,
        ).fit(module)
    rows = list(csv.DictReader(open(tmp_path / "csv" / "version_0" / "metrics.csv")))
    norms = [float(r["train/grad_norm"]) for r in rows if r.get("train/grad_norm")]
    # every logged step's norm is the norm of the gradient the optimizer stepped with
    expected = [float(torch.linalg.vector_norm(g)) for g in module.grads]
    assert norms == pytest.approx([expected[i] for i in (1, 3, 5)], rel=1e-6)
    speeds = [
        (float(r["train/samples_per_s"]), float(r["train/tokens_per_s"]))
        for r in rows
        if r.get("train/samples_per_s")
    ]
    assert len(speeds) == 3 and all(s > 0 for s, _ in speeds)
    assert all(t / s == pytest.approx(TOKENS / SAMPLES) for s, t in speeds)  # counted, not guessed
    last = [r.getMessage() for r in caplog.records if r.getMessage().startswith("train: 6/6")]
    assert last and all(
        k in last[0] for k in ("loss ", "grad_norm ", "lr 0.01", "samples_per_s ", "tokens_per_s ")
    )


def test_fast_dev_run_with_a_logger_says_it_records_nothing(caplog, tmp_path):
    from helpers.jobs import compose_job

    from flashdrive_train.jobs.training import build_trainer

    with caplog.at_level(logging.WARNING, "flashdrive_train.jobs.training"):
        build_trainer(compose_job("sft", tmp_path, "logger=csv", "debug=fdr"))
    assert any("records nothing" in r.getMessage() and "CSVLogger" in r.getMessage() for r in caplog.records)


def test_every_trainer_keyword_takes_a_plain_override():
    keywords = [
        "trainer.accumulate_grad_batches=3",
        "trainer.limit_val_batches=2",
        "trainer.detect_anomaly=true",
    ]
    r = cli("sft", *keywords, "--cfg", "job")
    assert r.returncode == 0, r.stderr[-2000:]
    assert all(
        k in r.stdout for k in ("accumulate_grad_batches: 3", "limit_val_batches: 2", "detect_anomaly: true")
    )
    bad = cli("sft", "trainer.acumulate_grad_batches=3")
    assert bad.returncode != 0 and "Did you mean 'trainer.accumulate_grad_batches'" in bad.stderr
    refused = cli("sft", "trainer.accumulate_grad_batches=0")
    assert refused.returncode != 0 and "trainer.accumulate_grad_batches=0: expected >= 1" in refused.stderr
