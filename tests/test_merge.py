"""The ``merge`` job: base + a streaming_ft overlay as one release-layout checkpoint, and the base's VLM
as a transformers Qwen3-VL folder, both from a release-shaped base (``helpers.release``)."""

import json
from pathlib import Path

import pytest
import torch
from helpers.exports import write_metadata, write_overlay
from helpers.hf import open_processor
from helpers.models import make_model
from helpers.release import OMITTED_IN_1_5, write_release
from hydra import compose, initialize_config_dir
from safetensors.torch import load_file

from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.jobs import merge
from flashdrive_train.model import load_vla, save_vla
from flashdrive_train.model.loading import CheckpointMismatchError
from flashdrive_train.model.tokens import TokenIds
from flashdrive_train.model.vla import EXPERT_PARTS
from flashdrive_train.paths import CONF_DIR
from flashdrive_train.schema import ConfigError, validate

INDEX = "model.safetensors.index.json"


def merge_cfg(tmp_path, *overrides):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(
            "merge",
            overrides=[f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/run", *overrides],
        )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 1.5 release (5 bf16 shards, the non-persistent buffers left out) and an overlay of it whose
    action head differs from the release's in every tensor."""
    root = tmp_path_factory.mktemp("merge")
    release = write_release(root, "alpamayo1_5")
    model = load_vla(release.checkpoint, backbone=release.backbone)
    torch.manual_seed(1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.split(".", 1)[0] in EXPERT_PARTS:
                p.add_(0.01 * torch.randn_like(p))
    return release, write_overlay(model, release.checkpoint, root / "ft")


def shards(folder):
    index = json.loads((folder / INDEX).read_text())
    tensors = {}
    for name in sorted(set(index["weight_map"].values())):
        tensors |= load_file(str(folder / name))
    return index, tensors


def test_merged_checkpoint_is_base_plus_overlay_in_the_release_layout(trained, tmp_path):
    """contract: every tensor of the merged checkpoint is the overlay's (rounded to the release's
    bf16) where the overlay has it and the base's byte for byte elsewhere, in the base's shards and
    index, beside the base's config.json; load_vla reads it as base + overlay; metadata.json names
    the base, the overlay and the base's fingerprint."""
    release, ft = trained
    backbone = f"backbone={release.backbone}"
    result = merge.run(merge_cfg(tmp_path, f"base={release.checkpoint}", backbone, f"streaming_ft={ft}"))
    out = tmp_path / "run" / "export"
    assert result["checkpoint"] == str(out) and out.is_symlink() and result["hf_vlm"] is None
    base_index, base = shards(release.checkpoint)
    index, merged = shards(out)
    assert index["weight_map"] == base_index["weight_map"] and len(set(index["weight_map"].values())) == 5
    assert index["metadata"]["total_size"] == sum(t.numel() * t.element_size() for t in merged.values())
    assert (out / "config.json").read_bytes() == (release.checkpoint / "config.json").read_bytes()
    overlay = load_file(str(ft / "model.safetensors"))
    assert set(merged) == set(base) and set(overlay) - set(base) <= set(OMITTED_IN_1_5)
    taken = [k for k in merged if k in overlay]
    assert result["from_overlay"] == len(taken) > 0
    for k, t in merged.items():
        want = overlay[k].to(torch.bfloat16) if k in overlay else base[k]
        assert t.dtype == base[k].dtype == torch.bfloat16 and torch.equal(t, want), k
    assert any(not torch.equal(overlay[k].to(torch.bfloat16), base[k]) for k in taken)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["job"] == "merge" and meta["parent_checkpoint"] == str(release.checkpoint)
    assert meta["streaming_ft"] == str(ft) and meta["base_fingerprint"].startswith("fdfp1:")
    assert meta["streaming_ft_metadata"]["base_fingerprint"] == meta["base_fingerprint"]

    loaded = load_vla(out, backbone=release.backbone).state_dict()
    overlaid = load_vla(release.checkpoint, overlay=ft, backbone=release.backbone).state_dict()
    assert set(loaded) == set(overlaid)
    for k, t in loaded.items():  # the buffers 1.5 leaves out are rebuilt from the config on both sides
        want = overlaid[k] if k in OMITTED_IN_1_5 else overlaid[k].to(torch.bfloat16).to(t.dtype)
        assert torch.equal(t, want), k


def test_merge_refuses_what_it_cannot_write(trained, tmp_path):
    """contract: nothing to write, an overlay recorded against another base, or a dtype other than
    the two it writes are refused by name before any file is written."""
    release, ft = trained
    base, backbone = f"base={release.checkpoint}", f"backbone={release.backbone}"
    with pytest.raises(ValueError, match="nothing to write.*streaming_ft=<export>.*hf_vlm=true"):
        merge.run(merge_cfg(tmp_path / "a", base, backbone))
    with pytest.raises(ValueError, match="base=<checkpoint dir> is required"):
        merge.run(merge_cfg(tmp_path / "b", f"streaming_ft={ft}"))
    with pytest.raises(ConfigError, match="dtype='float16'"):
        validate(merge_cfg(tmp_path / "c", base, "dtype=float16"), "merge")
    (tmp_path / "other").mkdir()
    other = write_metadata(tmp_path / "other", "streaming_ft", None)
    for f in ("config.json", "model.safetensors"):
        (other / f).write_bytes((ft / f).read_bytes())
    meta = json.loads((other / "metadata.json").read_text())
    (other / "metadata.json").write_text(json.dumps({**meta, "base_fingerprint": "fdfp1:" + "0" * 32}))
    with pytest.raises(CheckpointMismatchError, match="streaming_ft="):
        merge.run(merge_cfg(tmp_path / "d", base, backbone, f"streaming_ft={other}"))
    assert not (tmp_path / "d" / "run" / "exports").exists()


def test_hf_vlm_of_a_release_opens_in_transformers(trained, tmp_path):
    """contract: `merge base=<release> hf_vlm=true` writes the release's VLM as a folder that
    transformers' Qwen3VLForConditionalGeneration and AutoProcessor open: the same weights, the
    tokenizer with Alpamayo's ids, and the logits of our VLM on the same ids (fp32)."""
    transformers = pytest.importorskip("transformers")
    release, _ = trained
    base, backbone = f"base={release.checkpoint}", f"backbone={release.backbone}"
    result = merge.run(merge_cfg(tmp_path, base, backbone, "hf_vlm=true", "dtype=float32"))
    out = tmp_path / "run" / "export" / "hf_vlm"
    assert result["hf_vlm"] == str(out) and result["checkpoint"] is None
    assert not (out.parent / "config.json").exists()  # no merged checkpoint without an overlay
    ours = load_vla(release.checkpoint, backbone=release.backbone).vlm.eval()
    hf = transformers.Qwen3VLForConditionalGeneration.from_pretrained(out, attn_implementation="sdpa").eval()
    theirs = hf.state_dict()
    for k, v in ours.state_dict().items():
        assert torch.equal(theirs[k], v), k
    processor = open_processor(out)
    cot_start = TokenIds.from_config(release.model.cfg.tokens)["cot_start"]
    assert processor.tokenizer.convert_tokens_to_ids("<|cot_start|>") == cot_start
    ids = torch.tensor([list(range(20, 80, 7))])  # text ids (no vision token: they need an image)
    with torch.no_grad():
        diff = (hf(input_ids=ids).logits - ours(ids).logits).abs().max().item()
    assert diff < 1e-4, diff


def test_hf_vlm_of_a_project_checkpoint_opens_in_transformers(tmp_path):
    """contract: a checkpoint of this project (config.json inlining vlm_config, tokenizer.json beside
    the weights, as sft exports it) gives its VLM too, with the tiny backbone's ChatML template."""
    transformers = pytest.importorskip("transformers")
    model = make_model(layers=1)
    base = save_vla(model, tmp_path / "base")
    build_tiny_tokenizer(model.cfg).save(str(base / "tokenizer.json"))
    result = merge.run(merge_cfg(tmp_path, f"base={base}", "hf_vlm=true", "dtype=float32"))
    out = Path(result["hf_vlm"])
    hf = transformers.Qwen3VLForConditionalGeneration.from_pretrained(out).eval()
    theirs = hf.state_dict()
    assert all(torch.equal(theirs[k], v) for k, v in model.vlm.state_dict().items())
    processor = open_processor(out)
    assert "<|im_start|>" in processor.chat_template
