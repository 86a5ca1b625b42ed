"""The per-GPU memory estimate (model/memory.py) against sizes worked out by hand, and describe's output."""

import json

import pytest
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
    assert ddp.parts["gradients (fp32)"] * GIB == n_train * 4
    assert ddp.parts["AdamW moments (fp32)"] * GIB == n_train * 8
    assert ddp.parts["DDP gradient buckets"] * GIB == n_train * 4
    assert ddp.parts["frozen weights"] * GIB == n_frozen * 2
    # the streamed prompt (through <|cot_start|>), and its rotated copy with room for 256 CoC tokens,
    # cot_end, traj_future_start and the 64 action tokens
    assert ddp.parts["streaming KV cache (pre-RoPE)"] * GIB == 4 * 3026 * 147456
    assert ddp.parts["rotated KV cache (decode, expert)"] * GIB == 4 * (3026 + 256 + 2 + 64) * 147456
    # 4 samples x 4 views x (4 frames + 16 later windows' newest) x 720 patches x 1536 fp32 values
    assert ddp.parts["rollout pixel values"] * GIB == 4 * 4 * (4 + 16) * 720 * 1536 * 4
    # the peak is the largest phase: what persists plus the phase's own parts
    persistent = sum(ddp.parts[k] for k in ddp.persistent if k in ddp.parts)
    prefill = ddp.parts["streaming KV cache (pre-RoPE)"] + ddp.parts["frozen VLM step (one layer)"]
    assert ddp.phase_totals()["rollout prefill"] == pytest.approx(persistent + prefill)
    assert ddp.total == max(ddp.phase_totals().values()) < sum(ddp.parts.values())
    fp32 = estimate_streaming_ft(model, cfg, batch=4, rollout_max=17, coc_tokens=256, trained=TRAINED).plans[
        0
    ]
    assert fp32.parts["frozen weights"] == 2 * ddp.parts["frozen weights"]
    # FSDP (SHARD_GRAD_OP over 8) shards the trained state and keeps the gathered fp32 parameters;
    # the frozen parts stay whole; activation checkpointing shrinks the activations
    fsdp = est.plans[2]
    assert fsdp.name == "FSDPx8" and "DDP gradient buckets" not in fsdp.parts
    assert fsdp.parts["frozen weights"] == ddp.parts["frozen weights"]
    for part in ("trained weights (fp32 masters)", "gradients (fp32)", "AdamW moments (fp32)"):
        assert fsdp.parts[part] == ddp.parts[part] / 8
    assert fsdp.parts["FSDP gathered parameters"] * GIB == n_train * 4
    layer = sum(p.numel() for p in model.expert.layers[0].parameters())
    assert fsdp.parts["FSDP unsharded gradients"] * GIB == 2 * layer * 4  # two expert layers in flight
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
    mine = saved["as_configured"]  # the recipe's own plan: trainer=fsdp's 8 GPUs, checkpointing on
    assert mine["plan"] == "as configured: FSDPx8 + AC" and mine["fits"] is True
    assert mine["levers"] == {
        "strategy": "fsdp_shard_grad_op",
        "world": 8,
        "checkpointing": True,
        "precision": "bf16-mixed",
    }
    assert mine["total_gib"] == saved["plans"]["FSDPx8 + AC"]["total_gib"] == max(mine["phases_gib"].values())
    assert mine["peak_phase"] in ("rollout prefill", "CoC decode")  # the two caches or one + a VLM layer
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
    drafter = describe.run(cfg)["memory"]
    assert drafter["batch"] == 8 and drafter["as_configured"]["plan"] == "as configured: DDP + AC"


def test_every_real_recipe_fits_74_gib_per_gpu_as_configured():
    """The shipped recipes at the authors' global batch on 8 GPUs, each rank under 74 GiB by the
    estimate of the plan they run; and the levers matter: the same batches under plain DDP do not fit
    (streaming_ft 1.5), and every CoC anchor with the logits whole would not (drafter)."""
    import dataclasses

    from flashdrive_train.jobs.describe import compose_recipe, memory_estimate
    from flashdrive_train.model.drafter import Drafter, drafter_config_for
    from flashdrive_train.model.memory import estimate_drafter

    cases = {
        "alpamayo1_5": ["streaming_ft/alpamayo1_5", "drafter/alpamayo1_5", "drafter/alpamayo1_5_b16"],
        "alpamayo_r1": ["streaming_ft/alpamayo_r1", "streaming_ft/paper", "drafter/alpamayo_r1"],
    }
    totals = {}
    for preset, recipes in cases.items():
        cfg = load_preset(preset)
        with torch.device("meta"):
            model = AlpamayoVLA(cfg)
        for recipe in recipes:
            est, mine, _ = memory_estimate(model, cfg, recipe.split("/")[0], recipe)
            assert mine.levers.world == 8 and mine.total < 74, (recipe, mine.name, mine.total)
            totals[recipe] = (mine.total, est.plans[0].total)
    assert totals["streaming_ft/alpamayo1_5"][1] > 100  # plain DDP, no checkpointing
    rc = compose_recipe("drafter", "drafter/alpamayo1_5", "alpamayo1_5")
    cfg = dataclasses.replace(load_preset("alpamayo1_5"), dtype="bfloat16")
    with torch.device("meta"):
        model = AlpamayoVLA(cfg)
        drafter = Drafter(drafter_config_for(cfg, target_layer_ids=list(rc.drafter.target_layer_ids)))
    every = estimate_drafter(model, drafter, cfg, batch=8, block=8, coc_tokens=256, streaming=True)
    assert every.plans[1].parts["logits + cross-entropy"] > 30  # 2048 blocks' logits at once
