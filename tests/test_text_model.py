"""Text decoder, mRoPE, position index and KV cache against transformers' Qwen3-VL."""

import copy

import pytest
import torch
from transformers import DynamicCache, Qwen3VLConfig, Qwen3VLTextConfig
from transformers.models.qwen3_vl.modeling_qwen3_vl import (
    Qwen3VLModel,
    Qwen3VLTextModel,
    Qwen3VLTextRotaryEmbedding,
)

from flashdrive_train.model.config import TextConfig, VisionConfig, VLMConfig
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.rope import MRoPE, apply_rope, get_rope_index
from flashdrive_train.model.text import TextModel, causal_mask

ATOL = 1e-5

CONFIGS = {
    "gqa": TextConfig(
        vocab_size=97,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,
        mrope_section=(4, 2, 2),
        rope_theta=10_000.0,
    ),
    "mqa_wide_hw": TextConfig(
        vocab_size=97,
        hidden_size=48,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=6,
        num_key_value_heads=1,
        head_dim=24,
        mrope_section=(2, 5, 5),
        rope_theta=5_000_000.0,
    ),
    "mha": TextConfig(
        vocab_size=97,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        head_dim=16,
        mrope_section=(6, 1, 1),
        rope_theta=1_000.0,
    ),
}


def hf_text_config(cfg: TextConfig) -> Qwen3VLTextConfig:
    vision = VisionConfig(
        depth=1,
        hidden_size=16,
        intermediate_size=16,
        num_heads=1,
        out_hidden_size=cfg.hidden_size,
        num_position_embeddings=16,
        deepstack_visual_indexes=(0,),
    )
    d = VLMConfig(text=cfg, vision=vision).to_hf()["text_config"]
    return Qwen3VLTextConfig(**d, attn_implementation="sdpa")


def randomize_(model: torch.nn.Module) -> None:
    """Larger-than-init weights and non-unit norms, so a wrong op cannot hide in tiny activations."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight"):
                p.copy_(1 + 0.2 * torch.randn_like(p))
            else:
                p.normal_(0, 0.1)


def pair(cfg: TextConfig) -> tuple[Qwen3VLTextModel, TextModel]:
    hf = Qwen3VLTextModel(hf_text_config(cfg)).eval()
    randomize_(hf)
    ours = TextModel(cfg).eval()
    ours.load_state_dict(hf.state_dict(), strict=True)
    return hf, ours


def random_positions(B: int, T: int) -> torch.Tensor:
    """Monotone-ish 3-axis positions with distinct T/H/W values, like a prompt with images."""
    base = torch.arange(T).expand(3, B, T).clone()
    return base + torch.randint(0, 5, (3, B, T))


def append(model: TextModel, ids: torch.Tensor, cache: KVCache, **kw) -> torch.Tensor:
    """The last hidden state of ``ids`` appended to ``cache``: the prefill of an empty cache, else an
    extend (as ``VLM.forward`` chooses)."""
    run = model.prefill if cache.length == 0 else model.extend
    return run(model.embed_tokens(ids), cache=cache, **kw).last_hidden_state


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a - b).abs().max().item()


@pytest.mark.parametrize("name", list(CONFIGS))
def test_text_model_matches_transformers(name):
    cfg = CONFIGS[name]
    hf, ours = pair(cfg)
    B, T = 2, 11
    ids = torch.randint(0, cfg.vocab_size, (B, T))
    pos = random_positions(B, T)
    visual = torch.zeros(B, T, dtype=torch.bool)
    visual[0, 2:6] = visual[1, 5:8] = True
    feats = [torch.randn(int(visual.sum()), cfg.hidden_size) for _ in range(2)]
    with torch.no_grad():
        ref = hf(
            input_ids=ids,
            position_ids=pos,
            visual_pos_masks=visual,
            deepstack_visual_embeds=feats,
            output_hidden_states=True,
        )
        out = ours.prefill(
            ours.embed_tokens(ids), position_ids=pos, deepstack=(visual, feats), output_hidden_states=True
        )
    assert max_diff(out.last_hidden_state, ref.last_hidden_state) < ATOL
    assert len(out.hidden_states) == len(ref.hidden_states) == cfg.num_hidden_layers + 1
    for a, b in zip(out.hidden_states, ref.hidden_states, strict=True):
        assert max_diff(a, b) < ATOL


def test_bf16_matches_transformers_bit_for_bit():
    """transformers built in bf16 (as from_pretrained does) keeps its rotary frequencies in fp32; so do
    we (none are stored), and every op rounds in the same order."""
    cfg = CONFIGS["gqa"]
    hf32, ours = pair(cfg)
    torch.set_default_dtype(torch.bfloat16)  # restored by conftest
    hf = Qwen3VLTextModel(hf_text_config(cfg)).eval()
    hf.load_state_dict(hf32.state_dict())
    assert hf.rotary_emb.inv_freq.dtype == torch.float32
    ours = ours.to(torch.bfloat16)
    ids = torch.randint(0, cfg.vocab_size, (2, 11))
    pos = random_positions(2, 11)
    with torch.no_grad():
        ref = hf(input_ids=ids, position_ids=pos).last_hidden_state
        out = ours.prefill(ours.embed_tokens(ids), position_ids=pos).last_hidden_state
    assert out.dtype == torch.bfloat16 and torch.equal(out, ref)


def test_left_padded_batch_matches_transformers_and_has_no_nan():
    cfg = CONFIGS["gqa"]
    hf, ours = pair(cfg)
    B, T = 3, 9
    ids = torch.randint(0, cfg.vocab_size, (B, T))
    pad = torch.ones(B, T, dtype=torch.long)
    pad[0, :3] = 0
    pad[2, :5] = 0
    pos = (pad.cumsum(-1) - 1).clamp(min=0).expand(3, B, T)
    with torch.no_grad():
        ref = hf(input_ids=ids, attention_mask=pad, position_ids=pos).last_hidden_state
        mask = causal_mask(torch.arange(T), T, key_padding=pad)
        out = ours.prefill(ours.embed_tokens(ids), position_ids=pos, attention_mask=mask).last_hidden_state
    assert not out.isnan().any()
    # every row, padding included: a padding query sees no key, so its attention output is 0 in both
    assert max_diff(out, ref) < ATOL


@pytest.mark.parametrize("name", list(CONFIGS))
def test_mrope_matches_transformers(name):
    cfg = CONFIGS[name]
    pos = torch.randint(0, 4000, (3, 2, 17))
    x = torch.zeros(1)
    ref_cos, ref_sin = Qwen3VLTextRotaryEmbedding(hf_text_config(cfg))(x, pos)
    cos, sin = MRoPE(cfg)(pos)
    assert cos.dtype == sin.dtype == torch.float32 and cos.shape == (2, 17, cfg.head_dim)
    assert torch.equal(cos, ref_cos) and torch.equal(sin, ref_sin)


def _image_prompt(layout, cfg: VLMConfig, T: int) -> list[int]:
    """layout: text lengths (int) and image grids ((t, h, w)); left-padded to T with 0."""
    ids = []
    for item in layout:
        if isinstance(item, int):
            ids += torch.randint(1, 50, (item,)).tolist()
        else:
            t, h, w = item
            n = t * h * w // cfg.vision.spatial_merge_size**2
            ids += [cfg.vision_start_token_id] + [cfg.image_token_id] * n + [cfg.vision_end_token_id]
    assert len(ids) < T
    return [0] * (T - len(ids)) + ids


def test_get_rope_index_matches_transformers():
    vision = VisionConfig(
        depth=1,
        hidden_size=16,
        intermediate_size=16,
        num_heads=1,
        out_hidden_size=64,
        num_position_embeddings=16,
        deepstack_visual_indexes=(0,),
    )
    vlm = VLMConfig(
        text=CONFIGS["gqa"],
        vision=vision,
        image_token_id=90,
        video_token_id=91,
        vision_start_token_id=92,
        vision_end_token_id=93,
    )
    merge = vlm.vision.spatial_merge_size
    rows = [
        [3, (1, 4, 6), 2, (1, 2, 2), 4],
        [5, (1, 8, 4), (1, 4, 4), 1],  # two images back to back
        [2, (1, 2, 10), 3],
    ]
    T = 40
    ids = torch.tensor([_image_prompt(r, vlm, T) for r in rows])
    mask = (ids != 0).long()
    grids = torch.tensor([g for r in rows for g in r if not isinstance(g, int)])
    hf = Qwen3VLModel._from_config(Qwen3VLConfig(**vlm.to_hf()))
    kw = dict(
        image_token_id=vlm.image_token_id,
        vision_start_token_id=vlm.vision_start_token_id,
        spatial_merge_size=merge,
    )
    ref_pos, ref_delta = hf.get_rope_index(
        ids, mm_token_type_ids=(ids == vlm.image_token_id).int(), image_grid_thw=grids, attention_mask=mask
    )
    pos, delta = get_rope_index(ids, grids, mask, **kw)
    assert torch.equal(pos, ref_pos) and torch.equal(delta, ref_delta.view(-1, 1))
    assert pos.shape == (3, 3, T) and delta.shape == (3, 1)

    # no padding, text only
    text = torch.randint(1, 50, (2, 7))
    pos, delta = get_rope_index(text, None, None, **kw)
    assert torch.equal(pos, torch.arange(7).expand(3, 2, 7)) and delta.eq(0).all()

    video = torch.tensor([[1, vlm.vision_start_token_id, vlm.video_token_id, vlm.vision_end_token_id]])
    with pytest.raises(NotImplementedError, match="videos"):
        get_rope_index(video, None, None, **kw)
    with pytest.raises(ValueError, match="image_grid_thw"):
        get_rope_index(ids, grids[:-1], mask, **kw)


# ---- KV cache ----------------------------------------------------------------------------------


@pytest.mark.parametrize("pre_rope", [False, True])
def test_incremental_decode_equals_full_forward(pre_rope):
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    B, T = 2, 12
    ids = torch.randint(0, cfg.vocab_size, (B, T))
    pos = random_positions(B, T)
    with torch.no_grad():
        full = ours.prefill(ours.embed_tokens(ids), position_ids=pos).last_hidden_state
        cache = KVCache(cfg.num_hidden_layers, T, pre_rope=pre_rope)
        chunks = [(0, 5), (5, 6), (6, 9), (9, 10), (10, 12)]  # prefill, single tokens, multi-token chunks
        outs = [append(ours, ids[:, a:b], cache, position_ids=pos[..., a:b]) for a, b in chunks]
    assert cache.length == T and torch.equal(cache.positions, pos)
    assert all(k.shape == (B, cfg.num_key_value_heads, T, cfg.head_dim) for k in cache.keys)
    assert max_diff(torch.cat(outs, 1), full) < ATOL


def test_default_positions_continue_after_cache():
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (2, 8))
    pos = random_positions(2, 5)
    cont = pos.amax(dim=(0, 2))[:, None] + 1 + torch.arange(3)
    with torch.no_grad():
        full = ours.prefill(
            ours.embed_tokens(ids), position_ids=torch.cat((pos, cont.expand(3, 2, 3)), -1)
        ).last_hidden_state
        cache = KVCache(cfg.num_hidden_layers, 8)
        ours.prefill(ours.embed_tokens(ids[:, :5]), position_ids=pos, cache=cache)
        tail = ours.extend(ours.embed_tokens(ids[:, 5:]), cache=cache).last_hidden_state
    assert max_diff(tail, full[:, 5:]) < ATOL


def test_pre_rope_cache_equals_post_rope_cache():
    cfg = CONFIGS["mqa_wide_hw"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (2, 10))
    pos = random_positions(2, 10)
    caches = {p: KVCache(cfg.num_hidden_layers, 10, pre_rope=p) for p in (False, True)}
    with torch.no_grad():
        outs = {
            p: [
                append(ours, ids[:, a:b], c, position_ids=pos[..., a:b]) for a, b in ((0, 7), (7, 8), (8, 10))
            ]
            for p, c in caches.items()
        }
    for a, b in zip(outs[False], outs[True], strict=True):
        assert max_diff(a, b) < 1e-5
    # the stored keys differ exactly by the rotation
    cos, sin = ours.rotary_emb(pos)
    for post, pre in zip(caches[False].keys, caches[True].keys, strict=True):
        assert max_diff(apply_rope(pre, cos, sin), post) < 1e-5


def test_rerotated_pre_rope_keys_equal_keys_computed_at_new_positions():
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (2, 9))
    old, new = random_positions(2, 9), random_positions(2, 9) + 100
    pre, post = KVCache(cfg.num_hidden_layers, 9, pre_rope=True), KVCache(cfg.num_hidden_layers, 9)
    with torch.no_grad():
        ours.prefill(ours.embed_tokens(ids), position_ids=old, cache=pre)
        ours.prefill(ours.embed_tokens(ids), position_ids=new, cache=post)
    cos, sin = ours.rotary_emb(new)
    # layer 0's keys depend only on the tokens, so re-rotation is exact up to float rounding
    assert max_diff(apply_rope(pre.keys[0], cos, sin), post.keys[0]) < 1e-6


def test_slot_writes_and_move_equal_full_recompute_with_one_layer():
    """Streaming in miniature: slots keep their positions, a token moved one slot left takes its new
    slot's position, new tokens are written into fixed slots. With one layer this is exact."""
    cfg = TextConfig(**{**CONFIGS["gqa"].__dict__, "num_hidden_layers": 1})
    _, ours = pair(cfg)
    B = 2
    # slots: 0 prompt, 1-2 frames (oldest first), 3 tail; window 1 = [p, f1, f2, q], window 2 = [p, f2, f3, q]
    p, f1, f2, f3, q = (torch.randint(0, cfg.vocab_size, (B, 1)) for _ in range(5))
    pos = random_positions(B, 4)
    with torch.no_grad():
        full = ours.prefill(
            ours.embed_tokens(torch.cat((p, f2, f3, q), 1)), position_ids=pos
        ).last_hidden_state
        cache = KVCache(1, 4, pre_rope=True)
        ours.prefill(ours.embed_tokens(torch.cat((p, f1, f2, q), 1)), position_ids=pos, cache=cache)
        cache.move(torch.tensor([2]), torch.tensor([1]))
        step = ours.overwrite(
            ours.embed_tokens(torch.cat((f3, q), 1)),
            cache=cache,
            slots=torch.tensor([2, 3]),
            position_ids=pos[..., 2:],
        ).last_hidden_state
    assert cache.length == 4 and torch.equal(cache.positions, pos)
    assert max_diff(step, full[:, 2:]) < ATOL
    with pytest.raises(ValueError, match="pre_rope"):
        KVCache(1, 1).move(torch.tensor([0]), torch.tensor([1]))


def test_read_without_write_leaves_cache_untouched_and_matches_writing():
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (2, 10))
    pos = random_positions(2, 10)
    for pre_rope in (False, True):
        cache = KVCache(cfg.num_hidden_layers, 10, pre_rope=pre_rope)
        with torch.no_grad():
            ours.prefill(ours.embed_tokens(ids[:, :7]), position_ids=pos[..., :7], cache=cache)
            before = copy.deepcopy(cache)
            # bidirectional among the new tokens, like the action expert
            mask = torch.ones(2, 1, 3, 10, dtype=torch.bool)
            new = ours.embed_tokens(ids[:, 7:])
            read = ours.read(
                new, cache=cache, position_ids=pos[..., 7:], attention_mask=mask
            ).last_hidden_state
            written = ours.extend(new, cache=before, position_ids=pos[..., 7:], attention_mask=mask)
        assert cache.length == 7 and torch.equal(cache.positions, pos[..., :7])
        for k, v, k0, v0 in zip(cache.keys, cache.values, before.keys, before.values, strict=True):
            assert torch.equal(k, k0[:, :, :7]) and torch.equal(v, v0[:, :, :7])
        assert max_diff(read, written.last_hidden_state) < 1e-6


def test_crop_then_redecode():
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (1, 8))
    other = torch.randint(0, cfg.vocab_size, (1, 3))
    pos = random_positions(1, 8)
    with torch.no_grad():
        full = ours.prefill(ours.embed_tokens(ids), position_ids=pos).last_hidden_state
        cache = KVCache(cfg.num_hidden_layers, 8)
        ours.prefill(ours.embed_tokens(torch.cat((ids[:, :5], other), 1)), position_ids=pos, cache=cache)
        cache.crop(5)
        tail = ours.extend(
            ours.embed_tokens(ids[:, 5:]), position_ids=pos[..., 5:], cache=cache
        ).last_hidden_state
    assert cache.length == 8 and max_diff(tail, full[:, 5:]) < ATOL


def test_expert_reading_vlm_cache_matches_transformers():
    """Alpamayo's expert: a Qwen3-VL text model without embeddings, wider q-heads budget, same KV
    heads and head_dim, attending over the VLM's layer-i cache plus its own tokens (bidirectional)."""
    cfg = CONFIGS["gqa"]
    expert_cfg = TextConfig(
        **{**cfg.__dict__, "hidden_size": 32, "intermediate_size": 48, "num_attention_heads": 2}
    )
    hf_vlm, vlm = pair(cfg)
    hf_exp = Qwen3VLTextModel(hf_text_config(expert_cfg)).eval()
    randomize_(hf_exp)
    del hf_exp.embed_tokens
    expert = TextModel(expert_cfg, with_embeddings=False).eval()
    expert.load_state_dict(hf_exp.state_dict(), strict=True)

    B, P, N = 2, 9, 4
    ids = torch.randint(0, cfg.vocab_size, (B, P))
    pos = random_positions(B, P)
    x = torch.randn(B, N, expert_cfg.hidden_size)
    x_pos = (pos.amax(dim=(0, 2))[:, None] + 1 + torch.arange(N)).expand(3, B, N)
    mask = torch.ones(B, 1, N, P + N, dtype=torch.bool)
    mask[0, :, :, 6:P] = False  # a prefix span the expert must not see
    with torch.no_grad():
        hf_cache = DynamicCache(config=hf_vlm.config)
        hf_vlm(input_ids=ids, position_ids=pos, cache=hf_cache, use_cache=True)
        ref = hf_exp(
            inputs_embeds=x, position_ids=x_pos, cache=hf_cache, attention_mask=mask
        ).last_hidden_state
        for pre_rope in (False, True):
            cache = KVCache(cfg.num_hidden_layers, P + N, pre_rope=pre_rope)
            vlm.prefill(vlm.embed_tokens(ids), position_ids=pos, cache=cache)
            out = expert.read(x, cache=cache, position_ids=x_pos, attention_mask=mask)
            assert cache.length == P
            assert max_diff(out.last_hidden_state, ref) < ATOL


# ---- static cache and attention paths ----------------------------------------------------------


def test_appended_and_index_written_cache_give_equal_outputs():
    """The same K/V at the same slots attend alike however they were written: a cache appended chunk
    by chunk, and one whose every slot is overwritten by index in shuffled query order."""
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    B, S = 2, 9
    ids = torch.randint(0, cfg.vocab_size, (B, S + 1))
    pos = random_positions(B, S + 1)
    order = torch.randperm(S)
    appended, indexed = KVCache(cfg.num_hidden_layers, S + 1), KVCache(cfg.num_hidden_layers, S + 1)
    with torch.no_grad():
        out_a = torch.cat(
            [
                append(ours, ids[:, a:b], appended, position_ids=pos[..., a:b])
                for a, b in ((0, 4), (4, 5), (5, 9))
            ],
            1,
        )
        garbage = torch.randint(0, cfg.vocab_size, (B, S))
        ours.prefill(ours.embed_tokens(garbage), position_ids=random_positions(B, S), cache=indexed)
        out_i = ours.overwrite(
            ours.embed_tokens(ids[:, order]), cache=indexed, slots=order, position_ids=pos[..., order]
        ).last_hidden_state
        nxt = [
            ours.extend(ours.embed_tokens(ids[:, S:]), position_ids=pos[..., S:], cache=c).last_hidden_state
            for c in (appended, indexed)
        ]
    assert max_diff(out_i, out_a[:, order]) < ATOL
    assert max_diff(nxt[0], nxt[1]) < ATOL
    assert appended.length == indexed.length == S + 1 and torch.equal(appended.positions, indexed.positions)
    for a, b in zip(appended.keys + appended.values, indexed.keys + indexed.values, strict=True):
        assert max_diff(a, b) < ATOL


def test_static_cache_writes_in_place_and_reads_views():
    """Decode, crop, slot writes, moves and the expert's scratch reads never reallocate: every read is
    a view of buffers allocated once, by the first write."""
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (1, 12))
    cache = KVCache(cfg.num_hidden_layers, 16, pre_rope=True)
    with torch.no_grad():
        emb = ours.embed_tokens(ids)
        ours.prefill(emb[:, :8], cache=cache)
        ptrs = [t.data_ptr() for t in (*cache.keys, *cache.values, cache.positions)]
        for i in range(8, 11):
            ours.extend(emb[:, i : i + 1], cache=cache)
        cache.crop(9)
        ours.extend(emb[:, 9:12], cache=cache)  # a verify-sized chunk
        cache.move(torch.tensor([2, 3]), torch.tensor([1, 2]))
        ours.overwrite(
            emb[:, 3:5],
            cache=cache,
            slots=torch.tensor([3, 4]),
            position_ids=cache.positions[..., 3:5],
        )
        ours.read(emb[:, :4], cache=cache)  # 4 scratch slots
    assert cache.length == 12 and cache.capacity == 16
    assert [t.data_ptr() for t in (*cache.keys, *cache.values, cache.positions)] == ptrs
    assert all(k.shape == (1, cfg.num_key_value_heads, 12, cfg.head_dim) for k in cache.keys)


def test_a_cache_allocated_up_front_keeps_its_buffers_and_equals_one_allocated_by_its_first_write():
    """The engine's cache (``KVCache.allocate``, before any compiled forward) decodes exactly as a
    lazily allocated one, into the buffers it was given."""
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (1, 11))
    lazy = KVCache(cfg.num_hidden_layers, 16)
    eager = KVCache(cfg.num_hidden_layers, 16).allocate(
        1, cfg.num_key_value_heads, cfg.head_dim, torch.float32, torch.device("cpu")
    )
    ptrs = [t.data_ptr() for t in (*eager._k, *eager._v, eager._pos)]
    with torch.no_grad():
        for cache in (lazy, eager):
            emb = ours.embed_tokens(ids)
            outs = [ours.prefill(emb[:, :8], cache=cache).last_hidden_state]
            outs += [ours.extend(emb[:, i : i + 1], cache=cache).last_hidden_state for i in range(8, 11)]
            cache.outs = outs
    for a, b in zip(lazy.outs, eager.outs, strict=True):
        assert torch.equal(a, b)
    lazy_state, eager_state = (
        (*lazy.keys, *lazy.values, lazy.positions),
        (*eager.keys, *eager.values, eager.positions),
    )
    for a, b in zip(lazy_state, eager_state, strict=True):
        assert torch.equal(a, b)
    assert [t.data_ptr() for t in (*eager._k, *eager._v, eager._pos)] == ptrs


def test_full_cache_fails_naming_the_length():
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    ids = torch.randint(0, cfg.vocab_size, (1, 8))
    cache = KVCache(cfg.num_hidden_layers, 6)
    with torch.no_grad():
        emb = ours.embed_tokens(ids)
        ours.prefill(emb[:, :5], cache=cache)
        with pytest.raises(ValueError, match="cannot append 2 tokens at length 5, capacity 6"):
            ours.extend(emb[:, 5:7], cache=cache)
        with pytest.raises(ValueError, match="cannot read with 3 tokens at length 5, capacity 6"):
            ours.read(emb[:, 5:8], cache=cache)
        ours.extend(emb[:, 5:6], cache=cache)  # the last slot still fits
    assert cache.length == 6
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        KVCache(1, 0)


def test_each_mode_refuses_a_cache_of_the_other_kind():
    """A prefill starts a cache and an extend continues one: either on the other's cache would take
    the wrong mask path, so each names the mode to use."""
    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    emb = ours.embed_tokens(torch.randint(0, cfg.vocab_size, (1, 4)))
    cache = KVCache(cfg.num_hidden_layers, 8)
    with torch.no_grad():
        with pytest.raises(ValueError, match="an empty one takes prefill"):
            ours.extend(emb, cache=cache)
        ours.prefill(emb, cache=cache)
        with pytest.raises(ValueError, match="prefill needs an empty cache, got one of length 4; use extend"):
            ours.prefill(emb, cache=cache)
    assert cache.length == 4


def _reference_attention(q, k, v, allowed):
    """Softmax attention with the KV heads copied out and an explicit bool mask [.., T, S]."""
    rep = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(rep, 1), v.repeat_interleave(rep, 1)
    scores = (q @ k.transpose(-1, -2)) / q.shape[-1] ** 0.5
    return scores.masked_fill(~allowed, float("-inf")).softmax(-1) @ v


@pytest.mark.parametrize("path", ["decode", "expert", "prefill", "verify", "slots"])
def test_attention_paths_equal_the_masked_reference(path):
    """Each mask-free (or small-mask) path of ``attention`` with GQA through SDPA equals plain masked
    attention over copied KV heads."""
    from torch.nn.attention.bias import causal_lower_right

    from flashdrive_train.model.text import attention

    g = torch.Generator().manual_seed(0)
    B, H, KV, D, S = 2, 6, 2, 16, 13
    T = {"decode": 1, "expert": 5, "prefill": S, "verify": 4, "slots": 6}[path]
    q, k, v = (torch.randn(B, h, n, D, generator=g) for h, n in ((H, T), (KV, S), (KV, S)))
    q_slots = torch.arange(S - T, S)  # appended queries are the last T keys
    mask, is_causal = None, False
    if path in ("decode", "expert"):
        allowed = torch.ones(T, S, dtype=torch.bool)
    elif path == "prefill":
        is_causal, allowed = True, causal_mask(q_slots, S)[0, 0]
    elif path == "verify":
        mask, allowed = causal_lower_right(T, S), causal_mask(q_slots, S)[0, 0]
    else:  # a streaming step: explicit slots in the middle, the [Q, P] block
        q_slots = torch.tensor([3, 4, 5, 9, 10, 11])
        mask = causal_mask(q_slots, S)
        allowed = mask[0, 0]
    out = attention(q, k, v, mask, is_causal, gqa=True)
    assert max_diff(out, _reference_attention(q, k, v, allowed)) < ATOL


def test_call_sites_pass_only_the_mask_they_need(monkeypatch):
    """Full prefill: plain causal; one decoded token and the expert: no mask; a verify chunk: its own
    [T, S] causal block (on CPU; a CausalBias on CUDA); slot writes: the [Q, P] bool block. KV heads
    are never copied. Each path equals the same forward under an explicit full mask."""
    from flashdrive_train.model import text

    cfg = CONFIGS["gqa"]
    _, ours = pair(cfg)
    calls = []
    real = text.attention

    def spy(q, k, v, mask=None, is_causal=False, gqa=False):
        assert gqa
        kind = "causal" if is_causal else "none" if mask is None else type(mask).__name__
        calls.append((kind, k.shape[1], None if mask is None else tuple(mask.shape)))
        return real(q, k, v, mask, is_causal, gqa)

    ids = torch.randint(0, cfg.vocab_size, (1, 12))
    ones = lambda t, s: torch.ones(1, 1, t, s, dtype=torch.bool)  # noqa: E731
    tri = lambda t, s: causal_mask(torch.arange(s - t, s), s)  # noqa: E731

    def run():
        """(outputs, explicit-mask outputs, kinds) of prefill 8, decode 1, verify 3, slots 2, expert 4."""
        outs, refs, kinds = [], [], []
        for masked in (False, True):
            cache = KVCache(cfg.num_hidden_layers, 16, pre_rope=True)
            calls.clear()
            steps = [
                (ours.prefill, ids[:, :8], dict(attention_mask=tri(8, 8))),
                (ours.extend, ids[:, 8:9], dict(attention_mask=ones(1, 9))),
                (ours.extend, ids[:, 9:12], dict(attention_mask=tri(3, 12))),
                (
                    ours.overwrite,
                    ids[:, 4:6],
                    dict(slots=torch.tensor([4, 5]), attention_mask=causal_mask(torch.tensor([4, 5]), 12)),
                ),
                (ours.read, ids[:, :4], dict(attention_mask=ones(4, 16))),
            ]
            res = []
            for mode, step_ids, s in steps:
                if "slots" in s:
                    s["position_ids"] = cache.positions[..., s["slots"]]
                if not masked:
                    s.pop("attention_mask")
                res.append(mode(ours.embed_tokens(step_ids), cache=cache, **s).last_hidden_state)
            (refs if masked else outs).append(res)
            if not masked:
                kinds = [c[0] for c in calls[:: cfg.num_hidden_layers]]
                assert all(c[1] == cfg.num_key_value_heads for c in calls)  # no copied KV heads
                assert calls[2 * cfg.num_hidden_layers][2] == (1, 1, 3, 12)  # the verify block's own
                assert calls[3 * cfg.num_hidden_layers][2] == (1, 1, 2, 12)  # the [Q, P] block
        return outs[0], refs[0], kinds

    monkeypatch.setattr(text, "attention", spy)
    with torch.no_grad():
        outs, refs, kinds = run()
    assert kinds == ["causal", "none", "Tensor", "Tensor", "none"]
    for a, b in zip(outs, refs, strict=True):
        assert max_diff(a, b) < ATOL
