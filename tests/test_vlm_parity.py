"""The whole Qwen3-VL backbone (vision + DeepStack + text + head) against transformers, loaded from a
sharded ``save_pretrained`` directory."""

import json

import pytest
import torch
from helpers.parity import build_inputs
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from flashdrive_train.model.config import TextConfig, VisionConfig, VLMConfig
from flashdrive_train.model.hf_vlm import hf_config
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.loading import load_vlm

ATOL = 1e-4

CFG = VLMConfig(
    text=TextConfig(
        vocab_size=128,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,
        mrope_section=(4, 2, 2),
        rope_theta=10_000.0,
    ),
    vision=VisionConfig(
        depth=3,
        hidden_size=32,
        intermediate_size=48,
        num_heads=2,
        patch_size=4,
        temporal_patch_size=2,
        spatial_merge_size=2,
        out_hidden_size=64,
        num_position_embeddings=16,
        deepstack_visual_indexes=(0, 2),
    ),
    image_token_id=120,
    video_token_id=121,
    vision_start_token_id=122,
    vision_end_token_id=123,
)
# left-padded rows of text lengths and image grids (t, h, w in patches); images are consumed in order
ROWS = [[4, (1, 4, 4), 3, (1, 2, 6), 2], [2, (1, 6, 4), 5], [6, (1, 2, 2), (1, 4, 2), 1]]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    # the config export.hf_vlm writes (model/hf_vlm.py), so these tests check that mapping too
    hf = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**hf_config(CFG), attn_implementation="sdpa")).eval()
    with torch.no_grad():  # weights well above init scale, norms away from 1
        for name, p in hf.named_parameters():
            is_norm = "norm" in name and name.endswith("weight")
            p.copy_(1 + 0.2 * torch.randn_like(p) if is_norm else 0.1 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("qwen3vl")
    hf.save_pretrained(path, max_shard_size="60KB")
    return hf, path


def hf_forward(hf, input_ids, attention_mask, pixel_values, grid):
    with torch.no_grad():
        return hf(
            input_ids=input_ids,
            attention_mask=attention_mask,
            pixel_values=pixel_values,
            image_grid_thw=grid,
            mm_token_type_ids=(input_ids == CFG.image_token_id).int(),
            output_hidden_states=True,
        )


def test_checkpoint_is_sharded_and_keys_match(checkpoint):
    hf, path = checkpoint
    index = json.loads((path / "model.safetensors.index.json").read_text())
    assert len(set(index["weight_map"].values())) > 3
    ours = load_vlm(path)
    assert list(ours.state_dict()) == list(hf.state_dict())


def test_logits_match_transformers_with_images_and_padding(checkpoint):
    hf, path = checkpoint
    ours = load_vlm(path)
    torch.manual_seed(1)
    input_ids, mask, pv, grid = build_inputs(CFG, ROWS, pad_to=24)
    assert (mask == 0).any() and input_ids.shape[0] > 1 and len(grid) == 5
    ref = hf_forward(hf, input_ids, mask, pv, grid)
    with torch.no_grad():
        out = ours(
            input_ids, pixel_values=pv, image_grid_thw=grid, attention_mask=mask, output_hidden_states=True
        )
    assert not out.logits.isnan().any()
    diff = (out.logits - ref.logits).abs().max().item()
    assert diff < ATOL, diff
    assert len(out.hidden_states) == len(ref.hidden_states)
    for a, b in zip(out.hidden_states, ref.hidden_states, strict=True):
        assert (a - b).abs().max().item() < ATOL


def test_prefill_then_decode_matches_full_forward(checkpoint):
    hf, path = checkpoint
    ours = load_vlm(path)
    torch.manual_seed(2)
    input_ids, mask, pv, grid = build_inputs(CFG, ROWS, pad_to=24)
    new = torch.randint(0, 100, (3, 2))
    full_ids, full_mask = torch.cat((input_ids, new), 1), torch.cat((mask, torch.ones_like(new)), 1)
    ref = hf_forward(hf, full_ids, full_mask, pv, grid).logits
    cache = KVCache(CFG.text.num_hidden_layers, full_ids.shape[1])
    with torch.no_grad():
        pre = ours(
            input_ids,
            pixel_values=pv,
            image_grid_thw=grid,
            attention_mask=mask,
            cache=cache,
            logits_to_keep=1,
        )
        steps = [
            ours(new[:, i : i + 1], attention_mask=full_mask[:, : 25 + i], cache=cache).logits
            for i in range(2)
        ]
    assert pre.logits.shape == (3, 1, CFG.text.vocab_size)
    got = torch.cat([pre.logits] + steps, 1)
    assert (got - ref[:, -3:]).abs().max().item() < ATOL
