"""Checkpoint directory reading/writing and strict loading errors."""

import dataclasses
import json

import pytest
import torch
from safetensors.torch import save_file
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from flashdrive_train.model.config import TextConfig, VisionConfig, VLMConfig
from flashdrive_train.model.loading import (
    CheckpointMismatchError,
    load_state_dict_strict,
    load_vlm,
    read_config_json,
    read_safetensors_dir,
    write_safetensors_dir,
)


class Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(4, 3)
        self.norm = nn.LayerNorm(3)
        self.register_buffer("stats", torch.zeros(2))


def test_strict_load_names_every_problem_with_shapes_and_path(tmp_path):
    model = Tiny()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    del state["norm.bias"]
    state["proj.weight"] = torch.zeros(3, 5)
    state["extra.weight"] = torch.zeros(1)
    write_safetensors_dir(state, tmp_path)
    with pytest.raises(CheckpointMismatchError) as err:
        load_state_dict_strict(model, read_safetensors_dir(tmp_path), source=str(tmp_path))
    msg = str(err.value)
    assert str(tmp_path) in msg
    assert "missing (1)" in msg and "norm.bias" in msg
    assert "unexpected (1)" in msg and "extra.weight" in msg
    assert "wrong shape (1)" in msg and "proj.weight: checkpoint [3, 5] vs model [3, 4]" in msg


@pytest.mark.parametrize("problem", ["missing", "unexpected", "shape"])
def test_each_problem_alone_is_an_error(problem):
    model = Tiny()
    state = dict(model.state_dict())
    if problem == "missing":
        state.pop("stats")
    elif problem == "unexpected":
        state["stray"] = torch.zeros(1)
    else:
        state["norm.weight"] = torch.zeros(4)
    expected = {
        "missing": "stats",
        "unexpected": "stray",
        "shape": r"norm.weight: checkpoint \[4\] vs model \[3\]",
    }
    with pytest.raises(CheckpointMismatchError, match=expected[problem]):
        load_state_dict_strict(model, state, source="ckpt")


def test_allow_missing_and_dtype_cast():
    model = Tiny()
    src = Tiny()
    state = {k: v.to(torch.bfloat16) for k, v in src.state_dict().items() if k != "stats"}
    model.stats.fill_(7.0)
    load_state_dict_strict(model, state, source="ckpt", allow_missing={"stats"})
    assert model.proj.weight.dtype == torch.float32
    assert torch.equal(model.proj.weight, src.proj.weight.to(torch.bfloat16).float())
    assert torch.equal(model.stats, torch.full((2,), 7.0))  # left as it was, never zeroed


def test_sharded_round_trip_and_missing_files(tmp_path):
    state = {f"w{i}": torch.randn(64) for i in range(6)}
    files = write_safetensors_dir(state, tmp_path / "sharded", max_shard_bytes=600)
    assert len(files) == 3 and (tmp_path / "sharded" / "model.safetensors.index.json").is_file()
    back = read_safetensors_dir(tmp_path / "sharded")
    assert back.keys() == state.keys() and all(torch.equal(back[k], state[k]) for k in state)

    files[1].unlink()
    with pytest.raises(FileNotFoundError, match=files[1].name):
        read_safetensors_dir(tmp_path / "sharded")
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        read_safetensors_dir(tmp_path)
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "config.json")):
        read_config_json(tmp_path)


def test_index_naming_a_tensor_its_shard_lacks(tmp_path):
    save_file({"a": torch.zeros(1)}, str(tmp_path / "s1.safetensors"))
    (tmp_path / "model.safetensors.index.json").write_text(
        json.dumps({"weight_map": {"a": "s1.safetensors", "b": "s1.safetensors"}})
    )
    with pytest.raises(CheckpointMismatchError, match="s1.safetensors.*b"):
        read_safetensors_dir(tmp_path)


TINY = VLMConfig(
    text=TextConfig(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=16,
        mrope_section=(4, 2, 2),
    ),
    vision=VisionConfig(
        depth=1,
        hidden_size=16,
        intermediate_size=16,
        num_heads=1,
        patch_size=4,
        out_hidden_size=32,
        num_position_embeddings=4,
        deepstack_visual_indexes=(0,),
    ),
    image_token_id=60,
    video_token_id=61,
    vision_start_token_id=62,
    vision_end_token_id=63,
)


@pytest.mark.parametrize("tied", [False, True])
def test_load_vlm_bf16_checkpoint_and_tied_head(tmp_path, tied):
    cfg = dataclasses.replace(TINY, tie_word_embeddings=tied)
    hf = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**cfg.to_hf())).to(torch.bfloat16)
    hf.save_pretrained(tmp_path)
    ours = load_vlm(tmp_path, dtype=torch.float32)
    ref = {k: v.float() for k, v in hf.state_dict().items()}
    got = ours.state_dict()
    assert got.keys() == ref.keys()
    assert all(got[k].dtype == torch.float32 and torch.equal(got[k], ref[k]) for k in ref)
    emb = ours.model.language_model.embed_tokens.weight
    assert (ours.lm_head.weight is emb) == tied


def test_load_vlm_reports_a_wrong_checkpoint(tmp_path):
    hf = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**TINY.to_hf()))
    hf.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["text_config"]["intermediate_size"] = 40  # the weights no longer fit the config
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    shapes = r"mlp.gate_proj.weight: checkpoint \[48, 32\] vs model \[40, 32\]"
    with pytest.raises(CheckpointMismatchError, match=shapes):
        load_vlm(tmp_path)
