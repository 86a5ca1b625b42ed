"""The DFlash drafter: parity with the z-lab ``dflash`` package's model class, export round trip."""

import pytest
import torch
from torch import nn

from flashdrive_train.inference.speculative import tapped
from flashdrive_train.model.drafter import (
    Drafter,
    drafter_config_for,
    load_drafter,
    save_drafter,
    spread_layers,
)
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.presets import load_preset
from tests.helpers.models import tiny_inputs, tiny_vla


def tiny_drafter(**kw) -> Drafter:
    cfg = drafter_config_for(load_preset("tiny"), target_layer_ids=[0, 1], **kw)
    torch.manual_seed(0)
    d = Drafter(cfg)
    init_weights(d, std=0.2)
    with torch.no_grad():  # non-trivial norm gains, so a swapped norm shows
        for n, p in d.named_parameters():
            if "norm" in n:
                p.uniform_(0.5, 1.5)
    return d


def test_spread_layers_matches_dflash():
    dflash = pytest.importorskip("dflash.model")
    for n, k in ((36, 5), (36, 1), (28, 3), (12, 3)):
        assert spread_layers(n, k) == dflash.build_target_layer_ids(n, k)
    assert spread_layers(36, 5) == [1, 9, 17, 25, 33]  # SpecForge's Qwen3-8B config
    # a target too shallow to spread over taps all its layers (dflash's formula would give layer -1)
    assert drafter_config_for(load_preset("tiny")).target_layer_ids == [0, 1, 2]


@pytest.mark.parametrize("block", [4, 8, 16])
def test_export_loads_in_dflash_with_identical_block_hidden_states(tmp_path, block):
    dflash = pytest.importorskip("dflash.model")
    d = tiny_drafter(block_size=block).eval()
    save_drafter(d, tmp_path)
    theirs = dflash.DFlashDraftModel.from_pretrained(str(tmp_path), torch_dtype=torch.float32).eval()
    assert theirs.block_size == block and theirs.target_layer_ids == [0, 1]
    assert theirs.mask_token_id == d.cfg.mask_token_id
    g = torch.Generator().manual_seed(1)
    B, C, H = 2, d.cfg.context_len, d.cfg.hidden_size
    target_hidden = torch.randn(B, C, 2 * H, generator=g)
    block_embeds = torch.randn(B, block, H, generator=g)
    with torch.no_grad():
        ours = d(block_embeds, target_hidden)
        # absolute positions, as dflash_generate passes them: RoPE makes the offset irrelevant
        pos = torch.arange(37, 37 + C + block)[None].expand(B, -1)
        ref = theirs(position_ids=pos, noise_embedding=block_embeds, target_hidden=target_hidden)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


class _ServedTarget(nn.Module):
    """Our target as ``dflash_generate`` reads it: ``get_input_embeddings()`` and ``lm_head``."""

    def __init__(self, target) -> None:
        super().__init__()
        self.embed_tokens = target.vlm.model.language_model.embed_tokens
        self.lm_head = target.vlm.lm_head

    def get_input_embeddings(self) -> nn.Embedding:
        return self.embed_tokens


def test_dflash_runtime_drafts_our_logits_from_the_targets_own_tables(tmp_path):
    """contract: z-lab's ``DFlashDraftModel``, loaded from our export by its own ``from_pretrained``,
    drafting one block as ``dflash_generate`` does (the block [anchor, MASK...] embedded by the
    target's table, the tapped target hidden states as context, the target's head through
    ``compute_logits``) gives our drafter's logits to 1e-4 (fp32, tiny)."""
    dflash = pytest.importorskip("dflash.model")
    target = tiny_vla()
    d = tiny_drafter(block_size=8).eval()
    save_drafter(d, tmp_path)
    theirs = dflash.DFlashDraftModel.from_pretrained(str(tmp_path), torch_dtype=torch.float32).eval()
    served = _ServedTarget(target)
    assert theirs.mask_token_id == d.cfg.mask_token_id < served.embed_tokens.num_embeddings
    ids, pixel_values, grid, _ = tiny_inputs(target, batch=1)
    blk, C = d.cfg.block_size, d.cfg.context_len
    with torch.no_grad():
        out = target.vlm(ids, pixel_values, grid, output_hidden_states=True)
        anchor = out.logits[:, -1].argmax(-1)  # the target's token after the prompt
        ctx = tapped(out.hidden_states, d.cfg.target_layer_ids)[:, -C:]
        ours = d.logits(served.embed_tokens, served.lm_head, anchor, ctx)
        # dflash_generate's drafting step, by its own helpers
        block = torch.full((1, blk), theirs.mask_token_id, dtype=torch.long)
        block[:, 0] = anchor
        scale = float(dflash._draft_value(theirs.config, "input_embedding_scale", 1.0))
        noise = dflash._raw_input_embeddings(served, block, scale)
        context = dflash.extract_context_feature(list(out.hidden_states), theirs.target_layer_ids)[:, -C:]
        start = ids.shape[1]
        pos = torch.arange(start - C, start + blk)[None]
        hidden = theirs(target_hidden=context, noise_embedding=noise, position_ids=pos)[:, 1 - blk :]
        ref = theirs.compute_logits(hidden, dflash._output_head(served))
    assert ref.shape == ours.shape == (1, blk - 1, target.cfg.vlm.text.vocab_size)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)


def test_round_trip_and_bad_export(tmp_path):
    d = tiny_drafter()
    save_drafter(d, tmp_path / "ok")
    back = load_drafter(tmp_path / "ok")
    for k, v in d.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    assert back.cfg == d.cfg
    half = load_drafter(tmp_path / "ok", dtype=torch.bfloat16)  # read into bf16, never built in fp32
    for k, v in d.state_dict().items():
        assert torch.equal(half.state_dict()[k], v.to(torch.bfloat16)), k
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text('{"hidden_size": 64}')
    with pytest.raises(ValueError, match="bad/config.json.*dflash_config"):
        load_drafter(tmp_path / "bad")


def test_block_sees_only_its_context_and_itself():
    """Padding context entries are invisible; the block attends to every block position (no causal
    mask): changing the last MASK position changes the first position's output."""
    d = tiny_drafter().eval()
    g = torch.Generator().manual_seed(2)
    C, H, blk = d.cfg.context_len, d.cfg.hidden_size, d.cfg.block_size
    ctx = torch.randn(1, C, 2 * H, generator=g)
    x = torch.randn(1, blk, H, generator=g)
    keep = torch.ones(1, C, dtype=torch.bool)
    keep[:, :3] = False
    with torch.no_grad():
        a = d(x, ctx, keep)
        ctx2 = ctx.clone()
        ctx2[:, :3] = torch.randn(1, 3, 2 * H, generator=g)
        assert torch.equal(a, d(x, ctx2, keep))  # masked context entries do not matter
        assert not torch.allclose(a, d(x, ctx2))  # unmasked, they do
        x2 = x.clone()
        x2[:, -1] += 1.0
        assert not torch.allclose(a[:, 0], d(x2, ctx, keep)[:, 0])  # bidirectional within the block
