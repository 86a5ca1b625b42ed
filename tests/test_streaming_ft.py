"""streaming_ft on CPU: only the expert and projections train, the VLM stays frozen and in eval mode,
the rollout keeps no autograd graph, and the export is an overlay of the base under Alpamayo's names."""

import json

import lightning as L
import pytest
import torch
from helpers.jobs import compose_ft

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.jobs import streaming_ft
from flashdrive_train.model import Base, load_vla
from flashdrive_train.model.loading import CheckpointMismatchError, read_safetensors_dir
from flashdrive_train.model.provenance import base_fingerprint
from flashdrive_train.schema import default_section
from flashdrive_train.schema.sections import StreamingFTSection

FT = default_section(
    "streaming_ft",
    "streaming_ft",
    StreamingFTSection,
    rollout=[3, 4],
    decode={"temperature": 0.0, "top_p": 0.98, "max_new_tokens": 4},
    optimizer={"lr": 3e-3, "weight_decay": 1e-4, "betas": [0.9, 0.999], "eps": 1e-8},
    warmup=2,
)


class Recorder(L.Callback):
    def __init__(self):
        self.losses, self.Ls = [], []

    def on_train_batch_end(self, trainer, module, outputs, batch, idx):
        self.losses.append(float(outputs["loss"]))
        self.Ls.append(batch.L)


def test_only_expert_and_projections_train(ft_setup):
    tmp, path, base = ft_setup
    resolved = Base.resolve(base)
    model, tok = resolved.load(), resolved.tokenizer()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    builder = BatchBuilder(model, tok)
    dm = DrivingDataModule(
        path,
        model.cfg,
        streaming_ft.RolloutCollate(builder),
        batch_size=2,
        l_range=(3, 4),
        val_fraction=0.0,
        per_clip_cap=4,
    )
    module = streaming_ft.StreamingFTModule(model, FT, total_steps=6, seed=0)
    rec = Recorder()
    trainer = L.Trainer(
        max_steps=6,
        callbacks=[rec],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        use_distributed_sampler=False,
    )
    trainer.fit(module, datamodule=dm)
    module.train()
    assert not model.vlm.training and not any(p.requires_grad for p in model.vlm.parameters())
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed, "nothing trained"
    assert all(k.split(".", 1)[0] in streaming_ft.TRAINED_PARTS for k in changed), sorted(changed)
    for part in streaming_ft.TRAINED_PARTS:  # each trained part moved
        assert any(k.startswith(part + ".") for k in changed), part
    assert set(rec.Ls) <= {3, 4} and len(rec.losses) == 6


def test_rollout_keeps_no_graph_and_the_loss_reaches_the_expert(ft_setup):
    tmp, path, base = ft_setup
    resolved = Base.resolve(base)
    model, tok = resolved.load(), resolved.tokenizer()
    builder = BatchBuilder(model, tok)
    dm = DrivingDataModule(
        path, model.cfg, streaming_ft.RolloutCollate(builder), batch_size=2, l_range=(4, 4), val_fraction=0.0
    )
    dm.setup()
    rollout = next(iter(dm.train_dataloader()))
    assert rollout.L == 4
    # step 0 carries all 16 frames per sample, later steps only the 4 newest
    assert (
        rollout.steps[0].image_grid_thw.shape[0] == 2 * 16
        and rollout.steps[1].image_grid_thw.shape[0] == 2 * 4
    )
    module = streaming_ft.StreamingFTModule(model, FT, total_steps=1, seed=0)
    dec = streaming_ft.streaming_cache(model, rollout, FT.decode)
    assert all(not k.requires_grad and k.grad_fn is None for k in dec.cache.keys)
    loss = module.training_step(rollout, 0)
    loss.backward()
    assert all(p.grad is None for p in model.vlm.parameters())
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        assert all(p.grad is not None for p in part.parameters()), part


def test_run_exports_an_overlay_and_reports_three_settings(ft_setup, monkeypatch):
    tmp, path, base = ft_setup
    cfg = compose_ft(tmp, f"base={base}", "trainer.max_steps=2", f"paths.output_dir={tmp}/a")
    # spies: the held-out evaluation runs on the trainer's device (Lightning's teardown has moved the
    # module to the CPU by then): the base is read onto it and both models are there when scored
    trainers, loads, evaluated = [], [], []
    build_trainer, load, evaluate = streaming_ft.build_trainer, Base.load, streaming_ft.evaluate_streaming
    monkeypatch.setattr(
        streaming_ft, "build_trainer", lambda c: trainers.append(build_trainer(c)) or trainers[-1]
    )
    monkeypatch.setattr(Base, "load", lambda self, **k: loads.append(k.get("device")) or load(self, **k))

    def spy(base_model, tuned, *args):
        evaluated.append({next(m.parameters()).device for m in (base_model, tuned)})
        return evaluate(base_model, tuned, *args)

    monkeypatch.setattr(streaming_ft, "evaluate_streaming", spy)
    result = streaming_ft.run(cfg)
    assert loads[-1] == trainers[0].strategy.root_device and evaluated == [{loads[-1]}]
    assert result["step"] == 2
    assert set(result) >= set(streaming_ft.SETTINGS)
    export = tmp / "a" / "export"
    tensors = read_safetensors_dir(export)
    model = load_vla(base)
    want = {k for k in model.state_dict() if k.split(".", 1)[0] in streaming_ft.TRAINED_PARTS}
    assert set(tensors) == want  # exactly the trained parts, under Alpamayo's names
    # base + overlay == the trained weights of the last checkpoint
    merged = load_vla(base, overlay=export)
    ckpt = torch.load(tmp / "a" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    trained = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    assert set(trained) == want  # the checkpoint holds the trained parts only
    for k, v in trained.items():
        assert torch.equal(merged.state_dict()[k], v), k
    assert any(not torch.equal(merged.state_dict()[k], model.state_dict()[k]) for k in want)
    meta = json.loads((export / "metadata.json").read_text())
    assert meta["job"] == "streaming_ft" and meta["parent_checkpoint"] == str(base)
    assert meta["base_fingerprint"] == base_fingerprint(base)  # what load_vla(base, overlay=) checks
    with pytest.raises(CheckpointMismatchError, match="overlay="):
        load_vla(export)  # a partial export says how to load it
    table = (tmp / "a" / "eval_table.md").read_text()
    assert all(s in table for s in streaming_ft.SETTINGS)
    assert (tmp / "a" / "minade.png").is_file() and (tmp / "a" / "csv" / "eval_table.csv").is_file()
    # minADE_1 by streaming step since the full prefill (eval.steps=5, every 2): at step 0 the
    # streaming cache is the full prefill, so streaming with the base expert equals full recompute
    curve = result["by_step"]
    assert curve["steps"] == [0, 2, 4]
    assert curve["streaming_base"][0] == pytest.approx(curve["full_base"][0], abs=1e-5)
    assert (tmp / "a" / "minade_by_step.png").is_file()
    by_template = result["streaming_base"]["coc_token_accuracy_by_template"]
    assert by_template and all(0.0 <= a <= 1.0 for a in by_template.values())


def test_the_verdict_needs_three_standard_errors_and_half_the_gap():
    s = {"streaming_gap_minade_1": 0.30, "streaming_gap_se_minade_1": 0.05, "ft_gain_minade_1": 0.20}
    s |= {"ft_gain_se_minade_1": 0.04, "recovered_fraction_minade_1": 0.20 / 0.30}
    assert streaming_ft.verdict(s).endswith("0.67 of the gap: at least half of it recovered")
    s |= {"ft_gain_minade_1": 0.10, "recovered_fraction_minade_1": 0.10 / 0.30}
    assert streaming_ft.verdict(s).endswith("0.33 of the gap: less than half of it recovered")
    s |= {"streaming_gap_se_minade_1": 0.11}  # 0.30 m is 2.7 standard errors: not a gap yet
    assert streaming_ft.verdict(s).endswith("within 3 standard errors: no streaming loss to recover")
