"""A toy Lightning fit over the project's own loader, sampler and callbacks, for the fault and cluster
tests: ``Toy`` (a linear fit of the sample keys, NaN at chosen steps), ``loader``, ``toy_job`` (what a
training job does around ``fit``), ``SignalAt`` and ``same_export``."""

import os
from pathlib import Path

import lightning as L
import torch
from omegaconf import OmegaConf

from flashdrive_train.data.datamodule import ResumableLoader
from flashdrive_train.data.samplers import RolloutBatchSampler
from flashdrive_train.data.windows import WindowSpec
from flashdrive_train.files import atomic_write_text
from flashdrive_train.jobs import rundir, runner
from flashdrive_train.jobs.callbacks import (
    CheckpointOnSigterm,
    OptimizerSettingsFromConfig,
    PeriodicCheckpoint,
    PlainTrainingProgress,
    ResumeMidEpoch,
)
from flashdrive_train.jobs.training import trainer_plugins

SPEC = WindowSpec(num_frames=2, num_history_steps=2, num_future_steps=2)
POSES = [9, 9, 9]  # 7 windows per clip; with a cap of 2 per clip: 6 samples, 3 batches of 2 per epoch


class _Keys(torch.utils.data.Dataset):
    def __getitem__(self, sample):
        return sample


def loader() -> ResumableLoader:
    sampler = RolloutBatchSampler(POSES, SPEC, batch_size=2, per_clip_cap=2, seed=0)
    return ResumableLoader(_Keys(), batch_sampler=sampler, collate_fn=keys_tensor)


def keys_tensor(samples) -> torch.Tensor:
    return torch.tensor([[s.clip_index + 1.0, s.start_i0 / 10.0] for s in samples])


class Toy(L.LightningModule):
    """A linear fit of the sample keys; ``poison``: the global steps whose loss is made NaN."""

    def __init__(self, lr: float = 1e-2, poison: tuple[int, ...] = (), sgd: bool = False):
        super().__init__()
        torch.manual_seed(0)
        self.layer = torch.nn.Linear(2, 1)
        self.lr, self.poison, self.sgd, self.seen = lr, poison, sgd, []

    def training_step(self, batch, batch_idx):
        self.seen.append(batch.tolist())
        loss = ((self.layer(batch).squeeze(-1) - batch[:, 0]) ** 2).mean()
        return loss * float("nan") if self.global_step in self.poison else loss

    def configure_optimizers(self):
        return (torch.optim.SGD if self.sgd else torch.optim.AdamW)(self.parameters(), lr=self.lr)


class SignalAt(L.Callback):
    """Sends this process ``signum`` once, after the training batch that makes global step ``step``."""

    def __init__(self, step: int, signum: int):
        self.step, self.signum = step, signum

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == self.step:
            os.kill(os.getpid(), self.signum)


def toy_job(out: Path, max_steps: int, *callbacks: L.Callback, settings: dict | None = None):
    """What a training job does around ``fit`` (``common.start``, ``training.build_trainer``,
    ``runner.fit_evaluate_export``), for the toy model: claim the run dir (resuming the run in it),
    take preemption signals, fit, export. ``settings`` are merged into its config."""
    cfg = OmegaConf.create(
        {
            "job": "toy",
            "paths": {"output_dir": str(out)},
            "ckpt_path": None,
            "seed": 0,
            "data": {"batch_size": 2},
            "model": {"layers": 1},
            "trainer": {"devices": 1, "num_nodes": 1},
        }
    )
    cfg = OmegaConf.merge(cfg, settings or {})
    rundir.handle_preemption(cfg)
    rundir.claim_run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg))
    module = Toy()
    ckpts = str(out / "checkpoints")
    trainer = L.Trainer(
        max_steps=max_steps,
        max_epochs=-1,
        plugins=trainer_plugins(),
        callbacks=[
            PeriodicCheckpoint(ckpts, keep=-1, every_n_train_steps=100),
            CheckpointOnSigterm(ckpts),
            PlainTrainingProgress(),
            *callbacks,
            ResumeMidEpoch(),
            OptimizerSettingsFromConfig(),
        ],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=out,
        accelerator="cpu",
    )
    result = runner.fit_evaluate_export(
        cfg,
        trainer,
        module,
        {"train_dataloaders": loader()},
        job="toy",
        evaluate=lambda: {"score": 1.0},
        report=lambda metrics, out: None,
        write_model=lambda d: torch.save(module.layer.state_dict(), d / "toy.pt"),
        parent=None,
        data_fingerprint="fp",
    )
    return module, result, trainer


def same_export(a, b) -> None:
    from flashdrive_train.model.loading import read_safetensors_dir

    x, y = read_safetensors_dir(a / "export"), read_safetensors_dir(b / "export")
    assert set(x) == set(y) and all(torch.equal(x[k], y[k]) for k in x), [
        k for k in x if not torch.equal(x[k], y[k])
    ]
