import dataclasses
import itertools
import json

import pytest
from helpers.release import backbone_of, chat_token_lookup, release_config_json

from flashdrive_train.data.world import COC_WORDS
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer, write_tiny_backbone_tokenizer
from flashdrive_train.model.alpamayo_config import alpamayo_config, vla_config_from_alpamayo
from flashdrive_train.model.cameras import CAMERAS
from flashdrive_train.model.config import ConfigFieldError, WindowConfig
from flashdrive_train.model.presets import load_preset, preset_names
from flashdrive_train.model.tokenizer import (
    TokenizerError,
    add_alpamayo_tokens,
    load_alpamayo_tokenizer,
    prompt_words,
    word_tokenizer,
)
from flashdrive_train.model.tokens import QWEN_SPECIALS, PromptBuilder, TokenIds, special_token_names


def test_real_ids_match_alpamayo():
    # Alpamayo's token ids, as its tokenizer build assigns them.
    ids = TokenIds.from_config(load_preset("alpamayo_r1").tokens)
    assert ids.traj_token_start == 151669
    assert ids.hist_token_start == 154669
    expected = {
        "traj_history_start": 155674,
        "traj_history_end": 155676,
        "cot_start": 155677,
        "cot_end": 155678,
        "traj_future_start": 155681,
        "traj_future_end": 155683,
        "traj_history": 155684,
        "traj_future": 155685,
        "route_start": 155690,
        "question_start": 155693,
        "answer_start": 155695,
    }
    assert {k: ids[k] for k in expected} == expected
    assert ids.vocab_size == 155697
    assert len(ids.specials) == 28


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_vocab_matches_scheme(name):
    cfg = load_preset(name)
    assert TokenIds.from_config(cfg.tokens).vocab_size == cfg.vlm.text.vocab_size


def _tiny_builder():
    cfg = load_preset("tiny")
    tok = add_alpamayo_tokens(
        word_tokenizer(prompt_words() + ["slow", "down"], cfg.tokens.base_vocab_size), cfg
    )
    return cfg, tok, PromptBuilder(tok, cfg)


def test_tiny_tokenizer_realises_scheme():
    cfg, tok, _ = _tiny_builder()
    ids = TokenIds.from_config(cfg.tokens)
    assert tok.get_vocab_size() == cfg.vlm.text.vocab_size
    assert tok.token_to_id("<i0>") == ids.traj_token_start
    assert tok.token_to_id(f"<i{cfg.tokens.num_future_bins}>") == ids.hist_token_start
    assert [tok.token_to_id(s) for s in QWEN_SPECIALS[3:6]] == [
        cfg.vlm.vision_start_token_id,
        cfg.vlm.vision_end_token_id,
        cfg.vlm.image_token_id,
    ]
    # specials survive encode as single ids
    assert tok.encode("<|cot_start|> slow down <|cot_end|>", add_special_tokens=False).ids == [
        ids["cot_start"],
        tok.token_to_id("slow"),
        tok.token_to_id("down"),
        ids["cot_end"],
    ]


def test_scheme_checks_base_vocab():
    cfg = load_preset("tiny")
    with pytest.raises(ValueError, match="base_vocab_size=256"):
        add_alpamayo_tokens(word_tokenizer(["a"], 200), cfg)


def test_prompt_layout_view_major():
    cfg, tok, builder = _tiny_builder()
    ids = TokenIds.from_config(cfg.tokens)
    hist = [ids.hist_token_start + i for i in range(48)]
    coc = builder.encode_text("slow down")
    lay = builder.build(tokens_per_image=16, history_ids=hist, coc_ids=coc)
    x = lay.input_ids
    # 4 views x 4 frames, each vision_start + 16 pads + vision_end, in view-major order, contiguous
    assert len(lay.image_spans) == 4 and all(len(v) == 4 for v in lay.image_spans)
    flat = [s for view in lay.image_spans for s in view]
    for (s, e), (s2, _) in itertools.pairwise(flat):
        assert e - s == 16 and s2 == e + 2  # next image starts after vision_end + vision_start
    for s, e in flat:
        assert x[s - 1] == cfg.vlm.vision_start_token_id and x[e] == cfg.vlm.vision_end_token_id
        assert set(x[s:e]) == {cfg.vlm.image_token_id}
    assert x.count(cfg.vlm.image_token_id) == 16 * 16
    # history follows the last image's vision_end inside its start/end markers
    hs, he = lay.history_span
    assert x[hs - 1] == ids["traj_history_start"] and x[he] == ids["traj_history_end"]
    assert hs - 1 == flat[-1][1] + 1 and x[hs:he] == hist
    # the assistant turn: cot_start, CoC, cot_end, traj_future_start last
    cs, ce = lay.cot_span
    assert x[lay.cot_start] == ids["cot_start"] and cs == lay.cot_start + 1 and x[cs:ce] == coc
    assert x[ce] == ids["cot_end"] and lay.traj_future_start == ce + 1 == len(x) - 1
    assert x[-1] == ids["traj_future_start"]
    # the system turn opens the prompt
    assert x[0] == cfg.tokens.im_start_token_id and x[1] == tok.token_to_id("system")


def test_prompt_for_generation_stops_at_cot_start():
    cfg, _, builder = _tiny_builder()
    hist = [TokenIds.from_config(cfg.tokens).hist_token_start] * 48
    lay = builder.build(tokens_per_image=16, history_ids=hist)
    assert lay.cot_span is None and lay.traj_future_start == -1 and lay.cot_start == len(lay.input_ids) - 1
    with pytest.raises(ValueError, match="expected 48"):
        builder.build(tokens_per_image=16, history_ids=hist[:47])


# ---- the tokenizer as Alpamayo builds it --------------------------------------------------------

transformers = pytest.importorskip("transformers")  # the peer: NVIDIA's own calls, offline


def _backbone(tmp_path, cfg):
    return write_tiny_backbone_tokenizer(tmp_path / "backbone", COC_WORDS, cfg.tokens.base_vocab_size)


def _nvidia_tokenizer(backbone, cfg):
    """The tokenizer exactly as NVIDIA's ReasoningVLA._build_tokenizer builds it (base_model.py), through
    transformers: the backbone's tokenizer, add_tokens(<i*>), then
    add_tokens(SPECIAL_TOKENS, special_tokens=True)."""
    tok = transformers.AutoTokenizer.from_pretrained(str(backbone))
    tok.add_tokens([f"<i{v}>" for v in range(cfg.tokens.traj_vocab_size)])
    tok.add_tokens(special_token_names(cfg.model_type), special_tokens=True)
    return tok


@pytest.mark.parametrize("model_type", ["alpamayo_r1", "alpamayo1_5"])
def test_tokenizer_ids_equal_nvidias_build(tmp_path, model_type):
    cfg = dataclasses.replace(load_preset("tiny"), model_type=model_type)
    backbone = _backbone(tmp_path, cfg)
    ours = load_alpamayo_tokenizer(backbone, cfg)
    peer = _nvidia_tokenizer(backbone, cfg)
    assert ours.get_vocab_size() == len(peer) == cfg.vlm.text.vocab_size
    assert ours.get_vocab(with_added_tokens=True) == peer.get_vocab()
    ids = TokenIds.from_config(cfg.tokens)
    assert peer.convert_tokens_to_ids("<i0>") == ids.traj_token_start
    assert peer.convert_tokens_to_ids("<|cot_start|>") == ids["cot_start"]
    assert peer.convert_tokens_to_ids("<|route_start|>") == ids["route_start"]


def test_release_names_differ_ids_do_not():
    r1, r15 = special_token_names("alpamayo_r1"), special_token_names("alpamayo1_5")
    assert len(r1) == len(r15) == 29 and r1[3] == "<|image_pre_tkn|>" and r15[3] == "<|_padding_0|>"
    assert r1[18:22] == [f"<|vectorized_wm{s}|>" for s in ("", "_start", "_end", "_pre_tkn")]
    assert r15[18:22] == [f"<|_padding_{k}|>" for k in (5, 6, 7, 8)]
    same = [a for a, b in zip(r1, r15, strict=True) if a == b]
    assert "<|cot_start|>" in same and "<|route_start|>" in same and len(same) == 29 - 9


def test_tiny_tokenizer_is_built_from_its_backbone_folder(tmp_path):
    cfg = load_preset("tiny")
    tok = build_tiny_tokenizer(cfg, tmp_path / "bb")
    assert write_tiny_backbone_tokenizer(tmp_path / "defaults") == tmp_path / "defaults"  # realckpt's fixture
    read = lambda d: (tmp_path / d / "tokenizer.json").read_text()  # noqa: E731
    assert read("defaults") == read("bb")
    for name in ("tokenizer.json", "tokenizer_config.json", "chat_template.json"):
        assert (tmp_path / "bb" / name).is_file()
    assert json.loads((tmp_path / "bb" / "tokenizer_config.json").read_text())["chat_template"]
    assert tok.get_vocab_size() == cfg.vlm.text.vocab_size
    assert build_tiny_tokenizer(cfg).get_vocab() == tok.get_vocab()  # a temporary folder gives the same


def test_an_export_tokenizer_is_checked_not_extended(tmp_path):
    cfg = load_preset("tiny")
    build_tiny_tokenizer(cfg).save(str(tmp_path / "tokenizer.json"))
    assert load_alpamayo_tokenizer(tmp_path, cfg).get_vocab_size() == cfg.vlm.text.vocab_size
    bigger = dataclasses.replace(cfg, tokens=dataclasses.replace(cfg.tokens, base_vocab_size=257))
    with pytest.raises(TokenizerError, match=r"<i0> at id 256, the checkpoint expects 257"):
        load_alpamayo_tokenizer(tmp_path, bigger)


def test_no_tokenizer_anywhere_names_folders_and_option(tmp_path):
    a, b = tmp_path / "release", tmp_path / "hf_cache"
    with pytest.raises(TokenizerError) as e:
        load_alpamayo_tokenizer([a, b], load_preset("tiny"), option="backbone")
    msg = str(e.value)
    assert str(a) in msg and str(b) in msg and "backbone=<folder>" in msg and "vlm_name_or_path" in msg


def test_wrong_backbone_size_names_i0_and_ids(tmp_path):
    cfg = load_preset("tiny")
    backbone = write_tiny_backbone_tokenizer(tmp_path, COC_WORDS, 300)
    with pytest.raises(TokenizerError, match=r"tokenizer.json: .*<i0> would get id 300.*base_vocab_size=256"):
        load_alpamayo_tokenizer(backbone, cfg)


def test_backbone_without_image_pad_shifts_ids_and_fails(tmp_path):
    """A backbone lacking Qwen's <|image_pad|>: NVIDIA's add_tokens would add it, shifting every later
    special; the check names the first token off and both ids."""
    cfg = load_preset("tiny")
    backbone = _backbone(tmp_path, cfg)
    data = json.loads((backbone / "tokenizer.json").read_text())
    vocab = data["model"]["vocab"]
    vocab["<|image_padx|>"] = vocab.pop("<|image_pad|>")
    data["added_tokens"] = [t for t in data["added_tokens"] if t["content"] != "<|image_pad|>"]
    (backbone / "tokenizer.json").write_text(json.dumps(data))
    ids = TokenIds.from_config(cfg.tokens)
    want = ids["vectorized_wm"]  # the first special after <|image_pad|> in NVIDIA's order
    msg = rf"<\|vectorized_wm\|> at id {want + 1}, the checkpoint expects {want}"
    with pytest.raises(TokenizerError, match=msg):
        load_alpamayo_tokenizer(backbone, cfg)


# ---- prompts token-identical to Alpamayo's -----------------------------------------------------

SYSTEM = "You are a driving assistant that generates safe and accurate actions."
ASK = "output the chain-of-thought reasoning of the driving process, then output the future trajectory."
NAV = "Turn left onto Main Street in 40m"


NAMES = {
    0: "Front left camera",
    1: "Front camera",
    2: "Front right camera",
    3: "Rear left camera",
    4: "Rear camera",
    5: "Rear right camera",
    6: "Front telephoto camera",
}


def _message(n_views, n_frames, camera_indices=None, nav_text=None, *, camera_ids=None, frame_nums=None):
    """The message list NVIDIA's helper.create_message returns (alpamayo_r1 and alpamayo1_5 helper.py),
    built here from its documented layout: images view-major (1.5, given camera_indices: "<name>: "
    before a camera's first frame and "frame k " before each), then 48 history placeholders, the route
    span when nav_text is not None (empty for "") and the instruction; the assistant turn holds only
    <|cot_start|>. ``camera_ids`` / ``frame_nums`` (default: both when camera_indices are given) set
    the two labels apart as NVIDIA's training recipes do (alpamayo-recipes chat_template
    components.construct_image: the camera's name part when include_camera_ids, each "frame k " part
    when include_frame_nums, the indices asserted ascending)."""
    labelled = camera_indices is not None
    camera_ids = labelled if camera_ids is None else camera_ids
    frame_nums = labelled if frame_nums is None else frame_nums
    if camera_indices is not None:
        assert list(camera_indices) == sorted(camera_indices)
    images = []
    for v in range(n_views):
        if camera_ids:
            images.append({"type": "text", "text": f"{NAMES[camera_indices[v]]}: "})
        for f in range(n_frames):
            if frame_nums:
                images.append({"type": "text", "text": f"frame {f} "})
            images.append({"type": "image", "image": None})
    route = f"<|route_start|>{nav_text}<|route_end|>" if nav_text is not None else ""
    user = f"<|traj_history_start|>{'<|traj_history|>' * 48}<|traj_history_end|>{route}{ASK}"
    return [
        {"role": "system", "content": [{"type": "text", "text": SYSTEM}]},
        {"role": "user", "content": images + [{"type": "text", "text": user}]},
        {"role": "assistant", "content": [{"type": "text", "text": "<|cot_start|>"}]},
    ]


def _peer_ids(peer, backbone, messages, tokens_per_image, history):
    """What NVIDIA's inference feeds the model: the processor's apply_chat_template(...,
    continue_final_message=True), each <|image_pad|> expanded to the image's token count (as
    Qwen3VLProcessor does), then fuse_traj_tokens writing the history ids over <|traj_history|>."""
    template = json.loads((backbone / "chat_template.json").read_text())["chat_template"]
    text = peer.apply_chat_template(
        messages,
        chat_template=template,
        tokenize=False,
        add_generation_prompt=False,
        continue_final_message=True,
    )
    ids = peer(text.replace("<|image_pad|>", "<|image_pad|>" * tokens_per_image))["input_ids"]
    hist_pad, it = peer.convert_tokens_to_ids("<|traj_history|>"), iter(history)
    return text, [next(it) if i == hist_pad else i for i in ids]


def _prompt_case(tmp_path, model_type):
    cfg = dataclasses.replace(load_preset("tiny"), model_type=model_type)
    backbone = tmp_path / "bb"
    tok = build_tiny_tokenizer(cfg, backbone)
    hist = [TokenIds.from_config(cfg.tokens).hist_token_start + (7 * i) % 200 for i in range(48)]
    return cfg, backbone, tok, _nvidia_tokenizer(backbone, cfg), hist


def test_r1_prompt_is_create_message_through_qwen3_vl_chatml(tmp_path):
    cfg, backbone, tok, peer, hist = _prompt_case(tmp_path, "alpamayo_r1")
    text, want = _peer_ids(peer, backbone, _message(4, 4), 4, hist)
    # the rendered string, derived by hand from helper.py and the template: "<|im_end|>\n" closes each
    # turn, "<|im_start|>role\n" opens it, and the assistant turn stays open after <|cot_start|>
    assert text == (
        f"<|im_start|>system\n{SYSTEM}<|im_end|>\n<|im_start|>user\n"
        + "<|vision_start|><|image_pad|><|vision_end|>" * 16
        + "<|traj_history_start|>"
        + "<|traj_history|>" * 48
        + f"<|traj_history_end|>{ASK}<|im_end|>\n"
        + "<|im_start|>assistant\n<|cot_start|>"
    )
    lay = PromptBuilder(tok, cfg).build(tokens_per_image=4, history_ids=hist)
    assert lay.input_ids == want
    nl = tok.token_to_id("\n")
    im_end = cfg.tokens.im_end_token_id
    x = lay.input_ids
    after_im_end = [i for i, t in enumerate(x) if t == nl and x[i - 1] == im_end]
    assert [i + 1 for i, t in enumerate(x) if t == im_end] == after_im_end  # every turn closes "<|im_end|>\n"
    assert x[-4:] == [cfg.tokens.im_start_token_id, tok.token_to_id("assistant"), nl, x[lay.cot_start]]
    assert all(s == e for view in lay.label_spans for s, e in view) and lay.route_span is None


def test_r1_teacher_forced_prompt_extends_the_generation_prompt(tmp_path):
    cfg, _, tok, _, hist = _prompt_case(tmp_path, "alpamayo_r1")
    b = PromptBuilder(tok, cfg)
    gen = b.build(tokens_per_image=4, history_ids=hist)
    coc = b.encode_text(COC_WORDS[0] + " " + COC_WORDS[1])
    tf = b.build(tokens_per_image=4, history_ids=hist, coc_ids=coc)
    ids = TokenIds.from_config(cfg.tokens)
    assert tf.input_ids == gen.input_ids + coc + [ids["cot_end"], ids["traj_future_start"]]


@pytest.mark.parametrize("nav", [None, NAV])
def test_alpamayo1_5_prompt_labels_and_nav_text(tmp_path, nav):
    cfg, backbone, tok, peer, hist = _prompt_case(tmp_path, "alpamayo1_5")
    cams = [0, 1, 2, 6]  # the dataset's camera indices of the recipe's 4 cameras, sorted
    text, want = _peer_ids(peer, backbone, _message(4, 4, cams, nav), 4, hist)
    views = ["Front left camera", "Front camera", "Front right camera", "Front telephoto camera"]
    image = "<|vision_start|><|image_pad|><|vision_end|>"
    route = f"<|route_start|>{nav}<|route_end|>" if nav else ""
    assert text == (
        f"<|im_start|>system\n{SYSTEM}<|im_end|>\n<|im_start|>user\n"
        + "".join(f"{name}: " + "".join(f"frame {k} {image}" for k in range(4)) for name in views)
        + "<|traj_history_start|>"
        + "<|traj_history|>" * 48
        + f"<|traj_history_end|>{route}{ASK}<|im_end|>\n"
        + "<|im_start|>assistant\n<|cot_start|>"
    )
    lay = PromptBuilder(tok, cfg).build(tokens_per_image=4, history_ids=hist, nav_text=nav)
    assert lay.input_ids == want
    # labels: where they sit, what they hold, and they never touch a frame
    for v, view in enumerate(lay.label_spans):
        for f, (s, e) in enumerate(view):
            label = (f"{views[v]}: " if f == 0 else "") + f"frame {f} "
            assert lay.input_ids[s:e] == tok.encode(label, add_special_tokens=False).ids
            assert e == lay.image_spans[v][f][0] - 1  # right before the frame's <|vision_start|>
    ids = TokenIds.from_config(cfg.tokens)
    if nav:
        rs, re_ = lay.route_span
        assert lay.input_ids[rs] == ids["route_start"] and lay.input_ids[re_ - 1] == ids["route_end"]
        assert rs == lay.history_span[1] + 1  # right after <|traj_history_end|>
    else:
        assert lay.route_span is None and ids["route_start"] not in lay.input_ids


FLAGS = list(itertools.product([False, True], repeat=2))


@pytest.mark.parametrize("camera_ids,frame_nums", FLAGS)
def test_release_1_5_config_flags_set_each_label_as_nvidias_prompt(tmp_path, camera_ids, frame_nums):
    """A release-shaped 1.5 config.json's include_camera_ids / include_frame_nums, each on its own,
    give the prompt NVIDIA's message gives with those flags, token for token, for 2, 4 and 7 cameras
    with no route span (nav_text None), an empty one ("") and an instruction."""
    cfg, backbone, tok, peer, hist = _prompt_case(tmp_path, "alpamayo1_5")
    cfg = dataclasses.replace(cfg, include_camera_ids=camera_ids, include_frame_nums=frame_nums)
    d = release_config_json(cfg)
    assert (d["include_camera_ids"], d["include_frame_nums"]) == (camera_ids, frame_nums)
    read = vla_config_from_alpamayo(d, backbone=backbone_of(cfg), token_to_id=chat_token_lookup(cfg))
    assert (read.include_camera_ids, read.include_frame_nums) == (camera_ids, frame_nums)
    builder = PromptBuilder(tok, read)
    for cams in ([1, 6], [0, 1, 2, 6], list(range(7))):
        names = [CAMERAS[i] for i in cams]
        for nav in (None, "", NAV):
            msg = _message(len(cams), 4, cams, nav, camera_ids=camera_ids, frame_nums=frame_nums)
            text, want = _peer_ids(peer, backbone, msg, 4, hist)
            lay = builder.build(4, hist, cameras=names, nav_text=nav)
            assert lay.input_ids == want, (cams, nav)
            assert ("Rear camera: " in text) == (camera_ids and 4 in cams)
            assert ("frame 3 " in text) == frame_nums
            if nav is None:
                assert lay.route_span is None and "<|route_start|>" not in text
            else:
                rs, re_ = lay.route_span
                assert text.count(f"<|route_start|>{nav}<|route_end|>") == 1
                assert re_ - rs == 2 + len(builder.encode_text(nav))  # "" gives the two tokens alone


def test_a_1_5_config_that_does_not_say_labels_both_an_r1_neither(tmp_path):
    """Unset flags take the model type's release format: 1.5 labels as NVIDIA's helper does given the
    loader's camera indices, R1 never; a config.json's own False wins over the model type."""
    r15 = dataclasses.replace(load_preset("tiny"), model_type="alpamayo1_5")
    assert (r15.camera_labels, r15.frame_labels) == (True, True)
    assert (load_preset("tiny").camera_labels, load_preset("tiny").frame_labels) == (False, False)
    d = release_config_json(r15)
    d.pop("include_camera_ids")
    d["include_frame_nums"] = False
    read = vla_config_from_alpamayo(d, backbone=backbone_of(r15), token_to_id=chat_token_lookup(r15))
    assert (read.camera_labels, read.frame_labels) == (True, False)
    with pytest.raises(ConfigFieldError, match="include_camera_ids"):
        vla_config_from_alpamayo(
            {**d, "include_camera_ids": "yes"}, backbone=backbone_of(r15), token_to_id=chat_token_lookup(r15)
        )
    r1 = load_preset("tiny")
    exported = alpamayo_config(dataclasses.replace(r1, include_frame_nums=True))
    assert (exported["include_camera_ids"], exported["include_frame_nums"]) == (False, True)


def test_views_take_camera_index_order(tmp_path):
    """The window's cameras are sorted by camera index as NVIDIA's loader stacks them, whatever order a
    config lists them in; a prompt given views out of that order is refused by name."""
    shuffled = ["camera_front_tele_30fov", "camera_cross_left_120fov", "camera_front_wide_120fov"]
    assert WindowConfig(cameras=shuffled).cameras == tuple(CAMERAS[i] for i in (0, 1, 6))
    cfg, _, tok, _, hist = _prompt_case(tmp_path, "alpamayo1_5")
    with pytest.raises(ValueError, match="not in camera-index order"):
        PromptBuilder(tok, cfg).build(4, hist, cameras=shuffled, num_views=3)


def test_labels_follow_the_windows_cameras(tmp_path):
    cfg, _, tok, _, hist = _prompt_case(tmp_path, "alpamayo1_5")
    b = PromptBuilder(tok, cfg)
    lay = b.build(4, hist, cameras=["camera_front_wide_120fov", "camera_rear_tele_30fov"], num_views=2)
    s, e = lay.label_spans[1][0]
    assert lay.input_ids[s:e] == b.encode_text("Rear camera: frame 0 ")
    with pytest.raises(ValueError, match="camera name per view"):
        b.build(4, hist, cameras=["camera_front_wide_120fov"], num_views=2)
    with pytest.raises(ValueError, match=r"\['camera_roof'\] are not PhysicalAI-AV cameras"):
        b.build(4, hist, cameras=["camera_roof"], num_views=1)


def test_guidance_settings_are_read_and_type_checked():
    """Alpamayo 1.5's guidance settings build (the engine's guided rows sample with them); a setting of
    the wrong kind fails at config time naming it."""
    from flashdrive_train.model.config import DiffusionConfig, VLAConfig

    cfg = VLAConfig(diffusion={"use_classifier_free_guidance": True, "inference_guidance_weight": 1.5})
    d = cfg.diffusion
    assert d.use_classifier_free_guidance is True and d.inference_guidance_weight == 1.5
    assert DiffusionConfig(inference_guidance_weight=2).inference_guidance_weight == 2.0
    with pytest.raises(ValueError, match=r"use_classifier_free_guidance='yes'; expected true or false"):
        DiffusionConfig(use_classifier_free_guidance="yes")
    with pytest.raises(ValueError, match=r"inference_guidance_weight=nan; expected a finite number"):
        DiffusionConfig(inference_guidance_weight=float("nan"))
