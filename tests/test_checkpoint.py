"""Alpamayo-layout checkpoints: shards round-trip through load_vla; 1.5's omitted buffers are rebuilt."""

import dataclasses
import json

import pytest
import torch
from helpers.models import tiny_inputs, tiny_vla
from helpers.release import backbone_of, chat_token_lookup
from safetensors.torch import load_file, save_file

from flashdrive_train.model import load_vla
from flashdrive_train.model.alpamayo_config import alpamayo_config, vla_config_from_alpamayo
from flashdrive_train.model.checkpoint import ALPAMAYO_1_5_OMITTED, save_vla
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.loading import CheckpointMismatchError
from flashdrive_train.model.presets import load_preset, preset_names
from flashdrive_train.model.vla import action_positions


def outputs(model, inputs):
    """Logits of the teacher-forced prompt and the sampled actions from fixed noise."""
    input_ids, pv, grid, layouts = inputs
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        logits = model.vlm(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid, cache=cache).logits
    tfs = torch.tensor([lay.traj_future_start for lay in layouts])
    pos = action_positions(cache.positions, tfs, model.n_waypoints)
    noise = torch.randn(len(layouts), model.n_waypoints, 2, generator=torch.Generator().manual_seed(3))
    visible = torch.ones(input_ids.shape, dtype=torch.bool)
    actions = model.sample_actions(cache, pos, visible, num_steps=4, noise=noise)
    return logits, actions


@pytest.fixture(scope="module")
def tiny():
    model = tiny_vla(seed=1)
    with torch.no_grad():  # a non-zero output bias, so sampled actions are far from zero
        model.action_out_proj.bias.normal_()
    return model, tiny_inputs(model, batch=2, seed=4)


@pytest.mark.parametrize("omit", [(), ALPAMAYO_1_5_OMITTED], ids=["r1", "1.5-buffers-omitted"])
def test_sharded_roundtrip_identical(tmp_path, tiny, omit):
    model, inputs = tiny
    save_vla(model, tmp_path, max_shard_bytes=200_000, omit_buffers=omit)
    shards = sorted(tmp_path.glob("model-*-of-*.safetensors"))
    assert len(shards) >= 3 and (tmp_path / "model.safetensors.index.json").is_file()
    stored = set()
    for s in shards:
        stored |= set(load_file(s))
    assert stored.isdisjoint(omit) and set(omit) <= set(model.state_dict())
    loaded = load_vla(tmp_path)
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    want, got = outputs(model, inputs), outputs(loaded.eval(), inputs)
    for w, g in zip(want, got, strict=True):
        assert torch.equal(w, g)


def test_bf16_checkpoint_loads(tmp_path, tiny):
    model, _ = tiny
    save_vla(model, tmp_path, dtype=torch.bfloat16)
    assert json.loads((tmp_path / "config.json").read_text())["dtype"] == "bfloat16"
    fp32 = load_vla(tmp_path)
    w = model.state_dict()["vlm.lm_head.weight"]
    assert torch.equal(fp32.state_dict()["vlm.lm_head.weight"], w.to(torch.bfloat16).float())
    bf16 = load_vla(tmp_path, dtype=torch.bfloat16)
    assert bf16.vlm.lm_head.weight.dtype == torch.bfloat16


@pytest.mark.parametrize("name", preset_names())
def test_config_roundtrip(name):
    cfg = load_preset(name)
    d = json.loads(json.dumps(alpamayo_config(cfg)))
    # the 8B presets name their backbone (its folder gives the shapes and the chat-token ids)
    named = {} if "vlm_config" in d else {"backbone": backbone_of(cfg), "token_to_id": chat_token_lookup(cfg)}
    # config.json says which labels the prompts carry, where the preset leaves it to the model type
    said = dataclasses.replace(cfg, include_camera_ids=cfg.camera_labels, include_frame_nums=cfg.frame_labels)
    assert vla_config_from_alpamayo(d, **named) == said
    assert ("vlm_config" in d) == (name in ("tiny", "small"))  # the 8B backbone is named, not inlined


def test_real_style_config_parses_to_the_8b_shapes():
    # The keys a released Alpamayo-R1 config.json carries , none of ours.
    d = {
        "architectures": ["AlpamayoR1"],
        "model_type": "alpamayo_r1",
        "dtype": "bfloat16",
        "vlm_name_or_path": "nvidia/Cosmos-Reason2-8B",
        "vlm_backend": "qwenvl3",
        "vocab_size": 155697,
        "traj_vocab_size": 4000,
        "traj_token_start_idx": 151669,
        "tokens_per_history_traj": 48,
        "tokens_per_future_traj": 128,
        "min_pixels": 163840,
        "max_pixels": 196608,
        "expert_cfg": {
            "head_dim": 128,
            "hidden_size": 2048,
            "intermediate_size": 8256,
            "num_attention_heads": 16,
            "dtype": "bfloat16",
        },
        "action_in_proj_cfg": {
            "_target_": "x.PerWaypointActionInProjV2",
            "hidden_size": 512,
            "num_enc_layers": 2,
            "num_fourier_feats": 20,
            "max_freq": 100,
        },
        "diffusion_cfg": {"_target_": "x.FlowMatching", "int_method": "euler", "x_dims": "???"},
    }
    real = load_preset("alpamayo_r1")  # its backbone folder: Qwen3-VL-8B's config.json and tokenizer
    cfg = vla_config_from_alpamayo(d, backbone=backbone_of(real), token_to_id=chat_token_lookup(real))
    assert cfg == real
    assert cfg.expert_text.num_hidden_layers == 36 and cfg.expert_text.num_key_value_heads == 8


def test_missing_tensor_named(tmp_path, tiny):
    model, _ = tiny
    save_vla(model, tmp_path)
    f = tmp_path / "model.safetensors"
    state = load_file(f)
    del state["expert.layers.1.mlp.down_proj.weight"]
    save_file(state, f)
    with pytest.raises(CheckpointMismatchError, match=r"expert\.layers\.1\.mlp\.down_proj\.weight"):
        load_vla(tmp_path)


def test_wrong_shape_and_unexpected_named(tmp_path, tiny):
    model, _ = tiny
    save_vla(model, tmp_path)
    f = tmp_path / "model.safetensors"
    state = load_file(f)
    state["action_out_proj.weight"] = torch.zeros(3, 64)
    state["expert.embed_tokens.weight"] = torch.zeros(2, 2)  # Alpamayo deletes the expert's embeddings
    save_file(state, f)
    with pytest.raises(CheckpointMismatchError) as err:
        load_vla(tmp_path)
    msg = str(err.value)
    assert "action_out_proj.weight" in msg and "[3, 64]" in msg and "[2, 64]" in msg
    assert "expert.embed_tokens.weight" in msg


def test_other_model_family_rejected(tmp_path, tiny):
    model, _ = tiny
    save_vla(model, tmp_path)
    d = json.loads((tmp_path / "config.json").read_text())
    d["model_type"] = "qwen3_vl"
    (tmp_path / "config.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="qwen3_vl.*not an Alpamayo checkpoint"):
        load_vla(tmp_path)


def test_expert_must_share_head_dim():
    cfg = load_preset("tiny")
    bad = dataclasses.replace(cfg, expert=dataclasses.replace(cfg.expert, head_dim=8))
    with pytest.raises(ValueError, match="head_dim"):
        _ = bad.expert_text
