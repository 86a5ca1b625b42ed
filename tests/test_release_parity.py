"""Through the release path: the backbone and the expert built NVIDIA's way with transformers from the
release-shaped fixture (backbone folder + config.json + shards) equal ours loaded by ``load_vla``.

NVIDIA's construction (NVlabs/alpamayo ``models/base_model.py`` ``_initialize_qwenvl3_vlm`` and
``models/alpamayo_r1.py``): ``Qwen3VLConfig.from_pretrained(vlm_name_or_path)`` with the text vocabulary
set to config.json's ``vocab_size``; the expert is ``AutoModel.from_config`` of a deep copy of the VLM's
text config with every ``expert_cfg`` key set on it, its ``embed_tokens`` deleted.
"""

import copy
import json

import pytest
import torch
from helpers.parity import build_inputs
from helpers.release import write_release
from safetensors.torch import load_file
from transformers import AutoModel, Qwen3VLConfig, Qwen3VLForConditionalGeneration

from flashdrive_train.model import load_vla

ATOL = 1e-4
# a key beyond the four widths, large enough that ignoring it would show (the VLM keeps 1e-6)
EXTRA = {"rms_norm_eps": 0.1}


def _release_state(path):
    state = {}
    for f in sorted(path.glob("model-*.safetensors")):
        state |= load_file(str(f))
    return {k: v.float() for k, v in state.items()}


@pytest.fixture(scope="module", params=["alpamayo_r1", "alpamayo1_5"])
def built(request, tmp_path_factory):
    fx = write_release(tmp_path_factory.mktemp(request.param), request.param, expert_extra=EXTRA)
    with torch.no_grad():  # weights well above init scale, so differences would show
        for name, p in fx.model.named_parameters():
            p.copy_(1 + 0.2 * torch.randn_like(p) if "norm" in name else 0.1 * torch.randn_like(p))
    fx = write_release(fx.checkpoint.parent, request.param, model=fx.model, expert_extra=EXTRA)
    d = json.loads((fx.checkpoint / "config.json").read_text())
    state = _release_state(fx.checkpoint)
    vlm_config = Qwen3VLConfig.from_pretrained(str(fx.backbone), attn_implementation="sdpa")
    vlm_config.text_config.vocab_size = d["vocab_size"]
    vlm_config.vocab_size = d["vocab_size"]
    vlm = Qwen3VLForConditionalGeneration(vlm_config).float().eval()
    vlm.load_state_dict(
        {k.removeprefix("vlm."): v for k, v in state.items() if k.startswith("vlm.")}, strict=True
    )
    expert_config = copy.deepcopy(vlm.config.text_config)
    for key, value in d["expert_cfg"].items():
        setattr(expert_config, key, value)
    expert = AutoModel.from_config(expert_config)
    del expert.embed_tokens
    expert = expert.float().eval()
    expert_state = {k.removeprefix("expert."): v for k, v in state.items() if k.startswith("expert.")}
    expert.load_state_dict(expert_state, strict=True)
    ours = load_vla(fx.checkpoint, backbone=fx.backbone).eval()
    return vlm, expert, ours


def test_vlm_logits_match_nvidias_construction(built):
    vlm, _, ours = built
    cfg = ours.cfg.vlm
    torch.manual_seed(1)
    # the fixture's vision tower: patch 8, merge 4, so grids are multiples of 4 patches
    input_ids, mask, pv, grid = build_inputs(cfg, [[3, (1, 8, 8), 2], [1, (1, 4, 8), 4]], pad_to=12)
    with torch.no_grad():
        ref = vlm(
            input_ids=input_ids,
            attention_mask=mask,
            pixel_values=pv,
            image_grid_thw=grid,
            mm_token_type_ids=(input_ids == cfg.image_token_id).int(),
        ).logits
        got = ours.vlm(input_ids, pixel_values=pv, image_grid_thw=grid, attention_mask=mask).logits
    assert ref.abs().max().item() > 0.1 and (got - ref).abs().max().item() < ATOL


def test_expert_matches_nvidias_construction_with_every_expert_cfg_key(built):
    _, expert, ours = built
    assert expert.config.rms_norm_eps == ours.cfg.expert_text.rms_norm_eps == 0.1  # beyond the four widths
    torch.manual_seed(2)
    h = torch.randn(2, ours.n_waypoints, ours.cfg.expert_text.hidden_size)
    pos = (7 + torch.arange(ours.n_waypoints)).expand(3, 2, -1)
    with torch.no_grad():
        ref = expert(inputs_embeds=h, position_ids=pos).last_hidden_state
        got = ours.expert.prefill(h, position_ids=pos).last_hidden_state
        ours.expert.norm.eps = 1e-6  # the same expert had expert_cfg's eps been dropped: visibly different
        dropped = ours.expert.prefill(h, position_ids=pos).last_hidden_state
        ours.expert.norm.eps = 0.1
    assert (got - ref).abs().max().item() < ATOL < (dropped - ref).abs().max().item()
