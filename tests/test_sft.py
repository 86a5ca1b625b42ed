"""sft on CPU: both stages learn, stage 2 leaves the VLM untouched, exports reload, resume is exact."""

import csv
from types import SimpleNamespace

import lightning as L
import pytest
import torch
from helpers.jobs import compose_job
from helpers.models import make_model

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.jobs import sft
from flashdrive_train.jobs.common import vla_config
from flashdrive_train.jobs.training import ensure_prepared
from flashdrive_train.model import load_vla
from flashdrive_train.model.loading import load_vlm as load_vlm_folder
from flashdrive_train.model.vla import AlpamayoVLA
from flashdrive_train.schema import default_section
from flashdrive_train.schema.sections import SftSection


def compose_sft(tmp_path, *overrides):
    return compose_job(
        "sft",
        tmp_path,
        "eval.max_windows=2",
        "eval.num_samples=2",
        "eval.max_new_tokens=6",
        "eval.batch_size=2",
        *overrides,
    )


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sft")
    cfg = compose_sft(tmp)
    model_cfg = vla_config(cfg)
    path, _ = ensure_prepared(cfg, model_cfg)
    return tmp, cfg, model_cfg, path


class Recorder(L.Callback):
    def __init__(self, boundary: int):
        self.boundary, self.losses, self.vlm, self.expert = boundary, {}, None, None

    def on_train_batch_start(self, trainer, module, batch, idx):
        if trainer.global_step == self.boundary:
            self.vlm = {k: v.clone() for k, v in module.model.vlm.state_dict().items()}
            self.expert = {k: v.clone() for k, v in module.model.expert.state_dict().items()}

    def on_train_batch_end(self, trainer, module, outputs, batch, idx):
        self.losses[trainer.global_step] = float(outputs["loss"])


def test_stages_learn_and_stage2_freezes_vlm(prepared):
    tmp, cfg, model_cfg, path = prepared
    torch.manual_seed(0)
    model = AlpamayoVLA(model_cfg)
    builder = BatchBuilder(model, build_tiny_tokenizer(model_cfg), future_tokens=True)
    dm = DrivingDataModule(
        path,
        model_cfg,
        lambda items: builder([w[0] for w in items]),
        batch_size=2,
        val_fraction=0.0,
        per_clip_cap=2,
    )
    total = 24
    opts = default_section(
        "sft",
        "sft",
        SftSection,
        stage1_fraction=0.5,
        future_loss_weight=1.0,
        stage1={"lr": 3e-3, "weight_decay": 0.0, "warmup": 2},
        stage2={"lr": 3e-3, "weight_decay": 0.0, "warmup": 2},
    )
    module = sft.SFTModule(model, opts, total, seed=0)
    rec = Recorder(boundary=module.stage1_steps)
    trainer = L.Trainer(
        max_steps=total,
        callbacks=[rec],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        use_distributed_sampler=False,
    )
    trainer.fit(module, datamodule=dm)
    ce = [rec.losses[s] for s in range(1, 13)]
    flow = [rec.losses[s] for s in range(13, 25)]
    assert sum(ce[-3:]) / 3 < 0.8 * sum(ce[:3]) / 3, ce  # stage 1 cross-entropy drops
    assert sum(flow[-4:]) / 4 < sum(flow[:4]) / 4, flow  # stage 2 flow-matching loss drops
    for k, v in model.vlm.state_dict().items():
        assert torch.equal(v, rec.vlm[k]), f"stage 2 changed VLM tensor {k}"
    assert any(not torch.equal(v, rec.expert[k]) for k, v in model.expert.state_dict().items())
    assert not model.vlm.training  # a train() call in stage 2 kept the frozen VLM in eval


def _losses(run_dir):
    with open(run_dir / "csv" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for r in rows:
        for key in ("train/ce", "train/flow"):
            if r.get(key):
                out[int(r["step"])] = float(r[key])
    return out


def test_run_exports_and_resumes_exactly(prepared, monkeypatch):
    tmp, _, _, _ = prepared
    cfg = compose_sft(tmp, "trainer.max_steps=6", f"paths.output_dir={tmp}/a", "export.hf_vlm=true")
    # spies: the held-out evaluation runs on the trainer's device, where teardown no longer leaves it
    trainers, evaluated = [], []
    build_trainer, evaluate = sft.build_trainer, sft.evaluate
    monkeypatch.setattr(sft, "build_trainer", lambda c: trainers.append(build_trainer(c)) or trainers[-1])
    monkeypatch.setattr(
        sft, "evaluate", lambda m, *a: evaluated.append(next(m.parameters()).device) or evaluate(m, *a)
    )
    result = sft.run(cfg)
    assert evaluated == [trainers[0].strategy.root_device]
    assert result["step"] == 6 and set(result) >= {"minade_1", "minade_2", "cv_ade", "coc_token_accuracy"}
    # the export reloads through load_vla and equals the trained weights in the last checkpoint
    exported = load_vla(tmp / "a" / "export")
    ckpt = torch.load(tmp / "a" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    trained = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    for k, v in exported.state_dict().items():
        assert torch.equal(v, trained[k]), k
    assert (tmp / "a" / "export" / "tokenizer.json").is_file()
    # export.hf_vlm=true: the same VLM as a transformers Qwen3-VL folder (test_hf_vlm_export opens one)
    hf_vlm = load_vlm_folder(tmp / "a" / "export" / "hf_vlm").state_dict()
    assert all(torch.equal(v, hf_vlm[k]) for k, v in exported.vlm.state_dict().items())
    # the report's plots beside it; the CSV log holds the config and a CSV per report table
    assert (tmp / "a" / "trajectories.png").is_file() and (tmp / "a" / "coc_by_template.png").is_file()
    assert all((tmp / "a" / "csv" / f"{t}.csv").is_file() for t in ("eval", "coc_by_template"))
    assert "max_steps: 6" in (tmp / "a" / "csv" / "hparams.yaml").read_text()
    # resume from the step-4 checkpoint: the step count continues and the losses repeat
    resumed = compose_sft(
        tmp,
        "trainer.max_steps=6",
        f"paths.output_dir={tmp}/b",
        f"ckpt_path={tmp}/a/checkpoints/step0000004.ckpt",
    )
    assert sft.run(resumed)["step"] == 6
    assert not (tmp / "b" / "export" / "hf_vlm").exists()  # off by default
    a, b = _losses(tmp / "a"), _losses(tmp / "b")
    assert sorted(b) == [4, 5] and all(abs(a[s] - b[s]) < 1e-6 for s in b), (a, b)


def test_an_epoch_based_run_splits_its_stages_on_the_steps_it_will_take():
    """An epoch-based run (trainer.max_steps=-1, max_epochs=N, as the paper recipes train) splits
    stage 1 / stage 2 and their schedules at stage1_fraction of the steps Lightning estimates, not of 1
    step (which put the whole run in stage 2, at a zero learning rate after its first step)."""
    opts = default_section(
        "sft",
        "sft",
        SftSection,
        stage1_fraction=0.25,
        stage1={"lr": 1e-3, "weight_decay": 0.0, "warmup": 0},
        stage2={"lr": 1e-3, "weight_decay": 0.0, "warmup": 0},
    )
    module = sft.SFTModule(make_model(layers=1), opts, max_steps=-1, seed=0)
    module.trainer = SimpleNamespace(estimated_stepping_batches=40)  # what configure_optimizers reads
    sched = module.configure_optimizers()["lr_scheduler"]["scheduler"]
    assert (module.total_steps, module.stage1_steps) == (40, 10)
    vlm_lr, expert_lr = sched.lr_lambdas[0], sched.lr_lambdas[-1]
    assert vlm_lr(0) == 1.0 and expert_lr(0) == 0.0 and expert_lr(10) == 1.0  # stage 2 starts at step 10
