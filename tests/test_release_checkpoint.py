"""A checkpoint folder shaped like NVIDIA's release (tests/helpers/release.py) loads through the
release schema alone: the backbone named by vlm_name_or_path is resolved locally, every expert_cfg
key applies, bf16 shards load straight into their dtype, and bad folders fail before any weight is read."""

import dataclasses
import json
import math

import pytest
import torch
from helpers.models import tiny_inputs
from helpers.release import OMITTED_IN_1_5, install_in_hf_cache, release_config_for, write_release
from safetensors import safe_open

from flashdrive_train.model import Base, load_vla
from flashdrive_train.model import checkpoint as ckpt_mod
from flashdrive_train.model.backbone import BackboneNotFoundError
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.loading import CheckpointMismatchError
from flashdrive_train.model.vla import action_positions

TYPES = ["alpamayo_r1", "alpamayo1_5"]


@pytest.fixture(scope="module", params=TYPES)
def release(request, tmp_path_factory):
    return write_release(tmp_path_factory.mktemp(request.param), request.param)


def test_fixture_is_release_shaped(release):
    d = json.loads((release.checkpoint / "config.json").read_text())
    assert "vlm_config" not in d and d["vlm_name_or_path"] == release.hub_id
    assert not list(release.checkpoint.glob("tokenizer*"))
    index = json.loads((release.checkpoint / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert len(shards) == 5 and shards[0] == "model-00001-of-00005.safetensors"
    for name in shards:
        with safe_open(str(release.checkpoint / name), framework="pt") as f:
            assert all(f.get_slice(k).get_dtype() == "BF16" for k in f.keys())
    assert set(OMITTED_IN_1_5).isdisjoint(index["weight_map"]) == (d["model_type"] == "alpamayo1_5")
    for f in ("config.json", "tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        assert (release.backbone / f).is_file()


def test_release_parses_from_its_backbone(release):
    cfg = Base.resolve(release.checkpoint, backbone=release.backbone).vla_config
    want = release.model.cfg
    assert cfg.vlm == want.vlm and cfg.tokens == want.tokens
    assert cfg.expert == dataclasses.replace(want.expert, dtype="bfloat16")  # the release's expert_cfg.dtype
    assert cfg.action_in_proj == want.action_in_proj and cfg.action_space == want.action_space
    assert (cfg.image.min_pixels, cfg.image.image_mean) == (want.image.min_pixels, want.image.image_mean)


def _outputs(model, inputs):
    input_ids, pv, grid, layouts = inputs
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        logits = model.vlm(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid, cache=cache).logits
    tfs = torch.tensor([lay.traj_future_start for lay in layouts])
    pos = action_positions(cache.positions, tfs, model.n_waypoints)
    noise = torch.randn(len(layouts), model.n_waypoints, 2, generator=torch.Generator().manual_seed(3))
    visible = torch.ones(input_ids.shape, dtype=torch.bool)
    return logits, model.sample_actions(cache, pos, visible, num_steps=4, noise=noise)


def test_fp32_load_equals_the_written_weights_and_buffers_as_keep_same_dtype_gives_them(release):
    model = load_vla(release.checkpoint, backbone=release.backbone).eval()
    src = release.model.state_dict()
    got = model.state_dict()
    assert got.keys() == src.keys()
    r1 = release.config["model_type"] == "alpamayo_r1"
    for k, v in src.items():
        assert got[k].dtype == torch.float32, k
        if r1 or k not in OMITTED_IN_1_5:
            assert torch.equal(got[k], v.to(torch.bfloat16).float()), k
    if not r1:  # rebuilt: frequencies rounded to the expert's bf16 (keep_same_dtype), statistics exact
        f = model.cfg.action_in_proj.num_fourier_feats // 2
        freqs = torch.logspace(0, math.log10(model.cfg.action_in_proj.max_freq), f)[None]
        assert torch.equal(
            got["action_in_proj.timestep_fourier_encoder.freqs"], freqs.to(torch.bfloat16).float()
        )
        assert not torch.equal(freqs.to(torch.bfloat16).float(), freqs)  # the rounding is visible
        assert got["action_space.accel_std"].item() == torch.tensor(model.cfg.action_space.accel_std).item()
    # and the same model as the written one with its weights rounded the same way
    ref = type(release.model)(release.model.cfg).eval()
    ref.load_state_dict({k: v for k, v in got.items()})
    inputs = tiny_inputs(ref, batch=2, seed=4)
    for w, g in zip(_outputs(ref, inputs), _outputs(model, inputs), strict=True):
        assert torch.equal(w, g)


def test_bf16_load_keeps_fp32_masters_of_trained_parts(release):
    trained = ("expert", "action_in_proj", "action_out_proj")
    model = load_vla(release.checkpoint, backbone=release.backbone, dtype="bfloat16", keep_fp32=trained)
    for name, p in model.named_parameters():
        want = torch.float32 if name.split(".")[0] in trained else torch.bfloat16
        assert p.dtype == want, name
    assert not any(t.is_meta for t in model.state_dict().values())
    src = release.model.state_dict()
    w = "vlm.model.language_model.layers.0.mlp.up_proj.weight"
    assert torch.equal(model.state_dict()[w], src[w].to(torch.bfloat16))


def test_backbone_from_the_hugging_face_cache(release, tmp_path, monkeypatch):
    from huggingface_hub import constants

    install_in_hf_cache(release.backbone, tmp_path / "hub", release.hub_id)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    cfg = Base.resolve(release.checkpoint).vla_config  # no backbone option: found by its hub id in the cache
    assert cfg == Base.resolve(release.checkpoint, backbone=release.backbone).vla_config


def test_no_backbone_anywhere_is_one_error_naming_where_it_looked(release, tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty-hub"))
    with pytest.raises(BackboneNotFoundError) as err:
        load_vla(release.checkpoint)
    msg = str(err.value)
    assert release.hub_id in msg and str(tmp_path / "empty-hub") in msg and "backbone=" in msg
    assert "config.json" in msg
    with pytest.raises(BackboneNotFoundError, match="backbone=.*nowhere.*no config.json"):
        Base.resolve(release.checkpoint, backbone=tmp_path / "nowhere")


def test_chat_ids_come_from_the_tokenizer(release):
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(release.backbone / "tokenizer.json"))
    cfg = Base.resolve(release.checkpoint, backbone=release.backbone).vla_config
    assert (cfg.tokens.im_start_token_id, cfg.tokens.im_end_token_id) == (
        tok.token_to_id("<|im_start|>"),
        tok.token_to_id("<|im_end|>"),
    )
    moved = {"<|im_start|>": 11, "<|im_end|>": 12}.get  # a tokenizer that puts them elsewhere
    cfg = Base.resolve(release.checkpoint, backbone=release.backbone, token_to_id=moved).vla_config
    assert (cfg.tokens.im_start_token_id, cfg.tokens.im_end_token_id) == (11, 12)


def test_every_expert_cfg_key_applies(tmp_path):
    fx = write_release(
        tmp_path, expert_extra={"rms_norm_eps": 1e-5, "rope_theta": 1234.0, "initializer_range": 0.1}
    )
    cfg = Base.resolve(fx.checkpoint, backbone=fx.backbone).vla_config
    assert cfg.expert_text.rms_norm_eps == 1e-5 and cfg.expert_text.rope_theta == 1234.0
    assert cfg.vlm.text.rms_norm_eps == 1e-6 and cfg.vlm.text.rope_theta == 10000.0  # the VLM keeps its own
    assert cfg.expert_text.hidden_size == fx.model.cfg.expert.hidden_size


def _edit(path, **changes):
    d = json.loads((path / "config.json").read_text())
    for dotted, value in changes.items():
        node = d
        *parents, leaf = dotted.split("__")
        for p in parents:
            node = node[p]
        node[leaf] = value
    (path / "config.json").write_text(json.dumps(d))


@pytest.fixture
def fresh(tmp_path):
    return write_release(tmp_path, "alpamayo1_5", num_shards=3)


@pytest.fixture
def no_weights_read(monkeypatch):
    """Fail the test if any weight is read: bad input must be reported from the config and headers."""

    def boom(*a, **k):
        raise AssertionError("weights were read before the error")

    monkeypatch.setattr(ckpt_mod, "load_into_meta", boom)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"model_type": "qwen3_vl"}, r"config\.json: model_type='qwen3_vl' is not an Alpamayo checkpoint"),
        ({"expert_cfg__num_key_value_heads": 1}, r"expert_cfg\.num_key_value_heads=1 must equal"),
        ({"expert_cfg__sliding_window": 4}, r"config\.json: expert_cfg has keys \['sliding_window'\]"),
        ({"vocab_size": 700}, r"config\.json: vocab_size=700 but traj_token_start_idx=256"),
        ({"traj_token_ids__future_start": 3}, r"traj_token_ids\.future_start=3 but the token scheme"),
        ({"tokens_per_history_traj": 16}, r"tokens_per_history_traj=16"),
    ],
)
def test_bad_config_fails_naming_file_and_field(fresh, no_weights_read, change, message):
    _edit(fresh.checkpoint, **change)
    with pytest.raises(ValueError, match=message):
        load_vla(fresh.checkpoint, backbone=fresh.backbone)


def test_backbone_that_is_not_qwen3_vl(fresh, no_weights_read):
    d = json.loads((fresh.backbone / "config.json").read_text())
    d["model_type"] = "llama"
    (fresh.backbone / "config.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"Qwen3-VL-tiny/config\.json: model_type='llama'"):
        load_vla(fresh.checkpoint, backbone=fresh.backbone)


def test_missing_shard_named(fresh, no_weights_read):
    (fresh.checkpoint / "model-00002-of-00003.safetensors").unlink()
    with pytest.raises(
        FileNotFoundError, match=r"model\.safetensors\.index\.json names shards.*model-00002-of-00003"
    ):
        load_vla(fresh.checkpoint, backbone=fresh.backbone)


def test_shape_mismatch_named_before_weights_are_read(fresh, no_weights_read):
    _edit(fresh.checkpoint, expert_cfg__intermediate_size=96)  # the stored expert MLP is 128 wide
    with pytest.raises(CheckpointMismatchError) as err:
        load_vla(fresh.checkpoint, backbone=fresh.backbone)
    msg = str(err.value)
    assert str(fresh.checkpoint) in msg
    assert "expert.layers.0.mlp.gate_proj.weight: checkpoint [128, 64] vs model [96, 64]" in msg


def test_a_release_base_loads_with_its_tokenizer(fresh):
    base = Base.resolve(fresh.checkpoint, backbone=fresh.backbone).check()
    tok = base.tokenizer()
    model = base.load(dtype="bfloat16", keep_fp32=("expert", "action_in_proj", "action_out_proj"))
    ids = model.token_ids
    assert tok.get_vocab_size() == model.cfg.vlm.text.vocab_size == fresh.config["vocab_size"]
    assert (
        tok.token_to_id("<|traj_future_start|>")
        == ids["traj_future_start"]
        == fresh.config["traj_token_ids"]["future_start"]
    )
    assert tok.token_to_id("<i0>") == fresh.config["traj_token_start_idx"]
    assert (
        model.vlm.lm_head.weight.dtype == torch.bfloat16 and model.expert.norm.weight.dtype == torch.float32
    )


def test_a_release_base_without_a_tokenizer_anywhere(fresh, tmp_path, no_weights_read):
    (fresh.backbone / "tokenizer.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"no tokenizer; looked in .*tokenizer\.json.*backbone="):
        Base.resolve(fresh.checkpoint, backbone=fresh.backbone)


def test_release_config_is_not_our_writer(fresh):
    # the fixture must stay independent of alpamayo_config (the project's own writer)
    ours = ckpt_mod.alpamayo_config(release_config_for("alpamayo1_5"))
    assert "vlm_config" in ours and "vlm_config" not in fresh.config


def test_image_processor_that_disagrees_with_the_vision_tower(fresh, no_weights_read):
    proc = json.loads((fresh.backbone / "preprocessor_config.json").read_text())
    proc["patch_size"] = 14
    (fresh.backbone / "preprocessor_config.json").write_text(json.dumps(proc))
    msg = r"Qwen3-VL-tiny/preprocessor_config\.json: patch_size=14 but the backbone"
    with pytest.raises(ValueError, match=msg):
        load_vla(fresh.checkpoint, backbone=fresh.backbone)


def test_image_statistics_come_from_the_backbone(fresh):
    proc = json.loads((fresh.backbone / "preprocessor_config.json").read_text())
    proc["image_mean"], proc["image_std"] = [0.4, 0.45, 0.5], [0.2, 0.25, 0.3]
    (fresh.backbone / "preprocessor_config.json").write_text(json.dumps(proc))
    cfg = Base.resolve(fresh.checkpoint, backbone=fresh.backbone).vla_config
    assert cfg.image.image_mean == (0.4, 0.45, 0.5) and cfg.image.image_std == (0.2, 0.25, 0.3)


def test_vlm_name_or_path_may_be_a_local_folder(fresh, tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty-hub"))
    _edit(fresh.checkpoint, vlm_name_or_path=str(fresh.backbone))  # NVIDIA's from_pretrained takes a path too
    found = Base.resolve(fresh.checkpoint).vla_config
    assert found == Base.resolve(fresh.checkpoint, backbone=fresh.backbone).vla_config
