"""The per-GPU memory estimate (model/memory.py) against sizes worked out by hand, and describe's output."""

import json

import torch
from hydra import compose, initialize_config_dir

from flashdrive_train.jobs import describe
from flashdrive_train.model.memory import (
    GIB,
    estimate_streaming_ft,
    kv_bytes_per_token,
    max_batch_that_fits,
    prompt_tokens,
)
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA
from flashdrive_train.paths import CONF_DIR

TRAINED = ("expert", "action_in_proj", "action_out_proj")


def _real():
    cfg = load_preset("alpamayo1_5")
    with torch.device("meta"):
        return AlpamayoVLA(cfg), cfg


def test_sizes_by_hand():
    model, cfg = _real()
    # 36 layers x 8 KV heads x 128 x (K, V) x 2 bytes
    assert kv_bytes_per_token(cfg.vlm.text, "bfloat16") == 36 * 8 * 128 * 2 * 2 == 147456
    # 16 images x (180 image tokens + vision start/end) + 48 history + 2 markers + 64 text + 256 CoC + 2
    assert prompt_tokens(cfg, 256) == 16 * 182 + 50 + 64 + 256 + 2 == 3284
    import dataclasses

    bf16 = dataclasses.replace(cfg, dtype="bfloat16")
    est = estimate_streaming_ft(model, bf16, batch=4, rollout_max=17, coc_tokens=256, trained=TRAINED)
    ddp = est.plans[0]
    n_train = sum(p.numel() for n, p in model.named_parameters() if n.split(".")[0] in TRAINED)
    n_frozen = sum(p.numel() for p in model.parameters()) - n_train
    assert abs(n_train / 1e9 - 2.28) < 0.01  # the expert and its projections (Alpamayo-R1-10B's config)
    assert ddp.parts["trained weights (fp32 masters)"] * GIB == n_train * 4
    assert ddp.parts["gradients + AdamW moments"] * GIB == n_train * 12
    assert ddp.parts["frozen weights"] * GIB == n_frozen * 2
    assert ddp.parts["rollout KV caches"] * GIB == 4 * 3284 * 147456
    fp32 = estimate_streaming_ft(model, cfg, batch=4, rollout_max=17, coc_tokens=256, trained=TRAINED).plans[
        0
    ]
    assert fp32.parts["frozen weights"] == 2 * ddp.parts["frozen weights"]
    # FSDP shards the frozen part, activation checkpointing shrinks the activations
    assert est.plans[2].parts["frozen weights"] < ddp.parts["frozen weights"] / 4
    assert est.plans[1].parts["gradient-step activations"] < ddp.parts["gradient-step activations"] / 4


def test_largest_batch_is_the_boundary():
    model, cfg = _real()

    def at(b):
        return estimate_streaming_ft(model, cfg, batch=b, rollout_max=17, coc_tokens=256, trained=TRAINED)

    budget = 74.5
    for i in range(4):
        n = max_batch_that_fits(at, budget, i)
        assert n == 0 or at(n).plans[i].total <= budget
        assert at(n + 1).plans[i].total > budget


def test_describe_prints_the_recipes_estimate(tmp_path, capsys):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "describe",
            overrides=[
                "model=alpamayo1_5",
                "job=streaming_ft",
                f"paths.output_dir={tmp_path}",
                f"paths.root_dir={tmp_path}",
            ],
        )
    out = describe.run(cfg)
    text = capsys.readouterr().out
    assert "per-GPU memory" in text and "largest batch that fits" in text
    saved = json.loads((tmp_path / "memory_estimate.json").read_text())
    assert saved["batch"] == 32 and saved["recipe"] == "streaming_ft/alpamayo1_5"  # the recipe's batch
    assert out["memory"]["plans"]["DDP"]["fits"] is False  # the paper's batch does not fit plain DDP
    assert saved["max_batch"]["DDP"] > 0
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "describe",
            overrides=[
                "model=alpamayo1_5",
                "job=drafter",
                f"paths.output_dir={tmp_path}",
                f"paths.root_dir={tmp_path}",
            ],
        )
    assert describe.run(cfg)["memory"]["batch"] == 64
