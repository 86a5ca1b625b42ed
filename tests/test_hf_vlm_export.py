"""export.hf_vlm: the VLM as a transformers Qwen3-VL folder, opened by ``Qwen3VLForConditionalGeneration``
and ``AutoProcessor``, gives the project's prompt ids, pixels and logits."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.hf import open_processor

from flashdrive_train.data.world.tokenizer import write_tiny_backbone_tokenizer
from flashdrive_train.model.config import VLMConfig
from flashdrive_train.model.hf_vlm import read_chat_template, write_hf_vlm
from flashdrive_train.model.image_processing import num_image_tokens, preprocess_images
from flashdrive_train.model.loading import load_vlm
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.tokenizer import load_alpamayo_tokenizer
from flashdrive_train.model.tokens import INSTRUCTION, SYSTEM_PROMPT, PromptBuilder, TokenIds

ATOL = 1e-4
CFG = load_preset("tiny")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from flashdrive_train.model.vlm import VLM

    tmp = tmp_path_factory.mktemp("hf_vlm")
    torch.manual_seed(0)
    vlm = VLM(CFG.vlm).eval()
    with torch.no_grad():  # weights well above init scale, norms away from 1 (as in test_vlm_parity)
        for name, p in vlm.named_parameters():
            is_norm = "norm" in name and name.endswith("weight")
            p.copy_(1 + 0.2 * torch.randn_like(p) if is_norm else 0.1 * torch.randn_like(p))
    backbone = write_tiny_backbone_tokenizer(tmp / "backbone", None, CFG.tokens.base_vocab_size)
    tok = load_alpamayo_tokenizer(backbone, CFG)
    out = write_hf_vlm(vlm, tok, CFG.image, tmp / "hf_vlm", chat_template=read_chat_template(backbone))
    return vlm, tok, out


def test_folder_reads_back_through_the_projects_readers(exported):
    """contract: the hf_vlm folder holds the same VLM (config and every tensor), the same tokenizer
    (Alpamayo's ids), the backbone's chat template and our image-processor settings."""
    vlm, tok, out = exported
    config = json.loads((out / "config.json").read_text())
    assert VLMConfig.from_hf(config) == CFG.vlm
    assert config["text_config"]["rope_scaling"]["mrope_section"] == list(CFG.vlm.text.mrope_section)
    assert config["text_config"]["rope_scaling"]["mrope_interleaved"] is True
    back = load_vlm(out)
    ours = vlm.state_dict()
    assert list(back.state_dict()) == list(ours)
    assert all(torch.equal(v, ours[k]) for k, v in back.state_dict().items())
    assert load_alpamayo_tokenizer(out, CFG).get_vocab() == tok.get_vocab()
    tok_cfg = json.loads((out / "tokenizer_config.json").read_text())
    assert tok_cfg["chat_template"] == (out / "chat_template.jinja").read_text()
    assert "<|im_start|>" in tok_cfg["chat_template"] and tok_cfg["eos_token"] == "<|im_end|>"
    assert {t["content"] for t in tok_cfg["added_tokens_decoder"].values()} >= {"<|cot_start|>", "<i0>"}
    proc = json.loads((out / "preprocessor_config.json").read_text())
    v = CFG.vlm.vision
    assert (proc["patch_size"], proc["merge_size"]) == (v.patch_size, v.spatial_merge_size)
    assert proc["temporal_patch_size"] == v.temporal_patch_size
    assert proc["size"] == {"shortest_edge": CFG.image.min_pixels, "longest_edge": CFG.image.max_pixels}
    assert (proc["image_mean"], proc["image_std"]) == (list(CFG.image.image_mean), list(CFG.image.image_std))


def test_read_chat_template_names_the_folder_without_one(tmp_path):
    """contract: a backbone folder without a chat template is refused naming the folder and the files
    looked in, before any hf_vlm file is written."""
    with pytest.raises(FileNotFoundError, match=f"{tmp_path}: no chat template.*tokenizer_config"):
        read_chat_template(tmp_path)


def alpamayo_messages(n_images, frames, n_history):
    """NVIDIA's ``helper.create_message``: system prompt; the images, the history pads and the
    instruction; the assistant turn opened at <|cot_start|>."""
    history = "<|traj_history_start|>" + "<|traj_history|>" * n_history + "<|traj_history_end|>"
    return [
        {"role": "system", "content": [{"type": "text", "text": SYSTEM_PROMPT}]},
        {
            "role": "user",
            "content": [{"type": "image", "image": frames[i]} for i in range(n_images)]
            + [{"type": "text", "text": history + INSTRUCTION}],
        },
        {"role": "assistant", "content": [{"type": "text", "text": "<|cot_start|>"}]},
    ]


def test_transformers_opens_it_with_our_prompt_pixels_and_logits(exported):
    """contract: AutoProcessor on the folder renders Alpamayo's prompt (chat template, image pads
    expanded) to our PromptBuilder's ids and our pixel_values / image_grid_thw, and
    Qwen3VLForConditionalGeneration.from_pretrained gives our logits to 1e-4 (fp32)."""
    pytest.importorskip("transformers")
    from transformers import Qwen3VLForConditionalGeneration

    vlm, tok, out = exported
    processor = open_processor(out)
    w = CFG.window
    n_images, n_history = len(w.cameras) * w.num_frames, 3 * w.num_history_steps
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (n_images, w.image_height, w.image_width, 3), dtype=np.uint8)
    ids = TokenIds.from_config(CFG.tokens)
    history = (ids.hist_token_start + rng.integers(0, ids.num_history_bins, n_history)).tolist()

    text = processor.apply_chat_template(
        alpamayo_messages(n_images, frames, n_history), tokenize=False, continue_final_message=True
    )
    enc = processor(text=[text], images=list(frames), return_tensors="pt")
    per_image = num_image_tokens(w.image_height, w.image_width, CFG.image, CFG.vlm.vision)
    layout = PromptBuilder(tok, CFG).build(per_image, history)
    hf_ids = enc["input_ids"].clone()
    pads = hf_ids == ids["traj_history"]  # NVIDIA's fuse_traj_tokens writes the history codes there
    assert int(pads.sum()) == n_history
    hf_ids[pads] = torch.tensor(history)
    assert hf_ids[0].tolist() == layout.input_ids

    pixel_values, grid = preprocess_images(frames, CFG.image, CFG.vlm.vision)
    assert torch.equal(enc["image_grid_thw"], grid)
    assert (enc["pixel_values"] - pixel_values).abs().max().item() < 1e-6

    hf = Qwen3VLForConditionalGeneration.from_pretrained(out, attn_implementation="sdpa").eval()
    assert hf.dtype == torch.float32  # the tiny model's rope positions barely tell sections apart: read it
    assert hf.config.text_config.rope_parameters["mrope_section"] == list(CFG.vlm.text.mrope_section)
    with torch.no_grad():
        ref = hf(
            input_ids=hf_ids,
            attention_mask=enc["attention_mask"],
            pixel_values=enc["pixel_values"],
            image_grid_thw=enc["image_grid_thw"],
            mm_token_type_ids=enc["mm_token_type_ids"],
        ).logits
        got = vlm(hf_ids, pixel_values, grid, attention_mask=enc["attention_mask"]).logits
    diff = (got - ref).abs().max().item()
    assert diff < ATOL, diff


def test_processor_smart_resizes_like_ours(exported):
    """contract: a frame of another size gets our smart-resized grid from the folder's image processor,
    and pixels within a few uint8 levels of ours (PIL's bicubic against torch's antialiased one)."""
    pytest.importorskip("transformers")
    _, _, out = exported
    processor = open_processor(out)
    frame = np.random.default_rng(1).integers(0, 256, (1, 80, 112, 3), dtype=np.uint8)
    enc = processor.image_processor(images=list(frame), return_tensors="pt")
    pixel_values, grid = preprocess_images(frame, CFG.image, CFG.vlm.vision)
    assert torch.equal(enc["image_grid_thw"], grid) and tuple(grid[0].tolist()) != (1, 8, 8)
    levels = (enc["pixel_values"] - pixel_values).abs().max().item() * CFG.image.image_std[0] * 255
    assert levels < 4, levels


def test_export_flag_is_typed(tmp_path):
    """contract: export.hf_vlm is a bool in sft's schema: another value is refused naming the key."""
    from helpers.jobs import compose_job

    from flashdrive_train.schema import ConfigError, validate

    with pytest.raises(ConfigError, match="export.hf_vlm='maybe'"):
        validate(compose_job("sft", tmp_path, "export.hf_vlm=maybe"), "sft")


@pytest.mark.slow
def test_writing_needs_no_transformers(tmp_path):
    """contract: the package writes the hf_vlm folder with transformers unimportable (a dev dependency
    only) and never imports it."""
    code = (
        "import sys; sys.modules['transformers'] = None\n"
        "from flashdrive_train.model.hf_vlm import read_chat_template, write_hf_vlm\n"
        "from flashdrive_train.model.presets import load_preset\n"
        "from flashdrive_train.model.tokenizer import load_alpamayo_tokenizer\n"
        "from flashdrive_train.data.world.tokenizer import write_tiny_backbone_tokenizer\n"
        "from flashdrive_train.model.vlm import VLM\n"
        "cfg = load_preset('tiny')\n"
        f"b = write_tiny_backbone_tokenizer({str(tmp_path / 'b')!r}, None, cfg.tokens.base_vocab_size)\n"
        "tok = load_alpamayo_tokenizer(b, cfg)\n"
        f"write_hf_vlm(VLM(cfg.vlm), tok, cfg.image, {str(tmp_path / 'hf')!r}, "
        "chat_template=read_chat_template(b))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1], timeout=120)
    assert (tmp_path / "hf" / "model.safetensors").is_file()


def test_refuses_a_tokenizer_whose_vision_ids_are_not_the_models(exported, tmp_path, monkeypatch):
    """contract: a tokenizer whose <|image_pad|> id is not the config's image_token_id (the processor
    would expand pads the model never fills) is refused naming both ids, and nothing is written."""
    vlm, tok, _ = exported
    monkeypatch.setattr(vlm, "cfg", dataclasses.replace(CFG.vlm, image_token_id=CFG.vlm.video_token_id))
    with pytest.raises(ValueError, match=r"<\|image_pad\|> at id 5, the model config 6"):
        write_hf_vlm(vlm, tok, CFG.image, tmp_path / "hf", chat_template="")
    assert not (tmp_path / "hf").exists()
